"""What real inputs get wrong, applied to exact synthetic inputs, so the benchmark does not hand the method the answer.

- `estimated_points`: a full-shape point cloud as a template-free reconstructor would give it: a few % scale error,
  an offset, noise, and a part it missed.
- `estimated_body`: the human target's posed meshes as a body estimator fits them from the video: a few % scale
  error, an offset, and per-frame jitter of the whole body and of each vertex.
- `noisy_masks`: visible and occluder masks as a video segmenter gives them: boundaries jittered by a few pixels,
  small holes and blobs, and, in some frames, a part of the target missed.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

# the estimator's errors, as fractions of the object's size (its largest side)
SCALE_ERROR = 0.04  # uniform in +-4% per axis
OFFSET = 0.03  # a constant offset of up to 3%
NOISE = 0.01  # Gaussian noise, sigma 1%
MISSING = 0.15  # the points within 15% of the size around one surface point are missing

# the body estimator's errors, as fractions of the body's size (its largest side in the first frame)
BODY_SCALE_ERROR = 0.04  # one scale error for the clip, uniform in +-4%
BODY_OFFSET = 0.03  # one offset for the clip, up to 3% per axis
BODY_JITTER = 0.01  # a per-frame offset of the whole body, sigma 1% (fits are made frame by frame)
BODY_NOISE = 0.005  # per-vertex noise, sigma 0.5%

# the segmenter's errors
JITTER_PX = 2.0  # boundary displacement, pixels (a smooth random field)
BLOBS = 3  # holes and blobs per mask per frame, near the boundary
MISSED_PART = 0.15  # share of frames in which a part of the target is not in its mask


def estimated_points(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """points [N, 3] (object frame) with an estimator's errors; the same rng gives the same result."""
    size = float(np.ptp(points, 0).max())
    centre = points.mean(0)
    scale = 1 + rng.uniform(-SCALE_ERROR, SCALE_ERROR, 3)
    offset = rng.uniform(-OFFSET, OFFSET, 3) * size
    out = (points - centre) * scale + centre + offset + rng.normal(0, NOISE * size, points.shape)
    hole = points[rng.integers(len(points))]
    return out[np.linalg.norm(points - hole, axis=1) > MISSING * size]


def estimated_body(vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """vertices [T, V, 3] (camera frame) with a body estimator's errors; the same rng gives the same result."""
    size = float(np.ptp(vertices[0], 0).max())
    scale = 1 + rng.uniform(-BODY_SCALE_ERROR, BODY_SCALE_ERROR)
    offset = rng.uniform(-BODY_OFFSET, BODY_OFFSET, 3) * size
    centre = vertices.mean(1, keepdims=True)
    jitter = rng.normal(0, BODY_JITTER * size, (len(vertices), 1, 3))
    return ((vertices - centre) * scale + centre + offset + jitter
            + rng.normal(0, BODY_NOISE * size, vertices.shape)).astype(vertices.dtype)


def _jitter(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = mask.shape
    coarse = rng.normal(0, 1, (2, max(2, h // 16), max(2, w // 16))).astype(np.float32)
    field = [cv2.resize(c, (w, h), interpolation=cv2.INTER_CUBIC) * JITTER_PX for c in coarse]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(mask.astype(np.float32), gx + field[0], gy + field[1], cv2.INTER_LINEAR) > 0.5


def _blobs(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = mask.astype(np.uint8)
    edge = np.argwhere(cv2.morphologyEx(out, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0)
    for _ in range(BLOBS if len(edge) else 0):
        y, x = edge[rng.integers(len(edge))]
        cv2.circle(out, (int(x) + int(rng.integers(-4, 5)), int(y) + int(rng.integers(-4, 5))),
                   int(rng.integers(1, 4)), int(rng.integers(0, 2)), -1)
    return out > 0


def noisy_mask(mask: np.ndarray, rng: np.random.Generator, miss_part: bool = False) -> np.ndarray:
    out = _blobs(_jitter(mask, rng), rng)
    if miss_part and out.any():
        ys, xs = np.nonzero(out)
        i = rng.integers(len(ys))
        r = max(2, int(0.25 * np.sqrt(len(ys))))
        cv2.circle(out.view(np.uint8), (int(xs[i]), int(ys[i])), r, 0, -1)
    return out


def noisy_masks(src: str | Path, dst: str | Path, seed: int = 0) -> Path:
    """A copy of sequence `src` at `dst` whose masks/target and masks/occluder carry a segmenter's errors (the visible
    target still never overlaps the occluder); frames, camera, points and gt/ are unchanged."""
    from ..contract import encode_png, frame_name, load_sequence

    src, dst = Path(src), Path(dst)
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("masks"))
    seq = load_sequence(src)
    rng = np.random.default_rng([seed, 7])
    for t in range(seq.n_frames):
        occluder = noisy_mask(seq.occluder_mask(t), rng)
        target = noisy_mask(seq.target_mask(t), rng, miss_part=rng.uniform() < MISSED_PART) & ~occluder
        for role, m in (("target", target), ("occluder", occluder)):
            path = dst / "masks" / role / frame_name(t)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode_png(m))
    return dst
