"""The REST gateway: submit jobs, watch them, cancel them, fetch their artifacts. `uvicorn services.gateway.app:app`.

Blocking work (unpacking, validation, S3 transfers) runs in FastAPI's thread pool, not on the event loop.
"""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
import threading
import time
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import urlsplit

from fastapi import Depends, FastAPI, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, Field, ValidationError

from hoi import __version__
from hoi.contract import InputError, loads_bounded

from .. import auth, jobs, metrics, storage
from ..settings import settings
from ..storage import job_prefix, shared_store
from . import ingest, limits, schema

app = FastAPI(title="hoi job service", version=__version__,
              # no /docs or /redoc: FastAPI's pages load their scripts from a CDN, which would run beside the page's
              # API key; /openapi.json opens in any OpenAPI viewer
              docs_url=None, redoc_url=None,
              description="Temporally consistent amodal completion of human-object interaction video, as jobs. "
                          "Upload a data-contract sequence, poll its state, fetch its artifacts. Every /v1 route "
                          "takes 'Authorization: Bearer KEY' (`hoi keys create`).",
              # once, app-wide: every /v1 route, those other modules add included, needs a tenant's key
              dependencies=[Depends(auth.authenticate)])
if not settings().auth:
    logging.getLogger("hoi.gateway").warning(
        "HOI_AUTH is off: every caller is the tenant 'local', with no API key and no tenant limits; "
        "for local work only")
metrics.register_job_collector()


# -- outages: Redis or S3 unreachable is a 503 with Retry-After, never a 500 ----------------------------------
def _unavailable(what: str):
    async def handler(request: Request, exc: Exception):
        from fastapi.responses import JSONResponse

        return JSONResponse({"detail": f"{what} is unavailable ({type(exc).__name__}); retry later"}, status_code=503,
                            headers={"Retry-After": str(settings().retry_after)})

    return handler


for _exc in jobs.UNAVAILABLE:
    app.add_exception_handler(_exc, _unavailable("the job store (Redis)"))


def _s3_errors():
    from botocore.exceptions import (ClientError, ConnectionClosedError, ConnectTimeoutError, EndpointConnectionError,
                                     ReadTimeoutError)

    async def handler(request: Request, exc: Exception):
        from ..storage import unavailable

        if isinstance(exc, ClientError) and not unavailable(exc):
            raise exc
        return await _unavailable("object storage (S3)")(request, exc)

    for e in (ClientError, ConnectionClosedError, ConnectTimeoutError, EndpointConnectionError, ReadTimeoutError):
        app.add_exception_handler(e, handler)


_s3_errors()


class _Lifecycle:
    """At start: the bucket made when S3 lost it, what dead processes left in the temporary directory removed, and
    the reaper started (services/reaper.py); at stop, the reaper stopped."""

    reaper = None

    @classmethod
    def start(cls):
        import logging

        from ..reaper import ReaperThread
        from ..worker import remove_dead_dirs

        remove_dead_dirs()
        storage.wait_less()
        try:
            store().ensure_bucket()
        except Exception as e:  # S3 down at start: /readyz says so, requests get 503 until it is back
            logging.getLogger("hoi.gateway").warning("bucket not checked: %s", e)
        cls.reaper = ReaperThread()
        cls.reaper.start()

    @classmethod
    def stop(cls):
        if cls.reaper is not None:
            cls.reaper.stop.set()


app.router.on_startup.append(_Lifecycle.start)
app.router.on_shutdown.append(_Lifecycle.stop)
store = shared_store


# -- models (they are the OpenAPI schema) ---------------------------------------------------------------
class JsonJob(BaseModel):
    input: str = Field(description="s3://bucket/prefix/ of a data-contract directory already uploaded")
    config: dict[str, Any] = Field(default_factory=dict, description="pipeline config fields (see `hoi run --help`)")
    chunk_size: int | None = Field(None, strict=True, description="core frames per chunk (default from "
                                   "HOI_CHUNK_SIZE, at most HOI_MAX_CHUNK_SIZE)")
    reconstruction: dict[str, Any] | bool | None = Field(
        None, description="3D reconstruction fields (iterations, sample_fps, ...), or false for none; "
                          "default: on when the input has camera.json")


class JobAccepted(BaseModel):
    id: str
    state: str
    frames: int
    n_chunks: int
    status_url: str


class JobError(BaseModel):
    stage: str
    chunk: int
    message: str


class StageProgress(BaseModel):
    chunks_done: int
    chunks: int
    frames_done: int
    per_chunk: list[dict[str, Any]]


class JobStatus(BaseModel):
    id: str
    tenant: str | None = None
    state: str = Field(description="queued | running | succeeded | failed | cancelled")
    stage: str
    name: str | None = None
    frames: int | None = None
    chunk_size: int | None = None
    n_chunks: int | None = None
    created: float | None = None
    updated: float | None = None
    config: dict[str, Any] | None = None
    targets: list[dict[str, Any]] | None = Field(None, description="with several targets: each one's name, prompt "
                                                 "and kind (and, once done, its self_consistency)")
    progress: dict[str, StageProgress] = Field(default_factory=dict)
    error: JobError | None = None


class JobList(BaseModel):
    jobs: list[JobStatus]
    total: int
    offset: int
    limit: int
    next: str | None


class Artifact(BaseModel):
    name: str = Field(description="path under the job's output, e.g. completed/00000.png")
    key: str
    size: int
    sha256: str = Field(description="SHA-256 of the content")
    url: str = Field(description="presigned GET URL")
    expires_at: str


class Artifacts(BaseModel):
    id: str
    state: str
    artifacts: list[Artifact]


# -- middleware: request metrics ------------------------------------------------------------------------
@app.middleware("http")
async def count_requests(request: Request, call_next):
    response = await call_next(request)
    route = request.scope.get("route")
    metrics.REQUESTS.labels(getattr(route, "path", "unmatched"), request.method, str(response.status_code)).inc()
    return response


# -- jobs -------------------------------------------------------------------------------------------------
_UPLOAD_DOC = {
    "requestBody": {"required": True, "content": {
        "multipart/form-data": {"schema": {"type": "object", "properties": {
            "archive": {"type": "string", "format": "binary",
                        "description": "zip or tar of a data-contract directory (frames/ or video.mp4, masks/, meta.json)"},
            "video": {"type": "string", "format": "binary", "description": "instead of archive: the video"},
            "masks": {"type": "string", "format": "binary",
                      "description": "with video: zip or tar holding target/ and occluder/ mask folders"},
            "prompt": {"type": "string", "description": "with video: what the target is, e.g. 'a chair'"},
            "config": {"type": "string", "description": "JSON object of pipeline config fields"},
            "chunk_size": {"type": "integer"},
            "reconstruction": {"type": "string", "description": "JSON object of 3D reconstruction fields, or false"}}}},
        "application/json": {"schema": JsonJob.model_json_schema()},
    }},
}


_JOB_ID = re.compile(r"[0-9a-f]{32}")
# a GET of a job Redis does not have asks S3 for its manifest: at most this many at once, so a hanging S3 can't take
# every thread of the pool (the others get 503 at once)
_S3_LOOKUPS = threading.BoundedSemaphore(4)


def _job_or_404(job_id: str, tenant: auth.Tenant | None = None) -> dict:
    """The job, when it belongs to the calling tenant (the request's, when not given); otherwise 404, the answer
    for a job that does not exist, so another tenant's ids can't be probed. Every route that reads a job uses it."""
    tenant = tenant or auth.current_tenant()
    if tenant is None or not _JOB_ID.fullmatch(job_id):  # not an id this service makes: no Redis or S3 call for it
        raise HTTPException(404, f"job {job_id[:64]!r} not found")
    job = jobs.get(job_id)
    if job is None:  # Redis lost it (restarted without persistence): rebuild from the durable manifest
        if not _S3_LOOKUPS.acquire(blocking=False):
            raise HTTPException(503, "too many lookups of unknown jobs at once; retry later",
                                headers={"Retry-After": str(settings().retry_after)})
        try:
            manifest = json.loads(store().get(job_prefix(job_id) + "manifest.json"))
        except KeyError:
            raise HTTPException(404, f"job {job_id!r} not found") from None
        finally:
            _S3_LOOKUPS.release()
        if manifest.get("tenant") != tenant.name:  # checked first: another tenant's GET must not set it running
            raise HTTPException(404, f"job {job_id!r} not found")
        jobs.restore(job_id, manifest)  # one that had not ended runs again (the reaper queues it)
        job = jobs.get(job_id)
    if job is None or job.get("tenant") != tenant.name:
        raise HTTPException(404, f"job {job_id!r} not found")
    return job


def _json_field(value, name: str):
    """A form field holding JSON, under the depth and size bounds; '' is absent."""
    if not isinstance(value, str):
        return value
    if not value.strip():
        return None
    return loads_bounded(value, f"field {name!r}", settings().input_limits())


def _accept(root: Path, tmp: Path, label: str, config, chunk_size, reconstruction=None,
            tenant: auth.Tenant = auth.LOCAL_TENANT) -> JobAccepted:
    s = settings()
    given, config = config, _json_field(config, "config")
    if config is None and not (isinstance(given, str) and given.strip()):  # absent; a JSON null is not absent
        config = {}
    if not isinstance(config, dict):
        raise InputError("field 'config': expected a JSON object of pipeline config fields")
    chunk_size = s.chunk_size if chunk_size in (None, "") else schema.chunk_size(chunk_size)
    reconstruction = _json_field(reconstruction, "reconstruction")
    if not isinstance(reconstruction, (dict, bool, type(None))):
        raise InputError("field 'reconstruction': expected a JSON object of fields, or false")
    rec = ingest.submit(root, tmp, label, config, chunk_size, store(), reconstruction, tenant)
    return JobAccepted(id=rec["id"], state="queued", frames=rec["frames"], n_chunks=rec["n_chunks"],
                       status_url=f"/v1/jobs/{rec['id']}")


@app.post("/v1/jobs", status_code=202, response_model=JobAccepted, openapi_extra=_UPLOAD_DOC,
          responses={400: {"description": "malformed request"}, 401: {"description": "no valid API key"},
                     413: {"description": "upload, field or archive over a limit (the message names it)"},
                     422: {"description": "the input breaks the data contract; the message names the file"},
                     429: {"description": "the tenant's jobs in flight or frames per day are used up"}})
async def create_job(request: Request, tenant: auth.Tenant = Depends(auth.authenticate)) -> JobAccepted:
    """Submit a sequence: multipart (an archive, or a video plus a masks archive) or JSON naming s3:// input.
    Every bound (HOI_MAX_*) is checked as the request arrives, before the work it would cause."""
    await run_in_threadpool(auth.admit, tenant)
    ctype = request.headers.get("content-type", "")
    tmp = Path(tempfile.mkdtemp(prefix=f"hoi-upload-{os.getpid()}-"))
    form = None
    try:
        if ctype.startswith("application/json"):
            raw = await limits.json_body(request)
            try:
                data = loads_bounded(raw.decode("utf-8", "replace"), "JSON body", settings().input_limits())
                body = JsonJob.model_validate(data)
            except InputError as e:
                raise HTTPException(400, f"malformed JSON body: {e}") from None
            except ValidationError as e:
                first = e.errors()[0]
                where = ".".join(str(p) for p in first["loc"]) or "body"
                raise HTTPException(400, f"malformed JSON body: {where}: {first['msg']}") from None
            root = await run_in_threadpool(ingest.fetch_s3_input, body.input, tmp, store(), tenant)
            return await run_in_threadpool(_accept, root, tmp, body.input, body.config, body.chunk_size,
                                           body.reconstruction, tenant)
        if not ctype.startswith("multipart/form-data"):
            raise HTTPException(415, f"content-type {ctype[:100] or '(none)'!r}: send multipart/form-data or "
                                     "application/json")
        form = await limits.form(request)
        check_form(form.multi_items())
        files = {k: v for k, v in form.multi_items() if hasattr(v, "filename")}
        fields = {k: v for k, v in form.multi_items() if not hasattr(v, "filename")}

        def save(name: str) -> Path:
            f = files[name]
            path = tmp / f"upload-{name}"
            with path.open("wb") as out:
                shutil.copyfileobj(f.file, out)
            f.file.close()  # its spooled copy goes now, not when the request ends
            return path

        def build() -> JobAccepted:
            if "archive" in files:
                label = (files["archive"].filename or "archive")[:200]
                unpacked = tmp / "unpacked"
                ingest.unpack(save("archive"), unpacked, label)
                return _accept(ingest.find_root(unpacked, label), unpacked, label, fields.get("config"),
                               fields.get("chunk_size"), fields.get("reconstruction"), tenant)
            if "video" in files:
                if "masks" not in files:
                    raise InputError("field 'masks': a video upload needs a masks archive (target/ and occluder/)")
                label = (files["video"].filename or "video.mp4")[:200]
                root = ingest.assemble_video_job(save("video"), save("masks"), fields.get("prompt", ""), tmp,
                                                 PurePosixPath(label).stem)
                return _accept(root, root, label, fields.get("config"),
                               fields.get("chunk_size"), fields.get("reconstruction"), tenant)
            raise InputError("field 'archive': missing (or send 'video' with 'masks' and 'prompt')")

        return await run_in_threadpool(build)
    except InputError as e:
        raise HTTPException(422, str(e)) from None
    finally:
        if form is not None:
            await form.close()
        await run_in_threadpool(shutil.rmtree, tmp, True)


FILE_FIELDS, TEXT_FIELDS = ("archive", "video", "masks"), ("prompt", "config", "chunk_size", "reconstruction")


def check_form(items: list[tuple[str, Any]]) -> None:
    """A submission's form holds each known field at most once, files as files and values as text, and one input:
    a field that would be ignored (a typo, a second copy, a file where text belongs) is refused, not dropped."""
    names = [k for k, _ in items]
    for k, v in items:
        if k not in FILE_FIELDS + TEXT_FIELDS:
            raise InputError(f"field {k[:100]!r}: unknown; a submission's fields are "
                             f"{', '.join(FILE_FIELDS + TEXT_FIELDS)}")
        if names.count(k) > 1:
            raise InputError(f"field {k!r}: given {names.count(k)} times; send it once")
        if (k in FILE_FIELDS) != hasattr(v, "filename"):
            raise InputError(f"field {k!r}: expected " + ("a file upload, got text" if k in FILE_FIELDS else
                                                            "text, got a file upload"))
    if "archive" in names:
        for k in ("video", "masks", "prompt"):
            if k in names:
                raise InputError(f"field {k!r}: not with 'archive' (the archive holds the sequence, its masks "
                                 "and its meta.json's prompt); send an archive, or a video with masks and prompt")


@app.get("/v1/jobs/{job_id}", response_model=JobStatus, responses={404: {"description": "unknown job"}})
def get_job(job_id: str, tenant: auth.Tenant = Depends(auth.authenticate)) -> JobStatus:
    """State, per-stage and per-chunk progress, and the error (with stage and chunk) of a failed job."""
    return JobStatus(**_job_or_404(job_id, tenant))


@app.get("/v1/jobs", response_model=JobList)
def list_jobs(offset: int = Query(0, ge=0, le=10 ** 9), limit: int = Query(20, ge=1, le=200),
              tenant: auth.Tenant = Depends(auth.authenticate)) -> JobList:
    """The calling tenant's jobs, newest first."""
    ids, total = jobs.list_jobs(offset, limit, tenant.name)
    found = [j for j in (jobs.get(i) for i in ids) if j is not None]
    nxt = f"/v1/jobs?offset={offset + limit}&limit={limit}" if offset + limit < total else None
    return JobList(jobs=[JobStatus(**j) for j in found], total=total, offset=offset, limit=limit, next=nxt)


@app.delete("/v1/jobs/{job_id}", status_code=202, response_model=JobStatus,
            responses={404: {"description": "unknown job"}, 409: {"description": "the job already ended"}})
def cancel_job(job_id: str, tenant: auth.Tenant = Depends(auth.authenticate)) -> JobStatus:
    """Cancel: queued chunks are dropped when they come up, running ones stop at a frame boundary within 0.25 s."""
    job = _job_or_404(job_id, tenant)
    if not jobs.set_state(job_id, "cancelled"):
        raise HTTPException(409, f"job {job_id!r} already {job['state']}")
    from ..worker import settle

    settle(job_id, discard=True)  # S3 unreachable: the reaper does it once S3 is back
    return JobStatus(**jobs.get(job_id))


@app.get("/v1/jobs/{job_id}/artifacts", response_model=Artifacts, responses={404: {"description": "unknown job"}})
def artifacts(job_id: str, tenant: auth.Tenant = Depends(auth.authenticate)) -> Artifacts:
    """Every output object of the job (and its manifest), each with size, SHA-256 and a presigned URL."""
    job = _job_or_404(job_id, tenant)
    prefix = job_prefix(job_id)
    objects = store().list(prefix + "output/") + [o for o in store().list(prefix + "manifest.json")]
    out = []
    for o in objects:
        url, expires = store().presign(o["Key"])
        name = o["Key"][len(prefix):]
        size, sha256 = store().stat(o["Key"])
        out.append(Artifact(name=name[len("output/"):] if name.startswith("output/") else name, key=o["Key"],
                            size=size, sha256=sha256, url=url, expires_at=expires))
    return Artifacts(id=job_id, state=job["state"], artifacts=out)


# -- operations -------------------------------------------------------------------------------------------
@app.get("/healthz")
def healthz() -> dict:
    return {"status": "ok", "time": time.time()}


@app.get("/readyz", responses={503: {"description": "Redis or S3 unreachable"}})
def readyz(request: Request, response: Response) -> dict:
    """Open to probes. The live workers, their models and the failing check's error only to a caller the API would
    answer (auth.may_see_internals); others get whether each check passed."""
    checks = {}
    for name, check in (("redis", lambda: jobs.db().ping()), ("s3", lambda: store().check())):
        try:
            check()
            checks[name] = "ok"
        except Exception as e:
            checks[name] = f"{type(e).__name__}: {e}"
    ready = all(v == "ok" for v in checks.values())
    response.status_code = 200 if ready else 503
    if not auth.may_see_internals(request, checks["redis"] == "ok"):
        return {"ready": ready, "checks": {k: "ok" if v == "ok" else "failing" for k, v in checks.items()}}
    return {"ready": ready, "checks": checks, "workers": jobs.live_workers() if ready else [],
            "models": jobs.worker_models() if ready else {}}


@app.get("/metrics")
def prometheus_metrics() -> Response:
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)


from . import events, web  # noqa: E402  (they read jobs through _job_or_404 above)
for _router in (events.router, web.router):  # the live events stream; the web page and the input frames it shows
    app.include_router(_router)


@lru_cache(maxsize=1)
def _storage_origin() -> str:
    """scheme://host[:port] of the presigned URLs (signing one needs no request to S3)."""
    parts = urlsplit(store().presign("origin")[0])
    return f"{parts.scheme}://{parts.netloc}"


def _answered_hosts() -> list[str] | None:
    """The host names the gateway answers for (HOI_ALLOWED_HOSTS, the whole list); None: any."""
    given = [h.strip() for h in settings().allowed_hosts.split(",") if h.strip()]
    if "*" in given:
        return None
    return given or (None if settings().auth else list(web.LOOPBACK_NAMES))


_HOSTS = _answered_hosts()
if _HOSTS is not None:  # before web.secure, which then wraps its refusals in the same headers
    web.answer_only_for(app, _HOSTS, "HOI_ALLOWED_HOSTS lists the names it answers for ('*': any)"
                        + ("" if settings().auth else "; with HOI_AUTH off, by default only this machine's own"))
web.secure(app, _storage_origin)
