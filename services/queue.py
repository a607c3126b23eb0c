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
    app.send_task(f"hoi.{stage}", args=[job_id, chunk], queue=stage)


@signals.worker_process_init.connect
def _child_start(**_):
    """In the pool process that runs the tasks (prefork, one per worker: time limits need it): one thread for
    OpenCV and BLAS, and this process's metrics on the worker's port."""
    if _s.one_thread:
        from hoi.threads import limit_threads

        limit_threads()
    if _s.metrics_port:
        from . import metrics

        metrics.serve(_s.metrics_port)


@signals.worker_ready.connect
def _ready(sender=None, **_):
    """Tell `hoi stack up` (and /readyz) that this worker is consuming, and the gateway which models it has."""
    from hoi.models.hub import scan

    from . import jobs

    host = sender.hostname if sender is not None else "?"
    jobs.db().sadd("hoi:workers", host)
    jobs.report_models(list(app.amqp.queues.consume_from), scan(_s.models_dir), host)


@signals.worker_shutdown.connect
def _gone(sender=None, **_):
    from . import jobs

    jobs.db().srem("hoi:workers", sender.hostname if sender is not None else "?")
