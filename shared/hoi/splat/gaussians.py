"""The 3D Gaussians of a splat: parameters stored pre-activation, as in 3D Gaussian splatting, and the adaptive
density control that clones, splits and prunes them during training.

means [N, 3] (object frame), log_scales [N, 3], quats [N, 4] (w, x, y, z), logit_opacity [N], and colour as
spherical harmonics: sh_dc [N, 3] and sh_rest [N, (degree + 1)^2 - 1, 3]; colour = SH(direction) + 0.5.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .rasterizer import Camera

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)
FIELDS = ("means", "log_scales", "quats", "logit_opacity", "sh_dc", "sh_rest")


def rgb_to_sh(rgb):
    return (rgb - 0.5) / SH_C0


def eval_sh(degree: int, dc: torch.Tensor, rest: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics up to `degree` (0..3) at unit directions dirs [N, 3] -> [N, 3]."""
    out = SH_C0 * dc
    if degree < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - SH_C1 * y * rest[:, 0] + SH_C1 * z * rest[:, 1] - SH_C1 * x * rest[:, 2]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + SH_C2[0] * xy * rest[:, 3] + SH_C2[1] * yz * rest[:, 4] + SH_C2[2] * (2 * zz - xx - yy) * rest[:, 5]
           + SH_C2[3] * xz * rest[:, 6] + SH_C2[4] * (xx - yy) * rest[:, 7])
    if degree < 3:
        return out
    return (out + SH_C3[0] * y * (3 * xx - yy) * rest[:, 8] + SH_C3[1] * xy * z * rest[:, 9]
            + SH_C3[2] * y * (4 * zz - xx - yy) * rest[:, 10] + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * rest[:, 11]
            + SH_C3[4] * x * (4 * zz - xx - yy) * rest[:, 12] + SH_C3[5] * z * (xx - yy) * rest[:, 13]
            + SH_C3[6] * x * (xx - 3 * yy) * rest[:, 14])


@dataclass
class Gaussians:
    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    logit_opacity: torch.Tensor
    sh_dc: torch.Tensor
    sh_rest: torch.Tensor
    degree: int

    def __len__(self) -> int:
        return self.means.shape[0]

    @classmethod
    def from_points(cls, points: np.ndarray, colors: np.ndarray | None, degree: int,
                    opacity: float = 0.1) -> "Gaussians":
        """One Gaussian per point: isotropic, as large as the mean distance to its 3 nearest neighbours (to those it
        has, in a cloud of fewer than 4 points)."""
        from scipy.spatial import cKDTree

        pts = torch.as_tensor(points, dtype=torch.float32)
        n = len(pts)
        # k beyond the cloud's size gives infinite distances, hence infinite scales; the first neighbour is the
        # point itself
        d, _ = cKDTree(points).query(points, k=min(4, n))
        d = np.reshape(d, (n, -1))  # k = 1 gives a flat array
        # a lone point has no neighbour to be sized by: it gets the floor
        scale = np.maximum(d[:, 1:].mean(1) if n > 1 else np.zeros(n), 1e-4)
        rgb = torch.as_tensor(colors, dtype=torch.float32) if colors is not None else torch.full((n, 3), 0.5)
        return cls(means=pts, log_scales=torch.log(torch.as_tensor(scale, dtype=torch.float32))[:, None].repeat(1, 3),
                   quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                   logit_opacity=torch.logit(torch.full((n,), opacity)), sh_dc=rgb_to_sh(rgb),
                   sh_rest=torch.zeros(n, (degree + 1) ** 2 - 1, 3), degree=degree)

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f: getattr(self, f) for f in FIELDS}

    def replace(self, **tensors) -> "Gaussians":
        return Gaussians(**{**self.tensors(), **tensors, "degree": self.degree})

    def detach(self) -> "Gaussians":
        return self.replace(**{f: t.detach().clone() for f, t in self.tensors().items()})

    def colors(self, cam: Camera, degree: int | None = None) -> torch.Tensor:
        """RGB of each Gaussian seen from the camera (the camera centre in object coordinates is -R^T t)."""
        R, t = cam.pose[:3, :3].to(self.means), cam.pose[:3, 3].to(self.means)
        centre = -(R.T @ t)
        dirs = self.means - centre
        dirs = dirs / dirs.norm(dim=1, keepdim=True).clamp_min(1e-9)
        return (eval_sh(self.degree if degree is None else degree, self.sh_dc, self.sh_rest, dirs) + 0.5).clamp_min(0)

    def render(self, cam: Camera, rasterize, degree: int | None = None, background=None):
        return rasterize(self.means, torch.exp(self.log_scales), self.quats, torch.sigmoid(self.logit_opacity),
                         self.colors(cam, degree), cam, background)


class DensityControl:
    """Adaptive density control of 3D Gaussian splatting: Gaussians whose screen-space position gradient is large
    on average are under-reconstructing; small ones are cloned, large ones split in two (each 1/1.6 the size,
    placed by sampling the original). Transparent and oversized ones are pruned."""

    def __init__(self, extent: float, grad_threshold: float = 0.0002, percent_dense: float = 0.01,
                 min_opacity: float = 0.005, max_screen: float = 0.5, max_count: int = 20000):
        self.extent, self.grad_threshold, self.percent_dense = extent, grad_threshold, percent_dense
        self.max_count = max_count
        self.min_opacity, self.max_screen = min_opacity, max_screen
        self.grad_sum = self.count = self.max_radius = None

    def observe(self, n: int, proj, image_size: int) -> None:
        """After backward: accumulate |d loss / d mean2d| (in units of the image size) of the visible Gaussians."""
        if self.grad_sum is None or len(self.grad_sum) != n:
            self.grad_sum, self.count, self.max_radius = torch.zeros(n), torch.zeros(n), torch.zeros(n)
        if proj.mean2d.grad is None:
            return
        seen = proj.radius > 0
        idx = proj.index[seen]
        g = proj.mean2d.grad[seen].norm(dim=1) * image_size / 2  # pixels -> normalised device coordinates
        self.grad_sum.index_add_(0, idx, g)
        self.count.index_add_(0, idx, torch.ones_like(g))
        self.max_radius[idx] = torch.maximum(self.max_radius[idx], proj.radius[seen] / image_size)

    def step(self, g: Gaussians, generator: torch.Generator,
             name: str = "training") -> tuple[Gaussians, torch.Tensor, int]:
        """Densify and prune. Returns the new Gaussians, for each of them the index of the Gaussian it came from
        (to carry optimiser state), and how many were added."""
        n = len(g)
        avg = self.grad_sum / self.count.clamp_min(1)
        big_grad = avg >= self.grad_threshold
        room = max(0, self.max_count - n)
        if int(big_grad.sum()) > room:  # at the cap (CPU time grows with the count): only the largest gradients
            big_grad = torch.zeros_like(big_grad)
            big_grad[torch.argsort(avg, descending=True)[:room]] = True
        size = torch.exp(g.log_scales).max(dim=1).values
        clone = big_grad & (size <= self.percent_dense * self.extent)
        split = big_grad & (size > self.percent_dense * self.extent)
        t = g.tensors()
        # split: two samples from the original Gaussian, each smaller; the original goes
        si = torch.nonzero(split).squeeze(1)
        from .rasterizer import quat_to_rotmat

        stds = torch.exp(t["log_scales"][si]).repeat(2, 1)
        samples = torch.randn(stds.shape, generator=generator) * stds
        rot = quat_to_rotmat(t["quats"][si]).repeat(2, 1, 1)
        new_means = (rot @ samples[..., None]).squeeze(-1) + t["means"][si].repeat(2, 1)
        keep = ~split
        parts, origin = {}, []
        for f, v in t.items():
            pieces = [v[keep], v[clone]]
            if f == "means":
                pieces.append(new_means)
            elif f == "log_scales":
                pieces.append(v[si].repeat(2, 1) - np.log(1.6))
            else:
                pieces.append(v[si].repeat(*([2] + [1] * (v.dim() - 1))))
            parts[f] = torch.cat(pieces)
        origin = torch.cat([torch.nonzero(keep).squeeze(1), torch.nonzero(clone).squeeze(1), si.repeat(2)])
        out = g.replace(**parts)
        # prune: nearly transparent, or covering too much of the view
        opac = torch.sigmoid(out.logit_opacity)
        radius = torch.cat([self.max_radius[keep], self.max_radius[clone], self.max_radius[si].repeat(2)])
        alive = (opac >= self.min_opacity) & (radius <= self.max_screen)
        alive &= torch.exp(out.log_scales).max(dim=1).values <= 0.5 * self.extent
        if not bool(alive.any()):  # torch would meet an empty splat in the next backward, with its own message
            raise ValueError(f"{name}: every Gaussian was pruned (all nearly transparent or too large): the target "
                             "is missing from the training views (empty completed frames, or poses that do not "
                             "see it)")
        out = out.replace(**{f: v[alive] for f, v in out.tensors().items()})
        self.grad_sum = None
        return out, origin[alive], int(clone.sum() + 2 * len(si)) - len(si)
