"""Step 1 of the method: optical flow between frame pairs.

Convention used everywhere: flow(src, dst) is [H, W, 2] float32 (dx, dy) such that src(p) ~ dst(p + flow(p)),
so warping dst into src is a backward lookup at p + flow(p).
A backend is any callable object with that signature and a `name`; a learned backend (RAFT) plugs in
through `hoi.models.backends.make_flow`.
"""
from __future__ import annotations

import weakref
from typing import Protocol

import cv2
import numpy as np


class FlowBackend(Protocol):
    name: str

    def __call__(self, src: np.ndarray, dst: np.ndarray, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The flow over the whole frame, or only inside box = (y0, y1, x0, x1) (zero outside it)."""


class DISFlow:
    """OpenCV's Dense Inverse Search: no weights, fast on one CPU core, deterministic."""

    PRESETS = {
        "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
        "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
        "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
    }

    def __init__(self, preset: str = "medium", max_side: int | None = 480):
        """Frames whose longer side exceeds max_side are flowed at that size and the flow scaled back up: the
        target-layer fit needs motion, not full-resolution detail, and it keeps 854x480 input fast."""
        if preset not in self.PRESETS:
            raise ValueError(f"flow preset must be one of {sorted(self.PRESETS)}, not {preset!r}")
        self.preset, self.max_side = preset, max_side
        self.name = f"dis-{preset}"
        self._dis = cv2.DISOpticalFlow_create(self.PRESETS[preset])
        self._inputs: dict[int, tuple[weakref.ref, np.ndarray]] = {}

    def __call__(self, src: np.ndarray, dst: np.ndarray, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        h, w = src.shape[:2]
        return on_box(self._calc, self._input(src), self._input(dst), h, w, box)

    def _calc(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        sh, sw = a.shape[:2]
        # DIS takes its pyramid's depth from the longer side, and where the shorter one is small its coarsest level
        # has too few rows: OpenCV 5.1 then fails an assertion or crashes the process (seen at 240x12 .. 240x31,
        # 480x14, 3000x24, and on frames of ordinary shape under 32 px: 48x12, 80x20, 120x30). A frame whose shorter
        # side is under 32 px, or under a quarter of the longer, is flowed padded to both (its edge repeated) and the
        # flow cropped back; any other frame as it is.
        py, px = max(0, 32 - sh, -(-sw // 4) - sh), max(0, 32 - sw, -(-sh // 4) - sw)
        if py or px:
            a, b = (cv2.copyMakeBorder(x, 0, py, 0, px, cv2.BORDER_REPLICATE) for x in (a, b))
            return np.ascontiguousarray(self._dis.calc(a, b, None)[:sh, :sw])
        return self._dis.calc(a, b, None)

    def _input(self, img: np.ndarray) -> np.ndarray:
        """img in grey at the flow's size. The pipeline flows each frame four times (to and from both neighbours),
        and shrinking an 854x480 frame costs 1.6 ms, a tenth of its flow: a read-only frame that owns its pixels
        (as the sequence's decoded frames do: contract.Sequence.decoded) cannot change, so it is shrunk once."""
        hit = self._inputs.get(id(img))
        if hit is not None and hit[0]() is img:
            return hit[1]
        small = shrink(self.max_side, _gray(img))
        if not img.flags.writeable and img.flags.owndata and small is not img:  # (a grey frame's own size: no work)
            self._inputs[id(img)] = (weakref.ref(img), small)
            while len(self._inputs) > 4:  # a pair and the next: the frames still to come
                del self._inputs[next(iter(self._inputs))]
        return small


def shrink(max_side: int | None, img: np.ndarray) -> np.ndarray:
    """img shrunk so that its longer side is at most max_side (itself when it is no larger)."""
    h, w = img.shape[:2]
    s = 1.0 if max_side is None else min(1.0, max_side / max(h, w))
    if s == 1.0:
        return img
    return cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)


def grow(flow: np.ndarray, h: int, w: int) -> np.ndarray:
    """A flow computed on shrunk frames, scaled back up in size and magnitude to (h, w)."""
    if flow.shape[:2] == (h, w):
        return flow
    sh, sw = flow.shape[:2]
    # one pass over both channels (numpy's two strided ones took twice as long; the same float32 products)
    return cv2.multiply(cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR), (w / sw, h / sh, 0, 0))


def at_most(max_side: int | None, calc, a: np.ndarray, b: np.ndarray,
            box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """calc(a, b) on the pair shrunk so that its longer side is at most max_side (inside box only, when given), the
    flow scaled back up in size and magnitude to a's resolution."""
    h, w = a.shape[:2]
    return on_box(calc, shrink(max_side, a), shrink(max_side, b), h, w, box)


def on_box(calc, a: np.ndarray, b: np.ndarray, h: int, w: int, box: tuple[int, int, int, int] | None) -> np.ndarray:
    """calc(a, b) on two frames already shrunk from (h, w), over the whole of them or only over the part of them
    that box = (y0, y1, x0, x1) of the full-size frame covers (zero elsewhere), grown back to (h, w). The part keeps
    the whole frame's scale: a box flowed at a finer one would cost more than the whole frame."""
    if box is None:
        return grow(calc(a, b), h, w)
    sh, sw = a.shape[:2]
    y0, y1, x0, x1 = box
    part = np.s_[y0 * sh // h:min(sh, -(-y1 * sh // h)), x0 * sw // w:min(sw, -(-x1 * sw // w))]
    flow = np.zeros((sh, sw, 2), np.float32)
    flow[part] = calc(np.ascontiguousarray(a[part]), np.ascontiguousarray(b[part]))
    return grow(flow, h, w)


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def warp_backward(img: np.ndarray, flow: np.ndarray, border_value: float = 0.0) -> np.ndarray:
    """Sample img at p + flow(p): brings dst into src's frame for flow = flow(src, dst)."""
    h, w = flow.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(img, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)
