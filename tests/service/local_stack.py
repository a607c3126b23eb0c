"""`hoi stack up` for one test module: its own database of the machine's Redis (or the stack's own redis-server
where there is none), moto's S3 over HTTP, the gateway and the workers as processes; stopped after the module,
checking that every process it started is gone."""
from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager

import pytest

# what a developer's shell may hold for a client of another stack, or for a gateway elsewhere: not this one's
_CLIENT_ENV = ("HOI_URL", "HOI_API_KEY", "HOI_REDIS_URL", "REDIS_URL", "HOI_ALLOWED_HOSTS")


def hoi(*args, env=None, timeout=240):
    base = {k: v for k, v in os.environ.items() if k not in _CLIENT_ENV}
    return subprocess.run([sys.executable, "-m", "hoi.cli", *map(str, args)], env={**base, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


@contextmanager
def hoi_view(out, *args, cwd=None):
    """`hoi view OUT [ARGS]` as a process, once it answers: yields (its page's URL, the base URL of its routes, the
    rest of what it prints)."""
    import time

    import httpx

    view = subprocess.Popen([sys.executable, "-m", "hoi.cli", "view", str(out), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True, cwd=cwd)
    try:
        line = view.stdout.readline()
        assert line.startswith("hoi view: ") and "http://127.0.0.1:" in line, line
        url = line.split(" at ")[1].split()[0]
        base = url.split("/#")[0]
        deadline = time.time() + 30
        while True:
            try:
                httpx.get(base + "/v1/jobs/local", timeout=2).raise_for_status()
                break
            except httpx.HTTPError:
                assert time.time() < deadline, "hoi view did not answer"
                time.sleep(0.2)
        yield url, base, view.stdout
    finally:
        os.killpg(view.pid, 15)
        view.wait(20)


@contextmanager
def running_stack(tmp_path_factory, name: str, redis_db: int, env: dict | None = None, workers: str | None = None):
    import redis

    from services.stack import Stack

    try:
        redis.Redis(db=redis_db, socket_connect_timeout=1).flushdb()
    except redis.ConnectionError:
        pass  # no Redis on 6379: `hoi stack up` starts its own
    state = tmp_path_factory.mktemp(name)
    r = hoi("stack", "up", "--state-dir", state, "--redis-db", redis_db, *(["--workers", workers] if workers else []),
            env={"HOI_RETRY_BACKOFF": "0.2", **(env or {})})
    assert r.returncode == 0, r.stdout + r.stderr
    st = Stack.load(state)
    yield st
    pids = [p["pid"] for p in st.processes]
    r = hoi("stack", "down", "--state-dir", state)
    assert r.returncode == 0, r.stderr
    for pid in pids:  # every process it started is gone
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)
