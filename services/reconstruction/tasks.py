"""Reconstruction worker (queue `reconstruction`): one task per job once every chunk is completed.

It gathers what the chunks handed on into the job's outputs, laid out as `hoi run`'s output directory inside
`completed.tar` (completed/*.png) and `masks.tar` (masks/amodal/*.png, masks/occlusion/*.png), writes the preview
video, and the job ends. One writer at the end, a few large objects: the output does not depend on the chunking,
and workers don't spend their time on thousands of small uploads. (3D Gaussian splatting of the completed target
belongs here too; it is not built yet, so this stage writes no splat files.)
"""
import io
import tarfile
import time

from hoi.contract import frame_name, write_preview

from ..queue import app
from ..worker import Chunk, output_key, run_chunk, task_options


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644  # fixed metadata: same frames, same archive bytes
    tar.addfile(info, io.BytesIO(data))


def work(chunk: Chunk) -> tuple[int, dict]:
    t0 = time.perf_counter()
    T, wd = chunk.desc["n_frames"], chunk.workdir
    (wd / "completed").mkdir()
    with tarfile.open(wd / "completed.tar", "w") as ct, tarfile.open(wd / "masks.tar", "w") as mt:
        for i in range(len(chunk.chunks_of(range(T)))):  # one chunk's hand-offs in memory at a time
            frames = chunk.job_chunk(i)
            completed, masks = chunk.handed("completed", frames), chunk.handed("masks", frames)
            for t in frames:
                name = frame_name(t)
                png = completed[f"completed/{name}"].tobytes()
                (wd / "completed" / name).write_bytes(png)
                _add(ct, f"completed/{name}", png)
                for kind in ("amodal", "occlusion"):
                    _add(mt, f"masks/{kind}/{name}", masks[f"{kind}/{name}"].tobytes())
    t1 = time.perf_counter()
    write_preview([wd / "completed" / frame_name(t) for t in range(T)], wd / "completed.mp4", chunk.desc["fps"])
    t2 = time.perf_counter()
    for name, ctype in (("completed.tar", "application/x-tar"), ("masks.tar", "application/x-tar"),
                        ("completed.mp4", "video/mp4")):
        chunk.store.upload_file(wd / name, output_key(chunk.job_id, name), ctype)
    return T, {"gather": t1 - t0, "preview": t2 - t1, "upload": time.perf_counter() - t2}


@app.task(name="hoi.reconstruction", **task_options())
def reconstruction_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "reconstruction", job_id, chunk, work)
