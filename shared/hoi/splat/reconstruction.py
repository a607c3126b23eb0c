"""3D Gaussian splatting of the completed target: views from the completed frames, training, evaluation, videos.

Views: frames sampled at `sample_fps` (1 by default), each cropped to a square around its amodal mask (x1.2) and
resampled to `crop` pixels, with the intrinsics moved and scaled to match; the pose is camera-from-object from
camera.json. Training: Gaussians initialised from points/ (else inside the visual hull of the amodal masks),
optimised with Adam on L1 + 0.2 (1 - SSIM) of the RGBA (alpha supervises coverage), with adaptive density control.
Seeds come from the sequence name, so a rerun gives the same splat, on any number of torch threads (the held-out
scores and losses it reports may differ in their last digits: torch splits a large float32 sum by thread).
"""
from __future__ import annotations

import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .gaussians import DensityControl, Gaussians
from .rasterizer import Camera, make_rasterizer, project


@dataclass
class ReconConfig:
    sample_fps: float = 1.0  # training views per second of video
    min_views: int = 15  # a short clip is sampled more densely than sample_fps, to this many views (or half its frames)
    max_views: int = 47
    crop: int = 128  # side of the square training crops
    iterations: int = 1000
    sh_degree: int = 1
    lambda_ssim: float = 0.2
    densify_from: int = 100
    densify_every: int = 100
    densify_until: float = 0.6  # share of the iterations
    grad_threshold: float = 0.0002
    hull_points: int = 4000
    max_gaussians: int = 8000  # CPU time grows with the count; a 128-pixel target needs no more
    rasterizer: str = "auto"
    lr: dict = field(default_factory=lambda: {"means": 1.6e-4, "log_scales": 5e-3, "quats": 1e-3,
                                              "logit_opacity": 5e-2, "sh_dc": 2.5e-3, "sh_rest": 1.25e-4})


@dataclass
class View:
    t: int
    rgba: torch.Tensor  # [S, S, 4] float in 0..1, RGB premultiplied (zero outside the target)
    cam: Camera


def crop_box(mask: np.ndarray, enlarge: float = 1.2) -> tuple[float, float, float] | None:
    """(x0, y0, side) of the square around the mask's bounding box, enlarged."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
    side = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1) * enlarge
    return cx - side / 2, cy - side / 2, side


def make_view(t: int, rgba: np.ndarray, K: np.ndarray, pose: np.ndarray, size: int,
              box: tuple[float, float, float] | None = None) -> View | None:
    """Crop an RGBA frame around its alpha and resample it to size x size; K follows the crop: u' = s (u - x0)."""
    box = box or crop_box(rgba[..., 3] > 0)
    if box is None:
        return None
    x0, y0, side = box
    s = size / side
    A = np.array([[s, 0, -s * x0], [0, s, -s * y0]])
    img = rgba.astype(np.float32) / 255.0
    img[..., :3] *= img[..., 3:4]  # premultiplied, so resampling doesn't bleed the outside in
    out = cv2.warpAffine(img, A, (size, size), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    Kc = np.array([[s * K[0, 0], 0, s * (K[0, 2] - x0)], [0, s * K[1, 1], s * (K[1, 2] - y0)], [0, 0, 1]])
    cam = Camera(torch.tensor(Kc, dtype=torch.float32), torch.tensor(pose, dtype=torch.float32), size, size)
    return View(t, torch.from_numpy(out), cam)


def sample_frames(n_frames: int, fps: float, sample_fps: float, max_views: int, min_views: int = 0) -> list[int]:
    step = max(1, int(round(fps / sample_fps))) if sample_fps > 0 else 1
    frames = list(range(0, n_frames, step))
    floor = min(min_views, n_frames // 2)
    if len(frames) < floor:  # every other frame at most, so that held-out frames remain
        frames = sorted({int(v) for v in np.linspace(0, n_frames - 1, floor).round()})
    if len(frames) > max_views:
        frames = [frames[i] for i in np.linspace(0, len(frames) - 1, max_views).round().astype(int)]
    return frames


def ssim(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of images [H, W, C] (11x11 Gaussian window, sigma 1.5)."""
    g = torch.exp(-((torch.arange(11, dtype=a.dtype) - 5) ** 2) / (2 * 1.5 ** 2))
    g = g / g.sum()
    w = (g[:, None] * g[None, :])[None, None].repeat(a.shape[2], 1, 1, 1)
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    conv = lambda z: F.conv2d(z, w, padding=5, groups=a.shape[2])
    mx, my = conv(x), conv(y)
    sxx, syy, sxy = conv(x * x) - mx * mx, conv(y * y) - my * my, conv(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return (((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))).mean()


def rgba_loss(pred: torch.Tensor, target: torch.Tensor, lambda_ssim: float) -> torch.Tensor:
    """The training loss of a view: L1 + lambda (1 - SSIM) of the RGBA (alpha supervises coverage)."""
    return (pred - target).abs().mean() + lambda_ssim * (1 - ssim(pred, target))


def visual_hull(views: list[View], n: int, generator: torch.Generator) -> np.ndarray:
    """Points inside every view's silhouette, sampled in a box around the object origin sized from the crops."""
    depth = np.median([float(v.cam.pose[2, 3]) for v in views])
    half = max(0.5 * v.cam.height / float(v.cam.K[0, 0]) for v in views) * depth
    found = []
    for _ in range(50):
        p = (torch.rand(20 * n, 3, generator=generator) * 2 - 1) * half
        ok = torch.ones(len(p), dtype=torch.bool)
        for v in views:
            pc = p @ v.cam.pose[:3, :3].T + v.cam.pose[:3, 3]
            uv = pc[:, :2] / pc[:, 2:3] * torch.stack([v.cam.K[0, 0], v.cam.K[1, 1]]) + v.cam.K[:2, 2]
            u, w_ = uv[:, 0].round().long(), uv[:, 1].round().long()
            inside = (pc[:, 2] > 0) & (u >= 0) & (u < v.cam.width) & (w_ >= 0) & (w_ < v.cam.height)
            hit = torch.zeros_like(inside)
            hit[inside] = v.rgba[w_[inside], u[inside], 3] > 0.5
            ok &= hit
        found.append(p[ok])
        if sum(len(f) for f in found) >= n:
            break
    pts = torch.cat(found)[:n].numpy()
    if len(pts) < 10:
        raise ValueError("the amodal masks and camera poses share no volume: cannot initialise the splat (are "
                         "camera.json's poses in another convention, such as OpenGL's (y up, z backward) instead of "
                         "OpenCV's camera-from-object (y down, z forward)?)")
    return pts


def gaussians_in_view(g: Gaussians, cam: Camera) -> int:
    """How many of g's Gaussians the rasteriser draws into cam's image: in front of the camera, with their 3-sigma
    square meeting the image."""
    with torch.no_grad():
        p = project(g.means, torch.exp(g.log_scales), g.quats, torch.sigmoid(g.logit_opacity), g.sh_dc, cam)
    x, y, r = p.mean2d[:, 0], p.mean2d[:, 1], p.radius
    return int(((x + r >= 0) & (x - r <= cam.width - 1) & (y + r >= 0) & (y - r <= cam.height - 1)).sum())


def check_in_view(posed: list[tuple[Gaussians, View]], name: str, start: str, causes: str) -> None:
    """Every training view shows some of the Gaussians that training starts from (each posed for its view): a view
    that shows none renders an image that depends on no parameter, and torch's backward refuses its loss with a
    message that names no input. `start` says where the Gaussians came from, `causes` what to check."""
    missed = [v.t for g, v in posed if gaussians_in_view(g, v.cam) == 0]
    if not missed:
        return
    where = (f"any of its {len(posed)} training views" if len(missed) == len(posed)
             else f"the training view(s) of frame(s) {missed} (of {len(posed)} views)")
    raise ValueError(f"{name}: none of the {len(posed[0][0])} Gaussians that training starts from ({start}) lands "
                     f"in {where}; {causes}")


def _seed(name: str) -> int:
    return zlib.crc32(f"recon:{name}".encode())


def train(views: list[View], config: ReconConfig, name: str, points: np.ndarray | None = None,
          progress: Callable[[int, float], None] | None = None,
          should_stop: Callable[[], bool] | None = None, camera_file: str = "camera.json",
          points_file: str = "points/") -> tuple[Gaussians, dict]:
    """Optimise a splat on the views; returns it and the training statistics. `should_stop` is asked before every
    iteration (a cancelled job): when it says so, Stopped is raised. camera_file and points_file name where the
    views' poses and `points` came from, for the errors."""
    rast_name, rasterize = make_rasterizer(config.rasterizer)
    gen = torch.Generator().manual_seed(_seed(name))
    rng = np.random.default_rng(_seed(name))
    if points is None or len(points) == 0:
        points = visual_hull(views, config.hull_points, gen)
        start = "the amodal masks' visual hull"
    else:
        # a cloud of 1 to 3 points spans no volume: it gives the splat neither a shape nor a size, and the density
        # control's thresholds scale with its extent (zero for one point: every Gaussian would be pruned at the
        # first step). Starting from the visual hull instead would quietly ignore an input that was given, so it
        # is refused; without points/ the hull is used
        if len(points) < 4:
            raise ValueError(f"{points_file}: {len(points)} point(s); the splat starts from this point cloud and "
                             "needs at least 4 (or leave points/ out to start inside the amodal masks' visual hull)")
        if len(points) > config.hull_points:
            points = points[rng.choice(len(points), config.hull_points, replace=False)]
        start = points_file
    g = Gaussians.from_points(points, None, config.sh_degree)
    check_in_view([(g, v) for v in views], name, start,
                  f"are {camera_file}'s poses in another convention, such as OpenGL's (y up, z backward) instead of "
                  f"OpenCV's camera-from-object (y down, z forward)? or {points_file} in other units or another "
                  "frame than those poses?")
    params, opt, density = optimization(g.tensors(), points, config)
    until = int(config.densify_until * config.iterations)
    started, losses = time.perf_counter(), []
    for it in range(config.iterations):
        if should_stop is not None and should_stop():
            raise Stopped(f"{name}: stopped at iteration {it} of {config.iterations}")
        view = views[int(rng.integers(len(views)))]
        # SH degree grows with training, as in 3DGS: colour first, view dependence later
        degree = min(config.sh_degree, it // 500)
        cur = Gaussians(**params, degree=config.sh_degree)
        rgb, alpha, proj = cur.render(view.cam, rasterize, degree)
        pred = torch.cat([rgb, alpha[..., None]], -1)
        loss = rgba_loss(pred, view.rgba, config.lambda_ssim)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        density.observe(len(cur), proj, view.cam.width)
        opt.step()
        losses.append(float(loss.detach()))
        if config.densify_from <= it < until and (it + 1) % config.densify_every == 0:
            with torch.no_grad():
                new, origin, _ = density.step(Gaussians(**{k: v.detach() for k, v in params.items()},
                                                        degree=config.sh_degree), gen, name)
            params = _carry_optimizer(opt, new, origin)
        if progress is not None:
            progress(it, float(loss.detach()))  # float() of a tensor that needs grad warns on every run
    seconds = time.perf_counter() - started
    stats = {"iterations": config.iterations, "gaussians": len(params["means"]), "train_seconds": round(seconds, 2),
             "iterations_per_second": round(config.iterations / seconds, 2), "final_loss": float(np.mean(losses[-50:])),
             "rasterizer": rast_name, "views": [v.t for v in views], "config": asdict(config)}
    return Gaussians(**{k: v.detach() for k, v in params.items()}, degree=config.sh_degree), stats


def optimization(tensors: dict[str, torch.Tensor], points: np.ndarray, config: ReconConfig):
    """(params, Adam, density control) of a training from `tensors`, scaled to the size of `points`: the means'
    learning rate and the density control's thresholds follow the extent of the scene."""
    extent = float(np.linalg.norm(points - points.mean(0), axis=1).max())
    density = DensityControl(extent, config.grad_threshold, max_count=config.max_gaussians)
    params = {k: v.clone().requires_grad_(True) for k, v in tensors.items()}
    lrs = {**config.lr, "means": config.lr["means"] * max(extent, 1e-3)}
    opt = torch.optim.Adam([{"params": [params[k]], "lr": lrs[k], "name": k} for k in params], eps=1e-15)
    return params, opt, density


def _carry_optimizer(opt, new: Gaussians, origin: torch.Tensor) -> dict:
    """Swap the optimised tensors for the densified ones; Adam's moments follow each Gaussian (new ones inherit
    their parent's), so densification doesn't restart the optimiser."""
    out = {}
    for group in opt.param_groups:
        old = group["params"][0]
        fresh = getattr(new, group["name"]).clone().requires_grad_(True)
        state = opt.state.pop(old, None)
        if state:
            state = {k: (v[origin].clone() if torch.is_tensor(v) and v.dim() and v.shape[0] == old.shape[0] else v)
                     for k, v in state.items()}
            opt.state[fresh] = state
        group["params"][0] = fresh
        out[group["name"]] = fresh
    return out


def render_view(g: Gaussians, cam: Camera, rasterizer: str = "auto") -> np.ndarray:
    """RGBA uint8 of the splat seen by cam (colour premultiplied, over transparent)."""
    _, rasterize = make_rasterizer(rasterizer)
    with torch.no_grad():
        rgb, alpha, _ = g.render(cam, rasterize)
    return (torch.cat([rgb, alpha[..., None]], -1).clamp(0, 1).numpy() * 255).round().astype(np.uint8)


def metric_box(mask: np.ndarray, enlarge: float = 1.2) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) where PSNR-M and SSIM-M are taken, as the paper does: the mask's axis-aligned tight box
    scaled x`enlarge` about its centre (pixel-edge coordinates, clipped to the image). Not a square: on an elongated
    target a square would add mostly black background, which both images share, and inflate the scores."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    cy, cx = (ys.min() + ys.max() + 1) / 2, (xs.min() + xs.max() + 1) / 2
    hy, hx = (ys.max() - ys.min() + 1) * enlarge / 2, (xs.max() - xs.min() + 1) * enlarge / 2
    return (max(0, int(np.floor(cy - hy))), min(h, int(np.ceil(cy + hy))),
            max(0, int(np.floor(cx - hx))), min(w, int(np.ceil(cx + hx))))


def square_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The square of side 1.2 max(w, h) that PSNR-M / SSIM-M used before they took the paper's box (`metric_box`),
    kept only so that `hoi bench recon` can put the two side by side."""
    x0, y0, side = crop_box(mask)
    h, w = mask.shape
    return (int(max(0, np.floor(y0))), int(min(h, np.ceil(y0 + side))),
            int(max(0, np.floor(x0))), int(min(w, np.ceil(x0 + side))))


def masked_scores(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray, box=metric_box) -> dict:
    """PSNR-M and SSIM-M inside box(mask) (images RGB uint8); the paper's box by default."""
    y0, y1, x0, x1 = box(mask)
    a = pred[y0:y1, x0:x1].astype(np.float64) / 255
    b = ref[y0:y1, x0:x1].astype(np.float64) / 255
    mse = float(((a - b) ** 2).mean())
    return {"psnr_m": 10 * np.log10(1 / max(mse, 1e-10)),
            "ssim_m": float(ssim(torch.from_numpy(a).float(), torch.from_numpy(b).float()))}


def full_frame_camera(K: np.ndarray, pose: np.ndarray, height: int, width: int) -> Camera:
    return Camera(torch.tensor(K, dtype=torch.float32), torch.tensor(pose, dtype=torch.float32), height, width)


def orbit_poses(pose: np.ndarray, n: int = 36) -> list[np.ndarray]:
    """A turntable: the object turned about its own vertical axis in front of the camera of `pose`."""
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c, s = np.cos(a), np.sin(a)
        spin = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1]])
        out.append(pose @ spin)
    return out


def write_video(frames: list[np.ndarray], path: str | Path, fps: float) -> None:
    """RGBA frames over a grey checkerboard into an mp4 (the same preview style as completed.mp4)."""
    from ..contract import check_video, preview_frame

    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w + w % 2, h + h % 2))  # preview_frame's
    if not vw.isOpened():
        raise OSError(f"{path}: OpenCV cannot write an mp4 video there ({w}x{h} at {fps:g} frames/s)")
    try:
        for f in frames:
            rgba = f.copy()
            a = rgba[..., 3:4].astype(np.float32) / 255
            rgba[..., :3] = np.where(a > 0, rgba[..., :3] / np.maximum(a, 1e-6), 0).clip(0, 255).astype(np.uint8)
            vw.write(preview_frame(rgba))
    finally:
        vw.release()
    check_video(path, len(frames))


# -- one sequence, end to end ------------------------------------------------------------------------------------
def recon_config(d: dict | None) -> ReconConfig:
    d = dict(d or {})
    unknown = set(d) - set(ReconConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown reconstruction field(s): {sorted(unknown)}")
    defaults = ReconConfig()
    for name, value in d.items():  # each of its default's type: a JSON file can hold anything
        kind = type(getattr(defaults, name))
        if kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind is float:  # Python's JSON reader takes NaN and Infinity
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value))
        else:
            ok = isinstance(value, kind)
        if not ok:
            expected = {int: "a whole number", float: "a finite number", str: "a string", dict: "a JSON object"}[kind]
            raise ValueError(f"reconstruction field {name!r} = {value!r}; expected {expected}")
    if "lr" in d:
        d["lr"] = _learning_rates(d["lr"], defaults.lr)
    cfg = ReconConfig(**d)
    for name, ok, expected in (
            ("iterations", cfg.iterations >= 1, "at least 1"), ("crop", cfg.crop >= 16, "at least 16"),
            ("sh_degree", 0 <= cfg.sh_degree <= 3, "0, 1, 2 or 3"), ("max_views", cfg.max_views >= 1, "at least 1"),
            ("densify_every", cfg.densify_every >= 1, "at least 1"),
            # visual_hull refuses fewer than 10 points inside the silhouettes
            ("hull_points", cfg.hull_points >= 10, "at least 10")):
        if not ok:
            raise ValueError(f"reconstruction field {name!r} = {getattr(cfg, name)!r}; expected {expected}")
    make_rasterizer(cfg.rasterizer)
    return cfg


def _learning_rates(lr: dict, defaults: dict) -> dict:
    """The 'lr' field: the defaults, with the rates it names (a file that changes one rate keeps the others)."""
    unknown = sorted(set(lr) - set(defaults))
    if unknown:
        raise ValueError(f"unknown learning rate(s) in reconstruction field 'lr': {unknown}; expected some of "
                         f"{sorted(defaults)}")
    for k, v in lr.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < float("inf"):
            raise ValueError(f"reconstruction field 'lr.{k}' = {v!r}; expected a finite number above 0")
    return {**defaults, **lr}


def split_frames(n_frames: int, fps: float, cfg: ReconConfig) -> tuple[list[int], list[int]]:
    """Training frames (sampled at sample_fps) and held-out frames (the ones half-way between them)."""
    train_t = sample_frames(n_frames, fps, cfg.sample_fps, cfg.max_views, cfg.min_views)
    held = sorted({(a + b) // 2 for a, b in zip(train_t, train_t[1:])} - set(train_t))
    return train_t, held


def check_views(views: list, name: str) -> None:
    """A splat (or an avatar) is fitted to at least two views of the target."""
    if len(views) < 2:
        raise ValueError(f"{name}: {len(views)} training view(s) with a visible target; need at least 2 "
                         "(a longer clip, or more of its frames with the target in view)")


class Stopped(Exception):
    """Training was stopped by its should_stop callback."""


def reconstruct(frames: Callable[[int], np.ndarray], n_frames: int, K: np.ndarray, poses: np.ndarray, fps: float,
                name: str, cfg: ReconConfig, points: np.ndarray | None = None,
                reference: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                progress: bool = False, should_stop: Callable[[], bool] | None = None,
                camera_file: str = "camera.json", points_file: str = "points/") -> tuple[Gaussians, dict]:
    """Train a splat on the completed RGBA frames `frames(t)`; score it on held-out frames against
    `reference(t) -> (rgb, mask)` (ground truth where there is some, else the completed frames themselves).
    camera_file and points_file name where the poses and `points` came from, for the errors."""
    train_t, held = split_frames(n_frames, fps, cfg)
    views = [v for v in (make_view(t, frames(t), K, poses[t], cfg.crop) for t in train_t) if v is not None]
    check_views(views, name)
    bar = None
    if progress:
        from ..progress import bar as progress_bar

        bar = progress_bar(total=cfg.iterations, unit="it", desc="splatting")
    g, stats = train(views, cfg, name, points, (lambda it, loss: bar.update(1)) if bar else None, should_stop,
                     camera_file, points_file)
    if bar is not None:
        bar.close()
    stats["held_out"] = evaluate(g, held, K, poses, reference or (lambda t: _completed_reference(frames(t))),
                                 cfg.rasterizer)
    stats["reference"] = "ground truth" if reference is not None else "completed frames"
    return g, stats


def _completed_reference(rgba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return rgba[..., :3], rgba[..., 3] > 0


def evaluate(g: Gaussians, frames: list[int], K: np.ndarray, poses: np.ndarray,
             reference: Callable[[int], tuple[np.ndarray, np.ndarray]], rasterizer: str = "auto",
             box=metric_box) -> dict:
    """PSNR-M / SSIM-M of the splat rendered at full frame against reference(t) = (rgb, mask), over `frames`,
    inside box(mask) (`masked_scores`); both images are the target alone over black."""
    rows = []
    for t in frames:
        rgb, mask = reference(t)
        if not mask.any():
            continue
        h, w = mask.shape
        pred = render_view(g, full_frame_camera(K, poses[t], h, w), rasterizer)[..., :3]
        rows.append(masked_scores(pred, (rgb * mask[..., None]).astype(np.uint8), mask, box))
    if not rows:
        return {"frames": 0}
    return {"frames": len(rows), "psnr_m": float(np.mean([r["psnr_m"] for r in rows])),
            "ssim_m": float(np.mean([r["ssim_m"] for r in rows]))}


def write_outputs(g: Gaussians, stats: dict, out: Path, K: np.ndarray, poses: np.ndarray, size: tuple[int, int],
                  fps: float, rasterizer: str = "auto") -> list[Path]:
    """object.ply, object.splat, turntable.mp4 and reconstruction.json in `out` (each written whole, then renamed)."""
    import json
    import os

    from .files import write_ply, write_splat

    h, w = size
    t_mid = len(poses) // 2
    turntable = [render_view(g, full_frame_camera(K, p, h, w), rasterizer) for p in orbit_poses(poses[t_mid])]
    written = []
    for name, write in (("object.ply", lambda p: write_ply(g, p)), ("object.splat", lambda p: write_splat(g, p)),
                        ("turntable.mp4", lambda p: write_video(turntable, p, min(fps, 12.0))),
                        ("reconstruction.json", lambda p: p.write_text(json.dumps(stats, indent=2)))):
        part = out / f".{name}.part{Path(name).suffix}"
        write(part)
        os.replace(part, out / name)
        written.append(out / name)
    return written


def render_trajectory(g: Gaussians, K: np.ndarray, poses: np.ndarray, size: tuple[int, int], out: Path,
                      fps: float, rasterizer: str = "auto", progress: bool = False) -> None:
    """Re-animation: the splat along another sequence's poses, to a video."""
    h, w = size
    it = range(len(poses))
    if progress:
        from ..progress import bar

        it = bar(it, unit="frame", desc="rendering")
    write_video([render_view(g, full_frame_camera(K, poses[t], h, w), rasterizer) for t in it], out, fps)


def reconstruct_output(input_dir: str | Path, out: str | Path, cfg: ReconConfig, progress: bool = False) -> dict:
    """`hoi run --reconstruct`: the splat of a finished output directory; its manifest gains a reconstruction
    section. Needs camera.json; uses points/ to initialise when present, and gt/ to score when present."""
    import json

    from functools import partial

    from ..contract import camera_file, load_sequence, read_completed

    seq = load_sequence(input_dir, check_masks=False)
    out = Path(out)
    if seq.camera is None:
        raise ValueError(f"{seq.root}: 3D reconstruction needs camera.json (intrinsics and per-frame poses)")
    points_file = str(seq.points_files[0]) if seq.points_files else "points/"  # object_points(0) is frame 0's

    completed = partial(read_completed, out / "completed")

    reference = None
    if seq.has_ground_truth():
        reference = lambda t: (seq.gt_target_rgb(t), seq.gt_amodal(t))
    g, stats = reconstruct(completed, seq.n_frames, seq.camera.K, seq.camera.poses, seq.fps, seq.name, cfg,
                           seq.object_points(0), reference, progress,
                           camera_file=str(seq.root / camera_file(seq.target)), points_file=points_file)
    write_outputs(g, stats, out, seq.camera.K, seq.camera.poses, (seq.height, seq.width), seq.fps, cfg.rasterizer)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["reconstruction"] = {k: stats[k] for k in ("gaussians", "iterations", "train_seconds", "rasterizer",
                                                        "held_out", "reference")}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return stats
