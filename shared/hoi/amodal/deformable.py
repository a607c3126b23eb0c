"""Step 2's target layer for a target that deforms: a person with an estimated body mesh (body/).

One similarity per frame pair cannot follow a person's limbs: on the synthetic human, consecutive true masks overlap
by 0.84 IoU under the best similarity, and the window's fill of the hidden pixels gains 1.7 dB over per-frame Telea
where neighbours did see them. The body mesh can follow them. A pixel of frame k on a triangle of mesh k moves to the
same point (the same barycentric coordinates) of that triangle on mesh k + 1, projected. Pixels off the mesh (an
estimator's mesh is a few % off) move as their nearest mesh pixel does. An estimated mesh also jitters by about 1% of
the body's size from frame to frame, so a translation registered on the two visible masks, as the rigid layer's
mask registration does, corrects what the mesh moved. With an estimator's meshes, consecutive true masks then overlap
by 0.91, and by 0.96 with the exact ones (BENCHMARKS.md, session 7).

Objects keep the rigid layer: their shape is rigid, and their points/ do not say how the object moved.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..body import Body
from .btf_warping import PairMotion, bbox, dilate

NEAR = 1e-3


@dataclass(frozen=True, eq=False)
class BodyPair:
    """Frames k -> k + 1 of a person's meshes (k + 1 -> k when reverse): read when a field is made, not held (an
    SMPL pair is 330 KB as float64, and a clip's pairs stay referenced)."""

    body: Body
    K: np.ndarray
    k: int
    reverse: bool = False

    def meshes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices from, vertices to, faces, K). float32, as body.npz holds them (the service turns body/ PLYs
        into one): the same motion from either form."""
        v0, v1 = (self.body.vertices(i).astype(np.float32).astype(np.float64) for i in (self.k, self.k + 1))
        return ((v1, v0) if self.reverse else (v0, v1)) + (self.body.faces, self.K)

    def reversed(self) -> "BodyPair":
        return replace(self, reverse=not self.reverse)


def body_pair(seq, k: int) -> BodyPair | None:
    """Pair k -> k + 1 of a person with body/ and a camera, else None."""
    return BodyPair(seq.body, seq.camera.K, k) if seq.body is not None and seq.camera is not None else None


def body_motions(seq):
    """What unpack_motions needs to make seq's mesh motions again: (k, j, W) -> BodyMotion (j = 0: k -> k+1)."""
    def make(k: int, j: int, W: np.ndarray | None) -> "BodyMotion":
        pair = body_pair(seq, k)
        return BodyMotion(pair.reversed() if j else pair, W, (seq.height, seq.width))
    return make


class BodyMotion(PairMotion):
    """A person's motion k -> k+1: its BodyPair and the mask registration's affine map (2x3, or None). Its dense
    field is made when first sampled and dropped by forget(): a clip's pairs of dense fields would not fit in memory
    (6.5 MB a pair at 854x480), and a chunked job hands on the 2x3 map alone (pack_motions). Dense, it takes the
    forward-backward test when composed, as flow does: the two directions' meshes and registrations disagree by up
    to a pixel, so the test drops a third of the window's sightings (hidden pixels some neighbour saw: 63% against
    97% untested), and with them the pairs whose mesh went astray. Untested, the synthetic person scored 16.21 dB
    over its hidden pixels but 92.9% IoU, against 15.98 dB and 95.1% tested."""

    def __init__(self, pair: BodyPair, registration: np.ndarray | None, size: tuple[int, int],
                 field: np.ndarray | None = None):
        super().__init__(field, None, size)
        self.pair, self.registration = pair, registration

    @property
    def flow(self) -> np.ndarray:
        if self._flow is None:
            self._flow = _compose(_extend(*mesh_flow(*self.pair.meshes(), self.size)), self.registration)
        return self._flow

    def forget(self) -> None:
        self._flow = None


def mesh_flow(v0: np.ndarray, v1: np.ndarray, faces: np.ndarray, K: np.ndarray,
              size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(flow [H, W, 2] float32, on [H, W] bool): where each pixel covered by mesh v0 goes on mesh v1 (same faces,
    camera coordinates), and which pixels mesh v0 covers. The nearest triangle wins, drawn far to near."""
    h, w = size
    z0 = v0[faces, 2]
    front = (z0 > NEAR).all(1) & (v1[faces, 2] > NEAR).all(1)
    order = np.flatnonzero(front)[np.argsort(-z0[front].mean(1), kind="stable")]
    uv0 = v0 @ K.T
    px0 = uv0[:, :2] / np.maximum(uv0[:, 2:3], NEAR)
    ids = np.zeros((h, w), np.int32)  # face + 1, 0 where no face
    for f in order:  # 4 bits of sub-pixel precision, as the body's silhouette (occlusion.mesh_mask)
        cv2.fillConvexPoly(ids, np.round(px0[faces[f]] * 16).astype(np.int32), int(f) + 1, cv2.LINE_8, 4)
    on = ids > 0
    flow = np.zeros((h, w, 2), np.float32)
    if not on.any():
        return flow, on
    ys, xs = np.nonzero(on)
    f = faces[ids[ys, xs] - 1]  # [N, 3] vertex indices
    a, b, c = px0[f[:, 0]], px0[f[:, 1]], px0[f[:, 2]]
    p = np.stack([xs, ys], 1).astype(np.float64)
    # barycentric coordinates of the pixel in its projected triangle, kept inside it (a pixel on an edge)
    d = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    l1 = ((p[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (p[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])) / d
    l2 = ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[:, 0] - a[:, 0])) / d
    bary = np.clip(np.stack([1 - l1 - l2, l1, l2], 1), 0, None)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    moved = np.einsum("nk,nkd->nd", bary, v1[f]) @ K.T
    moved = moved[:, :2] / np.maximum(moved[:, 2:3], NEAR)
    flow[ys, xs] = (moved - p).astype(np.float32)
    return flow, on


def _extend(flow: np.ndarray, on: np.ndarray) -> np.ndarray:
    """Every pixel off the mesh takes the flow of its nearest pixel on it."""
    if on.all():
        return flow
    _, label = cv2.distanceTransformWithLabels((~on).astype(np.uint8), cv2.DIST_L2, 5,
                                               labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(on)
    at = np.zeros((label.max() + 1, 2), np.float32)
    at[label[ys, xs]] = flow[ys, xs]
    return at[label]


def _mask_registration(flow: np.ndarray, src_visible: np.ndarray, src_occluder: np.ndarray, dst_visible: np.ndarray,
                       dst_occluder: np.ndarray, occluder_margin: int = 3) -> np.ndarray | None:
    """The translation W (2x3, frame pixels) that lines src's visible mask up with dst's once dst's is brought over by
    `flow`: ECC on the blurred masks over the target's box, counting only pixels that neither (grown) occluder
    covers. None when there is nothing to correlate."""
    box = bbox(src_visible | dst_visible)
    if box is None:
        return None
    h, w = src_visible.shape
    m = 16
    y0, y1, x0, x1 = max(0, box[0] - m), min(h, box[1] + m), max(0, box[2] - m), min(w, box[3] + m)
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    fx, fy = gx + flow[y0:y1, x0:x1, 0], gy + flow[y0:y1, x0:x1, 1]
    dst = cv2.remap(dst_visible.astype(np.float32), fx, fy, cv2.INTER_LINEAR)
    dst_ok = cv2.remap((~dilate(dst_occluder, occluder_margin)).astype(np.uint8), fx, fy, cv2.INTER_NEAREST)
    src_ok = (~dilate(src_occluder, occluder_margin))[y0:y1, x0:x1].astype(np.uint8)
    src = cv2.GaussianBlur(src_visible[y0:y1, x0:x1].astype(np.float32), (0, 0), 1.5)
    dst = cv2.GaussianBlur(dst, (0, 0), 1.5)
    W = np.eye(2, 3, dtype=np.float32)
    try:  # kept only where it lines the masks up better than the mesh alone, as register_masks does
        rho0 = cv2.computeECC(src, dst, src_ok & dst_ok)
        rho, W = cv2.findTransformECCWithMask(src, dst, src_ok, dst_ok, W, cv2.MOTION_TRANSLATION,
                                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4), 1)
    except cv2.error:
        return None
    if not rho > rho0:
        return None
    W = W.astype(np.float64)
    W[:, 2] += W[:, :2] @ np.array([-x0, -y0]) + np.array([x0, y0])  # box pixels -> frame pixels
    return W if np.isfinite(W).all() else None


def _compose(flow: np.ndarray, W: np.ndarray | None) -> np.ndarray:
    """p -> W p, then along flow."""
    if W is None:
        return flow
    h, w = flow.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    px = (W[0, 0] * gx + W[0, 1] * gy + W[0, 2]).astype(np.float32)
    py = (W[1, 0] * gx + W[1, 1] * gy + W[1, 2]).astype(np.float32)
    moved = cv2.remap(flow, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.stack([px - gx, py - gy], -1) + moved


def body_motion(pair: BodyPair, src_visible: np.ndarray, src_occluder: np.ndarray, dst_visible: np.ndarray,
                dst_occluder: np.ndarray) -> BodyMotion | None:
    """The deformable layer's motion of `pair` from the two frames' masks (None when the mesh covers no pixel of the
    source frame)."""
    size = src_visible.shape
    flow, on = mesh_flow(*pair.meshes(), size)
    if not on.any():
        return None
    flow = _extend(flow, on)
    W = _mask_registration(flow, src_visible, src_occluder, dst_visible, dst_occluder)
    return BodyMotion(pair, W, size, _compose(flow, W))


def person_motions(pair: BodyPair | None, a: tuple, b: tuple) -> tuple[BodyMotion, BodyMotion] | None:
    """Motions k -> k+1 and back of a person from a = (frame, visible, occluder) of k and b the same of k+1; None
    when there is no pair (not a person with body/) or its mesh covers neither frame (the rigid layer then)."""
    if pair is None:
        return None
    forward = body_motion(pair, a[1], a[2], b[1], b[2])
    backward = body_motion(pair.reversed(), b[1], b[2], a[1], a[2]) if forward is not None else None
    return (forward, backward) if backward is not None else None
