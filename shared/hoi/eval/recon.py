"""`hoi bench recon`: the structure of the paper's Table 2 on the synthetic suite.

The same held-out frames, three training sets: the raw frames with no completion (the target's visible pixels,
alpha = visible mask), per-frame spatial inpainting (Telea), and our temporally consistent completion. Held-out
frames (half-way between training frames) are scored against the exact ground truth (gt/target_rgb inside
gt/amodal): PSNR-M and SSIM-M in the paper's box, the target's tight box scaled x1.2; beside them, from the same
splats, `psnr_m_square` / `ssim_m_square` in the square of side 1.2 max(w, h) that earlier figures used (the held-out
frames rendered a second time). One core (torch and OpenCV one thread each).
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
    from ..splat.reconstruction import (
        ReconConfig,
        evaluate,
        reconstruct,
        split_frames,
        square_box,
    )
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
                g, st = reconstruct(rgba.__getitem__, seq.n_frames, seq.camera.K, seq.camera.poses, seq.fps,
                                    seq.name, cfg, seq.object_points(0), gt)
                square = evaluate(g, split_frames(seq.n_frames, seq.fps, cfg)[1], seq.camera.K, seq.camera.poses, gt,
                                  cfg.rasterizer, box=square_box)
                runs.append({"row": row, "sequence": seq.name, **st["held_out"], "psnr_m_square": square["psnr_m"],
                             "ssim_m_square": square["ssim_m"], "gaussians": st["gaussians"],
                             "train_seconds": st["train_seconds"], "iterations_per_second": st["iterations_per_second"],
                             "views": len(st["views"])})
                print(f"  {seq.name:<10} {row:<28} PSNR-M {st['held_out']['psnr_m']:.2f} dB "
                      f"(square box {square['psnr_m']:.2f})  "
                      f"{st['train_seconds']:.0f}s  {st['gaussians']} Gaussians", flush=True)
    rows = {}
    for row in ROWS:
        rs = [r for r in runs if r["row"] == row]
        rows[row] = {k: float(np.mean([r[k] for r in rs])) for k in ("psnr_m", "ssim_m", "psnr_m_square", "ssim_m_square",
                                                                     "gaussians", "train_seconds", "iterations_per_second")}
    return {"frames": frames, "views": views, "iterations": iterations, "seeds": list(seeds), "rows": rows,
            "runs": runs, "gain_over_raw_db": rows["ours"]["psnr_m"] - rows["no completion (raw frames)"]["psnr_m"],
            "gain_over_raw_db_square": rows["ours"]["psnr_m_square"] - rows["no completion (raw frames)"]["psnr_m_square"],
            "box": "tight box of the ground-truth amodal mask x1.2 (psnr_m, ssim_m); square of side 1.2 max(w, h) "
                   "(psnr_m_square, ssim_m_square)"}


def format_recon(r: dict) -> str:
    lines = [f"{'':<30} {'paper box':>16} {'square (old)':>16}",
             f"{'training frames':<30} {'PSNR-M':>8} {'SSIM-M':>7} {'PSNR-M':>8} {'SSIM-M':>7} {'Gaussians':>10} "
             f"{'train s':>8} {'it/s':>6}"]
    for row, v in r["rows"].items():
        lines.append(f"{row:<30} {v['psnr_m']:8.2f} {v['ssim_m']:7.3f} {v['psnr_m_square']:8.2f} "
                     f"{v['ssim_m_square']:7.3f} {v['gaussians']:10.0f} {v['train_seconds']:8.0f} "
                     f"{v['iterations_per_second']:6.2f}")
    lines.append(f"ours - no completion: {r['gain_over_raw_db']:+.2f} dB in the paper's box (square box: "
                 f"{r['gain_over_raw_db_square']:+.2f} dB; held-out frames, against ground truth)")
    return "\n".join(lines)
