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
import zlib
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path, PurePosixPath

from hoi.models import hub as model_hub
from hoi.amodal.pipeline import PipelineConfig
from hoi.body import body_to_npz
from hoi.contract import InputError, frames_from_video, list_targets, load_sequence

from .. import auth, jobs
from ..queue import send
from ..settings import settings
from ..storage import PACK_FRAMES, Store, job_prefix, pack_groups, pack_key, tar_files
from ..targets import describe_job, frame_files, job_files, job_targets
from . import schema


def unpack(archive: Path, dest: Path, label: str) -> None:
    """Extract a zip or tar (any compression) into dest, one member at a time under the bounds: members counted
    (HOI_MAX_ARCHIVE_MEMBERS) and bytes counted as they are written (HOI_MAX_UNPACKED_MB), whatever sizes the
    archive declares. Members that would land outside dest, links and devices are refused."""
    s = settings()
    max_members, max_mb = s.max_archive_members, s.max_unpacked_mb
    max_bytes = int(max_mb * 2 ** 20)
    too_many = InputError(f"{label}: more than {max_members} members, over the limit of {max_members} "
                          f"(HOI_MAX_ARCHIVE_MEMBERS = {max_members})")
    too_big = InputError(f"{label}: unpacks to more than {max_mb:g} MB, over the limit of {max_mb:g} MB "
                         f"(HOI_MAX_UNPACKED_MB = {max_mb:g})")
    dest.mkdir(parents=True, exist_ok=True)
    total, seen = 0, set()

    def once(name: str) -> None:  # a second member of one name would replace the first, unseen
        key = PurePosixPath(name.lstrip("/")).parts  # tar's data filter puts /seq/a at seq/a
        if key in seen:
            raise InputError(f"{label}: member {name!r} appears twice; which one is meant?")
        seen.add(key)
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                infos = z.infolist()
                if len(infos) > max_members:
                    raise too_many
                for info in infos:
                    p = PurePosixPath(info.filename)
                    if p.is_absolute() or ".." in p.parts or "\\" in info.filename:
                        raise InputError(f"{label}: member {info.filename!r} points outside the archive")
                    target = dest.joinpath(*p.parts)
                    if info.is_dir():
                        target.mkdir(parents=True, exist_ok=True)
                        continue
                    once(info.filename)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with z.open(info) as src, target.open("wb") as out:
                        while block := src.read(1 << 20):
                            total += len(block)
                            if total > max_bytes:
                                raise too_big
                            out.write(block)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as t:
                n = 0
                while (m := t.next()) is not None:  # streamed: a compressed tar is decompressed as it is read
                    t.members.clear()  # TarFile keeps every header it read; a tar of 100k files needs none of them
                    n += 1
                    if n > max_members:
                        raise too_many
                    if m.issym() or m.islnk():
                        raise InputError(f"{label}: member {m.name!r} is a link; the archive must hold files")
                    if m.isfile():
                        once(m.name)
                        total += m.size
                        if total > max_bytes:
                            raise too_big
                    t.extract(m, dest, filter="data")  # refuses absolute paths, '..' and devices
        else:
            raise InputError(f"{label}: not a zip or tar archive (or a corrupt one)")
    except tarfile.FilterError as e:
        raise InputError(f"{label}: member refused ({e})") from None
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, ValueError, RuntimeError,
            NotImplementedError, zlib.error) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{label}: corrupt archive ({type(e).__name__}: {e})") from None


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
           reconstruction: dict | bool | None = None, tenant: auth.Tenant = auth.LOCAL_TENANT) -> dict:
    """Validate the sequence at root (a directory under tmp) and create its job, the tenant's; returns the job
    record. `reconstruction`: fields of the 3D reconstruction, or False for none (default: on when camera.json is
    there). Every field is checked against its schema (schema.py) before anything else is read."""
    fields = schema.pipeline_fields(config or {})
    try:
        cfg = PipelineConfig.from_dict(fields)
    except (TypeError, ValueError) as e:
        raise InputError(f"field 'config': {e}") from None
    missing = jobs.missing_models(model_hub.required(cfg))
    if missing:
        raise InputError(f"field 'config': no worker has {', '.join(missing)}; give the workers of that stage the "
                         "weights in their HOI_MODELS_DIR (`hoi models pull`) before submitting such a job")
    recon = None
    if reconstruction is not False:
        from hoi.splat.reconstruction import recon_config

        recon = schema.recon_fields({} if reconstruction in (None, True) else reconstruction)
        try:
            recon = asdict(recon_config(recon))
        except (TypeError, ValueError) as e:
            raise InputError(f"field 'reconstruction': {e}") from None
    if cfg.masks == "gt":
        raise InputError("field 'config': masks='gt' is the benchmark's upper bound; the service takes no gt/")
    if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
        raise InputError(f"field 'chunk_size' = {chunk_size!r}; expected an integer >= 1")
    try:
        limits = settings().input_limits()
        targets = list_targets(root, limits)
        seqs = [load_sequence(root, limits=limits, target=t.name) for t in targets]
        if seqs[0].frame_files is None:
            frames_from_video(seqs[0])
            seqs[1:] = [load_sequence(root, limits=limits, target=t.name, check_masks=False) for t in targets[1:]]
        if any(s.body is not None and s.body.files is not None for s in seqs):  # body/ PLYs: one job-wide npz each
            for s in seqs:
                if s.body is not None:
                    body_to_npz(s.body)
            seqs = [load_sequence(root, limits=limits, target=t.name, check_masks=False) for t in targets]
    except InputError as e:
        raise relabel(e, tmp, label) from None
    name = None
    if root == tmp:  # an archive without a top folder: the sequence is named after the upload
        meta = json.loads((root / "meta.json").read_text())
        name = str(meta.get("name", PurePosixPath(label).name.split(".")[0]))[:256]
    desc = describe_job(seqs, name)
    if reconstruction not in (None, False) and not desc["camera"]:
        where = "camera.json" if "targets" not in desc else "camera/<name>.json for any target"
        raise InputError(f"field 'reconstruction': {label} has no {where}, which 3D reconstruction needs")
    if not desc["camera"]:
        recon = None

    job_id = uuid.uuid4().hex
    prefix = job_prefix(job_id) + "input/"
    objects = {prefix + n: (root / n).read_bytes() for n in job_files(desc)}
    objects[prefix + "sequence.json"] = json.dumps(desc).encode()
    chunks = jobs.chunk_ranges(desc["n_frames"], chunk_size)
    record = {"name": desc["name"], "frames": desc["n_frames"], "height": desc["height"], "width": desc["width"],
              "prompt": desc["prompt"], "fps": desc["fps"], "chunk_size": chunk_size, "n_chunks": len(chunks),
              "config": asdict(cfg), "recon": recon, "tenant": tenant.name}
    if job_targets(desc):
        record["targets"] = job_targets(desc)
    work = desc["n_frames"] * len(seqs)  # each target's frames are work of their own
    reserved = auth.reserve_frames(tenant, work)  # 429 when over the tenant's frames per day
    try:
        store.put_many(objects)
        jobs.create(job_id, record)
        from ..worker import write_manifest

        write_manifest(job_id)
        store_packs_and_enqueue(store, job_id, root, desc, chunks)
    except Exception:
        auth.release_frames(reserved, work)
        store.delete_prefix(job_prefix(job_id))
        jobs.db().delete(f"hoi:job:{job_id}")
        jobs.db().zrem("hoi:jobs", job_id)
        jobs.db().zrem(f"hoi:jobs:{tenant.name}", job_id)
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
        store.put(pack_key(job_id, g), tar_files(root, [n for t in frames for n in frame_files(desc, t)]))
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
    limit = settings().max_prompt_chars
    if len(prompt) > limit:
        raise InputError(f"field 'prompt': {len(prompt)} characters is over the limit of {limit} characters "
                         f"(HOI_MAX_PROMPT_CHARS = {limit})")
    (root / "meta.json").write_text(json.dumps({"prompt": prompt, "name": name}))
    return root


def _granted(prefix: str, tenant: auth.Tenant) -> bool:
    parts = prefix.rstrip("/").split("/")
    if not prefix or any(p in ("", ".", "..") for p in parts):
        return False
    return any(prefix.startswith(g) for g in tenant.grants)


def fetch_s3_input(url: str, dest: Path, store: Store, tenant: auth.Tenant = auth.LOCAL_TENANT) -> Path:
    """An s3://bucket/prefix/ in the service's bucket, under a prefix the tenant is granted -> a local data-contract
    directory. The prefix is listed first, and refused past HOI_S3_INPUT_MAX_OBJECTS objects or HOI_MAX_UPLOAD_MB
    bytes; nothing is downloaded until the listing is within both. A prefix that is not granted, does not exist or
    is empty gets one and the same refusal, so that the answer says nothing about what exists."""
    s = settings()
    refusal = InputError(f"field 'input': not an input you may read; expected s3://{store.bucket}/PREFIX/ holding "
                         f"a data-contract directory, under a prefix granted to you ({', '.join(tenant.grants)})")
    if not url.startswith("s3://"):
        raise refusal
    bucket, _, prefix = url[5:].partition("/")
    prefix = prefix.rstrip("/") + "/" if prefix else ""
    if bucket != store.bucket or not _granted(prefix, tenant):
        raise refusal
    max_objects, max_bytes = s.s3_input_max_objects, int(s.max_upload_mb * 2 ** 20)
    objects, size = [], 0
    for page in store.pages(prefix):  # refused as soon as a bound is passed, before the rest is listed
        objects += page.get("Contents", [])
        size += sum(o["Size"] for o in page.get("Contents", []))
        if len(objects) > max_objects:
            raise InputError(f"field 'input': {url} holds more than {max_objects} objects, over the limit of "
                             f"{max_objects} (HOI_S3_INPUT_MAX_OBJECTS = {max_objects})")
        if size > max_bytes:
            raise InputError(f"field 'input': {url} holds more than {s.max_upload_mb:g} MB, over the upload limit "
                             f"of {s.max_upload_mb:g} MB (HOI_MAX_UPLOAD_MB = {s.max_upload_mb:g})")
    rel = {o["Key"]: PurePosixPath(o["Key"][len(prefix):]) for o in objects if not o["Key"].endswith("/")}
    rel = {k: r for k, r in rel.items() if r.parts and ".." not in r.parts and not r.is_absolute()}
    if not rel:
        raise refusal
    root = dest / (PurePosixPath(prefix.rstrip("/")).name or "sequence")
    store.download({k: root.joinpath(*r.parts) for k, r in rel.items()})
    return root
