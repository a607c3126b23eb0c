"""Flow worker (queue `flow`): pair motions k -> k+1 and back for the pairs that start in the chunk's core frames.

Each pair is computed by exactly one chunk; the chunk hands on its pairs' packed motions (a parametric
target-layer motion is two 3x3 matrices) in one object per target, which the masking and inpainting workers compose
over their windows. Each target's motions come from a flow on the box around it, shared by targets with the same box
(hoi.amodal.targets.shared_pair_motions), so each target's are those of a job of it alone.
"""
from hoi.amodal.btf_warping import pack_motions
from hoi.amodal.targets import shared_pair_motions

from ..queue import app
from ..targets import keyed
from ..worker import Chunk, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    T = chunk.desc["n_frames"]
    pairs = range(chunk.core.start, min(chunk.core.stop, T - 1))
    seqs = chunk.sequences(range(pairs.start, pairs.stop + 1) if len(pairs) else range(0))
    motions = [{} for _ in seqs]

    def on_pair(k, found):
        for target, m in zip(motions, found):
            target[k] = m
        chunk.progress(len(motions[0]))

    steps = shared_pair_motions(seqs, chunk.config, pairs, on_pair, should_stop=chunk.should_stop)
    for seq, found in zip(seqs, motions):
        chunk.hand_on(keyed("motion", seq.target), pack_motions(found))
    return len(pairs), steps


@app.task(name="hoi.flow", **task_options())
def flow_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "flow", job_id, chunk, work)
