"""`hoi bench recon --target human`: the avatar of the synthetic human (the articulated figure, hidden by the box
it holds, with its mesh as body.npz), trained on four sets of frames: the raw frames with no completion (the
visible pixels, alpha = visible mask), per-frame spatial inpainting (Telea), our temporally consistent completion,
and the ground-truth completed frames (gt/target_rgb inside gt/amodal: the upper bound).

The clip is cut in two: its first three quarters give the training frames (sampled evenly, `views` of them) and the
held-out frames (half-way between training frames); its last quarter gives the held-out poses, frames whose body
pose was never trained on, rendered by re-posing the avatar on their meshes. Each row trains on the meshes fitted to
its own frames (splat.avatar.fitted_body) and every row is scored on the same meshes, fitted to our completed
frames (the upper bound's own would be fitted to the masks it is scored against). Both are scored against the exact
ground truth with PSNR-M / SSIM-M in the paper's box (the tight box of the ground-truth amodal mask x1.2). How far
each set's poses are from the training poses is reported too (`pose_distance`: per frame, the mean vertex distance
to the nearest training frame's mesh, in the mesh's units, averaged). One core (torch and OpenCV one thread each).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

UPPER = "ours, ground-truth completed frames (upper bound)"
ROWS = {"no completion (raw frames)": None, "per-frame spatial (Telea)": {"completer": "spatial"}, "ours": {},
        UPPER: "gt"}


def _pose_distance(body, frames: list[int], train_t: list[int]) -> float:
    train = np.stack([body.vertices(t) for t in train_t])
    return float(np.mean([np.linalg.norm(train - body.vertices(t), axis=2).mean(1).min() for t in frames]))


def bench_recon_human(frames: int = 64, views: int = 16, iterations: int = 600, seed: int = 0, crop: int = 128,
                      size: tuple[int, int] = (240, 320), initial: int = 2000, max_gaussians: int = 6000,
                      points: str = "estimated") -> dict:
    """points: the body.npz the avatar is trained on, a body estimator's (scale, offset and per-frame errors; the
    default) or the exact meshes ('exact'), as `hoi synth --points` makes them."""
    import torch

    from ..contract import load_sequence
    from ..splat.avatar import evaluate_avatar, fitted_body, reconstruct_avatar
    from ..splat.reconstruction import ReconConfig, split_frames
    from ..synth.scene import synth_sequence
    from ..threads import limit_threads
    from .recon import _completed

    limit_threads()
    torch.set_num_threads(1)
    runs = {}
    with tempfile.TemporaryDirectory(prefix="hoi-bench-recon-human-") as tmp:
        seq = load_sequence(synth_sequence(Path(tmp) / "h", frames=frames, seed=seed, size=size, target="human",
                                           points=points))
        n_train = (3 * seq.n_frames) // 4
        cfg = ReconConfig(sample_fps=seq.fps * views / n_train, max_views=views, min_views=0, iterations=iterations,
                          crop=crop, hull_points=initial, max_gaussians=max_gaussians, rasterizer="torch")
        train_t, held = split_frames(n_train, seq.fps, cfg)
        poses_t = list(range(n_train, seq.n_frames))
        gt = lambda t: (seq.gt_target_rgb(t), seq.gt_amodal(t))
        hw = (seq.height, seq.width)
        # every row is scored on the same meshes, fitted to our completed frames (what a user's run gives): fitted
        # to each row's own frames, the upper bound's would be fitted to the very masks it is scored against
        ours_rgba = _completed(seq, ROWS["ours"])
        scoring = fitted_body(seq.body, seq.camera.K, ours_rgba.__getitem__)
        for row, config in ROWS.items():
            if config == "gt":
                rgba = {t: np.dstack([seq.gt_target_rgb(t) * seq.gt_amodal(t)[..., None],
                                      seq.gt_amodal(t).astype(np.uint8) * 255]).astype(np.uint8)
                        for t in range(seq.n_frames)}
            else:
                rgba = ours_rgba if config == ROWS["ours"] else _completed(seq, config)
            # trained on the meshes fitted to the row's own frames; scored on `scoring` (the held-out poses too:
            # frames of the clip, whose masks a user has; a pose with no frame would take its raw mesh)
            body = fitted_body(seq.body, seq.camera.K, rgba.__getitem__)
            avatar, st = reconstruct_avatar(rgba.__getitem__, body, seq.camera.K, seq.fps, seq.name, cfg, hw, gt,
                                            train_t, held)
            st["held_out"] = evaluate_avatar(avatar, held, seq.camera.K, scoring.vertices, gt, hw, cfg.rasterizer)
            novel = evaluate_avatar(avatar, poses_t, seq.camera.K, scoring.vertices, gt, hw, cfg.rasterizer)
            runs[row] = {"held_out_frames": st["held_out"], "held_out_poses": novel, "gaussians": st["gaussians"],
                         "train_seconds": st["train_seconds"], "iterations_per_second": st["iterations_per_second"],
                         "first_loss": st["first_loss"], "final_loss": st["final_loss"]}
            print(f"  {row:<52} held-out frames PSNR-M {st['held_out']['psnr_m']:.2f} dB, held-out poses "
                  f"{novel['psnr_m']:.2f} dB  {st['train_seconds']:.0f}s  {st['gaussians']} Gaussians", flush=True)
        distance = {"held_out_frames": _pose_distance(seq.body, held, train_t),
                    "held_out_poses": _pose_distance(seq.body, poses_t, train_t)}
        extent = float(np.ptp(seq.body.vertices(0), axis=0).max())
    raw, ours, upper = runs["no completion (raw frames)"], runs["ours"], runs[UPPER]
    gains = {}
    for split in ("held_out_frames", "held_out_poses"):
        gains[split] = {"ours_minus_raw_db": ours[split]["psnr_m"] - raw[split]["psnr_m"],
                        "upper_minus_ours_db": upper[split]["psnr_m"] - ours[split]["psnr_m"]}
    return {"frames": frames, "points": points, "views": len(train_t), "iterations": iterations, "seed": seed, "crop": crop,
            "size": list(size), "initial_gaussians": initial, "max_gaussians": max_gaussians, "train_frames": train_t,
            "held_out_frames": held, "held_out_poses": poses_t, "pose_distance": distance, "body_extent": extent,
            "rows": runs, "gains": gains,
            "box": "tight box of the ground-truth amodal mask x1.2 (the paper's)"}


def format_recon_human(r: dict) -> str:
    lines = [f"{'':<52} {'held-out frames':>16} {'held-out poses':>16}",
             f"{'training frames':<52} {'PSNR-M':>8} {'SSIM-M':>7} {'PSNR-M':>8} {'SSIM-M':>7} {'Gaussians':>10} "
             f"{'train s':>8} {'it/s':>6}"]
    for row, v in r["rows"].items():
        f, p = v["held_out_frames"], v["held_out_poses"]
        lines.append(f"{row:<52} {f['psnr_m']:8.2f} {f['ssim_m']:7.3f} {p['psnr_m']:8.2f} {p['ssim_m']:7.3f} "
                     f"{v['gaussians']:10d} {v['train_seconds']:8.0f} {v['iterations_per_second']:6.2f}")
    g = r["gains"]
    d = r["pose_distance"]
    lines.append(f"ours - no completion: {g['held_out_frames']['ours_minus_raw_db']:+.2f} dB (held-out frames), "
                 f"{g['held_out_poses']['ours_minus_raw_db']:+.2f} dB (held-out poses); upper bound - ours: "
                 f"{g['held_out_frames']['upper_minus_ours_db']:+.2f} / {g['held_out_poses']['upper_minus_ours_db']:+.2f}"
                 f" dB")
    lines.append(f"distance to the nearest training pose (mean vertex distance; the body is {r['body_extent']:.2f} "
                 f"across): held-out frames {d['held_out_frames']:.3f}, held-out poses {d['held_out_poses']:.3f}")
    return "\n".join(lines)
