"""The job service's client: `Client(url, key)` for Python programs, and `hoi submit` / `hoi jobs` on top of it.

    from services.client import Client
    c = Client("http://127.0.0.1:8000")          # or Client() with HOI_URL / HOI_API_KEY set
    job = c.submit("seq/")                        # a data-contract directory, an archive, or a video with masks=
    c.wait(job["id"])                             # follows the job's event stream (or polls), returns its status
    c.fetch(job["id"], "out/")                    # every artifact, SHA-256 checked, tars unpacked: `hoi run`'s layout

The gateway's own error text is what a failure says (`ServiceError`); a 503 is retried after its Retry-After.
Module-level imports are the standard library's only: the `hoi` command imports this module to build its parser.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
from pathlib import Path, PurePosixPath

from hoi.errors import InputError

TERMINAL = ("succeeded", "failed", "cancelled")
ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tbz2", ".tar.xz", ".txz")
DEFAULT_STATE_DIR = ".hoi-stack"  # where `hoi stack up` records the stack it started (services/stack.py)


class ServiceError(RuntimeError):
    """A request the gateway refused (its message as it sent it), a failed job, or a gateway that can't be reached."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


def default_url(state_dir: str | os.PathLike = DEFAULT_STATE_DIR) -> str | None:
    """$HOI_URL, else the gateway of the stack `hoi stack up` started in this directory, else None."""
    if os.environ.get("HOI_URL"):
        return os.environ["HOI_URL"]
    try:
        return json.loads((Path(state_dir) / "stack.json").read_text())["gateway_url"] or None
    except (OSError, ValueError, KeyError):
        return None


class Client:
    """One gateway. `key` is sent as `Authorization: Bearer KEY` (default $HOI_API_KEY; none when unset)."""

    def __init__(self, url: str | None = None, key: str | None = None, timeout: float = 60.0, retries: int = 6,
                 max_backoff: float = 30.0):
        import httpx

        url = url or default_url()
        if not url:
            raise ServiceError("no gateway URL: pass --url, set HOI_URL, or start a local stack here with "
                               "`hoi stack up`")
        self.url = url.rstrip("/")
        key = (key if key is not None else os.environ.get("HOI_API_KEY") or "").strip() or None  # a file's newline
        if key is not None and not re.fullmatch(r"[!-~]+", key):  # not echoed: it is a secret
            raise ServiceError("the API key (--key or HOI_API_KEY) has spaces, line breaks or characters outside "
                               "ASCII inside it; a key is the one line `hoi keys create` printed")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)
        # presigned URLs carry their own signature: the gateway's key must not go to the object store with them
        self.downloads = httpx.Client(timeout=timeout)
        self.retries, self.max_backoff = retries, max_backoff

    def close(self) -> None:
        self.http.close()
        self.downloads.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- HTTP -------------------------------------------------------------------------------------------------
    def request(self, method: str, path: str, ok=(200, 202), **kw):
        """One call to the gateway. A 503 is retried after its Retry-After (else 1, 2, 4 ... s, at most
        `max_backoff`), `retries` times; any other answer outside `ok` is a ServiceError with the gateway's text."""
        import httpx

        for attempt in range(self.retries + 1):
            try:
                r = self.http.request(method, path, **kw)
            except httpx.TransportError as e:
                raise self._unreachable(e) from None
            if r.status_code != 503 or attempt == self.retries:
                break
            time.sleep(self._backoff(r, attempt))
        if r.status_code not in ok:
            raise ServiceError(f"{method} {path}: {r.status_code} {r.reason_phrase}: {_detail(r)}", r.status_code)
        return r

    def _backoff(self, r, attempt: int) -> float:
        after = r.headers.get("retry-after", "")
        try:
            wait = float(after)
        except ValueError:  # absent, or an HTTP date: fall back to exponential backoff
            wait = 2.0 ** attempt
        return max(0.0, min(wait, self.max_backoff))

    def _unreachable(self, e) -> ServiceError:
        import httpx

        if isinstance(e, httpx.TimeoutException) and not isinstance(e, httpx.ConnectTimeout):
            err = ServiceError(f"the gateway at {self.url} did not answer in time ({type(e).__name__}); it may be "
                               "waiting on its object store or Redis: try again later")
        else:
            err = ServiceError(f"cannot reach the gateway at {self.url}: {type(e).__name__}: {e or 'no answer'} "
                               "(is the URL right, and is the service up? `hoi stack up` starts one locally)")
        err.unreachable = True
        return err

    # -- jobs -------------------------------------------------------------------------------------------------
    def submit(self, path: str | os.PathLike, masks: str | os.PathLike | None = None, prompt: str | None = None,
               config: dict | None = None, chunk_size: int | None = None, reconstruction: dict | bool | None = None,
               progress: bool = False) -> dict:
        """Upload a sequence and return the gateway's answer ({"id", "state", "frames", "n_chunks", ...}).

        `path` is a data-contract directory (packed as a tar here, gt/ left out: only `hoi eval` reads it), a zip or
        tar of one, or a video file, which needs `masks` (a directory or archive holding target/ and occluder/) and a
        prompt (default: the meta.json beside the video)."""
        import tempfile

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such file or directory")
        fields: dict[str, str] = {}
        if config:
            fields["config"] = json.dumps(config)
        if chunk_size is not None:
            fields["chunk_size"] = str(chunk_size)
        if reconstruction is not None:
            fields["reconstruction"] = json.dumps(reconstruction)
        with tempfile.TemporaryDirectory(prefix="hoi-submit-") as tmp:
            if path.is_dir():
                if masks is not None:
                    raise ValueError(f"{path}: --masks goes with a video file, not a sequence directory")
                name = path.resolve().name
                uploads = {"archive": (name + ".tar", _pack(path, Path(tmp) / "seq.tar", name, skip=("gt",)))}
            elif _is_archive(path):
                if masks is not None:
                    raise ValueError(f"{path}: --masks goes with a video file, not an archive")
                uploads = {"archive": (path.name, path)}
            else:  # a video
                if masks is None:
                    raise ValueError(f"{path}: a video needs --masks (a directory or archive of target/ and "
                                     "occluder/), or pass the sequence directory instead")
                masks = Path(masks)
                if masks.is_dir():
                    masks = _pack(masks, Path(tmp) / "masks.tar", None)
                elif not masks.exists():
                    raise FileNotFoundError(f"{masks}: no such file or directory")
                fields["prompt"] = prompt if prompt is not None else _prompt_beside(path)
                uploads = {"video": (path.name, path), "masks": (masks.name, masks)}
            try:
                return self._upload(uploads, fields, progress)
            except ServiceError as e:
                if path.is_dir():  # the gateway names the tar made here: name the user's directory instead
                    packed = f"{uploads['archive'][0]}:{path.resolve().name}"
                    e.args = (str(e).replace(packed + "/", f"{path}/").replace(packed, str(path)),)
                raise

    def _upload(self, uploads: dict, fields: dict, progress: bool) -> dict:
        import httpx
        from hoi.progress import bar as progress_bar

        total = sum(p.stat().st_size for _, p in uploads.values())
        with progress_bar(total=total, unit="B", unit_scale=True, unit_divisor=1024, desc="upload", disable=not progress,
                  file=sys.stderr, leave=False) as bar:
            files = {}
            try:
                for field, (name, p) in uploads.items():
                    files[field] = (name, _Counted(p.open("rb"), bar), "application/octet-stream")
                # the gateway answers once it has validated and stored the input: allow it time for a long video
                r = self.request("POST", "/v1/jobs", files=files, data=fields,
                                 timeout=httpx.Timeout(self.http.timeout.connect, read=600.0))
            except KeyboardInterrupt:
                # once every byte went, the gateway may be making the job while no answer has come yet
                sent = all(f.tell() >= p.stat().st_size for (_, f, _), (_, p) in zip(files.values(), uploads.values()))
                raise UploadInterrupted(sent) from None
            finally:
                for _, f, _ in files.values():
                    f.close()
        return r.json()

    def status(self, job_id: str) -> dict:
        return self.request("GET", f"/v1/jobs/{job_id}").json()

    def list(self, offset: int = 0, limit: int = 20) -> dict:
        return self.request("GET", "/v1/jobs", params={"offset": offset, "limit": limit}).json()

    def resolve(self, job_id: str) -> str:
        """A job's full id from the start of it (the web page shows ten characters): the caller's one job whose id
        starts so; a full id as given (the gateway says 404 for one it does not know). Anything else is refused
        here: it goes into the URL's path, where '../..' would reach another route."""
        job_id = job_id.strip().lower()
        if re.fullmatch(r"[0-9a-f]{32}", job_id):
            return job_id
        if not re.fullmatch(r"[0-9a-f]{4,31}", job_id):
            raise ServiceError(f"{job_id!r} is not a job id: 32 hexadecimal characters, or the first 4 or more of "
                               "them (`hoi jobs list` shows them)")
        found, offset = [], 0
        while True:
            page = self.list(offset, 100)
            found += [j["id"] for j in page["jobs"] if j["id"].startswith(job_id)]
            if not page.get("next") or len(found) > 1:
                break
            offset += 100
        if len(found) != 1:
            raise ServiceError(f"no job of yours has an id that starts {job_id!r}" if not found else
                               f"several jobs have ids that start {job_id!r}; give more of the id")
        return found[0]

    def cancel(self, job_id: str) -> dict:
        return self.request("DELETE", f"/v1/jobs/{job_id}").json()

    def artifacts(self, job_id: str) -> list[dict]:
        return self.request("GET", f"/v1/jobs/{job_id}/artifacts").json()["artifacts"]

    def events(self, job_id: str):
        """The job's statuses as the gateway sends them on `GET /v1/jobs/{id}/events` (server-sent events, one
        JobStatus JSON per event), until the job ends. Where the gateway has no such route (404/405 with the job
        itself known), and whenever the stream drops, statuses come from polling `GET /v1/jobs/{id}` instead."""
        import httpx

        streaming, last = True, None
        while True:
            if streaming:
                try:
                    for job in self._stream(job_id):
                        last = job
                        yield job
                        if job["state"] in TERMINAL:
                            return
                except _NoStream:
                    streaming = False
                except (httpx.TransportError, httpx.StreamError):
                    pass  # dropped or silent: check below, then reconnect
            job = self._status_while_following(job_id)  # also how a stream that ended early is checked
            if job != last:
                last = job
                yield job
            if job["state"] in TERMINAL:
                return
            time.sleep(0.5)  # the poll's period, or a pause before reconnecting to a stream that dropped

    def _status_while_following(self, job_id: str, patience: float = 120.0) -> dict:
        """The job's status, asked again for up to `patience` s while the gateway cannot be reached: it answered a
        moment ago (it took the job), so it is restarting or the network blinked, and the job goes on meanwhile."""
        gone, attempt = None, 0
        while True:
            try:
                return self.status(job_id)
            except ServiceError as e:
                if not getattr(e, "unreachable", False):
                    raise
                gone = gone or time.monotonic()
                if time.monotonic() - gone > patience:
                    raise
                time.sleep(min(2.0 ** attempt, self.max_backoff))
                attempt += 1

    def _stream(self, job_id: str):
        import httpx

        path = f"/v1/jobs/{job_id}/events"
        timeout = httpx.Timeout(self.http.timeout.connect, read=60.0)
        with self.http.stream("GET", path, headers={"Accept": "text/event-stream"}, timeout=timeout) as r:
            if r.status_code in (404, 405):
                r.read()
                self.status(job_id)  # an unknown job is the gateway's 404 from here; else the route is missing
                raise _NoStream()
            if r.status_code != 200 or not r.headers.get("content-type", "").startswith("text/event-stream"):
                r.read()
                raise _NoStream()
            data: list[str] = []
            for line in r.iter_lines():
                if line.startswith("data:"):
                    data.append(line[5:].removeprefix(" "))
                elif not line and data:  # a blank line ends an event
                    yield json.loads("\n".join(data))
                    data = []
                # other fields (event:, id:, retry:) and comments (":" keep-alives) carry nothing we use

    def wait(self, job_id: str, progress: bool = False, raise_on_failure: bool = True) -> dict:
        """Follow the job until it ends (one progress bar per stage when `progress`); return its last status.
        A failed or cancelled job is a ServiceError naming the stage and chunk, unless raise_on_failure is False."""
        from hoi.progress import bar as progress_bar

        bars: dict = {}
        job = None
        try:
            for job in self.events(job_id):
                if progress:
                    _draw(bars, job, progress_bar)
        finally:
            for bar in bars.values():
                bar.close()
        if raise_on_failure and job["state"] != "succeeded":
            raise ServiceError(describe_failure(job))
        return job

    def fetch(self, job_id: str, out: str | os.PathLike, progress: bool = False) -> list[str]:
        """Download every artifact of the job into `out`, each checked against its listed size and SHA-256, and
        unpack the tars (completed.tar, masks.tar) in place of themselves, so `out` has `hoi run`'s layout.
        Everything is staged beside `out` and moved there only when all of it checked out; an `out` that holds
        an earlier output (a manifest.json, and nothing a run does not write) is replaced, any other non-empty
        directory is refused. Returns the artifact names."""
        from hoi.contract import check_output_dir, put_in_place, staging_dir
        from hoi.progress import bar as progress_bar

        out = Path(out)
        check_output_dir(out)
        listing = self.artifacts(job_id)
        if "manifest.json" not in {a["name"] for a in listing}:  # a job's output always has one
            raise ServiceError(f"job {job_id}'s output is not in the object store ({len(listing)} of its files "
                               f"are, and no manifest.json): it was removed, or a store that keeps nothing on disk "
                               f"(`hoi stack up`'s) was restarted; {out} is left as it was")
        stage = staging_dir(out)
        try:
            with progress_bar(total=sum(a["size"] for a in listing), unit="B", unit_scale=True, unit_divisor=1024,
                      desc="download", disable=not progress, file=sys.stderr, leave=False) as bar:
                for a in listing:
                    self._download(a, stage, bar)
            for a in listing:
                if a["name"].endswith(".tar"):
                    _unpack(stage / a["name"], stage)
                    (stage / a["name"]).unlink()
            put_in_place(stage, out)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
        return [a["name"] for a in listing]

    def _download(self, a: dict, stage: Path, bar) -> None:
        import hashlib

        import httpx

        name = PurePosixPath(a["name"])
        if name.is_absolute() or ".." in name.parts:
            raise ServiceError(f"artifact name {a['name']!r} points outside the output directory")
        dest = stage / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        digest, size = hashlib.sha256(), 0
        try:
            with self.downloads.stream("GET", a["url"]) as r, dest.open("wb") as f:
                if r.status_code != 200:
                    r.read()
                    raise ServiceError(f"{a['name']}: {r.status_code} from the object store: {r.text[:500]}",
                                       r.status_code)
                for chunk in r.iter_bytes():
                    f.write(chunk)
                    digest.update(chunk)
                    size += len(chunk)
                    bar.update(len(chunk))
        except httpx.TransportError as e:
            raise ServiceError(f"{a['name']}: cannot download from {a['url'].split('?')[0]}: {e}") from None
        if size != a["size"] or digest.hexdigest() != a["sha256"]:
            raise ServiceError(f"{a['name']}: downloaded {size} bytes with SHA-256 {digest.hexdigest()}, the listing "
                               f"says {a['size']} bytes with {a['sha256']}")


class UploadInterrupted(KeyboardInterrupt):
    """Ctrl-C during a submission; `sent`: the whole upload had gone, so the gateway may have made the job."""

    def __init__(self, sent: bool):
        super().__init__()
        self.sent = sent


class _NoStream(Exception):
    """The gateway has no event stream for this job: poll instead."""


class _Counted:
    """A file whose reads advance a progress bar; the bar restarts when the upload is rewound (a retry)."""

    def __init__(self, f, bar):
        self.f, self.bar = f, bar

    def read(self, n: int = -1) -> bytes:
        b = self.f.read(n)
        self.bar.update(len(b))
        return b

    def seek(self, offset: int, whence: int = 0) -> int:
        pos = self.f.seek(offset, whence)
        if pos == 0:
            self.bar.reset(self.bar.total)
        return pos

    def tell(self) -> int:
        return self.f.tell()

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()


def _detail(r) -> str:
    """The gateway's message: FastAPI's {"detail": "..."} as sent, its own validation errors (a list) as sentences,
    else the body's text."""
    try:
        body = r.json()
    except ValueError:
        return r.text.strip() or "(empty body)"
    if isinstance(body, dict) and "detail" in body:
        d = body["detail"]
        if isinstance(d, list) and d and all(isinstance(e, dict) and "msg" in e for e in d):
            return "; ".join(_validation_error(e) for e in d)
        return d if isinstance(d, str) else json.dumps(d)
    return json.dumps(body)


def _validation_error(e: dict) -> str:
    """{"loc": ["query", "limit"], "msg": "...", "input": "0"} -> "query parameter 'limit' = '0': ..." """
    where, *path = [str(p) for p in e.get("loc") or ["request"]]
    name = f" {'.'.join(path)!r}" if path else ""
    got = f" = {e['input']!r:.60}" if "input" in e and e.get("type") != "missing" else ""
    return f"{where}{' parameter' if where in ('query', 'path', 'header') else ''}{name}{got}: {e['msg']}"


def describe_failure(job: dict) -> str:
    if job["state"] == "cancelled":
        return f"job {job['id']} was cancelled"
    e = job.get("error") or {}
    where = f" in stage {e['stage']}, chunk {e['chunk']}" if e else ""
    return f"job {job['id']} {job['state']}{where}: {e.get('message', 'no error recorded')}"


def _is_archive(path: Path) -> bool:
    return path.name.lower().endswith(ARCHIVE_SUFFIXES)


def _pack(src: Path, dest: Path, arcname: str | None, skip=()) -> Path:
    """An uncompressed tar of a directory (its PNGs are compressed already), optionally without some top folders."""
    import tarfile

    def keep(m):
        rel = PurePosixPath(m.name).parts[1 if arcname else 0:]
        return None if rel and rel[0] in skip else m

    with tarfile.open(dest, "w") as t:
        if arcname:
            t.add(src, arcname=arcname, filter=keep)
        else:
            for p in sorted(src.iterdir()):
                t.add(p, arcname=p.name, filter=keep)
    return dest


def _prompt_beside(video: Path) -> str:
    meta = video.parent / "meta.json"
    try:
        prompt = json.loads(meta.read_text()).get("prompt")
    except (OSError, ValueError, AttributeError):
        prompt = None
    if not prompt:
        raise ValueError(f"{video}: a video needs --prompt (what the target is), or a meta.json with a prompt "
                         "beside it")
    return prompt


def _unpack(tar: Path, dest: Path) -> None:
    import tarfile

    with tarfile.open(tar) as t:
        for m in t.getmembers():
            name = PurePosixPath(m.name)
            if name.is_absolute() or ".." in name.parts or not (m.isfile() or m.isdir()):
                raise ServiceError(f"{tar.name}: member {m.name!r} is not a plain file inside the output")
        t.extractall(dest, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))


def _draw(bars: dict, job: dict, make) -> None:
    """One bar per stage that started, made by make(total=, desc=, unit=, ...): hoi.progress.bar."""
    frames = job.get("frames") or 0
    for i, (stage, p) in enumerate(job.get("progress", {}).items()):
        started = p["frames_done"] or p["chunks_done"] or any(c.get("state") not in ("pending", "queued")
                                                               for c in p.get("per_chunk", []))
        if stage not in bars and not started:
            continue  # a bar from when its stage starts: its time and rate are the stage's, not the job's
        # the flow stage counts frame pairs, as the web page does
        total = max(frames - 1, 0) if stage == "flow" else frames
        if stage not in bars:
            bars[stage] = make(total=total, desc=f"{stage:<14}", unit="pair" if stage == "flow" else "frame",
                               position=i, file=sys.stderr, leave=True, dynamic_ncols=True)
        bar = bars[stage]
        done = total if p["chunks"] and p["chunks_done"] == p["chunks"] else min(p["frames_done"], total)
        if done != bar.n:
            bar.update(done - bar.n)


# -- the `hoi` commands -----------------------------------------------------------------------------------------
def _connection_args(p) -> None:
    p.add_argument("--url", help="the gateway (default: $HOI_URL, else the stack `hoi stack up` started in this "
                   "directory)")
    p.add_argument("--key", help="API key, sent as `Authorization: Bearer KEY` (default: $HOI_API_KEY)")


def add_commands(sub, bench) -> None:
    s = sub.add_parser("submit", help="send a sequence to the job service; with --wait, follow it and fetch the output",
                       description="Upload INPUT to the gateway and print the job id. INPUT is a data-contract "
                       "directory (packed here; gt/ is left out), a zip or tar of one, or a video file with --masks. "
                       "With --wait: one progress bar per stage until the job ends, then every artifact downloaded "
                       "into --out, each checked against its SHA-256, the tars unpacked (the layout of `hoi run`'s "
                       "output). Ctrl-C while waiting asks whether to cancel the job.")
    s.add_argument("input", help="sequence directory, archive (.zip, .tar, .tar.gz), or video (with --masks)")
    s.add_argument("--masks", help="with a video: directory (or archive) holding target/ and occluder/")
    s.add_argument("--prompt", help="with a video: what the target is (default: meta.json beside the video)")
    _connection_args(s)
    s.add_argument("--config", help="JSON file of pipeline config fields (see `hoi run --help`)")
    s.add_argument("--chunk-size", type=int, help="core frames per chunk (default: the service's, 32)")
    s.add_argument("--no-reconstruction", action="store_true",
                   help="no 3D reconstruction (on by default when the input has camera.json)")
    s.add_argument("--recon-config", help="JSON file of reconstruction fields (iterations, sample_fps, crop, ...; see "
                   "`hoi run --recon-config`)")
    s.add_argument("--wait", action="store_true", help="follow the job until it ends, then fetch its output")
    s.add_argument("--out", help="with --wait: where the output goes (required with --wait): new, empty or an "
                   "earlier output holding only what a run writes, as `hoi run --out`")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_submit)

    j = sub.add_parser("jobs", help="list, show, cancel or fetch the job service's jobs")
    js = j.add_subparsers(dest="jobs", required=True)
    jl = js.add_parser("list", help="jobs, newest first")
    jl.add_argument("--limit", type=int, default=20, help="jobs to list, 1 to 200 (default 20)")
    jl.add_argument("--offset", type=int, default=0, help="newest jobs to skip (default 0)")
    jsh = js.add_parser("show", help="one job's status as JSON (state, per-stage and per-chunk progress, error)")
    jc = js.add_parser("cancel", help="cancel a job")
    jf = js.add_parser("fetch", help="download a finished job's artifacts (SHA-256 checked, tars unpacked)")
    for p in (jsh, jc, jf):
        p.add_argument("id", help="job id")
    jf.add_argument("--out", required=True, help="output directory: new, empty or an earlier output holding only "
                    "what a run writes, as `hoi run --out`")
    jf.add_argument("--quiet", action="store_true", help="no progress bar")
    for p in (jl, jsh, jc, jf):
        _connection_args(p)
        p.set_defaults(func=cmd_jobs)


def cmd_submit(args) -> int:
    if args.wait and not args.out:
        raise ValueError("--wait needs --out DIR (where the output goes)")
    if args.out and not args.wait:
        raise ValueError("--out goes with --wait (or fetch later with `hoi jobs fetch ID --out DIR`)")
    if args.out:
        from hoi.contract import check_output_dir

        check_output_dir(Path(args.out))
    from hoi.contract import fields_file, input_notes

    config = fields_file(args.config, "pipeline config", '{"window": 7}') or None
    if args.no_reconstruction and args.recon_config:
        raise ValueError("--recon-config and --no-reconstruction: one or the other")
    recon = False if args.no_reconstruction else (fields_file(args.recon_config, "reconstruction",
                                                               '{"iterations": 2000}') or None)
    progress = not args.quiet

    for note in input_notes(args.input):
        print(f"hoi submit: note: {note}", file=sys.stderr)
    with Client(args.url, args.key) as c:
        try:
            job = c.submit(args.input, masks=args.masks, prompt=args.prompt, config=config, chunk_size=args.chunk_size,
                           reconstruction=recon, progress=progress)
        except KeyboardInterrupt as e:
            print("interrupted after the upload was sent: the gateway may have made the job, and `hoi jobs list` "
                  "shows it if it did" if getattr(e, "sent", False) else
                  "interrupted during the upload: no job was submitted", file=sys.stderr)
            return 130
        print(f"job {job['id']}: {job['frames']} frames in {job['n_chunks']} chunks", flush=True)
        if not args.wait:
            return 0
        try:
            final = c.wait(job["id"], progress=progress)
        except KeyboardInterrupt:
            return _interrupted(c, job["id"])
        except ServiceError as e:
            if getattr(e, "unreachable", False):  # the job goes on without us
                e.add_note(f"job {job['id']} was submitted and goes on: `hoi jobs show {job['id']}` follows it, "
                           f"`hoi jobs fetch {job['id']} --out {args.out}` fetches it once it has finished")
            raise
        try:
            names = c.fetch(job["id"], args.out, progress=progress)
        except KeyboardInterrupt:
            print(f"\ninterrupted: job {job['id']} {final['state']}; nothing was written to {args.out}. "
                  f"`hoi jobs fetch {job['id']} --out {args.out}` fetches it", file=sys.stderr)
            return 130
        except (ServiceError, InputError, OSError) as e:
            e.add_note(f"job {job['id']} {final['state']}; nothing was written to {args.out}: `hoi jobs fetch "
                       f"{job['id']} --out DIR` fetches it")
            raise
        print(f"job {job['id']} {final['state']}: {len(names)} artifacts -> {args.out}")
    return 0


def _interrupted(c: Client, job_id: str) -> int:
    """Ctrl-C while following a job: ask whether to cancel it; without a terminal to ask on, leave it running."""
    if not sys.stdin.isatty():
        print(f"\ninterrupted: job {job_id} was not cancelled (stdin is not a terminal to ask on); it goes on. "
              f"`hoi jobs show {job_id}` follows it, `hoi jobs cancel {job_id}` cancels it", file=sys.stderr)
        return 130
    try:
        answer = input(f"\ncancel job {job_id}? [y/N] ").strip().lower()
    except (EOFError, KeyboardInterrupt):
        answer = ""
    if answer in ("y", "yes"):
        c.cancel(job_id)
        print(f"job {job_id} cancelled", file=sys.stderr)
    else:
        print(f"job {job_id} goes on; `hoi jobs fetch {job_id} --out DIR` when it has finished", file=sys.stderr)
    return 130


def cmd_jobs(args) -> int:
    with Client(args.url, args.key) as c:
        if getattr(args, "id", None) is not None:
            args.id = c.resolve(args.id)
        if args.jobs == "list":
            page = c.list(args.offset, args.limit)
            for j in page["jobs"]:
                created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(j["created"])) if j.get("created") else ""
                print(f"{j['id']}  {j['state']:<10} {j['stage']:<15} {j.get('frames') or 0:>6} frames  {created}  "
                      f"{j.get('name') or ''}")
            print(f"{len(page['jobs'])} of {page['total']} jobs" + (f"; more with --offset {args.offset + args.limit}"
                                                                    if page.get("next") else ""))
        elif args.jobs == "show":
            print(json.dumps(c.status(args.id), indent=2))
        elif args.jobs == "cancel":
            print(f"job {args.id} {c.cancel(args.id)['state']}")
        elif args.jobs == "fetch":
            job = c.status(args.id)
            if job["state"] != "succeeded":
                raise ServiceError(f"job {args.id} is {job['state']}, nothing to fetch yet" if job["state"] not in
                                   TERMINAL else describe_failure(job))
            names = c.fetch(args.id, args.out, progress=not args.quiet)
            print(f"{len(names)} artifacts -> {args.out}")
    return 0
