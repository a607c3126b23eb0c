"""Reconstruction worker (queue `reconstruction`): one task per job once every chunk is completed.

It writes the preview video and the job's manifest and ends the job. (3D Gaussian splatting of the completed target
belongs here too; it is not built yet, so this stage writes no splat files.)
"""
import time

from hoi.contract import frame_name, write_preview

from ..queue import app
from ..worker import Chunk, output_key, run_chunk, task_options


def work(chunk: Chunk) -> tuple[int, dict]:
    t0 = time.perf_counter()
    T = chunk.desc["n_frames"]
    local = chunk.workdir / "completed"
    local.mkdir()
    for key, png in chunk.handed("completed", range(T)).items():
        (local / frame_name(int(key))).write_bytes(png.tobytes())
    t1 = time.perf_counter()
    write_preview([local / frame_name(t) for t in range(T)], chunk.workdir / "completed.mp4", chunk.desc["fps"])
    chunk.store.put(output_key(chunk.job_id, "completed.mp4"), (chunk.workdir / "completed.mp4").read_bytes(),
                    "video/mp4")
    return T, {"read": t1 - t0, "preview": time.perf_counter() - t1}


@app.task(name="hoi.reconstruction", **task_options())
def reconstruction_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "reconstruction", job_id, chunk, work)
