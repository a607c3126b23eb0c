"""The reaper against a real Redis (database 8 of the one on 127.0.0.1:6379; skipped where none answers), in this
process: a chunk whose worker stopped renewing its lease on its last attempt fails with its job, as a chunk the
worker gives up on does: the error on the chunk's record too, and counted as a failure."""
import json
import uuid

import pytest

REDIS_DB = 8  # this module's own database (test_multi_target 9, test_web 10, test_client 12, test_service 13)


@pytest.fixture
def service(monkeypatch):
    import redis
    from services import jobs, storage
    from services.settings import settings

    url = f"redis://127.0.0.1:6379/{REDIS_DB}"
    try:
        redis.Redis.from_url(url, socket_connect_timeout=1).flushdb()
    except redis.ConnectionError:
        pytest.skip("no Redis on 127.0.0.1:6379")
    # S3 refused at once: the failed job's S3 side is left to a later pass (hoi:cleanup), as in an outage
    for k, v in {"HOI_REDIS_URL": url, "HOI_S3_ENDPOINT_URL": "http://127.0.0.1:9", "HOI_TASK_MAX_RETRIES": "2",
                 "AWS_ACCESS_KEY_ID": "x", "AWS_SECRET_ACCESS_KEY": "x", "HOI_S3_CONNECT_TIMEOUT": "1"}.items():
        monkeypatch.setenv(k, v)
    settings.cache_clear()
    monkeypatch.setattr(jobs, "_redis", None)
    monkeypatch.setattr(storage, "_shared", None)  # made afresh from this environment, and put back after
    yield jobs
    jobs.db().flushdb()
    settings.cache_clear()  # the next test of this process reads its own environment


def test_a_chunk_whose_worker_died_on_its_last_attempt_fails_with_its_error(service):
    from services import metrics
    from services.reaper import Reaper

    jobs, job_id = service, uuid.uuid4().hex
    jobs.db().set("hoi:epoch", "x")  # Redis kept its data: nothing to restore from S3
    jobs.create(job_id, {"n_chunks": 1, "frames": 8})
    jobs.ingested(job_id)
    jobs.set_state(job_id, "running", stage="flow")
    for _ in range(3):  # HOI_TASK_MAX_RETRIES + 1 starts, the last one's worker gone
        jobs.started_attempt(job_id, "flow", 0)
    jobs.hold_lease(job_id, "flow", 0, -1)
    before = metrics.FAILURES.labels("flow")._value.get()
    done = Reaper().once()
    assert any("lost its worker 3 times; failed" in line for line in done), done
    job = jobs.get(job_id)
    assert job["state"] == "failed" and job["error"]["stage"] == "flow" and job["error"]["chunk"] == 0, job
    chunk = json.loads(jobs.db().hget(f"hoi:job:{job_id}:chunks", "flow:0"))
    assert chunk["state"] == "failed" and "on each of its 3 attempts" in chunk["error"], chunk
    assert metrics.FAILURES.labels("flow")._value.get() == before + 1
    assert jobs.leases() == {}
