"""`hoi stack up` / `hoi stack down`: the docker-compose topology as local processes, for development and tests.

Redis: the one listening on 127.0.0.1:6379 when there is one, else a `redis-server` started here. S3: a MinIO
binary when installed, else moto's server mode (real HTTP, in memory). Then the gateway (uvicorn) and the workers
(Celery, prefork with one pool process each). `down` stops exactly the processes `up` started, by their recorded
process groups; a Redis that was already running is left alone.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .jobs import STAGES

STATE_FILE = "stack.json"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(what: str, ok, timeout: float, logs: list[Path]) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if ok():
                return
        except Exception:
            pass
        time.sleep(0.2)
    tails = "\n".join(f"--- {p}:\n" + "".join(p.read_text(errors="replace").splitlines(True)[-15:])
                      for p in logs if p.exists())
    raise RuntimeError(f"{what} did not come up within {timeout:.0f}s\n{tails}")


def _redis_answers(url: str) -> bool:
    import redis

    try:
        return bool(redis.Redis.from_url(url, socket_connect_timeout=0.5).ping())
    except Exception:
        return False


@dataclass
class Stack:
    state_dir: Path
    id: str
    env: dict
    gateway_url: str
    processes: list[dict] = field(default_factory=list)

    def save(self) -> None:
        d = asdict(self)
        d["state_dir"] = str(self.state_dir)
        (self.state_dir / STATE_FILE).write_text(json.dumps(d, indent=2))

    @classmethod
    def load(cls, state_dir: Path) -> "Stack":
        d = json.loads((Path(state_dir) / STATE_FILE).read_text())
        d["state_dir"] = Path(d["state_dir"])
        return cls(**d)

    def start(self, name: str, argv: list[str], env: dict | None = None) -> dict:
        log = self.state_dir / f"{name}.log"
        with log.open("wb") as out:  # the child has its own copy of the descriptor
            proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                    env={**os.environ, **self.env, **(env or {})}, cwd=self.state_dir)
        entry = {"name": name, "pid": proc.pid, "started": _started(proc.pid), "log": str(log), "argv": argv,
                 **({"env": env} if env else {})}
        self.processes.append(entry)
        self.save()
        return entry

    def start_worker(self, name: str, module: str, queues: list[str]) -> dict:
        port = free_port()
        return self.start(name, [sys.executable, "-m", "celery", "-A", module, "worker", "-Q", ",".join(queues),
                                 "-c", "1", "-n", f"{name}@{self.id}", "--without-gossip", "--without-mingle",
                                 "-l", "info"], {"HOI_METRICS_PORT": str(port)})

    def wait_for_workers(self, timeout: float = 90) -> None:
        import redis

        r = redis.Redis.from_url(self.env["HOI_REDIS_URL"], decode_responses=True)
        names = {f"{p['name']}@{self.id}" for p in self.processes if "HOI_METRICS_PORT" in p.get("env", {})}
        _wait("workers " + ", ".join(sorted(names)), lambda: names <= r.smembers("hoi:workers"), timeout,
              [Path(p["log"]) for p in self.processes])

    def kill(self, name: str, sig: int = signal.SIGKILL) -> list[int]:
        """Send `sig` to the main process of `name` alone (not its group: a worker's pool child is left to notice),
        and forget it; returns the pids. For the fault tests: `restart` starts it again."""
        pids = []
        for p in [p for p in self.processes if p["name"] == name]:
            try:
                os.kill(p["pid"], sig)
                os.waitpid(p["pid"], 0)
            except (ProcessLookupError, ChildProcessError):
                pass
            pids.append(p["pid"])
            self.processes.remove(p)
        self.save()
        return pids

    def restart(self, entry: dict) -> dict:
        """Start again a process that `kill` stopped, from its entry (as a supervisor would)."""
        return self.start(entry["name"], entry["argv"], entry.get("env"))

    def stop(self, name: str) -> None:
        for p in [p for p in self.processes if p["name"] == name]:
            _kill([p["pid"]])
            self.processes.remove(p)
        self.save()

    def settings(self):
        """The settings the stack's processes run with, for a client (a test, the benchmark) of this stack."""
        from .settings import Settings

        return Settings(**_settings_kwargs(self.env))

    def store(self):
        from .storage import Store

        return Store(self.settings())

    def worker_metrics_ports(self) -> dict[str, int]:
        return {p["name"]: int(p["env"]["HOI_METRICS_PORT"]) for p in self.processes
                if "HOI_METRICS_PORT" in p.get("env", {})}


def up(state_dir: str | os.PathLike = ".hoi-stack", workers: dict[str, int] | None = None, generalists: int = 0,
       redis_db: int = 0, env: dict | None = None, timeout: float = 90) -> Stack:
    """Start the stack; `workers` maps stage -> worker count (default one per stage), `generalists` adds workers
    that consume every stage queue. Everything started is recorded in state_dir/stack.json."""
    state_dir = Path(state_dir).resolve()
    if (state_dir / STATE_FILE).exists():
        raise RuntimeError(f"{state_dir / STATE_FILE}: a stack is already up here; run `hoi stack down` first")
    state_dir.mkdir(parents=True, exist_ok=True)
    stack = Stack(state_dir, uuid.uuid4().hex[:8], {}, "")
    try:
        _start_services(stack, workers if workers is not None else {s: 1 for s in STAGES}, generalists, redis_db,
                        env or {}, timeout)
    except BaseException:
        down(state_dir)
        raise
    return stack


def _start_services(stack: Stack, workers: dict, generalists: int, redis_db: int, env: dict, timeout: float):
    given = env.get("HOI_REDIS_URL") or os.environ.get("HOI_REDIS_URL") or os.environ.get("REDIS_URL")
    if given:  # a Redis of the caller's: used as it is, never started or stopped here
        if not _redis_answers(given):
            raise RuntimeError(f"HOI_REDIS_URL={given}: no Redis answers there")
        redis_url = given
    else:
        redis_url = f"redis://127.0.0.1:6379/{redis_db}"
    if not given and not _redis_answers(redis_url):
        if not shutil.which("redis-server"):
            raise RuntimeError("no Redis on 127.0.0.1:6379 and no redis-server to start one")
        port = free_port()
        # with its append-only file, as in docker-compose: a restart keeps the jobs and their queued chunks
        stack.start("redis", ["redis-server", "--bind", "127.0.0.1", "--port", str(port), "--save", "",
                              "--appendonly", "yes", "--dir", str(stack.state_dir)])
        redis_url = f"redis://127.0.0.1:{port}/{redis_db}"
        _wait("redis", lambda: _redis_answers(redis_url), timeout, [stack.state_dir / "redis.log"])

    s3_port = free_port()
    creds = {"AWS_ACCESS_KEY_ID": os.environ.get("AWS_ACCESS_KEY_ID", "hoi-dev"),
             "AWS_SECRET_ACCESS_KEY": os.environ.get("AWS_SECRET_ACCESS_KEY", "hoi-dev-secret")}
    stack.env = {**creds, "AWS_DEFAULT_REGION": "us-east-1", "HOI_REDIS_URL": redis_url,
                 "HOI_S3_ENDPOINT_URL": f"http://127.0.0.1:{s3_port}", "HOI_S3_BUCKET": "hoi",
                 "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                 "HOI_AUTH": "off",  # local work: no API keys (the gateway warns); env={"HOI_AUTH": "on"} for keys
                 **env}
    if "HOI_S3_ENDPOINT_URL" in env:  # an S3 of the caller's
        pass
    elif shutil.which("minio"):
        stack.start("s3", ["minio", "server", str(stack.state_dir / "minio-data"), "--address",
                           f"127.0.0.1:{s3_port}"], {"MINIO_ROOT_USER": creds["AWS_ACCESS_KEY_ID"],
                                                      "MINIO_ROOT_PASSWORD": creds["AWS_SECRET_ACCESS_KEY"]})
    else:
        try:
            import moto.server  # noqa: F401
        except ImportError:
            raise RuntimeError("no minio binary and no moto to serve S3: pip install -e '.[service]'") from None
        stack.start("s3", [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(s3_port)])

    def s3_up():
        stack.store().ensure_bucket()
        return True

    _wait("S3", s3_up, timeout, [stack.state_dir / "s3.log"])

    gw_port = int(env.get("HOI_GATEWAY_PORT", 0)) or free_port()
    stack.gateway_url = f"http://127.0.0.1:{gw_port}"
    stack.start("gateway", [sys.executable, "-m", "uvicorn", "services.gateway.app:app", "--host", "127.0.0.1",
                            "--port", str(gw_port), "--log-level", "warning"])
    for stage, count in workers.items():
        for i in range(count):
            stack.start_worker(f"{stage}{i + 1}", f"services.{stage}.tasks", [stage])
    for i in range(generalists):
        stack.start_worker(f"worker{i + 1}", "services.all_tasks", list(STAGES))
    def ready() -> bool:
        with urllib.request.urlopen(stack.gateway_url + "/readyz", timeout=2) as r:
            return r.status == 200

    _wait("gateway", ready, timeout, [stack.state_dir / "gateway.log"])
    stack.wait_for_workers(timeout)


def _settings_kwargs(env: dict) -> dict:
    return {"redis_url": env["HOI_REDIS_URL"], "s3_endpoint_url": env["HOI_S3_ENDPOINT_URL"],
            "s3_bucket": env["HOI_S3_BUCKET"], "s3_access_key": env["AWS_ACCESS_KEY_ID"],
            "s3_secret_key": env["AWS_SECRET_ACCESS_KEY"]}


def _started(pid: int) -> int | None:
    """When a process started (clock ticks since boot, from /proc), None where that can't be read (no /proc, or no
    such process): with its pid it names the process, which a pid alone stops doing once the pid is reused."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


def _kill(pids: list[int], grace: float = 10) -> None:
    """SIGTERM to each process group, then SIGKILL to those still there after `grace` seconds. All at once: a worker
    takes about 2 s to shut down, and one after another a stack of five took 11.5 s to stop (4.7 s together)."""
    left = []
    for pid in pids:
        try:
            os.killpg(pid, signal.SIGTERM)
            left.append(pid)
        except ProcessLookupError:
            pass
    deadline = time.time() + grace
    while left and time.time() < deadline:
        for pid in list(left):
            try:  # reap it if it is our child
                os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                pass
            try:
                os.killpg(pid, 0)
            except ProcessLookupError:
                left.remove(pid)
        time.sleep(0.1)
    for pid in left:
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def down(state_dir: str | os.PathLike = ".hoi-stack") -> list[str]:
    """Stop what `up` started here (workers first, S3 and Redis last); returns their names."""
    path = Path(state_dir).resolve() / STATE_FILE
    if not path.exists():
        return []
    stack = Stack.load(path.parent)
    # a pid is ours only while its process is the one `up` started: after a reboot it may name another's. One that
    # is gone is still signalled: its group (a worker's pool) may outlive it
    def is_ours(p: dict) -> bool:
        now = _started(p["pid"])
        return now is None or p.get("started") in (None, now)

    ours = [p for p in stack.processes if is_ours(p)]
    last = [p for p in reversed(ours) if p["name"] in ("s3", "redis")]
    first = [p for p in reversed(ours) if p not in last]
    for group in (first, last):  # the workers and the gateway together, then the stores they use
        _kill([p["pid"] for p in group])
    path.unlink()
    from .worker import remove_dead_dirs

    remove_dead_dirs()  # the caches and scratch folders the stopped processes left
    return [p["name"] for p in first + last]
