"""Memory worker (queue `memory`): the clip's shape memory, a reduce over the whole job between flow and masking.

One task per job. For each target it reads every frame's masks and colours and every pair motion the flow chunks
handed on, builds the memory (hoi.amodal.shape_memory) and hands each masking/inpainting chunk what its core frames
need, one object per chunk and target, so a chunk reads a few KB a frame and not the whole clip's memory.
"""
import time

from hoi.amodal.pipeline import clip_memory

from ..queue import app
from ..targets import keyed
from ..worker import Cancelled, Chunk, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    T = chunk.desc["n_frames"]
    steps = {"memory": 0.0}
    seqs = chunk.sequences(range(T))
    done = 0

    def step(stage: str, total: int) -> None:
        """After each frame of each pass: the two passes of every target count as the clip's frames once, and a
        cancel stops the build at the next frame, as it stops every other stage."""
        nonlocal done
        if chunk.should_stop():
            raise Cancelled(f"job {chunk.job_id} ended while its memory was built")
        done += 1
        chunk.progress(done // (2 * len(seqs)))

    for seq in seqs:
        t0 = time.perf_counter()
        memory = clip_memory(seq, chunk.config, chunk.motions(range(T - 1), seq), progress=step)
        steps["memory"] += time.perf_counter() - t0
        for i in range(chunk.job["n_chunks"]):
            part = memory.select(chunk.job_chunk(i)).pack() if memory is not None else {}
            chunk.hand_on(keyed("memory", seq.target), part, index=i)
    chunk.progress(T)
    return T, steps


@app.task(name="hoi.memory", **task_options())
def memory_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "memory", job_id, chunk, work)
