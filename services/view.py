"""`hoi view OUT`: the web page's result and 3D views for a `hoi run` output directory, with no services.

A small read-only server with the gateway's own routes and shapes for one job, `local`: GET /v1/jobs,
/v1/jobs/local, /v1/jobs/local/events (one event: the run already ended), /v1/jobs/local/artifacts (every file
under OUT, each with its size, SHA-256 and a URL under /files/), and /v1/jobs/local/input/frames/{t} (from the input
directory the manifest names, when it is still there, or from --input). The page is the gateway's
(services/gateway/static), so it behaves here as it does on the service; submitting is refused with a message saying
where to submit.
"""
from __future__ import annotations

import hashlib
import json
import sys
import threading
from pathlib import Path
from urllib.parse import quote

from hoi.contract import InputError, run_manifest


JOB_ID = "local"


def _job(out: Path) -> dict:
    """The output's manifest, as GET /v1/jobs/{id} would describe the job."""
    from .jobs import STAGES  # the page draws a row for each of the service's stages (imported here: the command
    # line imports this module, and jobs imports Redis)
    path = out / "manifest.json"
    if out.is_file():
        raise InputError(f"{out}: a file; `hoi view` takes the output directory of `hoi run`")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found; `hoi view` takes the output directory of `hoi run`")
    m = run_manifest(out)
    if m is None:
        raise InputError(f"{path}: not the manifest of a run (a JSON object with a run's status); `hoi view` takes "
                         "the output directory of `hoi run`")
    frames = m.get("frames") or 0
    done = m.get("status") == "succeeded"
    error = m.get("error")
    return {"id": JOB_ID, "state": m.get("status", "failed"), "stage": STAGES[-1], "name": m.get("sequence", out.name),
            "frames": frames, "chunk_size": frames or None, "n_chunks": 1, "config": m.get("config"),
            "created": path.stat().st_mtime, "updated": path.stat().st_mtime,
            "progress": {s: {"chunks_done": int(done), "chunks": 1,  # flow: the frame pairs k -> k+1
                             "frames_done": (frames - (s == "flow")) if done and frames else 0,
                             # a failed run's manifest does not say in which stage: none is marked, the error says why
                             "per_chunk": [{"state": "done" if done else "pending"}]} for s in STAGES},
            "error": {"stage": "run", "chunk": 0, "message": str(error)} if error else None}


def _utf8(name: str) -> bool:
    """A file name a URL can carry: one that is not UTF-8 (a byte a shell passed through) has no percent-encoding."""
    try:
        name.encode("utf-8")
        return True
    except UnicodeEncodeError:
        return False


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def make_app(out: str | Path, local: bool = False, input_dir: str | Path | None = None):
    """The FastAPI app serving OUT; `local`: it answers only requests for this machine's names (a page elsewhere
    that rebinds its own name to 127.0.0.1 could otherwise read OUT and the input through the browser).
    input_dir: the input OUT was made from, in place of the one its manifest names (a fetched job's names none)."""
    from fastapi import FastAPI, HTTPException
    from fastapi.responses import FileResponse, Response, StreamingResponse

    from hoi.contract import encode_png, load_sequence

    from .gateway.web import LOOPBACK_NAMES, answer_only_for, browser_image, secure, static_file

    out = Path(out).resolve()
    _job(out)  # fail now, not on the first request
    # the input, loaded once while it stays as it was: loading a video.mp4 decodes all of it to count its frames,
    # and its reader is kept for the next frame (one request at a time: the reader decodes in sequence)
    loaded: dict = {}
    one_at_a_time = threading.Lock()

    def input_sequence(source):
        root = Path(source)
        stamp = [(p.stat().st_mtime_ns, p.stat().st_size) for p in (root / "frames", root / "video.mp4")
                 if p.exists()]
        if loaded.get("key") != (source, stamp):
            loaded.update(key=(source, stamp), seq=load_sequence(source, check_masks=False, masks=False))
        return loaded["seq"]

    def not_the_input(source: str, given, made: dict) -> str | None:
        """Why `given` is not the input OUT was made from (`made`, its manifest: frames' count and size), or None."""
        shape = [given.n_frames, given.height, given.width]
        if made.get("frames") and made.get("size") and shape != [made["frames"], *made["size"]]:
            return (f"{source}: {given.n_frames} frames of {given.width} x {given.height}, but {out} was made from "
                    f"an input of {made['frames']} frames of {made['size'][1]} x {made['size'][0]}")
        return None

    if input_dir is not None:  # checked against what the output was made from, now, not on the first frame
        input_dir = str(Path(input_dir).resolve())
        wrong = not_the_input(input_dir, input_sequence(input_dir), json.loads((out / "manifest.json").read_text()))
        if wrong:
            raise InputError(wrong)
    app = FastAPI(title=f"hoi view {out}", description="A `hoi run` output directory, read-only, through the job "
                  "service's routes (one job, 'local').", docs_url=None, redoc_url=None)
    if local:  # before secure, which then wraps its refusals in the same headers
        answer_only_for(app, LOOPBACK_NAMES, "to serve another machine, start hoi view with --host 0.0.0.0")
    secure(app)  # its files are its own (/files/...): no storage origin

    def job_or_404(job_id: str) -> dict:
        if job_id != JOB_ID:
            raise HTTPException(404, f"job {job_id!r} not found (`hoi view` serves one output, job {JOB_ID!r})")
        try:
            return _job(out)
        except (FileNotFoundError, InputError) as e:  # moved away, or being replaced by a new run, while served
            raise HTTPException(404, str(e)) from None

    @app.get("/", include_in_schema=False)
    def index():
        return static_file("index.html")

    @app.get("/static/{path:path}", include_in_schema=False)
    def static(path: str):
        return static_file(path)

    @app.get("/v1/jobs")
    def list_jobs(offset: int = 0, limit: int = 20):
        jobs = [_job(out)][offset:offset + limit]
        return {"jobs": jobs, "total": 1, "offset": offset, "limit": limit, "next": None}

    @app.post("/v1/jobs")
    def submit():
        raise HTTPException(405, f"`hoi view` only shows {out}; submit jobs to the gateway (`hoi stack up`)")

    @app.get("/v1/jobs/{job_id}")
    def get_job(job_id: str):
        return job_or_404(job_id)

    @app.get("/v1/jobs/{job_id}/events", response_class=StreamingResponse)
    def events(job_id: str):
        data = json.dumps(job_or_404(job_id))  # the run has ended: one event, then the stream ends
        return StreamingResponse(iter([f"data: {data}\n\n"]), media_type="text/event-stream")

    @app.get("/v1/jobs/{job_id}/artifacts")
    def artifacts(job_id: str):
        job = job_or_404(job_id)
        # the output's own files: a link out of it is neither listed nor hashed (nor served, below)
        files = sorted(p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".")
                       and out in p.resolve().parents and _utf8(p.relative_to(out).as_posix()))  # (hoi run
        # writes no other names)
        return {"id": JOB_ID, "state": job["state"], "artifacts": [
            {"name": p.relative_to(out).as_posix(), "key": p.relative_to(out).as_posix(), "size": p.stat().st_size,
             "sha256": _sha256(p), "url": f"/files/{quote(p.relative_to(out).as_posix())}", "expires_at": ""}
            for p in files]}

    @app.get("/files/{path:path}", include_in_schema=False)
    def files(path: str):
        target = (out / path).resolve()
        if out not in target.parents or not target.is_file():
            raise HTTPException(404, f"{path}: not in {out}")
        # whatever the output holds (an .html or .svg someone put there) is data here, never a page that runs on
        # this origin, beside the page's API key
        return FileResponse(target, headers={"Content-Security-Policy": "sandbox; default-src 'none'"})

    @app.get("/v1/jobs/{job_id}/input/frames/{t}")
    def input_frame(job_id: str, t: int):
        job_or_404(job_id)
        made = json.loads((out / "manifest.json").read_text())
        source = input_dir or made.get("input")
        if source is None:
            raise HTTPException(404, f"{out / 'manifest.json'} names no input (a fetched job's does not): start "
                                     "`hoi view` with --input DIR to see the input frames")
        with one_at_a_time:
            try:
                seq = input_sequence(source)
            except Exception as e:
                raise HTTPException(404, f"the input {source!r} this output was made from can't be read: {e}") from None
            wrong = not_the_input(source, seq, made)  # the manifest's input, changed since the run
            if wrong:
                raise HTTPException(409, f"{wrong}: it changed since; start `hoi view` with --input DIR")
            if not 0 <= t < seq.n_frames:
                raise HTTPException(404, f"the input has frames 0..{seq.n_frames - 1}, not {t}")
            if seq.frame_files is not None:
                return browser_image(seq.frame_files[t].name, seq.frame_files[t].read_bytes())
            return Response(encode_png(seq.frame(t)), media_type="image/png")

    return app


def cmd_view(args) -> int:
    import uvicorn

    from .gateway.web import LOOPBACK_NAMES

    app = make_app(args.out, local=args.host in LOOPBACK_NAMES, input_dir=args.input)
    sock = _listening(args.host, args.port)  # bound before the URL is printed: a script waiting for it gets one
    port = sock.getsockname()[1]
    print(f"hoi view: {Path(args.out).resolve()} at http://{args.host}:{port}/#/jobs/{JOB_ID}  (Ctrl-C stops)",
          flush=True)
    if args.input is None and "input" not in json.loads((Path(args.out) / "manifest.json").read_text()):
        print(f"hoi view: {args.out}'s manifest names no input (a fetched job's does not), so the page shows no input "
              "frames; give them with --input DIR", file=sys.stderr, flush=True)
    uvicorn.Server(uvicorn.Config(app, log_level="warning")).run(sockets=[sock])
    return 0


def _listening(host: str, port: int):
    """A socket bound to host:port (0: a free port): a host that does not resolve or a port in use is an error
    here, not after the URL was printed."""
    import socket

    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                                          flags=socket.AI_PASSIVE)[0]
        sock = socket.socket(family, kind, proto)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError as e:
        raise InputError(f"--host {host} --port {port}: cannot listen there ({e.strerror or e})") from None
    return sock


def add_commands(sub, bench) -> None:
    from hoi.cli import whole_number

    v = sub.add_parser("view", help="show a `hoi run` output in the browser: the result and 3D views, no services",
                       description="Serve OUT (a `hoi run` output directory) with the job service's web page: the "
                       "input beside the completed target, the mask overlays, the manifest's figures, downloads, "
                       "and the 3D splat viewer when OUT has object.splat (`hoi run --reconstruct`). Prints the URL "
                       "to open; runs until stopped.")
    v.add_argument("out", help="output directory of `hoi run` (or of `hoi jobs fetch`)")
    v.add_argument("--input", metavar="DIR", help="the input OUT was made from, to show beside it (default: the one "
                   "OUT's manifest names; a fetched job's names none)")
    v.add_argument("--port", type=whole_number("a port", 0, 65535), default=0,
                   help="port to listen on (default 0: a free one)")
    v.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    v.set_defaults(func=cmd_view)
