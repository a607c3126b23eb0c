"""A memory of the whole target over the whole clip: where each hidden point of frame t was last seen, and how it
looked then.

The window of ±n frames sees a hidden part only if the occluder moves off it within n frames. A hand that holds an
object moves with it, so the part under the hand stays hidden for dozens of frames and no neighbour in the window
ever saw it. The memory looks further, in two passes over the clip, one forwards and one backwards. Each pass carries
a map of the target, in the current frame's own coordinates (over a box around the target and the occluder, which may
reach past the frame's edges so that parts leaving the frame are kept), from frame to frame along the target layer's
pair motion, and updates it with what the
frame sees: at a point the frame observes (not under its occluder), the old evidence fades (by `forget` a frame) and
the new counts in; at a point under the occluder the old evidence is kept as it was. So a visible part follows the
target as it moves and deforms, and a hidden part keeps the shape and colour it had when it was last in view, however
long ago that was. Each frame's evidence is weighted by how well its visible mask lines up with the map (IoU², as
the window's vote weights its neighbours), so a frame whose motion went astray hardly counts. For frame t, the two
passes' evidence is added: the last sighting before t and the first after it.

The result is kept only where it is used, over the box of frame t's grown occluder: the shape (the memory's
M_projected, where no points/ exist), whether any frame observed the point at all (where none did, a shape prior
decides: occlusion.boundary_fill) and the colour (for hidden points that no neighbour of the window saw), a few
KB a frame compressed. A job-level step: it reads every frame's masks and colours, holds one canvas per pass and the
per-frame results, and depends on the whole clip and nothing else, so every chunk of a job sees the same memory and
the output does not depend on the chunking.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from .btf_warping import PairMotion, bbox, dilate

# what pack() writes, stored by a job's memory stage and read by its masking and inpainting workers: a new meaning of
# the packed bytes gets a new number, so that a worker of another version refuses it instead of misreading it
# (format 2: the shape channel says never observed / background / target; format 1 was a bool)
FORMAT = 2
MIN_SHARE = 0.5  # a point is target when at least this weighted share of the evidence there saw target
FORGET = 0.3  # share of the old evidence that a new observation of a point replaces


@dataclass
class ShapeMemory:
    """Per frame t: the box (y0, y1, x0, x1) of the grown occluder over which the memory is kept, and, packed, the
    remembered shape (bool) and colour (RGB, with whether any frame saw the target there) over that box, inside the
    grown occluder only (what frame t may not show; zero elsewhere)."""

    boxes: np.ndarray  # int64 [T, 4]; y0 == y1 where nothing is kept
    packed: list[bytes]  # zlib of [h, w, 5] uint8: shape (0 never observed, 1 background, 2 target), R, G, B, has_colour
    # the last frame unpacked: occlusion identification and completion each read frame t's memory in turn
    _last: tuple = field(default=(None, None), repr=False, compare=False)

    def select(self, frames: range) -> "ShapeMemory":
        """The same memory keeping only `frames` (what one chunk of a job reads)."""
        boxes = np.zeros_like(self.boxes)
        boxes[frames.start:frames.stop] = self.boxes[frames.start:frames.stop]
        return ShapeMemory(boxes, [p if t in frames else b"" for t, p in enumerate(self.packed)])

    def pack(self) -> dict[str, np.ndarray]:
        sizes = np.array([len(p) for p in self.packed], np.int64)
        return {"format": np.array(FORMAT), "boxes": self.boxes, "sizes": sizes,
                "data": np.frombuffer(b"".join(self.packed), np.uint8) if self.packed else np.zeros(0, np.uint8)}

    @classmethod
    def unpack(cls, a: dict[str, np.ndarray]) -> "ShapeMemory":
        made = int(a["format"]) if "format" in a else 1  # format 1 had no number
        if made != FORMAT:
            raise ValueError(f"shape memory of format {made}, this code reads format {FORMAT}: it was made by "
                             "another version of hoi (a job whose workers run different versions)")
        data, ends = a["data"].tobytes(), np.cumsum(a["sizes"])
        return cls(np.asarray(a["boxes"], np.int64),
                   [data[e - s:e] for s, e in zip(a["sizes"].tolist(), ends.tolist())])

    def project(self, t: int, roi: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(shape bool [h, w], observed bool [h, w], colour uint8 [h, w, 3], has_colour bool [h, w]) of frame t over
        roi = (y0, y1, x0, x1): nothing outside the kept box. Observed: some frame saw the point, as target or as
        background."""
        y0, y1, x0, x1 = roi
        shape = np.zeros((y1 - y0, x1 - x0), bool)
        observed = np.zeros_like(shape)
        colour = np.zeros((y1 - y0, x1 - x0, 3), np.uint8)
        has = np.zeros((y1 - y0, x1 - x0), bool)
        b0, b1, c0, c1 = self.boxes[t].tolist()
        iy0, iy1, ix0, ix1 = max(y0, b0), min(y1, b1), max(x0, c0), min(x1, c1)
        if iy0 >= iy1 or ix0 >= ix1:
            return shape, observed, colour, has
        last, kept = self._last  # read once: two threads may share the memory
        if last != t:
            kept = np.frombuffer(zlib.decompress(self.packed[t]), np.uint8).reshape(b1 - b0, c1 - c0, 5)
            self._last = (t, kept)
        src = kept[iy0 - b0:iy1 - b0, ix0 - c0:ix1 - c0]
        dst = np.s_[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
        shape[dst], observed[dst] = src[..., 0] > 1, src[..., 0] > 0
        colour[dst], has[dst] = src[..., 1:4], src[..., 4] > 0
        return shape, observed, colour, has


class _Pass:
    """One direction's map of the target, in the current frame's coordinates, over a box around the target and its
    occluder (where the target is, and all the memory is ever read). Past the frame's edges the box may reach out by
    `pad`, so that parts of the target leaving the frame are kept. Points outside the box are forgotten: what is
    there is background, and keeping it would cost a full-frame warp of five channels at every frame."""

    def __init__(self, size: tuple[int, int], pad: tuple[int, int], margin: int, with_colour: bool):
        self.size, self.pad, self.margin, self.with_colour = size, pad, margin, with_colour
        self.box: tuple[int, int, int, int] | None = None  # (y0, y1, x0, x1), frame coordinates

    def region(self, seen_now: np.ndarray) -> tuple[int, int, int, int] | None:
        """The box for a frame whose target and occluder are seen_now (bool [H, W]): their box grown by the margin,
        and on to the padded canvas's edge where it meets the frame's (the target may go on past it)."""
        b = bbox(seen_now)
        if b is None:
            return self.box
        (H, W), (py, px), m = self.size, self.pad, self.margin
        y0, y1, x0, x1 = b[0] - m, b[1] + m, b[2] - m, b[3] + m
        return (-py if y0 <= 0 else y0, H + py if y1 >= H else y1, -px if x0 <= 0 else x0, W + px if x1 >= W else x1)

    def move(self, back: PairMotion | None, box: tuple[int, int, int, int]) -> None:
        """Carry the map into the next frame, over its box: `back` maps the next frame's pixels to the current
        frame's (None: the first frame, an empty map)."""
        shape = (box[1] - box[0], box[3] - box[2])
        if back is None or self.box is None or 0 in shape or 0 in self.target.shape:
            self.target = np.zeros(shape, np.float32)
            self.seen = np.zeros_like(self.target)
            self.colour = np.zeros(shape + (3,), np.float32) if self.with_colour else None
            self.box = box
            return
        o, n = self.box, box
        dsize = (shape[1], shape[0])
        if back.H is None:  # a dense motion (a person's mesh): looked up pixel by pixel, past the frame's edge too
            gx, gy = np.meshgrid(np.arange(n[2], n[3], dtype=np.float32), np.arange(n[0], n[1], dtype=np.float32))
            dx, dy = back.sample(gx, gy)
            mx, my = gx + dx - o[2], gy + dy - o[0]

            def warp(img):
                return cv2.remap(img, mx, my, cv2.INTER_LINEAR)
        else:
            M = (np.array([[1, 0, -o[2]], [0, 1, -o[0]], [0, 0, 1.0]]) @ back.H
                 @ np.array([[1, 0, n[2]], [0, 1, n[0]], [0, 0, 1.0]]))

            def warp(img):
                if np.array_equal(M[2], (0, 0, 1)):  # the target layer's similarities: an affine lookup
                    return cv2.warpAffine(img, M[:2], dsize, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
                return cv2.warpPerspective(img, M, dsize, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)

        self.target, self.seen = warp(self.target), warp(self.seen)
        if self.colour is not None:
            self.colour = warp(self.colour).reshape(shape + (3,))
        self.box = box

    def _in_frame(self):
        """(slice of the map, slice of the frame) where the box is inside the frame."""
        (H, W), (y0, y1, x0, x1) = self.size, self.box
        fy0, fy1, fx0, fx1 = max(y0, 0), min(y1, H), max(x0, 0), min(x1, W)
        return np.s_[fy0 - y0:fy1 - y0, fx0 - x0:fx1 - x0], np.s_[fy0:fy1, fx0:fx1]

    def observe(self, visible: np.ndarray, ok: np.ndarray, rgb: np.ndarray | None) -> None:
        """Frame's evidence: visible (target seen), ok (point observed: not under the occluder), float32 [H, W]; rgb
        the frame, uint8 (made float over the box alone)."""
        m, f = self._in_frame()
        visible, ok = visible[f], ok[f]
        target, seen = self.target[m], self.seen[m]
        shape = (seen > 1e-6) & (target >= MIN_SHARE * seen)
        both = ok * (seen > 1e-6)
        inter = float((visible * shape * both).sum())
        union = float(((visible + shape - visible * shape) * both).sum())
        w = (inter / union) ** 2 if union > 0 else 1.0
        keep = 1.0 - FORGET * ok  # under the occluder the old evidence stays as it was
        target *= keep
        target += w * visible * ok
        seen *= keep
        seen += w * ok
        if self.colour is not None:
            colour = self.colour[m]
            colour *= keep[..., None]
            new = rgb[f].astype(np.float32)  # the frame's colour over the box, made float once and scaled in place
            np.divide(new, 255.0, out=new)
            np.multiply(new, (w * visible * ok)[..., None], out=new)
            colour += new

    def at(self, box: tuple[int, int, int, int]):
        """The map over box (frame coordinates, inside this frame's box)."""
        y0, y1, x0, x1 = box
        by, bx = self.box[0], self.box[2]
        sl = np.s_[y0 - by:y1 - by, x0 - bx:x1 - bx]
        return self.target[sl], self.seen[sl], (self.colour[sl] if self.colour is not None else None)


def build_shape_memory(n_frames: int, size: tuple[int, int], masks: Callable[[int], tuple[np.ndarray, np.ndarray]],
                       frame: Callable[[int], np.ndarray] | None,
                       motions: Callable[[int], tuple[PairMotion, PairMotion]], occluder_dilation: int = 3,
                       pad: float = 0.25, margin: float = 0.05,
                       on_step: Callable[[], None] | None = None) -> ShapeMemory:
    """The memory of a clip of n_frames of size (H, W): masks(t) -> (visible, occluder) bool [H, W], frame(t) -> RGB
    uint8 (None: shape only), motions(k) -> the target layer's pair motions k -> k+1 and k+1 -> k; on_step is called
    after each frame of each pass (2 x n_frames calls: a progress bar).

    The backward pass runs first and keeps its evidence over each frame's box (compressed); the forward pass adds it
    and keeps the result. The backward pass reads frames last to first (a video.mp4 is then read from a raw copy of its
    frames: contract._VideoReader)."""
    H, W = size
    padding = (int(round(pad * H)), int(round(pad * W)))
    margin = max(8, int(round(margin * max(H, W))))
    boxes = np.zeros((n_frames, 4), np.int64)
    colours = frame is not None

    def evidence(t):
        visible, occluder = masks(t)
        occ = dilate(occluder, occluder_dilation)
        return visible.astype(np.float32), (~occ).astype(np.float32), occ, visible | occ

    backward = _Pass(size, padding, margin, colours)
    kept: dict[int, bytes] = {}
    for t in range(n_frames - 1, -1, -1):
        visible, ok, occ, seen_now = evidence(t)
        # the map of t+1, looked up through t -> t+1
        step = motions(t)[0] if t < n_frames - 1 else None
        backward.move(step, backward.region(seen_now) or _EMPTY)
        if step is not None:
            step.forget()  # a person's dense motion: one pair's field at a time
        backward.observe(visible, ok, frame(t) if colours else None)
        box = bbox(occ)
        if box is not None:
            boxes[t] = box
            target, seen, colour = backward.at(box)
            # kept under the grown occluder alone, where the memory is read (60% of its box on DAVIS with the hand)
            inside = occ[box[0]:box[1], box[2]:box[3]]
            kept[t] = zlib.compress(np.column_stack([target[inside], seen[inside]]
                                                    + ([colour[inside]] if colours else [])).astype(np.float16), 1)
        if on_step is not None:
            on_step()
    forward = _Pass(size, padding, margin, colours)
    packed = []
    for t in range(n_frames):
        visible, ok, occ, seen_now = evidence(t)
        # the map of t-1, looked up through t -> t-1
        step = motions(t - 1)[1] if t > 0 else None
        forward.move(step, forward.region(seen_now) or _EMPTY)
        if step is not None:
            step.forget()
        forward.observe(visible, ok, frame(t) if colours else None)
        if on_step is not None:
            on_step()
        if t not in kept:
            packed.append(b"")
            continue
        y0, y1, x0, x1 = boxes[t].tolist()
        target, seen, colour = forward.at((y0, y1, x0, x1))
        inside = occ[y0:y1, x0:x1]  # the grown occluder, where the backward pass kept its evidence
        back = np.frombuffer(zlib.decompress(kept.pop(t)), np.float16).reshape(-1, 5 if colours else 2)
        target, seen = target[inside] + back[:, 0], seen[inside] + back[:, 1]
        out = np.zeros((y1 - y0, x1 - x0, 5), np.uint8)
        out[inside, 0] = (seen > 1e-6) * (1 + (target >= MIN_SHARE * seen))
        if colours:
            colour = colour[inside] + back[:, 2:5]
            out[inside, 1:4] = np.clip(np.rint(colour / np.maximum(target, 1e-6)[:, None] * 255), 0, 255)
            out[inside, 4] = target > 1e-3
        packed.append(zlib.compress(out.tobytes(), 1))
    return ShapeMemory(boxes, packed)


_EMPTY = (0, 0, 0, 0)  # no target or occluder seen yet: a map of nothing
