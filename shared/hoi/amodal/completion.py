"""Step 5 of the method: temporally-aware amodal completion.

I_occludee = M_union * I. A completer is F(I_occludee, M_occlusion, z_fused * M_union, prompt) -> RGB; it may
change only pixels inside M_occlusion. The default fills M_occlusion from the fused features where they rest on a
neighbour that saw the point, and falls back to a spatial inpainter elsewhere. The per-frame spatial baseline
fills the same mask from the frame's surroundings alone. A diffusion inpainter plugs in behind the same call.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from .encoders import Encoder


def frame_seed(sequence: str, frame: int) -> int:
    """Every random choice of a completer is seeded from (sequence, frame), so a rerun, or another chunking of the
    same job, gives the same output."""
    return zlib.crc32(f"{sequence}:{frame}".encode()) & 0x7FFFFFFF


@dataclass
class CompletionRequest:
    frame: np.ndarray  # uint8 [h, w, 3], the input frame (region of interest)
    occludee: np.ndarray  # uint8 [h, w, 3], M_union * I
    occlusion_mask: np.ndarray  # bool [h, w], the pixels to fill
    occluder_mask: np.ndarray  # bool [h, w], dilated occluder: pixels that are never context
    union_mask: np.ndarray  # bool [h, w]
    fused: np.ndarray  # float32 [h, w, C], z_fused * M_union
    fused_valid: np.ndarray  # bool [h, w]
    prompt: str
    seed: int
    # the shape memory's colour of the target where some frame of the clip saw it (None without a memory): what a
    # point hidden throughout the window looked like when it was last in view
    memory_rgb: np.ndarray | None = None  # uint8 [h, w, 3]
    memory_valid: np.ndarray | None = None  # bool [h, w]
    # how well the best neighbour that saw each point lines up with frame t around it (fusion_attention's local
    # residual; inf where none has visible context nearby; None when the attention gives none)
    fused_residual: np.ndarray | None = None  # float32 [h, w]


class Completer(Protocol):
    name: str

    def __call__(self, req: CompletionRequest) -> np.ndarray: ...


def spatial_fill(frame: np.ndarray, hole: np.ndarray, radius: int = 5) -> np.ndarray:
    """OpenCV Telea inpainting of `hole` from the rest of the frame."""
    if not hole.any():
        return frame.copy()
    return cv2.inpaint(frame, hole.astype(np.uint8), radius, cv2.INPAINT_TELEA)


def smooth_fill(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Fill the pixels outside `known` with a smooth interpolation of the known ones (push-pull: a pyramid of
    weighted means, pulled back down with each level's known share as its weight). Its cost is a few image passes
    whatever the hole's size, where Telea's grows with it. Returns float32 [h, w, 3]; `image` where known."""
    colour, weight = image.astype(np.float32) * known[..., None], known.astype(np.float32)
    levels = [(colour, weight)]
    while (weight <= 0).any() and max(weight.shape) > 1:  # down to 1x1 if need be: it holds every known pixel
        colour, weight = cv2.pyrDown(colour), cv2.pyrDown(weight)
        levels.append((colour, weight))
    # the coarsest level's weighted mean, however small its weights (far from the known pixels they are 1e-7 and
    # less: a floor under them darkened the fill); then each finer level's mean colour / weight, with its share
    # `weight` (<= 1, a mean of 0/1), blended with the coarser fill: colour / weight * weight + up * (1 - weight)
    fill = colour / np.where(weight > 0, weight, 1)[..., None]
    for colour, weight in reversed(levels[:-1]):
        fill = colour + cv2.pyrUp(fill, dstsize=weight.shape[::-1]) * (1 - weight)[..., None]
    return fill


class TemporalCompleter:
    """Default CPU completer: fused features where a neighbour in the window saw the point; where only a frame beyond
    the window did, the mean of the shape memory's colour and a smooth fill from the target's own pixels; Telea from
    the target's own pixels for the rest.

    Where even the best neighbour lines up badly with frame t around a point (its local residual over RESIDUAL_LOW),
    the fused colour is blended with a smooth fill from the target's other pixels, up to half and half at
    RESIDUAL_HIGH: on a thin or fast target (a bicycle, or footage at a third of the frame rate) the neighbours'
    colours come from beside the point, and that error is mostly independent of a fill from frame t itself. Telea in
    place of the smooth fill did as well but made the completion step up to 4x slower (BENCHMARKS.md, session 24)."""

    name = "temporal"
    margin = 16  # pixels around an unfilled region that its fill sees (3x Telea's radius)
    # squared RGB distance in [0, 1] units, summed over the channels, averaged over the visible pixels around a point
    RESIDUAL_LOW, RESIDUAL_HIGH = 0.04, 0.12

    def __init__(self, encoder: Encoder):
        self.encoder = encoder

    def __call__(self, req: CompletionRequest) -> np.ndarray:
        out = req.occludee.copy()
        take = req.occlusion_mask & req.fused_valid
        decoded = self.encoder.decode(req.fused)
        out[take] = decoded[take]
        shown = req.union_mask & ~req.occlusion_mask  # the target where the frame itself shows it
        doubtful, share = self._doubtful(req, take)
        if doubtful.any():  # the fill sees the target's pixels, the window's trusted ones among them
            box = self._around(doubtful)
            smooth = smooth_fill(out[box], (shown | take)[box] & ~doubtful[box])[doubtful[box]]
            out[doubtful] = np.clip(np.rint((1 - share) * out[doubtful] + share * smooth), 0, 255).astype(np.uint8)
        if req.memory_valid is not None:
            remembered = req.occlusion_mask & ~take & req.memory_valid
            out[remembered] = req.memory_rgb[remembered]
            if remembered.any():
                # the memory's colour comes through motions chained over dozens of frames, so it often belongs to a
                # slightly misplaced point; that error is mostly independent of a fill from the current frame's
                # target, and their mean beat either (BENCHMARKS.md, sessions 21 and 22). The fill is the smooth
                # one, not Telea: Telea over these pixels made the completion step 4-6x slower
                box = self._around(remembered)
                known = (shown | take)[box]
                if known.any():
                    smooth = smooth_fill(out[box], known)[remembered[box]]
                    mean = (req.memory_rgb[remembered].astype(np.float32) + smooth) / 2
                    out[remembered] = np.clip(np.rint(mean), 0, 255).astype(np.uint8)
            take = take | remembered
        rest = req.occlusion_mask & ~take
        if rest.any():
            # fill what no neighbour saw from the target alone (its visible and temporally filled pixels):
            # the background is not the target's colour
            known = shown | take
            box = self._around(rest)
            filled = spatial_fill(out[box], ~known[box])  # returns a new image; `out` is not touched
            out[rest] = filled[rest[box]]
        return out

    def _doubtful(self, req: CompletionRequest, take: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The window's fused pixels (`take`) whose best neighbour lines up badly around them, and the smooth fill's
        share of each ([N, 1] float32, 0 to 1/2)."""
        if req.fused_residual is None:
            return np.zeros_like(take), np.zeros((0, 1), np.float32)
        res = np.where(np.isfinite(req.fused_residual), req.fused_residual, 0.0)  # no context nearby: no evidence
        doubtful = take & (res > self.RESIDUAL_LOW)
        ramp = (res[doubtful] - self.RESIDUAL_LOW) / (self.RESIDUAL_HIGH - self.RESIDUAL_LOW)
        return doubtful, (0.5 * np.clip(ramp, 0, 1)).astype(np.float32)[:, None]

    def _around(self, hole: np.ndarray):
        """The box around `hole` with a margin, where a fill runs: every other unknown pixel (most of the ROI is
        background) would be filled and thrown away; the margin keeps the known pixels that reach the hole."""
        ys, xs = np.nonzero(hole)
        m = self.margin
        return np.s_[max(0, ys.min() - m):ys.max() + 1 + m, max(0, xs.min() - m):xs.max() + 1 + m]


class SpatialCompleter:
    """Per-frame spatial baseline with no temporal context: Telea on the frame with the occluder as the hole."""

    name = "spatial"

    def __call__(self, req: CompletionRequest) -> np.ndarray:
        out = req.occludee.copy()
        filled = spatial_fill(req.frame, req.occluder_mask | req.occlusion_mask)
        out[req.occlusion_mask] = filled[req.occlusion_mask]
        return out


class SpatialTargetCompleter:
    """Per-frame baseline that fills from the target's own visible pixels only (Telea, everything else unknown): the
    fill our completer falls back to where no neighbour saw a point, with no temporal context at all."""

    name = "spatial-target"

    def __call__(self, req: CompletionRequest) -> np.ndarray:
        out = req.occludee.copy()
        if req.occlusion_mask.any():
            filled = spatial_fill(out, ~(req.union_mask & ~req.occlusion_mask))
            out[req.occlusion_mask] = filled[req.occlusion_mask]
        return out
