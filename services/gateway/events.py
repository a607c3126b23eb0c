"""`GET /v1/jobs/{id}/events`: a job's state and progress as server-sent events, so pages and scripts don't poll.

Each event's data is the same JSON as `GET /v1/jobs/{id}`. An event is sent when that JSON changed, at most every
`MIN_INTERVAL` seconds (progress is written up to twice a second per chunk, and a few updates a second are all a
progress bar needs); the last one is the job's terminal state, then the stream ends. The job is read through the
same function as `GET /v1/jobs/{id}`, so whatever that route checks (existence, and ownership where keys are on)
the stream checks too, before its first byte.
"""
from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from .. import jobs

router = APIRouter()

POLL = 0.25  # seconds between reads of the job's state in Redis
MIN_INTERVAL = 0.4  # at most 2.5 events a second
KEEPALIVE = 15.0  # a comment line this often keeps proxies from closing a quiet stream


def _read(job_id: str) -> str:
    """The job as GET /v1/jobs/{id} returns it, read by the same helper: its 404, and its ownership check (the
    calling tenant, which the gateway's app-wide authentication set for this request; the thread pool and the
    stream's task run in the request's context)."""
    from . import app as gateway  # at call time: app.py includes this router

    return gateway.JobStatus(**gateway._job_or_404(job_id)).model_dump_json()


def _state(data: str) -> str:
    import json

    return json.loads(data)["state"]


async def _stream(job_id: str, request: Request, first: str):
    last_sent, sent_at, data = None, 0.0, first
    while True:
        now = time.monotonic()
        ended = _state(data) in jobs.TERMINAL
        if data != last_sent and (ended or now - sent_at >= MIN_INTERVAL):
            yield f"data: {data}\n\n"
            last_sent, sent_at = data, now
            if ended:
                return
        elif now - sent_at >= KEEPALIVE:
            yield ": keep-alive\n\n"
            sent_at = now
        await asyncio.sleep(POLL)
        if await request.is_disconnected():
            return
        try:
            data = await run_in_threadpool(_read, job_id)
        except HTTPException as e:
            if e.status_code == 404:  # the job vanished (its records removed): nothing more to say
                return
            # 503: Redis (or S3, for a job Redis lost) is unreachable; the stream waits for it, with its keep-alives,
            # rather than end as if the job had gone (the page would say the stream ended early)
        except jobs.UNAVAILABLE:
            pass


@router.get("/v1/jobs/{job_id}/events", response_class=StreamingResponse,
            responses={200: {"description": "`text/event-stream`: one `data:` line per event, each the JSON of "
                                            "GET /v1/jobs/{id} (schema JobStatus); the stream ends after the event "
                                            "that carries a terminal state (succeeded, failed, cancelled)",
                             "content": {"text/event-stream": {"schema": {"type": "string"},
                                                               "example": 'data: {"id": "…", "state": "running", '
                                                                          '"stage": "inpainting", …}\n\n'}}},
                       404: {"description": "unknown job"}})
async def job_events(job_id: str, request: Request) -> StreamingResponse:
    """Server-sent events of a job's state and progress as they change (at most 2.5 a second), ending when the
    job ends. A job that already ended gets one event. Consume with any SSE client; a client that must send an
    Authorization header (browsers' EventSource can't) reads the body as a stream."""
    first = await run_in_threadpool(_read, job_id)  # 404 (or a refusal) before the stream starts
    return StreamingResponse(_stream(job_id, request, first), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
