"""From an upload to a queued job: unpack, validate with the core's contract reader, store in S3, record, queue.

Everything that can be wrong with the input is found here, before the job exists, so a rejected upload leaves no
job and no objects behind. (Frames after the first are decoded by the workers; a frame that turns out corrupt there
fails the job with its stage and chunk named.)
"""
from __future__ import annotations

import json
import shutil
import tarfile
import uuid
import zipfile
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path, PurePosixPath

from hoi.models import hub as model_hub
from hoi.amodal.pipeline import PipelineConfig
from hoi.contract import InputError, describe_sequence, frames_from_video, load_sequence

from .. import jobs
from ..queue import send
from ..storage import PACK_FRAMES, Store, job_prefix, pack_groups, pack_key, tar_files


def unpack(archive: Path, dest: Path, label: str) -> None:
    """Extract a zip or tar (any compression) into dest; members that would land outside dest are refused."""
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                for name in z.namelist():
                    p = PurePosixPath(name)
                    if p.is_absolute() or ".." in p.parts:
                        raise InputError(f"{label}: member {name!r} points outside the archive")
                z.extractall(dest)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as t:
                t.extractall(dest, filter="data")  # refuses absolute paths, '..', links outside and devices
        else:
            raise InputError(f"{label}: not a zip or tar archive (or a corrupt one)")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{label}: corrupt archive ({e})") from None


def find_root(dest: Path, label: str) -> Path:
    """The data-contract directory: the archive's top, or its one folder holding meta.json."""
    if (dest / "meta.json").is_file():
        return dest
    found = [p.parent for p in dest.glob("*/meta.json")]
    if len(found) == 1:
        return found[0]
    if not found:
        raise InputError(f"{label}: no meta.json at the top of the archive or in a folder of it")
    raise InputError(f"{label}: {len(found)} folders with a meta.json; one job takes one sequence")


def relabel(error: Exception, tmp: Path, label: str) -> InputError:
    """An InputError from the contract names a temporary path; name the upload's own path instead."""
    return InputError(str(error).replace(str(tmp) + "/", f"{label}:").replace(str(tmp), label))


def submit(root: Path, tmp: Path, label: str, config: dict | None, chunk_size: int, store: Store,
           reconstruction: dict | bool | None = None) -> dict:
    """Validate the sequence at root (a directory under tmp) and create its job; returns the job record.
    `reconstruction`: fields of the 3D reconstruction, or False for none (default: on when camera.json is there)."""
    try:
        cfg = PipelineConfig.from_dict(config or {})
    except (TypeError, ValueError) as e:
        raise InputError(f"field 'config': {e}") from None
    missing = jobs.missing_models(model_hub.required(cfg))
    if missing:
        raise InputError(f"field 'config': no worker has {', '.join(missing)}; give the workers of that stage the "
                         "weights in their HOI_MODELS_DIR (`hoi models pull`) before submitting such a job")
    recon = None
    if reconstruction is not False:
        from hoi.splat.reconstruction import recon_config

        try:
            recon = asdict(recon_config({} if reconstruction in (None, True) else reconstruction))
        except (TypeError, ValueError) as e:
            raise InputError(f"field 'reconstruction': {e}") from None
    if cfg.masks == "gt":
        raise InputError("field 'config': masks='gt' is the benchmark's upper bound; the service takes no gt/")
    if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
        raise InputError(f"field 'chunk_size' = {chunk_size!r}; expected an integer >= 1")
    try:
        seq = load_sequence(root)
        if seq.frame_files is None:
            frames_from_video(seq)
    except InputError as e:
        raise relabel(e, tmp, label) from None
    desc = describe_sequence(seq)
    if reconstruction not in (None, False) and not desc["camera"]:
        raise InputError(f"field 'reconstruction': {label} has no camera.json, which 3D reconstruction needs")
    if not desc["camera"]:
        recon = None
    if root == tmp:  # an archive without a top folder: the sequence is named after the upload
        meta = json.loads((root / "meta.json").read_text())
        desc["name"] = str(meta.get("name", PurePosixPath(label).name.split(".")[0]))

    job_id = uuid.uuid4().hex
    prefix = job_prefix(job_id) + "input/"
    objects = {prefix + n: (root / n).read_bytes() for n in ["meta.json"] + (["camera.json"] if desc["camera"] else [])}
    objects[prefix + "sequence.json"] = json.dumps(desc).encode()
    chunks = jobs.chunk_ranges(desc["n_frames"], chunk_size)
    record = {"name": desc["name"], "frames": desc["n_frames"], "height": desc["height"], "width": desc["width"],
              "prompt": desc["prompt"], "chunk_size": chunk_size, "n_chunks": len(chunks), "config": asdict(cfg),
              "recon": recon}
    try:
        store.put_many(objects)
        jobs.create(job_id, record)
        from ..worker import write_manifest

        write_manifest(job_id)
        store_packs_and_enqueue(store, job_id, root, desc, chunks)
    except Exception:
        store.delete_prefix(job_prefix(job_id))
        jobs.db().delete(f"hoi:job:{job_id}")
        jobs.db().zrem("hoi:jobs", job_id)
        jobs.db().srem("hoi:state:queued", job_id)
        raise
    return {"id": job_id, **record}


def store_packs_and_enqueue(store: Store, job_id: str, root: Path, desc: dict, chunks: list[range]) -> None:
    """Store the input packs in frame order and queue each flow chunk as soon as the packs it reads are stored: the
    first chunks run while the rest of the input is still going up. (A flow chunk reads its core frames and the
    one after: it makes the pairs that start in its core.)"""
    T = desc["n_frames"]
    groups = pack_groups(range(T))
    last_pack = [pack_groups(range(c.start, min(c.stop + 1, T)))[-1] for c in chunks]
    stored, queued = set(), 0

    def put(g: int) -> int:
        frames = range(g * PACK_FRAMES, min((g + 1) * PACK_FRAMES, T))
        store.put(pack_key(job_id, g), tar_files(root, [desc[kind][t] for kind in ("frames", "target", "occluder",
                                                                                "points") if desc[kind] for t in frames]))
        return g

    with ThreadPoolExecutor(store.s.transfer_threads) as pool:
        for done in as_completed([pool.submit(put, g) for g in groups]):
            stored.add(done.result())
            while queued < len(chunks) and all(g in stored for g in range(last_pack[queued] + 1)):
                send(job_id, jobs.STAGES[0], queued)
                queued += 1


def assemble_video_job(video: Path, masks: Path, prompt: str, dest: Path, name: str) -> Path:
    """A video plus an archive of masks (target/ and occluder/, or masks/target and masks/occluder) -> a
    data-contract directory; the sequence is named after the video file."""
    root = dest / "sequence"
    (root / "masks").mkdir(parents=True)
    shutil.move(str(video), root / "video.mp4")
    unpacked = dest / "masks-archive"
    unpack(masks, unpacked, "masks")
    for kind in ("target", "occluder"):
        found = [p for p in (unpacked / kind, unpacked / "masks" / kind) if p.is_dir()]
        found += [p for p in unpacked.glob(f"*/{kind}") if p.is_dir()] + \
                 [p for p in unpacked.glob(f"*/masks/{kind}") if p.is_dir()]
        if not found:
            raise InputError(f"masks: archive has no {kind}/ folder (expected target/ and occluder/)")
        shutil.move(str(found[0]), root / "masks" / kind)
    if not prompt or not prompt.strip():
        raise InputError("field 'prompt': missing or empty (required with a video upload)")
    (root / "meta.json").write_text(json.dumps({"prompt": prompt, "name": name}))
    return root


def fetch_s3_input(url: str, dest: Path, store: Store) -> Path:
    """An s3://bucket/prefix/ already uploaded (in the service's bucket) -> a local data-contract directory."""
    if not url.startswith("s3://"):
        raise InputError(f"field 'input' = {url!r}; expected s3://bucket/prefix/")
    bucket, _, prefix = url[5:].partition("/")
    if bucket != store.bucket:
        raise InputError(f"field 'input': bucket {bucket!r} is not the service's bucket {store.bucket!r}")
    prefix = prefix.rstrip("/") + "/" if prefix else ""
    keys = [o["Key"] for o in store.list(prefix)]
    if not keys:
        raise InputError(f"field 'input': nothing under {url}")
    root = dest / (PurePosixPath(prefix.rstrip("/")).name or "sequence")
    rel = {k: PurePosixPath(k[len(prefix):]) for k in keys if not k.endswith("/")}
    store.download({k: root / r for k, r in rel.items() if ".." not in r.parts and not r.is_absolute()})
    return root
