"""Inpainting worker (queue `inpainting`): BTF warping, temporal fusion attention and completion of the chunk's
core frames for each target, from the masking stage's masks and the flow stage's motions. Hands the completed
frames (PNG) on, one object per target."""
import cv2
import numpy as np
from hoi.amodal.pipeline import FrameMasks, complete_frames
from hoi.contract import frame_name

from ..queue import app
from ..targets import keyed
from ..worker import Chunk, png_array, run_chunk, task_options


def _mask(png: np.ndarray) -> np.ndarray:
    return cv2.imdecode(png, cv2.IMREAD_GRAYSCALE) > 0


def stored_masks(chunk: Chunk, target: str | None = None) -> dict[int, FrameMasks]:
    a = chunk.handed(keyed("masks", target), chunk.core)
    out = {}
    for t in chunk.core:
        key = frame_name(t)
        roi = a[f"roi/{key}"]
        out[t] = FrameMasks(t, tuple(int(v) for v in roi) if roi.size else None, _mask(a[f"amodal/{key}"]),
                            _mask(a[f"occlusion/{key}"]))
    return out


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seqs = chunk.sequences(halo)
    steps, done = {}, 0
    for seq in seqs:
        masks = stored_masks(chunk, seq.target)
        pngs = {}

        def on_frame(r):
            pngs[f"completed/{frame_name(r.t)}"] = png_array(r.completed)
            chunk.progress((done + len(pngs)) // len(seqs))

        for step, v in complete_frames(seq, chunk.config, core=chunk.core, on_frame=on_frame,
                                       should_stop=chunk.should_stop,
                                       motions=chunk.motions(range(halo.start, halo.stop - 1), seq),
                                       masks=masks.__getitem__, memory=chunk.memory(seq.target)).items():
            steps[step] = steps.get(step, 0.0) + v
        chunk.hand_on(keyed("completed", seq.target), pngs)
        done += len(pngs)
    return done // len(seqs), steps


@app.task(name="hoi.inpainting", **task_options())
def inpainting_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "inpainting", job_id, chunk, work)
