"""Step 4 of the method: template-free occlusion identification.

M_projected: a temporal estimate from the window (the target's visible masks of the neighbours warped into t, a point
counting as target when most neighbours that saw it, target or background, not occluder, saw the target, each
neighbour weighted by how well it lines up with frame t's own visible mask), united with the projected full shape
where there is one: the concave hull (alpha shape) of the projected point cloud when points/ and camera.json exist,
or the silhouette of the posed body mesh of a human target with body/ (projected by camera.json's K moved so that
the mesh lines up with the frame's visible mask: deformable.fit_camera). An estimator's shape
misses parts and is a few % off; the masks know where the target was seen. Where no neighbour observed a point, the
clip's shape memory (shape_memory.py) and two shape priors decide: silhouette_closure bridges a narrow occluder,
boundary_fill carries a wide one's edge inwards where no frame of the clip observed it.

M_union = M_visible | (M_projected & dilate(M_occluder)); outside the occluder the target is observed directly, so
the visible mask is the truth there. M_occlusion = M_union & dilate(M_occluder): the dilation keeps occluder pixels
at its edge from leaking into the result, the main cause of bad completions.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import Delaunay

from .btf_warping import WarpedSupport, bbox, dilate


def project_points(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N, 3] camera coordinates -> [M, 2] pixel coordinates of the points in front of the camera."""
    pts = points_cam[points_cam[:, 2] > 1e-6]
    uv = pts @ K.T
    return uv[:, :2] / uv[:, 2:3]


def alpha_shape_mask(uv: np.ndarray, height: int, width: int, alpha_factor: float = 4.0,
                     max_points: int = 4000) -> np.ndarray:
    """Rasterised alpha shape of 2D points: the Delaunay triangles whose circumradius is below
    alpha_factor x the median circumradius (so the threshold follows the point density)."""
    mask = np.zeros((height, width), np.uint8)
    if len(uv) < 3:
        return mask > 0
    # one point per pixel is all the hull needs; the order is fixed so the result is repeatable
    px = np.unique(np.round(uv).astype(np.int64), axis=0)
    if len(px) > max_points:
        px = px[np.linspace(0, len(px) - 1, max_points).astype(np.int64)]
    if len(px) < 3:
        return mask > 0
    try:
        tri = Delaunay(px.astype(np.float64))
    except Exception:  # all points collinear
        return mask > 0
    a, b, c = (px[tri.simplices[:, i]].astype(np.float64) for i in range(3))
    la, lb, lc = np.linalg.norm(b - c, axis=1), np.linalg.norm(a - c, axis=1), np.linalg.norm(a - b, axis=1)
    area = 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    radius = la * lb * lc / np.maximum(4 * area, 1e-9)
    keep = radius < alpha_factor * np.median(radius)
    polys = list(np.stack([a, b, c], 1)[keep].astype(np.int32).reshape(-1, 3, 1, 2))
    cv2.fillPoly(mask, polys, 1)
    cv2.polylines(mask, polys, True, 1)  # fillPoly leaves slivers of thin triangles unfilled
    return mask > 0


NEAR = 1e-3  # the near plane, in the mesh's units (metres for a body model): what is closer is not drawn


def mesh_mask(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """The silhouette of a mesh given in camera coordinates (body/: the human target's posed body): every triangle in
    front of the camera filled, one at a time (cv2.fillPoly would fill overlapping triangles even-odd, leaving the
    body's front and back to cancel out). A triangle that crosses the near plane, or whose corners project far
    outside the frame, is clipped first (at the plane in 3D, then at a band around the frame in the image), so its
    part inside the frame keeps its shape."""
    mask = np.zeros((height, width), np.uint8)
    vertices = np.asarray(vertices, np.float64)
    z = vertices[faces, 2]
    uv = vertices @ K.T
    px = uv[:, :2] / np.maximum(uv[:, 2:3], NEAR)
    lo, hi = -float(max(height, width)), 2.0 * max(height, width)
    inside = (z > NEAR).all(1) & (px[faces] > lo).all((1, 2)) & (px[faces] < hi).all((1, 2))
    for t in np.round(px[faces[inside]] * 16).astype(np.int32):  # 4 bits of sub-pixel precision
        cv2.fillConvexPoly(mask, t, 1, cv2.LINE_8, 4)
    for f in faces[~inside & (z > NEAR).any(1)]:
        poly = _clip(vertices[f], lambda p: p[2] - NEAR)  # in front of the near plane
        if len(poly) < 3:
            continue
        q = poly @ K.T
        poly = q[:, :2] / q[:, 2:3]
        for axis, bound, sign in ((0, lo, 1), (0, hi, -1), (1, lo, 1), (1, hi, -1)):  # the band around the frame
            poly = _clip(poly, lambda p, a=axis, b=bound, s=sign: s * (p[a] - b))
            if len(poly) < 3:
                break
        else:
            cv2.fillConvexPoly(mask, np.round(poly * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    return mask > 0


def _clip(poly: np.ndarray, side) -> np.ndarray:
    """Sutherland-Hodgman: the part of a convex polygon [N, D] where side(point) >= 0."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        sa, sb = side(a), side(b)
        if sa >= 0:
            out.append(a)
        if (sa >= 0) != (sb >= 0):
            out.append(a + (b - a) * (sa / (sa - sb)))
    return np.array(out).reshape(-1, poly.shape[1])


def temporal_projected_mask(support: WarpedSupport, visible: np.ndarray, occluder: np.ndarray,
                            min_share: float = 0.5, occluder_dilation: int = 3,
                            unobserved: np.ndarray | None = None) -> np.ndarray:
    """Amodal estimate from the window: the weighted share of observing neighbours that saw the target at each point;
    where no neighbour observed a point, `unobserved` (the clip's shape memory) decides, when given.

    A neighbour's weight is its agreement with frame t itself, the IoU between its warped visible mask and t's
    visible mask over the points both frames see, to the fourth power: one whose chain of pair motions went astray
    (the target deformed, or hid for a few frames) hardly counts, instead of outvoting the neighbours that line up.
    The fourth power, not the square, because on a thin target the far neighbours still agree fairly well: on
    bmx-trees' rims and tubes the median IoU falls from 0.72-0.76 a frame away to 0.35-0.43 seven frames away, so
    squared a far one kept a fifth to a third of a near one's weight, and two of them outvoted it (real suite: IoU
    +0.1 on average and up to +0.5 on bmx-trees over the square, and no IoU lost with a segmenter's noisy masks;
    BENCHMARKS.md, session 23). With nothing to compare (t's target wholly hidden) every neighbour counts the same.
    """
    if len(support.taus) == 0:
        return np.zeros(support.visible.shape[1:], bool) if unobserved is None else unobserved.copy()
    seen = (~dilate(occluder, occluder_dilation)).astype(np.float32)
    vis_t = visible.astype(np.float32) * seen
    V, O = support.visible, support.observed  # V implies O
    inter = np.einsum("khw,hw->k", V, vis_t)
    union = np.einsum("khw,hw->k", O, vis_t) + np.einsum("khw,hw->k", V, seen) - inter
    weight = np.where(union > 0, (inter / np.maximum(union, 1e-9)) ** 4, 1.0).astype(np.float32)
    votes = np.tensordot(weight, V, 1)
    observed = np.tensordot(weight, O, 1)
    est = (observed > 1e-6) & (votes >= min_share * observed)
    if unobserved is not None:  # the window saw target or background there: it knows better than the clip's memory
        est |= (observed <= 1e-6) & unobserved
    est = cv2.morphologyEx(est.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return est > 0


def silhouette_closure(visible: np.ndarray, occluder: np.ndarray, max_radius: int = 40) -> np.ndarray:
    """The shape prior for a part that no frame saw: the target's silhouette closed across the occluder. A morphological
    closing of the visible mask with a disk as wide as the occluder is thick bridges the target wherever it shows on
    both sides of the occluder (a hand over the middle of an object), and adds nothing where it shows on one side only
    (fingers that reach past the object's edge). Kept inside the occluder: outside, the visible mask is the truth."""
    b = bbox(occluder)
    if b is None or not visible.any():
        return np.zeros_like(visible)
    # the thickness over the occluder's box and a ring of background around it, where every pixel's nearest
    # background pixel is
    ring = np.s_[max(0, b[0] - 1):b[1] + 1, max(0, b[2] - 1):b[3] + 1]
    thick = cv2.distanceTransform(occluder[ring].astype(np.uint8), cv2.DIST_L2, 3).max()
    r = float(min(max_radius, np.ceil(thick) + 2))
    pad = int(r) + 1  # so that the closing does not stop at the box's edge
    v = cv2.copyMakeBorder(visible.astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    # the closing over the occluder's box grown by 2r + 2 alone: a point of the occluder is closed by what lies
    # within 2r of it, and at 2r + 2 from the edge of the part computed nothing depends on the edge
    m = 2 * pad
    near = np.s_[max(0, b[0] + pad - m):b[1] + pad + m, max(0, b[2] + pad - m):b[3] + pad + m]
    # dilation then erosion by a disk of radius r, each as a threshold of an exact Euclidean distance transform: a
    # morphological closing with an 81-pixel disk kernel took 15 ms a frame at 854x480, these take the same at any r
    dilated = cv2.distanceTransform(1 - v[near], cv2.DIST_L2, cv2.DIST_MASK_PRECISE) <= r
    closed = np.zeros(v.shape, bool)
    closed[near] = cv2.distanceTransform(dilated.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) > r
    return closed[pad:-pad, pad:-pad] & occluder


def boundary_fill(visible: np.ndarray, occluder: np.ndarray, ring: int = 8) -> np.ndarray:
    """The shape prior for a part under a wide occluder that no frame of the clip observed: what lies along the
    occluder's edge, target or background, carried inwards. The labels of a ring of `ring` px around the occluder
    (1 where the target shows, 0 elsewhere) are interpolated across it by push-pull (averaged down an image pyramid
    where known, then filled back up from the coarser levels where not), and the occluder's points over 1/2 are target.
    A palm over the middle of a car, with car all round its edge, is filled; fingers that reach past the target's
    outline, with background round them, are not; where the edge is half target, half background, the boundary
    between them runs smoothly across. The closure bridges only a gap of up to 2 x 40 px, which a hand holding a
    large object is wider than. A few ms a frame at 854x480 (cv2.inpaint's Telea gave about the same mask at 70 ms).
    Wrong where the target's outline turns under the occluder (a swan's neck under a palm is cut straight), so the
    pipeline uses it only where no frame observed a point, target or background."""
    b = bbox(occluder)
    if b is None or not visible.any():
        return np.zeros_like(visible)
    H, W = visible.shape
    y0, y1, x0, x1 = max(0, b[0] - ring - 1), min(H, b[1] + ring + 1), max(0, b[2] - ring - 1), min(W, b[3] + ring + 1)
    occ = occluder[y0:y1, x0:x1]
    known = (dilate(occ, ring) & ~occ).astype(np.float32)
    value = visible[y0:y1, x0:x1] * known  # premultiplied by its weight, as every level below
    levels = []
    while max(value.shape) > 1:
        levels.append((value, known))
        size = ((value.shape[1] + 1) // 2, (value.shape[0] + 1) // 2)
        value = cv2.resize(value, size, interpolation=cv2.INTER_AREA)
        known = cv2.resize(known, size, interpolation=cv2.INTER_AREA)
        # a coarse cell is as known as its best-known quarter, so the weights do not fade towards the coarsest level
        scale = np.minimum(1.0, 4 * known) / np.maximum(known, 1e-12)
        value, known = value * scale, known * scale
    estimate = value / np.maximum(known, 1e-12)
    for value, known in reversed(levels):  # what a level does not know, the coarser one's estimate fills
        estimate = value + (1 - known) * cv2.resize(estimate, (value.shape[1], value.shape[0]),
                                                    interpolation=cv2.INTER_LINEAR)
    out = np.zeros_like(visible)
    out[y0:y1, x0:x1] = (estimate > 0.5) & occ
    return out


def identify_occlusion(visible: np.ndarray, occluder: np.ndarray, projected: np.ndarray,
                       occluder_dilation: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(M_union, M_occlusion) from the visible mask, the occluder mask and M_projected."""
    occ = dilate(occluder, occluder_dilation)
    union = visible | (projected & occ)
    return union, union & occ
