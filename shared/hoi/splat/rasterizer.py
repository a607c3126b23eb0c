"""Differentiable rasterisation of 3D Gaussians (the renderer of 3D Gaussian splatting), in plain PyTorch on CPU.

Each Gaussian (mean, scale, rotation, opacity, colour) is projected with the camera-from-object pose and the
intrinsics K to a 2D Gaussian (EWA splatting: Sigma' = J W Sigma W^T J^T, plus 0.3 px^2 of low-pass), cut at 3 sigma,
and alpha-composited front to back: C(p) = sum_i c_i a_i(p) prod_{j<i} (1 - a_j(p)), with
a_i(p) = min(0.99, o_i exp(-d^T Sigma'^-1 d / 2)), and a_i below 1/255 dropped, as in the original method.

The image is cut into tiles of TILE x TILE pixels; each tile composites only the Gaussians whose 3-sigma square meets
it, sorted by depth, padded to the longest tile list, in batches of tiles whose working set stays under `memory_mb`.
Autograd gives the gradients. `render_reference` is the direct per-pixel loop the tests compare against.

Where CUDA and gsplat are installed, `make_rasterizer("auto")` returns gsplat's rasteriser behind the same call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

TILE = 8
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
NEAR = 0.01


@dataclass
class Camera:
    """Pinhole camera: K [3, 3], pose [4, 4] camera-from-object, image size."""

    K: torch.Tensor
    pose: torch.Tensor
    height: int
    width: int


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """[N, 4] quaternions (w, x, y, z), any norm -> [N, 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


@dataclass
class Projected:
    """Gaussians in screen space (only those in front of the camera)."""

    index: torch.Tensor  # [M] into the input Gaussians
    mean2d: torch.Tensor  # [M, 2] pixel coordinates (x, y)
    conic: torch.Tensor  # [M, 3] inverse 2D covariance (a, b, c): a dx^2 + 2 b dx dy + c dy^2
    radius: torch.Tensor  # [M] 3-sigma radius in pixels
    depth: torch.Tensor  # [M]
    opacity: torch.Tensor  # [M]
    color: torch.Tensor  # [M, C]


def project(means, scales, quats, opacities, colors, cam: Camera) -> Projected:
    """means [N, 3] (object frame), scales [N, 3] (activated), quats [N, 4], opacities [N] (activated),
    colors [N, C] -> screen-space Gaussians."""
    R, t = cam.pose[:3, :3].to(means), cam.pose[:3, 3].to(means)
    pc = means @ R.T + t
    keep = torch.nonzero(pc[:, 2] > NEAR).squeeze(1)
    pc, scales, quats = pc[keep], scales[keep], quats[keep]
    fx, fy, cx, cy = cam.K[0, 0].item(), cam.K[1, 1].item(), cam.K[0, 2].item(), cam.K[1, 2].item()
    x, y, z = pc.unbind(-1)
    mean2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)

    Rq = quat_to_rotmat(quats)
    M = Rq * scales[:, None, :]  # R S
    cov3 = M @ M.transpose(1, 2)
    # the EWA Jacobian is evaluated at a point clamped to 15% beyond the image on each side, so Gaussians far
    # outside the view don't blow up (the reference implementation clamps to 1.3x the field of view)
    mx, my = 0.15 * cam.width / fx, 0.15 * cam.height / fy
    tx = (x / z).clamp(-cx / fx - mx, (cam.width - cx) / fx + mx) * z
    ty = (y / z).clamp(-cy / fy - my, (cam.height - cy) / fy + my) * z
    zeros = torch.zeros_like(z)
    J = torch.stack([fx / z, zeros, -fx * tx / (z * z), zeros, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)
    T = J @ R
    cov2 = T @ cov3 @ T.transpose(1, 2)
    a = cov2[:, 0, 0] + 0.3
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + 0.3
    det = (a * c - b * b).clamp_min(1e-12)
    conic = torch.stack([c / det, -b / det, a / det], -1)
    mid = 0.5 * (a + c)
    lam = mid + torch.sqrt((mid * mid - det).clamp_min(0.1))
    radius = torch.ceil(3 * torch.sqrt(lam)).detach()
    return Projected(keep, mean2d, conic, radius, z, opacities[keep], colors[keep])


def _alpha(power, inside, opacity, valid) -> torch.Tensor:
    """Alpha from the Gaussian's exponent at each pixel, with the method's clamps: zero outside the 3-sigma square
    (`inside`) and below 1/255. All arguments broadcast against each other. (The conic is positive definite, the
    0.3 px^2 low-pass sees to that, so the exponent is never positive.)"""
    alpha = (opacity * torch.exp(power)).clamp(max=ALPHA_MAX)
    keep = valid & inside & (alpha >= ALPHA_MIN)
    return torch.where(keep, alpha, torch.zeros_like(alpha))


def _power(dx, dy, conic) -> torch.Tensor:
    """The exponent -d^T Sigma'^-1 d / 2 at offsets (dx, dy) = pixel - mean, by the definition."""
    return -0.5 * (conic[..., 0] * dx * dx + conic[..., 2] * dy * dy) - conic[..., 1] * dx * dy


def _power_of_tiles(pix, mean, conic) -> torch.Tensor:
    """_power for pixels pix [B, P, 2] and Gaussians mean [B, K, 2], conic [B, K, 3] -> [B, P, K], as one batched
    product: the exponent is a quadratic in the pixel's (x, y), so it is [x^2, xy, y^2, x, y, 1] . psi_k, with psi
    from each Gaussian alone. Eight products and sums over [B, P, K] and their gradients had been a quarter of a
    training step. In float64 and about the pixels' own centre, so the expansion's terms (a mean many pixels away
    under a thin Gaussian) do not cancel away float32's digits."""
    centre = pix.mean(1, keepdim=True).detach()  # [B, 1, 2]
    x, y = (pix - centre).double().unbind(-1)
    mx, my = (mean - centre).double().unbind(-1)
    a, b, c = conic.double().unbind(-1)
    phi = torch.stack([x * x, x * y, y * y, x, y, torch.ones_like(x)], -1)  # [B, P, 6]
    psi = torch.stack([-0.5 * a, -b, -0.5 * c, a * mx + b * my, b * mx + c * my,
                       -0.5 * (a * mx * mx + c * my * my) - b * mx * my], 1)  # [B, 6, K]
    return torch.bmm(phi, psi).to(mean.dtype)


def _composite(alpha: torch.Tensor, color: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Front to back along the last axis of alpha [B, P, K], colours [B, K, C] -> (colour [B, P, C], coverage [B, P])."""
    # transmittance in log space: a cumulative sum differentiates cheaply, a cumulative product does not;
    # alpha <= 0.99 keeps the logarithm finite
    log_keep = torch.log1p(-alpha)
    before = torch.exp(torch.cumsum(log_keep, dim=-1) - log_keep)  # prod_{j<i} (1 - alpha_j)
    w = alpha * before
    return torch.bmm(w, color), w.sum(-1)


def render(means, scales, quats, opacities, colors, cam: Camera, background: torch.Tensor | None = None,
           memory_mb: float = 256.0) -> tuple[torch.Tensor, torch.Tensor, Projected]:
    """Image [H, W, C] and coverage (alpha) [H, W]; also the screen-space Gaussians (their mean2d keeps its
    gradient for densification)."""
    H, W = cam.height, cam.width
    C = colors.shape[1]
    proj = project(means, scales, quats, opacities, colors, cam)
    if proj.mean2d.requires_grad:
        proj.mean2d.retain_grad()
    image = colors.new_zeros(H, W, C)
    cover = colors.new_zeros(H, W)
    ty_n, tx_n = math.ceil(H / TILE), math.ceil(W / TILE)
    if len(proj.index):
        m2 = proj.mean2d.detach()
        r = proj.radius
        x0 = ((m2[:, 0] - r) / TILE).floor().clamp(0, tx_n).long()
        x1 = ((m2[:, 0] + r) / TILE).floor().clamp(-1, tx_n - 1).long() + 1
        y0 = ((m2[:, 1] - r) / TILE).floor().clamp(0, ty_n).long()
        y1 = ((m2[:, 1] + r) / TILE).floor().clamp(-1, ty_n - 1).long() + 1
        nx, ny = (x1 - x0).clamp_min(0), (y1 - y0).clamp_min(0)
        counts = nx * ny
        gid = torch.repeat_interleave(torch.arange(len(counts)), counts)
        if len(gid):
            first = torch.cumsum(counts, 0) - counts
            local = torch.arange(len(gid)) - first[gid]
            tile = (y0[gid] + local // nx[gid]) * tx_n + x0[gid] + local % nx[gid]
            order = torch.argsort(proj.depth.detach()[gid], stable=True)  # depth first, then tile (stable)
            order = order[torch.argsort(tile[order], stable=True)]
            gid, tile = gid[order], tile[order]
            per_tile = torch.bincount(tile, minlength=ty_n * tx_n)
            start = torch.cumsum(per_tile, 0) - per_tile
            slot = torch.arange(len(gid)) - start[tile]
            kmax = int(per_tile.max())
            table = torch.full((ty_n * tx_n, kmax), -1, dtype=torch.long)
            table[tile, slot] = gid
            _rasterize_tiles(proj, table, per_tile, image, cover, H, W, tx_n, memory_mb)
    if background is not None:
        image = image + (1 - cover)[..., None] * background.to(image)
    return image, cover, proj


def _rasterize_tiles(proj, table, per_tile, image, cover, H, W, tx_n, memory_mb):
    # tiles with similar list lengths go together, so a batch pads to its own longest list, not the image's
    busy = torch.nonzero(per_tile).squeeze(1)
    busy = busy[torch.argsort(per_tile[busy], descending=True, stable=True)]
    iy, ix = torch.meshgrid(torch.arange(TILE), torch.arange(TILE), indexing="ij")
    offs = torch.stack([ix.reshape(-1), iy.reshape(-1)], -1).to(proj.mean2d)  # [P, 2] (x, y)
    budget = memory_mb * 2 ** 20 / (16 * 4 * TILE * TILE)  # about 16 tensors of [tiles, P, K] live until backward
    s = 0
    while s < len(busy):
        k = int(per_tile[busy[s]])
        n = max(1, int(budget / k))
        tiles = busy[s:s + n]
        s += n
        idx = table[tiles, :k]  # [B, K]
        valid = idx >= 0
        safe = idx.clamp_min(0)
        origin = torch.stack([(tiles % tx_n) * TILE, (tiles // tx_n) * TILE], -1).to(offs)
        pix = origin[:, None, :] + offs[None]  # [B, P, 2]: pixel (x, y) is centred on integer coordinates, as in K
        mean = _take(proj.mean2d, safe)  # [B, K, 2]
        power = _power_of_tiles(pix, mean, _take(proj.conic, safe))  # [B, P, K]
        with torch.no_grad():  # the 3-sigma square: a cut, with no gradient
            m, r = mean.detach(), proj.radius[safe][:, None]
            inside = ((pix[:, :, None, 0] - m[:, None, :, 0]).abs() <= r) & \
                ((pix[:, :, None, 1] - m[:, None, :, 1]).abs() <= r)
        alpha = _alpha(power, inside, _take(proj.opacity, safe)[:, None], valid[:, None])
        rgb, acc = _composite(alpha, _take(proj.color, safe))
        ys = (pix[..., 1]).long()
        xs = (pix[..., 0]).long()
        ok = (ys < H) & (xs < W)
        image.index_put_((ys[ok], xs[ok]), rgb[ok])
        cover.index_put_((ys[ok], xs[ok]), acc[ok])


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x[idx] along the first axis. The same values as indexing, but its gradient is summed in a fixed order:
    indexing's backward adds the gradients of a repeated index (a Gaussian in many tiles, the padding's index 0)
    from several threads in whatever order they come, so a splat trained twice on several threads differed in its
    last digits. index_select's came out bitwise the same on 1, 2, 3 and 4 threads (and so did the whole training)."""
    return torch.index_select(x, 0, idx.reshape(-1)).reshape(idx.shape + x.shape[1:])


def render_reference(means, scales, quats, opacities, colors, cam: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """The same image by the definition: every pixel, every Gaussian in front of the camera, sorted by depth."""
    proj = project(means, scales, quats, opacities, colors, cam)
    order = torch.argsort(proj.depth, stable=True)
    H, W = cam.height, cam.width
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    pix = torch.stack([xs, ys], -1).reshape(-1, 2).to(proj.mean2d)
    m = proj.mean2d[order]
    dx, dy = pix[:, None, 0] - m[None, :, 0], pix[:, None, 1] - m[None, :, 1]  # [P, M]
    r = proj.radius[order][None]
    alpha = _alpha(_power(dx, dy, proj.conic[order][None]), (dx.abs() <= r) & (dy.abs() <= r),
                   proj.opacity[order][None], torch.ones_like(dx, dtype=torch.bool))
    rgb, acc = _composite(alpha[None], proj.color[order][None])
    rgb, acc = rgb[0], acc[0]
    return rgb.reshape(H, W, -1), acc.reshape(H, W)


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available()


def make_rasterizer(name: str = "auto"):
    """'torch' (this module, CPU), 'gsplat' (CUDA), or 'auto': gsplat where CUDA and gsplat are present."""
    if name == "auto":
        name = "gsplat" if gsplat_available() else "torch"
    if name == "torch":
        return "torch", render
    if name == "gsplat":
        if not gsplat_available():
            raise ValueError("rasterizer 'gsplat' needs CUDA and the gsplat package")
        return "gsplat", _gsplat_render
    raise ValueError(f"unknown rasterizer {name!r}; expected auto, torch or gsplat")


def _gsplat_render(means, scales, quats, opacities, colors, cam: Camera, background=None, memory_mb=0.0):
    """gsplat's CUDA rasteriser through the same call; its screen-space means, radii and depths come back as a
    Projected, so density control reads them as it reads ours. Written against gsplat's documented
    `rasterization` API; it has not run on a machine of this project (none has had CUDA)."""
    from gsplat import rasterization

    dev = torch.device("cuda")
    img, alpha, meta = rasterization(means.to(dev), quats.to(dev), scales.to(dev), opacities.to(dev),
                                     colors.to(dev), cam.pose[None].to(dev).float(), cam.K[None].to(dev).float(),
                                     cam.width, cam.height,
                                     backgrounds=None if background is None else background[None].to(dev))
    mean2d = meta["means2d"]
    if mean2d.requires_grad:
        mean2d.retain_grad()
    radii = meta["radii"][0]
    radius = radii.max(dim=-1).values if radii.dim() == 2 else radii  # per axis in newer gsplat
    proj = Projected(index=torch.arange(len(means)), mean2d=_Squeezed(mean2d), conic=None,
                     radius=radius.float().cpu(), depth=meta["depths"][0].cpu(), opacity=opacities, color=colors)
    return img[0].to(means.device), alpha[0, ..., 0].to(means.device), proj


class _Squeezed:
    """gsplat's means2d [1, N, 2] seen as [N, 2], with its gradient on the CPU, for density control."""

    def __init__(self, t):
        self.t = t

    @property
    def grad(self):
        return None if self.t.grad is None else self.t.grad[0].cpu()

    @property
    def requires_grad(self):
        return self.t.requires_grad
