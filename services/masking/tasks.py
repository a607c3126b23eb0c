"""Masking worker (queue `masking`): occlusion identification of the chunk's core frames.

Hands on M_union and M_occlusion of each core frame (as the PNGs of the job's output) with each frame's region of
interest, which the inpainting worker of the same chunk needs to crop exactly as an in-process run does.
"""
import numpy as np
from hoi.amodal.pipeline import identify_frames
from hoi.contract import frame_name

from ..queue import app
from ..worker import Chunk, png_array, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seq = chunk.sequence(halo)
    handed = {}

    def on_frame(m):
        key = frame_name(m.t)
        handed.update({f"amodal/{key}": png_array(m.amodal), f"occlusion/{key}": png_array(m.occlusion),
                       f"roi/{key}": np.array(m.roi if m.roi is not None else [], np.int64)})
        chunk.progress(len(handed) // 3)

    steps = identify_frames(seq, chunk.config, chunk.core, on_frame,
                            motions=chunk.motions(range(halo.start, halo.stop - 1)), should_stop=chunk.should_stop,
                            memory=chunk.memory())
    chunk.hand_on("masks", handed)
    return len(handed) // 3, steps


@app.task(name="hoi.masking", **task_options())
def masking_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "masking", job_id, chunk, work)
