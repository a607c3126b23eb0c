"""The whole method over a sequence, or over one chunk of it, streaming a window of frames.

For core frames [a, b) the pipeline reads frames [a - n, b + n) (clamped), computes the target layer's 2 motions per
adjacent pair (from 2 flows; a person with body/, from its meshes: deformable.py), and for each core frame t: BTF warping of S(t) -> temporal fusion attention -> occlusion identification ->
completion. Every quantity of frame t depends only on frames t - n .. t + n and on the clip's shape memory (where
each hidden point was last seen and how it looked, built once per clip from every frame's masks, colours and pair
motions: shape_memory.py), so a job's output does not depend on how it was chunked. Memory holds one window and the
shape memory (a map over the target's box per pass and a few KB a frame), whatever the video's length.
"""
from __future__ import annotations

import platform
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from .. import __version__
from ..contract import InputError, OutputWriter, Sequence, load_sequence
from .btf_warping import (
    PairMotion,
    WarpedSupport,
    bbox,
    dilate,
    fit_target_motion,
    flow_box,
    grown_union,
    support_set,
    warp_support,
)
from .completion import CompletionRequest, frame_seed
from .deformable import body_pair, fit_camera, person_motions
from .fusion_attention import LOCAL_WINDOW, fuse
from .fusion_attention import MODES as ATTENTION_MODES
from .occlusion import (
    alpha_shape_mask,
    boundary_fill,
    identify_occlusion,
    mesh_mask,
    project_points,
    silhouette_closure,
    temporal_projected_mask,
)
from .shape_memory import ShapeMemory, build_shape_memory


@dataclass
class PipelineConfig:
    window: int = 7  # n: S(t) holds up to n frames on each side
    flow: str = "dis-medium"
    # "target": the target layer (a person with body/ moves with its mesh, deformable.py; anything else by one
    # similarity or affine map a frame pair, btf_warping.fit_target_motion); "rigid": that map for a person too
    # (ablation); "flow": raw flow (ablation)
    motion: str = "target"
    warping: bool = True  # False: neighbours read at the same pixel (ablation)
    attention: str = "per_position"  # "per_position" | "paper" | "mean" (no attention)
    encoder: str = "identity"
    completer: str = "temporal"  # "temporal" | "spatial" (per-frame baseline)
    masks: str = "estimated"  # "estimated" | "gt" (upper bound, needs gt/amodal)
    projection: str = "auto"  # "auto": points/ (or body/) when present, else temporal estimate | "temporal"
    completion_region: str = "occlusion"  # "occlusion": M_occlusion | "occluder": the whole occluder (ablation)
    occluder_dilation: int = 3
    fb_check: bool = True
    roi_margin: int = 16
    # the clip's shape memory (shape where there are no points/, colour for points no neighbour saw); needs the
    # target layer's motion, so it is off with motion="flow"
    memory: bool = True

    def validate(self) -> "PipelineConfig":
        """Check every field, backend names included, without touching model files: workers load the models when
        they first run them, and the job service checks them against what its workers have (models.hub)."""
        def bad(field_name, allowed):
            raise ValueError(f"config field {field_name!r} = {getattr(self, field_name)!r}; expected one of {allowed}")

        # the largest: past them a run only grows slow (a window of 10^9 hung listing its neighbours, a dilation of
        # 5000 px ran for minutes over 12 frames) without another result
        for name, least, most in (("window", 1, 64), ("occluder_dilation", 0, 64), ("roi_margin", 0, 1024)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not least <= value <= most:  # a bool is an int
                raise ValueError(f"config field {name!r} = {value!r}; expected an integer from {least} to {most}")
        if self.motion not in ("target", "rigid", "flow"):
            bad("motion", ("target", "rigid", "flow"))
        if self.attention not in ATTENTION_MODES:
            bad("attention", ATTENTION_MODES)
        if self.masks not in ("estimated", "gt"):
            bad("masks", ("estimated", "gt"))
        if self.projection not in ("auto", "temporal"):
            bad("projection", ("auto", "temporal"))
        if self.completion_region not in ("occlusion", "occluder"):
            bad("completion_region", ("occlusion", "occluder"))
        for name in ("warping", "fb_check", "memory"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"config field {name!r} = {getattr(self, name)!r}; expected true or false")
        from ..models.hub import (
            parse,  # the registry of backend names; amodal/ imports models/ only when it runs
        )

        for role in ("flow", "encoder", "completer"):
            parse(role, getattr(self, role))
        return self

    @classmethod
    def from_dict(cls, d: dict) -> "PipelineConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown config field(s): {sorted(unknown)}")
        return cls(**d).validate()


@dataclass
class FrameResult:
    t: int
    completed: np.ndarray  # uint8 RGBA [H, W, 4]; alpha = M_union
    amodal: np.ndarray  # bool [H, W], M_union
    occlusion: np.ndarray  # bool [H, W], M_occlusion


@dataclass
class StageTimer:
    seconds: dict = field(default_factory=lambda: defaultdict(float))

    def add(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] += now - since
        return now


MotionSource = Callable[[int], "tuple[PairMotion, PairMotion]"]


@dataclass
class FrameMasks:
    """What occlusion identification decides for frame t; roi is None when no target is in the window."""

    t: int
    roi: tuple[int, int, int, int] | None
    amodal: np.ndarray  # bool [H, W], M_union
    occlusion: np.ndarray  # bool [H, W], M_occlusion


def pair_motion(flow, config: PipelineConfig, a: tuple, b: tuple, body=None) -> tuple[PairMotion, PairMotion]:
    """Motions k -> k+1 and k+1 -> k from a = (frame, visible, occluder) of k and b the same of k+1; body() gives a
    person's meshes of k and k+1 (deformable.body_pair), which move the layer (no flow is computed then)."""
    return mesh_pair_motion(config, body, a[1].shape) or fit_pair_motion(config, pair_flows(flow, config, a, b), a, b)


def pair_flows(flow, config: PipelineConfig, a: tuple, b: tuple, shared: dict | None = None) -> tuple:
    """The flows k -> k+1 and k+1 -> k for one target, a and b as in pair_motion. The target layer reads them only on
    the target's visible pixels (fit_target_motion), so they are computed on the box around the target in both
    frames (flow_box): most of an 854x480 frame is background. Raw flow as the motion needs the whole frame.
    `shared` holds the flows of a pair by box for the targets of one clip: targets with the same box share them.
    Each target flows on its own box, not on one around all of them, so that its output is that of a run of it alone."""
    box = None if config.motion == "flow" else flow_box([a[1], b[1]])
    if shared is not None and box in shared:
        return shared[box]
    flows = flow(a[0], b[0], box), flow(b[0], a[0], box)
    if shared is not None:
        shared[box] = flows
    return flows


def mesh_pair_motion(config: PipelineConfig, body, size: tuple[int, int]) -> tuple[PairMotion, PairMotion] | None:
    """A person's two motions when its mesh moves the layer (the default motion, body/ given, the mesh in view),
    else None: the one place that decides it, for one target and for several. body() makes the pair (None: not a
    person), called only then: it fits the two frames' cameras."""
    return person_motions(body(), size) if config.motion == "target" and body is not None else None


def fit_pair_motion(config: PipelineConfig, flows: tuple, a: tuple, b: tuple) -> tuple[PairMotion, PairMotion]:
    """The same from the two flows already computed, for a target without a body: several targets of one clip share
    the flows (amodal/targets.py)."""
    f, b_ = flows
    if config.motion in ("target", "rigid"):
        return (fit_target_motion(f, a[1], a[2], b[1], b[2], frames=(a[0], b[0])),
                fit_target_motion(b_, b[1], b[2], a[1], a[2], frames=(b[0], a[0])))
    return PairMotion(f), PairMotion(b_)


class _Window:
    """Frames, masks, features and pair motions of the frames around t; drops what falls out of the window.
    Pair motions are computed here, or read from `motions` (a chunked job's flow stage wrote them)."""

    def __init__(self, seq: Sequence, config: PipelineConfig, timer: StageTimer, motions: MotionSource | None = None,
                 memory: ShapeMemory | None = None):
        self.seq, self.cfg, self.timer, self.motions, self.memory = seq, config, timer, motions, memory
        self.frames, self.visible, self.occluder, self.features, self.boxes = {}, {}, {}, {}, {}
        # what a neighbour contributes to warping: its visible mask as float32 and its occluder grown by
        # occluder_dilation, as frame t's own and the memory's are, made once per frame, not once per frame that uses
        # it. Grown, because a segmenter's target mask stops a few pixels short of the occluder: the neighbour did not
        # see that gap, and when the occluder slides across the target the gap lands on pixels hidden in t, where
        # "seen background" outvoted the neighbours that saw target (grown by 1 px, a band inside the occluder was
        # lost: a segmenter's masks' coverage 83.4 -> 87.9% over the real suite, exact masks' 91.2 -> 92.4%,
        # BENCHMARKS.md session 28). The visible mask is not shrunk: thin parts (a bicycle's rims, a few pixels wide)
        # would vanish, and on the DAVIS sequence shrinking it by a pixel cost 3 points of IoU and 1.7 dB
        self.visible_f, self.occluder_wide = {}, {}
        self.cameras: dict[int, np.ndarray] = {}  # a person's fitted camera of each frame (deformable.fit_camera)
        self.forward: dict[int, PairMotion] = {}
        self.backward: dict[int, PairMotion] = {}

    # loaded on first use, so a stage loads only the models it runs (the masking stage neither flow nor encoder)
    @cached_property
    def flow(self):
        from ..models.backends import make_flow

        return make_flow(self.cfg.flow)

    @cached_property
    def encoder(self):
        from ..models.backends import make_encoder

        return make_encoder(self.cfg.encoder)

    def load(self, k: int, image: bool = True) -> None:
        """Masks of frame k, and with image=True its frame (occlusion identification from points or from warped
        masks needs no pixels, so the masking stage never reads them)."""
        t0 = time.perf_counter()
        seq = self.seq
        if k not in self.visible:
            self.visible[k] = seq.target_mask(k)
            self.occluder[k] = seq.occluder_mask(k)
            self.boxes[k] = bbox(self.visible[k])
            self.visible_f[k] = self.visible[k].astype(np.float32)
            self.occluder_wide[k] = dilate(self.occluder[k], self.cfg.occluder_dilation).astype(np.float32)
        if image and k not in self.frames:
            self.frames[k] = seq.frame(k)
        self.timer.add("read", t0)

    def feature(self, k: int) -> np.ndarray:
        """z^k = E(I^k), encoded when first asked for: the flow stage reads frames but never encodes them (with a
        VAE encoder it would otherwise load and run the VAE for nothing)."""
        if k not in self.features:
            self.load(k)
            t0 = time.perf_counter()
            self.features[k] = self.encoder.encode(self.frames[k])
            self.timer.add("encode", t0)
        return self.features[k]

    def around(self, t: int, images: bool = True) -> tuple[int, int]:
        """Load frames t - n .. t + n (clamped), forget older ones; returns (lo, hi) inclusive."""
        n, T = self.cfg.window, self.seq.n_frames
        lo, hi = max(0, t - n), min(T - 1, t + n)
        self.evict_before(lo)
        for k in range(lo, hi + 1):
            self.load(k, images)
        return lo, hi

    def camera(self, t: int) -> np.ndarray:
        """Frame t's camera for the person's mesh, fitted to its visible mask once (a pair motion and the frame's
        shape both use it; its time is that of the stage that first asks)."""
        if t not in self.cameras:
            self.load(t, image=False)
            self.cameras[t] = fit_camera(self.seq.body, self.seq.camera.K, t, self.visible[t], self.occluder[t])
        return self.cameras[t]

    def pair(self, k: int) -> None:
        """Motions k -> k+1 and k+1 -> k."""
        if k in self.forward:
            return
        t0 = time.perf_counter()
        if self.motions is not None:
            self.forward[k], self.backward[k] = self.motions(k)
            self.timer.add("motion_read", t0)
            return
        self.load(k), self.load(k + 1)
        t0 = time.perf_counter()  # reading the frames is the loads' own time
        self.forward[k], self.backward[k] = pair_motion(
            self.flow, self.cfg, (self.frames[k], self.visible[k], self.occluder[k]),
            (self.frames[k + 1], self.visible[k + 1], self.occluder[k + 1]), lambda: body_pair(self.seq, k, self.camera))
        self.timer.add("flow", t0)

    def support(self, t: int, roi: tuple[int, int, int, int], features: bool = True) -> WarpedSupport:
        """BTF warping of S(t) into t over roi (of the masks only, with features=False)."""
        lo, hi = max(0, t - self.cfg.window), min(self.seq.n_frames - 1, t + self.cfg.window)
        for k in range(lo, hi):
            self.pair(k)
        seq, cfg = self.seq, self.cfg
        taus = support_set(t, cfg.window, seq.n_frames)
        z = {k: self.feature(k) for k in [t] + taus} if features else None
        t0 = time.perf_counter()
        support = warp_support(
            t, taus, roi, (seq.height, seq.width), self.forward, self.backward, z, self.visible_f, self.occluder_wide,
            use_flow=cfg.warping, fb_check=cfg.fb_check,
        )
        self.timer.add("btf_warping", t0)
        return support

    def evict_before(self, k: int) -> None:
        for store in (self.forward, self.backward):  # a person's dense motions are made again if asked for
            for old in [i for i in store if i < k]:
                store[old].forget()
        for store in (self.frames, self.visible, self.occluder, self.features, self.boxes, self.visible_f,
                      self.occluder_wide, self.cameras, self.forward, self.backward):
            for old in [i for i in store if i < k]:
                del store[old]


def _support_box(occluder: np.ndarray, roi: tuple[int, int, int, int], config: PipelineConfig):
    """Where frame t needs its warped window, inside roi: around the grown occluder (occluder: frame t's, [H, W]),
    with room for the attention's local window, so every hidden point's neighbourhood is as it would be over the
    whole roi. The rest of the roi is the visible target or background: nothing there is filled, and warping 14
    neighbours over it cost more than half the time on real footage. None when no occluder is in roi."""
    y0, y1, x0, x1 = roi
    b = bbox(occluder[y0:y1, x0:x1])
    if b is None:
        return None
    m = config.occluder_dilation + LOCAL_WINDOW // 2 + 1
    return max(y0, y0 + b[0] - m), min(y1, y0 + b[1] + m), max(x0, x0 + b[2] - m), min(x1, x0 + b[3] + m)


def _check(seq: Sequence, config: PipelineConfig) -> None:
    config.validate()
    if config.masks == "gt" and not seq.has_ground_truth():
        raise InputError(f"{seq.root}: masks='gt' needs gt/amodal and gt/target_rgb")


def _frame_masks(win: _Window, t: int, features: bool) -> tuple[FrameMasks, WarpedSupport | None]:
    """Occlusion identification of frame t; also returns the warped support when it had to warp for it (with the
    features too when `features`, so that completion in the same process does not warp again)."""
    seq, config, timer = win.seq, win.cfg, win.timer
    H, W = seq.height, seq.width
    lo, hi = win.around(t, images=features)
    t0 = time.perf_counter()
    projected_full = gt_amodal = None
    body_shape = False  # the shape is a person's mesh
    if config.projection == "auto" and seq.points_files is not None:
        projected_full = alpha_shape_mask(project_points(seq.points(t), seq.camera.K), H, W)
    elif config.projection == "auto" and seq.body is not None and seq.camera is not None:
        # float32, as body.npz holds them (the service turns body/ PLYs into one): the same mask from either form
        # the mesh moved onto the visible mask: an estimator's is a few % off in scale and place
        projected_full = mesh_mask(seq.body.vertices(t).astype(np.float32), seq.body.faces, win.camera(t), H, W)
        body_shape = True
    if config.masks == "gt":
        gt_amodal = seq.gt_amodal(t)
    remembered = observed = None
    if win.memory is not None and gt_amodal is None and not (body_shape and config.motion == "target"):
        # the memory's shape, kept where the grown occluder is: the part of the target no frame of the window may show.
        # Not for a person whose mesh is the shape and moves the layer: a map carried for dozens of frames along a
        # mesh's piecewise motion tears where an arm passes the torso (IoU 95.1 -> 91.4% on the synthetic human);
        # its colour still fills what no neighbour saw
        remembered, observed = win.memory.project(t, (0, H, 0, W))[:2]
    timer.add("occlusion", t0)
    roi = grown_union([win.boxes[k] for k in range(lo, hi + 1)]
                      + [bbox(m) for m in (projected_full, gt_amodal, remembered) if m is not None], H, W,
                      config.roi_margin)
    if roi is not None and config.encoder.startswith("vae:"):  # on the VAE latent's 8-px cells (models/diffusion.py)
        roi = (roi[0] // 8 * 8, min(H, -(-roi[1] // 8) * 8), roi[2] // 8 * 8, min(W, -(-roi[3] // 8) * 8))
    amodal, occlusion = np.zeros((H, W), bool), np.zeros((H, W), bool)
    if roi is None:
        return FrameMasks(t, None, amodal, occlusion), None
    box = _support_box(win.occluder[t], roi, config)
    support = None
    if box is not None and gt_amodal is None and config.completion_region == "occlusion":
        support = win.support(t, box, features)
    t0 = time.perf_counter()
    sl = np.s_[roi[0]:roi[1], roi[2]:roi[3]]
    vis_r, occ_r = win.visible[t][sl], win.occluder[t][sl]
    occ_dilated = dilate(occ_r, config.occluder_dilation)
    if config.completion_region == "occluder":
        occl = occ_dilated
        union = vis_r | occl
    elif gt_amodal is not None:
        union = gt_amodal[sl] | vis_r
        occl = union & occ_dilated
    else:
        # the projected full shape (points/ or body/, an estimator's: a part missing, a few % off) together with the
        # window's and the memory's estimate from the masks, which know where the target was seen
        projected = projected_full[sl].copy() if projected_full is not None else np.zeros_like(vis_r)
        if box is not None:  # None: no occluder in the roi, nothing hidden
            b = np.s_[box[0] - roi[0]:box[1] - roi[0], box[2] - roi[2]:box[3] - roi[2]]
            # where no neighbour of the window observed a point: the clip's memory; the silhouette closed across the
            # occluder (closed over the roi: it bridges from up to 2 x 40 px), which only adds where the target shows
            # on both sides, so it stands even where the memory saw background (the memory's sightings of a thin
            # target drift: bmx-trees-hand IoU 81.5 -> 75.3% without it there); and, where no frame of the clip
            # observed a point at all, the occluder's edge carried inwards, for what is too wide to bridge
            unobserved = silhouette_closure(vis_r, occ_dilated)[b]
            if remembered is not None:
                kept = np.s_[box[0]:box[1], box[2]:box[3]]
                unobserved |= remembered[kept] | (boundary_fill(vis_r, occ_dilated)[b] & ~observed[kept])
            projected[b] |= temporal_projected_mask(support, vis_r[b], occ_r[b],
                                                    occluder_dilation=config.occluder_dilation, unobserved=unobserved)
        union, occl = identify_occlusion(vis_r, occ_r, projected, config.occluder_dilation)
    amodal[sl], occlusion[sl] = union, occl
    timer.add("occlusion", t0)
    return FrameMasks(t, roi, amodal, occlusion), support


def _complete_frame(win: _Window, completer, masks: FrameMasks, support: WarpedSupport | None) -> FrameResult:
    """Temporal fusion attention and completion of one frame whose occlusion is identified."""
    seq, config, timer, t = win.seq, win.cfg, win.timer, masks.t
    completed = np.zeros((seq.height, seq.width, 4), np.uint8)
    if masks.roi is None:
        return FrameResult(t, completed, masks.amodal, masks.occlusion)
    win.around(t)
    y0, y1, x0, x1 = masks.roi
    box = _support_box(win.occluder[t], masks.roi, config)
    if support is None and box is not None:
        support = win.support(t, box)
    sl = np.s_[y0:y1, x0:x1]
    frame, visible = win.frames[t], win.visible[t]
    union, occl = masks.amodal[sl], masks.occlusion[sl]
    t0 = time.perf_counter()
    z_t = win.feature(t)[sl]
    # fused over the support's box; elsewhere the target is visible (or absent), and its own features are the fused
    fused, fused_valid, residual = z_t.astype(np.float32), np.zeros(union.shape, bool), None
    if box is not None:
        b = np.s_[box[0] - y0:box[1] - y0, box[2] - x0:box[3] - x0]
        fused[b], fused_valid[b], res_b = fuse(config.attention, z_t[b], support,
                                               visible[box[0]:box[1], box[2]:box[3]], t)
        if res_b is not None:
            residual = np.full(union.shape, np.inf, np.float32)
            residual[b] = res_b
    t0 = timer.add("fusion_attention", t0)
    memory_rgb = memory_valid = None
    if win.memory is not None:
        _, _, memory_rgb, memory_valid = win.memory.project(t, masks.roi)
    req = CompletionRequest(
        frame=frame[sl], occludee=frame[sl] * union[..., None], occlusion_mask=occl,
        occluder_mask=dilate(win.occluder[t][sl], config.occluder_dilation), union_mask=union,
        fused=fused * union[..., None], fused_valid=fused_valid, fused_residual=residual, prompt=seq.prompt,
        seed=frame_seed(seq.name, t),
        memory_rgb=memory_rgb, memory_valid=memory_valid,
    )
    rgb = completer(req)
    completed[sl] = np.dstack([rgb * union[..., None], union.astype(np.uint8) * 255])
    timer.add("completion", t0)
    return FrameResult(t, completed, masks.amodal, masks.occlusion)


def _each(frames: Iterable[int], should_stop: Callable[[], bool] | None):
    for t in frames:
        if should_stop is not None and should_stop():
            return
        yield t


def pair_motions(seq: Sequence, config: PipelineConfig, pairs: range,
                 on_pair: Callable[[int, PairMotion, PairMotion], None]) -> dict:
    """The flow stage in-process: motions k -> k+1 and back for each k in `pairs`, handed to on_pair (a job's flow
    chunks run targets.shared_pair_motions, which also stops when the job ends). Per-stage seconds."""
    _check(seq, config)
    timer = StageTimer()
    win = _Window(seq, config, timer)
    for k in pairs:
        win.evict_before(k)
        win.pair(k)
        t0 = time.perf_counter()
        on_pair(k, win.forward[k], win.backward[k])
        timer.add("write", t0)
    return dict(timer.seconds)


# progress(stage, total): one step of a stage of `total` steps is done (a progress bar; see StageBar)
Progress = Callable[[str, int], None]


def clip_memory(seq: Sequence, config: PipelineConfig, motions: MotionSource,
                progress: Progress | None = None, stage: str = "memory") -> ShapeMemory | None:
    """The job-level step between flow and masking: the shape memory of the whole clip, from every frame's masks and
    colours and every pair motion (None when config.memory is off or the motion is raw flow)."""
    if not config.memory or config.motion == "flow" or seq.n_frames < 2:
        return None
    return build_shape_memory(seq.n_frames, (seq.height, seq.width),
                              lambda t: (seq.target_mask(t), seq.occluder_mask(t)), seq.frame, motions,
                              config.occluder_dilation,
                              on_step=None if progress is None else lambda: progress(stage, 2 * seq.n_frames))


class KeptInputs(dict):
    """Decoded inputs kept for one in-process run, up to a byte budget; past it nothing more is kept. Not least
    recently used out: the run reads the clip end to end four times (flow, the memory's two passes, completion), and
    such scans would leave an LRU cache nothing the next one reads; kept this way, the first frames always hit."""

    def __init__(self, budget_bytes: int = 512 << 20):
        super().__init__()
        self.room = budget_bytes

    def __setitem__(self, key, value: np.ndarray) -> None:
        if value.nbytes <= self.room:
            self.room -= value.nbytes
            super().__setitem__(key, value)


def _in_process(seq: Sequence, config: PipelineConfig, timer: StageTimer, motions: MotionSource | None,
                memory: ShapeMemory | None, progress: Progress | None = None
                ) -> tuple[Sequence, MotionSource | None, ShapeMemory | None]:
    """In-process (no motions handed in: the whole clip is ours), the pair motions of the whole clip first, then its
    shape memory; a chunk of a job gets both from the job's flow and memory stages. The sequence comes back reading
    through a KeptInputs when it kept nothing itself (each frame would be decoded four times)."""
    if motions is not None or memory is not None or not config.memory or config.motion == "flow":
        return seq, motions, memory
    if seq.decoded is None:
        seq = replace(seq, decoded=KeptInputs())
    found: dict[int, tuple[PairMotion, PairMotion]] = {}

    def keep(k: int, forward: PairMotion, backward: PairMotion) -> None:
        found[k] = (forward, backward)
        if progress is not None:
            progress("flow", seq.n_frames - 1)

    for stage, seconds in pair_motions(seq, config, range(seq.n_frames - 1), keep).items():
        if stage != "write":  # handing a pair to `found` is not a stage of the method
            timer.seconds[stage] += seconds
    t0 = time.perf_counter()
    memory = clip_memory(seq, config, found.__getitem__, progress)
    timer.add("memory", t0)
    return seq, found.__getitem__, memory


def identify_frames(seq: Sequence, config: PipelineConfig, core: range, on_frame: Callable[[FrameMasks], None],
                    motions: MotionSource | None = None, should_stop: Callable[[], bool] | None = None,
                    memory: ShapeMemory | None = None) -> dict:
    """The masking stage: occlusion identification of core frames, handed to on_frame. Per-stage seconds."""
    _check(seq, config)
    timer = StageTimer()
    seq, motions, memory = _in_process(seq, config, timer, motions, memory)
    win = _Window(seq, config, timer, motions, memory)
    for t in _each(core, should_stop):
        masks, _ = _frame_masks(win, t, features=False)
        t0 = time.perf_counter()
        on_frame(masks)
        timer.add("write", t0)
    return dict(timer.seconds)


def complete_frames(seq: Sequence, config: PipelineConfig, core: range | None = None,
                    on_frame: Callable[[FrameResult], None] | None = None,
                    should_stop: Callable[[], bool] | None = None, motions: MotionSource | None = None,
                    masks: Callable[[int], FrameMasks] | None = None, memory: ShapeMemory | None = None,
                    progress: Progress | None = None) -> dict:
    """Run the method on core frames `core` (default: all) and hand each FrameResult to on_frame, in order.
    Returns per-stage seconds. `should_stop` is checked at every frame boundary (cancellation); `progress` hears of
    each step of the in-process flow and memory stages (completed frames are on_frame's).

    In-process, every step runs here. A chunked job passes what its earlier stages stored: `motions` (flow stage),
    `memory` (memory stage) and `masks` (masking stage); the result is the same bytes either way.
    """
    _check(seq, config)
    timer = StageTimer()
    seq, motions, memory = _in_process(seq, config, timer, motions, memory, progress)
    win = _Window(seq, config, timer, motions, memory)
    from ..models.backends import make_completer

    completer = make_completer(config.completer, win.encoder)
    for t in _each(core if core is not None else range(seq.n_frames), should_stop):
        if masks is not None:
            t0 = time.perf_counter()
            fm, support = masks(t), None
            timer.add("mask_read", t0)
        else:
            fm, support = _frame_masks(win, t, features=True)
        result = _complete_frame(win, completer, fm, support)
        if on_frame is not None:
            t0 = time.perf_counter()
            on_frame(result)
            timer.add("write", t0)
    return dict(timer.seconds)


def versions() -> dict:
    import scipy

    return {"hoi": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "scipy": scipy.__version__}


def backends(config: PipelineConfig) -> dict:
    return {"flow": config.flow, "encoder": config.encoder, "completer": config.completer,
            "attention": config.attention, "motion": config.motion}


class StageBar:
    """A run's progress, a bar for each stage in turn: "flow" (pairs), "memory" (the clip's two passes, frame by
    frame), "completing" (frames). A Progress. The flow and the memory come before the first completed frame and
    take about a third of a run: with one bar for the frames alone, it stood at 0 all that time."""

    def __init__(self):
        self.stage, self.bar = None, None

    def __call__(self, stage: str, total: int) -> None:
        if stage != self.stage:
            from ..progress import bar

            self.close()
            self.stage, self.bar = stage, bar(total=total, desc=stage, unit="pair" if stage == "flow" else "frame")
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.stage, self.bar = None, None


def run_sequence(input_dir: str | Path, out: str | Path, config: PipelineConfig | None = None,
                 progress: bool = False, then: Callable[[Path], None] | None = None) -> dict:
    """`hoi run`: the whole pipeline in-process; the output directory is complete, or its manifest says why not (or,
    where it held an earlier output that succeeded, that stays and the error carries a note saying so).
    `then(stage)`: what else goes into the output (the 3D reconstruction) before it takes out's place."""
    config = config or PipelineConfig()
    # from the stage's first moment: OutputWriter says what an error or an interrupt leaves
    with OutputWriter(out, source=input_dir) as writer:
        manifest = writer.manifest
        manifest.update(config=asdict(config), versions=versions(), backends=backends(config))
        seq = load_sequence(input_dir)
        bar = StageBar() if progress else None

        from ..eval.consistency import SelfConsistency

        consistency = SelfConsistency()  # the manifest's no-ground-truth temporal score, as frames are written

        def on_frame(r: FrameResult):
            writer.write_frame(r.t, r.completed, r.amodal, r.occlusion)
            consistency.add(r.completed)
            if bar is not None:
                bar("completing", seq.n_frames)

        timings = complete_frames(seq, config, on_frame=on_frame, progress=bar)
        if bar is not None:
            bar.close()
        manifest.update(status="succeeded", sequence=seq.name, frames=seq.n_frames, size=[seq.height, seq.width],
                        fps=seq.fps, prompt=seq.prompt, stage_seconds={k: round(v, 4) for k, v in timings.items()},
                        self_consistency=consistency.result(), wall_seconds=writer.seconds())
        writer.finish(seq.fps, then)
    return manifest

