"""Step 3 of the method: Temporal Fusion Attention (TFA) over the warped support set.

Three forms, chosen by name:
- "paper": as published. Q = z^t as one token of dimension d, K = V = the 2n warped neighbours,
  z_fused = softmax(Q K^T / sqrt(d)) V. One weight per neighbour for the whole region.
  Tokens are compared on the target's visible pixels of frame t only, since z^t shows the occluder elsewhere.
- "per_position" (default): at every point, attention only over the neighbours in which that point of the target
  was visible (warped visible mask and forward-backward flow check). A hidden point has no usable query of its own
  (z^t there is the occluder), so its query is the visible context around it: the logit of neighbour tau is
  minus its matching residual against z^t on visible pixels in a local window (the global residual where the window
  holds no visible pixel), relative to the best neighbour's, with a small penalty on temporal distance because
  composed flow drifts.
- "mean": no attention, a plain average of the valid neighbours (the ablation).

Each returns (fused [h, w, C] float32, valid [h, w] bool, residual [h, w] float32 or None): valid where the fused
value rests on at least one neighbour that saw the point; residual (per_position only) is, at each point, the best
local matching residual among the neighbours that saw it, inf where none has visible context nearby: how well even
the best-aligned neighbour lines up with frame t around the point, which the completion reads as its confidence.
"""
from __future__ import annotations

import cv2
import numpy as np

from .btf_warping import WarpedSupport

MODES = ("per_position", "paper", "mean")
LOCAL_WINDOW = 21  # side of the window whose visible pixels give a hidden point its query


def fuse(mode: str, z_t: np.ndarray, support: WarpedSupport, visible_t: np.ndarray, t: int,
         window: int = LOCAL_WINDOW, distance_penalty: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    if mode not in MODES:
        raise ValueError(f"attention must be one of {MODES}, not {mode!r}")
    if len(support.taus) == 0:
        return np.zeros_like(z_t, dtype=np.float32), np.zeros(z_t.shape[:2], bool), None
    if mode == "paper":
        return (*paper_attention(z_t, support, visible_t), None)
    if mode == "mean":
        return (*_weighted(support, support.visible), None)
    return per_position_attention(z_t, support, visible_t, t, window, distance_penalty)


def _weighted(support: WarpedSupport, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    total = weights.sum(0)
    valid = total > 1e-6
    fused = weighted_sum(weights, support.features) / np.maximum(total, 1e-6)[..., None]
    return fused.astype(np.float32), valid


def squared_distance(features: np.ndarray, z: np.ndarray) -> np.ndarray:
    """|features[k] - z|^2 at every point, [K, h, w]. The channel sum is OpenCV's per-pixel transform: the same
    values as numpy's sum over the short last axis, which does not vectorise and took 3x longer."""
    K, h, w, C = features.shape
    d = features - z[None]
    np.multiply(d, d, out=d)
    if C > 4:  # cv2.transform takes up to 4 channels
        return d.sum(-1)
    return cv2.transform(d.reshape(K * h, w, C), np.ones((1, C), np.float32)).reshape(K, h, w)


def weighted_sum(weights: np.ndarray, features: np.ndarray) -> np.ndarray:
    """sum_k weights[k] * features[k] over [K, h, w] (or [K]) weights and [K, h, w, C] features, channel by channel:
    the same values as one einsum over the channel axis, 3x faster (einsum does not vectorise a short last axis)."""
    w = weights if weights.ndim == 3 else weights[:, None, None]
    out = np.empty(features.shape[1:], np.result_type(w, features))
    for c in range(features.shape[-1]):
        out[..., c] = np.einsum("khw,khw->hw", np.broadcast_to(w, features.shape[:3]), features[..., c])
    return out


def paper_attention(z_t: np.ndarray, support: WarpedSupport, visible_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = visible_t.astype(np.float32)[None, ..., None]
    q = (z_t[None] * m).reshape(1, -1)
    k = (support.features * m).reshape(len(support.taus), -1)
    d = q.shape[1]
    logits = (q @ k.T)[0] / np.sqrt(d)
    w = np.exp(logits - logits.max())
    w /= w.sum()
    fused = weighted_sum(w, support.features).astype(np.float32)
    # the weighted share of neighbours that really saw each point
    valid = np.einsum("k,khw->hw", w, support.visible) >= 0.5
    return fused, valid


def per_position_attention(z_t: np.ndarray, support: WarpedSupport, visible_t: np.ndarray, t: int,
                           window: int = LOCAL_WINDOW, distance_penalty: float = 0.05
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vis_t = visible_t.astype(np.float32)
    K = len(support.taus)
    residual = squared_distance(support.features, z_t)  # [K, h, w]
    logits = np.empty_like(residual)
    best = np.full(residual.shape[1:], np.inf, np.float32)  # the best local residual of a neighbour that saw the point
    global_err = np.empty(K, np.float32)
    for i in range(K):
        m = vis_t * support.visible[i]
        global_err[i] = (residual[i] * m).sum() / m.sum() if m.sum() > 0 else np.inf
    finite = global_err[np.isfinite(global_err)]
    scale = max(float(finite.min()) if finite.size else 1.0, 1e-3)
    for i, tau in enumerate(support.taus):
        m = vis_t * support.visible[i]
        num = cv2.boxFilter(residual[i] * m, -1, (window, window), normalize=True)
        den = cv2.boxFilter(m, -1, (window, window), normalize=True)
        g = global_err[i] if np.isfinite(global_err[i]) else 10 * scale
        context = den > 0.05
        local = np.where(context, num / np.maximum(den, 1e-6), g)
        logits[i] = -local / scale - distance_penalty * abs(tau - t)
        np.minimum(best, local, out=best, where=context & (support.visible[i] > 0.5))
    logits[support.visible <= 0.5] = -np.inf
    top = logits.max(0)
    valid = np.isfinite(top)
    logits -= np.where(valid, top, 0)[None]
    w = np.exp(logits, out=logits)  # 0 wherever the neighbour did not see the point, so 0 where nothing is valid
    fused, _ = _weighted(support, w)
    return fused, valid, best
