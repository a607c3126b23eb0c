"""Several targets in one job (the object hidden by the person and the person hidden by the object): the one place
that loops over an input's targets in-process.

Each target is a Sequence of its own (contract.load_sequence(root, target=NAME)), so every step of the method runs
on it unchanged. Each target's flow is computed on the box around that target (pipeline.pair_flows), so that its
output is a one-target run's; targets with the same box share it, and each target's motion is fitted to its own masks.
A service job does the same across its stages (services/flow/tasks.py and the stage tasks loop over the targets).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..contract import OutputWriter, Sequence, camera_file, list_targets, load_sequence
from .btf_warping import PairMotion
from .deformable import body_pair, fit_camera
from .pipeline import (
    FrameResult,
    KeptInputs,
    PipelineConfig,
    Progress,
    StageBar,
    StageTimer,
    _check,
    _each,
    backends,
    clip_memory,
    complete_frames,
    fit_pair_motion,
    mesh_pair_motion,
    pair_flows,
    run_sequence,
    versions,
)


def target_sequences(root: str | Path, **kw) -> list[Sequence]:
    """One Sequence per target of the input (one, for the single-target layout)."""
    return [load_sequence(root, target=t.name, **kw) for t in list_targets(root)]


def is_multi_target(root: str | Path) -> bool:
    return list_targets(root)[0].name is not None


def shared_pair_motions(seqs: list[Sequence], config: PipelineConfig, pairs: Iterable[int],
                        on_pair: Callable[[int, list[tuple[PairMotion, PairMotion]]], None],
                        should_stop: Callable[[], bool] | None = None) -> dict:
    """The flow stage for the targets of one clip: each pair's two flows on each target's box (once per box), and
    each target's motions k -> k+1 and back from its own, handed to on_pair(k, [(forward, backward) of each
    target]). Per-stage seconds."""
    for seq in seqs:
        _check(seq, config)
    from ..models.backends import make_flow

    timer, flow, frames, masks, cameras = StageTimer(), None, {}, {}, {}
    first = seqs[0]  # the targets' frames are the same files

    def read(k: int) -> None:
        t0 = time.perf_counter()
        if k not in frames:
            frames[k] = first.frame(k)
            masks[k] = [(s.target_mask(k), s.occluder_mask(k)) for s in seqs]
        timer.add("read", t0)

    for k in _each(pairs, should_stop):
        for old in [i for i in frames if i < k]:
            del frames[old], masks[old]
        for old in [key for key in cameras if key[1] < k]:
            del cameras[old]
        read(k), read(k + 1)
        t0 = time.perf_counter()
        ends = [((frames[k], *masks[k][j]), (frames[k + 1], *masks[k + 1][j])) for j in range(len(seqs))]
        # a person with body/ moves with its mesh; a flow is computed only when some target needs it
        found = [mesh_pair_motion(config, partial(body_pair, s, k, partial(_camera, cameras, s, j, masks)),
                                  (s.height, s.width)) for j, s in enumerate(seqs)]
        if None in found:
            flow = flow or make_flow(config.flow)
            flows = {}
            found = [f or fit_pair_motion(config, pair_flows(flow, config, *e, flows), *e) for f, e in zip(found, ends)]
        timer.add("flow", t0)
        t0 = time.perf_counter()
        on_pair(k, found)
        for motions in found:  # a person's dense fields: made again when a window samples them
            for m in motions:
                m.forget()
        timer.add("write", t0)
    return dict(timer.seconds)


def _camera(cameras: dict, seq: Sequence, j: int, masks: dict, t: int) -> np.ndarray:
    """Target j's fitted camera of frame t (a person's mesh moved onto its visible mask), fitted once."""
    if (j, t) not in cameras:
        cameras[j, t] = fit_camera(seq.body, seq.camera.K, t, *masks[t][j])
    return cameras[j, t]


def prepass(seqs: list[Sequence], config: PipelineConfig, timer: StageTimer,
            progress: Progress | None = None) -> list[tuple]:
    """In-process, the job-level steps before masking for every target: the pair motions of the whole clip (one flow
    per pair for all targets) and each target's shape memory. Returns (motions, memory) per target, what
    complete_frames takes from a job's flow and memory stages. With raw flow as the motion (an ablation) nothing is
    kept: a dense field per pair of the whole clip does not fit in memory, so each target's window computes its own."""
    if config.motion == "flow" or seqs[0].n_frames < 2:
        return [(None, None)] * len(seqs)
    found = [dict() for _ in seqs]

    def keep(k, motions):
        for j, m in enumerate(motions):
            found[j][k] = m
        if progress is not None:
            progress("flow", seqs[0].n_frames - 1)

    for stage, seconds in shared_pair_motions(seqs, config, range(seqs[0].n_frames - 1), keep).items():
        if stage != "write":
            timer.seconds[stage] += seconds
    out = []
    for seq, motions in zip(seqs, found):
        t0 = time.perf_counter()
        memory = clip_memory(seq, config, motions.__getitem__, progress, stage=f"memory of {seq.target}")
        timer.add("memory", t0)
        out.append((motions.__getitem__, memory))
    return out


def run_input(input_dir: str | Path, out: str | Path, config: PipelineConfig | None = None,
              progress: bool = False, then: Callable[[Path], None] | None = None) -> dict:
    """`hoi run`: the single-target layout exactly as run_sequence writes it; several targets each under its name
    (completed/<name>/, masks/<name>/amodal, masks/<name>/occlusion, completed/<name>.mp4), one manifest."""
    config = config or PipelineConfig()
    try:
        multi = is_multi_target(input_dir)
    except Exception:
        multi = False  # run_sequence fails on the same input and says so
    if not multi:
        return run_sequence(input_dir, out, config, progress, then)
    from ..eval.consistency import SelfConsistency

    targets = list_targets(input_dir)
    # from the stage's first moment: OutputWriter says what an error or an interrupt leaves
    with OutputWriter(out, targets=[t.name for t in targets], source=input_dir) as writer:
        manifest = writer.manifest
        manifest.update(config=asdict(config), versions=versions(), backends=backends(config))
        seqs = [load_sequence(input_dir, target=t.name) for t in targets]
        kept = KeptInputs()  # one store for all: frames are decoded once for every target (masks are keyed by target)
        for seq in seqs:  # and one video reader: a video read backwards is copied once, not once a target
            seq.decoded, seq._video = kept, seqs[0]._video
        bar = StageBar() if progress else None
        timer = StageTimer()
        entries = []
        for seq, (motions, memory) in zip(seqs, prepass(seqs, config, timer, bar)):
            consistency = SelfConsistency()

            def on_frame(r: FrameResult, target=seq.target, consistency=consistency):
                writer.write_frame(r.t, r.completed, r.amodal, r.occlusion, target=target)
                consistency.add(r.completed)
                if bar is not None:
                    bar("completing", seq.n_frames * len(seqs))

            for stage, seconds in complete_frames(seq, config, on_frame=on_frame, motions=motions,
                                                  memory=memory).items():
                timer.seconds[stage] += seconds
            entries.append({"name": seq.target, "prompt": seq.prompt, "kind": seq.kind,
                            "self_consistency": consistency.result()})
        if bar is not None:
            bar.close()
        first = seqs[0]
        manifest.update(status="succeeded", sequence=first.name.rsplit("/", 1)[0], frames=first.n_frames,
                        size=[first.height, first.width], fps=first.fps, targets=entries,
                        stage_seconds={k: round(v, 4) for k, v in timer.seconds.items()},
                        wall_seconds=writer.seconds())
        writer.finish(first.fps, then)
    return manifest


def target_view(root: Path, seq: Sequence, dest: Path) -> Path:
    """One target of a multi-target input as a single-target input directory of links (frames, its masks, camera,
    points, body, gt), for the steps that read a whole input directory (the 3D reconstruction, hoi/splat)."""
    dest.mkdir(parents=True)
    name = seq.target
    links = {"frames": root / "frames", "masks/target": root / "masks" / name / "target",
             "masks/occluder": root / "masks" / name / "occluder", "camera.json": root / camera_file(name),
             "points": root / "points" / name, "body": root / "body" / name, "body.npz": root / "body" / f"{name}.npz",
             "gt": root / "gt" / name, "video.mp4": root / "video.mp4"}
    for rel, src in links.items():
        if src.exists():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            os.symlink(src.resolve(), dest / rel)
    (dest / "meta.json").write_text(json.dumps({"name": seq.name, "prompt": seq.prompt, "kind": seq.kind,
                                                "fps": seq.fps}))
    return dest


def reconstruct_targets(input_dir: str | Path, out: str | Path, recon, reconstruct_one: Callable,
                        progress: bool = False) -> list[dict]:
    """`hoi run --reconstruct` of a multi-target output: each target with a camera (camera/<name>.json) is
    reconstructed by reconstruct_one(input_dir, out_dir, recon, progress=...) (the one-target function: the object
    splat, the avatar of a human target with body/, or None for a person without one) from a one-target view of the
    input, its files landing in
    OUT/splat/<name>/ and its manifest section in that target's entry of OUT/manifest.json."""
    input_dir, out = Path(input_dir), Path(out)
    done = []
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest["targets"]:
        seq = load_sequence(input_dir, target=entry["name"], check_masks=False)
        if seq.camera is None:
            continue
        with tempfile.TemporaryDirectory(prefix="hoi-recon-") as tmp:
            view = target_view(input_dir, seq, Path(tmp) / "input")
            part = Path(tmp) / "out"
            part.mkdir()
            os.symlink((out / "completed" / seq.target).resolve(), part / "completed")
            (part / "manifest.json").write_text(json.dumps({"status": "succeeded"}))
            try:
                stats = reconstruct_one(view, part, recon, progress=progress)
            except Exception as e:  # this target's entry says why; those before it keep theirs
                entry["reconstruction"] = {"status": "failed", "error": f"{type(e).__name__}: {e}"}
                (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
                raise
            if stats is None:  # nothing to reconstruct for this target (a person without its body)
                continue
            entry["reconstruction"] = json.loads((part / "manifest.json").read_text()).get("reconstruction")
            dest = out / "splat" / seq.target
            if dest.exists():
                shutil.rmtree(dest)
            dest.mkdir(parents=True)
            for p in part.iterdir():
                if p.name not in ("completed", "manifest.json"):
                    shutil.move(str(p), dest / p.name)
        done.append({"target": seq.target, "dir": str(dest), **stats})
        (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return done
