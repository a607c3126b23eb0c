"""Inpainting worker (queue `inpainting`): BTF warping, temporal fusion attention and completion of the chunk's
core frames, from the masking stage's masks and the flow stage's motions. Writes output/completed/*.png and hands
the same PNGs on, in one object, to the reconstruction task."""
import numpy as np

from hoi.contract import encode_png, frame_name
from hoi.pipeline import FrameMasks, complete_frames

from ..queue import app
from ..worker import Chunk, Uploader, output_key, run_chunk, task_options


def stored_masks(chunk: Chunk) -> dict[int, FrameMasks]:
    a = chunk.handed("masks", chunk.core)
    return {t: FrameMasks(t, tuple(int(v) for v in a[f"{t:05d}_roi"]) if a[f"{t:05d}_roi"].size else None,
                          a[f"{t:05d}_amodal"], a[f"{t:05d}_occlusion"]) for t in chunk.core}


def work(chunk: Chunk) -> tuple[int, dict]:
    halo = chunk.halo()
    seq = chunk.sequence(halo)
    masks = stored_masks(chunk)
    up, pngs = Uploader(chunk.store), {}

    def on_frame(r):
        png = encode_png(r.completed)
        up.put(output_key(chunk.job_id, f"completed/{frame_name(r.t)}"), png)
        pngs[f"{r.t:05d}"] = np.frombuffer(png, np.uint8)
        chunk.progress(len(pngs))

    steps = complete_frames(seq, chunk.config, core=chunk.core, on_frame=on_frame, should_stop=chunk.should_stop,
                            motions=chunk.motions(range(halo.start, halo.stop - 1)), masks=masks.__getitem__)
    chunk.hand_on("completed", pngs)
    up.wait()
    return len(pngs), steps


@app.task(name="hoi.inpainting", **task_options())
def inpainting_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "inpainting", job_id, chunk, work)
