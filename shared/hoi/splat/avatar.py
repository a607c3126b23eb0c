"""An animatable avatar of the human target: 3D Gaussians attached to the triangles of its body mesh (body/ of the
data contract), so that they move with the surface, trained on the target's completed frames.

Each Gaussian belongs to one triangle (i, j, k) of the mesh. Its position is barycentric plus an offset along the
triangle's normal, mean = b_i v_i + b_j v_j + b_k v_k + d n, and its rotation is a rotation in the triangle's local
frame R_f = [e1 e2 n] (e1 along v_j - v_i, n the unit normal, e2 = n x e1): rotation = R_f R_local. Scales are metric
and stay as trained; colour is view-independent (SH degree 0: a view-dependent colour would have to turn with every
triangle). Re-posing the mesh by a rigid motion moves every Gaussian exactly by it (tested).

Training keeps each Gaussian's position as (x, y, d): x, y in the plane of its triangle at the rest pose, measured
from v_i along e1 and e2, and d along n. That frame is an isometry of the rest pose, so 3DGS's density control
(gaussians.DensityControl: clone, split, prune) works on these local Gaussians unchanged; a split child stays on its
parent's triangle, and every position is clamped back onto its triangle after each step. Views, loss (L1 + 0.2 (1 -
SSIM) of the RGBA, crops around the amodal mask x1.2), optimiser and seeds are reconstruction.py's.

avatar.npz (write_avatar / read_avatar), one row per Gaussian unless noted:
    format          "hoi-avatar-1"
    rest_vertices   [V, 3] float32   the mesh at the rest pose (the first training frame, fitted to that frame: see
                                     fitted_body), camera frame
    faces           [F, 3] int64     the mesh's triangles
    face_id         [N] int64        the triangle each Gaussian is attached to
    barycentric     [N, 3] float64   its barycentric coordinates in that triangle (they sum to 1)
    normal_offset   [N] float32      d, along the triangle's unit normal (n = (v_j - v_i) x (v_k - v_i), normalised)
    rotation        [N, 4] float32   quaternion (w, x, y, z) in the triangle's frame [e1 e2 n], not normalised
    log_scale       [N, 3] float32   log of the scales along the Gaussian's own axes (metric, as the mesh)
    logit_opacity   [N] float32
    sh_dc           [N, 3] float32   colour = 0.5 + 0.28209479 sh_dc (as the 3DGS PLY's f_dc)
"""
from __future__ import annotations

import json
import os
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .gaussians import Gaussians
from .rasterizer import make_rasterizer
from .reconstruction import (
    ReconConfig,
    Stopped,
    _carry_optimizer,
    optimization,
    _seed,
    check_in_view,
    check_views,
    full_frame_camera,
    make_view,
    masked_scores,
    metric_box,
    rgba_loss,
    split_frames,
    write_video,
)

FORMAT = "hoi-avatar-1"


# -- the geometry of triangles -----------------------------------------------------------------------------------
def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions (w, x, y, z) [N, 4]: the rotation b, then a."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[N, 3, 3] rotations -> unit quaternions (w, x, y, z) [N, 4]; of the four closed forms, each row takes the one
    with the largest diagonal term, so none divides by a small number."""
    m = R
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    cands = torch.stack([
        torch.stack([1 + d0 + d1 + d2, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + d0 - d1 - d2, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - d0 + d1 - d2, m[:, 1, 2] + m[:, 2, 1]], -1),
        torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - d0 - d1 + d2], -1),
    ], 1)  # [N, 4 candidates, 4]
    pick = torch.stack([1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], -1).argmax(-1)
    q = cands[torch.arange(len(R)), pick]
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


@dataclass
class MeshFrame:
    """One pose of the mesh: its vertices and each triangle's corners, unit normal, frame [e1 e2 n] and its
    quaternion."""

    vertices: torch.Tensor  # [V, 3]
    corners: torch.Tensor  # [F, 3, 3]: v_i, v_j, v_k
    normal: torch.Tensor  # [F, 3]
    frame: torch.Tensor  # [F, 3, 3], columns e1, e2, n
    quat: torch.Tensor  # [F, 4]


def mesh_frame(vertices, faces: torch.Tensor) -> MeshFrame:
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
    c = v[faces]
    a, b = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
    n = torch.linalg.cross(a, b)
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
    e1 = a / a.norm(dim=1, keepdim=True).clamp_min(1e-12)
    e2 = torch.linalg.cross(n, e1)
    frame = torch.stack([e1, e2, n], -1)
    return MeshFrame(v, c, n, frame, rotmat_to_quat(frame))


@dataclass
class RestTriangles:
    """The rest pose's triangles in their own plane: v_i at (0, 0), v_j at (p1, 0), v_k at (p2x, p2y). They turn the
    in-plane position (x, y) of a Gaussian into barycentric coordinates and back."""

    p1: torch.Tensor  # [F]
    p2: torch.Tensor  # [F, 2]
    area: torch.Tensor  # [F]

    @classmethod
    def of(cls, rest: MeshFrame) -> "RestTriangles":
        a = rest.corners[:, 1] - rest.corners[:, 0]
        b = rest.corners[:, 2] - rest.corners[:, 0]
        p2 = torch.stack([(b * rest.frame[..., 0]).sum(1), (b * rest.frame[..., 1]).sum(1)], -1)
        p1 = a.norm(dim=1)
        return cls(p1, p2, 0.5 * (p1 * p2[:, 1]).abs())

    def barycentric(self, face_id: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """[N, 2] -> [N, 3]: xy = b_j (p1, 0) + b_k p2, b_i = 1 - b_j - b_k."""
        p1, p2 = self.p1[face_id].clamp_min(1e-12), self.p2[face_id]
        bk = xy[:, 1] / torch.where(p2[:, 1].abs() < 1e-12, torch.full_like(p2[:, 1], 1e-12), p2[:, 1])
        bj = (xy[:, 0] - bk * p2[:, 0]) / p1
        return torch.stack([1 - bj - bk, bj, bk], -1)

    def plane(self, face_id: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
        """[N, 3] barycentric -> [N, 2] in-plane position."""
        p2 = self.p2[face_id]
        return torch.stack([bary[:, 1] * self.p1[face_id] + bary[:, 2] * p2[:, 0], bary[:, 2] * p2[:, 1]], -1)


# -- the avatar ----------------------------------------------------------------------------------------------------
@dataclass
class Avatar:
    """Gaussians in triangle coordinates. `local.means` holds (x, y, d) per Gaussian (see the module's docstring);
    `local.quats` the rotation in its triangle's frame; the rest is as in any splat."""

    faces: torch.Tensor  # [F, 3] int64
    rest_vertices: torch.Tensor  # [V, 3]
    face_id: torch.Tensor  # [N] int64
    local: Gaussians

    def __len__(self) -> int:
        return len(self.local)

    def rest(self) -> RestTriangles:
        return RestTriangles.of(mesh_frame(self.rest_vertices, self.faces))

    def barycentric(self) -> torch.Tensor:
        return self.rest().barycentric(self.face_id, self.local.means[:, :2])


def _pose_local(local: Gaussians, face_id: torch.Tensor, rest: RestTriangles, mf: MeshFrame) -> Gaussians:
    """The local Gaussians on the mesh of pose mf, in its coordinates (differentiable in the local parameters)."""
    b = rest.barycentric(face_id, local.means[:, :2])
    c = mf.corners[face_id]  # [N, 3, 3]
    means = (b[:, :, None] * c).sum(1) + local.means[:, 2:3] * mf.normal[face_id]
    quats = quat_multiply(mf.quat[face_id], local.quats)
    return local.replace(means=means, quats=quats)


def pose(avatar: Avatar, vertices) -> Gaussians:
    """The avatar on the mesh `vertices` [V, 3] (same topology as its rest pose), as a splat in those coordinates
    (the camera frame, for body/ meshes): a standard Gaussians that files.write_ply / write_splat can write."""
    return _pose_local(avatar.local, avatar.face_id, avatar.rest(), mesh_frame(vertices, avatar.faces))


def _onto_triangles(means: torch.Tensor, face_id: torch.Tensor, rest: RestTriangles) -> None:
    """Clamp each in-plane position to its triangle (in place): negative barycentrics to zero, renormalised."""
    b = rest.barycentric(face_id, means[:, :2]).clamp_min(0)
    b = b / b.sum(1, keepdim=True).clamp_min(1e-12)
    means[:, :2] = rest.plane(face_id, b)


def init_avatar(faces: np.ndarray, rest_vertices: np.ndarray, n: int, generator: torch.Generator,
                color_view=None) -> Avatar:
    """n Gaussians sampled uniformly on the rest mesh's surface (on its plane, d = 0), isotropic, as large as the
    mean distance to their 3 nearest neighbours (Gaussians.from_points), coloured from `color_view` (a View of the
    rest frame) where they project into it, else grey."""
    faces_t = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    mf = mesh_frame(rest_vertices, faces_t)
    rest = RestTriangles.of(mf)
    if float(rest.area.sum()) <= 0:
        raise ValueError("the body mesh has no area: cannot place the avatar's Gaussians on it")
    face_id = torch.multinomial(rest.area / rest.area.sum(), n, replacement=True, generator=generator)
    r1, r2 = torch.rand(n, generator=generator), torch.rand(n, generator=generator)
    s = r1.sqrt()  # uniform on a triangle
    bary = torch.stack([1 - s, s * (1 - r2), s * r2], -1)
    world = (bary[:, :, None] * mf.corners[face_id]).sum(1)
    colors = None
    if color_view is not None:
        cam = color_view.cam
        uv = world @ cam.K.T
        u, v = (uv[:, 0] / uv[:, 2]).round().long(), (uv[:, 1] / uv[:, 2]).round().long()
        inside = (uv[:, 2] > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        colors = torch.full((n, 3), 0.5)
        px = color_view.rgba[v[inside], u[inside]]
        colors[inside] = torch.where(px[:, 3:4] > 0.5, px[:, :3] / px[:, 3:4].clamp_min(1e-6), 0.5).clamp(0, 1)
        colors = colors.numpy()
    g = Gaussians.from_points(world.numpy().astype(np.float64), colors, 0)
    local = torch.cat([rest.plane(face_id, bary), torch.zeros(n, 1)], 1)
    return Avatar(faces_t, torch.as_tensor(np.asarray(rest_vertices), dtype=torch.float32), face_id,
                  g.replace(means=local))


def train_avatar(views, vertices: list[np.ndarray], faces: np.ndarray, config: ReconConfig, name: str,
                 progress: Callable[[int, float], None] | None = None,
                 should_stop: Callable[[], bool] | None = None, camera_file: str = "camera.json",
                 body_file: str = "body/") -> tuple[Avatar, dict]:
    """Optimise an avatar on the views (View of reconstruction.py, camera frame: identity pose), views[i] showing
    the body mesh vertices[i]. The rest pose is views[0]'s. reconstruction.train's loop, with the Gaussians posed
    on the view's mesh before each render; `config.hull_points` is the initial count. camera_file and body_file
    name where K and the meshes came from, for the errors."""
    rast_name, rasterize = make_rasterizer(config.rasterizer)
    gen = torch.Generator().manual_seed(_seed(f"avatar:{name}"))
    rng = np.random.default_rng(_seed(f"avatar:{name}"))
    avatar = init_avatar(faces, vertices[0], config.hull_points, gen, views[0])
    frames = [mesh_frame(v, avatar.faces) for v in vertices]
    rest = RestTriangles.of(frames[0])
    check_in_view([(_pose_local(avatar.local, avatar.face_id, rest, f), v) for f, v in zip(frames, views)], name,
                  f"on the meshes of {body_file}",
                  f"are those meshes in other units or another frame than {camera_file}'s camera (OpenCV's: x right, "
                  "y down, z forward, the mesh in front of the camera at z > 0), e.g. with z negated, as in OpenGL's?")
    params, opt, density = optimization(avatar.local.tensors(), frames[0].vertices.numpy(), config)
    face_id = avatar.face_id
    until = int(config.densify_until * config.iterations)
    started, losses = time.perf_counter(), []
    for it in range(config.iterations):
        if should_stop is not None and should_stop():
            raise Stopped(f"{name}: stopped at iteration {it} of {config.iterations}")
        i = int(rng.integers(len(views)))
        view = views[i]
        cur = Gaussians(**params, degree=0)
        rgb, alpha, proj = _pose_local(cur, face_id, rest, frames[i]).render(view.cam, rasterize, 0)
        loss = rgba_loss(torch.cat([rgb, alpha[..., None]], -1), view.rgba, config.lambda_ssim)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        density.observe(len(cur), proj, view.cam.width)
        opt.step()
        with torch.no_grad():
            _onto_triangles(params["means"], face_id, rest)
        losses.append(float(loss.detach()))
        if config.densify_from <= it < until and (it + 1) % config.densify_every == 0:
            with torch.no_grad():
                new, origin, _ = density.step(Gaussians(**{k: v.detach() for k, v in params.items()}, degree=0), gen,
                                              name)
            params = _carry_optimizer(opt, new, origin)
            face_id = face_id[origin]  # a clone or a split child stays on its parent's triangle
            with torch.no_grad():
                _onto_triangles(params["means"], face_id, rest)
        if progress is not None:
            progress(it, float(loss.detach()))  # float() of a tensor that needs grad warns on every run
    seconds = time.perf_counter() - started
    out = Avatar(avatar.faces, avatar.rest_vertices, face_id,
                 Gaussians(**{k: v.detach() for k, v in params.items()}, degree=0))
    stats = {"kind": "avatar", "iterations": config.iterations, "gaussians": len(out),
             "train_seconds": round(seconds, 2), "iterations_per_second": round(config.iterations / seconds, 2),
             "first_loss": float(np.mean(losses[:20])), "final_loss": float(np.mean(losses[-50:])),
             "rasterizer": rast_name, "views": [v.t for v in views], "config": asdict(config)}
    return out, stats


# -- the file ------------------------------------------------------------------------------------------------------
def write_avatar(avatar: Avatar, path: str | Path) -> None:
    """avatar.npz as the module's docstring describes it."""
    g = avatar.local
    f32 = lambda t: t.detach().cpu().numpy().astype(np.float32)
    bary = avatar.barycentric().double()
    with open(path, "wb") as fh:
        np.savez(fh, format=np.array(FORMAT), rest_vertices=f32(avatar.rest_vertices),
                 faces=avatar.faces.numpy().astype(np.int64), face_id=avatar.face_id.numpy().astype(np.int64),
                 barycentric=bary.numpy(), normal_offset=f32(g.means[:, 2]), rotation=f32(g.quats),
                 log_scale=f32(g.log_scales), logit_opacity=f32(g.logit_opacity), sh_dc=f32(g.sh_dc))


def read_avatar(path: str | Path) -> Avatar:
    from ..errors import InputError

    path = Path(path)
    if path.is_file() and not zipfile.is_zipfile(path):  # np.load takes any other bytes for a pickle, and says so
        raise InputError(f"{path}: not an avatar file (an .npz is a zip archive; this is not one)")
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except Exception as e:  # not a zip, truncated, pickled objects refused
        raise InputError(f"{path}: cannot read avatar ({type(e).__name__}: {e})") from None
    if str(a.get("format", "")) != FORMAT:
        raise InputError(f"{path}: not an avatar file (field 'format' is not {FORMAT!r})")
    n = len(a.get("face_id", []))
    shapes = {"barycentric": (n, 3), "normal_offset": (n,), "rotation": (n, 4), "log_scale": (n, 3),
              "logit_opacity": (n,), "sh_dc": (n, 3)}
    for k, shape in shapes.items():
        if k not in a or a[k].shape != shape or not np.isfinite(a[k]).all():
            raise InputError(f"{path}: field {k!r} missing, not of shape {shape}, or not finite")
    if n == 0:
        raise InputError(f"{path}: an avatar of no Gaussians")
    faces, rest_v = a["faces"].astype(np.int64), a["rest_vertices"]
    if not np.isfinite(rest_v).all():
        raise InputError(f"{path}: field 'rest_vertices' is not finite")
    if faces.ndim != 2 or faces.shape[1] != 3 or rest_v.ndim != 2 or rest_v.shape[1] != 3 or \
            faces.min(initial=0) < 0 or faces.max(initial=0) >= len(rest_v) or \
            a["face_id"].min(initial=0) < 0 or a["face_id"].max(initial=0) >= len(faces):
        raise InputError(f"{path}: faces, rest_vertices and face_id do not fit together")
    t = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)
    faces_t = torch.as_tensor(faces)
    face_id = torch.as_tensor(a["face_id"].astype(np.int64))
    rest = RestTriangles.of(mesh_frame(rest_v, faces_t))
    xy = rest.plane(face_id, t(a["barycentric"]))
    local = Gaussians(means=torch.cat([xy, t(a["normal_offset"])[:, None]], 1), log_scales=t(a["log_scale"]),
                      quats=t(a["rotation"]), logit_opacity=t(a["logit_opacity"]), sh_dc=t(a["sh_dc"]),
                      sh_rest=torch.zeros(n, 0, 3), degree=0)
    return Avatar(faces_t, t(rest_v), face_id, local)


# -- rendering ---------------------------------------------------------------------------------------------------
def render_scene(splats: list[tuple[Gaussians, np.ndarray]], K: np.ndarray, size: tuple[int, int],
                 rasterizer: str = "auto") -> np.ndarray:
    """Several splats in one image, each with its camera-from-splat pose: colours are evaluated in each splat's own
    frame (so view-dependent SH stays right), then all are moved to the camera frame and rasterised together, so
    each hides the other where it is in front. RGBA uint8, colour premultiplied."""
    _, rasterize = make_rasterizer(rasterizer)
    h, w = size
    parts = []
    with torch.no_grad():
        for g, p in splats:
            cam = full_frame_camera(K, p, h, w)
            R, tr = cam.pose[:3, :3], cam.pose[:3, 3]
            parts.append((g.means @ R.T + tr, torch.exp(g.log_scales),
                          quat_multiply(rotmat_to_quat(R[None]).expand(len(g), 4), g.quats),
                          torch.sigmoid(g.logit_opacity), g.colors(cam)))
        cat = [torch.cat(x) for x in zip(*parts)]
        rgb, alpha, _ = rasterize(*cat, full_frame_camera(K, np.eye(4), h, w))
    return (torch.cat([rgb, alpha[..., None]], -1).clamp(0, 1).numpy() * 255).round().astype(np.uint8)


def render_avatar_video(avatar: Avatar, body, K: np.ndarray, size: tuple[int, int], out: Path, fps: float,
                        obj: Gaussians | None = None, obj_poses: np.ndarray | None = None,
                        rasterizer: str = "auto", progress: bool = False) -> int:
    """The avatar along the meshes of `body` (a hoi.body.Body, or a FittedBody), with the object splat `obj` moved by `obj_poses`
    (camera-from-object, one per body frame) in the same scene when given; to a video. Returns the frame count."""
    it = range(body.n_frames)
    if progress:
        from ..progress import bar

        it = bar(it, unit="frame", desc="rendering")
    frames = []
    for t in it:
        splats = [(pose(avatar, body.vertices(t)), np.eye(4))]
        if obj is not None:
            splats.append((obj, obj_poses[t]))
        frames.append(render_scene(splats, K, size, rasterizer))
    write_video(frames, out, fps)
    return len(frames)


def evaluate_avatar(avatar: Avatar, frames: list[int], K: np.ndarray, vertices: Callable[[int], np.ndarray],
                    reference: Callable[[int], tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
                    rasterizer: str = "auto", box=metric_box) -> dict:
    """PSNR-M / SSIM-M of the avatar posed on each frame's mesh, rendered at full frame, against reference(t) =
    (rgb, mask), inside box(mask) (reconstruction.masked_scores): reconstruction.evaluate for a posed avatar."""
    rows = []
    for t in frames:
        rgb, mask = reference(t)
        if not mask.any():
            continue
        pred = render_scene([(pose(avatar, vertices(t)), np.eye(4))], K, size, rasterizer)[..., :3]
        rows.append(masked_scores(pred, (rgb * mask[..., None]).astype(np.uint8), mask, box))
    if not rows:
        return {"frames": 0}
    return {"frames": len(rows), "psnr_m": float(np.mean([r["psnr_m"] for r in rows])),
            "ssim_m": float(np.mean([r["ssim_m"] for r in rows]))}


# -- one sequence, end to end ------------------------------------------------------------------------------------
def avatar_views(frames: Callable[[int], np.ndarray], train_t: list[int], K: np.ndarray, body, crop: int):
    """Training views of the frames whose target shows (View, its mesh's vertices)."""
    views, verts = [], []
    for t in train_t:
        v = make_view(t, frames(t), K, np.eye(4), crop)
        if v is not None:
            views.append(v)
            verts.append(body.vertices(t))
    return views, verts


def fitted_body(body, K: np.ndarray, frames: Callable[[int], np.ndarray]):
    """The meshes an avatar is trained on, posed along and scored with: each frame's mesh moved onto that completed
    frame's alpha (amodal.deformable.FittedBody). An estimator's mesh is a few % off the person in the image; trained
    on the raw meshes, the avatar learns the person smeared over that offset (on the synthetic person, its held-out
    frames scored 19.1 dB PSNR-M raw against 22.5 fitted: BENCHMARKS.md, session 8)."""
    from ..amodal.deformable import FittedBody

    return FittedBody(body, K, lambda t: frames(t)[..., 3] > 127)


def reconstruct_avatar(frames: Callable[[int], np.ndarray], body, K: np.ndarray, fps: float, name: str,
                       cfg: ReconConfig, size: tuple[int, int],
                       reference: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                       train_t: list[int] | None = None, held: list[int] | None = None, progress: bool = False,
                       should_stop: Callable[[], bool] | None = None, camera_file: str = "camera.json",
                       body_file: str = "body/") -> tuple[Avatar, dict]:
    """Train the avatar on the completed RGBA frames `frames(t)` (training frames as reconstruction.split_frames
    samples them, unless given) and score it on the held-out frames against reference(t) (ground truth where there
    is some, else the completed frames). body: the person's meshes, as fitted_body gives them for these frames."""
    if train_t is None or held is None:
        train_t, held = split_frames(body.n_frames, fps, cfg)
    views, verts = avatar_views(frames, train_t, K, body, cfg.crop)
    check_views(views, name)
    bar = None
    if progress:
        from ..progress import bar as progress_bar

        bar = progress_bar(total=cfg.iterations, unit="it", desc="avatar")
    avatar, stats = train_avatar(views, verts, body.faces, cfg, name, (lambda it, loss: bar.update(1)) if bar else None,
                                 should_stop, camera_file, body_file)
    if bar is not None:
        bar.close()
    ref = reference or (lambda t: (frames(t)[..., :3], frames(t)[..., 3] > 0))
    stats["held_out"] = evaluate_avatar(avatar, held, K, body.vertices, ref, size, cfg.rasterizer)
    stats["reference"] = "ground truth" if reference is not None else "completed frames"
    stats["rest_frame"] = views[0].t
    return avatar, stats


def wants_avatar(input_dir: str | Path) -> bool:
    """Whether `hoi run --reconstruct` makes an avatar of this input: it has body/ (the single-target layout's
    body/ is its target's)."""
    from ..body import find_body

    return find_body(Path(input_dir)) is not None


def reconstruct_avatar_output(input_dir: str | Path, out: str | Path, cfg: ReconConfig,
                              progress: bool = False) -> dict:
    """`hoi run --reconstruct` of a human target with body/: avatar.npz, the splat posed at the rest frame
    (avatar.ply, avatar.splat), avatar.mp4 (the avatar along the sequence's own poses) and reconstruction.json in
    `out`, each written whole then renamed; the manifest gains a reconstruction section. K comes from camera.json."""
    from functools import partial

    from ..contract import camera_file, load_sequence, read_completed

    seq = load_sequence(input_dir, check_masks=False)
    out = Path(out)
    if seq.camera is None:
        raise ValueError(f"{seq.root}: the avatar needs camera.json for the intrinsics K (body/ is in the camera "
                         f"frame)")

    completed = partial(read_completed, out / "completed")

    reference = (lambda t: (seq.gt_target_rgb(t), seq.gt_amodal(t))) if seq.has_ground_truth() else None
    size = (seq.height, seq.width)
    body = fitted_body(seq.body, seq.camera.K, completed)
    avatar, stats = reconstruct_avatar(completed, body, seq.camera.K, seq.fps, seq.name, cfg, size, reference,
                                       progress=progress, camera_file=str(seq.root / camera_file(seq.target)),
                                       body_file=str(seq.body.source))
    stats["outputs"] = write_avatar_outputs(avatar, stats, body, seq.camera.K, size, seq.fps, out, cfg.rasterizer)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["reconstruction"] = {k: stats[k] for k in ("kind", "gaussians", "iterations", "train_seconds",
                                                        "rasterizer", "held_out", "reference", "rest_frame")}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return stats


AVATAR_FILES = {"avatar.npz": "application/octet-stream", "avatar.ply": "application/octet-stream",
                "avatar.splat": "application/octet-stream", "avatar.mp4": "video/mp4",
                "reconstruction.json": "application/json"}


def write_avatar_outputs(avatar: Avatar, stats: dict, body, K: np.ndarray, size: tuple[int, int], fps: float,
                         out: Path, rasterizer: str) -> list[str]:
    """AVATAR_FILES into `out`, each written whole then renamed: the avatar, its splat posed at the rest frame, the
    avatar along the clip's own poses, and the stats."""
    from .files import write_ply, write_splat

    posed = pose(avatar, body.vertices(stats["rest_frame"]))
    files = {"avatar.npz": lambda p: write_avatar(avatar, p), "avatar.ply": lambda p: write_ply(posed, p),
             "avatar.splat": lambda p: write_splat(posed, p),
             "avatar.mp4": lambda p: render_avatar_video(avatar, body, K, size, p, min(fps, 12.0),
                                                         rasterizer=rasterizer),
             "reconstruction.json": lambda p: p.write_text(json.dumps(stats, indent=2))}
    for name, write in files.items():
        part = out / f".{name}.part{Path(name).suffix}"
        write(part)
        os.replace(part, out / name)
    return list(files)


def render_avatar_command(path: Path, body_path, camera, obj, out: Path, size: tuple[int, int] | None, fps: float,
                          frame: int = 0, progress: bool = False) -> str:
    """`hoi render AVATAR --body B --camera camera.json [--object SPLAT --poses camera.json] --out OUT`: the avatar
    re-animated along the meshes of B to a video, or, with OUT a .ply / .splat, posed on mesh `frame`. camera: the
    contract.Camera whose K renders it; obj: (Gaussians, contract.Camera of its poses) or None. Returns what was
    written, in words."""
    from ..body import load_body
    from ..errors import InputError
    from .files import write_ply, write_splat

    avatar = read_avatar(path)
    if body_path is None:
        raise InputError("an avatar is posed on meshes: give --body body/ or body.npz")
    body = load_body(body_path)
    if body.n_vertices != len(avatar.rest_vertices) or not np.array_equal(body.faces, avatar.faces.numpy()):
        raise InputError(f"{body.source}: its meshes ({body.n_vertices} vertices, {len(body.faces)} faces) are not "
                         f"the avatar's topology ({len(avatar.rest_vertices)} vertices, {len(avatar.faces)} faces)")
    if out.suffix.lower() in (".ply", ".splat"):
        if not 0 <= frame < body.n_frames:
            raise InputError(f"--frame {frame}: {body.source} has meshes 0..{body.n_frames - 1}")
        posed = pose(avatar, body.vertices(frame))
        (write_splat if out.suffix.lower() == ".splat" else write_ply)(posed, out)
        return f"{path.name} posed on mesh {frame} of {body.source.name}: {len(posed)} Gaussians -> {out}"
    if camera is None:
        raise InputError("rendering an avatar needs the intrinsics: give --camera camera.json (or --poses)")
    g_obj = poses = None
    if obj is not None:
        g_obj, obj_cam = obj
        poses = obj_cam.poses
        if len(poses) != body.n_frames:
            raise InputError(f"--poses: {len(poses)} object poses for the {body.n_frames} meshes of {body.source}; "
                             f"one pose per mesh")
    K = camera.K
    h, w = size or (int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1)))
    n = render_avatar_video(avatar, body, K, (h, w), out, fps, g_obj, poses, progress=progress)
    return f"{n} frames of {path.name}{' with the object' if obj is not None else ''} -> {out}"
