"""Step 2 of the method: Bidirectional Temporal Feature (BTF) warping.

For frame t and window n the support set is S(t) = {t-n .. t-1, t+1 .. t+n}, truncated at the ends of the video.
Each neighbour's features z^tau = E(I^tau) are warped into frame t. Flow from t to tau is composed from
consecutive-frame flows (2 flows per frame instead of 2n), which is also what lets a chunked job share them.

Raw flow inside the occluded region follows the occluder, not the target. `fit_target_motion` therefore builds a
target-layer motion per frame pair: a robust parametric fit (similarity, RANSAC) of the flow on the target's visible
pixels away from the occluder, so that a hidden target point is carried along with the target; then the fit is
refined by registering the two frames' visible masks (`register_masks`), which are exact where flow is not, and
registered again from the masks' centroids where the registered motion still lines them up poorly, unless the
frames' colours object (`recentre`: a fast target that the flow missed). Given the two frames, an affine fit of the
same flow replaces it where it matches the frames' colours better and the masks about as well (`choose_motion`): a
car that turns or recedes changes its shape in the image, which a similarity cannot follow. A person with body/ is
carried by its mesh instead, which deforms with it (deformable.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def support_set(t: int, n: int, n_frames: int) -> list[int]:
    """S(t): the n frames before and after t that exist, nearest first on each side (before, then after)."""
    before = [t - k for k in range(1, n + 1) if t - k >= 0]
    after = [t + k for k in range(1, n + 1) if t + k < n_frames]
    return before + after


class PairMotion:
    """Motion from one frame to an adjacent one as followed by a layer: a dense flow [H, W, 2]. A parametric motion
    keeps its 3x3 matrix H and makes the dense field only when it is first sampled: the flow stage of a chunked job
    stores H alone, and the field a worker downstream rebuilds from it is the same bytes."""

    def __init__(self, flow: np.ndarray | None = None, H: np.ndarray | None = None,
                 size: tuple[int, int] | None = None):
        self._flow, self.H = flow, H
        self.size = tuple(size) if size is not None else flow.shape[:2]

    @classmethod
    def parametric(cls, H: np.ndarray, size: tuple[int, int]) -> "PairMotion":
        return cls(None, H, size)

    @property
    def flow(self) -> np.ndarray:
        if self._flow is None:
            h, w = self.size
            gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            grid = np.stack([gx, gy], -1)
            moved = cv2.perspectiveTransform(grid.reshape(-1, 1, 2), self.H).reshape(h, w, 2)
            self._flow = (moved - grid).astype(np.float32)
        return self._flow

    def forget(self) -> None:
        """Drop a dense field that can be made again (a parametric motion's; deformable.BodyMotion's)."""
        if self.H is not None:
            self._flow = None

    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Displacement at positions (x, y) [h, w] float32 (pixel coordinates of the source frame). A parametric
        motion is evaluated exactly where it is asked, with no dense field and no lookup (and beyond the frame's
        edge, where a lookup would repeat the edge: such points are out of bounds for warping anyway)."""
        if self.H is not None:
            nx, ny = apply_matrix(self.H, x, y)
            return nx - x, ny - y
        d = cv2.remap(self.flow, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return d[..., 0], d[..., 1]


def apply_matrix(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H (3x3) applied to points (x, y), in the points' float32 (the matrix entries as Python floats keep it so)."""
    (a, b, c), (d, e, f), (g, h, i) = H.tolist()
    nx, ny = a * x + b * y + c, d * x + e * y + f
    if g == 0 and h == 0 and i == 1:  # affine: similarities and the fits' fallback translation
        return nx, ny
    w = g * x + h * y + i
    return nx / w, ny / w


_KERNELS = {r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) for r in range(1, 16)}


def _disk(r: int) -> np.ndarray:
    return _KERNELS[r] if r in _KERNELS else cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def dilate(mask: np.ndarray, r: int) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), _disk(r)) > 0 if r > 0 else mask.copy()


def erode(mask: np.ndarray, r: int) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), _disk(r)) > 0 if r > 0 else mask.copy()


def grow_occluders(src_occluder: np.ndarray, dst_occluder: np.ndarray, margin: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A pair's two occluders grown by a few pixels, as the steps that compare its visible masks (register_masks,
    recentre, choose_motion) leave them out: a mask's edge beside the occluder is where the occluder cut it."""
    return dilate(src_occluder, margin), dilate(dst_occluder, margin)


def fit_parametric(src: np.ndarray, flow: np.ndarray, model: str = "similarity") -> np.ndarray:
    """3x3 motion of points src [N, 2] displaced by flow [N, 2], fitted with RANSAC.

    Few degrees of freedom extrapolate best from the small visible part of a heavily occluded target, so the default
    is a similarity (rotation, scale, translation); "affine" is the other candidate of choose_motion.
    OpenCV's RANSAC seeds its own generator with a constant, so every fit is repeatable run to run.
    """
    H = np.eye(3)
    dst = src + flow
    if len(src) >= 12:
        if model == "affine":
            M, _ = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=1.5, maxIters=500)
        else:
            M, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=1.5, maxIters=500)
        if M is not None and np.isfinite(M).all() and abs(np.linalg.det(M[:2, :2])) > 0.2:
            H[: M.shape[0]] = M
            return H
    if len(src):
        H[:2, 2] = np.median(flow, axis=0)
    return H


def fit_target_motion(flow: np.ndarray, target_visible: np.ndarray, occluder: np.ndarray,
                      dst_visible: np.ndarray | None = None, dst_occluder: np.ndarray | None = None,
                      frames: tuple[np.ndarray, np.ndarray] | None = None) -> PairMotion:
    """Target-layer motion of one frame pair, from its dense flow, the source frame's masks and, when given, the
    destination frame's masks.

    Trusted: the target's visible pixels away from the occluder's edge, where the flow follows the target. The
    parametric motion fitted there with RANSAC is the layer's motion everywhere: a hidden point moves with the target,
    and the composed chain stays smooth. (Keeping the dense flow on the trusted pixels, or interpolating its residual
    into the hidden region, scored worse on the synthetic suite: DIS flow near an occluder is not clean enough.)
    With the destination's masks the fit is then refined by registering the two visible masks (from the identity
    when no pixel is trusted: the masks are all there is then). With the two frames (source, destination) as well,
    an affine fit of the flow is the other candidate (choose_motion).
    """
    stride = 4  # every 4th pixel each way: RANSAC needs no more
    trusted = erode(target_visible, 2) & ~dilate(occluder, 6)
    ys, xs = np.nonzero(trusted[::stride, ::stride])
    ys, xs = ys * stride, xs * stride
    if len(xs) == 0 and dst_visible is None:
        return PairMotion(flow)
    src, moved = np.stack([xs, ys], 1).astype(np.float32), flow[ys, xs]
    H = fit_parametric(src, moved)
    if dst_visible is None:
        return PairMotion.parametric(H, flow.shape[:2])
    grown = grow_occluders(occluder, dst_occluder)  # once for the three steps that compare the visible masks
    H = recentre(register_masks(H, target_visible, occluder, dst_visible, dst_occluder, grown=grown),
                 target_visible, occluder, dst_visible, dst_occluder,
                 None if frames is None else (frames, trusted), grown=grown)
    if frames is not None and len(xs):
        H = choose_motion([H, fit_parametric(src, moved, "affine")], frames, trusted,
                          (target_visible, occluder), (dst_visible, dst_occluder), grown=grown)
    return PairMotion.parametric(H, flow.shape[:2])


def flow_box(visible: list[np.ndarray], margin: int = 64) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1): the box around the targets' visible pixels in both frames of a pair, grown by margin pixels,
    where the flow that fit_target_motion reads is computed (None, the whole frame, when no target is in view: no
    pixel is trusted then, and the fit starts from the identity). Both frames' pixels are in it, so the motion
    between them is too. The margin is the background the flow sees around the target: DIS's coarse levels and its
    variational refinement read it, and at 32 px the flow on the target was worse (synth-1 lost 1.6 dB on its
    hidden pixels, bmx-trees-bars 1.35 IoU points; BENCHMARKS.md, session 25)."""
    return grown_union(map(bbox, visible), *visible[0].shape, margin)


def choose_motion(candidates: list[np.ndarray], frames: tuple[np.ndarray, np.ndarray], trusted: np.ndarray,
                  src_masks: tuple[np.ndarray, np.ndarray], dst_masks: tuple[np.ndarray, np.ndarray],
                  mask_tolerance: float = 0.01, grown: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The first candidate (the registered similarity), unless a later one brings the destination frame's colours
    closer to the source's on the trusted pixels and lines the visible masks up within mask_tolerance of its IoU.

    Each test covers what the other misses. The colours see the target's inside, where a car that turns or recedes
    changes its shape in the image: an affine fit there gained 2.1 dB over the hidden pixels of car-roundabout-bars.
    The masks see thin parts over a moving background (a bicycle), where DIS smooths the background's motion
    across them and the colours of a few pixels decide little: there the affine fit lost 2.8 IoU points on
    bmx-trees-hand when the colours alone chose. `grown`: grow_occluders' of the two occluders, where the caller has
    them."""
    points = _trusted_grey(frames[0], trusted)  # the source's side, the same for every candidate
    colours = [_colour_error(H, points, frames[1], dst_masks[1]) for H in candidates]
    grown = grown or grow_occluders(src_masks[1], dst_masks[1])  # once for every candidate
    overlap = [_mask_overlap(H, src_masks[0], dst_masks[0], *grown) for H in candidates]
    best = 0
    for i in range(1, len(candidates)):
        if colours[i] < colours[best] and overlap[i] >= overlap[0] - mask_tolerance:
            best = i
    return candidates[best]


def _trusted_grey(frame: np.ndarray, trusted: np.ndarray, stride: int = 2):
    """(x, y, grey level) of every stride-th trusted pixel of the source frame, None with fewer than 12."""
    ys, xs = np.nonzero(trusted[::stride, ::stride])
    if len(xs) < 12:
        return None
    ys, xs = ys * stride, xs * stride
    # grey levels only over the boxes that are read (the source's points; the pixels the destination's bilinear
    # samples touch): the same values, for a fraction of converting two whole 854x480 frames
    sy0, sx0 = ys.min(), xs.min()
    grey = cv2.cvtColor(np.ascontiguousarray(frame[sy0:ys.max() + 1, sx0:xs.max() + 1]), cv2.COLOR_RGB2GRAY)
    return xs, ys, grey[ys - sy0, xs - sx0].astype(np.float32)


def _colour_error(H: np.ndarray, points, dst_frame: np.ndarray, dst_occluder: np.ndarray,
                  clip: float = 50.0) -> float:
    """Mean absolute grey-level difference between the source's trusted pixels (`points`, _trusted_grey's) and
    where H takes them in the destination (those landing on its occluder or outside it left out; each difference
    clipped, so that a few pixels of background or specular light do not decide). inf with fewer than 12 pixels to
    compare."""
    if points is None:
        return float("inf")
    xs, ys, src = points
    nx, ny = apply_matrix(H, xs.astype(np.float32), ys.astype(np.float32))
    h, w = dst_occluder.shape
    x0, x1 = int(np.clip(np.floor(nx.min()) - 1, 0, w)), int(np.clip(np.ceil(nx.max()) + 2, 0, w))
    y0, y1 = int(np.clip(np.floor(ny.min()) - 1, 0, h)), int(np.clip(np.ceil(ny.max()) + 2, 0, h))
    if x1 <= x0 or y1 <= y0:
        return float("inf")
    # even offsets: nearest-neighbour lookup rounds a coordinate of exactly k + 0.5 to the even pixel, so an odd
    # shift would pick the other one of a tie
    x0, y0 = x0 - x0 % 2, y0 - y0 % 2
    grey = cv2.cvtColor(np.ascontiguousarray(dst_frame[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    bx, by = nx - x0, ny - y0
    # a sample outside the frame reads the border: outside the box too only where the box ends at the frame's edge
    moved = _remap_points(grey, bx, by, cv2.INTER_LINEAR, -1.0)
    hidden = _remap_points(np.ascontiguousarray(dst_occluder[y0:y1, x0:x1]).astype(np.uint8), bx, by,
                           cv2.INTER_NEAREST, 1)
    ok = (moved >= 0) & (hidden == 0)
    if ok.sum() < 12:
        return float("inf")
    return float(np.minimum(np.abs(moved[ok] - src[ok]), clip).mean())


def _remap_points(img: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation: int, border_value) -> np.ndarray:
    """img sampled at the points (x, y) [N], outside it border_value. cv2.remap takes maps of fewer than 32,767
    columns, and a target in 1920x1080 footage has more trusted pixels than that, so the points are laid out in rows
    of 4,096 (each sample reads its own point only: the same values as one row)."""
    n = len(x)
    cols = min(n, 4096)
    rows = -(-n // cols)
    mx, my = (np.pad(v, (0, rows * cols - n)).reshape(rows, cols) for v in (x, y))
    return cv2.remap(img, mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border_value).ravel()[:n]


def _mask_overlap(H: np.ndarray, src_visible: np.ndarray, dst_visible: np.ndarray, src_hidden: np.ndarray,
                  dst_hidden: np.ndarray) -> float:
    """IoU of the source's visible mask and the destination's brought back by H, over the pixels that neither
    frame's grown occluder (src_hidden, dst_hidden) covers, in the box around both masks."""
    box = bbox(src_visible | dst_visible)
    if box is None:
        return 0.0
    y0, y1, x0, x1 = box
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    nx, ny = apply_matrix(H, gx, gy)
    dst = cv2.remap(dst_visible.astype(np.uint8), nx, ny, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0) > 0
    moved_hidden = cv2.remap(dst_hidden.astype(np.uint8), nx, ny, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=1) > 0
    ok = ~src_hidden[y0:y1, x0:x1] & ~moved_hidden
    src, dst = src_visible[y0:y1, x0:x1] & ok, dst & ok
    union = (src | dst).sum()
    return float((src & dst).sum() / union) if union else 0.0


def register_masks(H: np.ndarray, src_visible: np.ndarray, src_occluder: np.ndarray, dst_visible: np.ndarray,
                   dst_occluder: np.ndarray, max_side: int = 160,
                   grown: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Refine a rigid motion src -> dst (3x3, starting from H) so that src's visible target mask lands on dst's.

    Flow is least reliable exactly where a target is hard: thin parts (a bicycle's wheels and frame) over a moving
    background, where DIS smooths the background's motion across them, and motion blur. The visible masks are the
    input's ground truth, so aligning them is exact. ECC (OpenCV's enhanced correlation coefficient) fits a
    Euclidean motion between the blurred masks, counting only pixels that neither frame's occluder covers (each
    occluder grown by a few pixels, since a mask's edge beside the occluder is where the occluder cut it). It runs
    on the target's box shrunk to at most max_side pixels (a few ms). The refined motion is kept only where it
    correlates better than H; ECC is deterministic. `grown`: grow_occluders' of the two occluders, where the caller
    has them.

    Where it is kept, the refined motion has no scale: started from H, OpenCV's Euclidean update rebuilds the matrix
    from its angle alone, so H's scale (the flow fit's) goes, and a target that comes closer by 10% is refined only
    where the masks fit better unscaled. Keeping H's scale (ECC on what is left after H) was measured and was worse
    on the real suite (session 17, BENCHMARKS.md): IoU 93.2 -> 92.9%, PSNR over the hidden pixels 16.47 -> 16.29 dB.
    The flow's scale over a small visible part is noisier than the assumption that it is 1, and choose_motion still
    offers an affine fit where the frames' colours ask for one.
    """
    box = bbox(src_visible | dst_visible)
    if box is None:
        return H
    h, w = src_visible.shape
    margin = 16
    y0, y1 = max(0, box[0] - margin), min(h, box[1] + margin)
    x0, x1 = max(0, box[2] - margin), min(w, box[3] + margin)
    s = min(1.0, max_side / max(y1 - y0, x1 - x0))
    size = (max(8, round((x1 - x0) * s)), max(8, round((y1 - y0) * s)))
    sx, sy = size[0] / (x1 - x0), size[1] / (y1 - y0)
    S = np.array([[sx, 0, -sx * x0], [0, sy, -sy * y0], [0, 0, 1.0]])  # full-frame pixels -> the small box

    def small(mask):
        return cv2.resize(mask[y0:y1, x0:x1].astype(np.float32), size, interpolation=cv2.INTER_AREA)

    src, dst = (cv2.GaussianBlur(small(m), (0, 0), 1.5) for m in (src_visible, dst_visible))
    src_ok, dst_ok = ((small(o) == 0).astype(np.uint8) for o in grown or grow_occluders(src_occluder, dst_occluder))
    W0 = (S @ H @ np.linalg.inv(S))[:2].astype(np.float32)
    back = lambda img, interp: cv2.warpAffine(img, W0, size, flags=interp | cv2.WARP_INVERSE_MAP)  # dst onto src
    try:  # H's score over the pixels ECC counts: neither occluder, dst's brought over by H
        rho0 = cv2.computeECC(src, back(dst, cv2.INTER_LINEAR), src_ok & back(dst_ok, cv2.INTER_NEAREST))
        rho, W = cv2.findTransformECCWithMask(src, dst, src_ok, dst_ok, W0.copy(), cv2.MOTION_EUCLIDEAN,
                                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4), 1)
    except cv2.error:  # nothing to correlate (a mask empty where it counts), or no convergence
        return H
    if not rho > rho0:
        return H
    refined = np.linalg.inv(S) @ np.vstack([W, [0, 0, 1]]) @ S
    return refined if np.isfinite(refined).all() else H


def recentre(H: np.ndarray, src_visible: np.ndarray, src_occluder: np.ndarray, dst_visible: np.ndarray,
             dst_occluder: np.ndarray, colours: tuple | None = None, poor: float = 0.8, better: float = 0.02,
             colour_tolerance: float = 3.0, grown: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The registered motion H, or, where it lines the visible masks up poorly (IoU under `poor`), the masks
    registered again from the shift that brings their centroids together, when that lines them up better by
    `better` (a start that does not depend on the flow), and, given the two frames and the source's trusted pixels
    (`colours`), does not bring the destination's grey levels further from them by more than `colour_tolerance`.

    DIS misses large motions of a small target, and ECC started from a wrong motion stops at a wrong optimum. At a
    third of its frame rate the drifting car moves 40-55 px a frame, and at one pair, where it moved 55 px, DIS's flow
    on its trusted pixels has a median under 2 px (on the whole frame as on the target's box): that pair's motion
    lined the true amodal masks up at 0.09 IoU, and 0.71 recentred. At full frame rate a motion lines the masks up
    poorly mostly on thin parts: on bmx-trees-hand the centroid start is tried at 156 of its 158 pair directions and
    wins at 5 (each lining the true masks up better), on drift-chicane-bars it is tried at 10 and wins at none, and on
    car-roundabout-hand and blackswan-hand it is never tried. The colours are the veto for a target mostly hidden:
    on the synthetic boxes, two thirds under the arms, the centroid start lined the visible masks up better and the
    true ones worse (0.78 -> 0.25 IoU at one pair) at 3 pairs, each making the colours worse by 5-17 grey levels,
    where every recentred motion that lined the true masks up better moved them by -12.2 to +2.85 (a thin part's
    colours decide little, so no stricter test). A motion that takes every trusted point under the destination's
    occluder or out of the frame has no colour error (inf) and is refused, as choose_motion refuses it. The thresholds
    were set once on those measurements (BENCHMARKS.md, session 27)."""
    grown = grown or grow_occluders(src_occluder, dst_occluder)  # as choose_motion compares motions
    overlap = _mask_overlap(H, src_visible, dst_visible, *grown)
    if overlap >= poor or not src_visible.any() or not dst_visible.any():
        return H
    (ys, xs), (yd, xd) = (np.argwhere(m).mean(0) for m in (src_visible, dst_visible))
    shift = np.array([[1, 0, xd - xs], [0, 1, yd - ys], [0, 0, 1.0]])
    C = register_masks(shift, src_visible, src_occluder, dst_visible, dst_occluder, grown=grown)
    if not _mask_overlap(C, src_visible, dst_visible, *grown) > overlap + better:
        return H
    if colours is not None:  # ((source frame, destination frame), the source's trusted pixels)
        (src_frame, dst_frame), trusted = colours
        points = _trusted_grey(src_frame, trusted)
        if (_colour_error(C, points, dst_frame, dst_occluder)
                > _colour_error(H, points, dst_frame, dst_occluder) + colour_tolerance):
            return H
    return C


def bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of a mask's True pixels, None when it has none."""
    ys = np.flatnonzero(mask.any(1))
    if ys.size == 0:
        return None
    xs = np.flatnonzero(mask.any(0))
    return int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1


def grown_union(boxes, h: int, w: int, margin: int) -> tuple[int, int, int, int] | None:
    """The box around `boxes` (each (y0, y1, x0, x1) or None), grown by margin and clipped to (h, w); None when
    every one is None."""
    bs = [b for b in boxes if b is not None]
    if not bs:
        return None
    return (max(0, min(b[0] for b in bs) - margin), min(h, max(b[1] for b in bs) + margin),
            max(0, min(b[2] for b in bs) - margin), min(w, max(b[3] for b in bs) + margin))


def pack_motions(motions: dict[int, tuple[PairMotion, PairMotion]]) -> dict[str, np.ndarray]:
    """Pair motions k -> (forward, backward) as a few arrays, for a worker downstream (one npz, read in one go).

    Parametric motions travel as their 3x3 matrices, all pairs in one [P, 2, 3, 3] array (a few hundred bytes per
    pair); a person's mesh motion (deformable.BodyMotion) as a flag and the two frames' fitted cameras, in a
    [P, 2, 3, 3] array (the worker downstream has the meshes); a dense one (raw-flow ablation) as its float32 flow,
    lossless, so a chunked job gives the same bytes as an in-process run.
    """
    pairs = sorted(motions)
    H = np.full((len(pairs), 2, 3, 3), np.nan)
    cameras = np.full((len(pairs), 2, 3, 3), np.nan)
    body = np.zeros((len(pairs), 2), bool)
    out = {"pairs": np.array(pairs, np.int64), "H": H, "cameras": cameras, "body": body,
           "size": np.array(motions[pairs[0]][0].size if pairs else (0, 0), np.int64)}
    for i, k in enumerate(pairs):
        for j, m in enumerate(motions[k]):
            if m.H is not None:
                H[i, j] = m.H
            elif hasattr(m, "pair"):
                body[i, j] = True
                cameras[i] = m.pair.K0, m.pair.K1
            else:
                out[f"flow/{k:05d}/{j}"] = m.flow
    return out


def unpack_motions(arrays: dict[str, np.ndarray], body=None) -> dict[int, tuple[PairMotion, PairMotion]]:
    """pack_motions' arrays back; body(k, j, cameras) makes a person's motion of pair k, direction j (0: k -> k+1)
    from the two frames' cameras and the meshes (deformable.body_motions)."""
    size = tuple(int(v) for v in arrays["size"])
    cameras, flagged = arrays.get("cameras"), arrays.get("body")
    out = {}
    for i, (k, Hs) in enumerate(zip(arrays["pairs"].tolist(), arrays["H"])):
        found = []
        for j in range(2):
            if np.isfinite(Hs[j]).all():
                found.append(PairMotion.parametric(Hs[j], size))
            elif flagged is not None and flagged[i, j]:
                if body is None:
                    raise ValueError(f"pair {k}: a person's mesh motion, and no body to make it from")
                if cameras is None:
                    raise ValueError(f"pair {k}: a person's mesh motion handed on without its fitted cameras "
                                     "(written by an older version: run the job again)")
                found.append(body(k, j, cameras[i]))
            else:
                found.append(PairMotion(arrays[f"flow/{k:05d}/{j}"]))
        out[k] = tuple(found)
    return out


@dataclass
class WarpedSupport:
    """The support set of frame t warped into t over a region of interest (all arrays [K, h, w] or [K, h, w, C])."""

    taus: list[int]
    features: np.ndarray | None  # warped z^tau (None when only the masks were warped)
    visible: np.ndarray  # float32 0/1: the point lands on the target's visible mask in tau, flow consistent
    observed: np.ndarray  # float32 0/1: the point lands where tau saw target or background; 1 wherever visible is


def compose_positions(steps: list[PairMotion], checks: list[PairMotion], x: np.ndarray, y: np.ndarray,
                      size: tuple[int, int], fb_check: bool = True):
    """Follow points through a chain of pair motions; yields (x, y, consistent) after each step.

    `checks[i]` is the reverse of `steps[i]`; a point whose forward and backward displacements disagree
    (|f + b|^2 > 0.01 (|f|^2 + |b|^2) + 0.5, the usual test) is marked inconsistent from then on.

    The test is for dense flow, where disagreement marks a point that is occluded in one of the two frames. A step
    whose two motions are both parametric (the target layer's) is not tested: its fits are made independently each
    way, so they differ by a small rotation or scale that grows with the distance from the fit's centre, and the
    test would reject the far side of the target at every step (on the synthetic suite it left 48% of the hidden
    pixels without a neighbour, against 98% untested). Whether the point is seen in tau is what the warped visible
    mask says.
    """
    h, w = size
    ok = np.ones(x.shape, bool)
    for F, B in zip(steps, checks):
        dx, dy = F.sample(x, y)
        nx, ny = x + dx, y + dy
        if fb_check and (F.H is None or B.H is None):
            bx, by = B.sample(nx, ny)
            err = (dx + bx) ** 2 + (dy + by) ** 2
            ok &= err <= 0.01 * (dx * dx + dy * dy + bx * bx + by * by) + 0.5
        ok &= (nx >= -0.5) & (nx <= w - 0.5) & (ny >= -0.5) & (ny <= h - 0.5)
        x, y = nx, ny
        yield x, y, ok.copy()


def sample_at(img: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation: int = cv2.INTER_LINEAR,
              out: np.ndarray | None = None) -> np.ndarray:
    """Sample an image (or features at image resolution) at pixel positions; `out`: where to write (a slice of the
    caller's stack, saving a copy)."""
    return cv2.remap(img, np.asarray(x, np.float32), np.asarray(y, np.float32), interpolation, dst=out,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_support(t: int, taus: list[int], roi: tuple[int, int, int, int], size: tuple[int, int],
                 forward: dict[int, PairMotion], backward: dict[int, PairMotion],
                 features: dict[int, np.ndarray] | None, visible: dict[int, np.ndarray],
                 occluder: dict[int, np.ndarray], use_flow: bool = True,
                 fb_check: bool = True) -> WarpedSupport:
    """Warp every neighbour in S(t) into frame t over roi = (y0, y1, x0, x1); features=None warps the masks only.

    forward[k] is the motion k -> k+1, backward[k] the motion k+1 -> k. With use_flow=False the neighbours are
    not warped at all (the "no warping" ablation): each is read at the same pixel.
    """
    y0, y1, x0, x1 = roi
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    positions: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    after = [tau for tau in taus if tau > t]
    before = [tau for tau in taus if tau < t]
    if use_flow:
        if after:
            steps = [forward[k] for k in range(t, max(after))]
            checks = [backward[k] for k in range(t, max(after))]
            for tau, pos in zip(range(t + 1, max(after) + 1), compose_positions(steps, checks, gx, gy, size, fb_check)):
                positions[tau] = pos
        if before:
            steps = [backward[k] for k in range(t - 1, min(before) - 1, -1)]
            checks = [forward[k] for k in range(t - 1, min(before) - 1, -1)]
            for tau, pos in zip(range(t - 1, min(before) - 1, -1), compose_positions(steps, checks, gx, gy, size, fb_check)):
                positions[tau] = pos
    else:
        ones = np.ones(gx.shape, bool)
        positions = {tau: (gx, gy, ones) for tau in taus}

    h, w, K = y1 - y0, x1 - x0, len(taus)
    feats = None
    if features is not None:
        z = features[t]
        feats = np.empty((K, h, w) + z.shape[2:], np.float32)
    vis, obs = np.empty((K, h, w), np.float32), np.empty((K, h, w), np.float32)
    sample = np.empty((h, w), np.float32)
    for i, tau in enumerate(taus):  # each sample written straight into its stack
        x, y, ok = positions[tau]
        if feats is not None:
            sample_at(features[tau].astype(np.float32, copy=False), x, y, out=feats[i])
        sample_at(np.asarray(visible[tau], np.float32), x, y, out=sample)  # no copy when the caller keeps float32
        np.logical_and(sample > 0.5, ok, out=vis[i], casting="unsafe")
        sample_at(np.asarray(occluder[tau], np.float32), x, y, out=sample)
        np.logical_and(sample < 0.5, ok, out=obs[i], casting="unsafe")
        # the occluder comes grown (the pipeline's by occluder_dilation), so a point on the edge of tau's visible
        # target beside it falls on both: tau saw the target there, so it observed the point (else the vote's share
        # of target among the observers could exceed 1, and a neighbour's agreement with t have an intersection but
        # no union)
        np.maximum(obs[i], vis[i], out=obs[i])
    return WarpedSupport(list(taus), feats, vis, obs)
