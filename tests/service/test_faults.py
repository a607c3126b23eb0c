"""The service under faults, through real components (services/faults.py): a redis-server of the module's own on a
free port with AOF on (never the machine's shared one), moto's S3 server behind a TCP proxy that can be cut, the
gateway and one Celery worker per stage as processes. Every scenario ends with the job ended within the bound, and,
where it succeeded, byte-identical to `hoi run`."""
import http.client
import io
import json
import shutil
import tarfile
import tempfile
import time

import httpx
import pytest

from services import faults
from services.jobs import STAGES

pytestmark = pytest.mark.slow

if not shutil.which("redis-server"):
    pytest.skip("redis-server is not installed: the fault tests start their own", allow_module_level=True)

FRAMES = 16


@pytest.fixture(scope="module")
def fs(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    fs = faults.FaultStack(root / "stack").start()
    yield fs
    fs.stop()


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    _, local, archive = faults.sequence(tmp_path_factory.mktemp("faults-seq"), FRAMES)
    return local, archive


def _succeeded_identical(row):
    assert row["outcome"] == "succeeded", row
    assert row["identical"] is True, row
    assert row["recover_s"] < faults.BOUND


@pytest.mark.parametrize("stage", STAGES)
def test_kill_9_of_a_workers_main_process_mid_chunk(fs, seq, stage):
    row = faults.kill_worker(fs, seq[1], seq[0], FRAMES, stage)
    _succeeded_identical(row)
    # the chunk that was running when its worker died ran again (a second attempt, queued by the reaper)
    assert row["attempts"][stage] >= 2, row


def test_a_pool_child_killed_at_every_attempt_fails_the_job_naming_the_chunk(tmp_path, seq):
    """The process that runs a chunk killed (as the out-of-memory killer would) at each attempt. The broker hands
    the chunk out again at once, so with a lease long enough that it never runs out (the default's 60 s, not the
    module stack's 3) the reaper never counts the attempts, and the chunk ran again without end."""
    long = faults.FaultStack(tmp_path / "stack", lease=60.0).start()
    try:
        row = faults.kill_pool_child_each_attempt(long, seq[1], seq[0], FRAMES, "masking")
        error = long.job(row["job"])["error"]
    finally:
        long.stop()
    assert row["outcome"] == "failed", row
    assert error["stage"] == "masking" and "during attempt 3, the last of 3" in error["message"], error
    # a 4th start ends the job unrun (and records no attempt); the killed attempt's record still says running, so
    # an idle new pool child is killed too: more kills than attempts
    assert row["attempts"]["masking"] == 3 and row["kills"] >= 3, row


def test_redis_killed_and_restarted(fs, seq):
    _succeeded_identical(faults.restart_redis(fs, seq[1], seq[0], FRAMES))


def test_the_events_stream_waits_out_a_redis_restart(fs, seq):
    """A job's event stream that meets Redis down goes on once it is back, to the job's last event; it used to end
    there as if the job had gone (the web page then said the stream ended early)."""
    import threading

    fs.proxy.delay = 0.05  # S3 slowed, so that the inpainting chunk is still running when Redis goes
    try:
        job_id = fs.submit(seq[1], faults.STAGE_CHUNK).json()["id"]
        events = []

        def follow():
            with httpx.stream("GET", f"{fs.url}/v1/jobs/{job_id}/events", timeout=120) as r:
                events.extend(json.loads(line[5:]) for line in r.iter_lines() if line.startswith("data:"))

        follower = threading.Thread(target=follow)
        follower.start()
        fs.wait_running(job_id, "inpainting")
        fs.kill_redis()
    finally:
        fs.proxy.delay = 0.0
    time.sleep(8)  # longer than a Redis command's own retries (about 5 s), so the stream's read meets the outage
    fs.start_redis()
    follower.join(timeout=faults.BOUND)
    assert not follower.is_alive() and events and events[-1]["state"] == "succeeded", events[-1:]


def test_s3_cut_for_3_seconds(fs, seq):
    row = faults.cut_s3(fs, seq[1], seq[0], FRAMES, 3)
    _succeeded_identical(row)
    assert row["manifest_status"] == "succeeded"


def test_gateway_killed_mid_ingest(fs, seq):
    row = faults.kill_gateway_at_ingest(fs, seq[1], seq[0], FRAMES)
    assert row["outcome"] == "failed" and "while storing the job's input" in row["error"], row
    assert row["left_in_s3"] == [] and row["temp_after"] == [], row
    assert row["resubmitted"] == "succeeded" and row["identical"] is True, row


def test_s3_cut_past_the_outage_window_ends_the_job_cleanly(fs, seq):
    # 30 s: past the fault stack's HOI_OUTAGE_SECONDS of 20 (hoi bench faults cuts for 60 s, the default window)
    row = faults.cut_s3(fs, seq[1], seq[0], FRAMES, 30)
    assert row["outcome"] in ("succeeded", "failed"), row
    if row["outcome"] == "succeeded":
        assert row["identical"] is True
    else:
        assert row["error"] and "storage unreachable" in row["error"], row
        assert "127.0.0.1" not in row["error"], row  # the store's internal address is not the client's business
    assert row["manifest_status"] == row["outcome"] and row["left_in_work"] == [], row  # once S3 was back
    assert row["recover_s"] < faults.BOUND


def test_outages_answer_503_with_retry_after_and_bad_ids_4xx(fs):
    gw = fs.url
    for path in ("/v1/jobs/a%00b", "/v1/jobs/" + "a" * 100_000, "/v1/jobs/" + "0" * 32, "/v1/jobs/%00/artifacts"):
        conn = http.client.HTTPConnection(gw.split("//")[1], timeout=30)  # httpx refuses a URL this long itself
        conn.request("GET", path)
        status = conn.getresponse().status
        conn.close()
        assert 400 <= status < 500, (path[:40], status)
    assert httpx.get(gw + "/v1/jobs", params={"offset": 10 ** 30}, timeout=30).status_code == 422
    fs.proxy.cut()
    try:
        # an unknown id asks S3 for its manifest; with S3 down that is a 503, not a 500
        r = httpx.get(gw + "/v1/jobs/" + "1" * 32, timeout=60)
        assert r.status_code == 503 and "Retry-After" in r.headers, r.text
        assert httpx.get(gw + "/readyz", timeout=60).status_code == 503
    finally:
        fs.proxy.restore()
    fs.kill_redis()
    try:
        r = httpx.get(gw + "/v1/jobs", timeout=60)
        assert r.status_code == 503 and int(r.headers["Retry-After"]) > 0, r.text
        assert httpx.get(gw + "/healthz", timeout=10).status_code == 200
    finally:
        fs.start_redis()


def test_readyz_lists_only_live_workers_and_urls_are_sigv4(fs, seq):
    deadline = time.time() + 30  # after a Redis restart a worker is listed again at its next beat
    while f"masking1@{fs.stack.id}" not in httpx.get(fs.url + "/readyz", timeout=30).json()["workers"]:
        assert time.time() < deadline, "a live worker is not listed"
        time.sleep(0.3)
    entry = fs.kill_worker("masking")
    try:
        deadline = time.time() + 3 * fs.lease + 5
        while f"masking1@{fs.stack.id}" in httpx.get(fs.url + "/readyz", timeout=30).json()["workers"]:
            assert time.time() < deadline, "a killed worker is still listed"
            time.sleep(0.3)
    finally:
        fs.stack.restart(entry)
    job_id = fs.submit(seq[1], 8).json()["id"]
    assert fs.wait(job_id, faults.BOUND)["state"] == "succeeded"
    arts = httpx.get(f"{fs.url}/v1/jobs/{job_id}/artifacts", timeout=30).json()["artifacts"]
    assert arts and all("X-Amz-Algorithm=AWS4-HMAC-SHA256" in a["url"] for a in arts)


def test_a_failed_chunk_names_the_input_file_not_the_workers_path(fs, tmp_path):
    from hoi.contract import frame_name
    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(tmp_path / "broken", frames=16, seed=3, size=(96, 128))
    (seq / "frames" / frame_name(10)).write_bytes(b"\x89PNG broken")  # met by the flow worker, not the gateway
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(seq, arcname="broken")
    job = fs.wait(fs.submit(buf.getvalue(), 8).json()["id"], faults.BOUND)
    assert job["state"] == "failed" and job["error"]["stage"] == "flow", job
    message = job["error"]["message"]
    assert "input/frames/00010.png: cannot decode image" in message, message
    assert "hoi-cache-" not in message and tempfile.gettempdir() not in message, message


def test_cancel_frees_the_reconstruction_worker_between_iterations(fs, seq):
    row = faults.cancel_reconstruction(fs, seq[1])
    assert row["outcome"] == "cancelled", row
    # the chunk stopped in the middle of its 30,000 iterations (minutes), not after them
    assert row["chunk_state"] == "stopped" and row["recover_s"] < 30, row  # its record says so, not "running"
