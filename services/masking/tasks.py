"""Masking worker (queue `masking`): occlusion identification of the chunk's core frames.

Writes M_union and M_occlusion of each core frame as the job's output masks (PNG), and hands the same masks with each
frame's region of interest to the inpainting worker of the same chunk, which must crop exactly as an in-process run.
"""
import numpy as np

from hoi.contract import encode_png, frame_name
from hoi.pipeline import identify_frames

from ..queue import app
from ..worker import Chunk, Uploader, output_key, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seq = chunk.sequence(halo)
    up, handed = Uploader(chunk.store), {}

    def on_frame(m):
        up.put(output_key(chunk.job_id, f"masks/amodal/{frame_name(m.t)}"), encode_png(m.amodal))
        up.put(output_key(chunk.job_id, f"masks/occlusion/{frame_name(m.t)}"), encode_png(m.occlusion))
        key = f"{m.t:05d}"
        handed.update({f"{key}_amodal": m.amodal, f"{key}_occlusion": m.occlusion,
                       f"{key}_roi": np.array(m.roi if m.roi is not None else [], np.int64)})
        chunk.progress(len(handed) // 3)

    steps = identify_frames(seq, chunk.config, chunk.core, on_frame,
                            motions=chunk.motions(range(halo.start, halo.stop - 1)), should_stop=chunk.should_stop)
    chunk.hand_on("masks", handed)
    up.wait()
    return len(handed) // 3, steps


@app.task(name="hoi.masking", **task_options())
def masking_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "masking", job_id, chunk, work)
