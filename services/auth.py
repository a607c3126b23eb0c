"""API keys and tenants: who a request is, what it may read, and how much it may submit.

A tenant is one Redis hash, hoi:tenant:{name}: the SHA-256 of its key (never the key), the s3:// prefixes it may
read input from, its own limits when it has them, and when it was made. A key is `hoi.{tenant}.{secret}`: the
tenant's name says which record to compare with, so a lookup is one read and needs no index of keys. A key with 256
random bits needs no slow hash (that is for guessable passwords); comparing digests takes constant time.

Every /v1 route depends on `authenticate` (the gateway adds it once, app-wide), so a route added under /v1 later is
covered without doing anything. With HOI_AUTH=off every caller is the tenant 'local' (granted uploads/, no tenant
limits), and the gateway logs a warning at start.

Admission: a tenant's jobs in flight (queued or running) and frames per UTC day are bounded (429, Retry-After).
Keys: hoi:jobs:{tenant} (sorted set of the tenant's job ids by submission time), hoi:frames:{tenant}:{YYYY-MM-DD}.
"""
from __future__ import annotations

import contextvars
import datetime as dt
import hashlib
import hmac
import json
import re
import secrets
import time
from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param

from . import jobs
from .settings import settings

NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,62}")
LOCAL = "local"
IN_FLIGHT_RETRY_S = 30


@dataclass(frozen=True)
class Tenant:
    name: str
    grants: tuple[str, ...]  # key prefixes in the service's bucket this tenant may read input from
    jobs_in_flight: int | None  # None: no limit (auth off)
    frames_per_day: int | None


def _record_key(name: str) -> str:
    return f"hoi:tenant:{name}"


def _digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def upload_area(name: str) -> str:
    return f"uploads/{name}/"


# -- admin (the `hoi keys` command) ---------------------------------------------------------------------------
def create(name: str, grants: list[str] | None = None, jobs_in_flight: int | None = None,
           frames_per_day: int | None = None) -> str:
    """Make a tenant and return its key (shown once; only its digest is kept)."""
    if not NAME.fullmatch(name) or name == LOCAL:
        raise ValueError(f"tenant name {name!r}: use 1-63 of a-z 0-9 _ - (starting with a letter or digit), "
                         f"not {LOCAL!r}")
    for g in grants or []:
        why = ("a key prefix must end in '/'" if not g.endswith("/") else
               "a key prefix must not start with '/'" if g.startswith("/") else
               "'..' is not a folder in an object store: give the prefix itself" if ".." in g.split("/") else
               "'//' names a folder without a name: write one '/'" if "//" in g else
               "jobs/ is the service's own" if g.startswith("jobs/") else None)
        if why:
            raise ValueError(f"--grant {g!r}: {why}")
    key = f"hoi.{name}.{secrets.token_urlsafe(32)}"
    record = {"name": name, "key_sha256": _digest(key), "created": time.time(),
              "grants": json.dumps([upload_area(name), *(grants or [])]),
              "jobs_in_flight": json.dumps(jobs_in_flight), "frames_per_day": json.dumps(frames_per_day)}
    if not jobs.db().hsetnx(_record_key(name), "key_sha256", record["key_sha256"]):
        raise ValueError(f"tenant {name!r} exists; `hoi keys revoke {name}` first to give it a new key")
    jobs.db().hset(_record_key(name), mapping=record)
    return key


def revoke(name: str) -> bool:
    """Delete the tenant's record: its key stops working at once. Its jobs stay (and stay its own)."""
    return bool(jobs.db().delete(_record_key(name)))


def tenants() -> list[dict]:
    out = []
    for k in sorted(jobs.db().scan_iter(match=_record_key("*"), count=500)):
        r = jobs.db().hgetall(k)
        if "key_sha256" in r:
            out.append({"name": r["name"], "created": float(r["created"]), "grants": json.loads(r["grants"]),
                        "jobs_in_flight": json.loads(r["jobs_in_flight"]),
                        "frames_per_day": json.loads(r["frames_per_day"]), "key_id": r["key_sha256"][:12]})
    return out


# -- requests -------------------------------------------------------------------------------------------------
_bearer = HTTPBearer(auto_error=False, description="an API key from `hoi keys create`")


def _unauthorized(why: str, error: str | None = None) -> HTTPException:
    challenge = "Bearer" + (f' error="{error}"' if error else "")
    return HTTPException(401, why, headers={"WWW-Authenticate": challenge})


def tenant_for_key(key: str) -> Tenant | None:
    parts = key.split(".")
    if len(parts) != 3 or parts[0] != "hoi" or not NAME.fullmatch(parts[1]) or len(key) > 200:
        return None
    r = jobs.db().hgetall(_record_key(parts[1]))
    if not r or not hmac.compare_digest(r.get("key_sha256", ""), _digest(key)):
        return None
    s = settings()
    jif, fpd = json.loads(r["jobs_in_flight"]), json.loads(r["frames_per_day"])
    return Tenant(r["name"], tuple(json.loads(r["grants"])), s.tenant_jobs_in_flight if jif is None else jif,
                  s.tenant_frames_per_day if fpd is None else fpd)


LOCAL_TENANT = Tenant(LOCAL, ("uploads/",), None, None)


_current: contextvars.ContextVar[Tenant | None] = contextvars.ContextVar("hoi_tenant", default=None)


async def authenticate(request: Request,
                       credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> Tenant | None:
    """The calling tenant of a /v1 request (401 without a valid key); None on other routes, which stay open.
    FastAPI runs it once per request, so a route that asks for it again gets the same tenant. Async, so that the
    tenant it sets for `current_tenant` is seen by the route (its Redis read goes to the thread pool)."""
    path = request.url.path
    if path != "/v1" and not path.startswith("/v1/"):
        return None
    if not settings().auth:
        tenant = LOCAL_TENANT
    elif credentials is None:
        raise _unauthorized("missing API key: send the header 'Authorization: Bearer KEY' (`hoi keys create`)")
    else:
        tenant = await run_in_threadpool(tenant_for_key, credentials.credentials)
        if tenant is None:
            raise _unauthorized("invalid or revoked API key", "invalid_token")
    _current.set(tenant)
    return tenant


def may_see_internals(request: Request, redis_up: bool) -> bool:
    """Whether a caller of an open route (/readyz) is one the API would answer: a host name the gateway answers for
    and, with keys on, a valid key (read as /v1 reads it; with Redis down no key can be checked). The rest learn
    whether the service is ready, not its workers' names, its models' paths or what Redis and S3 said when they
    failed."""
    if getattr(request.state, "foreign_host", False):
        return False
    if not settings().auth:
        return True
    scheme, key = get_authorization_scheme_param(request.headers.get("authorization"))
    return redis_up and scheme.lower() == "bearer" and tenant_for_key(key) is not None


def current_tenant() -> Tenant | None:
    """The tenant of the request being served (set by `authenticate`); None outside a /v1 request."""
    return _current.get()


# -- admission ------------------------------------------------------------------------------------------------
def _frames_key(name: str, day: dt.date) -> str:
    return f"hoi:frames:{name}:{day.isoformat()}"


def _until_midnight() -> int:
    now = dt.datetime.now(dt.timezone.utc)
    nxt = dt.datetime.combine(now.date() + dt.timedelta(days=1), dt.time(), dt.timezone.utc)
    return max(1, int((nxt - now).total_seconds()) + 1)


def in_flight(name: str) -> int:
    p = jobs.db().pipeline()
    for state in ("queued", "running"):
        p.zintercard(2, [f"hoi:jobs:{name}", f"hoi:state:{state}"])
    return sum(p.execute())


def _check_in_flight(tenant: Tenant) -> None:
    if tenant.jobs_in_flight is not None:
        n = in_flight(tenant.name)
        if n >= tenant.jobs_in_flight:
            raise HTTPException(429, f"tenant {tenant.name!r} has {n} jobs queued or running, its limit "
                                     f"(HOI_TENANT_JOBS_IN_FLIGHT = {tenant.jobs_in_flight})",
                                headers={"Retry-After": str(IN_FLIGHT_RETRY_S)})


def admit(tenant: Tenant) -> None:
    """Before any work on a submission: 429 when the tenant has its limit of jobs in flight, or of frames today."""
    _check_in_flight(tenant)
    if tenant.frames_per_day is not None:
        used = int(jobs.db().get(_frames_key(tenant.name, dt.datetime.now(dt.timezone.utc).date())) or 0)
        if used >= tenant.frames_per_day:
            raise _frames_refusal(tenant, used, 0)


def _frames_refusal(tenant: Tenant, used: int, asked: int) -> HTTPException:
    return HTTPException(429, f"tenant {tenant.name!r} submitted {used} frames today; {asked} more is over its limit "
                              f"of {tenant.frames_per_day} frames per day (HOI_TENANT_FRAMES_PER_DAY = "
                              f"{tenant.frames_per_day})", headers={"Retry-After": str(_until_midnight())})


def reserve_frames(tenant: Tenant, n: int) -> str | None:
    """Count n frames against today's budget, atomically (two submissions can't both take the last frames);
    returns the counter's key, for `release_frames` if the job is not created after all. (Two submissions validated
    at once may both pass the jobs-in-flight check; the bound holds to within the gateway's concurrent uploads.)"""
    _check_in_flight(tenant)  # again: others may have been accepted while this one was validated
    if tenant.frames_per_day is None:
        return None
    key = _frames_key(tenant.name, dt.datetime.now(dt.timezone.utc).date())
    p = jobs.db().pipeline()
    p.incrby(key, n)
    p.expire(key, 2 * 86400)
    total, _ = p.execute()
    if total > tenant.frames_per_day:
        jobs.db().decrby(key, n)
        raise _frames_refusal(tenant, total - n, n)
    return key


def release_frames(key: str | None, n: int) -> None:
    if key:
        jobs.db().decrby(key, n)
