"""Learned flow for step 1: torchvision's RAFT (small or large), a drop-in for the DIS backend of flow.py.

Same convention as every flow backend: flow(src, dst) is [H, W, 2] float32 (dx, dy) with src(p) ~ dst(p + flow(p)),
which is also RAFT's (its flow maps image1's pixels into image2). Frames are shrunk to `max_side` like DIS's (the
target-layer fit needs motion, not detail) and padded at the bottom and right to multiples of 8, and to at least
128 px, as RAFT needs; the
flow is cropped back and rescaled in size and magnitude inside the backend, so callers see full-resolution flow.

Weights come from a local checkpoint file (the state dict torchvision publishes; `hoi models pull raft-small DIR`
fetches it), named in the config as `flow: "raft-small:FILE"` or `"raft-large:FILE"`. Install with
`pip install 'hoi-amodal[flow]'` (torchvision, which must match the installed torch). GPU when there is one; fp32
always, because RAFT's correlation volume loses the small motions in fp16.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..amodal.flow import at_most
from .hub import check


def _torchvision_raft():
    try:
        from torchvision.models import optical_flow
    except Exception as e:  # ImportError, or a torchvision built for another torch ('operator ... does not exist')
        raise ValueError(f"the RAFT flow backend needs torchvision matching torch: pip install 'hoi-amodal[flow]' "
                         f"({type(e).__name__}: {e})") from None
    return optical_flow


# RAFT's correlation pyramid pools the 1/8 feature map 3 times: sides under 128 px are padded up to it
MIN_SIDE = 128


class RAFTFlow:
    def __init__(self, size: str, path: str | Path, max_side: int | None = 480, iters: int = 12):
        import torch

        if size not in ("small", "large"):
            raise ValueError(f"RAFT comes in 'small' and 'large', not {size!r}")
        path = check(f"raft-{size}", path)
        build = getattr(_torchvision_raft(), f"raft_{size}")
        model = build(weights=None, progress=False)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict(state)
        except Exception as e:
            raise ValueError(f"{path}: not a RAFT-{size} checkpoint ({type(e).__name__}: {e})") from None
        self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.model = model.to(self.device).eval()
        self.max_side, self.iters = max_side, iters
        self.name = f"raft-{size}:{path.name}"

    def __call__(self, src: np.ndarray, dst: np.ndarray, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        return at_most(self.max_side, self._raft, _rgb(src), _rgb(dst), box)

    def _raft(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        import torch

        h, w = a.shape[:2]
        ph, pw = (max(MIN_SIDE, -(-h // 8) * 8) - h, max(MIN_SIDE, -(-w // 8) * 8) - w)
        x = [torch.from_numpy(cv2.copyMakeBorder(img, 0, ph, 0, pw, cv2.BORDER_REPLICATE)).permute(2, 0, 1)[None]
             .to(self.device, torch.float32) / 127.5 - 1 for img in (a, b)]
        with torch.no_grad():
            flow = self.model(x[0], x[1], num_flow_updates=self.iters)[-1][0]
        return np.ascontiguousarray(flow.permute(1, 2, 0).cpu().numpy()[:h, :w], dtype=np.float32)


def _rgb(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 else img
