"""The speed benchmark (a command, not a timed test): `hoi bench speed`, frames/s and peak memory on one core."""
from __future__ import annotations

import tempfile
from dataclasses import asdict
from pathlib import Path

from ..amodal.pipeline import PipelineConfig
from .amodal import run_isolated


def bench_speed(size: tuple[int, int] = (480, 854), frames: int = 60, config: dict | None = None,
                data: Path | None = None) -> dict:
    """Frames/s of the default pipeline on one core at `size` (height, width), with the time per stage."""
    from ..synth.scene import synth_sequence

    tmp = None
    if data is None:
        tmp = tempfile.TemporaryDirectory(prefix="hoi-speed-")
        data = synth_sequence(Path(tmp.name) / "seq", frames=frames, seed=0, size=size)
    r = run_isolated(str(data), config or {})
    if tmp is not None:
        tmp.cleanup()
    total = sum(v for k, v in r["stages"].items() if k != "write")
    return {"size": list(size), "frames": r["frames"], "fps": r["frames"] / total,
            "stage_share": {k: v / total for k, v in sorted(r["stages"].items(), key=lambda kv: -kv[1]) if k != "write"},
            "peak_rss_mb": r["peak_rss_mb"], "config": {**asdict(PipelineConfig()), **(config or {})}}
