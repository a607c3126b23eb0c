"""The amodal benchmark (a command, not a timed test): `hoi bench amodal`, the ablation table.

Three suites. "synthetic": procedural sequences with exact ground truth (the default). "real": the DAVIS sequences of
../shared/data, each with both composited occluders (bars, hand), without points/: what a user's footage gives.
"grip": the same sequences held by a hand that never moves off them, so a part is never seen (synth.from_video).
Every (method, sequence) pair runs in a fresh child process, so its peak memory is its own. Only this benchmark and
`hoi eval` read gt/, apart from the rows named as upper bounds, oracles or ceilings.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import resource
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from ..amodal.btf_warping import PairMotion
from ..amodal.flow import DISFlow
from ..amodal.occlusion import identify_occlusion
from ..amodal.pipeline import FrameMasks, PipelineConfig, complete_frames, identify_frames
from ..contract import in_order, load_sequence
from ..threads import keep_freed_memory, limit_threads
from .metrics import SequenceScorer

ORACLE_FLOW = "oracle_flow"  # row keys, not config fields
EXACT_POINTS = "exact_points"  # the exact points (gt/points/) in place of the estimated points/ (a human: gt/body.npz)
NOISY_MASKS = "noisy_masks"  # a copy of the sequence whose masks carry a segmenter's errors (synth.perturb)
ADJACENT_TRUTH = "adjacent_truth"  # the hidden shape from the true masks of t - 1 and t + 1 (adjacent_truth_shape)

# One row per method: the structure of the paper's ablation tables, plus the baselines, the oracles and the upper
# bound. The synthetic suite's points/ and body.npz are an estimator's (synth.perturb), not the exact surface.
AMODAL_ROWS: dict[str, dict] = {
    "ours": {},
    "ours, exact points / body (oracle)": {EXACT_POINTS: True},
    "ours, noisy masks": {NOISY_MASKS: True},
    "ours, no shape memory (window only)": {"memory": False},
    "ours, no warping": {"warping": False},
    "ours, no attention (mean)": {"attention": "mean"},
    "ours, paper-form attention": {"attention": "paper"},
    "ours, raw flow (no target layer)": {"motion": "flow"},
    "ours, rigid target layer (a person without its mesh's motion)": {"motion": "rigid"},
    "ours, temporal M_projected (no points / body)": {"projection": "temporal"},
    "ours, inpaint whole occluder": {"completion_region": "occluder"},
    "per-frame Telea, whole frame": {"completer": "spatial"},
    "per-frame Telea, target's pixels": {"completer": "spatial-target"},
    "ours + GT masks (upper bound)": {"masks": "gt"},
}

# The real suite: ours against per-frame fills given the same masks, the best a per-frame fill can do (the true
# shape), and the best pure propagation can do (dense flow computed on the occluder-free frames, the only row that
# reads them; the masks are still the method's own). The noisy-mask row scores what a user with a segmenter's masks
# gets on real footage: the synthetic scenes' crisp edges make a segmenter's errors easier to undo there.
REAL_ROWS: dict[str, dict] = {
    "ours": {},
    "ours, noisy masks": {NOISY_MASKS: True},
    "ours, no shape memory (window only)": {"memory": False},
    "per-frame Telea, target's pixels": {"completer": "spatial-target"},
    "per-frame Telea, whole frame": {"completer": "spatial"},
    "per-frame Telea, target's pixels, GT shape (best per-frame)": {"completer": "spatial-target", "masks": "gt"},
    "propagation, flow on occluder-free frames (oracle)": {ORACLE_FLOW: True},
    "ceiling: hidden shape from t±1's true masks, registered in-sample": {ADJACENT_TRUTH: True},
}
REAL_SEQUENCES = {"bmx-trees": "a person riding a bicycle", "car-roundabout": "a car", "drift-chicane": "a car",
                  "blackswan": "a swan"}  # the DAVIS sequences of ../shared/data, and what each one's target is
# the occluders composited over the DAVIS sequences, by suite
SUITE_OCCLUDERS = {"real": ("bars", "hand"), "grip": ("grip",)}


def shared_data() -> Path | None:
    """../shared/data beside the checkout (or HOI_SHARED_DATA), when it is there."""
    env = os.environ.get("HOI_SHARED_DATA")
    for d in ([Path(env)] if env else []) + [Path(__file__).resolve().parents[3].parent / "shared" / "data",
                                              Path.cwd().parent / "shared" / "data"]:
        if d.is_dir():
            return d
    return None


def real_suite(root: Path, data: Path, seed: int = 0,
               occluders: tuple[str, ...] = SUITE_OCCLUDERS["real"]) -> list[Path]:
    """The DAVIS sequences of `data` with each occluder composited, made once under root. The occluders' tracks and
    textures are drawn from `seed`: 0 is the development suite, the one every constant was chosen on."""
    from ..synth.from_video import synth_from_video

    dirs = []
    for name, prompt in REAL_SEQUENCES.items():
        src = data / f"davis-{name}"
        if not src.is_dir():
            continue
        for occ in occluders:
            d = root / (f"{name}-{occ}" if seed == 0 else f"{name}-{occ}-seed{seed}")
            if not (d / "meta.json").is_file():
                synth_from_video(src / "frames", src / "masks", d, seed=seed, occluder=occ, prompt=prompt, fps=24.0)
            dirs.append(d)
    return dirs


def _oracle_motions(seq):
    """Dense flow between consecutive occluder-free frames (gt/target_rgb), computed when the pipeline asks."""
    flow = DISFlow("medium")

    def motions(k: int):
        a, b = seq.gt_target_rgb(k), seq.gt_target_rgb(k + 1)
        return PairMotion(flow(a, b)), PairMotion(flow(b, a))
    return motions


def _register(dst: np.ndarray, src: np.ndarray) -> np.ndarray:
    """src (a bool mask) brought onto dst by the homography that best lines the two up (ECC on the blurred masks,
    from the identity; the identity where ECC fails)."""
    a, b = (cv2.GaussianBlur(m.astype(np.float32), (0, 0), 1.5) for m in (dst, src))
    W = np.eye(3, dtype=np.float32)
    try:
        _, W = cv2.findTransformECC(a, b, W, cv2.MOTION_HOMOGRAPHY,
                                    (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5), None, 1)
    except cv2.error:
        W = np.eye(3, dtype=np.float32)
    h, w = dst.shape
    return cv2.warpPerspective(src.astype(np.uint8), W, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0


def adjacent_truth_shape(seq, t: int) -> np.ndarray:
    """Frame t's full shape as the true amodal masks of t - 1 and t + 1 give it: each registered onto t's own true mask
    (a homography fitted in-sample, seeing the answer), kept where both say target (the one there is at either end).
    Whole, exact shapes carried one frame, by a motion fitted to the answer: what stays wrong is how much the
    annotation itself changes from frame to frame (thin parts, motion blur, real occluders the masks leave out), so
    this is a ceiling for any method that carries shape from neighbouring frames. Reads gt/: the benchmark only."""
    truth = seq.gt_amodal(t)
    shapes = [_register(truth, seq.gt_amodal(k)) for k in (t - 1, t + 1) if 0 <= k < seq.n_frames]
    return np.logical_and.reduce(shapes) if shapes else truth


def _method_masks(seq, cfg: PipelineConfig) -> dict[int, FrameMasks]:
    """The method's own frame masks of every frame (what the oracle and the ceiling rows start from)."""
    found: dict[int, FrameMasks] = {}
    identify_frames(seq, cfg, range(seq.n_frames), lambda m: found.__setitem__(m.t, m))
    return found


def _adjacent_truth_masks(seq, cfg: PipelineConfig) -> dict[int, FrameMasks]:
    """The method's frame masks with M_projected replaced by adjacent_truth_shape (the same roi and occluder)."""
    found = _method_masks(seq, cfg)
    for t, m in found.items():
        if m.roi is None:
            continue
        amodal, occlusion = identify_occlusion(seq.target_mask(t), seq.occluder_mask(t), adjacent_truth_shape(seq, t),
                                               cfg.occluder_dilation)
        inside = np.zeros_like(amodal)
        inside[m.roi[0]:m.roi[1], m.roi[2]:m.roi[3]] = True
        found[t] = FrameMasks(t, m.roi, amodal & inside, occlusion & inside)
    return found


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _score_child(seq_dir: str, config: dict, conn) -> None:
    try:
        limit_threads()
        keep_freed_memory()
        config = dict(config)
        seq = load_sequence(seq_dir)
        if config.pop(EXACT_POINTS, False):  # the exact points, or the human target's exact body
            if (Path(seq_dir) / "gt" / "points").is_dir():
                seq.points_files = in_order((Path(seq_dir) / "gt" / "points").glob("*.ply"))
            else:
                from ..body import load_body

                seq.body = load_body(Path(seq_dir) / "gt" / "body.npz", seq.n_frames)
        config.pop(NOISY_MASKS, None)  # the parent already chose the noisy copy
        scorer = SequenceScorer(seq)
        scoring = [0.0]

        clip_dir = os.environ.get("HOI_CLIP_MODEL")  # the CLIP columns, where a local CLIP model is named
        kept = []

        def on_frame(r):
            t0 = time.perf_counter()
            scorer.add(r.t, r.completed)
            if clip_dir:
                kept.append(r.completed)
            scoring[0] += time.perf_counter() - t0

        t0 = time.perf_counter()
        if config.pop(ADJACENT_TRUTH, False):  # the ceiling's masks, completed by the method
            found = _adjacent_truth_masks(seq, PipelineConfig(**config))
            stages = complete_frames(seq, PipelineConfig(**config), on_frame=on_frame, masks=found.__getitem__)
        elif config.pop(ORACLE_FLOW, False):  # the method's masks, then completion along the clean frames' flow
            found = _method_masks(seq, PipelineConfig(**config))
            stages = complete_frames(seq, PipelineConfig(**{**config, "motion": "flow"}), on_frame=on_frame,
                                     motions=_oracle_motions(seq), masks=found.__getitem__)
        else:
            stages = complete_frames(seq, PipelineConfig(**config), on_frame=on_frame)
        seconds = time.perf_counter() - t0 - scoring[0]
        clip = {}
        if clip_dir:
            from ..models.clip import ClipScorer

            clip = ClipScorer(clip_dir).scores(kept, seq.prompt)
        conn.send({"ok": True, **scorer.result(), **clip, "seconds": seconds, "stages": stages,
                   "peak_rss_mb": _peak_rss_mb()})
    except Exception as e:  # the parent reports it against the row
        conn.send({"ok": False, "error": f"{type(e).__name__}: {e}"})
    finally:
        conn.close()


def run_isolated(seq_dir: str, config: dict) -> dict:
    # spawn, not fork: a forked child can deadlock in the thread pool OpenCV started in the parent
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_score_child, args=(str(seq_dir), config, child))
    p.start()
    child.close()
    result = parent.recv()
    p.join()
    if not result.pop("ok"):
        raise RuntimeError(f"{seq_dir} with {config}: {result['error']}")
    return result


def synthetic_suite(root: Path, seeds=(0, 1, 2), frames: int = 48) -> list[Path]:
    """The box carried by the figure (seeds 0, 1, 2; estimated points), and the figure as the target behind the box
    it holds (seed 0; non-rigid, with an estimated body.npz)."""
    from ..synth.scene import synth_sequence

    dirs = []
    for target, s in [("object", s) for s in seeds] + [("human", seeds[0])]:
        d = root / (f"synth-{s}" if target == "object" else f"synth-human-{s}")
        if not (d / "meta.json").is_file():
            synth_sequence(d, frames=frames, seed=s, target=target)
        dirs.append(d)
    return dirs


def _variant(d: Path, cfg: dict, work: Path) -> Path | None:
    """The sequence directory a row runs on (None: the row does not apply to d); a copy it needs is made under work,
    never beside a sequence the user gave."""
    if cfg.get(EXACT_POINTS):
        return d if (d / "gt" / "points").is_dir() or (d / "gt" / "body.npz").is_file() else None
    if cfg.get(NOISY_MASKS):
        from ..synth.perturb import noisy_masks

        noisy = work / f"{d.name}-noisy-masks"
        if not (noisy / "meta.json").is_file():
            noisy_masks(d, noisy)
        return noisy
    return d


def bench_amodal(data: list[Path] | None = None, rows: dict[str, dict] | None = None, progress: bool = True,
                 suite: str = "synthetic", work: Path | None = None, seed: int = 0) -> dict:
    """The table of `rows` over the sequences `data`, or over the suite's own, made under `work` (default a temporary
    directory) with the copies some rows need. The real and grip suites need ../shared/data: ValueError when it is not
    there. `seed` draws the suite's own sequences: their occluders, the synthetic scenes 3 seed .. 3 seed + 2.
    Seed 0 is the development suite; any other gives sequences no constant was chosen on."""
    rows = rows or (AMODAL_ROWS if suite == "synthetic" else REAL_ROWS)
    tmp = None
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="hoi-bench-")
        work = Path(tmp.name)
    if not data:
        if suite != "synthetic":
            shared = shared_data()
            if shared is None:
                raise ValueError(f"the {suite} suite needs ../shared/data (or HOI_SHARED_DATA); it is not here")
            data = real_suite(Path(work), shared, seed, SUITE_OCCLUDERS[suite])
        else:
            data = synthetic_suite(Path(work), seeds=tuple(3 * seed + i for i in range(3)))
    results = {}
    for d in data:
        seq = load_sequence(d, check_masks=False)
        if not seq.has_ground_truth():
            raise ValueError(f"{d}: no gt/amodal and gt/target_rgb to score against")
        for name, cfg in rows.items():
            if cfg.get("projection") == "temporal" and seq.points_files is None and seq.body is None:
                continue  # the same as "ours" where there are neither points nor a body
            if cfg.get("motion") == "rigid" and seq.body is None:
                continue  # the same as "ours" where no body moves the layer
            where = _variant(Path(d), cfg, Path(work))
            if where is None:
                continue
            if progress:
                print(f"  {seq.name}: {name} ...", flush=True)
            results.setdefault(name, []).append({"sequence": seq.name, **run_isolated(str(where), cfg)})
    if tmp is not None:
        tmp.cleanup()
    return {"rows": {name: _pool(runs) for name, runs in results.items()}, "per_sequence": results,
            "config": asdict(PipelineConfig()), "sequences": [str(d) for d in data], "seed": seed}


def _pool(runs: list[dict]) -> dict:
    frames = sum(r["frames"] for r in runs)
    mean = lambda k: sum(r[k] * r["frames"] for r in runs) / frames  # noqa: E731 (frame-weighted over sequences)
    pooled = {"iou": mean("iou"), "coverage": mean("coverage"), "psnr_hidden": mean("psnr_hidden"),
              "psnr_claimed": mean("psnr_claimed"), "warp_err": mean("warp_err"),
              "tc_ncc": mean("tc_ncc"), "fps": frames / sum(r["seconds"] for r in runs),
              "peak_rss_mb": max(r["peak_rss_mb"] for r in runs), "frames": frames}
    if all("clip_score" in r for r in runs):
        pooled.update(clip_score=mean("clip_score"), tc_score=mean("tc_score"))
    return pooled


def format_table(result: dict) -> str:
    clip = all("clip_score" in r for r in result["rows"].values())
    lines = ["| method | IoU % | coverage % | PSNR hidden dB | PSNR claimed dB | warp err x1e-3 | TC-NCC | frames/s "
             "| peak RSS MB |" + (" CLIP score | TC score |" if clip else ""),
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if clip else "")]
    for name, r in result["rows"].items():
        lines.append(f"| {name} | {r['iou']:.1f} | {r['coverage']:.1f} | {r['psnr_hidden']:.2f} "
                     f"| {r['psnr_claimed']:.2f} | {r['warp_err']:.1f} | {r['tc_ncc']:.3f} "
                     f"| {r['fps']:.1f} | {r['peak_rss_mb']:.0f} |"
                     + (f" {r['clip_score']:.2f} | {r['tc_score']:.4f} |" if clip else ""))
    return "\n".join(lines)


def format_per_sequence(result: dict) -> str:
    """One line per (sequence, row): the per-sequence targets are read here."""
    lines = ["| sequence | method | IoU % | coverage % | PSNR hidden dB | PSNR claimed dB | warp err x1e-3 | frames/s |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    seqs = sorted({r["sequence"] for runs in result["per_sequence"].values() for r in runs})
    for s in seqs:
        for name, runs in result["per_sequence"].items():
            for r in runs:
                if r["sequence"] == s:
                    lines.append(f"| {s} | {name} | {r['iou']:.1f} | {r['coverage']:.1f} | {r['psnr_hidden']:.2f} "
                                 f"| {r['psnr_claimed']:.2f} | {r['warp_err']:.1f} "
                                 f"| {r['frames'] / r['seconds']:.1f} |")
    return "\n".join(lines)
