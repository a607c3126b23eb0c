"""What every stage worker does around its step: fetch the chunk's inputs from S3, run the core function, store
the results, report progress, retry or fail the job, and hand the job to the next stage.

A chunk's task is idempotent: it writes the same keys with the same bytes whenever it runs.

While a chunk runs, a thread renews its lease in Redis (jobs.hold_lease); when the process dies the renewals stop,
and the reaper (services/reaper.py) queues the chunk again. S3 or Redis being unreachable is not the chunk's fault:
such a failure is retried without using up one of its attempts, for up to HOI_OUTAGE_SECONDS. When Redis itself is
gone in the error path, the chunk is left to its lease.
"""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
import socket
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import MutableMapping
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Callable

import numpy as np
from hoi.amodal.btf_warping import unpack_motions
from hoi.amodal.deformable import body_motions
from hoi.amodal.pipeline import PipelineConfig, backends, versions
from hoi.amodal.shape_memory import ShapeMemory
from hoi.contract import InputError, Sequence, encode_png, open_described

from . import jobs, metrics
from .queue import enqueue
from .settings import settings
from .storage import (
    Missing,
    Store,
    decode_npz,
    encode_npz,
    job_prefix,
    pack_groups,
    pack_key,
    shared_store,
    unavailable,
    untar_files,
)
from .targets import job_files, keyed, target_descs

log = logging.getLogger("hoi.worker")


def handoff_key(job_id: str, kind: str, chunk: int) -> str:
    """What stage chunk `chunk` hands on: kind 'motion' (flow), 'memory' (the memory stage, for chunk `chunk` of the
    stages after it), 'masks' (masking), 'completed' (inpainting); with several targets each target's own,
    'masks/<name>' (targets.keyed)."""
    return f"{job_prefix(job_id)}work/{kind}/{chunk:04d}.npz"


def output_key(job_id: str, rel: str) -> str:
    return f"{job_prefix(job_id)}output/{rel}"


class Cancelled(Exception):
    """A chunk stopped because its job ended meanwhile (cancelled, or failed in another chunk)."""


@dataclass
class Chunk:
    """One chunk of one job, as a stage task sees it."""

    job_id: str
    stage: str
    index: int
    job: dict  # the Redis record
    desc: dict  # input/sequence.json
    store: Store
    workdir: Path
    stopped: bool = False
    reported: float = 0.0  # when progress was last written
    checked: float = 0.0  # when the job's state was last read

    @cached_property
    def config(self) -> PipelineConfig:  # the gateway validated it; each stage loads only the backends it runs
        return PipelineConfig.from_dict(self.job["config"])

    @property
    def core(self) -> range:
        return self.job_chunk(self.index)

    def halo(self) -> range:
        """Core frames plus the window on each side, clamped: every core frame sees its full window."""
        n, T = self.config.window, self.desc["n_frames"]
        return range(max(0, self.core.start - n), min(T, self.core.stop + n))

    def sequences(self, frames: range) -> list[Sequence]:
        """The input's targets, each as the Sequence `hoi run` makes of it (one, in the single-target layout), with
        only the packs holding `frames` (and the job-wide files) on local disk. Packs this worker fetched for an
        earlier chunk of the job are not fetched again; the targets share one store of decoded frames."""
        prefix = job_prefix(self.job_id) + "input/"
        root = input_cache(self.job_id)
        self.store.download({prefix + n: root / n for n in job_files(self.desc) if not (root / n).exists()})
        missing = [g for g in pack_groups(frames) if not (root / f".pack-{g}").exists()]
        for g, data in zip(missing, self.store.get_many([pack_key(self.job_id, g) for g in missing]).values()):
            untar_files(data, root)
            (root / f".pack-{g}").touch()  # after the files: a pack is there whole or not at all
        return [open_described(root, d, decoded=DECODED.of_job(self.job_id)) for d in target_descs(self.desc)]

    def job_chunk(self, i: int) -> range:
        """Core frames of chunk i of this job."""
        return jobs.chunk_ranges(self.desc["n_frames"], self.job["chunk_size"])[i]

    def chunks_of(self, frames: range) -> list[int]:
        """Indices of the chunks whose core frames meet `frames`."""
        return [i for i, r in enumerate(jobs.chunk_ranges(self.desc["n_frames"], self.job["chunk_size"]))
                if r.start < frames.stop and frames.start < r.stop]

    def handed_each(self, kind: str, frames: range) -> list[dict[str, np.ndarray]]:
        """What each of the previous stage's chunks meeting `frames` handed on."""
        keys = [handoff_key(self.job_id, kind, i) for i in self.chunks_of(frames)]
        return [decode_npz(data) for data in self.store.get_many(keys).values()]

    def handed(self, kind: str, frames: range) -> dict[str, np.ndarray]:
        """The same, merged (for hand-offs keyed by frame)."""
        return {k: v for arrays in self.handed_each(kind, frames) for k, v in arrays.items()}

    def hand_on(self, kind: str, arrays: dict[str, np.ndarray], index: int | None = None) -> None:
        """Store what this chunk hands on (a job-level stage hands each chunk of the next stage its own `index`)."""
        self.store.put(handoff_key(self.job_id, kind, self.index if index is None else index), encode_npz(arrays))

    def memory(self, target: str | None = None) -> ShapeMemory | None:
        """A target's shape memory over this chunk's core frames, as the memory stage handed it on (None when the
        job's config has none)."""
        arrays = decode_npz(self.store.get(handoff_key(self.job_id, keyed("memory", target), self.index)))
        return ShapeMemory.unpack(arrays) if arrays else None

    def motions(self, pairs: range, seq) -> Callable:
        """A MotionSource reading the flow stage's pair motions of a target (seq: its Sequence, whose body/ makes a
        person's mesh motions again); fetched on first use (with points, the masking stage never asks)."""
        cache: dict[int, tuple] = {}

        def source(k: int):
            if not cache:
                for arrays in self.handed_each(keyed("motion", seq.target), pairs):
                    cache.update(unpack_motions(arrays, body_motions(seq)))
            return cache[k]

        return source

    def should_stop(self) -> bool:
        """Asked at every frame boundary: a cancelled or failed job stops its running chunks. Redis is asked at most
        every 0.25 s (a round trip per frame cost ~3% of a job), so a chunk stops within a quarter second."""
        now = time.monotonic()
        if not self.stopped and now - self.checked >= 0.25:
            self.checked = now
            self.stopped = jobs.state(self.job_id) in jobs.TERMINAL
        return self.stopped

    def progress(self, frames_done: int) -> None:
        """At most twice a second: a status poll needs no more, and each update is two Redis round trips."""
        now = time.monotonic()
        if now - self.reported >= 0.5:
            self.reported = now
            jobs.chunk_update(self.job_id, self.stage, self.index, frames_done=frames_done)


def png_array(img: np.ndarray) -> np.ndarray:
    """An image as its PNG bytes, in an array (hand-off objects are npz)."""
    return np.frombuffer(encode_png(img), np.uint8)


@lru_cache(maxsize=16)
def described(st: Store, job_id: str) -> dict:
    """A job's input/sequence.json, read once per process: it never changes after submission."""
    return json.loads(st.get(job_prefix(job_id) + "input/sequence.json"))


class DecodedCache:
    """The decoded input arrays (frames, masks, point clouds) of recent jobs in this process, within a byte budget,
    least recently used out first. One worker runs a job's chunks of every stage it consumes, and each chunk reads
    its halo too: without it a frame is decoded up to 5 times (flow, masking, inpainting, halos of two chunks)."""

    def __init__(self, budget_bytes: int):
        self.items: OrderedDict = OrderedDict()
        self.budget, self.size = budget_bytes, 0

    def of_job(self, job_id: str) -> "_JobView":
        return _JobView(self, job_id)

    def put(self, key, value: np.ndarray) -> None:
        if key in self.items:
            self.size -= self.items.pop(key).nbytes
        self.items[key] = value
        self.size += value.nbytes
        while self.size > self.budget and self.items:
            self.size -= self.items.popitem(last=False)[1].nbytes


class _JobView(MutableMapping):
    """One job's entries of a DecodedCache, keyed as a Sequence keys them: (kind, t)."""

    def __init__(self, cache: DecodedCache, job_id: str):
        self.cache, self.job_id = cache, job_id

    def __getitem__(self, key):
        value = self.cache.items[(self.job_id, key)]
        self.cache.items.move_to_end((self.job_id, key))
        return value

    def __setitem__(self, key, value):
        self.cache.put((self.job_id, key), value)

    def __delitem__(self, key):
        self.cache.size -= self.cache.items.pop((self.job_id, key)).nbytes

    def __iter__(self):
        return (k[1] for k in list(self.cache.items) if k[0] == self.job_id)

    def __len__(self):
        return sum(1 for k in self.cache.items if k[0] == self.job_id)


DECODED = DecodedCache(int(settings().decoded_cache_mb * 2**20))


def cache_base() -> Path:
    """This process's folder of input files: hoi-cache-PID in HOI_CACHE_DIR, or in the temporary directory. Its own
    even in a folder that several processes share: each removes its least recently used jobs, which another's
    chunk may still be reading."""
    return Path(settings().cache_dir or tempfile.gettempdir()) / f"hoi-cache-{os.getpid()}"


def input_cache(job_id: str) -> Path:
    """This worker's folder of a job's input files; the folders of all but the most recent jobs are removed."""
    s = settings()
    base = cache_base()
    root = base / job_id / "input"
    root.mkdir(parents=True, exist_ok=True)
    os.utime(root.parent)
    jobs_by_use = sorted(base.iterdir(), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in jobs_by_use[s.cache_jobs:]:
        shutil.rmtree(old, ignore_errors=True)
    return root


store = shared_store


_PID_DIR = re.compile(r"^hoi-[a-z_]+-(\d+)(?:-.+)?$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_dead_dirs(root: Path | None = None) -> list[str]:
    """Remove the folders that processes which no longer run left in the temporary directory: a worker's input
    cache (hoi-cache-PID), a chunk's scratch folder (hoi-STAGE-PID-*), an upload being unpacked (hoi-upload-PID-*).
    Called when a worker or the gateway starts, by `hoi stack down`, and by the reaper; returns what went. Without a
    root: the temporary directory, and HOI_CACHE_DIR where one is set."""
    roots = [Path(root)] if root else [Path(tempfile.gettempdir())] + (
        [Path(settings().cache_dir)] if settings().cache_dir else [])
    gone, entries = [], []
    for r in roots:
        try:
            entries += list(r.iterdir())
        except OSError:
            pass
    for d in entries:
        m = _PID_DIR.match(d.name)
        if m and d.is_dir() and not d.is_symlink() and not _alive(int(m.group(1))):
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d.name)
    return gone


def lost_input(e: BaseException) -> bool:
    """An input object gone from S3: the gateway stored it whole before queuing the job, so it was lost since."""
    return isinstance(e, Missing) and "/input/" in str(e.args[0])


def public_message(e: BaseException) -> str:
    """A chunk's error as the client sees it: the worker's own folders (its cache, its scratch folders) are cut
    from the paths, which then read as the input's own names (input/frames/00010.png)."""
    m = f"{type(e).__name__}: {e}"
    if lost_input(e):
        m = f"the job's input is lost: {e} (an object store restarted without its data?); submit the job again"
    m = re.sub(re.escape(str(cache_base())) + r"/[0-9a-f]+/input/", "input/", m)
    m = re.sub(r"(?:/[^\s'\"]*)?/hoi-cache-\d+/[0-9a-f]+/input/", "input/", m)
    m = re.sub(r"(?:/[^\s'\"]*)?/hoi-[a-z_]+-\d+-[^/\s'\"]+/", "", m)
    s = settings()
    if s.s3_endpoint_url:  # the object store's internal address, as the key's s3:// name
        m = m.replace(f"{s.s3_endpoint_url.rstrip('/')}/{s.s3_bucket}/", f"s3://{s.s3_bucket}/")
        m = m.replace(s.s3_endpoint_url.rstrip("/"), "S3")
    return m.replace(tempfile.gettempdir() + "/", "")


class Heartbeat:
    """Renews a chunk's lease every third of HOI_LEASE_SECONDS from a thread of the process that runs it: when that
    process dies (kill -9, out of memory, a hard time limit), the renewals stop and the lease runs out."""

    def __init__(self, job_id: str, stage: str, index: int):
        self.args, self.stop = (job_id, stage, index), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name=f"lease-{stage}-{index}")

    def _run(self) -> None:
        lease = settings().lease_seconds
        while not self.stop.wait(lease / 3):
            try:
                jobs.hold_lease(*self.args, lease)
            except Exception as e:  # Redis unreachable: the next beat tries again
                log.warning("lease of chunk %s not renewed: %s", self.args, e)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2)


def run_chunk(task, stage: str, job_id: str, index: int, work: Callable[[Chunk], tuple[int, dict]]) -> None:
    """Run `work` on one chunk. work returns (frames finished, per-step seconds)."""
    s = settings()
    current = jobs.state(job_id)
    if current is None or current in jobs.TERMINAL:
        log.info("job %s is %s: chunk %s:%d dropped", job_id, current or "unknown", stage, index)
        jobs.drop_lease(job_id, stage, index)
        return
    jobs.hold_lease(job_id, stage, index, s.lease_seconds)
    attempt = jobs.started_attempt(job_id, stage, index)
    if attempt > s.task_max_retries + 1:
        # the attempts are used up, and the last one never reported: its process died (the pool child killed, out
        # of memory), and the broker handed the chunk out again at once (task_reject_on_worker_lost), before its
        # lease could run out for the reaper to count. Without this the chunk ran again forever
        give_up(job_id, stage, index, f"its worker stopped (killed, out of memory, or past the time limit of "
                f"{s.task_time_limit} s) during attempt {attempt - 1}, the last of {s.task_max_retries + 1}")
        return
    jobs.set_state(job_id, "running", stage=stage)
    jobs.chunk_update(job_id, stage, index, state="running", worker=task.request.hostname or socket.gethostname(),
                      attempt=attempt, started=round(time.time(), 3))
    st = store()
    started = time.perf_counter()
    try:
        with Heartbeat(job_id, stage, index), \
                tempfile.TemporaryDirectory(prefix=f"hoi-{stage}-{os.getpid()}-") as tmp:
            chunk = Chunk(job_id, stage, index, jobs.get(job_id), described(st, job_id), st, Path(tmp))
            frames, steps = work(chunk)
    except Exception as e:  # any failure of a chunk: retried a bounded number of times, then the job fails
        chunk_failed(task, stage, job_id, index, attempt, e)
        return
    seconds = time.perf_counter() - started
    chunk.checked = 0.0  # asked afresh, not throttled: a job cancelled since the last frame's check counts
    if chunk.should_stop():  # cancelled (or failed elsewhere) mid-chunk: remove what it may have written after cleanup
        settle(job_id, discard=True, manifest=False)
        stopped(job_id, stage, index)
        return
    metrics.CHUNK_SECONDS.labels(stage).observe(seconds)
    metrics.FRAMES.labels(stage).inc(frames)
    for step, v in steps.items():
        metrics.STAGE_SECONDS.labels(stage, step).inc(v)
    jobs.chunk_update(job_id, stage, index, state="done", frames_done=frames, seconds=round(seconds, 3),
                      finished=round(time.time(), 3), outage_since=None,
                      steps={k: round(v, 4) for k, v in steps.items()})
    # from here on a Redis outage leaves the lease behind: the reaper sees the chunk done and queues what follows
    if jobs.chunk_done(job_id, stage, index):
        following = jobs.STAGES.index(stage) + 1
        if following < len(jobs.STAGES):
            nxt = jobs.STAGES[following]
            jobs.update(job_id, stage=nxt)
            enqueue(job_id, nxt, jobs.stage_chunks(nxt, chunk.job["n_chunks"]))
        else:
            finish_job(job_id)
    jobs.drop_lease(job_id, stage, index)


def stopped(job_id: str, stage: str, index: int) -> None:
    """A chunk that let go of its job, cancelled or failed elsewhere: its record says so, not "running" (unless the
    reaper failed this very chunk meanwhile: its record says why the job failed)."""
    record = json.loads(jobs.db().hget(f"hoi:job:{job_id}:chunks", f"{stage}:{index}") or "{}")
    if record.get("state") != "failed":
        jobs.chunk_update(job_id, stage, index, state="stopped", finished=round(time.time(), 3))
    jobs.drop_lease(job_id, stage, index)


def chunk_failed(task, stage: str, job_id: str, index: int, attempt: int, e: Exception) -> None:
    """A chunk raised: retry it (S3 or Redis unreachable: without using up an attempt, for up to
    HOI_OUTAGE_SECONDS), or fail the job once its attempts are used up, or at once when a retry would meet the same
    error (bad input, or input lost from S3). A Redis outage here leaves it to its lease."""
    from celery.exceptions import Retry

    s = settings()
    message = public_message(e)
    try:
        if jobs.state(job_id) in jobs.TERMINAL:  # cancelled or failed elsewhere: nothing to retry
            stopped(job_id, stage, index)
            return
        if unavailable(e) or isinstance(e, jobs.UNAVAILABLE):
            since = (json.loads(jobs.db().hget(f"hoi:job:{job_id}:chunks", f"{stage}:{index}") or "{}")
                     .get("outage_since")) or time.time()
            if time.time() - since < s.outage_seconds:
                jobs.db().hincrby(f"hoi:job:{job_id}:attempts", f"{stage}:{index}", -1)  # not the chunk's fault
                countdown = min(max(s.retry_backoff, 0.5) * 2 ** min(task.request.retries, 3), 10)
                jobs.chunk_update(job_id, stage, index, state="waiting for storage", error=message,
                                  outage_since=since)
                log.warning("chunk %s:%d of job %s: storage unreachable, retrying in %.1fs: %s", stage, index,
                            job_id, countdown, message)
                jobs.hold_lease(job_id, stage, index, countdown + s.lease_seconds)
                raise task.retry(exc=e, countdown=countdown, max_retries=None)
            message = f"{message} (storage unreachable for over {s.outage_seconds:g} s)"
        if attempt < s.task_max_retries + 1 and not (isinstance(e, InputError) or lost_input(e)):  # these recur
            metrics.RETRIES.labels(stage).inc()
            jobs.chunk_update(job_id, stage, index, state="retrying", error=message)
            log.warning("chunk %s:%d of job %s failed (attempt %d), retrying: %s", stage, index, job_id, attempt,
                        message)
            countdown = s.retry_backoff * 2 ** (attempt - 1)
            jobs.hold_lease(job_id, stage, index, countdown + s.lease_seconds)
            raise task.retry(exc=e, countdown=countdown, max_retries=None)
        give_up(job_id, stage, index, message)
    except Retry:
        raise
    except Exception as e2:  # Redis (or the broker) unreachable here too: the lease runs out, the reaper re-queues
        log.error("chunk %s:%d of job %s failed (%s) and could not be handled (%s): left to its lease", stage, index,
                  job_id, message, e2)


def settle(job_id: str, discard: bool, manifest: bool = True, **extra) -> bool:
    """The S3 side of a job that ended: its intermediates removed (with `discard`, its outputs too) and its manifest
    written. When S3 is unreachable this is left to the reaper (hoi:cleanup), so the job ends in Redis now and its
    manifest follows once S3 is back. True when done now."""
    try:
        st = store()
        st.delete_prefix(job_prefix(job_id) + "work/")
        if discard:
            st.delete_prefix(job_prefix(job_id) + "output/")
        if manifest:
            write_manifest(job_id, **extra)
        return True
    except Exception as e:
        log.warning("job %s: S3 side of its end left to the reaper: %s", job_id, e)
        jobs.cleanup_later(job_id, {"discard": discard, "manifest": manifest, "extra": extra})
        return False


def write_manifest(job_id: str, **extra) -> dict:
    job = jobs.get(job_id) or {}
    manifest = {k: job[k] for k in ("id", "name", "state", "stage", "frames", "height", "width", "fps", "prompt",
                                    "targets", "chunk_size", "n_chunks", "config", "recon", "backends", "versions",
                                    "created", "updated", "error", "tenant", "self_consistency") if k in job}
    manifest["status"] = manifest.pop("state", None)
    if "name" in manifest:  # hoi run's names for the same, so a script reads either output alike
        manifest["sequence"] = manifest["name"]
    if "height" in manifest:
        manifest["size"] = [manifest["height"], manifest["width"]]
    manifest.update(extra)
    store().put(job_prefix(job_id) + "manifest.json", json.dumps(manifest, indent=2).encode(), "application/json")
    return manifest


def give_up(job_id: str, stage: str, index: int, message: str) -> None:
    """The chunk is not tried again: it and its job fail with `message`."""
    metrics.FAILURES.labels(stage).inc()
    jobs.chunk_update(job_id, stage, index, state="failed", error=message)
    fail_job(job_id, stage, index, message)
    jobs.drop_lease(job_id, stage, index)


def fail_job(job_id: str, stage: str, index: int, message: str) -> None:
    """The job fails with its stage and chunk named; nothing half-written stays behind (only input and manifest)."""
    error = {"stage": stage, "chunk": index, "message": message}
    if jobs.set_state(job_id, "failed", error=error):
        log.error("job %s failed in stage %s, chunk %d: %s", job_id, stage, index, message)
        settle(job_id, discard=True)


def finish_job(job_id: str) -> None:
    """The last stage is done: the job succeeds, its intermediates go, its manifest says what ran."""
    job = jobs.get(job_id)
    steps: dict[str, float] = {}
    for stage in jobs.STAGES:
        for c in job["progress"][stage]["per_chunk"]:
            for k, v in c.get("steps", {}).items():
                steps[f"{stage}.{k}"] = round(steps.get(f"{stage}.{k}", 0.0) + v, 4)
    cfg = PipelineConfig.from_dict(job["config"])
    fields, end = {"backends": backends(cfg), "versions": versions()}, {"stage_seconds": steps, "finished": time.time()}
    # The final manifest is written before the job reads as succeeded: written after, a client that saw the state
    # could list the submission's manifest and download the final one (a size that disagrees with its listing).
    try:
        write_manifest(job_id, status="succeeded", **fields, **end)
        written = True
    except Exception:  # S3 unreachable: settle below leaves it to the reaper
        written = False
    if jobs.set_state(job_id, "succeeded", **fields):
        settle(job_id, discard=False, manifest=not written, **end)
    elif jobs.state(job_id) != "succeeded":  # ended meanwhile (a cancel): its manifest may have gone in before ours,
        settle(job_id, discard=True)  # so it is written again
    # else another finish_job (the reaper's, racing the last chunk's) won: the job succeeded, its outputs stay


def task_options() -> dict:
    """Options every chunk task shares (the time limits and acks come from the app's config)."""
    return {"bind": True, "max_retries": settings().task_max_retries, "acks_late": True}
