"""A temporal self-consistency score of a completed sequence that needs no ground truth, written into every
output's manifest (`hoi run` and the job service) as `self_consistency`.

warp_err: each completed target (RGBA, alpha = M_union) is compared with the previous one brought onto it by the
optical flow between the two completed frames: the mean absolute RGB difference (0..1) over the current frame's
amodal mask, x1e-3, averaged over consecutive pairs: the same units as `hoi eval`'s warp_err, which uses the ground
truth's flow instead. Flow between the outputs themselves, not the inputs: in the input the hidden part of the
target moves with its occluder. Lower is steadier; a filled region that flickers from frame to frame scores high.

Computed at most MAX_SIDE pixels on the long side with DIS "fast", so it costs a few milliseconds a frame.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..amodal.flow import DISFlow, warp_backward

MAX_SIDE = 240


class SelfConsistency:
    """Feed the completed RGBA frames in order with add(); result() is the manifest's entry."""

    def __init__(self):
        self.flow = DISFlow("fast", max_side=None)
        self.prev: np.ndarray | None = None
        self.errors: list[float] = []

    def _small(self, rgba: np.ndarray) -> np.ndarray:
        h, w = rgba.shape[:2]
        s = min(1.0, MAX_SIDE / max(h, w))
        if s < 1.0:
            rgba = cv2.resize(rgba, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        return rgba.astype(np.float32) / 255.0

    def add(self, completed_rgba: np.ndarray) -> None:
        cur = self._small(completed_rgba)
        rgb = cur[..., :3] * cur[..., 3:]  # only the target: outside its mask counts as black
        mask = cur[..., 3] > 0.5
        if self.prev is not None and mask.any():
            flow = self.flow((rgb * 255).astype(np.uint8), (self.prev * 255).astype(np.uint8))
            diff = np.abs(warp_backward(self.prev, flow) - rgb).mean(-1)
            self.errors.append(1e3 * float(diff[mask].mean()))
        self.prev = rgb

    def result(self) -> dict:
        return {"warp_err": round(float(np.mean(self.errors)), 4) if self.errors else None,
                "pairs": len(self.errors), "flow": self.flow.name, "max_side": MAX_SIDE}
