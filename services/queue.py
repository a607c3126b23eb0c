"""The Celery app: Redis broker, one queue per stage, chunk tasks that may be redelivered.

acks_late + reject_on_worker_lost: a chunk whose worker dies is delivered again; chunk tasks overwrite the same
keys with the same bytes, so a second delivery is harmless. Prefetch 1: a worker holds one chunk at a time, so
idle workers take the rest. Results go nowhere: job state is in Redis under hoi:job:*, written by the tasks.
"""
from __future__ import annotations

from celery import Celery, signals

from .jobs import STAGES
from .settings import settings

_s = settings()
app = Celery("hoi", broker=_s.redis_url)
app.conf.update(
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    task_ignore_result=True,
    task_time_limit=_s.task_time_limit,
    task_soft_time_limit=max(1, _s.task_time_limit - 30),
    task_routes={f"hoi.{stage}": {"queue": stage} for stage in STAGES},
    task_default_queue=STAGES[0],
    broker_connection_retry_on_startup=True,
    # a chunk that outlives the visibility timeout would be handed to a second worker while the first still runs
    broker_transport_options={"visibility_timeout": _s.task_time_limit + 600},
    worker_hijack_root_logger=False,
)


def enqueue(job_id: str, stage: str, n_chunks: int) -> None:
    for i in range(n_chunks):
        send(job_id, stage, i)


def send(job_id: str, stage: str, chunk: int) -> None:
    """Queue one chunk. The gateway queues a job's flow chunks in order while it stores the input: each one tells
    the reaper the ingest is alive, and the last one that it is over."""
    requeue(job_id, stage, chunk)
    if stage == STAGES[0]:
        from . import jobs

        n = jobs.db().hget(f"hoi:job:{job_id}", "n_chunks")
        if n is not None and chunk >= int(n) - 1:
            jobs.ingested(job_id)
        else:
            jobs.ingest_alive(job_id)


def requeue(job_id: str, stage: str, chunk: int) -> None:
    app.send_task(f"hoi.{stage}", args=[job_id, chunk], queue=stage)


@signals.worker_process_init.connect
def _child_start(**_):
    """In the pool process that runs the tasks (prefork, one per worker: time limits need it): freed memory kept for
    the next frames, one thread for OpenCV and BLAS, and this process's metrics on the worker's port."""
    from hoi.threads import keep_freed_memory, limit_threads

    keep_freed_memory()
    if _s.one_thread:
        limit_threads()
    if _s.metrics_port:
        from . import metrics

        metrics.serve(_s.metrics_port)


@signals.worker_process_shutdown.connect
def _child_stop(**_):
    """The pool process's input cache goes with it."""
    import shutil

    from .worker import cache_base

    if not _s.cache_dir:
        shutil.rmtree(cache_base(), ignore_errors=True)


def _alive_loop(host: str, stop) -> None:
    """The worker's main process says it is alive (its key lives three beats): /readyz lists only such workers."""
    from . import jobs

    while not stop.wait(_s.lease_seconds / 3):
        try:
            jobs.db().sadd("hoi:workers", host)  # again after a Redis that lost its data
            jobs.worker_alive(host, _s.lease_seconds)
        except Exception:
            pass


_stop_alive = None


@signals.worker_ready.connect
def _ready(sender=None, **_):
    """Tell `hoi stack up` (and /readyz) that this worker is consuming, and the gateway which models it has; make
    the bucket when S3 lost it, and remove what dead workers left in the temporary directory."""
    import logging
    import threading

    from hoi.models.hub import scan

    from . import jobs
    from .storage import shared_store
    from .worker import remove_dead_dirs

    global _stop_alive
    log = logging.getLogger("hoi.worker")
    host = sender.hostname if sender is not None else "?"
    gone = remove_dead_dirs()
    if gone:
        log.info("removed folders of processes that no longer run: %s", ", ".join(gone))
    try:
        shared_store().ensure_bucket()
    except Exception as e:  # S3 down at start: chunks wait for it (HOI_OUTAGE_SECONDS)
        log.warning("bucket %s not checked: %s", _s.s3_bucket, e)
    jobs.worker_alive(host, _s.lease_seconds)
    jobs.db().sadd("hoi:workers", host)
    jobs.report_models(list(app.amqp.queues.consume_from), scan(_s.models_dir), host)
    _stop_alive = threading.Event()
    threading.Thread(target=_alive_loop, args=(host, _stop_alive), daemon=True, name="alive").start()


@signals.worker_shutdown.connect
def _gone(sender=None, **_):
    from . import jobs
    from .worker import remove_dead_dirs

    if _stop_alive is not None:
        _stop_alive.set()
    host = sender.hostname if sender is not None else "?"
    try:
        jobs.db().srem("hoi:workers", host)
        jobs.db().delete(f"hoi:worker:{host}")
    finally:
        remove_dead_dirs()
