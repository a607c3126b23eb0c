"""The job service through real components: `hoi stack up` (Redis, an S3 endpoint over HTTP, the gateway, Celery
workers as processes), HTTP to the gateway, artifacts fetched through their presigned URLs."""
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
import zipfile
from contextlib import contextmanager

import cv2
import httpx
import numpy as np
import pytest
from local_stack import running_stack
from conftest import video_clip
from hoi.amodal.pipeline import run_sequence
from hoi.contract import frame_name

REDIS_DB = 13  # the tests' own database on a shared Redis


def _hoi(*args, env=None, timeout=240):
    return subprocess.run([sys.executable, "-m", "hoi.cli", *args], env={**os.environ, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def stack(tmp_path_factory):
    models = tmp_path_factory.mktemp("models")  # the workers' weights: one diffusers layout, empty (never loaded)
    for name in ("unet", "vae", "text_encoder", "tokenizer", "scheduler"):
        (models / "sd" / name).mkdir(parents=True)
    env = {"HOI_MAX_UPLOAD_MB": "2", "HOI_PRESIGN_SECONDS": "600", "HOI_MODELS_DIR": str(models)}
    with running_stack(tmp_path_factory, "stack", REDIS_DB, env, workers="inpainting=2") as st:
        st.models_dir = models
        yield st


def _tar(d, arcname) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(d, arcname=arcname)
    return buf.getvalue()


def _submit(stack, archive: bytes, name="seq.tar.gz", **fields):
    """Without 3D reconstruction unless asked (its own test below): the default trains for minutes."""
    fields.setdefault("reconstruction", "false")
    return httpx.post(stack.gateway_url + "/v1/jobs", files={"archive": (name, archive)},
                      data={k: str(v) for k, v in fields.items()}, timeout=60)


def _wait(stack, job_id, timeout=180):
    deadline = time.time() + timeout
    while time.time() < deadline:
        job = httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.3)
    raise AssertionError(f"job {job_id} still {job['state']} after {timeout}s: {job['progress']}")


def _artifacts(stack, job_id) -> dict[str, bytes]:
    """Every artifact, fetched through its presigned URL and checked against its listed size and SHA-256; the
    members of the tar artifacts are added under their own names (completed/00000.png ...)."""
    listing = httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}/artifacts").json()
    out = {}
    for a in listing["artifacts"]:
        data = httpx.get(a["url"], timeout=30).raise_for_status().content
        assert len(data) == a["size"] and hashlib.sha256(data).hexdigest() == a["sha256"], a["name"]
        out[a["name"]] = data
        if a["name"].endswith(".tar"):
            with tarfile.open(fileobj=io.BytesIO(data)) as t:
                out.update({m.name: t.extractfile(m).read() for m in t.getmembers() if m.isfile()})
    return out


def _run_and_fetch(stack, archive, **fields):
    r = _submit(stack, archive, **fields)
    assert r.status_code == 202, r.text
    job = _wait(stack, r.json()["id"])
    assert job["state"] == "succeeded", job.get("error")
    arts = _artifacts(stack, job["id"])
    # read as soon as the job reads succeeded: its manifest is already the final one
    assert json.loads(arts["manifest.json"])["status"] == "succeeded"
    return job, arts


@pytest.fixture(scope="session")
def local_run(tiny_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    run_sequence(tiny_seq, out)
    return out


def _same_as_local(arts, local_out, n=16):
    for t in range(n):
        for sub in ("completed", "masks/amodal", "masks/occlusion"):
            assert arts[f"{sub}/{frame_name(t)}"] == (local_out / sub / frame_name(t)).read_bytes(), (sub, t)


def test_end_to_end_equals_hoi_run(stack, tiny_seq, local_run):
    job, arts = _run_and_fetch(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=4)
    _same_as_local(arts, local_run)
    assert {n for n in arts if "/" not in n} == {"completed.tar", "masks.tar", "completed.mp4", "manifest.json"}
    assert arts["completed.mp4"][4:8] == b"ftyp"
    manifest = json.loads(arts["manifest.json"])
    assert manifest["status"] == "succeeded" and manifest["n_chunks"] == 4 and manifest["frames"] == 16
    assert "inpainting.completion" in manifest["stage_seconds"] and manifest["backends"]["flow"] == "dis-medium"
    local = json.loads((local_run / "manifest.json").read_text())  # what a script reads of hoi run's, it finds here
    assert {k: manifest[k] for k in ("sequence", "frames", "size", "fps")} == \
        {k: local[k] for k in ("sequence", "frames", "size", "fps")}
    assert {p: v["chunks_done"] for p, v in job["progress"].items()} == \
        {"flow": 4, "memory": 1, "masking": 4, "inpainting": 4, "reconstruction": 1}
    # intermediates are gone once the job succeeded; the input stays
    keys = [o["Key"] for o in stack.store().list(f"jobs/{job['id']}/")]
    assert not [k for k in keys if "/work/" in k] and any("/input/packs/" in k for k in keys)


@pytest.mark.parametrize("chunk_size", [5, 32])
def test_output_does_not_depend_on_chunk_size(stack, tiny_seq, local_run, chunk_size):
    _, arts = _run_and_fetch(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=chunk_size)
    _same_as_local(arts, local_run)


def test_two_inpainting_workers_share_a_job(stack, tiny_seq, local_run):
    job, arts = _run_and_fetch(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=2)
    workers = {c["worker"] for c in job["progress"]["inpainting"]["per_chunk"]}
    assert workers == {f"inpainting1@{stack.id}", f"inpainting2@{stack.id}"}
    _same_as_local(arts, local_run)


def test_splat_files_come_through_their_urls(stack, tiny_seq, tmp_path):
    from hoi.splat.files import read_ply, read_splat

    recon = {"iterations": 15, "crop": 32, "sample_fps": 7.5, "hull_points": 300}
    job, arts = _run_and_fetch(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=8, reconstruction=json.dumps(recon))
    for name in ("object.ply", "object.splat"):
        (tmp_path / name).write_bytes(arts[name])
    assert len(read_splat(tmp_path / "object.splat")) == len(read_ply(tmp_path / "object.ply")) > 0
    assert arts["turntable.mp4"][4:8] == b"ftyp"
    stats = json.loads(arts["reconstruction.json"])
    assert stats["iterations"] == 15 and stats["reference"] == "completed frames" and stats["held_out"]["frames"] > 0
    r = _submit(stack, _tar(tiny_seq, "s"), reconstruction=json.dumps({"iterations": 0}))
    assert r.status_code == 422 and "field 'reconstruction'" in r.json()["detail"]


def test_json_body_with_s3_input(stack, tiny_seq, local_run):
    store = stack.store()
    for p in tiny_seq.rglob("*"):
        rel = p.relative_to(tiny_seq).as_posix()
        if p.is_file() and not rel.startswith("gt/"):  # ground truth is the benchmark's, not the job's input
            store.put(f"uploads/{tiny_seq.name}/{rel}", p.read_bytes())
    r = httpx.post(stack.gateway_url + "/v1/jobs", json={"input": f"s3://hoi/uploads/{tiny_seq.name}/",
                                                         "chunk_size": 8, "reconstruction": False})
    assert r.status_code == 202, r.text
    job = _wait(stack, r.json()["id"])
    assert job["state"] == "succeeded"
    _same_as_local(_artifacts(stack, job["id"]), local_run)


def test_video_with_masks_archive(stack, tiny_seq, tmp_path):
    seq = video_clip(tiny_seq, tmp_path / "clip", 16)
    run_sequence(seq, tmp_path / "out")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for kind in ("target", "occluder"):
            for p in sorted((seq / "masks" / kind).iterdir()):
                z.write(p, f"{kind}/{p.name}")
    r = httpx.post(stack.gateway_url + "/v1/jobs", data={"prompt": "a box", "chunk_size": "6"}, timeout=60,
                   files={"video": ("clip.mp4", (seq / "video.mp4").read_bytes()), "masks": ("m.zip", buf.getvalue())})
    assert r.status_code == 202, r.text
    job = _wait(stack, r.json()["id"])
    assert job["state"] == "succeeded", job.get("error")
    _same_as_local(_artifacts(stack, job["id"]), tmp_path / "out")


def _job_count_and_objects(stack):
    total = httpx.get(stack.gateway_url + "/v1/jobs").json()["total"]
    return total, len(stack.store().list("jobs/"))


def _broken(tiny_seq, tmp_path, breakage):
    d = tmp_path / "broken"
    shutil.copytree(tiny_seq, d)
    breakage(d)
    return _tar(d, "broken")


@pytest.mark.parametrize("make, status, message", [
    (lambda seq, tmp: b"this is not an archive", 422, "seq.tar.gz: not a zip or tar archive"),
    (lambda seq, tmp: _tar(seq, "s")[:3000], 422, "seq.tar.gz: corrupt archive"),
    (lambda seq, tmp: _broken(seq, tmp, lambda d: shutil.rmtree(d / "masks" / "target")), 422,
     "seq.tar.gz:broken/masks/target: missing mask directory"),
    (lambda seq, tmp: _broken(seq, tmp, lambda d: cv2.imwrite(str(d / "masks/occluder/00004.png"),
                                                              np.zeros((10, 10), np.uint8))),
     422, "broken/masks/occluder/00004.png: mask is 10x10, expected 128x96"),
    (lambda seq, tmp: _broken(seq, tmp, lambda d: (d / "meta.json").write_text("{}")), 422, "field 'prompt'"),
    (lambda seq, tmp: os.urandom(3 * 2 ** 20), 413, "over the upload limit of 2 MB"),
])
def test_bad_uploads_are_refused_and_leave_nothing(stack, tiny_seq, tmp_path, make, status, message):
    before = _job_count_and_objects(stack)
    r = _submit(stack, make(tiny_seq, tmp_path))
    assert r.status_code == status and message in r.json()["detail"], r.text
    assert _job_count_and_objects(stack) == before


def test_bad_requests(stack, tiny_seq, tmp_path):
    before = _job_count_and_objects(stack)
    gw = stack.gateway_url
    r = httpx.post(gw + "/v1/jobs", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 400 and "malformed JSON body" in r.json()["detail"]
    r = httpx.post(gw + "/v1/jobs", json={"chunk_size": 4})
    assert r.status_code == 400 and "input" in r.json()["detail"]
    r = _submit(stack, _tar(tiny_seq, "s"), config=json.dumps({"attention": "softmax"}))
    assert r.status_code == 422 and "'attention'" in r.json()["detail"]
    r = _submit(stack, _tar(tiny_seq, "s"), chunk_size=0)
    assert r.status_code == 422 and "chunk_size" in r.json()["detail"]
    garbage = tmp_path / "v.mp4"
    garbage.write_bytes(os.urandom(5000))
    masks = io.BytesIO()
    with zipfile.ZipFile(masks, "w") as z:
        for kind in ("target", "occluder"):
            z.write(tiny_seq / "masks" / kind / frame_name(0), f"{kind}/{frame_name(0)}")
    r = httpx.post(gw + "/v1/jobs", data={"prompt": "a box"},
                   files={"video": ("v.mp4", garbage.read_bytes()), "masks": ("m.zip", masks.getvalue())})
    assert r.status_code == 422 and "v.mp4" in r.json()["detail"] and "video" in r.json()["detail"], r.text
    for method, path in (("GET", "/v1/jobs/nope"), ("DELETE", "/v1/jobs/nope"), ("GET", "/v1/jobs/nope/artifacts")):
        r = httpx.request(method, gw + path)
        assert r.status_code == 404 and "'nope' not found" in r.json()["detail"]
    assert _job_count_and_objects(stack) == before


def _flow_counts(stack) -> tuple[float, float]:
    """The flow worker's retries and failures so far (its counters run over the whole test session)."""
    text = httpx.get(f"http://127.0.0.1:{stack.worker_metrics_ports()['flow1']}/metrics").text
    return tuple(float(next((line.split()[-1] for line in text.splitlines()
                             if line.startswith(f'hoi_task_{kind}_total{{stage="flow"}}')), 0))
                 for kind in ("retries", "failures"))


def test_bad_input_fails_the_job_at_once_and_others_go_on(stack, tiny_seq, tmp_path):
    # frame 10 is corrupt: the gateway decodes only the first frame, so a flow worker meets it (chunk 2 of 4). A
    # retry would meet the same bytes: the job fails on the first attempt.
    before = _flow_counts(stack)
    archive = _broken(tiny_seq, tmp_path, lambda d: (d / "frames" / frame_name(10)).write_bytes(b"\x89PNG broken"))
    bad = _submit(stack, archive, chunk_size=4).json()["id"]
    good = _submit(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=8).json()["id"]
    job = _wait(stack, bad)
    assert job["state"] == "failed"
    assert job["error"]["stage"] == "flow" and job["error"]["chunk"] == 2
    assert "00010.png: cannot decode image" in job["error"]["message"]
    assert job["progress"]["flow"]["per_chunk"][2]["attempt"] == 1
    assert _wait(stack, good)["state"] == "succeeded"
    names = set(_artifacts(stack, bad))
    assert names == {"manifest.json"}  # nothing half-written
    assert json.loads(_artifacts(stack, bad)["manifest.json"])["error"]["chunk"] == 2
    retries, failures = _flow_counts(stack)
    assert (retries - before[0], failures - before[1]) == (0, 1)


@contextmanager
def _flow_paused(stack):
    """The flow worker stopped (SIGSTOP to its process group) while the body runs: what is queued waits."""
    pids = [p["pid"] for p in stack.processes if p["name"] == "flow1"]
    for pid in pids:
        os.killpg(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        for pid in pids:
            os.killpg(pid, signal.SIGCONT)


def test_failing_chunk_is_retried_then_fails_the_job(stack, tiny_seq):
    # the job's stored input pack is overwritten with bytes that are no tar before a worker reads it: no input
    # error, so the chunk (the job's one) is retried twice before the job fails
    before = _flow_counts(stack)
    with _flow_paused(stack):
        job_id = _submit(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=16).json()["id"]
        for o in stack.store().list(f"jobs/{job_id}/input/packs/"):
            stack.store().put(o["Key"], b"not a tar")
    job = _wait(stack, job_id)
    assert job["state"] == "failed" and job["error"]["stage"] == "flow" and job["error"]["chunk"] == 0, job
    assert job["progress"]["flow"]["per_chunk"][0]["attempt"] == 3  # two retries, then failed
    assert "ReadError" in job["error"]["message"]
    retries, failures = _flow_counts(stack)
    assert (retries - before[0], failures - before[1]) == (2, 1)


def test_input_lost_from_storage_fails_the_job_saying_so(stack, tiny_seq):
    # an object store restarted without its data (moto, or MinIO without a volume) loses a queued job's input: the
    # job fails at once, and says what was lost and what to do, not a KeyError's repr
    with _flow_paused(stack):
        job_id = _submit(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=8).json()["id"]
        stack.store().delete_prefix(f"jobs/{job_id}/input/packs/")
    job = _wait(stack, job_id)
    assert job["state"] == "failed" and job["error"]["stage"] == "flow", job
    message = job["error"]["message"]
    assert message.startswith("the job's input is lost: s3://hoi/jobs/") and "submit the job again" in message
    assert "is not in the object store" in message and "KeyError" not in message and "'s3:" not in message
    assert job["progress"]["flow"]["per_chunk"][0]["attempt"] == 1


def test_a_frozen_s3_gets_a_503_well_within_a_clients_timeout(stack, tiny_seq):
    # an S3 that takes connections and never answers (here: its process stopped) is what a hung MinIO looks like;
    # the gateway tries once for HOI_GATEWAY_S3_TIMEOUT (5 s), where four tries of the workers' 20 s took 80 s
    job, _ = _run_and_fetch(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=16)
    s3 = next(p["pid"] for p in stack.processes if p["name"] == "s3")
    os.killpg(s3, signal.SIGSTOP)
    try:
        r = httpx.get(f"{stack.gateway_url}/v1/jobs/{job['id']}/artifacts", timeout=30)
        assert r.status_code == 503 and "(S3) is unavailable" in r.json()["detail"] and "Retry-After" in r.headers
        r = httpx.get(f"{stack.gateway_url}/readyz", timeout=30)
        assert r.status_code == 503 and r.json()["checks"]["redis"] == "ok" and r.json()["checks"]["s3"] != "ok"
        r = httpx.post(stack.gateway_url + "/v1/jobs", files={"archive": ("s.tar.gz", _tar(tiny_seq, "s"))},
                       data={"reconstruction": "false"}, timeout=30)
        assert r.status_code == 503, r.text
        assert httpx.get(f"{stack.gateway_url}/v1/jobs/{job['id']}", timeout=30).json()["state"] == "succeeded"
    finally:
        os.killpg(s3, signal.SIGCONT)
    assert httpx.get(f"{stack.gateway_url}/v1/jobs/{job['id']}/artifacts", timeout=30).status_code == 200


def test_cancel(stack, tiny_seq):
    job_id = _submit(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=1).json()["id"]
    r = httpx.delete(f"{stack.gateway_url}/v1/jobs/{job_id}")
    assert r.status_code == 202 and r.json()["state"] == "cancelled"
    assert httpx.delete(f"{stack.gateway_url}/v1/jobs/{job_id}").status_code == 409
    time.sleep(2)  # chunks already queued come up and are dropped
    job = httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}").json()
    assert job["state"] == "cancelled" and job["progress"]["reconstruction"]["chunks_done"] == 0
    assert set(_artifacts(stack, job_id)) == {"manifest.json"}


def test_status_survives_losing_redis(stack, tiny_seq):
    import redis

    job_id = _submit(stack, _tar(tiny_seq, tiny_seq.name), chunk_size=16).json()["id"]
    assert _wait(stack, job_id)["state"] == "succeeded"
    r = redis.Redis.from_url(stack.env["HOI_REDIS_URL"])
    r.delete(f"hoi:job:{job_id}", f"hoi:job:{job_id}:chunks")
    job = httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}").json()  # rebuilt from the S3 manifest
    assert job["state"] == "succeeded" and job["frames"] == 16


def test_listing_health_metrics_and_openapi(stack, tiny_seq):
    gw = stack.gateway_url
    page = httpx.get(gw + "/v1/jobs", params={"limit": 2}).json()
    assert len(page["jobs"]) == 2 and page["total"] >= 2 and page["next"] == "/v1/jobs?offset=2&limit=2"
    assert httpx.get(gw + "/healthz").json()["status"] == "ok"
    # the page may fetch the artifacts' presigned URLs (S3's origin) and run only its own scripts
    csp = httpx.get(gw + "/").headers["content-security-policy"]
    s3 = stack.env["HOI_S3_ENDPOINT_URL"].rstrip("/")
    assert f"connect-src 'self' {s3}" in csp and "frame-ancestors 'none'" in csp, (csp, s3)
    assert httpx.get(gw + "/docs").status_code == 404  # its page's CDN scripts would run beside the key
    ready = httpx.get(gw + "/readyz").json()
    assert ready["checks"] == {"redis": "ok", "s3": "ok"} and f"flow1@{stack.id}" in ready["workers"]
    m = httpx.get(gw + "/metrics").text
    assert 'hoi_jobs{state="succeeded"}' in m and 'hoi_queue_depth{queue="inpainting"}' in m
    assert 'hoi_http_requests_total{method="POST",route="/v1/jobs",status="202"}' in m
    wm = httpx.get(f"http://127.0.0.1:{stack.worker_metrics_ports()['inpainting1']}/metrics").text
    assert 'hoi_frames_processed_total{stage="inpainting"}' in wm and "hoi_chunk_seconds_bucket" in wm
    api = httpx.get(gw + "/openapi.json").json()
    assert {"/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/artifacts", "/healthz", "/readyz"} <= set(api["paths"])
    body = api["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/json"} <= set(body)


def test_a_keyless_gateway_answers_only_for_this_machines_names(stack):
    """With HOI_AUTH off (`hoi stack up`) a page on another site could rebind its name to 127.0.0.1 and use the
    keyless API from the user's browser; the probes' routes answer any name (a monitor asks by address)."""
    gw = stack.gateway_url
    port = gw.rsplit(":", 1)[1]
    for name in ("localhost", "127.0.0.1", "[::1]"):
        assert httpx.get(gw + "/v1/jobs", headers={"Host": f"{name}:{port}"}).status_code == 200, name
    r = httpx.get(gw + "/v1/jobs", headers={"Host": f"evil.example:{port}"})
    assert r.status_code == 400 and "'evil.example'" in r.json()["detail"] and "HOI_ALLOWED_HOSTS" in r.json()["detail"]
    assert r.headers["x-frame-options"] == "DENY" and "frame-ancestors 'none'" in r.headers["content-security-policy"]
    assert httpx.post(gw + "/v1/jobs", headers={"Host": "evil.example"}).status_code == 400
    for path in ("/healthz", "/readyz", "/metrics"):
        assert httpx.get(gw + path, headers={"Host": "10.1.2.3:8000"}).status_code == 200, path
    # a rebound page reads /readyz too: it learns that the service is ready, not its workers, models or errors
    assert httpx.get(gw + "/readyz", headers={"Host": "evil.example"}).json() == {
        "ready": True, "checks": {"redis": "ok", "s3": "ok"}}
    assert httpx.get(gw + "/readyz").json()["workers"]


def test_a_job_naming_weights_no_worker_has_is_refused(stack, tiny_seq):
    before = _job_count_and_objects(stack)
    absent = stack.models_dir / "elsewhere"
    r = _submit(stack, _tar(tiny_seq, "s"), config=json.dumps({"completer": f"diffusion:{absent}"}))
    assert r.status_code == 422, r.text
    assert f"no worker has diffusion:{absent} (stage inpainting)" in r.json()["detail"]
    assert _job_count_and_objects(stack) == before
    ready = httpx.get(stack.gateway_url + "/readyz").json()  # what the workers reported at start
    have = f"diffusion:{stack.models_dir / 'sd'}"
    assert have in ready["models"]["inpainting"] and have in ready["models"]["flow"]  # the flow worker's dir too
    r = _submit(stack, _tar(tiny_seq, "s"), config=json.dumps({"completer": have}))
    assert r.status_code == 202, r.text
    assert httpx.delete(f"{stack.gateway_url}/v1/jobs/{r.json()['id']}").status_code == 202


# Both benchmark tests here, one after the other: each flushes and uses the benchmark's Redis database (14), and the
# suite runs each test file in one process, files side by side.
def test_bench_service_runs_and_reports_what_it_measured(tmp_path):
    """The benchmark command itself (tiny: one 12-frame job on W = 1); figures are checked for presence, not speed."""
    out = tmp_path / "service.json"
    r = _hoi("bench", "service", "--jobs", "1", "--workers", "1", "--frames", "12", "--chunk-size", "4", "--json",
             str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(out.read_text())
    row = result["rows"][0]
    assert row["fps"] > 0 and row["s3_bytes_per_frame"] > 0 and len(result["hoi_run_s"]) == 2
    assert 0 < row["worker_busy"]["worker1"] <= 1 and row["cpu_s"]["worker1"] > 0
    assert "overhead vs `hoi run`" in r.stdout


def test_bench_service_with_one_worker_count(tmp_path):
    """`--workers 2` alone: the rows, no speedup (there is no W = 1 to compare with), no crash."""
    out = tmp_path / "service.json"
    r = _hoi("bench", "service", "--jobs", "1", "--workers", "2", "--frames", "8", "--size", "128x96", "--chunk-size",
             "4", "--json", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("W=2: ") and "speedup" not in r.stdout and "overhead" not in r.stdout
    result = json.loads(out.read_text())
    assert [row["workers"] for row in result["rows"]] == [2] and "speedup" not in result
    assert result["overhead"] is None and result["rows"][0]["fps"] > 0
