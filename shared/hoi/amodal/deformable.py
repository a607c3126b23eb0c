"""Step 2's target layer for a target that deforms: a person with an estimated body mesh (body/).

One similarity per frame pair cannot follow a person's limbs: on the synthetic human, consecutive true masks overlap
by 0.84 IoU under the best similarity, and the window's fill of the hidden pixels gains 1.7 dB over per-frame Telea
where neighbours did see them. The body mesh can follow them. An estimator's mesh is a few % off in scale and place
and jitters by about 1% of the body from frame to frame, so each frame's mesh is first moved onto that frame's visible
mask (fit_camera: a translation of its projection). Then a pixel of frame k on a triangle of mesh k moves to the same
point (the same barycentric coordinates) of that triangle on mesh k + 1, both projected by their frames' cameras.
Pixels off the mesh move as their nearest mesh pixel does. The fitted silhouette is also the person's shape where it
is hidden (pipeline._frame_masks). BENCHMARKS.md, session 8, has the figures.

Objects keep the rigid layer: their shape is rigid, and their points/ do not say how the object moved.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import cv2
import numpy as np

from ..body import Body
from .btf_warping import PairMotion, bbox, dilate

NEAR = 1e-3


@dataclass(frozen=True, eq=False)
class BodyPair:
    """Frames k -> k + 1 of a person's meshes (k + 1 -> k when reverse), each with its frame's camera (fit_camera):
    the meshes are read when a field is made, not held (an SMPL pair is 330 KB as float64, and a clip's pairs stay
    referenced)."""

    body: Body
    K0: np.ndarray  # frame k's camera
    K1: np.ndarray  # frame k + 1's
    k: int
    reverse: bool = False

    def meshes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices from, vertices to, faces, K from, K to). float32, as body.npz holds them (the service turns
        body/ PLYs into one): the same motion from either form."""
        v0, v1 = (self.body.vertices(i).astype(np.float32).astype(np.float64) for i in (self.k, self.k + 1))
        if self.reverse:
            return v1, v0, self.body.faces, self.K1, self.K0
        return v0, v1, self.body.faces, self.K0, self.K1

    def reversed(self) -> "BodyPair":
        return replace(self, reverse=not self.reverse)


def fit_camera(body: Body, K: np.ndarray, t: int, visible: np.ndarray, occluder: np.ndarray) -> np.ndarray:
    """Frame t's camera for the person's mesh: K with its principal point moved so that the mesh's silhouette lines
    up with the visible mask (a translation by ECC over the pixels the grown occluder leaves, kept only where it lines
    them up better). A body estimator's mesh is a few % off in scale and place, and jitters by about 1% of the body
    from frame to frame; moved onto the mask, a pixel of the frame lies on the part of the mesh it shows, so the
    mesh's motion is that part's motion, and the silhouette is the person's shape where it is hidden. Where nothing
    can be fitted (no visible mask, the mesh out of view, ECC failing or lining them up no better) K comes back as it
    is: frame by frame, so that no chunking of a job changes a frame's camera, though such a frame's pair motions then
    carry its neighbours' shifts."""
    from .occlusion import mesh_mask

    h, w = visible.shape
    sil = mesh_mask(body.vertices(t).astype(np.float32), body.faces, K, h, w)
    box = bbox(sil | visible)
    if not sil.any() or not visible.any():
        return K
    # ECC on the blurred masks over their box and a margin, counting only the pixels the grown occluder leaves
    m = 16
    y0, y1, x0, x1 = max(0, box[0] - m), min(h, box[1] + m), max(0, box[2] - m), min(w, box[3] + m)
    mask, shape = (cv2.GaussianBlur(a[y0:y1, x0:x1].astype(np.float32), (0, 0), 1.5) for a in (visible, sil))
    seen = (~dilate(occluder, 3))[y0:y1, x0:x1].astype(np.uint8)
    W = np.eye(2, 3, dtype=np.float32)
    try:  # `seen` is in the mask's pixels (the template's), not the moving silhouette's
        rho0 = cv2.computeECC(mask, shape, seen)
        rho, W = cv2.findTransformECCWithMask(mask, shape, seen, np.ones_like(seen), W, cv2.MOTION_TRANSLATION,
                                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4), 1)
    except cv2.error:
        return K
    if not rho > rho0 or not np.isfinite(W).all():
        return K
    K = K.astype(np.float64)  # a copy
    K[:2, 2] -= W[:, 2]  # the silhouette read at p + s lines up with the mask at p: the mesh moves by -s
    return K


class FittedBody:
    """A person's meshes each moved onto its frame's mask, for what poses the meshes in 3-D (the avatar) and so cannot
    take a camera per frame: vertices(t) are translated parallel to the image plane so that their projection moves as
    fit_camera's principal-point shift does (exactly at the mesh's mean depth, to a few % of the shift elsewhere).
    mask(t): frame t's target mask to fit to (the completed frame's alpha: its hidden part is the fitted silhouette).
    The Body's other fields are its own."""

    def __init__(self, body: Body, K: np.ndarray, mask: Callable[[int], np.ndarray]):
        self.body, self.K, self.mask = body, K, mask
        self.faces, self.n_vertices, self.n_frames, self.source = body.faces, body.n_vertices, body.n_frames, body.source
        self._offset: dict[int, np.ndarray] = {}

    def vertices(self, t: int) -> np.ndarray:
        v = self.body.vertices(t)
        if t not in self._offset:
            m = self.mask(t)
            shift = fit_camera(self.body, self.K, t, m, np.zeros_like(m))[:2, 2] - self.K[:2, 2]
            z = float(v[:, 2].mean())
            self._offset[t] = np.array([shift[0] * z / self.K[0, 0], shift[1] * z / self.K[1, 1], 0.0])
        return v + self._offset[t]


def body_pair(seq, k: int, camera: Callable[[int], np.ndarray] | None = None) -> BodyPair | None:
    """Pair k -> k + 1 of a person with body/ and a camera, else None. camera(t): frame t's fitted camera (a window
    keeps them; default: fit_camera from seq's masks)."""
    if seq.body is None or seq.camera is None:
        return None
    if camera is None:
        camera = lambda t: fit_camera(seq.body, seq.camera.K, t, seq.target_mask(t), seq.occluder_mask(t))  # noqa: E731
    return BodyPair(seq.body, camera(k), camera(k + 1), k)


def body_motions(seq):
    """What unpack_motions needs to make seq's mesh motions again: (k, j, cameras) -> BodyMotion (j = 0: k -> k+1;
    cameras: the two frames' fitted K, as the flow stage fitted them)."""
    def make(k: int, j: int, cameras: np.ndarray) -> "BodyMotion":
        pair = BodyPair(seq.body, cameras[0], cameras[1], k)
        return BodyMotion(pair.reversed() if j else pair, (seq.height, seq.width))
    return make


class BodyMotion(PairMotion):
    """A person's motion k -> k+1: its BodyPair. Its dense field is made when first sampled and dropped by forget(): a
    clip's pairs of dense fields would not fit in memory (6.5 MB a pair at 854x480), and a chunked job hands on the
    two cameras alone (pack_motions). Dense, it takes the forward-backward test when composed, as flow does: on the
    synthetic person the test drops the sightings along a mesh gone astray: IoU 96.4% and 18.6 dB over the hidden
    pixels, against 93.3% and 18.5 dB untested."""

    def __init__(self, pair: BodyPair, size: tuple[int, int], field: np.ndarray | None = None):
        super().__init__(field, None, size)
        self.pair = pair

    @property
    def flow(self) -> np.ndarray:
        if self._flow is None:
            self._flow = _extend(*mesh_flow(*self.pair.meshes(), self.size))
        return self._flow

    def forget(self) -> None:
        self._flow = None


def mesh_flow(v0: np.ndarray, v1: np.ndarray, faces: np.ndarray, K0: np.ndarray, K1: np.ndarray,
              size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(flow [H, W, 2] float32, on [H, W] bool): where each pixel covered by mesh v0 (projected by K0) goes on mesh v1
    (same faces, camera coordinates, projected by K1), and which pixels mesh v0 covers. The nearest triangle wins,
    drawn far to near."""
    h, w = size
    z0 = v0[faces, 2]
    front = (z0 > NEAR).all(1) & (v1[faces, 2] > NEAR).all(1)
    order = np.flatnonzero(front)[np.argsort(-z0[front].mean(1), kind="stable")]
    uv0 = v0 @ K0.T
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
    moved = np.einsum("nk,nkd->nd", bary, v1[f]) @ K1.T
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


def body_motion(pair: BodyPair, size: tuple[int, int]) -> BodyMotion | None:
    """The deformable layer's motion of `pair` (None when the mesh covers no pixel of the source frame)."""
    flow, on = mesh_flow(*pair.meshes(), size)
    return BodyMotion(pair, size, _extend(flow, on)) if on.any() else None


def person_motions(pair: BodyPair | None, size: tuple[int, int]) -> tuple[BodyMotion, BodyMotion] | None:
    """Motions k -> k+1 and back of a person; None when there is no pair (not a person with body/) or its mesh
    covers neither frame (the rigid layer then)."""
    if pair is None:
        return None
    forward = body_motion(pair, size)
    backward = body_motion(pair.reversed(), size) if forward is not None else None
    return (forward, backward) if backward is not None else None
