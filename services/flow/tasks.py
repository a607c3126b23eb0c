"""Flow worker (queue `flow`): pair motions k -> k+1 and back for the pairs that start in the chunk's core frames.

Each pair is computed by exactly one chunk; the chunk hands on its pairs' packed motions (a parametric
target-layer motion is two 3x3 matrices) in one object, which the masking and inpainting workers compose over their
windows.
"""
from hoi.amodal.btf_warping import pack_motions
from hoi.amodal.pipeline import pair_motions

from ..queue import app
from ..worker import Chunk, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    T = chunk.desc["n_frames"]
    pairs = range(chunk.core.start, min(chunk.core.stop, T - 1))
    seq = chunk.sequence(range(pairs.start, pairs.stop + 1) if len(pairs) else range(0))
    motions = {}

    def on_pair(k, forward, backward):
        motions[k] = forward, backward
        chunk.progress(len(motions))

    steps = pair_motions(seq, chunk.config, pairs, on_pair, should_stop=chunk.should_stop)
    chunk.hand_on("motion", pack_motions(motions))
    return len(pairs), steps


@app.task(name="hoi.flow", **task_options())
def flow_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "flow", job_id, chunk, work)
