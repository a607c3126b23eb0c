"""The web page (`/` and `/static/...`, plain files, no build step) and the one endpoint it needs beyond the job
API: `GET /v1/jobs/{id}/input/frames/{t}`, an input frame, so the result view can show the input beside the output.

The page talks to the service only through the public API (`/v1/...`, the artifacts' presigned URLs); nothing here
is private to it. `hoi view` (services/view.py) serves the same files and the same routes for a `hoi run` output.
"""
from __future__ import annotations

import io
import json
import tarfile
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Callable
from urllib.parse import urlsplit

from fastapi import APIRouter, HTTPException
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response

from ..storage import PACK_FRAMES, job_prefix, pack_key, shared_store

STATIC = Path(__file__).with_name("static")
router = APIRouter()

IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp"}


def secure(app, storage_origin: Callable[[], str] = lambda: "") -> None:
    """Headers on every response of a server of the page (the gateway, `hoi view`). The page keeps the API key in
    the browser's storage for its origin, so nothing else may run script there: scripts only from the page's own
    files, no framing (clickjacking a cancel), no sniffing a download into HTML, no Referer carrying a presigned
    URL. storage_origin(): where the artifacts' presigned URLs point (S3), which the page fetches and shows."""
    @app.middleware("http")
    async def headers(request, call_next):
        origin = request.headers.get("origin")
        # the name the browser used: the Host, or behind a proxy that rewrites it, the one the proxy was asked for
        names = {request.headers.get("host"), request.headers.get("x-forwarded-host")}
        if request.method not in ("GET", "HEAD", "OPTIONS") and origin and urlsplit(origin).netloc not in names:
            # a browser on another site posting here (a form's POST needs no CORS preflight): with keys off, as
            # `hoi stack up` runs, it would submit or cancel jobs in the user's name. Clients that are not
            # browsers send no Origin.
            return JSONResponse({"detail": f"a request from the page of {origin} is refused here"}, status_code=403)
        response = await call_next(request)
        s3 = storage_origin()
        response.headers.setdefault(
            "Content-Security-Policy",
            f"default-src 'self'; img-src 'self' blob: data: {s3}; media-src 'self' blob: {s3}; "
            f"connect-src 'self' {s3}; worker-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; "
            "frame-ancestors 'none'")
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("X-Frame-Options", "DENY")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        return response


LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
# what a monitor or an orchestrator's probe asks for by the machine's address, and which carries no job's data
_ANY_HOST = ("/healthz", "/readyz", "/metrics")


def host_name(host: str) -> str:
    """The name of a Host header, its port aside: 'example.org:8000' -> 'example.org', '[::1]:8000' -> '::1'."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def answer_only_for(app, names, setting: str) -> None:
    """Refuse a request whose Host is not one of `names`. A page on another site can rebind its own name to this
    machine's address, and the browser then takes this server for that site: with no API key to ask for, it could
    read and submit jobs in the user's name. setting: what allows another name, said in the refusal."""
    allowed = {host_name(n) for n in names}

    @app.middleware("http")
    async def hosts(request, call_next):
        name = host_name(request.headers.get("host", ""))
        if name not in allowed:
            if request.url.path not in _ANY_HOST:
                return JSONResponse({"detail": f"this server does not answer for the host name {name!r}: {setting}"},
                                    status_code=400)
            request.state.foreign_host = True  # answered, with nothing of the service's inside (auth.may_see_internals)
        return await call_next(request)


def static_file(path: str) -> FileResponse:
    """A file under static/, never outside it."""
    target = (STATIC / path).resolve()
    if STATIC.resolve() not in target.parents or not target.is_file():
        raise HTTPException(404, f"no static file {path!r}")
    return FileResponse(target, headers={"Cache-Control": "no-cache"})


@router.get("/", include_in_schema=False)
def index() -> FileResponse:
    return static_file("index.html")


@router.get("/static/{path:path}", include_in_schema=False)
def static(path: str) -> FileResponse:
    return static_file(path)


def browser_image(name: str, data: bytes) -> Response:
    """An image a browser shows: PNG/JPEG/WebP as stored, anything else OpenCV reads re-encoded as PNG."""
    ctype = IMAGE_TYPES.get(PurePosixPath(name).suffix.lower())
    if ctype is None:
        import cv2
        import numpy as np

        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        data, ctype = cv2.imencode(".png", img)[1].tobytes(), "image/png"
    # private, and per key: a shared browser must not serve one tenant's frames to the next from its cache
    return Response(data, media_type=ctype, headers={"Cache-Control": "private, max-age=3600", "Vary": "Authorization"})


@lru_cache(maxsize=64)
def _described(job_id: str) -> dict:
    """input/sequence.json: written once at submission, never changed."""
    return json.loads(shared_store().get(job_prefix(job_id) + "input/sequence.json"))


def _input_frame(job_id: str, t: int) -> Response:
    from . import app as gateway  # at call time: app.py includes this router

    gateway._job_or_404(job_id)  # the same existence and ownership check as GET /v1/jobs/{id}
    try:
        desc = _described(job_id)
    except KeyError:
        raise HTTPException(404, f"job {job_id!r}: its input is gone") from None
    if not 0 <= t < desc["n_frames"]:
        raise HTTPException(404, f"job {job_id!r} has frames 0..{desc['n_frames'] - 1}, not {t}")
    name = desc["frames"][t]
    try:
        with tarfile.open(fileobj=io.BytesIO(shared_store().get(pack_key(job_id, t // PACK_FRAMES)))) as pack:
            data = pack.extractfile(name).read()
    except KeyError:
        raise HTTPException(404, f"job {job_id!r}: input frame {t} is gone") from None
    return browser_image(name, data)


@router.get("/v1/jobs/{job_id}/input/frames/{t}", response_class=Response,
            responses={200: {"description": "the frame as uploaded (PNG or JPEG; other formats as PNG)",
                             "content": {"image/png": {}, "image/jpeg": {}}},
                       404: {"description": "unknown job or frame"}})
async def input_frame(job_id: str, t: int) -> Response:
    """Input frame t of a job (a video input: its decoded frame), as the workers read it."""
    return await run_in_threadpool(_input_frame, job_id, t)
