"""Request bodies read under their bounds: bytes are counted as they arrive, whether or not the client sent a
Content-Length (a chunked upload declares none), so an oversized body is refused after at most the limit has been
read, and nothing reads it whole into memory first."""
from __future__ import annotations

from collections.abc import AsyncIterator

from fastapi import HTTPException, Request
from starlette.datastructures import FormData
from starlette.formparsers import MultiPartException, MultiPartParser

from ..settings import settings

MAX_FILES = 4  # archive | video + masks
MAX_FIELDS = 16


def _over(what: str, setting: str, value: float, unit: str) -> HTTPException:
    return HTTPException(413, f"{what} is over the limit of {value:g} {unit} ({setting} = {value:g})")


def upload_limit() -> tuple[int, HTTPException]:
    mb = settings().max_upload_mb
    return int(mb * 2 ** 20), HTTPException(413, f"request body: over the upload limit of {mb:g} MB "
                                                 f"(HOI_MAX_UPLOAD_MB = {mb:g})")


def check_declared_length(request: Request, limit: int, refusal: HTTPException) -> None:
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise refusal


async def counted(stream: AsyncIterator[bytes], limit: int, refusal: HTTPException) -> AsyncIterator[bytes]:
    n = 0
    async for chunk in stream:
        n += len(chunk)
        if n > limit:
            raise refusal
        yield chunk


async def json_body(request: Request) -> bytes:
    mb = settings().max_json_mb
    limit, refusal = int(mb * 2 ** 20), _over("JSON body", "HOI_MAX_JSON_MB", mb, "MB")
    check_declared_length(request, limit, refusal)
    return b"".join([c async for c in counted(request.stream(), limit, refusal)])


async def form(request: Request) -> FormData:
    """The multipart form, files spooled to (anonymous) temporary files as they arrive, every byte counted; the
    caller closes it (`await form.close()`)."""
    limit, refusal = upload_limit()
    check_declared_length(request, limit, refusal)
    kb = settings().max_field_kb
    parser = MultiPartParser(request.headers, counted(request.stream(), limit, refusal), max_files=MAX_FILES,
                             max_fields=MAX_FIELDS, max_part_size=int(kb * 1024))
    try:
        return await parser.parse()
    except MultiPartException as e:
        if "maximum size" in e.message:
            raise _over("a form field (not a file)", "HOI_MAX_FIELD_KB", kb, "KB") from None
        if "Too many files" in e.message:
            raise HTTPException(413, f"more than {MAX_FILES} files in the form (send 'archive', or 'video' and "
                                     "'masks')") from None
        if "Too many fields" in e.message:
            raise HTTPException(413, f"more than {MAX_FIELDS} fields in the form") from None
        raise HTTPException(400, f"malformed multipart body: {e.message}") from None
