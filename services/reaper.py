"""The reaper: no job is stranded, whatever died. It runs as a thread of the gateway (one at a time across gateway
replicas, by a lock in Redis), every HOI_REAPER_SECONDS, and compares what each unfinished job needs with what is
taking care of it:

- a chunk of the job's current stage (the first with chunks not done) is taken care of when its lease lives (a
  worker runs it, or it waits for its retry), or when its message is in the broker (waiting in the stage's list, or
  delivered a moment ago). A chunk whose lease ran out is queued again (its worker died: kill -9, out of memory, a
  hard time limit, a Redis outage in its error path) until its attempts are used up, and then the job fails with the
  stage and chunk named. A chunk in neither place for two passes (its message was lost: the broker restarted, a
  hand-over failed halfway) is queued again without using up an attempt.
- a job whose every stage is done but which did not end (the last chunk's hand-over failed) is finished.
- a job still being ingested whose gateway stopped saying so (hoi:ingest:{id} expired): resumed when its whole input
  is stored, else failed with that reason.
- an ended job whose S3 side (removals, manifest) could not be done because S3 was unreachable: done now.
- after Redis lost its data (restarted without persistence): the jobs that had not ended are restored from their S3
  manifests, and then run again from their stored input.
- the folders that dead processes left in the temporary directory are removed.

Chunk tasks are idempotent, so a chunk queued again while its first run still goes on costs time, never bytes.
"""
from __future__ import annotations

import base64
import json
import logging
import threading
import time
import uuid

from . import jobs, metrics
from .settings import settings
from .storage import job_prefix, pack_groups, shared_store

log = logging.getLogger("hoi.reaper")

WAITING = float("inf")  # a message waiting in a stage's list (not yet delivered)


def _chunk_of(raw: str) -> tuple[str, str, int] | None:
    """(job id, stage, chunk) of one message as kombu's Redis transport stores it: a JSON envelope whose body is the
    base64 JSON [args, kwargs, embed] of the task (an unacked entry is [envelope, exchange, routing key])."""
    try:
        m = json.loads(raw)
        if isinstance(m, list):
            m = m[0]
        task = m["headers"]["task"]
        if not task.startswith("hoi."):
            return None
        body = m["body"]
        if m.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        return str(args[0]), task[4:], int(args[1])
    except (ValueError, KeyError, IndexError, TypeError):
        return None


def broker_chunks() -> dict[tuple[str, str, int], float]:
    """Every chunk message in the broker: WAITING in a stage's list, or the time it was delivered to a worker that
    has not acked it (kombu's `unacked` hash and `unacked_index` sorted set)."""
    db = jobs.db()
    out: dict[tuple[str, str, int], float] = {}
    delivered = dict(db.zrange("unacked_index", 0, -1, withscores=True))
    for tag, raw in db.hgetall("unacked").items():
        key = _chunk_of(raw)
        if key:
            out[key] = delivered.get(tag, 0.0)
    for stage in jobs.STAGES:
        for raw in db.lrange(stage, 0, -1):
            key = _chunk_of(raw)
            if key:
                out[key] = WAITING
    return out


def _record(job_id: str) -> dict | None:
    raw = jobs.db().hgetall(f"hoi:job:{job_id}")
    return {k: json.loads(v) for k, v in raw.items()} if raw else None


def _input_complete(job_id: str, job: dict) -> bool:
    st = shared_store()
    keys = {o["Key"] for o in st.list(job_prefix(job_id) + "input/")}
    packs = {f"{job_prefix(job_id)}input/packs/{g:05d}.tar" for g in pack_groups(range(job["frames"]))}
    return f"{job_prefix(job_id)}input/sequence.json" in keys and packs <= keys


class Reaper:
    """One reaper's memory across passes: when each chunk was first seen taken care of by nothing."""

    def __init__(self):
        self.missing: dict[tuple[str, str, int], float] = {}
        self.passes = 0

    def once(self) -> list[str]:
        """One pass; returns what it did, one line per action (also logged)."""
        from .worker import fail_job, finish_job, give_up, remove_dead_dirs, settle

        s, db, now = settings(), jobs.db(), time.time()
        done: list[str] = []

        def did(line: str, reason: str) -> None:
            log.warning("reaper: %s", line)
            metrics.REAPED.labels(reason).inc()
            done.append(line)

        if not db.exists("hoi:epoch"):
            restored = restore_unfinished()
            db.set("hoi:epoch", uuid.uuid4().hex)
            for job_id in restored:
                did(f"job {job_id}: restored from its manifest after Redis lost its data", "restored")

        for job_id, raw in db.hgetall("hoi:cleanup").items():
            what = json.loads(raw)
            db.hdel("hoi:cleanup", job_id)  # settle() puts it back when S3 is still unreachable
            if settle(job_id, what.get("discard", False), what.get("manifest", True), **what.get("extra", {})):
                did(f"job {job_id}: its S3 side (removals, manifest) done now that S3 answers", "settled")

        leases = jobs.leases()
        active = db.sunion("hoi:state:queued", "hoi:state:running")
        broker = None
        for job_id in sorted(active):
            job = _record(job_id)
            if job is None or job.get("state") in jobs.TERMINAL:
                db.srem("hoi:state:queued", job_id)
                db.srem("hoi:state:running", job_id)
                continue
            if job.get("ingesting"):
                if db.exists(f"hoi:ingest:{job_id}"):
                    continue  # the gateway is storing its input
                if _input_complete(job_id, job):
                    jobs.ingested(job_id)  # its chunks not queued yet are found missing below, next pass
                    did(f"job {job_id}: its gateway stopped after storing the input; resumed", "ingest_resumed")
                else:
                    # the part of the input it stored, and its temporary folder if it was on this machine, removed
                    # before the job reads as failed: a client that saw the state and listed the job found them
                    try:
                        shared_store().delete_prefix(job_prefix(job_id) + "input/")
                    except Exception as e:
                        log.warning("job %s: its partial input not removed yet: %s", job_id, e)
                    remove_dead_dirs()
                    fail_job(job_id, "ingest", 0, "the gateway stopped while storing the job's input (it was killed "
                             "or restarted mid-upload); submit the job again")
                    did(f"job {job_id}: its gateway stopped mid-ingest; failed", "ingest_failed")
                continue
            stage = jobs.current_stage(job)
            if stage is None:
                finish_job(job_id)
                did(f"job {job_id}: every stage done but the job had not ended; finished", "finished")
                continue
            finished = jobs.done_chunks(job_id, stage)
            for i in range(jobs.stage_chunks(stage, job["n_chunks"])):
                key = (job_id, stage, i)
                if i in finished:
                    continue
                until = leases.get(key)
                if until is not None and until > now:
                    self.missing.pop(key, None)
                    continue
                if until is not None:  # its worker stopped renewing the lease
                    tried = jobs.attempts(job_id, stage, i)
                    if tried >= s.task_max_retries + 1:  # as the worker gives up: its error on the chunk too
                        give_up(job_id, stage, i, f"its worker stopped (killed, out of memory, or past the time "
                                f"limit of {s.task_time_limit} s) on each of its {tried} attempts")
                        did(f"job {job_id}: chunk {stage}:{i} lost its worker {tried} times; failed", "failed")
                        break
                    jobs.drop_lease(job_id, stage, i)
                    jobs.chunk_update(job_id, stage, i, state="queued again")
                    from .queue import requeue

                    requeue(job_id, stage, i)
                    did(f"job {job_id}: chunk {stage}:{i} lost its worker (lease ran out); queued again",
                        "lease_expired")
                    continue
                if broker is None:
                    broker = broker_chunks()
                delivered = broker.get(key)
                if delivered is not None and (delivered == WAITING or now - delivered < s.lease_seconds):
                    self.missing.pop(key, None)
                    continue
                first = self.missing.setdefault(key, now)
                if now - first >= 1.5 * s.reaper_seconds:
                    self.missing.pop(key, None)
                    from .queue import requeue

                    requeue(job_id, stage, i)
                    did(f"job {job_id}: chunk {stage}:{i} was in no queue; queued again", "lost_message")

        for (job_id, stage, i), until in leases.items():  # leases of chunks that ended, left by an outage
            if job_id not in active and until < now:
                jobs.drop_lease(job_id, stage, i)
        self.missing = {k: v for k, v in self.missing.items() if k[0] in active}
        self.passes += 1
        if self.passes % max(1, round(30 / s.reaper_seconds)) == 1:
            remove_dead_dirs()
        return done


def restore_unfinished() -> list[str]:
    """The jobs whose manifest says they had not ended and which Redis no longer has, restored (jobs.restore): they
    run again from their stored input, or fail if their input was never stored whole."""
    st = shared_store()
    restored = []
    for page in st.pages("jobs/", delimiter="/"):
        for p in page.get("CommonPrefixes", []):
            job_id = p["Prefix"][len("jobs/"):].rstrip("/")
            if jobs.db().exists(f"hoi:job:{job_id}"):
                continue
            try:
                manifest = json.loads(st.get(job_prefix(job_id) + "manifest.json"))
            except KeyError:
                continue
            if manifest.get("status") not in jobs.TERMINAL:
                jobs.restore(job_id, manifest)
                restored.append(job_id)
    return restored


class ReaperThread(threading.Thread):
    """The reaper inside a gateway process. Replicas take turns by a lock in Redis that lives three passes."""

    def __init__(self):
        super().__init__(daemon=True, name="reaper")
        self.stop = threading.Event()
        self.token = uuid.uuid4().hex
        self.reaper = Reaper()

    def _lock(self) -> bool:
        db, ttl = jobs.db(), max(1, int(settings().reaper_seconds * 3 * 1000))
        if db.set("hoi:reaper", self.token, nx=True, px=ttl):
            return True
        if db.get("hoi:reaper") == self.token:
            db.pexpire("hoi:reaper", ttl)
            return True
        return False

    def run(self) -> None:
        while not self.stop.wait(settings().reaper_seconds):
            try:
                if self._lock():
                    self.reaper.once()
            except Exception as e:  # Redis or S3 unreachable: the next pass tries again
                log.warning("reaper pass skipped: %s: %s", type(e).__name__, e)


def main() -> None:
    """`python -m services.reaper`: the reaper on its own, for a deployment that runs it apart from the gateway."""
    logging.basicConfig(level=logging.INFO)
    t = ReaperThread()
    t.start()
    t.join()


if __name__ == "__main__":
    main()
