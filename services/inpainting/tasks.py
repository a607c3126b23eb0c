"""Inpainting worker (queue `inpainting`): BTF warping, temporal fusion attention and completion of the chunk's
core frames, from the masking stage's masks and the flow stage's motions. Writes output/completed/*.png."""
import json

import cv2
import numpy as np

from hoi.contract import encode_png, frame_name
from hoi.pipeline import FrameMasks, complete_frames

from ..queue import app
from ..worker import Chunk, Uploader, output_key, rois_key, run_chunk, task_options


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE) > 0


def stored_masks(chunk: Chunk) -> dict[int, FrameMasks]:
    rois = json.loads(chunk.store.get(rois_key(chunk.job_id, chunk.index)))
    keys = {t: [output_key(chunk.job_id, f"masks/{kind}/{frame_name(t)}") for kind in ("amodal", "occlusion")]
            for t in chunk.core}
    blobs = chunk.store.get_many([k for pair in keys.values() for k in pair])
    return {t: FrameMasks(t, tuple(rois[str(t)]) if rois[str(t)] is not None else None,
                          _decode(blobs[a]), _decode(blobs[o])) for t, (a, o) in keys.items()}


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seq = chunk.sequence(halo)
    masks = stored_masks(chunk)
    up, done = Uploader(chunk.store), []

    def on_frame(r):
        up.put(output_key(chunk.job_id, f"completed/{frame_name(r.t)}"), encode_png(r.completed))
        done.append(r.t)
        chunk.progress(len(done))

    steps = complete_frames(seq, chunk.config, core=chunk.core, on_frame=on_frame, should_stop=chunk.should_stop,
                            motions=chunk.motions(range(halo.start, halo.stop - 1)), masks=masks.__getitem__)
    up.wait()
    return len(done), steps


@app.task(name="hoi.inpainting", **task_options())
def inpainting_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "inpainting", job_id, chunk, work)
