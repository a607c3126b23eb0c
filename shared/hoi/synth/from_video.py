"""Real footage with a target mask, plus a synthetic occluder composited over the target, so the hidden pixels are
known (they are the original frame).

Three occluders, for the ways a target is hidden in human-object interaction:
- "bars": the articulated figure of scene.py sweeping back and forth across the target (limbs like bars); every part
  of the target is seen again within a few frames.
- "hand": a palm with fingers that grips the target, moves with it, and slides slowly across it over the clip, so
  a part stays hidden for dozens of frames (what a hand holding an object does).
- "grip": the same hand holding the target at one place for the whole clip (from its middle to its edge, drawn from
  the seed), so a part is never seen: only a shape prior can tell it.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ..contract import MIN_FRAME_SIDE, _list_images, _read_image, frame_name, read_mask
from .scene import (
    PANTS,
    SHIRT,
    SKIN,
    staged_sequence,
    _write_png,
    figure_parts,
    procedural_texture,
    render,
)

OCCLUDERS = ("bars", "hand", "grip")


def hand_mask(cx: float, cy: float, size: float, angle: float, height: int, width: int) -> np.ndarray:
    """A palm (ellipse) with four fingers and a thumb (thick strokes), centred at (cx, cy), `size` the palm's width in
    pixels, rotated by `angle` radians; bool [height, width]."""
    mask = np.zeros((height, width), np.uint8)
    c, s = np.cos(angle), np.sin(angle)

    def at(u, v):  # hand coordinates (palm widths; y down) -> pixels
        return int(round(cx + size * (c * u - s * v))), int(round(cy + size * (s * u + c * v)))

    cv2.ellipse(mask, at(0, 0), (max(1, round(0.5 * size)), max(1, round(0.42 * size))), np.degrees(angle), 0, 360, 1,
                -1)
    thick = max(2, round(0.2 * size))
    for i, (u, length) in enumerate(zip((-0.33, -0.11, 0.11, 0.33), (0.62, 0.75, 0.72, 0.55))):
        bend = 0.08 * (i - 1.5)
        cv2.line(mask, at(u, -0.3), at(u + bend, -0.3 - length), 1, thick)
    cv2.line(mask, at(0.42, 0.1), at(0.85, -0.25), 1, max(2, round(0.22 * size)))
    return mask > 0


def synth_from_video(frames_dir: str | Path, masks_dir: str | Path, out: str | Path, seed: int = 0,
                     prompt: str = "the target", max_frames: int | None = None, occluder: str = "bars",
                     fps: float = 30.0) -> Path:
    """Composite an occluder ("bars", "hand" or "grip", see above) over real footage's target; hidden pixels keep
    their true values. prompt and fps go to meta.json: what the target is, and the footage's frame rate."""
    if occluder not in OCCLUDERS:
        raise ValueError(f"occluder {occluder!r}; expected one of {', '.join(OCCLUDERS)}")
    frames_dir, masks_dir = Path(frames_dir), Path(masks_dir)
    for what, d in (("frames", frames_dir), ("masks", masks_dir)):
        if not d.is_dir():
            raise ValueError(f"{d}: {'not a folder' if d.exists() else 'does not exist'} (the {what} folder of "
                             "--from-video FRAMES MASKS)")
    frame_files = _list_images(frames_dir)[:max_frames]
    mask_files = _list_images(masks_dir)[:max_frames]
    if not frame_files:
        raise ValueError(f"{frames_dir}: no frames")
    if len(mask_files) != len(frame_files):
        raise ValueError(f"{masks_dir}: {len(mask_files)} masks for {len(frame_files)} frames")
    for f, m in zip(frame_files, mask_files):  # as the data contract pairs them: a wrong folder is not taken
        if f.stem != m.stem:
            raise ValueError(f"{m}: does not pair with frame {f.name} (names must match)")
    final = Path(out)
    with staged_sequence(final, sources=(frames_dir, masks_dir)) as out:
        rng = np.random.default_rng(seed)
        H, W = _read_image(frame_files[0]).shape[:2]
        if min(H, W) < MIN_FRAME_SIDE:  # a sequence hoi run would refuse
            raise ValueError(f"{frame_files[0]}: {W}x{H}; hoi run needs at least {MIN_FRAME_SIDE} pixels on each side")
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
        if occluder in ("hand", "grip"):  # skin with texture that moves with the hand, so flow can follow it
            skin = procedural_texture(rng, 256, base=rng.uniform((0.55, 0.35, 0.25), (0.9, 0.7, 0.55)), stripes=True)
            yy, xx = np.mgrid[:H, :W].astype(np.float32)
            side = rng.choice((-1.0, 1.0))  # which way it slides
            grip = rng.uniform(-0.15, 0.15)  # where across the target's height it holds
            # where along the target's width it is, as a share of the width from the middle: sliding, or held there
            held = rng.uniform(0.0, 0.42) if occluder == "grip" else None
        for t in range(T):
            cy, cx, bh, bw = boxes[t]
            s = t / max(T - 1, 1)
            frame = _read_image(frame_files[t], H, W)
            if occluder in ("hand", "grip"):
                size = 0.45 * min(bw, 1.6 * bh)
                hx, hy = cx + side * ((0.3 - 0.6 * s) if held is None else held) * bw, cy + grip * bh
                angle = 0.35 * np.sin(2 * np.pi * s + ph[0]) + (0 if side > 0 else np.pi / 8)
                occ = hand_mask(hx, hy, size, angle, H, W)
                ca, sa = np.cos(angle), np.sin(angle)
                u = ((xx - hx) * ca + (yy - hy) * sa) / size  # the hand's own coordinates: the texture moves with it
                v = (-(xx - hx) * sa + (yy - hy) * ca) / size
                tex = cv2.remap(skin, (((u * 0.5 + 0.5) * 255) % 255).astype(np.float32),
                                (((v * 0.5 + 0.5) * 255) % 255).astype(np.float32), cv2.INTER_LINEAR)
                shade = np.clip(1.1 - 0.35 * (u * u + v * v), 0.6, 1.1)[..., None]
                rgb = np.clip(tex * shade, 0, 1)
            else:
                u = cx + 0.3 * bw * np.sin(2 * np.pi * 4.0 * s + ph[0])
                scale = 0.85 * bh * z / f / 1.4  # the figure is about 1.4 units tall at scale 1
                root = np.array([(u - W / 2) * z / f, (cy - H / 2) * z / f, z])
                rgb, mat = render(figure_parts(root, scale, 2 * np.pi * 2 * s + ph[1],
                                               0.5 + 0.5 * np.sin(2 * np.pi * s + ph[2])), textures, K, H, W)
                occ = mat >= SHIRT
            composite = np.where(occ[..., None], (rgb * 255).round().astype(np.uint8), frame)
            name = frame_name(t)
            _write_png(out / "frames" / name, composite)
            _write_png(out / "masks" / "target" / name, masks[t] & ~occ)
            _write_png(out / "masks" / "occluder" / name, occ)
            _write_png(out / "gt" / "amodal" / name, masks[t])
            _write_png(out / "gt" / "target_rgb" / name, frame)
            stats.append(float((masks[t] & occ).sum() / max(masks[t].sum(), 1)))
        name = f"{frames_dir.parent.name}-{occluder}{seed}"
        (out / "meta.json").write_text(json.dumps({"prompt": prompt, "fps": fps, "name": name,
                                                   "occlusion_ratio": [round(r, 4) for r in stats]}))
    return final
