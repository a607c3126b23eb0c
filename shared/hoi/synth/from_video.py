"""Real footage with a target mask, plus the articulated figure of scene.py composited over the target, so the
hidden pixels are known (they are the original frame)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ..contract import _list_images, frame_name, read_mask
from .scene import (
    PANTS,
    SHIRT,
    SKIN,
    _fresh,
    _write_png,
    figure_parts,
    procedural_texture,
    render,
)


def synth_from_video(frames_dir: str | Path, masks_dir: str | Path, out: str | Path, seed: int = 0,
                     prompt: str = "a person riding a bicycle", max_frames: int | None = None) -> Path:
    """Composite the articulated figure over real footage's target; hidden pixels keep their true values."""
    frames_dir, masks_dir = Path(frames_dir), Path(masks_dir)
    frame_files = _list_images(frames_dir)[:max_frames]
    mask_files = _list_images(masks_dir)[:max_frames]
    if not frame_files:
        raise ValueError(f"{frames_dir}: no frames")
    if len(mask_files) != len(frame_files):
        raise ValueError(f"{masks_dir}: {len(mask_files)} masks for {len(frame_files)} frames")
    out = _fresh(out)
    rng = np.random.default_rng(seed)
    first = cv2.imread(str(frame_files[0]))
    H, W = first.shape[:2]
    masks = [read_mask(m, H, W) for m in mask_files]
    T = len(frame_files)
    # a smooth track of the target's box, so the composited figure moves smoothly too
    boxes = np.array([[*np.argwhere(m).mean(0), *np.ptp(np.argwhere(m), 0)] if m.any() else [H / 2, W / 2, H / 3, W / 3]
                      for m in masks])
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 3.0) ** 2)
    kernel /= kernel.sum()
    boxes = np.stack([np.convolve(np.pad(boxes[:, i], 6, mode="edge"), kernel, "valid") for i in range(4)], 1)
    f = 1.0 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    textures = {SHIRT: procedural_texture(rng, 128, base=rng.uniform(0.1, 0.9, 3), stripes=True),
                SKIN: procedural_texture(rng, 64, base=(0.85, 0.65, 0.5), stripes=True),
                PANTS: procedural_texture(rng, 128, base=rng.uniform(0.05, 0.4, 3), stripes=True)}
    ph = rng.uniform(0, 2 * np.pi, 3)
    z = 3.0
    stats = []
    for t in range(T):
        cy, cx, bh, bw = boxes[t]
        s = t / max(T - 1, 1)
        u = cx + 0.3 * bw * np.sin(2 * np.pi * 4.0 * s + ph[0])
        scale = 0.85 * bh * z / f / 1.4  # the figure is about 1.4 units tall at scale 1
        root = np.array([(u - W / 2) * z / f, (cy - H / 2) * z / f, z])
        rgb, mat = render(figure_parts(root, scale, 2 * np.pi * 2 * s + ph[1], 0.5 + 0.5 * np.sin(2 * np.pi * s + ph[2])),
                          textures, K, H, W)
        occ = mat >= SHIRT
        frame = cv2.cvtColor(cv2.imread(str(frame_files[t])), cv2.COLOR_BGR2RGB)
        composite = np.where(occ[..., None], (rgb * 255).round().astype(np.uint8), frame)
        name = frame_name(t)
        _write_png(out / "frames" / name, composite)
        _write_png(out / "masks" / "target" / name, masks[t] & ~occ)
        _write_png(out / "masks" / "occluder" / name, occ)
        _write_png(out / "gt" / "amodal" / name, masks[t])
        _write_png(out / "gt" / "target_rgb" / name, frame)
        stats.append(float((masks[t] & occ).sum() / max(masks[t].sum(), 1)))
    (out / "meta.json").write_text(json.dumps({"prompt": prompt, "fps": 24, "name": f"{frames_dir.parent.name}-occ{seed}",
                                               "occlusion_ratio": [round(r, 4) for r in stats]}))
    return out
