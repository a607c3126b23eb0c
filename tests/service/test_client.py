"""The service's client (`hoi submit`, `hoi jobs`, services/client.py) against a real `hoi stack up`; the README's
service commands as written; `hoi bench service` with a single worker count. About 2 minutes in all."""
import http.server
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from local_stack import running_stack
from conftest import video_clip
from hoi.amodal.pipeline import run_sequence
from hoi.contract import frame_name

REDIS_DB = 12  # this module's own database on a shared Redis (test_web 10, test_service 13, the benchmark 14)
README_REDIS_DB = 11  # the README's stack, where `hoi stack up` takes HOI_REDIS_URL
ROOT = Path(__file__).resolve().parents[2]
TERMINAL = ("succeeded", "failed", "cancelled")


def _env(**extra):
    """The environment of a `hoi` subprocess: no client or Redis settings inherited from whoever runs the tests."""
    env = {k: v for k, v in os.environ.items() if k not in ("HOI_URL", "HOI_API_KEY", "HOI_REDIS_URL", "REDIS_URL")}
    return {**env, **extra}


def _hoi(*args, env=None, timeout=240, cwd=None):
    return subprocess.run([sys.executable, "-m", "hoi.cli", *map(str, args)], env=_env(**(env or {})),
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)


def _redis_flush(db):
    import redis

    try:
        redis.Redis(db=db, socket_connect_timeout=1).flushdb()
        return True
    except redis.ConnectionError:
        return False  # no Redis on 6379: `hoi stack up` starts its own


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with running_stack(tmp_path_factory, "client-stack", REDIS_DB) as st:
        yield st


@pytest.fixture(scope="module")
def local(tiny_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("client-local") / "out"
    run_sequence(tiny_seq, out)
    return out


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _assert_same_output(out: Path, local: Path):
    """Every file `hoi run` wrote is there with the same bytes, except the manifests, which record the run's own
    times (and the service's chunking); nothing else is there."""
    got, want = _files(out), _files(local)
    assert set(got) == set(want), set(got) ^ set(want)
    assert len([n for n in want if n.startswith("completed/")]) == 16
    for name in want:
        if name != "manifest.json":
            assert got[name] == want[name], name
    assert json.loads(got["manifest.json"])["status"] == "succeeded"


def _job_id(stdout: str) -> str:
    m = re.search(r"^job ([0-9a-f]{32}):", stdout, re.M)
    assert m, stdout
    return m.group(1)


def _state(stack, job_id):
    return httpx.get(f"{stack.gateway_url}/v1/jobs/{job_id}").json()["state"]


def _wait_ended(stack, job_id, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline:
        state = _state(stack, job_id)
        if state in TERMINAL:
            return state
        time.sleep(0.3)
    raise AssertionError(f"job {job_id} still {state} after {timeout}s")


@pytest.fixture(scope="module")
def finished(stack, tiny_seq, tmp_path_factory):
    """`hoi submit --wait` on the tiny sequence: (job id, output directory, the command's result)."""
    out = tmp_path_factory.mktemp("client-out") / "out"
    r = _hoi("submit", tiny_seq, "--url", stack.gateway_url, "--chunk-size", 4, "--no-reconstruction", "--wait",
             "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    return _job_id(r.stdout), out, r


def test_submit_wait_gives_hoi_runs_output(finished, local):
    job_id, out, r = finished
    _assert_same_output(out, local)
    assert f"job {job_id} succeeded: 4 artifacts -> {out}" in r.stdout
    assert "upload" in r.stderr and "inpainting" in r.stderr  # the progress bars


def test_jobs_list_into_a_closed_pipe_stops_quietly(stack, finished):
    # `hoi jobs list | head -1`: the reader goes before the list is written; no "Broken pipe" error, no traceback
    p = subprocess.Popen([sys.executable, "-m", "hoi.cli", "jobs", "list", "--url", stack.gateway_url], env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(60) == 128 + signal.SIGPIPE and err == "", err


def test_jobs_list_show_fetch(stack, finished, local, tmp_path):
    job_id, _, _ = finished
    gw = ("--url", stack.gateway_url)
    r = _hoi("jobs", "list", *gw)
    assert r.returncode == 0 and re.search(rf"^{job_id}  succeeded ", r.stdout, re.M), r.stdout + r.stderr
    r = _hoi("jobs", "show", job_id, *gw)
    assert r.returncode == 0, r.stderr
    shown = json.loads(r.stdout)
    assert shown["id"] == job_id and shown["state"] == "succeeded" and shown["progress"]["inpainting"]["chunks"] == 4
    r = _hoi("jobs", "fetch", job_id, "--out", tmp_path / "again", *gw)
    assert r.returncode == 0, r.stderr
    _assert_same_output(tmp_path / "again", local)
    r = _hoi("jobs", "fetch", job_id, "--out", tmp_path / "again", *gw)  # an earlier output is replaced
    assert r.returncode == 0, r.stderr
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    r = _hoi("jobs", "fetch", job_id, "--out", tmp_path / "other", *gw)  # anything else is left alone
    assert r.returncode != 0 and "not an earlier output" in r.stderr
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_jobs_cancel(stack, tiny_seq, tmp_path):
    gw = ("--url", stack.gateway_url)
    (tmp_path / "recon.json").write_text('{"iterations": 5}')
    r = _hoi("submit", tiny_seq, *gw, "--chunk-size", 1, "--recon-config", tmp_path / "recon.json")
    assert r.returncode == 0, r.stderr
    job_id = _job_id(r.stdout)
    r = _hoi("jobs", "show", job_id[:10], *gw)  # the start of an id, as the web page shows it
    assert r.returncode == 0 and json.loads(r.stdout)["id"] == job_id, r.stdout + r.stderr
    import redis

    record = redis.Redis.from_url(stack.env["HOI_REDIS_URL"]).hget(f"hoi:job:{job_id}", "recon")
    assert json.loads(record)["iterations"] == 5  # the reconstruction fields went with the job
    r = _hoi("jobs", "cancel", job_id, *gw)
    assert r.returncode == 0 and f"job {job_id} cancelled" in r.stdout, r.stdout + r.stderr
    assert _state(stack, job_id) == "cancelled"
    r = _hoi("jobs", "cancel", job_id, *gw)  # the gateway's 409, as it wrote it
    assert r.returncode != 0 and f"409 Conflict: job '{job_id}' already cancelled" in r.stderr, r.stderr
    r = _hoi("jobs", "fetch", job_id, "--out", tmp_path / "out", *gw)
    assert r.returncode != 0 and f"job {job_id} was cancelled" in r.stderr and not (tmp_path / "out").exists()
    r = _hoi("jobs", "show", "0" * 32, *gw)
    assert r.returncode != 0 and f"404 Not Found: job '{'0' * 32}' not found" in r.stderr
    # an id goes into the URL's path: what is not one is refused here, where '../../healthz' reached /healthz
    for bad in ("nope", "../../healthz", "", "?limit=1", "b82"):
        r = _hoi("jobs", "show", bad, *gw)
        assert r.returncode == 2 and f"{bad!r} is not a job id" in r.stderr, (bad, r.stdout, r.stderr)
    r = _hoi("jobs", "show", "ffff", *gw)
    assert r.returncode == 2 and "no job of yours has an id that starts 'ffff'" in r.stderr, r.stderr


def test_video_with_masks(stack, tiny_seq, tmp_path):
    clip = video_clip(tiny_seq, tmp_path / "clip", 8)  # the first 8 frames
    run_sequence(clip, tmp_path / "local")
    r = _hoi("submit", clip / "video.mp4", "--masks", clip / "masks", "--url", stack.gateway_url, "--chunk-size", 4,
             "--wait", "--out", tmp_path / "out")  # the prompt from the meta.json beside the video
    assert r.returncode == 0, r.stdout + r.stderr
    got, want = _files(tmp_path / "out"), _files(tmp_path / "local")
    assert set(got) == set(want) and all(got[n] == want[n] for n in want if n != "manifest.json")


def test_bad_input_prints_the_gateways_message(stack, tiny_seq, tmp_path):
    bad = tmp_path / "broken"
    shutil.copytree(tiny_seq, bad)
    cv2.imwrite(str(bad / "masks/occluder/00004.png"), np.zeros((10, 10), np.uint8))
    before = httpx.get(stack.gateway_url + "/v1/jobs").json()["total"]
    r = _hoi("submit", bad, "--url", stack.gateway_url, "--wait", "--out", tmp_path / "out")
    assert r.returncode != 0 and not (tmp_path / "out").exists()
    # named as the user named the directory, not as the tar the client made of it (broken.tar:broken/...)
    assert "422 Unprocessable" in r.stderr and f"{bad}/masks/occluder/00004.png: mask is 10x10, expected 128x96" \
        in r.stderr and ".tar:" not in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and httpx.get(stack.gateway_url + "/v1/jobs").json()["total"] == before
    (bad / "config.json").write_text("{not json")
    r = _hoi("submit", tiny_seq, "--url", stack.gateway_url, "--config", bad / "config.json")
    assert r.returncode != 0 and "config.json: not a readable JSON file of pipeline config fields" in r.stderr
    r = _hoi("submit", tmp_path / "absent", "--url", stack.gateway_url)
    assert r.returncode != 0 and "absent: no such file or directory" in r.stderr
    r = _hoi("submit", tiny_seq / "frames" / frame_name(0), "--url", stack.gateway_url)  # not a sequence
    assert r.returncode != 0 and "needs --masks" in r.stderr
    # the gateway's own validation errors (FastAPI's list of them) read as a sentence, not as JSON
    r = _hoi("jobs", "list", "--limit", "0", "--url", stack.gateway_url)
    assert r.returncode == 2 and "query parameter 'limit' = '0': Input should be greater than or equal to 1" \
        in r.stderr and '"loc"' not in r.stderr, r.stderr


def test_wrong_url_is_a_clear_connection_error(tiny_seq, tmp_path):
    from services.stack import free_port

    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    for args in (("jobs", "list"), ("submit", tiny_seq, "--wait", "--out", tmp_path / "out")):
        r = _hoi(*args, "--url", url)
        assert r.returncode != 0 and f"cannot reach the gateway at {url}: ConnectError" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
    r = _hoi("jobs", "list", cwd=tmp_path)  # no --url, no HOI_URL, no stack started here
    assert r.returncode != 0 and "no gateway URL: pass --url, set HOI_URL" in r.stderr


class _Scripted(http.server.BaseHTTPRequestHandler):
    """A real HTTP server that answers from a script: for the client's retry logic, which the stack never
    exercises (its gateway does not answer 503 on its own)."""

    script: list = []
    seen: list = []

    def _answer(self):
        length = int(self.headers.get("content-length") or 0)
        body = self.rfile.read(length) if length else b""
        type(self).seen.append((time.monotonic(), self.command, self.path, self.headers.get("authorization"), body))
        status, headers, payload = type(self).script.pop(0) if type(self).script else (500, {}, b"script ended")
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        self.send_header("content-length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    do_GET = do_POST = do_DELETE = _answer

    def log_message(self, *args):
        pass


@pytest.fixture
def scripted():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Scripted)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    _Scripted.script, _Scripted.seen, _Scripted.server = [], [], server
    yield f"http://127.0.0.1:{server.server_address[1]}", _Scripted
    server.shutdown()
    server.server_close()


def test_503_is_retried_after_retry_after_and_the_key_is_sent(scripted, tiny_seq):
    from services.client import Client, ServiceError

    url, handler = scripted
    accepted = json.dumps({"id": "a" * 32, "state": "queued", "frames": 16, "n_chunks": 1}).encode()
    handler.script = [(503, {"Retry-After": "1"}, b'{"detail": "busy"}'), (503, {}, b'{"detail": "busy"}'),
                      (202, {"content-type": "application/json"}, accepted)]
    with Client(url, "k3y", max_backoff=1) as c:
        assert c.submit(tiny_seq)["id"] == "a" * 32
    (t0, *_), (t1, *_), (t2, _, path, auth, body) = handler.seen
    assert t1 - t0 >= 0.9  # waited the Retry-After it was given
    assert path == "/v1/jobs" and auth == "Bearer k3y"
    assert b'filename="tiny.tar"' in body and b"tiny/meta.json" in body and b"tiny/gt/" not in body  # gt stays home
    assert all(len(s[4]) == len(body) > 0 for s in handler.seen)  # every retry sent the whole upload again
    handler.script = [(503, {"Retry-After": "0"}, b"overloaded, try later")] * 3
    with Client(url, retries=2) as c, pytest.raises(ServiceError) as e:
        c.status("x")
    assert str(e.value) == "GET /v1/jobs/x: 503 Service Unavailable: overloaded, try later" and e.value.status == 503
    assert handler.seen[-1][3] is None  # no key, no header


def test_event_stream_is_followed_when_the_gateway_has_one(scripted):
    from services.client import Client

    url, handler = scripted

    def status(state, done):
        return {"id": "j", "state": state, "stage": "flow", "frames": 4,
                "progress": {"flow": {"chunks_done": done, "chunks": 1, "frames_done": done * 4, "per_chunk": []}}}

    events = b"".join(b": keep-alive\n\nevent: status\ndata: " + json.dumps(status(s, d)).encode() + b"\n\n"
                      for s, d in (("running", 0), ("succeeded", 1)))
    handler.script = [(200, {"content-type": "text/event-stream"}, events)]
    with Client(url) as c:
        assert [j["state"] for j in c.events("j")] == ["running", "succeeded"]
    assert [s[2] for s in handler.seen] == ["/v1/jobs/j/events"]  # no polling needed
    handler.script = [(404, {}, b'{"detail": "Not Found"}'), (200, {}, json.dumps(status("running", 0)).encode()),
                      (200, {}, json.dumps(status("succeeded", 1)).encode())]
    with Client(url) as c:
        assert c.wait("j")["state"] == "succeeded"
    assert [s[2] for s in handler.seen[1:]] == ["/v1/jobs/j/events", "/v1/jobs/j", "/v1/jobs/j"]


def test_a_fetch_whose_output_is_gone_leaves_out_as_it_was(scripted, tmp_path):
    # `hoi stack up`'s object store keeps nothing over a restart, while Redis still lists the job as succeeded: the
    # gateway then lists no artifacts, and the fetch wrote an empty folder over the earlier output, exit 0
    from services.client import Client, ServiceError

    url, handler = scripted
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text('{"status": "succeeded"}')
    listing = json.dumps({"id": "a" * 32, "state": "succeeded", "artifacts": []}).encode()
    handler.script = [(200, {"content-type": "application/json"}, listing)]
    with Client(url) as c, pytest.raises(ServiceError, match="output is not in the object store") as e:
        c.fetch("a" * 32, out)
    assert f"{out} is left as it was" in str(e.value)
    assert [p.name for p in out.iterdir()] == ["manifest.json"] and [p.name for p in tmp_path.iterdir()] == ["out"]


def test_an_api_key_is_stripped_and_a_broken_one_refused_unechoed(scripted):
    from services.client import Client, ServiceError

    url, handler = scripted
    handler.script = [(200, {"content-type": "application/json"}, b'{"jobs": [], "total": 0}')]
    with Client(url, " k3y\n") as c:  # a key read from a file keeps its newline
        c.list()
    assert handler.seen[-1][3] == "Bearer k3y"
    for bad in ("k3y with space", "k3y\nsecond line", "ключ"):
        with pytest.raises(ServiceError, match="has spaces, line breaks or characters outside ASCII") as e:
            Client(url, bad)
        assert bad not in str(e.value)


def test_wait_rides_out_a_gateway_that_restarts(scripted):
    from services.client import Client

    url, handler = scripted
    port = int(url.rsplit(":", 1)[1])
    running, done = ({"id": "j", "state": s, "stage": "flow", "frames": 4, "progress": {}} for s in
                     ("running", "succeeded"))
    handler.script = [(404, {}, b'{"detail": "Not Found"}')] + [(200, {}, json.dumps(running).encode())] * 2
    later = []

    def restart():  # the gateway goes away after its second answer and is back 1.5 s later, on the same port
        while len(handler.seen) < 3:
            time.sleep(0.01)
        handler.server.shutdown()
        handler.server.server_close()
        time.sleep(1.5)
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), _Scripted)
        handler.script = [(200, {}, json.dumps(done).encode())]
        later.append(server)
        server.serve_forever()

    threading.Thread(target=restart, daemon=True).start()
    with Client(url, max_backoff=1) as c:
        assert c.wait("j")["state"] == "succeeded"
    later[0].shutdown()
    later[0].server_close()


def _follow(stack, tiny_seq, tmp_path, stdin):
    """Start `hoi submit --wait` on a job of many chunks and Ctrl-C it once it follows the job."""
    p = subprocess.Popen([sys.executable, "-m", "hoi.cli", "submit", str(tiny_seq), "--url", stack.gateway_url,
                          "--chunk-size", "1", "--no-reconstruction", "--wait", "--out", str(tmp_path / "out")],
                         env=_env(), stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         # a runner started in the background by a shell ignores SIGINT, and a child inherits that:
                         # Python then installs no KeyboardInterrupt handler, so give the client the default back
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    line = p.stdout.readline()
    job_id = _job_id(line)
    time.sleep(0.5)  # inside wait()
    p.send_signal(signal.SIGINT)
    return p, job_id


def test_ctrl_c_without_a_terminal_leaves_the_job_running(stack, tiny_seq, tmp_path):
    p, job_id = _follow(stack, tiny_seq, tmp_path, subprocess.DEVNULL)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and f"job {job_id} was not cancelled (stdin is not a terminal" in err, err
    assert _state(stack, job_id) != "cancelled"
    httpx.delete(f"{stack.gateway_url}/v1/jobs/{job_id}")  # free the workers for the next test


def test_ctrl_c_at_a_terminal_asks_and_cancels(stack, tiny_seq, tmp_path):
    import pty

    master, slave = pty.openpty()
    try:
        p, job_id = _follow(stack, tiny_seq, tmp_path, slave)
        os.write(master, b"y\n")
        out, err = p.communicate(timeout=60)
    finally:
        os.close(master)
        os.close(slave)
    assert f"cancel job {job_id}? [y/N]" in out and f"job {job_id} cancelled" in err, out + err
    assert p.returncode == 130 and _state(stack, job_id) == "cancelled" and not (tmp_path / "out").exists()


def _readme_service_block() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"Locally, without Docker.*?\n```sh\n(.*?)```", text, re.S)
    assert m, "README: no sh block after 'Locally, without Docker'"
    return m.group(1).strip().splitlines()


def test_readme_service_commands(tmp_path):
    """The README's service lines, verbatim, in a directory whose .venv is this test's venv. The first line (make
    the venv, install `.[service]`) is checked, not run: this venv has `.[test]`, which includes `[service]`."""
    install, *lines = _readme_service_block()
    assert install == "python3 -m venv .venv && .venv/bin/pip install -e '.[service]'   # the service extra: " \
                      "moto's S3 server"
    assert any("hoi stack up" in x for x in lines) and any("hoi submit" in x for x in lines)
    assert lines[-1].startswith(".venv/bin/hoi stack down")
    (tmp_path / ".venv").symlink_to(Path(sys.prefix))
    (tmp_path / "tmp").mkdir()
    env = _env(TMPDIR=str(tmp_path / "tmp"), PATH=os.environ.get("PATH", ""))
    if _redis_flush(README_REDIS_DB):
        env["HOI_REDIS_URL"] = f"redis://127.0.0.1:6379/{README_REDIS_DB}"  # not the machine's database 0
    try:
        r = subprocess.run(["bash", "-e", "-c", "\n".join(lines)], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=240)
        assert r.returncode == 0, r.stdout + r.stderr
    finally:
        if (tmp_path / ".hoi-stack" / "stack.json").exists():
            _hoi("stack", "down", "--state-dir", tmp_path / ".hoi-stack")
    assert not (tmp_path / ".hoi-stack" / "stack.json").exists()  # the README's last line stopped it
    out, = (tmp_path / "tmp").glob("tmp.*/out")
    assert len(list((out / "completed").glob("*.png"))) == 16 and (out / "masks" / "amodal").is_dir()
    assert re.search(r"^job [0-9a-f]{32} succeeded: 4 artifacts -> ", r.stdout, re.M), r.stdout


def test_a_stage_gets_its_bar_when_it_starts_and_flow_counts_pairs():
    """Each stage's bar was made at the job's first event, so every bar ended with the whole job's time and rate;
    and flow's counted 30 of 30 where the page says 29 pairs."""
    from services.client import _draw

    made = []

    class Bar:
        def __init__(self, total, desc, unit, **kw):
            self.total, self.unit, self.n = total, unit, 0
            made.append((desc.strip(), total, unit))

        def update(self, k):
            self.n += k

    def job(flow, memory):
        return {"frames": 30, "progress": {
            "flow": {"frames_done": flow, "chunks_done": int(flow == 29), "chunks": 1, "per_chunk": [{"state": "running"}]},
            "memory": {"frames_done": memory, "chunks_done": 0, "chunks": 1,
                       "per_chunk": [{"state": "running" if memory else "pending"}]}}}

    bars = {}
    _draw(bars, job(5, 0), Bar)
    assert made == [("flow", 29, "pair")] and bars["flow"].n == 5
    _draw(bars, job(29, 3), Bar)
    assert made == [("flow", 29, "pair"), ("memory", 30, "frame")] and bars["flow"].n == 29 and bars["memory"].n == 3
