"""Masking worker (queue `masking`): occlusion identification of the chunk's core frames, for each target.

Hands on M_union and M_occlusion of each core frame (as the PNGs of the job's output) with each frame's region of
interest, which the inpainting worker of the same chunk needs to crop exactly as an in-process run does; one object
per target.
"""
import numpy as np
from hoi.amodal.pipeline import identify_frames
from hoi.contract import frame_name

from ..queue import app
from ..targets import keyed
from ..worker import Chunk, png_array, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seqs = chunk.sequences(halo)
    steps, done = {}, 0
    for seq in seqs:
        handed = {}

        def on_frame(m):
            key = frame_name(m.t)
            handed.update({f"amodal/{key}": png_array(m.amodal), f"occlusion/{key}": png_array(m.occlusion),
                           f"roi/{key}": np.array(m.roi if m.roi is not None else [], np.int64)})
            chunk.progress((done + len(handed) // 3) // len(seqs))

        for step, v in identify_frames(seq, chunk.config, chunk.core, on_frame,
                                       motions=chunk.motions(range(halo.start, halo.stop - 1), seq),
                                       should_stop=chunk.should_stop, memory=chunk.memory(seq.target)).items():
            steps[step] = steps.get(step, 0.0) + v
        chunk.hand_on(keyed("masks", seq.target), handed)
        done += len(handed) // 3
    return done // len(seqs), steps


@app.task(name="hoi.masking", **task_options())
def masking_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "masking", job_id, chunk, work)
