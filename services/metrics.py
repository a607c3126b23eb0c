"""Prometheus metrics of the gateway and the workers (each process serves its own registry)."""
from __future__ import annotations

from prometheus_client import Counter, Histogram, start_http_server
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import REGISTRY

REQUESTS = Counter("hoi_http_requests_total", "Gateway requests", ["route", "method", "status"])
CHUNK_SECONDS = Histogram("hoi_chunk_seconds", "Wall time of one chunk task", ["stage"],
                          buckets=(0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 900))
STAGE_SECONDS = Counter("hoi_stage_seconds_total", "Seconds spent per pipeline step inside chunk tasks",
                        ["stage", "step"])
FRAMES = Counter("hoi_frames_processed_total", "Frames (pairs, for flow) a stage finished", ["stage"])
RETRIES = Counter("hoi_task_retries_total", "Chunk tasks retried", ["stage"])
FAILURES = Counter("hoi_task_failures_total", "Chunk tasks that failed for good", ["stage"])
REAPED = Counter("hoi_reaper_actions_total", "What the reaper did: chunks queued again, jobs finished, failed or "
                 "restored", ["reason"])
S3_BYTES = Counter("hoi_s3_bytes_total", "Bytes moved to and from object storage", ["direction"])


class JobCollector:
    """Jobs by state and queue depth per queue, read from Redis at scrape time (the gateway registers it)."""

    def collect(self):
        from . import jobs

        states = GaugeMetricFamily("hoi_jobs", "Jobs by state", labels=["state"])
        for s, n in jobs.count_by_state().items():
            states.add_metric([s], n)
        yield states
        depth = GaugeMetricFamily("hoi_queue_depth", "Messages waiting per stage queue", labels=["queue"])
        for q, n in jobs.queue_depths().items():
            depth.add_metric([q], n)
        yield depth


_collector_registered = False


def register_job_collector() -> None:
    global _collector_registered
    if not _collector_registered:
        REGISTRY.register(JobCollector())
        _collector_registered = True


def serve(port: int) -> None:
    start_http_server(port)
