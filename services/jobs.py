"""Job state in Redis, chunk planning, and the coordinator that moves a job from stage to stage.

Redis holds what changes often (state, per-chunk progress); `jobs/{id}/manifest.json` in S3 is the durable record,
written when the job is accepted and when it ends, and enough to rebuild the Redis entry.

Keys: hoi:job:{id} (hash), hoi:job:{id}:chunks (hash "stage:i" -> JSON), hoi:job:{id}:done:{stage} (set of
finished chunk indices), hoi:jobs (sorted set by submission time), hoi:state:{state} (set of ids, for metrics),
hoi:models:{stage} (hash "KIND:PATH" -> worker: the learned backends that stage's workers reported at start).

What keeps a job from being stranded (the reaper, services/reaper.py, reads these): hoi:leases (sorted set
"id|stage|i" -> the time its lease ends; a running chunk's worker renews it, a chunk waiting for a retry holds it
through the wait), hoi:job:{id}:attempts (hash "stage:i" -> how many times the chunk started), hoi:ingest:{id} (a
key that lives while the gateway is still storing the job's input), hoi:cleanup (hash id -> what of an ended job's
S3 side, its manifest and its removals, is still to be done because S3 was unreachable when it ended),
hoi:worker:{name} (a key that lives while that worker's main process runs).
"""
from __future__ import annotations

import json
import time

import redis

from .settings import settings

STAGES = ("flow", "memory", "masking", "inpainting", "reconstruction")
STATES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = ("succeeded", "failed", "cancelled")


def chunk_ranges(n_frames: int, chunk_size: int) -> list[range]:
    """Core frames of each chunk. The halo (window frames on each side) is read, never written."""
    return [range(a, min(a + chunk_size, n_frames)) for a in range(0, n_frames, chunk_size)]


def stage_chunks(stage: str, n_chunks: int) -> int:
    """Chunks of a stage: the job-level stages (the clip's shape memory, the 3D reconstruction) run once a job."""
    return 1 if stage in ("memory", "reconstruction") else n_chunks


_redis = None


def db() -> redis.Redis:
    """The process's Redis client. Every command is retried with backoff for a few seconds when Redis is unreachable
    (a restart takes well under that), and no call waits longer than HOI_REDIS_TIMEOUT for an answer."""
    global _redis
    if _redis is None:
        from redis.backoff import ExponentialBackoff
        from redis.retry import Retry

        s = settings()
        _redis = redis.Redis.from_url(s.redis_url, decode_responses=True, socket_timeout=s.redis_timeout,
                                      socket_connect_timeout=s.redis_timeout, health_check_interval=10,
                                      retry=Retry(ExponentialBackoff(cap=1.0, base=0.1), s.redis_retries),
                                      retry_on_error=[redis.ConnectionError, redis.TimeoutError,
                                                      redis.exceptions.BusyLoadingError])
    return _redis


UNAVAILABLE = (redis.ConnectionError, redis.TimeoutError, redis.exceptions.BusyLoadingError)


def _key(job_id: str, *parts: str) -> str:
    return ":".join(("hoi:job", job_id) + parts)


def create(job_id: str, record: dict) -> None:
    """A new job, still being ingested: until the gateway has queued its last flow chunk (queue.send), the reaper
    leaves it alone while hoi:ingest:{id} lives, and fails it once that key expires (the gateway died)."""
    now = time.time()
    fields = {**record, "id": job_id, "state": "queued", "stage": STAGES[0], "created": now, "updated": now,
              "ingesting": True}
    p = db().pipeline()
    p.hset(_key(job_id), mapping={k: json.dumps(v) for k, v in fields.items()})
    p.set(f"hoi:ingest:{job_id}", 1, ex=max(1, round(settings().ingest_timeout)))
    p.zadd("hoi:jobs", {job_id: now})
    if record.get("tenant"):  # the tenant's own listing (services/auth.py)
        p.zadd(f"hoi:jobs:{record['tenant']}", {job_id: now})
    p.sadd("hoi:state:queued", job_id)
    p.execute()


def ingest_alive(job_id: str) -> None:
    """The gateway is still storing this job's input (each queued flow chunk says so)."""
    db().expire(f"hoi:ingest:{job_id}", max(1, round(settings().ingest_timeout)))


def ingested(job_id: str) -> None:
    p = db().pipeline()
    p.hset(_key(job_id), "ingesting", "false")
    p.delete(f"hoi:ingest:{job_id}")
    p.execute()


def _lease_member(job_id: str, stage: str, chunk: int) -> str:
    return f"{job_id}|{stage}|{chunk}"


def hold_lease(job_id: str, stage: str, chunk: int, seconds: float) -> None:
    """The chunk is taken care of for `seconds` from now (running, or waiting for its retry)."""
    db().zadd("hoi:leases", {_lease_member(job_id, stage, chunk): time.time() + seconds})


def drop_lease(job_id: str, stage: str, chunk: int) -> None:
    db().zrem("hoi:leases", _lease_member(job_id, stage, chunk))


def leases() -> dict[tuple[str, str, int], float]:
    out = {}
    for member, until in db().zrange("hoi:leases", 0, -1, withscores=True):
        job_id, stage, chunk = member.split("|")
        out[(job_id, stage, int(chunk))] = until
    return out


def started_attempt(job_id: str, stage: str, chunk: int) -> int:
    """Count one more start of the chunk; returns its number (1 for the first)."""
    return int(db().hincrby(_key(job_id, "attempts"), f"{stage}:{chunk}", 1))


def attempts(job_id: str, stage: str, chunk: int) -> int:
    return int(db().hget(_key(job_id, "attempts"), f"{stage}:{chunk}") or 0)


def done_chunks(job_id: str, stage: str) -> set[int]:
    return {int(i) for i in db().smembers(_key(job_id, "done", stage))}


def current_stage(job: dict) -> str | None:
    """The first stage with chunks not done (None: every stage is done)."""
    for stage in STAGES:
        if len(done_chunks(job["id"], stage)) < stage_chunks(stage, job["n_chunks"]):
            return stage
    return None


def cleanup_later(job_id: str, what: dict) -> None:
    """Remember the S3 side of an ended job that could not be done now (S3 unreachable); the reaper retries it."""
    old = db().hget("hoi:cleanup", job_id)
    db().hset("hoi:cleanup", job_id, json.dumps({**(json.loads(old) if old else {}), **what}))


def worker_alive(name: str, seconds: float) -> None:
    db().set(f"hoi:worker:{name}", 1, ex=max(1, round(seconds)))


def live_workers() -> list[str]:
    """Workers whose main process renewed its key lately; the ones that vanished (kill -9) are dropped here."""
    names = sorted(db().smembers("hoi:workers"))
    if not names:
        return []
    p = db().pipeline()
    for n in names:
        p.exists(f"hoi:worker:{n}")
    alive = [n for n, ok in zip(names, p.execute()) if ok]
    gone = set(names) - set(alive)
    if gone:
        db().srem("hoi:workers", *gone)
    return alive


def get(job_id: str) -> dict | None:
    raw = db().hgetall(_key(job_id))
    if not raw:
        return None
    job = {k: json.loads(v) for k, v in raw.items()}
    chunks = {k: json.loads(v) for k, v in db().hgetall(_key(job_id, "chunks")).items()}
    job["progress"] = {}
    for stage in STAGES:
        n = stage_chunks(stage, job["n_chunks"])
        per = [chunks.get(f"{stage}:{i}", {"state": "pending"}) for i in range(n)]
        job["progress"][stage] = {"chunks_done": sum(c["state"] == "done" for c in per), "chunks": n,
                                  "frames_done": sum(c.get("frames_done", 0) for c in per), "per_chunk": per}
    return job


def state(job_id: str) -> str | None:
    v = db().hget(_key(job_id), "state")
    return json.loads(v) if v else None


def update(job_id: str, **fields) -> None:
    fields["updated"] = time.time()
    db().hset(_key(job_id), mapping={k: json.dumps(v) for k, v in fields.items()})


def set_state(job_id: str, new: str, **fields) -> bool:
    """Move to `new` unless the job already ended; True when it moved. Watched, so two workers can't both end it."""
    with db().pipeline() as p:
        while True:
            try:
                p.watch(_key(job_id))
                old = p.hget(_key(job_id), "state")
                old = json.loads(old) if old else None
                if old is None or old in TERMINAL:
                    p.unwatch()
                    return False
                p.multi()
                p.hset(_key(job_id), mapping={k: json.dumps(v) for k, v in
                                              {**fields, "state": new, "updated": time.time()}.items()})
                p.srem(f"hoi:state:{old}", job_id)
                p.sadd(f"hoi:state:{new}", job_id)
                p.execute()
                return True
            except redis.WatchError:
                continue


def chunk_update(job_id: str, stage: str, chunk: int, **fields) -> None:
    key, field = _key(job_id, "chunks"), f"{stage}:{chunk}"
    old = db().hget(key, field)
    db().hset(key, field, json.dumps({**(json.loads(old) if old else {}), **fields}))


def chunk_done(job_id: str, stage: str, chunk: int) -> bool:
    """Record a finished chunk; True for exactly one call: the one that finished the stage's last chunk
    (a redelivered chunk adds nothing to the set, so it can't trigger the next stage twice)."""
    p = db().pipeline()
    p.sadd(_key(job_id, "done", stage), chunk)
    p.scard(_key(job_id, "done", stage))
    added, count = p.execute()
    n = stage_chunks(stage, json.loads(db().hget(_key(job_id), "n_chunks")))
    return bool(added) and count == n


def list_jobs(offset: int, limit: int, tenant: str | None = None) -> tuple[list[str], int]:
    key = f"hoi:jobs:{tenant}" if tenant else "hoi:jobs"
    return db().zrevrange(key, offset, offset + limit - 1), db().zcard(key)


def count_by_state() -> dict[str, int]:
    p = db().pipeline()
    for s in STATES:
        p.scard(f"hoi:state:{s}")
    return dict(zip(STATES, p.execute()))


def queue_depths() -> dict[str, int]:
    """Messages waiting per stage queue (Celery's Redis transport keeps each queue as a list of that name)."""
    p = db().pipeline()
    for q in STAGES:
        p.llen(q)
    return dict(zip(STAGES, p.execute()))


def restore(job_id: str, manifest: dict) -> None:
    """Rebuild the Redis entry of a job from its S3 manifest (Redis lost it: a restart without persistence). A job
    that had not ended comes back with no chunk done; the reaper finds its chunks in no queue and queues them
    again, so it runs again from its stored input (chunk tasks are idempotent, the output is the same bytes)."""
    record = {k: manifest[k] for k in ("name", "frames", "height", "width", "fps", "chunk_size", "n_chunks", "config",
                                       "recon", "prompt", "targets", "tenant") if k in manifest}
    now = manifest.get("created", time.time())
    fields = {**record, "id": job_id, "state": manifest["status"], "stage": manifest.get("stage", STAGES[-1]),
              "created": now, "updated": manifest.get("updated", now)}
    if manifest.get("error"):
        fields["error"] = manifest["error"]
    if manifest["status"] not in TERMINAL:  # the reaper checks its input was stored whole before it runs again
        fields["ingesting"] = True
    p = db().pipeline()
    p.hset(_key(job_id), mapping={k: json.dumps(v) for k, v in fields.items()})
    p.zadd("hoi:jobs", {job_id: now})
    if manifest.get("tenant"):
        p.zadd(f"hoi:jobs:{manifest['tenant']}", {job_id: now})
    p.sadd(f"hoi:state:{manifest['status']}", job_id)
    p.execute()


def report_models(stages, specs: list[str], worker: str) -> None:
    """A worker's learned backends (hoi.models.hub.scan), under each stage it consumes. Kept when the worker stops: a
    stage scaled to zero comes back with the same weights, and jobs for it may queue meanwhile."""
    if not specs:
        return
    p = db().pipeline()
    for stage in stages:
        p.hset(f"hoi:models:{stage}", mapping={s: worker for s in specs})
    p.execute()


def worker_models() -> dict[str, list[str]]:
    """The learned backends each stage's workers reported."""
    return {stage: sorted(db().hkeys(f"hoi:models:{stage}")) for stage in STAGES}


def missing_models(needed: dict[str, list[str]]) -> list[str]:
    """Of the learned backends a job needs by stage, those no worker of that stage reported."""
    return [f"{spec} (stage {stage})" for stage, specs in needed.items() for spec in specs
            if not db().hexists(f"hoi:models:{stage}", spec)]
