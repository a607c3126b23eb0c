"""Reconstruction worker (queue `reconstruction`): one task per job once every chunk is completed.

It gathers what the chunks handed on into the job's outputs, laid out as `hoi run`'s output directory inside
`completed.tar` (completed/*.png) and `masks.tar` (masks/amodal/*.png, masks/occlusion/*.png), writes the preview
video, and, when the input has camera.json and the job asked for it (the default), trains the 3D Gaussian splat of
the completed target: object.ply, object.splat, turntable.mp4 and reconstruction.json (held-out scores against the
completed frames). One writer at the end, a few large objects: the output does not depend on the chunking.

With several targets, each target's the same under its name, as `hoi run` lays them out: completed/<name>.tar
(completed/<name>/*.png), masks/<name>.tar (masks/<name>/amodal/, masks/<name>/occlusion/), completed/<name>.mp4, and
the splat of each object target with a camera in splat/<name>/; a human target with body/ gets its animatable avatar
there instead (avatar.npz, avatar.ply, avatar.splat, avatar.mp4, reconstruction.json), one without none (the service
trains no rigid splat of a person).

A cancel stops it between two chunks' hand-offs while gathering and between two training iterations of the splat.
"""
import io
import tarfile
import time
from functools import partial

import cv2

from hoi.contract import frame_name, output_dirs, read_completed, write_preview
from hoi.eval.consistency import SelfConsistency

from .. import jobs
from ..queue import app
from ..targets import job_targets, keyed
from ..worker import Cancelled, Chunk, output_key, run_chunk, task_options


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644  # fixed metadata: same frames, same archive bytes
    tar.addfile(info, io.BytesIO(data))


def work(chunk: Chunk) -> tuple[int, dict]:
    T, wd = chunk.desc["n_frames"], chunk.workdir
    steps, outputs, scores = {"gather": 0.0, "preview": 0.0}, [], []
    for j, seq in enumerate(chunk.sequences(range(0))):  # the targets (job-wide files only: meta.json, cameras)
        t0 = time.perf_counter()
        completed_dir, amodal_dir, occlusion_dir = output_dirs(seq.target)
        tars = ("completed.tar", "masks.tar") if seq.target is None else \
            (f"completed/{seq.target}.tar", f"masks/{seq.target}.tar")
        (wd / completed_dir).mkdir(parents=True)
        (wd / tars[1]).parent.mkdir(parents=True, exist_ok=True)
        consistency = SelfConsistency()  # the manifest's no-ground-truth temporal score, the same as `hoi run`'s
        with tarfile.open(wd / tars[0], "w") as ct, tarfile.open(wd / tars[1], "w") as mt:
            for i in range(len(chunk.chunks_of(range(T)))):  # one chunk's hand-offs in memory at a time
                if chunk.should_stop():
                    raise Cancelled(f"stopped while gathering chunk {i}")
                frames = chunk.job_chunk(i)
                completed = chunk.handed(keyed("completed", seq.target), frames)
                masks = chunk.handed(keyed("masks", seq.target), frames)
                for t in frames:
                    name = frame_name(t)
                    png = completed[f"completed/{name}"].tobytes()
                    (wd / completed_dir / name).write_bytes(png)
                    consistency.add(cv2.cvtColor(cv2.imdecode(completed[f"completed/{name}"], cv2.IMREAD_UNCHANGED),
                                                 cv2.COLOR_BGRA2RGBA))
                    _add(ct, f"{completed_dir}/{name}", png)
                    for kind, d in (("amodal", amodal_dir), ("occlusion", occlusion_dir)):
                        _add(mt, f"{d}/{name}", masks[f"{kind}/{name}"].tobytes())
        scores.append(consistency.result())
        t1 = time.perf_counter()
        preview = f"{completed_dir}.mp4"
        write_preview(wd / completed_dir, T, wd / preview, chunk.desc["fps"])
        steps["gather"] += t1 - t0
        steps["preview"] += time.perf_counter() - t1
        outputs += [(tars[0], "application/x-tar"), (tars[1], "application/x-tar"), (preview, "video/mp4")]
        if chunk.job.get("recon") is not None and seq.camera is not None and (seq.kind != "human" or seq.body is not None):
            prefix = "" if seq.target is None else f"splat/{seq.target}/"
            (wd / prefix).mkdir(parents=True, exist_ok=True)
            if seq.body is not None:  # a person with its body: the animatable avatar, as `hoi run --reconstruct`
                from hoi.splat.avatar import AVATAR_FILES

                steps["avatar"] = steps.get("avatar", 0.0) + avatar(chunk, j, wd / completed_dir, wd / prefix)
                outputs += [(prefix + name, ctype) for name, ctype in AVATAR_FILES.items()]
                continue
            steps["splatting"] = steps.get("splatting", 0.0) + splat(chunk, j, wd / completed_dir, wd / prefix)
            outputs += [(prefix + "object.ply", "application/octet-stream"),
                        (prefix + "object.splat", "application/octet-stream"), (prefix + "turntable.mp4", "video/mp4"),
                        (prefix + "reconstruction.json", "application/json")]
    targets = job_targets(chunk.desc)
    if targets is None:  # into the manifest when the job ends
        jobs.update(chunk.job_id, self_consistency=scores[0])
    else:
        jobs.update(chunk.job_id, targets=[{**t, "self_consistency": s} for t, s in zip(targets, scores)])
    t3 = time.perf_counter()
    for name, ctype in outputs:
        chunk.store.upload_file(wd / name, output_key(chunk.job_id, name), ctype)
    steps["upload"] = time.perf_counter() - t3
    return T, steps


def splat(chunk: Chunk, target: int, completed_dir, out_dir) -> float:
    """Train the splat of the job's target number `target` on its completed frames in completed_dir; its files land
    in out_dir."""
    from hoi.splat.reconstruction import recon_config, reconstruct, write_outputs

    t0 = time.perf_counter()
    d = chunk.desc
    seq = chunk.sequences(range(1))[target]  # its camera, and frame 0's point cloud to start from
    frames = partial(read_completed, completed_dir)
    cfg = recon_config(chunk.job["recon"])
    g, stats = reconstruct(frames, d["n_frames"], seq.camera.K, seq.camera.poses, d["fps"], seq.name, cfg,
                           seq.object_points(0), should_stop=chunk.should_stop)
    if chunk.should_stop():  # before the turntable's renders (seconds, not stoppable)
        raise Cancelled("stopped after training")
    write_outputs(g, stats, out_dir, seq.camera.K, seq.camera.poses, (d["height"], d["width"]), d["fps"],
                  cfg.rasterizer)
    return time.perf_counter() - t0


def avatar(chunk: Chunk, target: int, completed_dir, out_dir) -> float:
    """Train the avatar of the job's human target number `target` (its body.npz came with the job's files) on its
    completed frames in completed_dir, scored against them on the held-out frames; its files land in out_dir."""
    from hoi.splat.avatar import fitted_body, reconstruct_avatar, write_avatar_outputs
    from hoi.splat.reconstruction import recon_config

    t0 = time.perf_counter()
    d = chunk.desc
    seq = chunk.sequences(range(0))[target]
    frames = partial(read_completed, completed_dir)
    cfg = recon_config(chunk.job["recon"])
    size = (d["height"], d["width"])
    body = fitted_body(seq.body, seq.camera.K, frames)
    g, stats = reconstruct_avatar(frames, body, seq.camera.K, d["fps"], seq.name, cfg, size,
                                  should_stop=chunk.should_stop)
    if chunk.should_stop():  # before the video's renders (seconds, not stoppable)
        raise Cancelled("stopped after training")
    write_avatar_outputs(g, stats, body, seq.camera.K, size, d["fps"], out_dir, cfg.rasterizer)
    return time.perf_counter() - t0


@app.task(name="hoi.reconstruction", **task_options())
def reconstruction_chunk(self, job_id: str, chunk: int) -> None:
    run_chunk(self, "reconstruction", job_id, chunk, work)
