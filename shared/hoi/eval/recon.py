"""`hoi bench recon`: the structure of the paper's Table 2 on the synthetic suite.

The same held-out frames, three training sets: the raw frames with no completion (the target's visible pixels,
alpha = visible mask), per-frame spatial inpainting (Telea), and our temporally consistent completion. Held-out
frames (half-way between training frames) are scored against the exact ground truth (gt/target_rgb inside
gt/amodal): PSNR-M and SSIM-M in the box around the target, x1.2. One core (torch and OpenCV one thread each).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

ROWS = {"no completion (raw frames)": None, "per-frame spatial (Telea)": {"completer": "spatial"}, "ours": {}}


def _completed(seq, config: dict | None) -> dict[int, np.ndarray]:
    from ..amodal.pipeline import PipelineConfig, complete_frames

    if config is None:  # raw: what is visible of the target, nothing filled in
        out = {}
        for t in range(seq.n_frames):
            vis = seq.target_mask(t)
            out[t] = np.dstack([seq.frame(t) * vis[..., None], vis.astype(np.uint8) * 255])
        return out
    out = {}
    complete_frames(seq, PipelineConfig(**config), on_frame=lambda r: out.__setitem__(r.t, r.completed))
    return out


def bench_recon(frames: int = 90, views: int = 30, iterations: int = 1500, seeds=(0, 1)) -> dict:
    import torch

    from ..contract import load_sequence
    from ..splat.reconstruction import ReconConfig, reconstruct
    from ..synth.scene import synth_sequence
    from ..threads import limit_threads

    limit_threads()
    torch.set_num_threads(1)
    runs = []
    with tempfile.TemporaryDirectory(prefix="hoi-bench-recon-") as tmp:
        for seed in seeds:
            seq = load_sequence(synth_sequence(Path(tmp) / f"s{seed}", frames=frames, seed=seed))
            cfg = ReconConfig(sample_fps=seq.fps * views / frames, max_views=views, iterations=iterations)
            gt = lambda t: (seq.gt_target_rgb(t), seq.gt_amodal(t))
            for row, config in ROWS.items():
                rgba = _completed(seq, config)
                _, st = reconstruct(rgba.__getitem__, seq.n_frames, seq.camera.K, seq.camera.poses, seq.fps,
                                    seq.name, cfg, seq.object_points(0), gt)
                runs.append({"row": row, "sequence": seq.name, **st["held_out"], "gaussians": st["gaussians"],
                             "train_seconds": st["train_seconds"], "iterations_per_second": st["iterations_per_second"],
                             "views": len(st["views"])})
                print(f"  {seq.name:<10} {row:<28} PSNR-M {st['held_out']['psnr_m']:.2f} dB  "
                      f"{st['train_seconds']:.0f}s  {st['gaussians']} Gaussians", flush=True)
    rows = {}
    for row in ROWS:
        rs = [r for r in runs if r["row"] == row]
        rows[row] = {k: float(np.mean([r[k] for r in rs])) for k in ("psnr_m", "ssim_m", "gaussians", "train_seconds",
                                                                     "iterations_per_second")}
    return {"frames": frames, "views": views, "iterations": iterations, "seeds": list(seeds), "rows": rows,
            "runs": runs, "gain_over_raw_db": rows["ours"]["psnr_m"] - rows["no completion (raw frames)"]["psnr_m"]}


def format_recon(r: dict) -> str:
    lines = [f"{'training frames':<30} {'PSNR-M':>8} {'SSIM-M':>7} {'Gaussians':>10} {'train s':>8} {'it/s':>6}"]
    for row, v in r["rows"].items():
        lines.append(f"{row:<30} {v['psnr_m']:8.2f} {v['ssim_m']:7.3f} {v['gaussians']:10.0f} "
                     f"{v['train_seconds']:8.0f} {v['iterations_per_second']:6.2f}")
    lines.append(f"ours - no completion: {r['gain_over_raw_db']:+.2f} dB (held-out frames, against ground truth)")
    return "\n".join(lines)
