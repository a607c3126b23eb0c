"""Reconstruction worker (queue `reconstruction`): one task per job once every chunk is completed.

It gathers what the chunks handed on into the job's outputs, laid out as `hoi run`'s output directory inside
`completed.tar` (completed/*.png) and `masks.tar` (masks/amodal/*.png, masks/occlusion/*.png), writes the preview
video, and, when the input has camera.json and the job asked for it (the default), trains the 3D Gaussian splat of
the completed target: object.ply, object.splat, turntable.mp4 and reconstruction.json (held-out scores against the
completed frames). One writer at the end, a few large objects: the output does not depend on the chunking.

A cancel stops it between two chunks' hand-offs while gathering and between two training iterations of the splat.
"""
import io
import tarfile
import time

import cv2

from hoi.contract import frame_name, write_preview
from hoi.eval.consistency import SelfConsistency

from .. import jobs
from ..queue import app
from ..worker import Cancelled, Chunk, output_key, run_chunk, task_options


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644  # fixed metadata: same frames, same archive bytes
    tar.addfile(info, io.BytesIO(data))


def work(chunk: Chunk) -> tuple[int, dict]:
    t0 = time.perf_counter()
    T, wd = chunk.desc["n_frames"], chunk.workdir
    (wd / "completed").mkdir()
    consistency = SelfConsistency()  # the manifest's no-ground-truth temporal score, the same as `hoi run`'s
    with tarfile.open(wd / "completed.tar", "w") as ct, tarfile.open(wd / "masks.tar", "w") as mt:
        for i in range(len(chunk.chunks_of(range(T)))):  # one chunk's hand-offs in memory at a time
            if chunk.should_stop():
                raise Cancelled(f"stopped while gathering chunk {i}")
            frames = chunk.job_chunk(i)
            completed, masks = chunk.handed("completed", frames), chunk.handed("masks", frames)
            for t in frames:
                name = frame_name(t)
                png = completed[f"completed/{name}"].tobytes()
                (wd / "completed" / name).write_bytes(png)
                consistency.add(cv2.cvtColor(cv2.imdecode(completed[f"completed/{name}"], cv2.IMREAD_UNCHANGED),
                                             cv2.COLOR_BGRA2RGBA))
                _add(ct, f"completed/{name}", png)
                for kind in ("amodal", "occlusion"):
                    _add(mt, f"masks/{kind}/{name}", masks[f"{kind}/{name}"].tobytes())
    jobs.update(chunk.job_id, self_consistency=consistency.result())  # into the manifest when the job ends
    t1 = time.perf_counter()
    write_preview([wd / "completed" / frame_name(t) for t in range(T)], wd / "completed.mp4", chunk.desc["fps"])
    t2 = time.perf_counter()
    outputs = [("completed.tar", "application/x-tar"), ("masks.tar", "application/x-tar"),
               ("completed.mp4", "video/mp4")]
    steps = {"gather": t1 - t0, "preview": t2 - t1}
    if chunk.job.get("recon") is not None and chunk.desc["camera"]:
        steps["splatting"] = splat(chunk, wd)
        outputs += [("object.ply", "application/octet-stream"), ("object.splat", "application/octet-stream"),
                    ("turntable.mp4", "video/mp4"), ("reconstruction.json", "application/json")]
    t3 = time.perf_counter()
    for name, ctype in outputs:
        chunk.store.upload_file(wd / name, output_key(chunk.job_id, name), ctype)
    steps["upload"] = time.perf_counter() - t3
    return T, steps


def splat(chunk: Chunk, wd) -> float:
    """Train the splat on the completed frames in wd/completed; its files land in wd."""
    import cv2
    from hoi.splat.reconstruction import recon_config, reconstruct, write_outputs

    t0 = time.perf_counter()
    d = chunk.desc
    seq = chunk.sequence(range(d["n_frames"]))  # camera.json, and the point clouds to start from
    frames = lambda t: cv2.cvtColor(cv2.imread(str(wd / "completed" / frame_name(t)), cv2.IMREAD_UNCHANGED),
                                    cv2.COLOR_BGRA2RGBA)
    cfg = recon_config(chunk.job["recon"])
    g, stats = reconstruct(frames, d["n_frames"], seq.camera.K, seq.camera.poses, d["fps"], d["name"], cfg,
                           seq.object_points(0), should_stop=chunk.should_stop)
    if chunk.should_stop():  # before the turntable's renders (seconds, not stoppable)
        raise Cancelled("stopped after training")
    write_outputs(g, stats, wd, seq.camera.K, seq.camera.poses, (d["height"], d["width"]), d["fps"], cfg.rasterizer)
    return time.perf_counter() - t0


@app.task(name="hoi.reconstruction", **task_options())
def reconstruction_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "reconstruction", job_id, chunk, work)
