"""The bad-input corpus: hostile and malformed submissions against a running gateway, each of which must be refused
with its expected 4xx and a message naming the problem, leaving no job, no S3 object and no temporary file behind.

`run_corpus(url, settings, ...)` runs every case and returns a summary (what `hoi bench faults` prints and the tests
assert on). Bombs are sized from the gateway's settings (just over each limit), except the pixel bomb, a real
20000 x 20000 PNG of 0.4 MB; the gateway's peak RSS (VmHWM) is read before and after the bombs.
"""
from __future__ import annotations

import io
import json
import os
import select
import shutil
import socket
import struct
import tarfile
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import httpx
import numpy as np

MIB = 2 ** 20


@dataclass
class Case:
    name: str
    expect: int | tuple[int, ...]
    message: str  # a substring the refusal's detail must hold
    send: Callable[["Ctx"], tuple[int, str]]  # -> (status, detail)
    bomb: bool = False


@dataclass
class Ctx:
    url: str
    s: object  # the gateway's Settings
    headers: dict
    base: Path  # a valid sequence (frames, masks, meta.json, camera.json, points/)
    work: Path
    store: object | None
    tenant: str
    other_tenant: str | None
    cache: dict = field(default_factory=dict)

    # -- requests -------------------------------------------------------------------------------------------
    def post(self, **kw) -> tuple[int, str]:
        r = httpx.post(self.url + "/v1/jobs", headers={**self.headers, **kw.pop("headers", {})}, timeout=120, **kw)
        return r.status_code, _detail(r)

    def upload(self, archive: bytes, name: str = "seq.tar.gz", **fields) -> tuple[int, str]:
        fields.setdefault("reconstruction", "false")
        return self.post(files={"archive": (name, archive)}, data={k: str(v) for k, v in fields.items()})

    def broken(self, breakage: Callable[[Path], object], **fields) -> tuple[int, str]:
        d = Path(tempfile.mkdtemp(dir=self.work)) / "seq"
        shutil.copytree(self.base, d)
        breakage(d)
        try:
            return self.upload(tar_dir(d, "seq"), **fields)
        finally:
            shutil.rmtree(d.parent, ignore_errors=True)

    def valid(self) -> bytes:
        if "valid" not in self.cache:
            self.cache["valid"] = tar_dir(self.base, "seq")
        return self.cache["valid"]

    def get(self, path: str, headers: dict | None = None) -> tuple[int, str]:
        r = httpx.get(self.url + path, headers=self.headers if headers is None else headers, timeout=30)
        return r.status_code, _detail(r)

    def json_job(self, body: dict | str) -> tuple[int, str]:
        content = body if isinstance(body, str) else json.dumps(body)
        return self.post(content=content.encode(), headers={"content-type": "application/json"})


def _detail(r: httpx.Response) -> str:
    try:
        d = r.json().get("detail", r.text)
        return d if isinstance(d, str) else json.dumps(d)
    except (ValueError, AttributeError):
        return r.text[:500]


# -- building hostile input ---------------------------------------------------------------------------------------
def tar_dir(d: Path, arcname: str, mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as t:
        t.add(d, arcname=arcname)
    return buf.getvalue()


def tar_members(members: list[tuple[tarfile.TarInfo, bytes | None]], mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as t:
        for info, data in members:
            t.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def zip_members(members: dict[str, bytes], level: int = 6) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=level) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def zip_twice(name: str, data: bytes) -> bytes:
    """A zip holding two members of one name (zipfile warns, and writes them)."""
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w") as z:
        warnings.simplefilter("ignore")
        z.writestr(name, data)
        z.writestr(name, data)
    return buf.getvalue()


def png_bomb(width: int = 20000, height: int = 20000) -> bytes:
    """A valid greyscale PNG of width x height zeros: ~0.4 MB on disk, 400 MB decoded."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    z, row, parts = zlib.compressobj(9), b"\x00" * (width + 1), []
    for _ in range(height):
        parts.append(z.compress(row))
    parts.append(z.flush())
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b""))


def zero_zip(total: int, members: int = 1) -> bytes:
    """A zip whose members unpack to `total` bytes of zeros (deflate: ~1000:1), written member by member."""
    buf = io.BytesIO()
    block = b"\x00" * MIB
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        for i in range(members):
            with z.open(f"seq/frames/{i:05d}.png", "w", force_zip64=True) as f:
                left = total // members
                while left > 0:
                    f.write(block[:min(left, MIB)])
                    left -= MIB
    return buf.getvalue()


def zero_tar_gz(total: int) -> bytes:
    """A tar.gz of one member of `total` zeros, streamed (never held whole)."""
    class Zeros(io.RawIOBase):
        def __init__(self, n):
            self.left = n

        def readable(self):
            return True

        def readinto(self, b):
            n = min(len(b), self.left)
            b[:n] = b"\x00" * n
            self.left -= n
            return n

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=9) as t:
        info = tarfile.TarInfo("seq/frames/00000.png")
        info.size = total
        t.addfile(info, io.BufferedReader(Zeros(total), MIB))
    return buf.getvalue()


def chunked_post(url: str, headers: dict, content_type: str, prefix: bytes, total: int,
                 suffix: bytes = b"") -> tuple[int, str]:
    """POST with Transfer-Encoding: chunked (no Content-Length), up to `total` bytes, stopping as soon as the
    server answers; what an attacker's client does to a server that only checks Content-Length."""
    u = urlsplit(url)
    sock = socket.create_connection((u.hostname, u.port), timeout=60)
    head = [f"POST {u.path or '/'} HTTP/1.1", f"Host: {u.netloc}", f"Content-Type: {content_type}",
            "Transfer-Encoding: chunked", "Connection: close"] + [f"{k}: {v}" for k, v in headers.items()]
    sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode())

    def send(data: bytes) -> bool:
        try:
            sock.sendall(f"{len(data):x}\r\n".encode() + data + b"\r\n")
        except OSError:
            return False
        return not select.select([sock], [], [], 0)[0]  # stop once the server has answered

    sent, block = 0, b"\x20" * (256 * 1024)
    go = send(prefix)
    while go and sent < total:
        go = send(block)
        sent += len(block)
    if go:
        try:
            if suffix:
                sock.sendall(f"{len(suffix):x}\r\n".encode() + suffix + b"\r\n")
            sock.sendall(b"0\r\n\r\n")
        except OSError:
            pass
    raw = b""
    try:
        while chunk := sock.recv(65536):
            raw += chunk
    except OSError:
        pass
    sock.close()
    head, _, body = raw.partition(b"\r\n\r\n")
    if not head:
        return 0, "no response (connection reset)"
    status = int(head.split(b" ", 2)[1])
    try:
        return status, json.loads(body).get("detail", "")
    except ValueError:
        return status, body.decode(errors="replace")[:500]


# -- the corpus ---------------------------------------------------------------------------------------------------
def _meta(d: Path, **fields):
    m = json.loads((d / "meta.json").read_text())
    m.update(fields)
    (d / "meta.json").write_text(json.dumps(m))


def _as_targets(d: Path, *targets: dict):
    """The sequence in the multi-target layout: its masks, camera and points as the first target's (the box), the
    masks swapped as the second's when two are listed."""
    (d / "masks" / "box").mkdir()
    for kind in ("target", "occluder"):
        shutil.move(str(d / "masks" / kind), d / "masks" / "box" / kind)
    (d / "camera").mkdir()
    shutil.move(str(d / "camera.json"), d / "camera" / "box.json")
    shutil.move(str(d / "points"), d / "points.tmp")
    (d / "points").mkdir()
    shutil.move(str(d / "points.tmp"), d / "points" / "box")
    if len(targets) > 1:
        for mine, theirs in (("target", "occluder"), ("occluder", "target")):
            shutil.copytree(d / "masks" / "box" / theirs, d / "masks" / "person" / mine)
    _meta(d, targets=list(targets))


_BOX = {"name": "box", "prompt": "a box", "kind": "object"}
_PERSON = {"name": "person", "prompt": "a person", "kind": "human"}


def _meta_raw(d: Path, text: str):
    (d / "meta.json").write_text(text)


def _camera(d: Path, change: Callable[[dict], object]):
    c = json.loads((d / "camera.json").read_text())
    change(c)
    (d / "camera.json").write_text(json.dumps(c))  # json.dumps writes NaN and Infinity as such


def _set(obj, key, value):
    obj[key] = value


def _pose(c, value):
    c["poses"][3][0][0] = value


def _write_image(path: Path, img: np.ndarray):
    ok, buf = cv2.imencode(path.suffix or ".png", img)
    path.write_bytes(buf.tobytes())


def _frame(d: Path, t: int) -> Path:
    return sorted((d / "frames").iterdir())[t]


def _bmp_as_png(d: Path):
    img = cv2.imread(str(_frame(d, 0)))
    ok, buf = cv2.imencode(".bmp", img)
    _frame(d, 0).write_bytes(buf.tobytes())


def _resize_all(d: Path, side: int):
    for sub in ("frames", "masks/target", "masks/occluder"):
        for p in sorted((d / sub).iterdir()):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            _write_image(p, cv2.resize(img, (side, side), interpolation=cv2.INTER_NEAREST))


def _more_frames(d: Path, n: int):
    src = {sub: sorted((d / sub).iterdir())[0] for sub in ("frames", "masks/target", "masks/occluder")}
    for t in range(len(list((d / "frames").iterdir())), n):
        for sub, p in src.items():
            shutil.copy(p, d / sub / f"{t:05d}.png")
    shutil.rmtree(d / "points", ignore_errors=True)
    (d / "camera.json").unlink(missing_ok=True)


def _deep(n: int) -> str:
    return "[" * n + "]" * n


def _video_upload(ctx: Ctx, video: bytes | None, masks: bytes | None, prompt: str | None) -> tuple[int, str]:
    files = {}
    if video is not None:
        files["video"] = ("clip.mp4", video)
    if masks is not None:
        files["masks"] = ("masks.zip", masks)
    data = {"reconstruction": "false", **({"prompt": prompt} if prompt is not None else {})}
    return ctx.post(files=files, data=data)


def _masks_zip(ctx: Ctx) -> bytes:
    return zip_members({f"{kind}/{p.name}": p.read_bytes() for kind in ("target", "occluder")
                        for p in sorted((ctx.base / "masks" / kind).iterdir())})


def _video(ctx: Ctx) -> bytes:
    if "video" not in ctx.cache:
        frames = sorted((ctx.base / "frames").iterdir())
        first = cv2.imread(str(frames[0]))
        path = ctx.work / "clip.mp4"
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, first.shape[1::-1])
        for f in frames:
            vw.write(cv2.imread(str(f)))
        vw.release()
        ctx.cache["video"] = path.read_bytes()
    return ctx.cache["video"]


def _plant(ctx: Ctx, prefix: str, n_extra: int = 0) -> None:
    """A valid sequence stored under an S3 prefix (as a tenant uploads it), plus n_extra small objects."""
    items = {f"{prefix}{p.relative_to(ctx.base).as_posix()}": p.read_bytes()
             for p in ctx.base.rglob("*") if p.is_file()}
    items.update({f"{prefix}extra/{i:05d}": b"x" for i in range(n_extra)})
    ctx.store.put_many(items)
    ctx.cache.setdefault("planted", []).append(prefix)


def cases(ctx: Ctx) -> list[Case]:
    s = ctx.s
    up_mb, unpacked = s.max_upload_mb, int(s.max_unpacked_mb * MIB)
    bucket = s.s3_bucket
    own = f"uploads/{ctx.tenant}/"
    c: list[Case] = []
    add = lambda *a, **k: c.append(Case(*a, **k))  # noqa: E731
    b = ctx.broken

    # archives
    add("not an archive", 422, "not a zip or tar archive", lambda x: x.upload(os.urandom(4096)))
    add("truncated tar.gz", 422, "corrupt archive", lambda x: x.upload(x.valid()[:3000]))
    add("empty zip", 422, "no meta.json", lambda x: x.upload(zip_members({}), "e.zip"))
    add("two sequences in one archive", 422, "folders with a meta.json",
        lambda x: x.upload(zip_members({"a/meta.json": b'{"prompt": "x"}', "b/meta.json": b'{"prompt": "x"}'}), "t.zip"))
    add("zip slip (../)", 422, "points outside the archive",
        lambda x: x.upload(zip_members({"../evil.txt": b"x"}), "z.zip"))
    add("zip absolute path", 422, "points outside the archive",
        lambda x: x.upload(zip_members({"/tmp/evil.txt": b"x"}), "z.zip"))
    add("zip backslash path", 422, "points outside the archive",
        lambda x: x.upload(zip_members({"..\\evil.txt": b"x"}), "z.zip"))

    def tinfo(name, kind=tarfile.REGTYPE, size=0, link=""):
        i = tarfile.TarInfo(name)
        i.type, i.size, i.linkname = kind, size, link
        return i
    add("a member twice (zip)", 422, "appears twice", lambda x: x.upload(zip_twice("seq/meta.json", b"{}"), "t.zip"))
    for other in ("./seq/meta.json", "/seq/meta.json"):  # each unpacks onto seq/meta.json
        add(f"a member twice (tar: seq/meta.json and {other})", 422, "appears twice", lambda x, other=other: x.upload(
            tar_members([(tinfo("seq/meta.json", size=2), b"{}"), (tinfo(other, size=2), b"{}")])))
    add("tar slip (../)", 422, "member refused",
        lambda x: x.upload(tar_members([(tinfo("../evil.txt", size=1), b"x")])))
    add("tar symlink", 422, "is a link",
        lambda x: x.upload(tar_members([(tinfo("seq/meta.json", tarfile.SYMTYPE, link="/etc/passwd"), None)])))
    add("tar hardlink", 422, "is a link",
        lambda x: x.upload(tar_members([(tinfo("seq/meta.json", tarfile.LNKTYPE, link="/etc/passwd"), None)])))
    add("tar device file", 422, "member refused",
        lambda x: x.upload(tar_members([(tinfo("seq/dev", tarfile.CHRTYPE), None)])))
    add("tar fifo", 422, "member refused",
        lambda x: x.upload(tar_members([(tinfo("seq/fifo", tarfile.FIFOTYPE), None)])))
    add("zip of too many members", 422, "HOI_MAX_ARCHIVE_MEMBERS",
        lambda x: x.upload(zip_members({f"seq/f{i}": b"" for i in range(s.max_archive_members + 1)}, 1), "m.zip"))
    add("tar of too many tiny files", 422, "HOI_MAX_ARCHIVE_MEMBERS",
        lambda x: x.upload(tar_members([(tinfo(f"seq/f{i}", size=1), b"x")
                                        for i in range(s.max_archive_members + 1)])))

    # request bodies and fields
    add("body over the upload limit (Content-Length)", 413, "HOI_MAX_UPLOAD_MB",
        lambda x: x.upload(b"\0" * int(up_mb * MIB + MIB)))
    add("body over the upload limit (chunked, no Content-Length)", 413, "HOI_MAX_UPLOAD_MB",
        lambda x: chunked_post(x.url + "/v1/jobs", x.headers, "multipart/form-data; boundary=XX",
                               b'--XX\r\nContent-Disposition: form-data; name="archive"; filename="a.tgz"\r\n\r\n',
                               int(up_mb * MIB * 3)))
    add("JSON body over its limit (Content-Length)", 413, "HOI_MAX_JSON_MB",
        lambda x: x.json_job('{"input": "' + "a" * int(s.max_json_mb * MIB + 10) + '"}'))
    add("JSON body over its limit (chunked, no Content-Length)", 413, "HOI_MAX_JSON_MB",
        lambda x: chunked_post(x.url + "/v1/jobs", x.headers, "application/json", b'{"input": "',
                               int(s.max_json_mb * MIB * 3), b'"}'))
    add("form field over its limit (a huge prompt)", 413, "HOI_MAX_FIELD_KB",
        lambda x: _video_upload(x, _video(x), _masks_zip(x), "a" * int(s.max_field_kb * 1024 + 1)))
    add("too many files in the form", 413, "files in the form",
        lambda x: x.post(files=[("f", (f"{i}.bin", b"x")) for i in range(8)]))
    add("too many fields in the form", 413, "fields in the form",
        lambda x: x.post(files={"archive": ("a.tgz", b"x")}, data={f"f{i}": "1" for i in range(40)}))
    add("wrong content type", 415, "content-type",
        lambda x: x.post(content=b"hello", headers={"content-type": "text/plain"}))
    add("multipart without archive", 422, "field 'archive': missing",
        lambda x: x.post(files={"masks": ("m.zip", b"x")}))
    add("video without masks", 422, "field 'masks'", lambda x: _video_upload(x, _video(x), None, "a box"))
    add("video that is not a video", 422, "video", lambda x: _video_upload(x, os.urandom(5000), _masks_zip(x), "a box"))
    add("video without prompt", 422, "field 'prompt'", lambda x: _video_upload(x, _video(x), _masks_zip(x), None))
    add("video prompt over its limit", 422, "HOI_MAX_PROMPT_CHARS",
        lambda x: _video_upload(x, _video(x), _masks_zip(x), "a" * (s.max_prompt_chars + 1)))

    # frames and masks
    add("frames under 12 px", 422, "at least 12 pixels", lambda x: b(lambda d: _resize_all(d, 11)))
    add("frame that is a BMP named .png", 422, "not a PNG or JPEG", lambda x: b(_bmp_as_png))
    add("frame of another size", 422, "like the first frame",
        lambda x: b(lambda d: _write_image(_frame(d, 5), np.zeros((40, 50, 3), np.uint8))))
    add("first frame undecodable", 422, "cannot decode image",
        lambda x: b(lambda d: _frame(d, 0).write_bytes(b"\x89PNG\r\n\x1a\nbroken")))
    add("no frames", 422, "no frames", lambda x: b(lambda d: [p.unlink() for p in (d / "frames").iterdir()]))
    add("neither frames nor video", 422, "neither frames/ nor video.mp4",
        lambda x: b(lambda d: shutil.rmtree(d / "frames")))
    add("too many frames", 422, "HOI_MAX_FRAMES", lambda x: b(lambda d: _more_frames(d, s.max_frames + 1)))
    add("a mask missing", 422, "masks for", lambda x: b(lambda d: sorted((d / "masks/target").iterdir())[3].unlink()))
    add("mask directory missing", 422, "missing mask directory", lambda x: b(lambda d: shutil.rmtree(d / "masks/occluder")))
    add("mask not binary", 422, "mask is not binary",
        lambda x: b(lambda d: _write_image(sorted((d / "masks/target").iterdir())[2], np.full((96, 128), 7, np.uint8))))
    add("mask of another size", 422, "expected 128x96",
        lambda x: b(lambda d: _write_image(sorted((d / "masks/occluder").iterdir())[4], np.zeros((10, 10), np.uint8))))
    add("mask with colour", 422, "mask has colour",
        lambda x: b(lambda d: _write_image(sorted((d / "masks/target").iterdir())[1],
                                           np.dstack([np.zeros((96, 128), np.uint8), np.full((96, 128), 255, np.uint8),
                                                      np.zeros((96, 128), np.uint8)]))))
    add("mask that does not pair with a frame", 422, "does not pair",
        lambda x: b(lambda d: sorted((d / "masks/target").iterdir())[4].rename(d / "masks/target/00099.png")))

    # several targets (the multi-target layout)
    add("target name with a slash", 422, "field 'targets[1].name'",
        lambda x: b(lambda d: _as_targets(d, _BOX, {**_PERSON, "name": "a/b"})))
    add("target name '..'", 422, "field 'targets[1].name'",
        lambda x: b(lambda d: _as_targets(d, _BOX, {**_PERSON, "name": ".."})))
    add("two targets of one name", 422, "repeats the name",
        lambda x: b(lambda d: _as_targets(d, _BOX, {**_PERSON, "name": "BOX"})))
    add("target kind unknown", 422, "field 'targets[1].kind'",
        lambda x: b(lambda d: _as_targets(d, _BOX, {**_PERSON, "kind": "robot"})))
    add("target without a prompt", 422, "field 'targets[1].prompt'",
        lambda x: b(lambda d: _as_targets(d, _BOX, {**_PERSON, "prompt": ""})))
    add("a listed target without masks", 422, "masks/person/target: missing mask directory",
        lambda x: b(lambda d: _as_targets(d, _BOX, _PERSON) or shutil.rmtree(d / "masks/person/target")))
    add("masks of a target not listed", 422, "masks/person: belongs to no target",
        lambda x: b(lambda d: _as_targets(d, _BOX) or shutil.copytree(d / "masks/box", d / "masks/person")))
    add("single-target camera.json beside a target list", 422, "camera.json: the single-target layout's",
        lambda x: b(lambda d: _as_targets(d, _BOX, _PERSON) or shutil.copy(d / "camera/box.json", d / "camera.json")))

    # meta.json
    add("meta.json missing", 422, "no meta.json", lambda x: b(lambda d: (d / "meta.json").unlink()))
    add("meta.json not JSON", 422, "not valid JSON", lambda x: b(lambda d: _meta_raw(d, "{nope")))
    add("meta.json without prompt", 422, "field 'prompt'", lambda x: b(lambda d: _meta_raw(d, '{"fps": 3}')))
    add("meta.json a list", 422, "expected a JSON object", lambda x: b(lambda d: _meta_raw(d, "[1, 2]")))
    add("meta.json empty prompt", 422, "field 'prompt'", lambda x: b(lambda d: _meta(d, prompt="  ")))
    add("meta.json prompt over its limit", 422, "HOI_MAX_PROMPT_CHARS",
        lambda x: b(lambda d: _meta(d, prompt="a" * (s.max_prompt_chars + 1))))
    add("meta.json nested 100k deep", 422, "HOI_MAX_JSON_DEPTH", lambda x: b(lambda d: _meta_raw(d, _deep(100_000))))
    add("meta.json name not a string", 422, "field 'name'", lambda x: b(lambda d: _meta(d, name={"a": 1})))
    for label, v in (("0", "0"), ("negative", "-5"), ("NaN", "NaN"), ("Infinity", "Infinity"), ("a string", '"abc"'),
                     ("true", "true")):
        add(f"fps {label}", 422, "field 'fps'",
            lambda x, v=v: b(lambda d: _meta_raw(d, '{"prompt": "a box", "fps": ' + v + '}')))

    # camera.json and points/
    add("camera.json not JSON", 422, "camera.json: not valid JSON",
        lambda x: b(lambda d: (d / "camera.json").write_text("{oops")))
    add("camera.json NaN in K", 422, "'K' holds NaN", lambda x: b(lambda d: _camera(d, lambda c: c["K"][0].__setitem__(0, float("nan")))))
    add("camera.json Infinity in a pose", 422, "'poses' holds NaN or infinity (pose 3)",
        lambda x: b(lambda d: _camera(d, lambda c: _pose(c, float("inf")))))
    add("camera.json K singular", 422, "'K' is not invertible",
        lambda x: b(lambda d: _camera(d, lambda c: _set(c, "K", [[0, 0, 0], [0, 0, 0], [0, 0, 1]]))))
    add("camera.json poses of the wrong count", 422, "field 'poses' has shape",
        lambda x: b(lambda d: _camera(d, lambda c: c["poses"].pop())))
    add("camera.json K of the wrong shape", 422, "field 'K' has shape",
        lambda x: b(lambda d: _camera(d, lambda c: _set(c, "K", [[1, 0], [0, 1]]))))
    add("camera.json nested deep", 422, "HOI_MAX_JSON_DEPTH",
        lambda x: b(lambda d: (d / "camera.json").write_text('{"K": ' + _deep(5000) + "}")))
    add("camera.json bad points_frame", 422, "points_frame",
        lambda x: b(lambda d: _camera(d, lambda c: _set(c, "points_frame", "world"))))
    add("garbage PLY", 422, "cannot read point cloud",
        lambda x: b(lambda d: sorted((d / "points").iterdir())[6].write_bytes(os.urandom(3000))))
    add("PLY with NaN", 422, "point cloud holds NaN",
        lambda x: b(lambda d: sorted((d / "points").iterdir())[2].write_text(
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            "end_header\n0 0 nan\n1 1 1\n")))
    add("PLY without vertices", 422, "no vertices",
        lambda x: b(lambda d: sorted((d / "points").iterdir())[1].write_text(
            "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
            "end_header\n")))
    add("point clouds of the wrong count", 422, "point clouds for",
        lambda x: b(lambda d: sorted((d / "points").iterdir())[0].unlink()))
    add("points without camera.json", 422, "without camera.json", lambda x: b(lambda d: (d / "camera.json").unlink()))

    # config, chunk_size, reconstruction
    for label, cfg, msg in (
            ("warping 'no'", {"warping": "no"}, "'warping'"), ("window 10^6", {"window": 10 ** 6}, "HOI_MAX_WINDOW"),
            ("window 0", {"window": 0}, "'window'"), ("window '7'", {"window": "7"}, "'window'"),
            ("occluder_dilation 5000", {"occluder_dilation": 5000}, "HOI_MAX_DILATION"),
            ("roi_margin -1", {"roi_margin": -1}, "'roi_margin'"), ("unknown field", {"speed": 11}, "'speed'"),
            ("attention 'softmax'", {"attention": "softmax"}, "'attention'"), ("masks 'gt'", {"masks": "gt"}, "gt"),
            ("unknown flow backend", {"flow": "magic"}, "flow"), ("fb_check null", {"fb_check": None}, "'fb_check'")):
        add(f"config {label}", 422, msg, lambda x, cfg=cfg: x.upload(x.valid(), config=json.dumps(cfg)))
    add("config not JSON", 422, "field 'config': not valid JSON", lambda x: x.upload(x.valid(), config="{nope"))
    add("config a list", 422, "field 'config'", lambda x: x.upload(x.valid(), config="[1]"))
    add("config null", 422, "field 'config': expected a JSON object", lambda x: x.upload(x.valid(), config="null"))
    add("config nested deep", 422, "HOI_MAX_JSON_DEPTH", lambda x: x.upload(x.valid(), config=_deep(1000)))
    for label, v, msg in (("10^23", str(10 ** 23), "HOI_MAX_CHUNK_SIZE"), ("0", "0", "chunk_size"),
                          ("'abc'", "abc", "chunk_size"), ("-3", "-3", "chunk_size"),
                          ("'²' (a digit to str.isdigit, not to int)", "²", "chunk_size")):
        add(f"chunk_size {label}", 422, msg, lambda x, v=v: x.upload(x.valid(), chunk_size=v))
    # the form itself: nothing in it is dropped unseen
    archive = lambda x: {"archive": ("seq.tar.gz", x.valid())}  # noqa: E731
    add("form: a field twice", 422, "'chunk_size': given 2 times",
        lambda x: x.post(files=archive(x), data={"chunk_size": ["8", "4"], "reconstruction": "false"}))
    add("form: an unknown field (a typo)", 422, "field 'chunksize': unknown", lambda x: x.upload(x.valid(), chunksize=8))
    add("form: config as a file", 422, "'config': expected text",
        lambda x: x.post(files={**archive(x), "config": ("config.json", b'{"window": 3}')}))
    add("form: archive as text", 422, "'archive': expected a file upload",
        lambda x: x.post(files={"masks": ("m.zip", b"x")}, data={"archive": "seq.tar.gz"}))  # multipart
    add("form: archive and video", 422, "'video': not with 'archive'",
        lambda x: x.post(files={**archive(x), "video": ("v.mp4", b"\0" * 64)}))
    for label, rec, msg in (
            ("iterations 10^9", {"iterations": 10 ** 9}, "HOI_MAX_RECON_ITERATIONS"),
            ("crop 10^5", {"crop": 10 ** 5}, "HOI_MAX_RECON_CROP"), ("iterations 0", {"iterations": 0}, "'iterations'"),
            ("sh_degree 9", {"sh_degree": 9}, "'sh_degree'"), ("unknown field", {"epochs": 3}, "'epochs'"),
            ("lr of an unknown parameter", {"lr": {"colour": 1e-3}}, "'lr.colour'"),
            ("a string", "yes", "field 'reconstruction'")):
        add(f"reconstruction {label}", 422, msg,
            lambda x, rec=rec: x.upload(x.valid(), reconstruction=rec if isinstance(rec, str) else json.dumps(rec)))
    add("reconstruction NaN", 422, "'sample_fps'",
        lambda x: x.upload(x.valid(), reconstruction='{"sample_fps": NaN}'))
    add("reconstruction without camera.json", 422, "camera.json",
        lambda x: b(lambda d: (shutil.rmtree(d / "points"), (d / "camera.json").unlink()),
                    reconstruction=json.dumps({"iterations": 5})))

    # JSON bodies and s3:// input
    add("JSON body malformed", 400, "malformed JSON body", lambda x: x.json_job("{not json"))
    add("JSON body without input", 400, "input", lambda x: x.json_job({"chunk_size": 4}))
    add("JSON body nested deep", 400, "HOI_MAX_JSON_DEPTH", lambda x: x.json_job(_deep(100_000)))
    add("JSON chunk_size a string", 400, "chunk_size", lambda x: x.json_job({"input": f"s3://{bucket}/{own}s/",
                                                                             "chunk_size": "8"}))
    refused = "not an input you may read"
    add("s3 input: not an s3:// URL", 422, refused, lambda x: x.json_job({"input": "http://example.com/x/"}))
    add("s3 input: another bucket", 422, refused, lambda x: x.json_job({"input": f"s3://other-{bucket}/{own}"}))
    add("s3 input: the whole bucket", 422, refused, lambda x: x.json_job({"input": f"s3://{bucket}/"}))
    add("s3 input: the service's jobs/", 422, refused, lambda x: x.json_job({"input": f"s3://{bucket}/jobs/"}))
    add("s3 input: a granted prefix that does not exist", 422, refused,
        lambda x: x.json_job({"input": f"s3://{bucket}/{own}nothing-here/"}))
    add("s3 input: .. out of the granted prefix", 422, refused,
        lambda x: x.json_job({"input": f"s3://{bucket}/{own}../{x.other_tenant or 'x'}/seq/"}))
    if ctx.store is not None:
        if ctx.other_tenant:
            other = f"uploads/{ctx.other_tenant}/seq/"
            add("s3 input: another tenant's upload (it exists)", 422, refused,
                lambda x: (_plant(x, other), x.json_job({"input": f"s3://{bucket}/{other}"}))[1])
        crowded = f"{own}crowded/"
        add("s3 input: more objects than the cap", 422, "HOI_S3_INPUT_MAX_OBJECTS",
            lambda x: (_plant(x, crowded, s.s3_input_max_objects), x.json_job({"input": f"s3://{bucket}/{crowded}"}))[1])

    # ids and queries
    add("job id with a NUL byte", 404, "not found", lambda x: x.get("/v1/jobs/ab%00cd"))
    add("job id of 10k characters", 404, "not found", lambda x: x.get("/v1/jobs/" + "a" * 10_000))
    add("offset 10^30", 422, "offset", lambda x: x.get("/v1/jobs?offset=" + "1" + "0" * 30))
    add("limit 0", 422, "limit", lambda x: x.get("/v1/jobs?limit=0"))
    if ctx.headers:
        add("no API key", 401, "missing API key", lambda x: x.get("/v1/jobs", headers={}))
        add("a wrong API key", 401, "invalid", lambda x: x.get("/v1/jobs", headers={"Authorization": "Bearer hoi.x.y"}))
        add("not a bearer key", 401, "", lambda x: x.get("/v1/jobs", headers={"Authorization": "Basic dTpw"}))

    # bombs last, with the gateway's peak memory read around them
    add("zip bomb (one member, just over the unpacked limit)", 422, "HOI_MAX_UNPACKED_MB",
        lambda x: x.upload(zero_zip(unpacked + MIB), "bomb.zip"), bomb=True)
    add("zip bomb (many members)", 422, "HOI_MAX_UNPACKED_MB",
        lambda x: x.upload(zero_zip(unpacked + 16 * MIB, 16), "bomb.zip"), bomb=True)
    add("tar.gz bomb", 422, "HOI_MAX_UNPACKED_MB", lambda x: x.upload(zero_tar_gz(unpacked + MIB), "bomb.tgz"), bomb=True)
    add("20000x20000 PNG as frame 0", 422, "HOI_MAX_FRAME_PIXELS",
        lambda x: b(lambda d: _frame(d, 0).write_bytes(x.cache.setdefault("png", png_bomb()))), bomb=True)
    add("20000x20000 PNG as frame 7", 422, "HOI_MAX_FRAME_PIXELS",
        lambda x: b(lambda d: _frame(d, 7).write_bytes(x.cache.setdefault("png", png_bomb()))), bomb=True)
    add("20000x20000 PNG as a mask", 422, "HOI_MAX_FRAME_PIXELS",
        lambda x: b(lambda d: sorted((d / "masks/occluder").iterdir())[3].write_bytes(
            x.cache.setdefault("png", png_bomb()))), bomb=True)
    return c


def _peak_rss_mb(pid: int | None) -> float | None:
    if pid is None:
        return None
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return None


def _temp_entries(tmp_dir: Path | None) -> set[str]:
    return set(os.listdir(tmp_dir)) if tmp_dir is not None else set()


def run_corpus(url: str, settings, key: str | None = None, *, store=None, tenant: str = "local",
               other_tenant: str | None = None, gateway_pid: int | None = None, tmp_dir: str | None = None,
               work_dir: str | None = None, only: list[str] | None = None, progress: bool = False) -> dict:
    """Run every case against the gateway at `url` (started with `settings`, the Settings it runs with), as the
    tenant whose API key is `key` (None: a gateway with HOI_AUTH=off). `store` (a services.storage.Store of its
    bucket) lets the s3:// cases plant their input and the run check that no object appears under jobs/;
    `gateway_pid` lets it read the gateway's peak RSS around the bombs; `tmp_dir` (the gateway's TMPDIR) lets it
    check that no temporary file is left. Returns {"cases", "passed", "failed": [...], "rows": [...],
    "bomb_rss_growth_mb"}."""
    from hoi.synth.scene import synth_sequence

    work = Path(work_dir or tempfile.mkdtemp(prefix="hoi-corpus-"))
    base = synth_sequence(work / "base", frames=16, seed=3, size=(96, 128))
    ctx = Ctx(url.rstrip("/"), settings, {"Authorization": f"Bearer {key}"} if key else {}, base, work, store,
              tenant, other_tenant)
    tmp = Path(tmp_dir) if tmp_dir else None
    rows, rss_before = [], None
    try:
        todo = [c for c in cases(ctx) if only is None or c.name in only]
        for i, case in enumerate(todo):
            if case.bomb and rss_before is None:
                rss_before = _peak_rss_mb(gateway_pid)
            jobs_before = httpx.get(ctx.url + "/v1/jobs", headers=ctx.headers, timeout=30).json().get("total")
            objects_before = len(store.list("jobs/")) if store is not None else None
            temp_before = _temp_entries(tmp)
            t0 = time.perf_counter()
            try:
                status, detail = case.send(ctx)
            except Exception as e:  # the request itself failed: the case fails, the corpus goes on
                status, detail = 0, f"{type(e).__name__}: {e}"
            seconds = time.perf_counter() - t0
            left = []
            if httpx.get(ctx.url + "/v1/jobs", headers=ctx.headers, timeout=30).json().get("total") != jobs_before:
                left.append("a job")
            if store is not None and len(store.list("jobs/")) != objects_before:
                left.append("S3 objects under jobs/")
            time.sleep(0.05)  # the gateway removes its temporary directory after it answered
            new_temp = sorted(_temp_entries(tmp) - temp_before)
            if new_temp:
                left.append(f"temporary files {new_temp[:3]}")
            expect = case.expect if isinstance(case.expect, tuple) else (case.expect,)
            ok = status in expect and case.message in detail and not left
            rows.append({"case": case.name, "expected": case.expect, "status": status, "ok": ok,
                         "detail": detail[:300], "left_behind": left, "seconds": round(seconds, 3)})
            if progress:
                print(f"[{i + 1}/{len(todo)}] {'ok  ' if ok else 'FAIL'} {case.name}: {status} {detail[:120]}",
                      flush=True)
    finally:
        if store is not None:
            for prefix in ctx.cache.get("planted", []):
                store.delete_prefix(prefix)
        if not work_dir:
            shutil.rmtree(work, ignore_errors=True)
    rss_after = _peak_rss_mb(gateway_pid)
    growth = None if rss_before is None or rss_after is None else round(rss_after - rss_before, 1)
    failed = [r for r in rows if not r["ok"]]
    return {"cases": len(rows), "passed": len(rows) - len(failed), "failed": failed, "rows": rows,
            "bomb_rss_growth_mb": growth, "gateway_peak_rss_mb": rss_after}
