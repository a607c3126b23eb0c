"""The amodal benchmark (a command, not a timed test): `hoi bench amodal`, the ablation table.

Every (method, sequence) pair runs in a fresh child process, so its peak memory is its own.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import resource
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from ..amodal.pipeline import PipelineConfig, complete_frames
from ..contract import load_sequence
from ..threads import limit_threads
from .metrics import SequenceScorer

# One row per method: the structure of the paper's ablation tables, plus the baseline and the upper bound.
AMODAL_ROWS: dict[str, dict] = {
    "ours": {},
    "ours, no warping": {"warping": False},
    "ours, no attention (mean)": {"attention": "mean"},
    "ours, paper-form attention": {"attention": "paper"},
    "ours, raw flow (no target layer)": {"motion": "flow"},
    "ours, temporal M_projected (no points)": {"projection": "temporal"},
    "ours, inpaint whole occluder": {"completion_region": "occluder"},
    "per-frame spatial (Telea)": {"completer": "spatial"},
    "ours + GT masks (upper bound)": {"masks": "gt"},
}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _score_child(seq_dir: str, config: dict, conn) -> None:
    try:
        limit_threads()
        seq = load_sequence(seq_dir)
        scorer = SequenceScorer(seq)
        scoring = [0.0]

        clip_dir = os.environ.get("HOI_CLIP_MODEL")  # the CLIP columns, where a local CLIP model is named
        kept = []

        def on_frame(r):
            t0 = time.perf_counter()
            scorer.add(r.t, r.completed)
            if clip_dir:
                kept.append(r.completed)
            scoring[0] += time.perf_counter() - t0

        t0 = time.perf_counter()
        stages = complete_frames(seq, PipelineConfig(**config), on_frame=on_frame)
        seconds = time.perf_counter() - t0 - scoring[0]
        clip = {}
        if clip_dir:
            from ..models.clip import ClipScorer

            clip = ClipScorer(clip_dir).scores(kept, seq.prompt)
        conn.send({"ok": True, **scorer.result(), **clip, "seconds": seconds, "stages": stages,
                   "peak_rss_mb": _peak_rss_mb()})
    except Exception as e:  # the parent reports it against the row
        conn.send({"ok": False, "error": f"{type(e).__name__}: {e}"})
    finally:
        conn.close()


def run_isolated(seq_dir: str, config: dict) -> dict:
    # spawn, not fork: a forked child can deadlock in the thread pool OpenCV started in the parent
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_score_child, args=(str(seq_dir), config, child))
    p.start()
    child.close()
    result = parent.recv()
    p.join()
    if not result.pop("ok"):
        raise RuntimeError(f"{seq_dir} with {config}: {result['error']}")
    return result


def synthetic_suite(root: Path, seeds=(0, 1, 2), frames: int = 48) -> list[Path]:
    from ..synth.scene import synth_sequence

    dirs = []
    for s in seeds:
        d = root / f"synth-{s}"
        if not (d / "meta.json").is_file():
            synth_sequence(d, frames=frames, seed=s)
        dirs.append(d)
    return dirs


def bench_amodal(data: list[Path] | None = None, rows: dict[str, dict] | None = None, progress: bool = True) -> dict:
    rows = rows or AMODAL_ROWS
    tmp = None
    if not data:
        tmp = tempfile.TemporaryDirectory(prefix="hoi-bench-")
        data = synthetic_suite(Path(tmp.name))
    results = {}
    for d in data:
        seq = load_sequence(d, check_masks=False)
        if not seq.has_ground_truth():
            raise ValueError(f"{d}: no gt/amodal and gt/target_rgb to score against")
        for name, cfg in rows.items():
            if cfg.get("projection") == "temporal" and seq.points_files is None:
                continue  # the same as "ours" where there are no points
            if progress:
                print(f"  {seq.name}: {name} ...", flush=True)
            results.setdefault(name, []).append({"sequence": seq.name, **run_isolated(str(d), cfg)})
    if tmp is not None:
        tmp.cleanup()
    return {"rows": {name: _pool(runs) for name, runs in results.items()}, "per_sequence": results,
            "config": asdict(PipelineConfig()), "sequences": [str(d) for d in data]}


def _pool(runs: list[dict]) -> dict:
    frames = sum(r["frames"] for r in runs)
    mean = lambda k: sum(r[k] * r["frames"] for r in runs) / frames  # noqa: E731 (frame-weighted over sequences)
    pooled = {"iou": mean("iou"), "psnr_hidden": mean("psnr_hidden"), "warp_err": mean("warp_err"),
              "tc_ncc": mean("tc_ncc"), "fps": frames / sum(r["seconds"] for r in runs),
              "peak_rss_mb": max(r["peak_rss_mb"] for r in runs), "frames": frames}
    if all("clip_score" in r for r in runs):
        pooled.update(clip_score=mean("clip_score"), tc_score=mean("tc_score"))
    return pooled


def format_table(result: dict) -> str:
    clip = all("clip_score" in r for r in result["rows"].values())
    lines = ["| method | IoU % | PSNR hidden dB | warp err x1e-3 | TC-NCC | frames/s | peak RSS MB |"
             + (" CLIP score | TC score |" if clip else ""),
             "|---|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if clip else "")]
    for name, r in result["rows"].items():
        lines.append(f"| {name} | {r['iou']:.1f} | {r['psnr_hidden']:.2f} | {r['warp_err']:.1f} | {r['tc_ncc']:.3f} "
                     f"| {r['fps']:.1f} | {r['peak_rss_mb']:.0f} |"
                     + (f" {r['clip_score']:.2f} | {r['tc_score']:.4f} |" if clip else ""))
    return "\n".join(lines)
