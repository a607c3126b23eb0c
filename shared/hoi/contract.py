"""The data contract: the one reader of an input sequence directory and the one writer of an output directory.

Input directory (see README, "Data contract"):
    frames/00000.png ... | video.mp4
    masks/target/00000.png ...      visible mask of the target (the occludee), 0/255
    masks/occluder/00000.png ...    mask of whatever occludes it, 0/255 (a pixel in both masks is the occluder's)
    meta.json                       {"prompt": "a chair", "fps": 30}
    camera.json                     optional: {"K": 3x3, "poses": [T x 4x4 camera-from-object], "points_frame": "object"|"camera"}
    points/00000.ply ...            optional: full-shape point cloud per frame
    body/00000.ply ... | body.npz   optional: the human target's posed meshes, camera frame (hoi/body.py)
    gt/amodal/, gt/target_rgb/      optional ground truth, read only by the benchmark
  or, with several targets (meta.json {"targets": [{"name": "box", "prompt": "a box", "kind": "object"}, ...]}),
    masks/<name>/target/, masks/<name>/occluder/, and optional camera/<name>.json, points/<name>/, gt/<name>/

Output directory:
    completed/00000.png ...         RGBA; alpha is the predicted amodal mask
    masks/amodal/, masks/occlusion/ M_union and M_occlusion, 0/255
    completed.mp4                   preview
    manifest.json                   what ran, or that the run failed and why
  with several targets: completed/<name>/, completed/<name>.mp4, masks/<name>/amodal/, masks/<name>/occlusion/
"""
from __future__ import annotations

import contextlib
import functools
import glob
import hashlib
import json
import math
import os
import re
import shutil
import socket
import struct
import tempfile
import time
import weakref
from collections.abc import MutableMapping
from dataclasses import dataclass, field
from typing import Callable, NamedTuple
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError  # defined apart, so that body.py raises it too
from .frame_order import in_order, list_plys  # the same

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
# OpenCV's DIS flow refuses smaller images ("width or height >= 12"); below this a run failed in its first flow call
MIN_FRAME_SIDE = 12
MAX_NAME_CHARS = 256


@dataclass(frozen=True)
class Limits:
    """Bounds on what reading a sequence may cost, checked before the costly part (decoding, parsing). `hoi run`
    uses these defaults; the job service passes its settings (`setting_prefix="HOI_"` makes each refusal name the
    environment variable that sets the limit). None: unbounded."""

    max_frames: int | None = None
    max_frame_pixels: int | None = None  # width x height, read from each image's header before it is decoded
    max_prompt_chars: int | None = None
    max_json_depth: int = 64  # meta.json and camera.json; Python's parser recurses, so 100k levels crashed it
    max_json_bytes: int | None = 64 * 2 ** 20
    setting_prefix: str = ""

    def name(self, limit: str) -> str:
        return f"{self.setting_prefix}{limit}".upper() if self.setting_prefix else limit

    def refuse(self, what: str, value, limit: str, unit: str = "") -> InputError:
        bound = getattr(self, limit)
        return InputError(f"{what} {value}{unit} is over the limit of {bound}{unit} ({self.name(limit)} = {bound})")


DEFAULT_LIMITS = Limits()


def json_depth(text: str) -> int:
    """Nesting depth of a JSON text, without parsing it (strings, which may hold brackets, are skipped)."""
    stripped = re.sub(r'"(?:[^"\\]|\\.)*"', "", text).encode()
    b = np.frombuffer(stripped, np.uint8)
    if b.size == 0:
        return 0
    step = np.isin(b, (ord("["), ord("{"))).astype(np.int64) - np.isin(b, (ord("]"), ord("}")))
    return int(np.cumsum(step).max(initial=0))


def loads_bounded(text: str, what: str, limits: Limits = DEFAULT_LIMITS):
    """json.loads with the depth bound checked first; every failure is an InputError naming `what`."""
    if limits.max_json_bytes is not None and len(text) > limits.max_json_bytes:
        raise limits.refuse(f"{what}: JSON of", len(text), "max_json_bytes", " bytes")
    depth = json_depth(text)
    if depth > limits.max_json_depth:
        raise InputError(f"{what}: JSON nested {depth} deep is over the limit of {limits.max_json_depth} "
                         f"({limits.name('max_json_depth')} = {limits.max_json_depth})")
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError, UnicodeDecodeError) as e:
        raise InputError(f"{what}: not valid JSON ({e})") from None


def read_json_file(path: Path, limits: Limits = DEFAULT_LIMITS):
    if limits.max_json_bytes is not None and path.stat().st_size > limits.max_json_bytes:
        raise limits.refuse(f"{path}: JSON of", path.stat().st_size, "max_json_bytes", " bytes")
    try:
        text = path.read_text()
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    return loads_bounded(text, str(path), limits)


def fields_file(path, what: str, example: str) -> dict:
    """The JSON object of `what` fields in file `path` ({} without one), or an error that names the file: the
    --config and --recon-config of hoi run and hoi submit."""
    if not path:
        return {}
    try:
        fields = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable JSON file of {what} fields ({e})") from None
    if not isinstance(fields, dict):
        raise InputError(f"{path}: expected a JSON object of {what} fields, such as {example}")
    return fields


_PNG = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's or JPEG's header, without decoding it, as the image is shown: OpenCV applies a
    JPEG's EXIF orientation as it decodes, so a phone's upright photo, stored on its side, is read upright. None for a
    file that starts like one but whose header is cut short: the decoder can only fail on it, and names it then. Any
    other format is refused, so that no other decoder OpenCV has is reached with an image whose size nobody checked."""
    with path.open("rb") as f:
        head = f.read(24)
        if head[:8] == _PNG:
            if len(head) < 24 or head[12:16] != b"IHDR":
                return None
            return struct.unpack(">II", head[16:24])
        if head[:4] == b"\x89PNG":
            return None
        if head[:2] != b"\xff\xd8":
            raise InputError(f"{path}: not a PNG or JPEG image")
        f.seek(2)
        turned = False  # EXIF orientation 5-8: shown turned by 90 degrees
        while True:  # JPEG: walk the marker segments up to the frame header (SOFn)
            b = f.read(1)
            if b != b"\xff":
                return None
            while b == b"\xff":
                b = f.read(1)
            if not b:
                return None
            m = b[0]
            if m == 0x01 or 0xD0 <= m <= 0xD8:
                continue
            if m in (0xD9, 0xDA):
                return None
            seg = f.read(2)
            if len(seg) < 2:
                return None
            length = struct.unpack(">H", seg)[0]
            if m in _JPEG_SOF:
                sof = f.read(5)
                if len(sof) < 5:
                    return None
                h, w = struct.unpack(">HH", sof[1:5])
                return (h, w) if turned else (w, h)
            if m == 0xE1 and length >= 2:
                turned |= _exif_orientation(f.read(length - 2)) in (5, 6, 7, 8)
                continue
            f.seek(length - 2, 1)


def _exif_orientation(app1: bytes) -> int:
    """The Orientation tag (0x0112) of IFD0 in an APP1 segment's EXIF (TIFF) data; 1 (as stored) when there is none."""
    if not app1.startswith(b"Exif\0\0") or len(app1) < 14 or app1[6:8] not in (b"II", b"MM"):
        return 1
    tiff, order = app1[6:], "<" if app1[6:8] == b"II" else ">"
    ifd = struct.unpack(order + "I", tiff[4:8])[0]
    if ifd + 2 > len(tiff):
        return 1
    for i in range(struct.unpack(order + "H", tiff[ifd:ifd + 2])[0]):
        entry = tiff[ifd + 2 + 12 * i:ifd + 14 + 12 * i]
        if len(entry) < 12:
            return 1
        if struct.unpack(order + "H", entry[:2])[0] == 0x0112:
            return struct.unpack(order + "H", entry[8:10])[0]
    return 1


def check_image_header(path: Path, limits: Limits, height: int | None = None, width: int | None = None,
                       what: str = "image") -> tuple[int, int] | None:
    """Refuse an image by its header: too many pixels, or another size than the first frame's."""
    size = image_size(path)
    if size is None:
        return None
    w, h = size
    if limits.max_frame_pixels is not None and w * h > limits.max_frame_pixels:
        raise InputError(f"{path}: {what} is {w}x{h} = {w * h} pixels, over the limit of {limits.max_frame_pixels} "
                         f"per frame ({limits.name('max_frame_pixels')} = {limits.max_frame_pixels})")
    if height is not None and (h, w) != (height, width):
        raise InputError(f"{path}: {what} is {w}x{h}, expected {width}x{height} like the first frame")
    return size


def frame_name(t: int) -> str:
    return f"{t:05d}.png"


def _list_images(d: Path) -> list[Path]:
    """The images of d in frame order; each one's name must be UTF-8 (check_path_encodes: OpenCV reads it)."""
    images = in_order(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    for p in images:
        check_path_encodes(p)
        if p.is_dir():
            raise InputError(f"{p}: a folder, not an image")
        check_regular(p, "image")
    return images


def check_regular(path: Path, what: str) -> None:
    """A file to read: a pipe (a FIFO) would hang its reader, waiting for a writer that never comes."""
    if not path.is_file():
        raise InputError(f"{path}: {what} file is missing" if not path.exists() else
                         f"{path}: not a regular file (a pipe or a device?); expected the {what} file")


@dataclass
class Camera:
    K: np.ndarray  # [3, 3]
    poses: np.ndarray  # [T, 4, 4] camera-from-object
    points_frame: str = "object"


@dataclass
class Sequence:
    """A validated input sequence. Frames and masks are read on demand so memory does not grow with length."""

    root: Path
    name: str
    n_frames: int
    height: int
    width: int
    prompt: str
    fps: float
    camera: Camera | None
    frame_files: list[Path] | None  # None when the frames come from video.mp4
    target_files: list[Path]
    occluder_files: list[Path]
    points_files: list[Path] | None = None
    body: "Body | None" = None  # body/ or body.npz, validated (hoi/body.py)
    _video: "_VideoReader | None" = field(default=None, repr=False)
    # where decoded frames, masks and point clouds are kept, by (kind, t): a service worker reads the same frame in
    # several stages and chunks (halos overlap). Its arrays are read-only, so that no caller changes a shared one
    decoded: MutableMapping | None = field(default=None, repr=False)
    # the target's name where the input names several (masks/<target>/...), None in the single-target layout
    target: str | None = None
    kind: str = "object"  # "object" | "human"

    # -- frames and masks -------------------------------------------------------------------------
    def frame(self, t: int) -> np.ndarray:
        """RGB uint8 [H, W, 3]."""
        if self.frame_files is None:
            return self._keep("frames", t, lambda: self._video.read(t))
        return self._keep("frames", t, lambda: _read_image(self.frame_files[t], self.height, self.width))

    def target_mask(self, t: int) -> np.ndarray:
        # a pixel in both masks is the occluder's: it is in front, so the target is not seen there (a target mask
        # drawn over the occluder would otherwise paint the occluder into the target)
        return self._keep("target", t, lambda: read_mask(self.target_files[t], self.height, self.width)
                          & ~self.occluder_mask(t))

    def occluder_mask(self, t: int) -> np.ndarray:
        return self._keep("occluder", t, lambda: read_mask(self.occluder_files[t], self.height, self.width))

    def _keep(self, kind: str, t: int, read) -> np.ndarray:
        if self.decoded is None:
            return read()
        if kind != "frames" and self.target is not None:  # the targets of a job share one store; frames are shared
            kind = f"{kind}/{self.target}"
        a = self.decoded.get((kind, t))
        if a is None:
            a = read()
            a.flags.writeable = False
            self.decoded[(kind, t)] = a
        return a

    def _point_file(self, t: int) -> np.ndarray:
        return self._keep("points", t, lambda: _read_points(self.points_files[t]))

    def object_points(self, t: int) -> np.ndarray | None:
        """Point cloud of frame t in object coordinates [N, 3], where points/ is stored in the object frame
        (what 3D reconstruction starts from); otherwise None."""
        if self.points_files is None or self.camera is None or self.camera.points_frame != "object":
            return None
        return self._point_file(t)

    def points(self, t: int) -> np.ndarray | None:
        """Full-shape point cloud of frame t in camera coordinates [N, 3], or None."""
        if self.points_files is None or self.camera is None:
            return None
        pts = self._point_file(t)
        if self.camera.points_frame == "object":
            pose = self.camera.poses[t]
            pts = pts @ pose[:3, :3].T + pose[:3, 3]
        return pts

    # -- ground truth (benchmark only) ------------------------------------------------------------
    @property
    def gt_root(self) -> Path:
        return self.root / "gt" if self.target is None else self.root / "gt" / self.target

    def has_ground_truth(self) -> bool:
        return (self.gt_root / "amodal").is_dir() and (self.gt_root / "target_rgb").is_dir()

    def gt_amodal(self, t: int) -> np.ndarray:
        return read_mask(self.gt_root / "amodal" / frame_name(t), self.height, self.width)

    def gt_target_rgb(self, t: int) -> np.ndarray:
        return _read_image(self.gt_root / "target_rgb" / frame_name(t), self.height, self.width)


def _read_points(path: Path) -> np.ndarray:
    import trimesh

    try:
        loaded = trimesh.load(path, file_type="ply")
        pts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)  # no vertices: a Scene
    except Exception as e:  # trimesh raises many kinds
        raise InputError(f"{path}: cannot read point cloud ({type(e).__name__}: {e})") from None
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"{path}: point cloud has no vertices")
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: point cloud holds NaN or infinity")
    return pts


def _read_image(path: Path, height: int | None = None, width: int | None = None) -> np.ndarray:
    check_regular(path, "image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot decode image")
    if height is not None and img.shape[:2] != (height, width):
        raise InputError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, expected {width}x{height} like the first frame")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: Path, height: int | None = None, width: int | None = None) -> np.ndarray:
    """A 0/255 mask as bool [H, W]; any other value is an error (a JPEG-compressed or soft mask is not a mask)."""
    check_regular(path, "mask")
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(f"{path}: cannot decode mask")
    if m.ndim == 3:
        alpha = m[..., -1] if m.shape[2] in (2, 4) else None
        grey = m if alpha is None else m[..., :-1]
        if not (grey == grey[..., :1]).all():
            raise InputError(f"{path}: mask has colour; expected a single-channel 0/255 image")
        m = grey[..., 0]
        # an image editor exports a mask as white pixels, transparent off the mask: read by its grey level alone it
        # would be all target (a run that succeeds with nothing in it)
        if alpha is not None and not ((alpha == 255) | ((alpha > 0) == (m > 0))).all():
            raise InputError(f"{path}: mask's alpha channel says otherwise than its grey level, which is what is "
                             "read; expected a single-channel 0/255 image (save the alpha as one, if it is the mask)")
    if height is not None and m.shape != (height, width):
        raise InputError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, expected {width}x{height} like the frames")
    on = m == 255
    if not (on | (m == 0)).all():  # two comparisons, not a sort: masks are read for every window they are in
        values = np.unique(m)
        bad = values[~np.isin(values, (0, 255))]
        why = ("; a JPEG's compression blurs a mask's edges: save masks as PNG" if path.suffix.lower() in (".jpg", ".jpeg")
               else "; it looks like a 0/1 mask: write it times 255" if set(values.tolist()) <= {0, 1} else "")
        raise InputError(f"{path}: mask is not binary (values {bad[:5].tolist()}... besides 0/255); expected "
                         f"0/255{why}")
    return on


class _VideoReader:
    """The frames of a video.mp4, in any order. Read forwards, it decodes in sequence and keeps the last `keep`
    frames. The first read further back decodes the whole video once more into an unnamed temporary file of raw
    frames (frames x H x W x 3 bytes of disk, gone when the reader is), and every later read comes from there.
    Container seeks are not exact, and decoding from the start again for each step back (what this did before)
    made the shape memory's backward pass quadratic in the clip's length: 5 decodes a frame at 288 frames."""

    def __init__(self, path: Path, keep: int = 32):
        self.path = path
        self.keep = keep
        self._cap = None
        self._next = 0
        self._cache: dict[int, np.ndarray] = {}
        self._spill = None  # the temporary file, once a read went back past the cache
        self._spilled = 0  # frames in it
        self._shape: tuple[int, int, int] | None = None

    def _open(self):
        self._close_capture()
        self._cap = cv2.VideoCapture(str(self.path))
        self._next = 0

    def _close_capture(self):
        if self._cap is not None:
            self._cap.release()
        self._cap = None

    def _decode(self) -> np.ndarray | None:
        """The next frame (None at the end); the frame number it is counts only once it is returned."""
        ok, img = self._cap.read()
        if not ok:
            return None
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if self._shape is None:
            self._shape = rgb.shape
        elif rgb.shape != self._shape:  # raw frames are found by their index: one size for all
            raise InputError(f"{self.path}: frame {self._next} is {rgb.shape[1]}x{rgb.shape[0]}, frame 0 "
                             f"{self._shape[1]}x{self._shape[0]}")
        return rgb

    def read(self, t: int) -> np.ndarray:
        if self._spill is None and t in self._cache:
            return self._cache[t]
        if self._spill is None and self._cap is not None and t < self._next:
            self._spill_all()
        if self._spill is not None:
            return self._from_spill(t)
        if self._cap is None:
            self._open()
        while self._next <= t:
            rgb = self._decode()
            if rgb is None:
                raise InputError(f"{self.path}: cannot decode frame {self._next}")
            self._cache[self._next] = rgb
            self._next += 1
            for old in [k for k in self._cache if k < self._next - self.keep]:
                del self._cache[old]
        return self._cache[t]

    def _spill_all(self) -> None:
        spill = None
        try:
            spill = tempfile.TemporaryFile(prefix="hoi-video-")
            self._open()
            while (rgb := self._decode()) is not None:
                spill.write(rgb.tobytes())
                self._next += 1
        except BaseException as e:
            if spill is not None:
                spill.close()
            self._close_capture()  # the next read starts again from frame 0; the cache still holds
            if isinstance(e, OSError):  # a full disk, most likely: say which video and where
                raise RuntimeError(f"{self.path}: cannot keep a raw copy of its frames (to read it backwards) in "
                                   f"{tempfile.gettempdir()}, at frame {self._next}; set TMPDIR to a disk with "
                                   f"room: {e}") from None
            raise
        self._spill, self._spilled = spill, self._next
        weakref.finalize(self, spill.close)
        self._close_capture()
        self._cache = {}

    def _from_spill(self, t: int) -> np.ndarray:
        if not 0 <= t < self._spilled:
            raise InputError(f"{self.path}: cannot decode frame {t}")
        rgb = np.empty(self._shape, np.uint8)
        self._spill.seek(t * rgb.nbytes)
        self._spill.readinto(memoryview(rgb).cast("B"))
        return rgb


class VideoProbe(NamedTuple):
    frames: int  # as decoded
    height: int  # of the decoded frames: rotated as the video's display rotation says
    width: int
    fps: float
    listed: int  # the frame count the container states (0: none), which a truncated file decodes fewer of
    rotation: int  # the display rotation OpenCV applied, degrees clockwise (0, 90, 180, 270)


def _rotation(cap: cv2.VideoCapture) -> int:
    """The display rotation of an open video (degrees clockwise), which OpenCV applies as it decodes; 0 if none."""
    return int(cap.get(cv2.CAP_PROP_ORIENTATION_META)) % 360


def video_rotation(path: Path) -> int:
    """The same, of a video file (0 where it cannot be opened)."""
    cap = cv2.VideoCapture(str(path))
    try:
        return _rotation(cap) if cap.isOpened() else 0
    finally:
        cap.release()


def input_notes(root: str | os.PathLike) -> list[str]:
    """What to tell a user, before it runs, about how an input directory will be read (hoi run, hoi submit)."""
    root = Path(root)
    check_path_encodes(root)
    video = root / "video.mp4"
    if (root / "frames").is_dir() and video.is_file():
        return [f"{root} has both frames/ and video.mp4; reading frames/, not the video"]
    notes = []
    if video.is_file() and (rotation := video_rotation(video)):
        # a 180-degree turn leaves the size as it was: nothing else would show masks drawn on the stored frames
        notes.append(f"{video} carries a {rotation}° display rotation, which is applied as it is read: its masks "
                     "must be in the orientation it is shown in")
    return notes + _mask_notes(root)


def _mask_notes(root: Path) -> list[str]:
    """Masks that are valid but probably not what the user meant: a target mask empty in every frame, or one that
    covers the occluder too (read as the occluder's there). Anything invalid is load_sequence's to say."""
    try:
        targets = list_targets(root)
    except InputError:
        return []
    notes = []
    for target in targets:
        base = root / "masks" if target.name is None else root / "masks" / target.name
        if not (base / "target").is_dir() or not (base / "occluder").is_dir():
            continue
        target_files, occluder_files = _list_images(base / "target"), _list_images(base / "occluder")
        if len(target_files) != len(occluder_files):  # paired by place, each mask after a gap meets the wrong
            continue  # frame's; the count is load_sequence's to say
        pairs = list(zip(target_files, occluder_files))
        overlapping, most, seen = 0, 0.0, False
        for a, b in pairs:
            tm, om = (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (a, b))
            if tm is None or om is None or tm.shape != om.shape:
                return notes
            tm, om = tm > 0, om > 0  # a 0/1 mask is not empty: load_sequence says what it is
            seen |= bool(tm.any())
            if (both := int((tm & om).sum())):
                overlapping += 1
                most = max(most, both / om.sum())
        if pairs and not seen:
            notes.append(f"{base / 'target'}: empty in every frame; there is no visible target to complete")
        elif overlapping:
            notes.append(f"{base / 'target'} overlaps {base / 'occluder'} in {overlapping} of {len(pairs)} frames (up "
                         f"to {most:.0%} of the occluder): a pixel in both is read as the occluder's, in front of the "
                         "target")
    return notes


def probe_video(path: Path, limits: Limits = DEFAULT_LIMITS) -> VideoProbe:
    """Frame count, size and fps by decoding the whole video once; an undecodable video is an InputError.
    The frame size is checked from the container before the first frame is decoded, the count as it is reached.
    The answer is kept while the file stays as it was: a run opens its input once per target and again to
    reconstruct, and each probe decodes every frame."""
    stat = path.stat() if path.is_file() else None
    return _probe_video(path, None if stat is None else (stat.st_size, stat.st_mtime_ns), limits)


@functools.lru_cache(maxsize=8)
def _probe_video(path: Path, stamp: tuple[int, int] | None, limits: Limits) -> VideoProbe:
    if stamp is not None and stamp[0] == 0:
        raise InputError(f"{path}: an empty file (0 bytes)")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"{path}: cannot open video")
    try:
        fps = cap.get(cv2.CAP_PROP_FPS)
        fps = fps if math.isfinite(fps) and fps > 0 else 30.0
        listed = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        listed = int(listed) if math.isfinite(listed) and listed > 0 else 0
        rotation = _rotation(cap)
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if limits.max_frame_pixels is not None and w * h > limits.max_frame_pixels:
            raise InputError(f"{path}: video frames are {w}x{h} = {w * h} pixels, over the limit of "
                             f"{limits.max_frame_pixels} per frame ({limits.name('max_frame_pixels')} = "
                             f"{limits.max_frame_pixels})")
        n, shape = 0, None
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if shape is None:
                shape = img.shape[:2]
                if limits.max_frame_pixels is not None and shape[0] * shape[1] > limits.max_frame_pixels:
                    raise InputError(f"{path}: video frames are {shape[1]}x{shape[0]}, over the limit of "
                                     f"{limits.max_frame_pixels} pixels ({limits.name('max_frame_pixels')})")
            n += 1
            if limits.max_frames is not None and n > limits.max_frames:
                raise limits.refuse(f"{path}: video of more than", limits.max_frames, "max_frames", " frames")
    finally:
        cap.release()
    if n == 0:
        raise InputError(f"{path}: video has no decodable frames")
    return VideoProbe(n, shape[0], shape[1], float(fps), listed, rotation)


MAX_FPS = 1000.0  # a high-speed camera's; OpenCV's mp4 writer does not open past 65535


def _check_fps(fps, where: Path) -> float:
    if (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0
            or fps > MAX_FPS):
        raise InputError(f"{where}: field 'fps' = {fps!r}; expected a number > 0 and at most {MAX_FPS:g}")
    return float(fps)


# -- several targets in one input -----------------------------------------------------------------
TARGET_KINDS = ("object", "human")
MAX_TARGETS = 16
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_LAYOUT_NAMES = ("target", "occluder")  # masks/target and masks/occluder are the single-target layout's folders


@dataclass(frozen=True)
class Target:
    """One target of an input. name None: the single-target layout's one target (masks/target, masks/occluder)."""

    name: str | None
    prompt: str
    kind: str = "object"


def _prompt_field(value, field_name: str, meta_path: Path, limits: Limits) -> str:
    if value is not None and not isinstance(value, str):
        raise InputError(f"{meta_path}: field '{field_name}' must be text, not {json.dumps(value)[:40]}")
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{meta_path}: field '{field_name}' is missing or empty")
    if limits.max_prompt_chars is not None and len(value) > limits.max_prompt_chars:
        raise limits.refuse(f"{meta_path}: field '{field_name}' of", len(value), "max_prompt_chars", " characters")
    return value.strip()


def _kind_field(value, field_name: str, meta_path: Path) -> str:
    if not isinstance(value, str) or value not in TARGET_KINDS:
        raise InputError(f"{meta_path}: field '{field_name}' = {value!r}; expected 'object' or 'human'")
    return value


def targets_of(meta, meta_path: Path, limits: Limits = DEFAULT_LIMITS) -> list[Target]:
    """The targets meta.json names: its "targets" list, or, without one, the single-target layout's one target
    (its "prompt", and "kind", default "object")."""
    if not isinstance(meta, dict):
        raise InputError(f"{meta_path}: expected a JSON object such as {{\"prompt\": \"a box\", \"fps\": 30}}, "
                         f"not a {type(meta).__name__}")
    if "targets" not in meta:
        return [Target(None, _prompt_field(meta.get("prompt"), "prompt", meta_path, limits),
                       _kind_field(meta.get("kind", "object"), "kind", meta_path))]
    listed = meta["targets"]
    if not isinstance(listed, list) or not listed:
        raise InputError(f"{meta_path}: field 'targets' must be a non-empty list of "
                         "{\"name\": ..., \"prompt\": ..., \"kind\": \"object\"|\"human\"}")
    if len(listed) > MAX_TARGETS:
        raise InputError(f"{meta_path}: field 'targets' lists {len(listed)} targets, over the limit of {MAX_TARGETS}")
    out, seen = [], {}
    for i, entry in enumerate(listed):
        where = f"targets[{i}]"
        if not isinstance(entry, dict):
            raise InputError(f"{meta_path}: field '{where}' must be an object with 'name', 'prompt' and 'kind'")
        unknown = sorted(set(entry) - {"name", "prompt", "kind"})
        if unknown:
            raise InputError(f"{meta_path}: field '{where}' has unknown field(s) {unknown}; expected name, prompt, kind")
        name = entry.get("name")
        if not isinstance(name, str) or not _SAFE_NAME.match(name) or name in _LAYOUT_NAMES:
            raise InputError(f"{meta_path}: field '{where}.name' = {name!r}; expected 1-64 letters, digits, '_', '-' "
                             "or '.', starting with a letter or digit (a folder name), and not 'target' or 'occluder'")
        if name.lower() in seen:  # names that differ only in case are one folder on some file systems
            raise InputError(f"{meta_path}: field '{where}.name' = {name!r} repeats the name of "
                             f"targets[{seen[name.lower()]}]")
        seen[name.lower()] = i
        if "kind" not in entry:
            raise InputError(f"{meta_path}: field '{where}.kind' is missing; expected 'object' or 'human'")
        out.append(Target(name, _prompt_field(entry.get("prompt"), f"{where}.prompt", meta_path, limits),
                          _kind_field(entry["kind"], f"{where}.kind", meta_path)))
    return out


def list_targets(root: str | os.PathLike, limits: Limits = DEFAULT_LIMITS) -> list[Target]:
    """The targets of an input directory, from its meta.json; load_sequence(root, target=t.name) opens each."""
    meta_path = Path(root) / "meta.json"
    if not meta_path.is_file():
        raise InputError(f"{meta_path}: missing (it must hold at least {{\"prompt\": \"...\"}})")
    return targets_of(read_json_file(meta_path, limits), meta_path, limits)


def _choose_target(targets: list[Target], name: str | None, meta_path: Path, masks: bool) -> Target:
    if name is None and (targets[0].name is None or not masks):
        return targets[0]
    for t in targets:
        if name is not None and t.name == name:
            return t
    listed = ", ".join(str(t.name) for t in targets)
    if name is None:
        raise InputError(f"{meta_path}: lists {len(targets)} targets ({listed}); name the one to open")
    raise InputError(f"{meta_path}: no target named {name!r} (it lists {listed})")


def camera_file(target: str | None) -> str:
    """Where a target's camera (intrinsics and the target's per-frame poses) is, relative to the input's root."""
    return "camera.json" if target is None else f"camera/{target}.json"


def _target_body(root: Path, target: str) -> Path | None:
    d, z = root / "body" / target, root / "body" / f"{target}.npz"
    if d.is_dir() and z.exists():
        raise InputError(f"{root / 'body'}: both {target}/ and {target}.npz given; keep one")
    return d if d.is_dir() else z if z.exists() else None


def _check_target_folders(root: Path, targets: list[Target]) -> None:
    """In the multi-target layout every per-target folder or file belongs to a listed target, and nothing of the
    single-target layout is there to be taken for one target's."""
    listed = {t.name for t in targets}
    names = ", ".join(sorted(listed))
    for rel, instead in (("camera.json", "camera/<name>.json"), ("masks/target", "masks/<name>/target"),
                         ("masks/occluder", "masks/<name>/occluder"), ("body.npz", "body/<name>.npz")):
        if (root / rel).exists():
            raise InputError(f"{root / rel}: the single-target layout's, but meta.json lists targets ({names}); "
                             f"each target's goes in {instead}")
    for sub, key in (("masks", lambda p: p.name if p.is_dir() else None),
                     ("points", lambda p: p.name if p.is_dir() else None),
                     ("camera", lambda p: p.stem if p.suffix == ".json" and p.is_file() else None),
                     ("body", lambda p: p.name if p.is_dir() else p.stem if p.suffix == ".npz" else None)):
        d = root / sub
        if not d.is_dir():
            continue
        for p in sorted(d.iterdir()):
            if not p.name.startswith(".") and key(p) not in listed:
                raise InputError(f"{p}: belongs to no target meta.json lists ({names}); expected "
                                 f"{sub}/<name>{'.json' if sub == 'camera' else '/'} for a listed name")



def load_sequence(root: str | os.PathLike, check_masks: bool = True, masks: bool = True,
                  limits: Limits = DEFAULT_LIMITS, target: str | None = None) -> Sequence:
    """Open and validate an input directory; every problem is an InputError naming the file. masks=False: the
    frames and meta.json only (what `hoi segment` reads to make the masks). check_masks: also decode every mask and
    parse every point cloud (what a job's submission does, so that no worker meets bad input late). Every frame's
    size is read from its header, before anything is decoded. `target`: which of the targets meta.json lists
    (list_targets) to open; None in the single-target layout."""
    root = Path(root)
    check_path_encodes(root)  # every file is opened under it, and OpenCV takes UTF-8 names only
    if root.is_file():
        raise InputError(f"{root}: a file, not an input directory"
                         + (" (hoi submit takes a .zip; hoi run an unpacked directory)" if root.suffix == ".zip" else ""))
    if not root.is_dir():
        raise InputError(f"{root}: input directory does not exist")

    meta_path = root / "meta.json"
    if not meta_path.is_file():
        inside = root.name in ("frames", "masks") and (root.parent / "meta.json").is_file()
        raise InputError(f"{meta_path}: missing (it must hold at least {{\"prompt\": \"...\"}})"
                         + (f"; {root} is a folder of the input {root.parent}: give that" if inside else ""))
    meta = read_json_file(meta_path, limits)
    targets = targets_of(meta, meta_path, limits)
    chosen = _choose_target(targets, target, meta_path, masks)
    multi, prompt = chosen.name is not None, chosen.prompt
    name = meta.get("name", root.name)
    if not isinstance(name, str) or len(name) > MAX_NAME_CHARS:
        raise InputError(f"{meta_path}: field 'name' must be a string of at most {MAX_NAME_CHARS} characters")

    frames_dir, video = root / "frames", root / "video.mp4"
    video_reader = probe = None
    if frames_dir.is_dir():
        frame_files = _list_images(frames_dir)
        if not frame_files:
            raise InputError(f"{frames_dir}: no frames (expected 00000.png ..., PNG or JPEG)"
                             + (f"; {video.name} is not read while frames/ is there" if video.is_file() else ""))
        if limits.max_frames is not None and len(frame_files) > limits.max_frames:
            raise limits.refuse(f"{frames_dir}:", len(frame_files), "max_frames", " frames")
        check_image_header(frame_files[0], limits, what="frame")
        first = _read_image(frame_files[0])
        n, (h, w) = len(frame_files), first.shape[:2]
        for f in frame_files[1:]:  # headers only: the workers decode the rest
            check_image_header(f, limits, h, w, what="frame")
        fps = _check_fps(meta.get("fps", 30.0), meta_path)
    elif video.is_file():
        frame_files = None
        probe = probe_video(video, limits)
        n, h, w = probe.frames, probe.height, probe.width
        fps = _check_fps(meta.get("fps", probe.fps), meta_path)
        video_reader = _VideoReader(video)
    else:
        raise InputError(f"{root}: neither frames/ nor video.mp4 found")
    if min(h, w) < MIN_FRAME_SIDE:
        raise InputError(f"{frame_files[0] if frame_files else video}: frames are {w}x{h}; the pipeline needs at "
                         f"least {MIN_FRAME_SIDE} pixels on each side")

    if targets[0].name is not None:
        _check_target_folders(root, targets)
    mask_lists = [[], []]
    for t in targets if masks else ():  # every target's folders are checked, the chosen one's files kept
        for kind in ("target", "occluder"):
            d = root / "masks" / kind if t.name is None else root / "masks" / t.name / kind
            if not d.is_dir():
                raise InputError(f"{d}: missing mask directory" + ("" if (root / "masks").is_dir() else
                                 " (no masks/ at all: `hoi segment` makes them with SAM 2 from a box and a point)"))
            files = _list_images(d)
            if len(files) != n:
                cut = (f" ({video} decoded {n} of the {probe.listed} frames its container lists: a truncated or "
                       "damaged file?)" if probe is not None and probe.listed > n else "")
                raise InputError(f"{d}: {len(files)} masks for {n} frames; frames and masks must pair up{cut}")
            if frame_files is not None:
                for f, m in zip(frame_files, files):
                    if f.stem != m.stem:
                        raise InputError(f"{m}: does not pair with frame {f.name} (names must match)")
            if t is chosen:
                mask_lists[kind == "occluder"] = files
    if check_masks:
        try:
            for files in mask_lists:
                for f in files:
                    if f.is_file():
                        check_image_header(f, limits, h, w, what="mask")
                    read_mask(f, h, w)
        except InputError as e:
            if probe is None or probe.rotation not in (90, 270):
                raise
            raise InputError(f"{e}; {video} carries a {probe.rotation}° display rotation, which OpenCV applies as it "
                             f"decodes, so the masks must be {w}x{h} as the video is shown, not {h}x{w} as it is "
                             "stored (rotate them, or take the rotation off the video)") from None

    camera = None
    cam_path = root / camera_file(chosen.name)
    if cam_path.is_file():
        camera = read_camera(cam_path, n, limits)
    points_files = None
    pdir = root / "points" if not multi else root / "points" / chosen.name
    if pdir.is_dir():
        points_files = list_plys(pdir)
        if len(points_files) != n:
            raise InputError(f"{pdir}: {len(points_files)} point clouds for {n} frames")
        if camera is None:
            raise InputError(f"{pdir}: point clouds given without {camera_file(chosen.name)} to project them")
        if check_masks:
            for p in points_files:
                _read_points(p)

    from .body import find_body, load_body

    body_path = find_body(root) if not multi else _target_body(root, chosen.name)
    body = None if body_path is None else load_body(body_path, n, check_all=check_masks)

    return Sequence(
        root=root, name=name if not multi else f"{name}/{chosen.name}", n_frames=n, height=h, width=w,
        prompt=prompt, fps=fps, camera=camera, frame_files=frame_files, target_files=mask_lists[0],
        occluder_files=mask_lists[1], points_files=points_files, body=body, _video=video_reader,
        target=chosen.name, kind=chosen.kind,
    )


def describe_sequence(seq: Sequence) -> dict:
    """What validating a frames/ sequence found, as JSON: a worker that holds only some of its files (a chunk and
    its halo) reopens it with `open_described` without validating, or reading, the rest again."""
    if seq.frame_files is None:
        raise ValueError("describe_sequence needs frames/, not video.mp4 (see frames_from_video)")
    if seq.body is not None and seq.body.files is not None:
        raise ValueError("describe_sequence needs body.npz, not body/ PLYs (see body.body_to_npz)")
    rel = lambda files: None if files is None else [p.relative_to(seq.root).as_posix() for p in files]
    return {"name": seq.name, "n_frames": seq.n_frames, "height": seq.height, "width": seq.width,
            "prompt": seq.prompt, "fps": seq.fps, "camera": seq.camera is not None,
            "frames": rel(seq.frame_files), "target": rel(seq.target_files), "occluder": rel(seq.occluder_files),
            "points": rel(seq.points_files), "target_name": seq.target, "kind": seq.kind,
            "body": None if seq.body is None else seq.body.source.relative_to(seq.root).as_posix()}


def open_described(root: str | os.PathLike, desc: dict, decoded: MutableMapping | None = None) -> Sequence:
    root = Path(root)
    paths = lambda names: None if names is None else [root / n for n in names]
    camera = read_camera(root / camera_file(desc.get("target_name")), desc["n_frames"]) if desc["camera"] else None
    body = None
    if desc.get("body"):
        from .body import load_body

        body = load_body(root / desc["body"], desc["n_frames"], check_all=False)
    return Sequence(root=root, name=desc["name"], n_frames=desc["n_frames"], height=desc["height"],
                    width=desc["width"], prompt=desc["prompt"], fps=desc["fps"], camera=camera,
                    frame_files=paths(desc["frames"]), target_files=paths(desc["target"]),
                    occluder_files=paths(desc["occluder"]), points_files=paths(desc["points"]), decoded=decoded,
                    target=desc.get("target_name"), kind=desc.get("kind", "object"), body=body)


def frames_from_video(seq: Sequence) -> None:
    """Decode video.mp4 of a sequence into frames/*.png next to it (lossless, so the frames are the ones `hoi run`
    decodes) and switch the sequence to them; the video is removed. Workers then fetch single frames."""
    out = seq.root / "frames"
    out.mkdir(exist_ok=True)
    files = []
    for t in range(seq.n_frames):
        files.append(out / seq.target_files[t].with_suffix(".png").name)
        files[-1].write_bytes(encode_png(seq.frame(t)))
    (seq.root / "video.mp4").unlink()
    seq.frame_files, seq._video = files, None


def read_camera(path: Path, n: int | None, limits: Limits = DEFAULT_LIMITS) -> Camera:
    """camera.json: K and one pose per frame (n of them; None: as many as it holds, at least one)."""
    cam = read_json_file(path, limits)
    expected = '{"K": 3x3, "poses": [T x 4x4]}'
    if not isinstance(cam, dict):
        raise InputError(f"{path}: a JSON {type(cam).__name__}, expected an object {expected}")
    missing = [k for k in ("K", "poses") if k not in cam]
    if missing:
        raise InputError(f"{path}: no field {' or '.join(repr(k) for k in missing)}; expected {expected}")
    try:
        K = np.asarray(cam["K"], dtype=np.float64)
        poses = np.asarray(cam["poses"], dtype=np.float64)
    except (TypeError, ValueError) as e:  # ragged or not numbers
        raise InputError(f"{path}: expected {expected}, numbers only ({e})") from None
    if K.shape != (3, 3):
        raise InputError(f"{path}: field 'K' has shape {K.shape}, expected 3x3")
    if n is None and len(poses) == 0:
        raise InputError(f"{path}: field 'poses' is empty; expected one 4x4 pose per frame")
    if poses.shape != (len(poses) if n is None else n, 4, 4):
        raise InputError(f"{path}: field 'poses' has shape {poses.shape}, expected ({n or 'T'}, 4, 4)")
    if not np.isfinite(K).all():
        raise InputError(f"{path}: field 'K' holds NaN or infinity")
    if not np.isfinite(poses).all():
        bad = int(np.nonzero(~np.isfinite(poses).reshape(len(poses), -1).all(1))[0][0])
        raise InputError(f"{path}: field 'poses' holds NaN or infinity (pose {bad})")
    if np.linalg.cond(K) > 1e12:
        raise InputError(f"{path}: field 'K' is not invertible")
    if np.abs(K[2] - [0, 0, 1]).max() > 1e-9:  # a pinhole camera's; another last row was read as if it were this
        raise InputError(f"{path}: field 'K' has the last row {K[2].tolist()}; a camera matrix's is [0, 0, 1]")
    # a pose maps object to camera: [R | t] over [0 0 0 1], R invertible (an all-zero pose put every point at the
    # camera's centre, and no error said so)
    affine = np.abs(poses[:, 3] - [0, 0, 0, 1]).max(1) < 1e-6
    invertible = np.linalg.cond(poses[:, :3, :3]) < 1e12
    if not (affine & invertible).all():
        bad = int(np.nonzero(~(affine & invertible))[0][0])
        raise InputError(f"{path}: field 'poses': pose {bad} is not a camera-from-object transform "
                         f"({'its last row is not 0 0 0 1' if not affine[bad] else 'its 3x3 part is not invertible'})")
    frame = cam.get("points_frame", "object")
    if frame not in ("object", "camera"):
        raise InputError(f"{path}: field 'points_frame' must be 'object' or 'camera', not {frame!r}")
    return Camera(K=K, poses=poses, points_frame=frame)


# ------------------------------------------------------------------------------------------------
# Output
# ------------------------------------------------------------------------------------------------
def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of an RGB(A) uint8 or bool mask image; deterministic for equal input."""
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def output_dirs(target: str | None) -> tuple[str, str, str]:
    """Where a target's completed frames, M_union and M_occlusion go in an output directory; its preview is the
    completed folder's name + .mp4 (completed.mp4, or completed/<name>.mp4 with several targets)."""
    if target is None:
        return "completed", "masks/amodal", "masks/occlusion"
    return f"completed/{target}", f"masks/{target}/amodal", f"masks/{target}/occlusion"


# the files a run (hoi run, --reconstruct, a fetched job) writes at the top of its output directory, and in a target's
# splat/<name>/; under completed/ and masks/ it writes frames (.png), previews (.mp4) and, in the service's layout,
# their archives (.tar). Anything else was put there by someone else (a render beside the splat, notes), and
# replacing the directory would lose it
OUTPUT_NAMES = frozenset({"manifest.json", "completed.mp4", "object.ply", "object.splat", "turntable.mp4",
                          "reconstruction.json", "avatar.npz", "avatar.ply", "avatar.splat", "avatar.mp4",
                          "completed.tar", "masks.tar"})


def _written_by_a_run(path: Path) -> bool:
    """Whether a file at `path` (relative to an output directory) is one a run writes."""
    top = path.parts[0]
    if len(path.parts) == 1:
        return top in OUTPUT_NAMES
    if top in ("completed", "masks"):
        return path.suffix in (".png", ".mp4", ".tar")
    return top == "splat" and len(path.parts) == 3 and path.name in OUTPUT_NAMES


def _litter(name: str) -> bool:
    """A file a file browser leaves in any folder it shows (macOS's .DS_Store and ._ files, KDE's .directory): no
    reason to refuse an output directory. Other hidden entries (a .git, a .ssh) are someone's, and count."""
    return name in (".DS_Store", ".localized", ".directory") or name.startswith("._")


def _not_written_by_a_run(out: Path) -> list[str]:
    """The files and folders under an earlier output that no run writes (file browsers' litter aside)."""
    found = []
    for folder, dirs, files in os.walk(out):
        here = Path(folder).relative_to(out)
        # a hidden folder is listed as itself, not walked: a .git's thousands of files say nothing more
        found += [(here / d).as_posix() + "/" for d in sorted(dirs) if d.startswith(".")]
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        found += [(here / f).as_posix() for f in sorted(files) if not _litter(f) and not _written_by_a_run(here / f)]
    return found


def check_path_encodes(path: Path) -> None:
    """OpenCV takes file names as UTF-8: a name that is not (bytes a shell passed through, or an old zip's Latin-1)
    crashed its video writer, and its image reader, with a segmentation fault."""
    try:
        os.fspath(path).encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(f"{os.fsdecode(path)!a}: the name is not valid UTF-8; name the file or folder in UTF-8") \
            from None


def written_through(path: Path) -> bool:
    """Whether `written` writes `path` itself, not beside it: a link, or anything but a new or regular file
    (/dev/stdout, a shell's >(...)), which a rename would replace."""
    return path.is_symlink() or (path.exists() and not path.is_file())


@contextlib.contextmanager
def written(path: Path):
    """A file that appears whole or not at all: the block writes the path it is given (beside `path`), which takes
    the place of `path` when the block ends; on an error it is removed, and a write that failed (a full disk) names
    `path`. Anything but a new or regular file (a link, /dev/stdout, a shell's >(...)) is written through, as it is."""
    path = Path(path)
    if written_through(path):
        yield path
        return
    # this process's own name (two writers of one file don't share it), short enough for any file name's limit, with
    # the same extension (OpenCV's writer goes by it)
    part = path.with_name(f".{path.stem[:64]}.{os.getpid()}.part{path.suffix[:16]}")
    try:
        yield part
        os.replace(part, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            part.unlink(missing_ok=True)
        if isinstance(e, OSError):  # named as the file asked for: "[Errno 28] No space left on device" named none
            raise OSError(f"{path}: {e.strerror}" if e.filename is None and e.strerror else
                          str(e).replace(str(part), str(path))) from None
        raise


def check_video(path: Path, frames: int) -> None:
    """An mp4 the writer says nothing about: OpenCV's VideoWriter drops what it cannot write (a full disk) and
    leaves a file no player opens. Read back, it must hold every frame."""
    cap = cv2.VideoCapture(str(path))
    try:
        found = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    if found < frames:
        raise OSError(f"{path}: the video was not written whole ({found} of {frames} frames readable; a full disk?)")


def _is_mount(d: Path) -> bool:
    """os.path.ismount compares devices, so it misses the bind mount of a folder of the same file system (`docker run
    -v ./out:/out`); Linux lists every mount point in /proc/self/mountinfo (its fifth field, octal-escaped)."""
    if os.path.ismount(d):
        return True
    try:
        lines = Path("/proc/self/mountinfo").read_text().splitlines()
    except OSError:  # not Linux
        return False

    def unescaped(field: str) -> str:
        return re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), field)

    real = os.path.realpath(d)
    return any(len(f) > 4 and unescaped(f[4]) == real for f in (line.split() for line in lines))


def check_replaceable(out: Path, what: str) -> None:
    """What put_in_place needs of the `what` (a folder) it replaces whole: not a link or a file, and, where it
    exists, neither a mount point nor the current directory or one that holds it (neither can be renamed aside)."""
    if out.is_symlink():
        raise InputError(f"{out}: a symbolic link; name the directory it points to, or a new one")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file, not {'an' if what[0] in 'aeiou' else 'a'} {what}")
    if out.is_dir() and _is_mount(out):
        raise InputError(f"{out}: a mount point (a container's volume?), which the {what} cannot replace as it "
                         f"replaces its folder whole; name a folder inside it, e.g. {out / 'out'}")
    cwd = Path.cwd()
    if out.resolve() in (cwd, *cwd.parents):
        raise InputError(f"{out}: the current directory or one that holds it, which the {what} cannot replace as "
                         "it replaces its folder whole; name a folder inside it")


def check_output_dir(out: Path, source: str | os.PathLike | None = None) -> None:
    """An output directory is replaced whole, so it may only be new, empty (file browsers' litter aside), or an
    earlier output (its manifest.json) holding only what a run writes: never a file, a link, a folder of other things,
    the input or a folder that holds it, nor a folder that cannot be replaced (a mount point, the current one)."""
    check_path_encodes(out)
    below = next((d for d in out.parents if d.exists() and not d.is_dir()), None)
    if below is not None:
        raise InputError(f"{out}: {below} is a file, not a folder to hold the output")
    check_replaceable(out, "output directory")
    if source is not None:
        src, dst = Path(source).resolve(), out.resolve()
        if dst == src or dst in src.parents:
            raise InputError(f"{out}: holds the input {source}; writing the output there would replace it")
    # another run writing `out` now is refused here too, before the work (a job's, hours long), not only when
    # staging (which `hoi submit --wait` does at the end)
    busy = next(((d, pid) for d, state, pid in _stages(out) if state == "live"), None) if out.parent.is_dir() else None
    if busy is not None:
        raise InputError(_being_written(out, *busy))
    # the output is staged beside OUT (put_in_place renames it): tried now, not after the work (a job's, hours
    # long), by making a folder where the first one would go; permissions alone do not say (root, a read-only mount)
    holder = next((d for d in out.absolute().parents if d.exists()), Path(out.absolute().anchor))
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".hoi-probe-", dir=holder))
    except OSError as e:
        raise InputError(_cannot_stage(out, holder, e.strerror or type(e).__name__)) from None
    if not out.is_dir():
        return
    names = sorted(p.name for p in out.iterdir() if not _litter(p.name))
    if names and not is_run_output(out):
        raise InputError(f"{out}: not empty and not an earlier output (it has no manifest.json of a run's); the "
                         "output replaces its directory whole, so name a new or empty one")
    others = _not_written_by_a_run(out) if names else []
    if others:
        listed = ", ".join(others[:5]) + (f" and {len(others) - 5} more" if len(others) > 5 else "")
        raise InputError(f"{out}: an earlier output, but it also holds {listed}, which no run writes; the output "
                         "replaces its directory whole, so move what is yours out or name another output directory")


def _cannot_stage(out: Path, where: Path, why: str) -> str:
    return (f"{where}: cannot write there ({why}); a run stages its output beside {out.name} and puts it in place at "
            "the end, so the folder that holds it must be writable")


def run_manifest(out: Path) -> dict | None:
    """out/manifest.json if it is a run's: a JSON object whose status is one a run or a job writes; else None. A web
    app's or a package's manifest.json is common, and taking it for ours would replace the folder that holds it."""
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    # a job's states too: the service client fetches a job's manifest whatever its state
    if isinstance(manifest, dict) and manifest.get("status") in ("queued", "running", "succeeded", "failed",
                                                                 "cancelled"):
        return manifest
    return None


def is_run_output(out: Path, *statuses: str) -> bool:
    """Whether out/manifest.json is a run's (run_manifest), and, given `statuses`, has one of them."""
    manifest = run_manifest(out)
    return manifest is not None and (not statuses or manifest["status"] in statuses)


def _stage_prefix(out: Path) -> str:
    """Where a run onto `out` stages: beside it, named for this host and (after it) this process. A long name is cut
    and told apart by a hash of it: the staging name, with a process id, mkdtemp's random part and "-replaced" after
    it, must fit in the 255 bytes a file system allows a name, wherever OUT's own name does."""
    name = out.name
    if len(name.encode()) > 120:
        name = name.encode()[:80].decode(errors="ignore") + "~" + hashlib.sha1(out.name.encode()).hexdigest()[:12]
    return f".{name}.partial-{socket.gethostname()}-"


def _owner() -> str:
    """This process as its staging directories' names carry it: its id and, where /proc says, its start time, so
    that a later process given the same id (a container's small ids come round again) is not taken for it."""
    start = _start_time(os.getpid())
    return f"{os.getpid()}" if start is None else f"{os.getpid()}.{start}"


def _start_time(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]  # field 22, after the name
    except (OSError, IndexError):
        return None


def _stages(out: Path):
    """This host's staging directories for `out`, each with its state and its process id. The state is "mine"
    (this process's), "live" (another live process's, or another user's) or "gone" (its process is). Another host's
    (or container's) processes cannot be seen from here, so its name carries its host's name too."""
    prefix = _stage_prefix(out)
    for d in out.parent.glob(glob.escape(prefix) + "*"):
        pid, _, start = d.name[len(prefix):].split("-", 1)[0].partition(".")
        if not pid.isdecimal():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            yield d, "gone", pid
            continue
        except PermissionError:  # another user's live process
            pass
        except OverflowError:  # no such process id at all
            continue
        if int(pid) == os.getpid():
            yield d, "mine", pid
        else:
            yield d, "gone" if start and _start_time(int(pid)) not in (start, None) else "live", pid


def _remove_orphaned_stages(out: Path) -> list[tuple[Path, str]]:
    """The staging directories of earlier runs onto `out` whose process is gone: a run killed outright (SIGKILL, a
    crash in native code) cannot remove its own. Returns those of other live runs, which are left alone, with
    their process ids."""
    live = []
    for d, state, pid in _stages(out):
        if state == "live":
            live.append((d, pid))
        elif state == "gone":
            if d.name.endswith("-replaced") and not out.exists():  # killed between put_in_place's two renames
                os.replace(d, out)
            else:
                shutil.rmtree(d, ignore_errors=True)
    return live


def _being_written(out: Path, stage: Path, pid: str) -> str:
    return (f"{out}: another run (process {pid}) is writing it now, staging beside it in {stage.name}; wait for it "
            "to end, or give another output folder")


def staging_dir(out: Path) -> Path:
    """A new staging directory for `out`, beside it (the same file system: put_in_place renames it), with the mode
    `out` has (or a new folder's), not mkdtemp's owner-only one: a group's shared results folder stays shared."""
    # `out` is known before its stage exists, and the stage by name as soon as it does: remove_staged finds one that
    # an interrupt leaves in between
    _staging_onto.add(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f"{_stage_prefix(out)}{_owner()}-", dir=out.parent))
    except OSError as e:  # not permitted, a read-only file system, a folder (/proc) that holds no new ones
        _staging_onto.discard(out)
        raise InputError(_cannot_stage(out, out.parent, e.strerror or type(e).__name__)) from None
    _staged.add(stage)
    # the orphans go; another live run onto `out` is looked for once this one's stage exists, so of two that start
    # together neither goes on: each would write all its frames, and the last to finish would replace the other's
    try:
        others = _remove_orphaned_stages(out)
    except BaseException:
        os.rmdir(stage)
        raise
    if others:
        os.rmdir(stage)
        _staged.discard(stage)
        _staging_onto.discard(out)
        raise InputError(_being_written(out, *others[0]))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(stage, (out.stat().st_mode & 0o7777 if out.is_dir() else 0o777 & ~umask) | 0o700)
    _staging_onto.discard(out)
    return stage


_signalled = False  # a SIGINT or SIGTERM came (hoi run's handler): the run must not put its output in place


def interrupted(signum, frame):
    """hoi run's SIGINT and SIGTERM handler: unwinds as Ctrl-C does, and is remembered, so that a run whose
    KeyboardInterrupt a library swallowed still leaves OUT as it was."""
    global _signalled
    _signalled = True
    raise KeyboardInterrupt


def put_in_place(stage: Path, out: Path) -> None:
    """Put the staging directory `stage` in place of `out`. The earlier output is renamed aside, not deleted first:
    an interrupt while thousands of its PNGs go would leave neither it nor this one. An interrupt between the two
    renames puts it back. Aside, it is named as a staging directory of this process, so a later run removes it if
    this one is killed before it goes."""
    if _signalled:
        raise KeyboardInterrupt
    aside = stage.with_name(stage.name + "-replaced")
    try:
        if out.exists():
            os.replace(out, aside)
        os.replace(stage, out)
    except BaseException:
        if aside.is_dir() and not out.exists():
            os.replace(aside, out)
        raise
    _staged.discard(stage)  # in place: no longer this process's to remove
    shutil.rmtree(aside, ignore_errors=True)


_staged: set[Path] = set()  # this process's staging directories not yet in place or removed
_staging_onto: set[Path] = set()  # the outputs this process has made a staging directory for


def remove_staged() -> None:
    """Remove what this process staged and did not put in place: an interrupt (Ctrl-C, SIGTERM) that lands between
    a writer's creation and its `with` block leaves no context to clean up after it, and one that lands inside
    staging_dir as mkdtemp returns leaves no name for its directory: that one is found by this process's prefix
    beside the output it was for (a SIGTERM as the stage appeared left one, once in a CI run). A stage's "-replaced"
    aside, which may hold an earlier output, is left to the next run's sweep, which puts it back."""
    for stage in list(_staged):
        shutil.rmtree(stage, ignore_errors=True)
        _staged.discard(stage)
    for out in list(_staging_onto):
        mine = f"{_stage_prefix(out)}{_owner()}-"
        try:
            found = [d for d in out.parent.iterdir() if d.name.startswith(mine) and not d.name.endswith("-replaced")]
        except OSError:
            continue
        for d in found:
            shutil.rmtree(d, ignore_errors=True)


class OutputWriter:
    """Writes an output directory atomically: everything goes to a staging directory that replaces `out`
    only when the run finished. Used as a context manager around the run, from the stage's first moment:
    - an error leaves `out/manifest.json` saying why (its `manifest` with status "failed"), and nothing else, or
      an earlier output that succeeded as it was (and a note on the error saying so);
    - an interrupt (Ctrl-C, SIGTERM) removes the staging directory and leaves `out` as it was;
    - `finish` writes `manifest`, lets `then` add to the staging directory (the 3D reconstruction: an interrupt
      there, too, leaves `out` as it was), and puts the staging directory in place of `out`."""

    def __init__(self, out: str | os.PathLike, targets: list[str] | None = None,
                 source: str | os.PathLike | None = None):
        """targets: the names of an input's several targets, each written under its own name; None: one target.
        source: the input directory, which `out` must not be or hold."""
        self.out = Path(out)
        check_output_dir(self.out, source)
        self.targets = [None] if targets is None else list(targets)
        self.started = time.time()
        # the input as an absolute path: `hoi view` reads its frames from wherever it is started
        self.manifest: dict = {"status": "running",
                               **({"input": str(Path(source).resolve())} if source is not None else {})}
        self.stage = None
        try:
            self.stage = staging_dir(self.out)  # known to remove_staged from its first moment
            for target in self.targets:
                for d in output_dirs(target):
                    (self.stage / d).mkdir(parents=True)
        except BaseException:
            self.discard()
            raise

    def __enter__(self) -> "OutputWriter":
        return self

    def __exit__(self, kind, error, traceback) -> bool:
        if kind is not None and issubclass(kind, Exception):
            self.manifest.update(status="failed", error=f"{kind.__name__}: {error}", wall_seconds=self.seconds())
            if not self.fail():
                add_note(error, f"{self.out}: the earlier output there is kept as it was")
        else:  # an interrupt, or a run that left without finishing: nothing half-written stays
            self.discard()
        return False

    def seconds(self) -> float:
        return round(time.time() - self.started, 3)

    def write_frame(self, t: int, completed_rgba: np.ndarray, amodal: np.ndarray, occlusion: np.ndarray,
                    target: str | None = None) -> None:
        name = frame_name(t)
        completed, amodal_dir, occlusion_dir = output_dirs(target)
        (self.stage / completed / name).write_bytes(encode_png(completed_rgba))
        (self.stage / amodal_dir / name).write_bytes(encode_png(amodal))
        (self.stage / occlusion_dir / name).write_bytes(encode_png(occlusion))

    def finish(self, fps: float, then: Callable[[Path], None] | None = None) -> Path:
        for target in self.targets:
            completed = self.stage / output_dirs(target)[0]
            # completed/<name>.mp4: not with_suffix, which would make box.1 and box.2 both box.mp4
            write_preview(completed, len(list(completed.glob("*.png"))), completed.parent / f"{completed.name}.mp4",
                          fps)
        (self.stage / "manifest.json").write_text(json.dumps(self.manifest, indent=2))
        if then is not None:
            then(self.stage)
        put_in_place(self.stage, self.out)
        return self.out

    def discard(self) -> None:
        """An interrupted run: the staging directory goes (if finish has not put it in place), `out` stays as it was."""
        if self.stage is not None:
            shutil.rmtree(self.stage, ignore_errors=True)
            _staged.discard(self.stage)

    def fail(self) -> bool:
        """Leave the failed manifest in `out`, unless `out` holds an earlier output that succeeded: bad input found
        mid-run (a mask that does not decode) must not cost a user the last good result. Returns whether it did."""
        self.discard()
        if is_run_output(self.out, "succeeded"):
            return False
        if self.out.exists():
            shutil.rmtree(self.out)
        self.out.mkdir(parents=True)
        (self.out / "manifest.json").write_text(json.dumps(self.manifest, indent=2))
        return True


def add_note(error: BaseException, note: str) -> None:
    """BaseException.add_note where there is none (Python 3.10): the CLI prints an error's notes after it."""
    error.__notes__ = [*getattr(error, "__notes__", []), note]


def preview_frame(rgba: np.ndarray) -> np.ndarray:
    """RGBA over a grey checkerboard, as BGR for the video writer; padded to even sides (the mp4v writer drops an odd
    size's last row or column)."""
    if rgba.shape[0] % 2 or rgba.shape[1] % 2:
        rgba = np.pad(rgba, ((0, rgba.shape[0] % 2), (0, rgba.shape[1] % 2), (0, 0)), mode="edge")
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    rgb = rgba[..., :3].astype(np.float32) * a + _checkerboard(*rgba.shape[:2]) * (1 - a)
    return cv2.cvtColor(rgb.astype(np.uint8), cv2.COLOR_RGB2BGR)


@functools.lru_cache(maxsize=4)
def _checkerboard(h: int, w: int) -> np.ndarray:
    """preview_frame's grey board of 16-px squares, float32 [h, w, 1]: made once per size, not per frame (it was
    half of the preview's time)."""
    board = np.where((np.arange(h)[:, None] // 16 + np.arange(w)[None, :] // 16) % 2 == 0, 96, 160)
    board = board.astype(np.float32)[..., None]
    board.flags.writeable = False  # shared by every frame of that size
    return board


def read_completed(completed: Path, t: int) -> np.ndarray:
    """Frame t of an output's completed/ (RGBA uint8: the completed target, alpha its amodal mask), what the 3D
    reconstruction trains on; a missing or unreadable PNG is an error naming it."""
    path = Path(completed) / frame_name(t)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3 or img.shape[2] != 4:
        raise ValueError(f"{path}: missing, unreadable or not RGBA (a completed frame of hoi run's output)")
    return cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)


def write_preview(completed: Path, n_frames: int, path: Path, fps: float) -> None:
    """Stream the completed frames 0 .. n_frames - 1 of a completed/ directory into an mp4 (mp4v, which every OpenCV
    build can write)."""
    writer = None
    try:  # released however it ends: an open writer holds the file and its encoder
        for t in range(n_frames):
            frame = preview_frame(read_completed(completed, t))
            if writer is None:
                h, w = frame.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                if not writer.isOpened():  # it would take every frame and write nothing
                    raise OSError(f"{path}: OpenCV's mp4v writer did not open ({w}x{h} at {fps:g} frames/s)")
            writer.write(frame)
    finally:
        if writer is not None:
            writer.release()
    if writer is not None:
        check_video(path, n_frames)
