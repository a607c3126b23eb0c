"""Splat files: the standard 3D Gaussian splatting PLY, and the compact `.splat` of web viewers.

PLY (binary little-endian, one float per property, values pre-activation as training keeps them):
x y z nx ny nz f_dc_0..2 f_rest_0..(3((d+1)^2-1)-1) opacity scale_0..2 rot_0..3, where f_rest is channel-major
(all coefficients of red, then green, then blue), normals are zero, opacity is a logit, scales are logs, and
rot is the quaternion (w, x, y, z).

.splat: 32 bytes per Gaussian, most visible first: position 3 x float32, scale 3 x float32 (activated), colour
RGBA 4 x uint8 (0.5 + C0 f_dc, and the activated opacity), rotation 4 x uint8 ((q / |q|) * 128 + 128). It keeps
only the view-independent colour, so it renders like the PLY at SH degree 0, up to the 8-bit quantisation.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .gaussians import SH_C0, Gaussians


def _property_names(degree: int) -> list[str]:
    n_rest = 3 * ((degree + 1) ** 2 - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
            + [f"f_rest_{i}" for i in range(n_rest)] + ["opacity", "scale_0", "scale_1", "scale_2"]
            + [f"rot_{i}" for i in range(4)])


def write_ply(g: Gaussians, path: str | Path) -> None:
    n = len(g)
    t = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in g.tensors().items()}
    rest = t["sh_rest"].transpose(0, 2, 1).reshape(n, -1)  # [N, K-1, 3] -> channel-major
    data = np.concatenate([t["means"], np.zeros((n, 3), np.float32), t["sh_dc"], rest,
                           t["logit_opacity"][:, None], t["log_scales"], t["quats"]], axis=1)
    names = _property_names(g.degree)
    header = "\n".join(["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
                       + [f"property float {p}" for p in names] + ["end_header"]) + "\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(data.astype("<f4").tobytes())


def read_ply(path: str | Path) -> Gaussians:
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    try:
        lines = raw[:end].decode("ascii").splitlines()
        n = next((int(l.split()[2]) for l in lines if l.startswith("element vertex")), None)
        elements = [l.split()[1] for l in lines if l.startswith("element ")]
        typed = [l.split()[1:3] for l in lines if l.startswith("property ")]
    except (UnicodeDecodeError, ValueError, IndexError):
        raise ValueError(f"{path}: a PLY header that does not parse") from None
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: expected binary_little_endian PLY")
    if n is None:
        raise ValueError(f"{path}: no 'element vertex' line in the PLY header")
    # the data is read as the vertex element's floats, first in the file: anything else would be misread
    if elements != ["vertex"]:
        raise ValueError(f"{path}: elements {elements}; a splat PLY holds the 'vertex' element alone")
    other = next((f"{k} {name}" for k, name in typed if k not in ("float", "float32")), None)  # the same type
    if other is not None:
        raise ValueError(f"{path}: property {other!r}; a splat PLY's properties are all float")
    props = [name for _, name in typed]
    body = raw[end + len(b"end_header\n"):]
    if n < 0 or len(body) < 4 * n * len(props):
        raise ValueError(f"{path}: {len(body)} bytes of data for {n} splats of {len(props)} floats: a truncated file?")
    if n == 0:
        raise ValueError(f"{path}: no splats ('element vertex 0')")
    data = np.frombuffer(body, "<f4", count=n * len(props)).reshape(n, len(props))
    col = {p: i for i, p in enumerate(props)}
    n_rest = sum(p.startswith("f_rest_") for p in props)
    degree = int(round(np.sqrt(n_rest // 3 + 1))) - 1
    for p in _property_names(degree):
        if p not in col:
            raise ValueError(f"{path}: property {p!r} missing; not a 3D Gaussian splatting PLY")
    if n_rest != 3 * ((degree + 1) ** 2 - 1):
        raise ValueError(f"{path}: {n_rest} f_rest properties; spherical harmonics of degree d have 3((d+1)^2 - 1)")
    pick = lambda names: torch.from_numpy(data[:, [col[p] for p in names]].copy())
    rest = pick([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, -1).transpose(1, 2).contiguous()
    return _checked(Gaussians(means=pick(["x", "y", "z"]), log_scales=pick(["scale_0", "scale_1", "scale_2"]),
                              quats=pick([f"rot_{i}" for i in range(4)]), logit_opacity=pick(["opacity"])[:, 0],
                              sh_dc=pick(["f_dc_0", "f_dc_1", "f_dc_2"]), sh_rest=rest, degree=degree), path)


def _checked(g: Gaussians, path) -> Gaussians:
    """A splat as read (one at least: each reader says where there is none), refused where a value, a scale as
    activated, is not finite: it rendered as nothing, or failed inside the rasteriser."""
    said = {"means": "position", "log_scales": "scale", "quats": "rotation", "logit_opacity": "opacity",
            "sh_dc": "colour", "sh_rest": "colour"}
    for name, v in g.tensors().items():
        bad = ~torch.isfinite(torch.exp(v) if name == "log_scales" else v).reshape(len(g), -1).all(1)
        if bool(bad.any()):
            raise ValueError(f"{path}: splat {int(bad.nonzero()[0])}'s {said[name]} is not finite")
    return g


SPLAT_DTYPE = np.dtype([("position", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4), ("rot", "u1", 4)])


def write_splat(g: Gaussians, path: str | Path) -> None:
    t = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in g.tensors().items()}
    opacity = 1 / (1 + np.exp(-t["logit_opacity"]))
    order = np.argsort(-np.exp(t["log_scales"].sum(1)) * opacity, kind="stable")
    out = np.zeros(len(g), SPLAT_DTYPE)
    out["position"] = t["means"][order]
    out["scale"] = np.exp(t["log_scales"][order])
    rgb = 0.5 + SH_C0 * t["sh_dc"][order]
    out["rgba"] = np.clip(np.concatenate([rgb, opacity[order][:, None]], 1) * 255, 0, 255).round()
    q = t["quats"][order]
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    out["rot"] = np.clip(q * 128 + 128, 0, 255).round()
    Path(path).write_bytes(out.tobytes())


def read_splat(path: str | Path) -> Gaussians:
    raw = Path(path).read_bytes()
    if not raw:
        raise ValueError(f"{path}: an empty file, no splats")
    if len(raw) % SPLAT_DTYPE.itemsize:
        raise ValueError(f"{path}: {len(raw)} bytes is not a whole number of 32-byte splats")
    a = np.frombuffer(raw, SPLAT_DTYPE)
    rgba = a["rgba"].astype(np.float64) / 255
    opacity = np.clip(rgba[:, 3], 1e-6, 1 - 1e-6)
    f = lambda x: torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32)
    if not (a["scale"] >= 0).all():  # 0: write_splat's float32 exp of a log-scale under about -103
        raise ValueError(f"{path}: splat {int(np.nonzero(~(a['scale'] >= 0).all(1))[0][0])}'s scale is negative or "
                         "not a number")
    return _checked(Gaussians(means=f(a["position"]), log_scales=f(np.log(a["scale"])),
                              quats=f((a["rot"].astype(np.float64) - 128) / 128),
                              logit_opacity=f(np.log(opacity / (1 - opacity))),
                              sh_dc=f((rgba[:, :3] - 0.5) / SH_C0), sh_rest=torch.zeros(len(a), 0, 3), degree=0), path)
