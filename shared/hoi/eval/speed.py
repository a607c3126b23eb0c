"""The speed benchmark (a command, not a timed test): `hoi bench speed`, frames/s and peak memory on one core."""
from __future__ import annotations

import tempfile
from dataclasses import asdict
from pathlib import Path

from ..amodal.pipeline import PipelineConfig
from .amodal import run_isolated


def bench_speed(size: tuple[int, int] = (480, 854), frames: int = 60, config: dict | None = None,
                data: Path | None = None, repeat: int = 3) -> dict:
    """Frames/s of the default pipeline on one core at `size` (height, width), with the time per stage: the median
    of `repeat` runs (the lower of the middle two when even), each in its own process; the peak RSS is the largest
    run's. One run is at the mercy of the machine: on the shared development machine the same code gave 4.6 to 6.9
    frames/s on blackswan-hand within minutes (BENCHMARKS.md, sessions 23 and 24), so a single figure could not say
    whether a target of 6 was met; the median of three is not moved by one slow run."""
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, not {repeat}")
    from ..synth.scene import synth_sequence

    tmp = None
    if data is None:
        tmp = tempfile.TemporaryDirectory(prefix="hoi-speed-")
        data = synth_sequence(Path(tmp.name) / "seq", frames=frames, seed=0, size=size)
    runs = []
    for _ in range(repeat):
        r = run_isolated(str(data), config or {})
        total = sum(v for k, v in r["stages"].items() if k != "write")
        runs.append((r["frames"] / total, total, r))
    if tmp is not None:
        tmp.cleanup()
    else:
        from ..contract import load_sequence

        seq = load_sequence(data, check_masks=False)
        size = (seq.height, seq.width)
    fps, total, r = sorted(runs, key=lambda run: run[0])[(len(runs) - 1) // 2]  # the median (the lower, when even)
    return {"size": list(size), "frames": r["frames"], "fps": fps, "fps_runs": [run[0] for run in runs],
            "data": str(data) if tmp is None else "procedural",
            "stage_share": {k: v / total for k, v in sorted(r["stages"].items(), key=lambda kv: -kv[1]) if k != "write"},
            "peak_rss_mb": max(run[2]["peak_rss_mb"] for run in runs),
            "config": {**asdict(PipelineConfig()), **(config or {})}}


def bench_speed_real(sequences=("car-roundabout", "drift-chicane", "blackswan"), occluder: str = "hand",
                     config: dict | None = None, repeat: int = 3) -> list[dict]:
    """The same on the real 854x480 sequences of ../shared/data with a composited occluder ([] when it is absent):
    real footage costs more than the procedural scene (larger targets, more mask registration, the memory)."""
    from ..synth.from_video import synth_from_video
    from .amodal import REAL_SEQUENCES, shared_data

    shared = shared_data()
    if shared is None:
        return []
    rows = []
    with tempfile.TemporaryDirectory(prefix="hoi-speed-") as tmp:
        for name in sequences:
            src = shared / f"davis-{name}"
            if src.is_dir():
                d = synth_from_video(src / "frames", src / "masks", Path(tmp) / name, occluder=occluder,
                                     prompt=REAL_SEQUENCES.get(name, "the target"), fps=24.0)
                rows.append({"sequence": f"{name}-{occluder}", **bench_speed(data=d, config=config, repeat=repeat)})
    return rows
