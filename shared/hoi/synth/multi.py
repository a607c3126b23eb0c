"""Both sides of the interaction in one sequence, with exact ground truth per target, in the multi-target layout.

The figure holds the box in front of its body, its forearms over the box's front: the box is hidden by the
forearms (and wherever it swings behind the torso), the figure by the box. Each is a target with its own masks, the
other being its occluder: masks/box/ and masks/person/, gt/box/ and gt/person/ (amodal, target_rgb), the box's
camera (camera/box.json: its poses) and point clouds (points/box/, an estimator's; the exact ones in gt/box/points/),
the figure's posed mesh of every frame as body/person.npz (a body estimator's; the exact one in gt/person/body.npz)
with camera/person.json (K, identity poses: the mesh is in the camera frame). points="exact": the exact points and
mesh as the input. Rendered by scene.py's z-buffer, so every mask and hidden pixel is exact.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..contract import frame_name
from .scene import (
    OBJECT,
    SHIRT,
    _box_part,
    staged_sequence,
    _T,
    _write_png,
    background_part,
    figure_parts,
    render,
    rotation,
    sample_box_surface,
    scene_textures,
)

TARGET_NAMES = {"object": "box", "human": "person"}  # --targets kind -> the target's name in the layout
PROMPTS = {"object": "a box", "human": "a person"}
FOREARMS = (3, 7)  # figure_parts' order: torso, head, then per side upper arm, forearm, thigh, shin


def synth_targets(out: str | Path, kinds=("object", "human"), frames: int = 48, seed: int = 0,
                  size: tuple[int, int] = (240, 320), points: str = "estimated") -> Path:
    """The box and the figure holding it, each a target when its kind is in `kinds` ("object", "human"); `size` is
    (height, width)."""
    from trimesh import PointCloud

    from .perturb import estimated_body, estimated_points

    kinds = list(kinds)
    if not kinds or any(k not in TARGET_NAMES for k in kinds) or len(set(kinds)) != len(kinds):
        raise ValueError(f"targets {kinds!r}; expected object and/or human, each once")
    if points not in ("estimated", "exact"):
        raise ValueError(f"points {points!r}; expected estimated or exact")
    final = Path(out)
    with staged_sequence(final) as out:
        H, W = size
        rng = np.random.default_rng([seed, 16])
        f = 1.1 * W
        K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
        box = rng.uniform([0.45, 0.34, 0.26], [0.55, 0.42, 0.32])
        textures = scene_textures(rng)
        z_bg, z_fig = 9.0, 3.2
        z_obj = z_fig - 0.1 - box[2] / 2 - 0.05  # just in front of the torso
        bg = background_part(H, W, f, z_bg)
        ph = rng.uniform(0, 2 * np.pi, 6)
        surface = sample_box_surface(box, 3000, rng)
        estimated = estimated_points(surface, np.random.default_rng([seed, 17]))
        poses, body, ratio = [], [], {k: [] for k in kinds}
        span = 0.45 * z_fig * W / (2 * f)
        for t in range(frames):
            s = t / max(frames - 1, 1)
            fig_x = span * (2 * s - 1)
            fig = figure_parts(np.array([fig_x, 0.1, z_fig]), 1.0, 2 * np.pi * 2.0 * s + ph[5],
                               reach=0.5 + 0.5 * np.sin(2 * np.pi * 0.9 * s + ph[4]))
            # the box held at the chest, sliding a little in the hands and turning: what the forearms hide changes
            R = rotation(0.25 * np.sin(2 * np.pi * 0.7 * s + ph[0]), 0.08 * np.sin(2 * np.pi * 0.5 * s + ph[1]),
                         0.2 * np.sin(2 * np.pi * 0.6 * s + ph[2]))
            tr = np.array([fig_x + 0.1 * np.sin(2 * np.pi * 1.5 * s + ph[3]), 0.2 + 0.05 * np.sin(2 * np.pi * s),
                           z_obj])
            pose = _T(R, tr)
            poses.append(pose)
            obj = _box_part(box, pose, OBJECT)
            front = obj.verts[:, 2].min()
            for i in FOREARMS:  # over the box's front, as hands that carry it
                arm = fig[i]
                arm.verts = arm.verts - [0, 0, max(0.0, arm.verts[:, 2].max() - front + 0.01)]
            body.append(np.concatenate([p.verts for p in fig]))
            rgb, mat = render([bg, obj] + fig, textures, K, H, W)
            name = frame_name(t)
            _write_png(out / "frames" / name, (rgb * 255).round().astype(np.uint8))
            seen = {"object": mat == OBJECT, "human": mat >= SHIRT}
            other = {"object": "human", "human": "object"}
            for kind in kinds:
                alone = [bg, obj] if kind == "object" else [bg] + fig
                gt_rgb, gt_mat = render(alone, textures, K, H, W)
                amodal = gt_mat == OBJECT if kind == "object" else gt_mat >= SHIRT
                d = TARGET_NAMES[kind]
                _write_png(out / "masks" / d / "target" / name, seen[kind])
                _write_png(out / "masks" / d / "occluder" / name, seen[other[kind]])
                _write_png(out / "gt" / d / "amodal" / name, amodal)
                _write_png(out / "gt" / d / "target_rgb" / name, (gt_rgb * 255).round().astype(np.uint8))
                ratio[kind].append(round(float(1 - seen[kind].sum() / max(amodal.sum(), 1)), 4))
            if "object" in kinds:
                for d, pts in (("points/box", estimated if points == "estimated" else surface), ("gt/box/points", surface)):
                    (out / d).mkdir(parents=True, exist_ok=True)
                    PointCloud(pts).export(out / d / f"{t:05d}.ply")
        (out / "camera").mkdir()
        if "object" in kinds:
            (out / "camera" / "box.json").write_text(json.dumps({"K": K.tolist(), "poses": [p.tolist() for p in poses],
                                                                 "points_frame": "object"}))
        if "human" in kinds:
            (out / "body").mkdir()
            faces = np.concatenate([p.faces + 24 * i for i, p in enumerate(fig)])  # every part is a 24-vertex box
            exact = np.array(body, np.float32)
            given = estimated_body(exact, np.random.default_rng([seed, 18])) if points == "estimated" else exact
            np.savez(out / "body" / "person.npz", vertices=given, faces=faces.astype(np.int32))
            np.savez(out / "gt" / "person" / "body.npz", vertices=exact, faces=faces.astype(np.int32))
            (out / "camera" / "person.json").write_text(json.dumps({"K": K.tolist(), "poses": [np.eye(4).tolist()] * frames,
                                                                    "points_frame": "object"}))
        (out / "meta.json").write_text(json.dumps({
            "name": f"synth-pair-{seed}", "fps": 15,
            "targets": [{"name": TARGET_NAMES[k], "prompt": PROMPTS[k], "kind": k} for k in kinds],
            "occlusion_ratio": {TARGET_NAMES[k]: ratio[k] for k in kinds}}))
    return final
