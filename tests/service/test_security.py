"""Authentication and tenants through a real gateway (HOI_AUTH=on, its own Redis, moto's S3 over HTTP): keys from
`hoi keys`, stored hashed; every /v1 route refuses a request without a valid key; one tenant can't read, list,
cancel or fetch another's job, nor read its s3:// input; per-tenant limits give 429 with Retry-After. (~15 s)"""
import io
import json
import os
import subprocess
import sys
import tarfile

import httpx
import pytest
import redis
from auth_stack import get, hoi


@pytest.fixture(scope="session")
def secure_stack(tmp_path_factory, request):
    return get(tmp_path_factory, request.config)


def _h(stack, tenant):
    return {"Authorization": f"Bearer {stack.keys[tenant]}"}


def _tar(d, arcname) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(d, arcname=arcname)
    return buf.getvalue()


def _submit(stack, tenant, archive, **fields):
    fields.setdefault("reconstruction", "false")
    return httpx.post(stack.gateway_url + "/v1/jobs", files={"archive": ("seq.tar.gz", archive)},
                      data={k: str(v) for k, v in fields.items()}, headers=_h(stack, tenant), timeout=60)


def test_keys_are_stored_hashed_and_listed_without_the_key(secure_stack):
    st = secure_stack
    r = redis.Redis.from_url(st.env["HOI_REDIS_URL"], decode_responses=True)
    record = r.hgetall("hoi:tenant:alice")
    key = st.keys["alice"]
    assert key.startswith("hoi.alice.") and len(key) > 40
    assert key not in json.dumps(record) and key.split(".")[-1] not in json.dumps(record)
    import hashlib

    assert record["key_sha256"] == hashlib.sha256(key.encode()).hexdigest()
    out = hoi("keys", "list", "--json", env={"HOI_REDIS_URL": st.env["HOI_REDIS_URL"]})
    assert out.returncode == 0, out.stderr
    listed = {t["name"]: t for t in json.loads(out.stdout)}
    assert {"alice", "bob", "carol", "dave"} <= set(listed) and key not in out.stdout
    assert listed["alice"]["grants"] == ["uploads/alice/"] and listed["carol"]["jobs_in_flight"] == 2
    dup = hoi("keys", "create", "alice", env={"HOI_REDIS_URL": st.env["HOI_REDIS_URL"]})
    assert dup.returncode == 2 and "exists" in dup.stderr


def test_every_v1_route_needs_a_key_and_the_operations_routes_do_not(secure_stack):
    gw = secure_stack.gateway_url
    api = httpx.get(gw + "/openapi.json").json()  # every route, those other modules add included
    v1 = [(m, p) for p, ops in api["paths"].items() if p.startswith("/v1") for m in ops]
    assert ("post", "/v1/jobs") in v1 and ("get", "/v1/jobs/{job_id}/artifacts") in v1
    for method, path in v1:
        url = gw + path.replace("{job_id}", "0" * 32).replace("{t}", "0").replace("{path}", "x")
        for headers in ({}, {"Authorization": "Bearer hoi.alice.not-the-key"}, {"Authorization": "Basic YTpi"}):
            r = httpx.request(method.upper(), url, headers=headers)
            assert r.status_code == 401, (method, path, headers, r.status_code, r.text)
            assert r.headers["www-authenticate"].startswith("Bearer"), (method, path)
    for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
        assert httpx.get(gw + path).status_code == 200, path
    # /readyz tells anyone whether the service is ready, and only a caller with a key its workers and models
    assert httpx.get(gw + "/readyz").json() == {"ready": True, "checks": {"redis": "ok", "s3": "ok"}}
    bad = httpx.get(gw + "/readyz", headers={"Authorization": "Bearer hoi.alice.not-the-key"}).json()
    assert set(bad) == {"ready", "checks"}
    inside = httpx.get(gw + "/readyz", headers={"Authorization": f"Bearer {secure_stack.keys['alice']}"}).json()
    assert set(inside) == {"ready", "checks", "workers", "models"}  # this stack runs no workers: the lists are empty
    # with keys on, any host name reaches the key check (a rebound page has no key): HOI_ALLOWED_HOSTS narrows it
    assert httpx.get(gw + "/v1/jobs", headers={"Host": "hoi.example"}).status_code == 401


def test_a_revoked_key_stops_working(secure_stack):
    st = secure_stack
    env = {"HOI_REDIS_URL": st.env["HOI_REDIS_URL"]}
    r = hoi("keys", "create", "erin", env=env)
    key = r.stdout.strip().splitlines()[-1]
    assert httpx.get(st.gateway_url + "/v1/jobs", headers={"Authorization": f"Bearer {key}"}).status_code == 200
    assert hoi("keys", "revoke", "erin", env=env).returncode == 0
    r = httpx.get(st.gateway_url + "/v1/jobs", headers={"Authorization": f"Bearer {key}"})
    assert r.status_code == 401 and "invalid or revoked" in r.json()["detail"]


def test_another_tenant_can_not_read_list_cancel_or_fetch_a_job(secure_stack, tiny_seq):
    st = secure_stack
    gw = st.gateway_url
    r = _submit(st, "alice", _tar(tiny_seq, tiny_seq.name))
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    mine = httpx.get(f"{gw}/v1/jobs/{job}", headers=_h(st, "alice")).json()
    assert mine["tenant"] == "alice" and mine["state"] == "queued"
    assert job in [j["id"] for j in httpx.get(f"{gw}/v1/jobs", headers=_h(st, "alice")).json()["jobs"]]

    listing = httpx.get(f"{gw}/v1/jobs", headers=_h(st, "bob")).json()
    assert job not in [j["id"] for j in listing["jobs"]] and all(j["tenant"] == "bob" for j in listing["jobs"])
    unknown = "f" * 32
    for method, path in (("GET", f"/v1/jobs/{job}"), ("DELETE", f"/v1/jobs/{job}"),
                         ("GET", f"/v1/jobs/{job}/artifacts"), ("GET", f"/v1/jobs/{job}/events")):
        r = httpx.request(method, gw + path, headers=_h(st, "bob"))
        theirs_unknown = httpx.request(method, gw + path.replace(job, unknown), headers=_h(st, "bob"))
        assert r.status_code == 404 and theirs_unknown.status_code == 404, (method, path, r.text)
        # the same answer as for a job that does not exist, but for the id it names
        assert r.json()["detail"].replace(job, unknown) == theirs_unknown.json()["detail"], (method, path)
    assert httpx.get(f"{gw}/v1/jobs/{job}", headers=_h(st, "alice")).json()["state"] == "queued"  # not cancelled
    assert httpx.get(f"{gw}/v1/jobs/{job}/artifacts", headers=_h(st, "alice")).status_code == 200
    if "/v1/jobs/{job_id}/events" in httpx.get(gw + "/openapi.json").json()["paths"]:  # services/gateway/events.py
        with httpx.stream("GET", f"{gw}/v1/jobs/{job}/events", headers=_h(st, "alice"), timeout=30) as r:
            assert r.status_code == 200  # another module's route reads the job as its owner
            assert next(line for line in r.iter_lines() if line.startswith("data:")).count(job) == 1
    assert httpx.delete(f"{gw}/v1/jobs/{job}", headers=_h(st, "alice")).status_code == 202


def test_another_tenants_get_does_not_bring_back_a_job_redis_lost(secure_stack, tiny_seq):
    """After Redis lost a job, the owner's GET rebuilds it from its S3 manifest (and it runs again, unfinished);
    another tenant's GET of the same id is a 404 that restores nothing."""
    st = secure_stack
    job = _submit(st, "alice", _tar(tiny_seq, tiny_seq.name)).json()["id"]
    r = redis.Redis.from_url(st.env["HOI_REDIS_URL"])
    r.delete(f"hoi:job:{job}", f"hoi:job:{job}:chunks")
    assert httpx.get(f"{st.gateway_url}/v1/jobs/{job}", headers=_h(st, "bob")).status_code == 404
    assert not r.exists(f"hoi:job:{job}")
    mine = httpx.get(f"{st.gateway_url}/v1/jobs/{job}", headers=_h(st, "alice"))
    assert mine.status_code == 200 and mine.json()["id"] == job and r.exists(f"hoi:job:{job}")
    assert httpx.delete(f"{st.gateway_url}/v1/jobs/{job}", headers=_h(st, "alice")).status_code == 202


def test_s3_input_is_confined_to_the_tenants_own_prefixes(secure_stack, tiny_seq):
    st = secure_stack
    store = st.store()
    for tenant in ("alice", "bob"):
        for p in tiny_seq.rglob("*"):
            if p.is_file():
                store.put(f"uploads/{tenant}/seq/{p.relative_to(tiny_seq).as_posix()}", p.read_bytes())

    def submit(tenant, url):
        return httpx.post(st.gateway_url + "/v1/jobs", json={"input": url, "reconstruction": False},
                          headers=_h(st, tenant), timeout=60)

    r = submit("alice", "s3://hoi/uploads/alice/seq/")  # its own upload area
    assert r.status_code == 202, r.text
    httpx.delete(f"{st.gateway_url}/v1/jobs/{r.json()['id']}", headers=_h(st, "alice"))
    refusals = [submit("bob", url) for url in ("s3://hoi/uploads/alice/seq/",  # exists, not granted
                                               "s3://hoi/uploads/alice/none/",  # does not exist, not granted
                                               "s3://hoi/uploads/bob/none/",  # granted, does not exist
                                               "s3://hoi/", "s3://hoi/jobs/", "s3://other/uploads/bob/seq/",
                                               "s3://hoi/uploads/bob/../alice/seq/")]
    assert {r.status_code for r in refusals} == {422}
    assert len({r.json()["detail"] for r in refusals}) == 1, [r.json()["detail"] for r in refusals]
    assert "not an input you may read" in refusals[0].json()["detail"]


def test_jobs_in_flight_are_limited_per_tenant(secure_stack, tiny_seq):
    st = secure_stack
    archive = _tar(tiny_seq, tiny_seq.name)
    ids = [_submit(st, "carol", archive).json()["id"] for _ in range(2)]
    r = _submit(st, "carol", archive)
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
    assert "HOI_TENANT_JOBS_IN_FLIGHT = 2" in r.json()["detail"]
    assert _submit(st, "bob", archive).status_code == 202  # another tenant is not held back
    assert httpx.delete(f"{st.gateway_url}/v1/jobs/{ids[0]}", headers=_h(st, "carol")).status_code == 202
    assert _submit(st, "carol", archive).status_code == 202  # one ended: room for one more


def test_frames_per_day_are_limited_per_tenant(secure_stack, tiny_seq, tmp_path):
    st = secure_stack
    archive = _tar(tiny_seq, tiny_seq.name)  # 16 frames; dave may submit 20 a day
    bad = _submit(st, "dave", archive, config=json.dumps({"warping": "no"}))
    assert bad.status_code == 422  # a refused submission counts no frames
    r = _submit(st, "dave", archive)
    assert r.status_code == 202, r.text
    r = _submit(st, "dave", archive)
    assert r.status_code == 429 and "HOI_TENANT_FRAMES_PER_DAY = 20" in r.json()["detail"]
    assert 0 < int(r.headers["retry-after"]) <= 86401


def test_the_gateway_warns_when_auth_is_off(secure_stack):
    code = "import services.gateway.app"
    r = subprocess.run([sys.executable, "-c", code], env={**os.environ, "HOI_AUTH": "off"}, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "HOI_AUTH is off" in r.stderr  # (the stack above runs with it on, and its log has no such line)
    assert "HOI_AUTH is off" not in (secure_stack.state_dir / "gateway.log").read_text()


def test_a_bad_grant_is_refused_with_its_own_reason():
    """Each of these read "a key prefix ending in '/', not under jobs/", whichever was wrong."""
    env = {"HOI_REDIS_URL": "redis://127.0.0.1:6379/15"}
    for grant, why in (("../../", "'..' is not a folder"), ("shared", "a key prefix must end in '/'"),
                       ("/shared/", "must not start with '/'"), ("jobs/x/", "jobs/ is the service's own"),
                       ("shared//", "'//' names a folder without a name")):
        r = hoi("keys", "create", "erin", "--grant", grant, env=env)
        assert r.returncode == 2 and f"--grant {grant!r}: " in r.stderr and why in r.stderr, r.stderr
    assert "erin" not in hoi("keys", "list", env=env).stdout
