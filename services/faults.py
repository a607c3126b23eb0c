"""`hoi bench faults`: the service under faults, through real components, and the bad-input corpus's summary.

A stack of its own (FaultStack): a redis-server on a free port with its append-only file on, moto's S3 server behind
a TCP proxy that can be cut or slowed, and `hoi stack up`'s gateway and one worker per stage, with a short lease so
a fault is found in seconds. Each scenario submits a small synthetic job, injects one fault while a chunk of it
runs, and waits for the job to end; a job that succeeded is compared byte for byte with `hoi run` on the same input.
tests/service/test_faults.py runs the same scenarios and asserts on them.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

TERMINAL = ("succeeded", "failed", "cancelled")
CONFIG: dict = {}  # pipeline config fields of every scenario's job and of its `hoi run` (none: the defaults)


class TcpProxy:
    """127.0.0.1:port -> 127.0.0.1:target, one thread pair per connection. cut() closes the listener and every
    open connection (clients then get 'connection refused'); restore() listens again on the same port. `delay`
    seconds are slept before each block forwarded (a slow network)."""

    def __init__(self, target: int):
        from .stack import free_port

        self.target, self.port, self.delay = target, free_port(), 0.0
        self.conns: list[socket.socket] = []
        self.lock = threading.Lock()
        self.listener: socket.socket | None = None
        self.restore()

    def restore(self) -> None:
        ls = socket.socket()
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(("127.0.0.1", self.port))
        ls.listen(64)
        self.listener = ls
        threading.Thread(target=self._accept, args=(ls,), daemon=True).start()

    def cut(self) -> None:
        ls, self.listener = self.listener, None
        if ls is not None:
            try:
                ls.shutdown(socket.SHUT_RDWR)  # wakes the accept() blocked in its thread (close alone does not)
            except OSError:
                pass
            ls.close()
        with self.lock:
            for c in self.conns:
                try:
                    c.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                c.close()
            self.conns.clear()
        try:  # a cut S3 refuses connections
            socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
        except OSError:
            return
        raise RuntimeError(f"proxy on port {self.port} still accepts connections after the cut")

    def _accept(self, ls: socket.socket) -> None:
        while True:
            try:
                client, _ = ls.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target))
            except OSError:
                client.close()
                continue
            with self.lock:
                self.conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                if self.delay:
                    time.sleep(self.delay)
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


@dataclass
class FaultStack:
    """Redis (AOF on) and moto S3 (behind a TcpProxy) of its own, and the gateway and one worker per stage."""

    root: Path
    lease: float = 3.0
    reaper: float = 0.5
    procs: dict = field(default_factory=dict)

    def start(self) -> "FaultStack":
        from . import stack as stack_mod

        self.root.mkdir(parents=True, exist_ok=True)
        self.redis_port, s3_port = stack_mod.free_port(), stack_mod.free_port()
        self.s3_port = s3_port
        (self.root / "redis").mkdir(exist_ok=True)
        self.start_redis()
        self.procs["s3"] = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                                             str(s3_port)], stdout=(self.root / "s3.log").open("wb"),
                                            stderr=subprocess.STDOUT, start_new_session=True)
        self.proxy = TcpProxy(s3_port)
        self.redis_url = f"redis://127.0.0.1:{self.redis_port}/0"
        env = {"HOI_REDIS_URL": self.redis_url, "HOI_S3_ENDPOINT_URL": f"http://127.0.0.1:{self.proxy.port}",
               "HOI_AUTH": "false", "HOI_LEASE_SECONDS": str(self.lease), "HOI_REAPER_SECONDS": str(self.reaper),
               "HOI_INGEST_TIMEOUT": "4", "HOI_RETRY_BACKOFF": "0.5", "HOI_OUTAGE_SECONDS": "20",
               "HOI_S3_CONNECT_TIMEOUT": "1", "HOI_S3_READ_TIMEOUT": "5", "HOI_REDIS_TIMEOUT": "2"}
        try:
            self.stack = stack_mod.up(self.root / "stack", env=env, timeout=120)
        except BaseException:
            self.stop()
            raise
        return self

    def start_redis(self) -> None:
        self.procs["redis"] = subprocess.Popen(
            ["redis-server", "--bind", "127.0.0.1", "--port", str(self.redis_port), "--save", "", "--appendonly",
             "yes", "--appendfsync", "everysec", "--dir", str(self.root / "redis")],
            stdout=(self.root / "redis.log").open("ab"), stderr=subprocess.STDOUT, start_new_session=True)
        from .stack import _redis_answers

        deadline = time.time() + 30
        while not _redis_answers(f"redis://127.0.0.1:{self.redis_port}/0"):
            if time.time() > deadline:
                raise RuntimeError("redis-server did not come up")
            time.sleep(0.05)

    def kill_redis(self) -> None:
        p = self.procs.pop("redis")
        p.kill()
        p.wait()

    def stop(self) -> None:
        from . import stack as stack_mod

        if getattr(self, "stack", None) is not None:
            stack_mod.down(self.stack.state_dir)
        if getattr(self, "proxy", None) is not None:
            self.proxy.cut()
        for p in self.procs.values():
            p.kill()
            p.wait()
        self.procs.clear()

    # -- a client of this stack ---------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return self.stack.gateway_url

    def db(self):
        import redis

        return redis.Redis.from_url(self.redis_url, decode_responses=True)

    def submit(self, archive: bytes, chunk_size: int, timeout: float = 60):
        import httpx

        return httpx.post(self.url + "/v1/jobs", files={"archive": ("seq.tar.gz", archive)}, timeout=timeout,
                          data={"chunk_size": str(chunk_size), "reconstruction": "false", "config": json.dumps(CONFIG)})

    def job(self, job_id: str) -> dict:
        import httpx

        return httpx.get(f"{self.url}/v1/jobs/{job_id}", timeout=30).json()

    def wait(self, job_id: str, timeout: float) -> dict:
        deadline = time.time() + timeout
        job = {}
        while time.time() < deadline:
            try:
                job = self.job(job_id)
            except Exception:  # the gateway restarting, or a 503 during an outage
                job = {}
            if job.get("state") in TERMINAL:
                return job
            time.sleep(0.2)
        raise TimeoutError(f"job {job_id} not ended {timeout:.0f} s after the fault: {job.get('state')}")

    def outputs(self, job_id: str) -> dict[str, bytes]:
        """Every member of completed.tar and masks.tar, fetched through the artifacts' presigned URLs."""
        import httpx

        out = {}
        for a in httpx.get(f"{self.url}/v1/jobs/{job_id}/artifacts", timeout=30).json()["artifacts"]:
            data = httpx.get(a["url"], timeout=30).raise_for_status().content
            out[a["name"]] = data
            if a["name"].endswith(".tar"):
                with tarfile.open(fileobj=io.BytesIO(data)) as t:
                    out.update({m.name: t.extractfile(m).read() for m in t.getmembers() if m.isfile()})
        return out

    def wait_running(self, job_id: str, stage: str, timeout: float = 60) -> int:
        """Wait until a chunk of `stage` runs; its index."""
        db, deadline = self.db(), time.time() + timeout
        while time.time() < deadline:
            for k, v in db.hgetall(f"hoi:job:{job_id}:chunks").items():
                if k.startswith(stage + ":") and json.loads(v).get("state") == "running":
                    return int(k.split(":")[1])
            time.sleep(0.01)
        raise TimeoutError(f"no chunk of stage {stage} ran within {timeout:.0f} s")

    def kill_worker(self, stage: str) -> dict:
        """kill -9 of the stage's worker's main process (its pool child dies with it); returns its entry."""
        entry = next(p for p in self.stack.processes if p["name"] == f"{stage}1")
        self.stack.kill(entry["name"], signal.SIGKILL)
        return entry

    def kill_pool_child(self, stage: str) -> list[int]:
        """kill -9 of the process that runs the stage's tasks (the worker's prefork pool child: what the kernel's
        out-of-memory killer picks), its main process left running; the pids killed."""
        entry = next(p for p in self.stack.processes if p["name"] == f"{stage}1")
        children = Path(f"/proc/{entry['pid']}/task/{entry['pid']}/children").read_text().split()
        for pid in map(int, children):
            os.kill(pid, signal.SIGKILL)
        return list(map(int, children))


def sequence(root: Path, frames: int = 16) -> tuple[Path, Path, bytes]:
    """The scenarios' input (a tiny synthetic sequence), its `hoi run` output, and its upload."""
    from hoi.amodal.pipeline import PipelineConfig, run_sequence
    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(root / "seq", frames=frames, seed=3, size=(96, 128))
    run_sequence(seq, root / "local", PipelineConfig.from_dict(CONFIG))
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(seq, arcname="seq")
    return seq, root / "local", buf.getvalue()


def identical(fs: FaultStack, job_id: str, local: Path, frames: int) -> bool:
    from hoi.contract import frame_name

    arts = fs.outputs(job_id)
    return all(arts.get(f"{sub}/{frame_name(t)}") == (local / sub / frame_name(t)).read_bytes()
               for t in range(frames) for sub in ("completed", "masks/amodal", "masks/occlusion"))


def _row(name, fs, job_id, cleared, local, frames, **extra) -> dict:
    job = fs.wait(job_id, BOUND)
    row = {"scenario": name, "job": job_id, "outcome": job["state"], "recover_s": round(time.time() - cleared, 2),
           "error": (job.get("error") or {}).get("message"), **extra}
    row["identical"] = identical(fs, job_id, local, frames) if job["state"] == "succeeded" else None
    row["attempts"] = {st: max((c.get("attempt", 0) for c in v["per_chunk"]), default=0)
                       for st, v in job["progress"].items()}
    return row


BOUND = 120  # seconds: every job ends this long after its fault clears (HOI_LEASE_SECONDS + reaper + rerun)
STAGE_CHUNK = 8  # chunk size of the scenarios: 16 frames, 2 chunks


def kill_worker(fs: FaultStack, archive: bytes, local: Path, frames: int, stage: str) -> dict:
    """kill -9 of the stage's worker's main process while one of its chunks runs; the worker is started again (as
    docker's restart policy or Kubernetes would)."""
    fs.proxy.delay = 0.05  # the chunk's S3 reads take long enough to be killed in the middle
    try:
        job_id = fs.submit(archive, STAGE_CHUNK).json()["id"]
        chunk = fs.wait_running(job_id, stage)
        entry = fs.kill_worker(stage)
    finally:
        fs.proxy.delay = 0.0
    cleared = time.time()
    fs.stack.restart(entry)
    row = _row(f"kill -9 {stage} worker", fs, job_id, cleared, local, frames, chunk=chunk)
    return row


def kill_pool_child_each_attempt(fs: FaultStack, archive: bytes, local: Path, frames: int, stage: str) -> dict:
    """kill -9 of the stage's pool child each time one of its chunks runs: the broker hands the chunk out again at
    once, so its lease never runs out; the job must still fail once the attempts are used up, naming the chunk."""
    fs.proxy.delay = 0.05
    try:
        job_id = fs.submit(archive, STAGE_CHUNK).json()["id"]
        kills, deadline = 0, time.time() + BOUND
        while fs.job(job_id).get("state") not in TERMINAL and time.time() < deadline:
            try:
                fs.wait_running(job_id, stage, timeout=5)
            except TimeoutError:
                continue
            kills += bool(fs.kill_pool_child(stage))
            time.sleep(0.5)  # the pool's next child, and the redelivered chunk's next start
    finally:
        fs.proxy.delay = 0.0
    return _row(f"kill -9 {stage} pool child each attempt", fs, job_id, time.time(), local, frames, kills=kills)


def restart_redis(fs: FaultStack, archive: bytes, local: Path, frames: int, down: float = 2.0) -> dict:
    """Redis killed (SIGKILL) while an inpainting chunk runs, and started again `down` s later from its AOF."""
    fs.proxy.delay = 0.05
    try:
        job_id = fs.submit(archive, STAGE_CHUNK).json()["id"]
        fs.wait_running(job_id, "inpainting")
        fs.kill_redis()
    finally:
        fs.proxy.delay = 0.0
    time.sleep(down)
    fs.start_redis()
    return _row(f"Redis killed for {down:g} s (AOF)", fs, job_id, time.time(), local, frames)


def cut_s3(fs: FaultStack, archive: bytes, local: Path, frames: int, seconds: float) -> dict:
    """S3 unreachable (connections refused) for `seconds` while a masking chunk runs."""
    job_id = fs.submit(archive, STAGE_CHUNK).json()["id"]
    fs.wait_running(job_id, "masking")
    fs.proxy.cut()
    time.sleep(seconds)
    fs.proxy.restore()
    cleared = time.time()
    row = _row(f"S3 cut for {seconds:g} s", fs, job_id, cleared, local, frames)
    from .storage import job_prefix

    # a job that ended while S3 was down has its manifest and removals done by the reaper once S3 is back
    deadline, st = cleared + BOUND, fs.stack.store()
    while True:
        manifest = json.loads(st.get(job_prefix(job_id) + "manifest.json"))
        work = [o["Key"] for o in st.list(job_prefix(job_id) + "work/")]
        if (manifest["status"] in TERMINAL and not work) or time.time() > deadline:
            break
        time.sleep(0.2)
    row.update(manifest_status=manifest["status"], left_in_work=work,
               recover_s=max(row["recover_s"], round(time.time() - cleared, 2)))
    return row


def kill_gateway_at_ingest(fs: FaultStack, archive: bytes, local: Path, frames: int) -> dict:
    """kill -9 of the gateway while it stores a job's input (S3 slowed so the upload takes seconds); the gateway is
    started again and the client submits again. The orphaned job must end failed with its reason, its partial
    input, work and temporary folder gone; the job submitted again must succeed."""
    db = fs.db()
    before = set(db.zrange("hoi:jobs", 0, -1))
    fs.proxy.delay = 0.3
    result: dict = {}
    t = threading.Thread(target=lambda: result.update(r=_try(lambda: fs.submit(archive, STAGE_CHUNK, 120))),
                         daemon=True)
    t.start()
    deadline, orphan = time.time() + 60, None
    while orphan is None and time.time() < deadline:
        new = set(db.zrange("hoi:jobs", 0, -1)) - before
        orphan = next(iter(new), None)
        time.sleep(0.01)
    if orphan is None:
        raise TimeoutError("the gateway recorded no job")
    gw = next(p for p in fs.stack.processes if p["name"] == "gateway")
    fs.stack.kill("gateway", signal.SIGKILL)
    fs.proxy.delay = 0.0
    t.join(30)
    leftovers_before = [d.name for d in Path(tempfile.gettempdir()).glob(f"hoi-upload-{gw['pid']}-*")]
    fs.stack.restart(gw)
    cleared = time.time()
    _wait_http(fs.url + "/healthz")
    job = fs.wait(orphan, BOUND)
    from .storage import job_prefix

    keys = [o["Key"] for o in fs.stack.store().list(job_prefix(orphan))]
    row = {"scenario": "kill -9 gateway mid-ingest", "job": orphan, "outcome": job["state"],
           "recover_s": round(time.time() - cleared, 2), "error": (job.get("error") or {}).get("message"),
           "identical": None, "left_in_s3": [k for k in keys if not k.endswith("manifest.json")],
           "temp_before": leftovers_before,
           "temp_after": [d.name for d in Path(tempfile.gettempdir()).glob(f"hoi-upload-{gw['pid']}-*")]}
    again = fs.submit(archive, STAGE_CHUNK).json()["id"]
    job = fs.wait(again, BOUND)
    row["resubmitted"] = job["state"]
    row["identical"] = identical(fs, again, local, frames) if job["state"] == "succeeded" else False
    return row


def cancel_reconstruction(fs: FaultStack, archive: bytes, iterations: int = 30_000) -> dict:
    """DELETE while the reconstruction worker trains a long splat: the seconds until its chunk let go of the worker
    (its lease dropped: the task returned)."""
    import httpx

    r = httpx.post(fs.url + "/v1/jobs", files={"archive": ("seq.tar.gz", archive)}, timeout=60,
                   data={"chunk_size": "8", "config": json.dumps(CONFIG), "reconstruction": json.dumps(
                       {"iterations": iterations, "crop": 32, "sample_fps": 7.5, "hull_points": 300})})
    job_id = r.json()["id"]
    fs.wait_running(job_id, "reconstruction")
    time.sleep(2)  # past gathering and the preview, into the training iterations
    db, member = fs.db(), f"{job_id}|reconstruction|0"
    t0 = time.time()
    assert httpx.delete(f"{fs.url}/v1/jobs/{job_id}", timeout=30).status_code == 202
    while db.zscore("hoi:leases", member) is not None and time.time() - t0 < BOUND:
        time.sleep(0.02)
    freed = time.time() - t0
    chunk = json.loads(db.hget(f"hoi:job:{job_id}:chunks", "reconstruction:0") or "{}")
    return {"scenario": "DELETE during splat training", "job": job_id, "outcome": fs.job(job_id)["state"],
            "recover_s": round(freed, 2), "chunk_state": chunk.get("state"), "identical": None}


def _try(fn):
    try:
        return fn()
    except Exception as e:
        return e


def _wait_http(url: str, timeout: float = 60) -> None:
    import urllib.request

    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except Exception:
            time.sleep(0.1)
    raise TimeoutError(f"{url} did not answer")


def run_all(root: Path, long_cut: float = 60.0, corpus: bool = True, progress=print) -> dict:
    """Every scenario on one FaultStack, then the bad-input corpus against the same gateway."""
    from .jobs import STAGES

    frames = 16
    _, local, archive = sequence(root, frames)
    fs = FaultStack(root / "stack").start()
    rows = []
    try:
        plan = [(f"kill {s}", lambda s=s: kill_worker(fs, archive, local, frames, s)) for s in STAGES]
        plan += [("redis", lambda: restart_redis(fs, archive, local, frames)),
                 ("s3 3s", lambda: cut_s3(fs, archive, local, frames, 3)),
                 ("gateway", lambda: kill_gateway_at_ingest(fs, archive, local, frames))]
        plan.append(("cancel", lambda: cancel_reconstruction(fs, archive)))
        if long_cut:
            plan.append((f"s3 {long_cut:g}s", lambda: cut_s3(fs, archive, local, frames, long_cut)))
        for name, fn in plan:
            progress(f"scenario: {name} ...")
            try:
                rows.append(fn())
            except Exception as e:
                rows.append({"scenario": name, "outcome": f"error: {type(e).__name__}: {e}", "recover_s": None,
                             "identical": None})
            progress(f"  {rows[-1]['outcome']} ({rows[-1].get('recover_s')} s)")
        summary = corpus_summary(fs) if corpus else {"missing": "skipped (--no-corpus)"}
    finally:
        fs.stop()
    return {"faults": rows, "corpus": summary}


def corpus_summary(fs: FaultStack) -> dict:
    """The bad-input corpus (services/bench_inputs.py) against the stack's gateway, when it is there."""
    try:
        from .bench_inputs import run_corpus
    except ImportError as e:
        return {"missing": f"no bad-input corpus to run (services/bench_inputs.run_corpus: {e})"}
    from .storage import Store

    gw = next((p["pid"] for p in fs.stack.processes if p["name"] == "gateway"), None)
    # the corpus checks S3 straight at the server, not through the proxy the faults cut
    direct = Store(fs.stack.settings().model_copy(update={"s3_endpoint_url": f"http://127.0.0.1:{fs.s3_port}",
                                                          "s3_read_timeout": 120}))
    try:
        return run_corpus(fs.url, fs.stack.settings(), store=direct, gateway_pid=gw, tmp_dir=tempfile.gettempdir())
    except Exception as e:  # the fault table is still printed and written
        return {"missing": f"the corpus run stopped: {type(e).__name__}: {e}"}


def cmd_bench_faults(args) -> int:
    root = Path(tempfile.mkdtemp(prefix="hoi-bench-faults-"))
    try:
        result = run_all(root, args.long_cut, not args.no_corpus)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    rows, corpus = result["faults"], result["corpus"]
    print(f"\n{'scenario':<32} {'outcome':<10} {'recover s':>9}  identical")
    for r in rows:
        print(f"{r['scenario']:<32} {str(r['outcome'])[:10]:<10} {str(r.get('recover_s')):>9}  {r.get('identical')}")
        if r.get("error"):
            print(f"{'':<32} reason: {r['error']}")
    if "missing" in corpus:
        print(f"\nbad-input corpus: {corpus['missing']}")
    else:
        print(f"\nbad-input corpus: {corpus['passed']} of {corpus['cases']} cases refused as expected, leaving "
              f"nothing behind; gateway peak RSS growth over the bombs {corpus.get('bomb_rss_growth_mb')} MB")
        for r in corpus["failed"]:
            print(f"  FAILED {r['case']}: expected {r['expected']}, got {r['status']} {r['detail'][:100]} "
                  f"{r['left_behind'] or ''}")
    if args.json:
        Path(args.json).write_text(json.dumps({"faults": rows, "corpus": corpus, "bound_s": BOUND}, indent=2))
    return 0


def add_commands(sub, bench) -> None:
    bf = bench.add_parser("faults", help="the service under faults: kill -9 of each worker kind, Redis and S3 "
                          "outages, the gateway killed mid-ingest; and the bad-input corpus",
                          description="Starts a stack of its own (redis-server with AOF on a free port, moto's S3 "
                          "behind a TCP proxy that can be cut), runs one small job per fault scenario and prints "
                          "each outcome, the seconds from the fault clearing to the job's end, and whether the "
                          "output is byte-identical to `hoi run`; then the bad-input corpus's summary.")
    bf.add_argument("--long-cut", type=float, default=60.0, help="seconds of the long S3 cut (0: skip it)")
    bf.add_argument("--no-corpus", action="store_true", help="only the fault scenarios")
    bf.add_argument("--json", help="write the table here")
    bf.set_defaults(func=cmd_bench_faults)
