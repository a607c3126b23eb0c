"""A small z-buffer triangle rasteriser in numpy, for the synthetic ground-truth sequences (no OpenGL needed).

rasterize(verts [V, 3] camera coordinates, faces [F, 3], attrs [F, 3, A] per face corner, K [3, 3], H, W)
-> depth [H, W] (inf where empty), face [H, W] int (-1 where empty), attr [H, W, A] perspective-correct.
"""
from __future__ import annotations

import numpy as np


def rasterize(verts: np.ndarray, faces: np.ndarray, attrs: np.ndarray, K: np.ndarray, height: int, width: int,
              near: float = 1e-3):
    depth = np.full((height, width), np.inf)
    face_id = np.full((height, width), -1, np.int64)
    out = np.zeros((height, width, attrs.shape[-1]))
    z = verts[:, 2]
    uv = verts @ K.T
    px = uv[:, :2] / np.maximum(uv[:, 2:3], near)
    for f, (i, j, k) in enumerate(faces):
        if min(z[i], z[j], z[k]) <= near:
            continue  # behind the camera: the scenes here never straddle the near plane
        a, b, c = px[i], px[j], px[k]
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(area) < 1e-9:
            continue
        x0, x1 = max(int(np.floor(min(a[0], b[0], c[0]))), 0), min(int(np.ceil(max(a[0], b[0], c[0]))) + 1, width)
        y0, y1 = max(int(np.floor(min(a[1], b[1], c[1]))), 0), min(int(np.ceil(max(a[1], b[1], c[1]))) + 1, height)
        if x0 >= x1 or y0 >= y1:
            continue
        gx, gy = np.meshgrid(np.arange(x0, x1) + 0.0, np.arange(y0, y1) + 0.0)  # pixel centres at integers
        w0 = ((b[0] - gx) * (c[1] - gy) - (b[1] - gy) * (c[0] - gx)) / area
        w1 = ((c[0] - gx) * (a[1] - gy) - (c[1] - gy) * (a[0] - gx)) / area
        w2 = 1.0 - w0 - w1
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        if not inside.any():
            continue
        # perspective-correct interpolation: interpolate attr / z and 1 / z in screen space
        iz = w0 / z[i] + w1 / z[j] + w2 / z[k]
        d = np.where(inside, 1.0 / np.where(inside, iz, 1.0), np.inf)
        region = depth[y0:y1, x0:x1]
        win = inside & (d < region)
        if not win.any():
            continue
        region[win] = d[win]
        face_id[y0:y1, x0:x1][win] = f
        dw = d[win]
        p0, p1, p2 = w0[win] / z[i] * dw, w1[win] / z[j] * dw, w2[win] / z[k] * dw
        out[y0:y1, x0:x1][win] = p0[:, None] * attrs[f, 0] + p1[:, None] * attrs[f, 1] + p2[:, None] * attrs[f, 2]
    return depth, face_id, out
