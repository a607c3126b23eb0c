"""Masking worker (queue `masking`): occlusion identification of the chunk's core frames.

Writes M_union and M_occlusion of each core frame as the job's output masks, and each frame's region of interest,
which the inpainting worker of the same chunk needs to crop exactly as an in-process run does.
"""
import json

from hoi.contract import encode_png, frame_name
from hoi.pipeline import identify_frames

from ..queue import app
from ..worker import Chunk, Uploader, output_key, rois_key, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seq = chunk.sequence(halo)
    up, rois = Uploader(chunk.store), {}

    def on_frame(m):
        up.put(output_key(chunk.job_id, f"masks/amodal/{frame_name(m.t)}"), encode_png(m.amodal))
        up.put(output_key(chunk.job_id, f"masks/occlusion/{frame_name(m.t)}"), encode_png(m.occlusion))
        rois[m.t] = m.roi
        chunk.progress(len(rois))

    steps = identify_frames(seq, chunk.config, chunk.core, on_frame,
                            motions=chunk.motions(range(halo.start, halo.stop - 1)), should_stop=chunk.should_stop)
    up.put(rois_key(chunk.job_id, chunk.index), json.dumps(rois).encode(), "application/json")
    up.wait()
    return len(rois), steps


@app.task(name="hoi.masking", **task_options())
def masking_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "masking", job_id, chunk, work)
