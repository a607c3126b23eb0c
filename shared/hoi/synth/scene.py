"""Sequences with exact ground truth, in the data-contract layout.

`synth_sequence`: a textured rigid box (the target) moving with known pose, carried by a human-like articulated
figure (the occluder) in front of it, over a textured background, rendered by zbuffer.py. Writes camera.json,
points/, gt/amodal and gt/target_rgb besides frames and masks.
"""
from __future__ import annotations

import json
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..contract import InputError, encode_png, frame_name
from .zbuffer import rasterize

BACKGROUND, OBJECT, SHIRT, SKIN, PANTS = range(5)
LIGHT = np.array([-0.4, -0.6, -0.7]) / np.linalg.norm([-0.4, -0.6, -0.7])  # towards the light, camera frame


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def box_mesh(size) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Box centred at the origin: verts [24, 3], faces [12, 3], corner uv [12, 3, 2] (3x2 atlas), normals [12, 3]."""
    half = np.asarray(size, float) / 2
    verts, faces, uvs, normals = [], [], [], []
    quad = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    tile_uv = np.array([(0.02, 0.02), (0.98, 0.02), (0.98, 0.98), (0.02, 0.98)])
    for f, (axis, sign) in enumerate([(a, s) for a in range(3) for s in (1, -1)]):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        base = len(verts)
        for qu, qv in quad:
            p = np.zeros(3)
            p[axis], p[u_ax], p[v_ax] = sign, qu, qv
            verts.append(p * half)
        n = np.zeros(3)
        n[axis] = sign
        col, row = f % 3, f // 3
        corner_uv = (tile_uv + [col, row]) / [3, 2]
        for tri in ((0, 1, 2), (0, 2, 3)):
            faces.append([base + i for i in tri])
            uvs.append(corner_uv[list(tri)])
            normals.append(n)
    return np.array(verts), np.array(faces), np.array(uvs), np.array(normals)


def procedural_texture(rng: np.random.Generator, size: int = 384, base=None, stripes: bool = False) -> np.ndarray:
    """Colourful texture with detail at several scales (so flow can track it and blur shows)."""
    yy, xx = np.mgrid[:size, :size] / size
    img = np.zeros((size, size, 3))
    base = rng.uniform(0.2, 0.8, 3) if base is None else np.asarray(base, float)
    img += base
    for _ in range(6):
        f = rng.uniform(2, 14, 2)
        ph = rng.uniform(0, 2 * np.pi)
        amp = rng.uniform(0.05, 0.18, 3)
        img += amp * np.sin(2 * np.pi * (f[0] * xx + f[1] * yy) + ph)[..., None]
    if stripes:
        img *= (0.75 + 0.25 * (np.sin(2 * np.pi * 9 * yy) > 0))[..., None]
    else:
        checker = ((xx * 8).astype(int) + (yy * 8).astype(int)) % 2
        img *= (0.8 + 0.2 * checker)[..., None]
        for _ in range(25):
            c, r = rng.uniform(0, 1, 2), rng.uniform(0.01, 0.05)
            blob = ((xx - c[0]) ** 2 + (yy - c[1]) ** 2) < r * r
            img[blob] = rng.uniform(0, 1, 3)
    return np.clip(img, 0, 1).astype(np.float32)


@dataclass
class Part:
    verts: np.ndarray  # camera coordinates
    faces: np.ndarray
    uvs: np.ndarray
    normals: np.ndarray  # camera frame
    material: int


def _box_part(size, transform: np.ndarray, material: int) -> Part:
    v, f, uv, n = box_mesh(size)
    v = v @ transform[:3, :3].T + transform[:3, 3]
    return Part(v, f, uv, n @ transform[:3, :3].T, material)


def scene_textures(rng: np.random.Generator) -> dict[int, np.ndarray]:
    """The box's, the background's and the figure's textures (drawn from rng in this order)."""
    return {OBJECT: procedural_texture(rng), BACKGROUND: procedural_texture(rng, 512),
            SHIRT: procedural_texture(rng, 128, base=rng.uniform(0.1, 0.9, 3), stripes=True),
            SKIN: procedural_texture(rng, 64, base=(0.85, 0.65, 0.5), stripes=True),
            PANTS: procedural_texture(rng, 128, base=rng.uniform(0.05, 0.4, 3), stripes=True)}


def background_part(H: int, W: int, f: float, z: float) -> Part:
    """A textured wall at depth z, a little larger than the view of a camera of focal length f."""
    half = np.array([W / 2 / f, H / 2 / f]) * z * 1.1
    return Part(np.array([[-half[0], -half[1], z], [half[0], -half[1], z], [half[0], half[1], z],
                          [-half[0], half[1], z]]),
                np.array([[0, 1, 2], [0, 2, 3]]), np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]]),
                np.zeros((2, 3)), BACKGROUND)


def _T(R=None, t=(0, 0, 0)) -> np.ndarray:
    M = np.eye(4)
    if R is not None:
        M[:3, :3] = R
    M[:3, 3] = t
    return M


def figure_parts(root: np.ndarray, scale: float, phase: float, reach: float) -> list[Part]:
    """A human-like articulated figure (y down, as the camera): torso, head, two-segment arms and legs.
    `phase` drives the swing of the limbs, `reach` how far the arms come forward across the target."""
    s = scale
    base = _T(t=root)
    parts = [_box_part((0.36 * s, 0.5 * s, 0.2 * s), base, SHIRT),
             _box_part((0.2 * s, 0.22 * s, 0.2 * s), base @ _T(t=(0, -0.38 * s, 0)), SKIN)]

    def limb(joint, a1, a2, l1, l2, thick, m1, m2):
        j = base @ _T(t=joint) @ _T(rotation(0, 0.3 * reach, a1))
        parts.append(_box_part((thick, l1, thick), j @ _T(t=(0, l1 / 2, 0)), m1))
        k = j @ _T(t=(0, l1, 0)) @ _T(rotation(0, 0, a2))
        parts.append(_box_part((thick * 0.9, l2, thick * 0.9), k @ _T(t=(0, l2 / 2, 0)), m2))

    sw = np.sin(phase)
    for side in (-1, 1):
        limb((side * 0.24 * s, -0.2 * s, -0.02 * s), side * (0.5 + 0.9 * reach) + 0.5 * sw * side, side * 0.6 * reach,
             0.28 * s, 0.26 * s, 0.1 * s, SHIRT, SKIN)
        limb((side * 0.1 * s, 0.27 * s, 0), 0.35 * sw * side, -0.3 * abs(sw), 0.34 * s, 0.34 * s, 0.13 * s, PANTS, PANTS)
    return parts


def render(parts: list[Part], textures: dict[int, np.ndarray], K: np.ndarray, height: int, width: int):
    """-> rgb float [H, W, 3], material [H, W] int (-1 empty)."""
    verts = np.concatenate([p.verts for p in parts])
    offsets = np.cumsum([0] + [len(p.verts) for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    attrs = np.concatenate([
        np.concatenate([p.uvs, np.repeat(p.normals[:, None], 3, 1)], -1) for p in parts])
    mat_of_face = np.concatenate([np.full(len(p.faces), p.material) for p in parts])
    _, face, attr = rasterize(verts, faces, attrs, K, height, width)
    material = np.where(face >= 0, mat_of_face[np.maximum(face, 0)], -1)
    rgb = np.zeros((height, width, 3), np.float32)
    for m, tex in textures.items():
        sel = material == m
        if not sel.any():
            continue
        th, tw = tex.shape[:2]
        u = (attr[..., 0] * (tw - 1)).astype(np.float32)
        v = (attr[..., 1] * (th - 1)).astype(np.float32)
        col = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if m != BACKGROUND:
            n = attr[..., 2:5]
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
            shade = 0.5 + 0.5 * np.abs((n * LIGHT).sum(-1))
            col = col * shade[..., None]
        rgb[sel] = col[sel]
    return rgb, material


def _write_png(path: Path, img) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(img))


# what hoi synth writes at the top of a sequence (one target, or several): an earlier sequence holding anything else
# (a user's notes, a .git) is refused, not deleted with it
SEQUENCE_NAMES = {"meta.json", "camera.json", "camera", "frames", "masks", "gt", "points", "body.npz"}


@contextmanager
def staged_sequence(out: Path, sources: tuple[Path, ...] = ()):
    """A staging folder beside `out` for a new sequence, which takes out's place when the block ends; an error or
    Ctrl-C in it leaves out as it was. Only a new or empty folder, or an earlier sequence of hoi synth's holding
    only what it writes, is taken: anything else (a project's folder, the footage --from-video reads) is refused
    before a file is touched."""
    from ..contract import _litter, _staged, check_replaceable, put_in_place, staging_dir

    out = Path(out)
    check_replaceable(out, "sequence folder")
    for src in sources:
        s, d = Path(src).resolve(), out.resolve()
        if d == s or d in s.parents:
            raise InputError(f"{out}: holds the footage {src}; writing the sequence there would replace it")
    names = sorted(p.name for p in out.iterdir() if not _litter(p.name)) if out.is_dir() else []
    if names and not _earlier_sequence(out):
        raise InputError(f"{out}: not empty and not an earlier sequence of hoi synth's (meta.json with its "
                         "occlusion_ratio, and gt/); the sequence replaces its folder whole, so name a new one")
    others = [n + ("/" if (out / n).is_dir() else "") for n in names if n not in SEQUENCE_NAMES]
    if others:
        raise InputError(f"{out}: an earlier sequence that also holds {', '.join(others)}, which hoi synth does "
                         "not write; replacing the folder would delete them, so move them or name a new folder")
    stage = staging_dir(out)  # known to remove_staged from its first moment
    try:
        yield stage
        put_in_place(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        _staged.discard(stage)


def _earlier_sequence(out: Path) -> bool:
    try:
        meta = json.loads((out / "meta.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(meta, dict) and "occlusion_ratio" in meta and (out / "gt").is_dir()


def sample_box_surface(size, n: int, rng: np.random.Generator) -> np.ndarray:
    half = np.asarray(size, float) / 2
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, (n, 3))
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    pts[np.arange(n), axis] = sign
    return pts * half


def synth_sequence(out: str | Path, frames: int = 48, seed: int = 0, size: tuple[int, int] = (240, 320),
                   prompt: str | None = None, target: str = "object", points: str = "estimated") -> Path:
    """A procedural HOI sequence with exact ground truth; `size` is (height, width).

    target "object": the box is the target, the figure carrying it the occluder; with camera.json, and points/ that
    are an estimator's (perturb.estimated_points; the exact ones in gt/points/), or exact with points="exact".
    target "human": the figure is the target (non-rigid), the box, held in front of it, the occluder; its posed mesh
    of every frame goes to body.npz (camera frame, one topology: the figure's box parts) as a body estimator would
    give it (perturb.estimated_body; the exact one in gt/body.npz), or exact with points="exact"; camera.json has K
    with identity poses (the body is in the camera frame); no points/."""
    from trimesh import PointCloud

    from .perturb import estimated_body, estimated_points

    if target not in ("object", "human"):
        raise ValueError(f"target {target!r}; expected object or human")
    if points not in ("estimated", "exact"):
        raise ValueError(f"points {points!r}; expected estimated or exact")
    prompt = prompt or ("a box" if target == "object" else "a person")
    human = target == "human"

    final = Path(out)
    with staged_sequence(final) as out:
        H, W = size
        rng = np.random.default_rng(seed)
        f = 1.1 * W
        K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
        box = rng.uniform([0.7, 0.55, 0.4], [0.9, 0.7, 0.55])
        textures = scene_textures(rng)
        z_bg, z_obj, z_fig = (9.0, 2.3, 3.2) if human else (9.0, 3.2, 2.3)
        if human:  # a smaller box, held in front of the figure: it hides part of the body, not all of it
            box = box * 0.6
        bg = background_part(H, W, f, z_bg)
        ph = rng.uniform(0, 2 * np.pi, 6)
        surface = sample_box_surface(box, 3000, rng)
        # the estimator's errors from a generator of their own, so the frames do not depend on `points`
        estimated = estimated_points(surface, np.random.default_rng([seed, 3]))
        poses, stats, body = [], [], []
        span = 0.5 * z_obj * W / (2 * f)
        for t in range(frames):
            s = t / max(frames - 1, 1)
            # mostly frontal, as a carried box is: in-plane turns and a mild out-of-plane swing
            R = rotation(0.2 + 0.15 * np.sin(2 * np.pi * 0.7 * s + ph[0]), 0.1 * np.sin(2 * np.pi * 0.5 * s + ph[1]),
                         0.25 * np.sin(2 * np.pi * 0.6 * s + ph[2]))
            tr = np.array([span * (2 * s - 1), 0.15 * np.sin(2 * np.pi * s + ph[3]), z_obj + 0.3 * np.sin(2 * np.pi * s)])
            pose = _T(R, tr)
            poses.append(pose)
            obj = _box_part(box, pose, OBJECT)
            # the figure walks with the object, drifting across it so the hidden part changes
            fig_x = tr[0] * z_fig / z_obj + 0.3 * np.sin(2 * np.pi * 4.0 * s + ph[4])
            fig = figure_parts(np.array([fig_x, 0.1, z_fig]), 1.0, 2 * np.pi * 2.0 * s + ph[5],
                               reach=0.5 + 0.5 * np.sin(2 * np.pi * 0.9 * s + ph[4]))
            rgb, mat = render([bg, obj] + fig, textures, K, H, W)
            body.append(np.concatenate([p.verts for p in fig]))
            if human:
                gt_rgb, gt_mat = render([bg] + fig, textures, K, H, W)
                amodal, visible, occluder = gt_mat >= SHIRT, mat >= SHIRT, mat == OBJECT
            else:
                gt_rgb, gt_mat = render([bg, obj], textures, K, H, W)
                amodal, visible, occluder = gt_mat == OBJECT, mat == OBJECT, mat >= SHIRT
            name = frame_name(t)
            _write_png(out / "frames" / name, (rgb * 255).round().astype(np.uint8))
            _write_png(out / "masks" / "target" / name, visible)
            _write_png(out / "masks" / "occluder" / name, occluder)
            _write_png(out / "gt" / "amodal" / name, amodal)
            _write_png(out / "gt" / "target_rgb" / name, (gt_rgb * 255).round().astype(np.uint8))
            if not human:
                for d, pts in (("points", estimated if points == "estimated" else surface), ("gt/points", surface)):
                    (out / d).mkdir(parents=True, exist_ok=True)
                    PointCloud(pts).export(out / d / f"{t:05d}.ply")
            stats.append(1 - visible.sum() / max(amodal.sum(), 1))
        if human:
            poses = [np.eye(4)] * frames
            faces = np.concatenate([p.faces + 24 * i for i, p in enumerate(fig)])  # every part is a 24-vertex box
            exact = np.array(body, np.float32)
            given = estimated_body(exact, np.random.default_rng([seed, 5])) if points == "estimated" else exact
            np.savez(out / "body.npz", vertices=given, faces=faces.astype(np.int32))
            (out / "gt").mkdir(exist_ok=True)
            np.savez(out / "gt" / "body.npz", vertices=exact, faces=faces.astype(np.int32))
        (out / "camera.json").write_text(json.dumps({"K": K.tolist(), "poses": [p.tolist() for p in poses],
                                                     "points_frame": "object"}))
        name = f"synth-{seed}" if not human else f"synth-human-{seed}"
        (out / "meta.json").write_text(json.dumps({"prompt": prompt, "fps": 15, "name": name,
                                                   "occlusion_ratio": [round(float(r), 4) for r in stats]}))
    return final
