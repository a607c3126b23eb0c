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


class Completer(Protocol):
    name: str

    def __call__(self, req: CompletionRequest) -> np.ndarray: ...


def spatial_fill(frame: np.ndarray, hole: np.ndarray, radius: int = 5) -> np.ndarray:
    """OpenCV Telea inpainting of `hole` from the rest of the frame."""
    if not hole.any():
        return frame.copy()
    return cv2.inpaint(frame, hole.astype(np.uint8), radius, cv2.INPAINT_TELEA)


class TemporalCompleter:
    """Default CPU completer: fused features where a neighbour in the window saw the point, the shape memory's colour
    where only a frame beyond the window did, Telea from the target's own pixels for the rest."""

    name = "temporal"
    margin = 16  # pixels around the unfilled region that Telea sees (3x its radius)

    def __init__(self, encoder: Encoder):
        self.encoder = encoder

    def __call__(self, req: CompletionRequest) -> np.ndarray:
        out = req.occludee.copy()
        take = req.occlusion_mask & req.fused_valid
        decoded = self.encoder.decode(req.fused)
        out[take] = decoded[take]
        if req.memory_valid is not None:
            remembered = req.occlusion_mask & ~take & req.memory_valid
            out[remembered] = req.memory_rgb[remembered]
            take = take | remembered
        rest = req.occlusion_mask & ~take
        if rest.any():
            # fill what no neighbour saw from the target alone (its visible and temporally filled pixels):
            # the background is not the target's colour
            known = (req.union_mask & ~req.occlusion_mask) | take
            # Telea only inside the box around `rest` with a margin: every other unknown pixel (most of the ROI
            # is background) would be filled and thrown away; the margin keeps the known pixels that reach `rest`
            ys, xs = np.nonzero(rest)
            m = self.margin
            box = np.s_[max(0, ys.min() - m):ys.max() + 1 + m, max(0, xs.min() - m):xs.max() + 1 + m]
            filled = spatial_fill(out[box], ~known[box])  # returns a new image; `out` is not touched
            out[rest] = filled[rest[box]]
        return out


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
