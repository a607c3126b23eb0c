"""Scores of a completed sequence against its ground truth (gt/amodal, gt/target_rgb).

- iou: mean per-frame IoU (%) of the predicted amodal mask (alpha) against gt/amodal
- psnr_hidden: PSNR (dB) over the hidden region (gt amodal & occluder) of all frames, pooled MSE, RGB in [0, 1];
  a hidden pixel the output does not claim (alpha 0) counts as what the output has there (black)
- coverage: % of the hidden pixels (pooled over frames) inside the predicted amodal mask
- psnr_claimed: PSNR (dB) over the hidden pixels the output claims (hidden & predicted), pooled: the quality of what
  was filled, apart from how much was found
- warp_err: the previous output warped to the current one with the flow between consecutive ground-truth target
  frames, mean absolute difference over the gt amodal region, x1e-3
- tc_ncc: a weight-free temporal-consistency score: zero-normalised cross-correlation between each output and the
  flow-aligned previous output over the hidden region, averaged over frames (a pixel-space stand-in for the
  CLIP-based TC score, which needs weights). Higher is more consistent.
"""
from __future__ import annotations

import numpy as np

from ..amodal.flow import DISFlow, warp_backward
from ..contract import Sequence


class SequenceScorer:
    """Feed frames in order with add(); read the scores with result()."""

    def __init__(self, seq: Sequence):
        self.seq = seq
        self.flow = DISFlow("medium", max_side=None)
        self.ious, self.warp, self.ncc = [], [], []
        self.sse, self.count = 0.0, 0
        self.sse_claimed, self.claimed, self.hidden = 0.0, 0, 0
        self.prev = None

    def add(self, t: int, completed_rgba: np.ndarray) -> None:
        seq = self.seq
        amodal_gt = seq.gt_amodal(t)
        pred = completed_rgba[..., 3] > 127
        union = (pred | amodal_gt).sum()
        self.ious.append(100.0 * (pred & amodal_gt).sum() / union if union else 100.0)
        hidden = amodal_gt & seq.occluder_mask(t)
        rgb = completed_rgba[..., :3].astype(np.float32) / 255.0
        if hidden.any():
            gt = seq.gt_target_rgb(t).astype(np.float32) / 255.0
            err = ((rgb[hidden] - gt[hidden]) ** 2).sum(-1)
            self.sse += float(err.sum())
            self.count += int(hidden.sum()) * 3
            claimed = pred[hidden]
            self.sse_claimed += float(err[claimed].sum())
            self.claimed += int(claimed.sum())
            self.hidden += int(hidden.sum())
        if self.prev is not None and self.prev[0] == t - 1 and amodal_gt.any():
            gt_flow = self.flow(seq.gt_target_rgb(t), seq.gt_target_rgb(t - 1))
            warped = warp_backward(self.prev[1], gt_flow)
            diff = np.abs(warped - rgb).mean(-1)
            self.warp.append(1e3 * float(diff[amodal_gt].mean()))
            if hidden.sum() > 16:
                a, b = rgb[hidden].ravel(), warped[hidden].ravel()
                a, b = a - a.mean(), b - b.mean()
                den = np.sqrt((a * a).sum() * (b * b).sum())
                self.ncc.append(float((a * b).sum() / den) if den > 1e-12 else 1.0)
        self.prev = (t, rgb)

    def result(self) -> dict:
        mse = self.sse / self.count if self.count else float("nan")
        mse_claimed = self.sse_claimed / (3 * self.claimed) if self.claimed else float("nan")
        return {
            "iou": float(np.mean(self.ious)) if self.ious else float("nan"),
            "psnr_hidden": float(10 * np.log10(1.0 / max(mse, 1e-12))) if self.count else float("nan"),
            "coverage": 100.0 * self.claimed / self.hidden if self.hidden else float("nan"),
            "psnr_claimed": float(10 * np.log10(1.0 / max(mse_claimed, 1e-12))) if self.claimed else float("nan"),
            "warp_err": float(np.mean(self.warp)) if self.warp else float("nan"),
            "tc_ncc": float(np.mean(self.ncc)) if self.ncc else float("nan"),
            "frames": len(self.ious),
        }
