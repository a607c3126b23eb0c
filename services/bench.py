"""`hoi bench service`: throughput, latency and S3 traffic through a local stack, against `hoi run`.

For each worker count W a fresh stack starts with W workers that each consume every stage queue (one pool process,
one compute thread each), so the figure measures horizontal scaling, not stage pipelining. J synthetic jobs are
submitted at once over HTTP; throughput is all their frames over the time from the first submission to the last
job's success. The overhead row is one job alone on W = 1 against `hoi run` (one thread) on the same input, run
just before and just after it. Jobs run without 3D reconstruction (`hoi bench recon` measures that), so both sides
do the same work.
"""
from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import httpx

from . import stack as stack_mod

BENCH_REDIS_DB = 14


def _archive(seq: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as t:
        t.add(seq, arcname=seq.name, filter=lambda m: None if "/gt" in m.name else m)  # gt is the benchmark's
    return buf.getvalue()


def _s3_bytes(urls: list[str]) -> float:
    total = 0.0
    for url in urls:
        text = httpx.get(url, timeout=10).text
        total += sum(float(v) for v in re.findall(r'^hoi_s3_bytes_total\{direction="\w+"\} (\S+)$', text, re.M))
    return total


def _cpu_seconds(st) -> dict[str, float]:
    """CPU seconds (user + system) so far of each process group the stack started (a Celery worker's group holds
    its pool process too), and of the machine's redis-server."""
    tick = os.sysconf("SC_CLK_TCK")
    groups = {p["pid"]: p["name"] for p in st.processes}
    out: dict[str, float] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue  # gone meanwhile
        comm, fields = text[text.index("(") + 1:text.rindex(")")], text[text.rindex(")") + 2:].split()
        name = groups.get(int(fields[2])) or ("redis" if comm == "redis-server" else None)
        if name:
            out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _run_jobs(st, archives: list[bytes], chunk_size: int, poll: float = 0.5) -> dict:
    """Submit, then poll every `poll` s over one kept-alive connection: the client shares the machine with the
    stack, and a connection (and an httpx client) per poll costs the gateway and the client CPU the workers need."""
    gw = st.gateway_url
    http = httpx.Client(timeout=300)
    started = time.perf_counter()
    submitted, ids = {}, []
    for a in archives:
        t0 = time.perf_counter()
        r = http.post(gw + "/v1/jobs", files={"archive": ("seq.tar", a)},
                      data={"chunk_size": str(chunk_size), "reconstruction": "false"})
        r.raise_for_status()
        ids.append(r.json()["id"])
        submitted[ids[-1]] = t0
    done = {}
    while len(done) < len(ids):
        for i in ids:
            if i not in done:
                job = http.get(f"{gw}/v1/jobs/{i}").json()
                if job["state"] in ("failed", "cancelled"):
                    raise RuntimeError(f"benchmark job {i} {job['state']}: {job.get('error')}")
                if job["state"] == "succeeded":
                    done[i] = time.perf_counter()
        time.sleep(poll)
    busy: dict[str, float] = {}  # seconds each worker spent inside chunk tasks, from the chunks' own records
    for i in ids:
        for p in http.get(f"{gw}/v1/jobs/{i}").json()["progress"].values():
            for c in p["per_chunk"]:
                w = c["worker"].split("@")[0]
                busy[w] = busy.get(w, 0.0) + c["finished"] - c["started"]
    http.close()
    lat = [done[i] - submitted[i] for i in ids]
    wall = max(done.values()) - started
    return {"wall_s": wall, "latency_s": lat, "busy": {w: round(b / wall, 3) for w, b in sorted(busy.items())}}


def bench_service(jobs: int = 4, workers: list[int] = (1, 2), frames: int = 300, size=(240, 320),
                  chunk_size: int = 32) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="hoi-bench-service-"))
    try:
        return _bench_service(tmp, jobs, workers, frames, size, chunk_size)
    finally:  # its sequences and stacks' folders (the stacks are down by then, SIGTERM included: hoi.cli.main)
        shutil.rmtree(tmp, ignore_errors=True)


def _bench_service(tmp: Path, jobs: int, workers, frames: int, size, chunk_size: int) -> dict:
    import redis
    from hoi.synth.scene import synth_sequence

    seqs = [synth_sequence(tmp / f"seq{j}", frames=frames, seed=j, size=size) for j in range(jobs)]
    archives = [_archive(s) for s in seqs]

    def local_run() -> float:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "hoi.cli", "run", str(seqs[0]), "--out", str(tmp / "local"),
                        "--threads", "--quiet"], check=True, capture_output=True)
        return time.perf_counter() - t0

    local = [local_run()] if 1 in workers else []  # `hoi run` is the W = 1 stack's reference only

    rows, overhead, one = [], None, {"wall_s": None}
    for w in workers:
        try:
            redis.Redis(db=BENCH_REDIS_DB).flushdb()
        except redis.ConnectionError:
            pass
        st = stack_mod.up(tmp / f"stack-w{w}", workers={}, generalists=w, redis_db=BENCH_REDIS_DB)
        try:
            if w == 1:  # `hoi run` just before and just after the one job: the machine's speed drifts
                one = _run_jobs(st, archives[:1], chunk_size)
                local.append(local_run())
                overhead = one["wall_s"] / (sum(local) / len(local)) - 1
            cpu0 = _cpu_seconds(st)
            r = _run_jobs(st, archives, chunk_size)
            cpu = {k: round(v - cpu0.get(k, 0.0), 1) for k, v in _cpu_seconds(st).items()}
            urls = [f"{st.gateway_url}/metrics"] + [f"http://127.0.0.1:{p}/metrics"
                                                    for p in st.worker_metrics_ports().values()]
            moved = _s3_bytes(urls)
        finally:
            stack_mod.down(st.state_dir)
        n_frames = frames * (len(archives) + (1 if w == 1 else 0))  # W=1 also ran the overhead job
        rows.append({"workers": w, "jobs": jobs, "frames_per_job": frames, "fps": frames * jobs / r["wall_s"],
                     "wall_s": r["wall_s"], "latency_mean_s": sum(r["latency_s"]) / jobs,
                     "latency_max_s": max(r["latency_s"]), "s3_bytes_per_frame": moved / n_frames,
                     "cpu_s": cpu, "worker_busy": r["busy"]})
    result = {"size": list(size), "chunk_size": chunk_size, "hoi_run_s": local, "overhead": overhead,
              "one_job_s": one["wall_s"],
              "rows": rows}
    base = next((r for r in rows if r["workers"] == 1), None)
    if base is not None and len(rows) > 1:
        result["speedup"] = rows[-1]["fps"] / base["fps"]
    return result
