"""One stack with authentication on and small bounds, shared by test_security.py and test_bad_inputs.py: started
once per test process (whichever module asks first; two when pytest-xdist runs the two files in two), stopped when
its session ends. Its own redis-server on a free
port (never the machine's shared one); S3 is moto's server over HTTP; no workers (nothing here needs a job to run),
so jobs stay queued."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

LIMITS = {"HOI_MAX_UPLOAD_MB": "8", "HOI_MAX_UNPACKED_MB": "32", "HOI_MAX_ARCHIVE_MEMBERS": "2000",
          "HOI_MAX_JSON_MB": "1", "HOI_MAX_FIELD_KB": "64", "HOI_MAX_FRAMES": "40", "HOI_S3_INPUT_MAX_OBJECTS": "200",
          "HOI_MAX_PROMPT_CHARS": "1000", "HOI_TENANT_JOBS_IN_FLIGHT": "50", "HOI_TENANT_FRAMES_PER_DAY": "100000"}

_state: dict = {}


def hoi(*args, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "hoi.cli", *args], env={**os.environ, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


def settings_of(stack):
    """The Settings the stack's gateway runs with."""
    from services.settings import Settings

    names = {k[len("HOI_"):].lower(): v for k, v in LIMITS.items()}
    return Settings(**{**stack.settings().model_dump(), **names})


def get(tmp_path_factory, config):
    if "stack" in _state:
        return _state["stack"]
    import shutil
    import time

    import pytest
    import redis

    from services import stack as stack_mod

    if not shutil.which("redis-server"):
        pytest.skip("no redis-server to start this module's own Redis")
    state = tmp_path_factory.mktemp("secure-stack")
    port = stack_mod.free_port()
    redis_proc = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(port), "--save", "",
                                   "--appendonly", "no"], stdout=subprocess.DEVNULL, cwd=state)
    url = f"redis://127.0.0.1:{port}/0"
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            redis.Redis.from_url(url).ping()
            break
        except redis.ConnectionError:
            time.sleep(0.1)
    tmp = state / "tmp"  # the gateway's TMPDIR: a rejected upload must leave nothing here
    tmp.mkdir()
    try:
        st = stack_mod.up(state, workers={}, env={"HOI_AUTH": "on", "HOI_REDIS_URL": url, "TMPDIR": str(tmp),
                                                  **LIMITS})
    except BaseException:
        redis_proc.kill()
        raise
    st.tmp_dir = tmp
    st.gateway_pid = next(p["pid"] for p in st.processes if p["name"] == "gateway")
    st.keys = {}
    for name, extra in (("alice", []), ("bob", []), ("carol", ["--jobs-in-flight", "2"]),
                        ("dave", ["--frames-per-day", "20"])):
        r = hoi("keys", "create", name, *extra, env={"HOI_REDIS_URL": st.env["HOI_REDIS_URL"]})
        assert r.returncode == 0, r.stderr
        st.keys[name] = r.stdout.strip().splitlines()[-1]
    _state["stack"] = st

    def stop():
        stack_mod.down(Path(state))
        redis_proc.terminate()
        redis_proc.wait(10)

    config.add_cleanup(stop)
    return st
