"""The `hoi` command."""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import signal
import sys
from pathlib import Path

from .contract import MAX_FPS, MIN_FRAME_SIDE, InputError, fields_file, input_notes, is_run_output
from .models.hub import MODELS


def _finite(obj):
    """obj with NaN and infinities as None: JSON has no NaN (json.dumps would write a bare NaN that other readers
    refuse), and a score can be undefined (warp error over one frame, coverage with nothing hidden)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | Path, obj: dict) -> None:
    from .contract import written

    with written(Path(path)) as part:
        part.write_text(json.dumps(_finite(json.loads(json.dumps(obj, default=float))), indent=2))


def _score(value: float, spec: str, unit: str = "") -> str:
    """A score as text; 'n/a' where it is undefined (NaN)."""
    return "n/a" if value != value else format(value, spec) + unit


def _size(text: str) -> tuple[int, int]:
    """'WxH' -> (height, width)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 854x480, not {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be at least 1x1, not {text!r}")
    if w * h > MAX_SIZE_PIXELS:  # 100000x100000 asked numpy for 74 GiB; 20000x20000 grew to 24 GB before the OOM killer
        raise argparse.ArgumentTypeError(f"size {text!r} is {w * h} pixels, over the limit of {MAX_SIZE_PIXELS} "
                                         "(4096x4096)")
    return h, w


MAX_SIZE_PIXELS = 4096 * 4096  # the service's HOI_MAX_FRAME_PIXELS default


def whole_number(what: str, least: int, most: int | None = None):
    """An argparse type: a whole number from `least` (to `most`); `what` names it in the refusal."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = least - 1
        if n < least or (most is not None and n > most):
            bound = f">= {least}" if most is None else f"from {least} to {most}"
            raise argparse.ArgumentTypeError(f"{what} is a whole number {bound}, not {text!r}")
        return n
    return parse


_count, _seed = whole_number("a count", 1), whole_number("a seed", 0)


def _fps(text: str) -> float:
    try:
        fps = float(text)
    except ValueError:
        fps = math.nan
    if not math.isfinite(fps) or fps <= 0 or fps > MAX_FPS:  # OpenCV's mp4 writer does not open past 65535
        raise argparse.ArgumentTypeError(f"a frame rate is a number > 0 and at most {MAX_FPS:g} such as 30, not "
                                         f"{text!r}")
    return fps


def _text(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty prompt; say what the target is, such as 'a car'")
    return text.strip()


def _config(args):
    from .amodal.pipeline import PipelineConfig

    fields = fields_file(args.config, "pipeline config", '{"window": 7}')
    flags = {name: getattr(args, name) for name in ("window", "flow", "attention", "motion", "completer")
             if getattr(args, name, None) is not None}
    # the file's own errors name it; a field a flag overrides is not the file's error
    _from_file(args.config, PipelineConfig.from_dict, {k: v for k, v in fields.items() if k not in flags})
    return PipelineConfig.from_dict({**fields, **flags})


def _from_file(path, parse, fields: dict):
    """parse(fields), where an error names the file the fields came from (--config, --recon-config)."""
    try:
        return parse(fields)
    except (TypeError, ValueError) as e:
        if not path:
            raise
        raise InputError(f"{path}: {e}") from None


def _reconstruct_one(input_dir, out, recon, progress: bool = False) -> dict | None:
    """One target's reconstruction: the avatar of a human target with body/, else the object splat; None for a human
    target without its body (a rigid splat of a person cannot be right; the service trains none either)."""
    from .contract import load_sequence
    from .splat.avatar import reconstruct_avatar_output, wants_avatar
    from .splat.reconstruction import reconstruct_output

    if wants_avatar(input_dir):
        return reconstruct_avatar_output(input_dir, out, recon, progress=progress)
    seq = load_sequence(input_dir, check_masks=False)
    if seq.kind == "human":
        print(f"{seq.name}: a human target without body/: no 3D reconstruction (an avatar needs its body meshes)")
        return None
    return reconstruct_output(input_dir, out, recon, progress=progress)


def _check_camera(input_dir) -> None:
    """--reconstruct of one target needs its camera.json: said before the completion's minutes, not after them. (A
    person without body/ gets no splat, camera or not; of several targets, those without a camera are skipped.)"""
    from .amodal.targets import is_multi_target
    from .contract import load_sequence
    from .splat.avatar import wants_avatar

    try:
        if is_multi_target(input_dir):
            return
        seq = load_sequence(input_dir, check_masks=False)
    except (InputError, ValueError):
        return  # bad input: the run itself says so
    if seq.camera is None and (seq.kind != "human" or wants_avatar(input_dir)):
        raise InputError(f"{seq.root}: --reconstruct needs camera.json (intrinsics and per-frame poses)")


@contextlib.contextmanager
def _reconstruction_recorded(out):
    """A reconstruction that fails after the completion succeeded: the output's manifest says so (the completed
    frames stay, and are what it says succeeded)."""
    try:
        yield
    except Exception as e:
        path = Path(out) / "manifest.json"
        manifest = json.loads(path.read_text())
        manifest["reconstruction"] = {"status": "failed", "error": f"{type(e).__name__}: {e}"}
        path.write_text(json.dumps(manifest, indent=2))
        raise


def cmd_run(args) -> int:
    from .amodal.targets import reconstruct_targets, run_input
    from .threads import keep_freed_memory, limit_threads

    keep_freed_memory()
    if args.threads:
        limit_threads()
    recon = None
    if args.reconstruct:
        from .splat.reconstruction import recon_config

        recon = _from_file(args.recon_config, recon_config,
                           fields_file(args.recon_config, "reconstruction", '{"iterations": 2000}'))
        _check_camera(args.input)
    for note in input_notes(args.input):
        print(f"hoi run: note: {note}", file=sys.stderr)
    failed, done = [], []  # what went where: said once OUT is in place, not before (an interrupt may yet keep it)

    def completed(stage: Path) -> None:
        """The completion's summary, then the reconstruction into the staging directory, before it takes OUT's
        place: an interrupt during training leaves OUT as it was; a failure is in the manifest, beside the completed
        frames, and then the run's error."""
        manifest = json.loads((stage / "manifest.json").read_text())
        stages = ", ".join(f"{k} {v:.1f}s" for k, v in manifest["stage_seconds"].items())
        done.append(f"{manifest['frames']} frames -> {args.out} in {manifest['wall_seconds']:.1f}s ({stages})")
        if recon is None:
            return
        try:
            if "targets" in manifest:  # several targets: each its own, in OUT/splat/<name>/
                for st in reconstruct_targets(args.input, stage, recon, _reconstruct_one, progress=not args.quiet):
                    done.append(f"{st['target']}: {st['gaussians']} Gaussians, {st['iterations']} iterations in "
                                f"{st['train_seconds']:.0f}s -> {Path(args.out) / Path(st['dir']).relative_to(stage)}")
                return
            with _reconstruction_recorded(stage):
                st = _reconstruct_one(args.input, stage, recon, progress=not args.quiet)
        except Exception as e:
            if is_run_output(Path(args.out), "succeeded"):
                raise  # the earlier output stays as it was (OutputWriter), its splat with it, not this run's part
            failed.append(e)
            return
        if st is not None:
            from .splat.avatar import wants_avatar

            avatar = wants_avatar(args.input)
            h = st["held_out"]
            score = f"; held-out PSNR-M {h['psnr_m']:.2f} dB vs {st['reference']}" if h.get("frames") else ""
            files = ("avatar.npz, avatar.ply, avatar.splat, avatar.mp4" if avatar
                     else "object.ply, object.splat, turntable.mp4")
            done.append(f"{'avatar' if avatar else 'splat'}: {st['gaussians']} Gaussians, {st['iterations']} "
                        f"iterations in {st['train_seconds']:.0f}s ({st['rasterizer']} rasterizer){score} -> "
                        f"{args.out}/{files}")

    run_input(args.input, args.out, _config(args), progress=not args.quiet, then=completed)
    print("\n".join(done), flush=True)
    if failed:
        raise failed[0]
    return 0


def _camera_file(path):
    from .contract import read_camera

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such camera file")
    return read_camera(path, None)


def _read_splat_file(path: Path):
    from .splat.files import read_ply, read_splat

    if path.is_dir():
        raise InputError(f"{path}: a directory, not a splat file (.ply or .splat)")
    if not path.is_file():
        raise InputError(f"{path}: no such splat file")
    return read_splat(path) if path.suffix.lower() == ".splat" else read_ply(path)


def _video_out(out: Path, also: tuple[str, ...] = ()) -> Path:
    """--out of hoi render, checked before any work: OpenCV's writer writes nothing, and says nothing, for a folder,
    another extension or a missing parent, and crashes on a name that is not UTF-8."""
    from .contract import check_path_encodes

    check_path_encodes(out)
    if out.suffix.lower() not in (".mp4",) + also:
        raise InputError(f"{out}: --out is a {' or '.join(('.mp4',) + also)} file")
    _file_out(out, "--out")
    return out


def _file_out(path: Path, option: str) -> None:
    """A file `option` names, before the work whose result it holds: not a folder, and in one that exists."""
    if path.is_dir():
        raise InputError(f"{path}: a directory; {option} names the file to write")
    if not path.parent.is_dir():
        raise InputError(f"{path.parent}: no such folder to hold {option}'s file")
    from .contract import written_through

    # said now, not after the work (a read-only mount, another user's folder); what is written through (a link,
    # /dev/stdout) does not write its folder
    if not written_through(path) and not os.access(path.parent, os.W_OK):
        raise InputError(f"{path.parent}: a folder this user cannot write, for {option}'s file")


def cmd_render(args) -> int:
    from .contract import written
    from .splat.reconstruction import render_trajectory

    path = Path(args.splat)
    given = [Path(p) for p in (args.splat, args.poses, args.body, args.camera, args.object) if p]
    if any(Path(args.out).resolve() == p.resolve() for p in given):  # it would be replaced by what it rendered
        raise InputError(f"{args.out}: --out names one of the files read; name a new file")
    if path.suffix.lower() == ".npz":
        from .splat.avatar import render_avatar_command

        if args.object and not args.poses:
            raise ValueError("--object needs --poses camera.json: the object splat's poses in the avatar's scene")
        k_file = args.camera or args.poses
        camera = _camera_file(k_file) if k_file else None
        obj = (_read_splat_file(Path(args.object)), _camera_file(args.poses)) if args.object else None
        out = _video_out(Path(args.out), also=(".ply", ".splat"))
        if camera is not None and not args.size and out.suffix.lower() == ".mp4":  # a posed splat takes no frame
            _frame_of(camera, k_file, 1)
        with written(out) as part:
            said = render_avatar_command(path, args.body, camera, obj, part, args.size, args.fps, args.frame or 0,
                                         progress=not args.quiet)
        print(said.replace(str(part), str(out)))
        return 0
    if args.body or args.object or args.camera or args.frame is not None:
        raise ValueError("--body, --camera, --object and --frame go with an avatar (avatar.npz); a splat takes "
                         "--poses")
    if not args.poses:
        raise ValueError("rendering a splat needs --poses camera.json")
    _video_out(Path(args.out))
    cam = _camera_file(args.poses)
    g = _read_splat_file(path)
    n = len(cam.poses)
    h, w = args.size or _frame_of(cam, args.poses, 0)  # as --help says
    with written(Path(args.out)) as part:
        render_trajectory(g, cam.K, cam.poses, (h, w), part, args.fps, progress=not args.quiet)
    print(f"{n} frames of {path.name} -> {args.out}")
    return 0


def _frame_of(cam, camera_file, extra: int) -> tuple[int, int]:
    """The rendered frame's (h, w) without --size: twice the principal point (+ extra), bounded as --size is."""
    h, w = int(round(2 * cam.K[1, 2])) + extra, int(round(2 * cam.K[0, 2])) + extra
    if h < 1 or w < 1 or h * w > MAX_SIZE_PIXELS:
        raise InputError(f"{camera_file}: K's principal point ({cam.K[0, 2]:g}, {cam.K[1, 2]:g}) makes a {w}x{h} "
                         f"frame, outside 1x1 .. {MAX_SIZE_PIXELS} pixels; give --size WxH")
    return h, w


def cmd_bench_recon(args) -> int:
    from .eval.recon import bench_recon, format_recon

    if args.target == "human":
        from .eval.recon_human import bench_recon_human, format_recon_human

        r = bench_recon_human(frames=args.frames or 64, views=args.views or 16, iterations=args.iterations or 600,
                              seed=args.seeds[0], crop=args.crop, points=args.points)
        print(format_recon_human(r))
        if args.json:
            write_json(args.json, r)
        return 0
    r = bench_recon(frames=args.frames or 90, views=args.views or 30, iterations=args.iterations or 1000,
                    seeds=args.seeds)
    print(format_recon(r))
    if args.json:
        write_json(args.json, r)
    return 0


def cmd_synth(args) -> int:
    from .contract import check_path_encodes
    from .synth.from_video import synth_from_video
    from .synth.scene import synth_sequence

    check_path_encodes(Path(args.out))

    # an option of the other kind of sequence is refused, not ignored (the output was the default's, byte for byte)
    procedural = [o for o, v in (("--size", args.size), ("--target", args.target), ("--targets", args.targets),
                                 ("--points", args.points)) if v is not None]
    if args.from_video:
        if procedural:
            raise ValueError(f"{', '.join(procedural)}: for a procedural sequence; --from-video takes the footage's "
                             "size and its one target")
        frames, masks = args.from_video
        out = synth_from_video(frames, masks, args.out, seed=args.seed, max_frames=args.frames,
                               **{k: v for k, v in (("prompt", args.prompt), ("fps", args.fps),
                                                    ("occluder", args.occluder)) if v is not None})
    elif args.prompt is not None or args.fps is not None or args.occluder is not None:
        raise ValueError("--prompt, --fps and --occluder go with --from-video (a procedural sequence has its own)")
    elif args.targets is not None and args.target:
        raise ValueError("--target or --targets, not both")
    elif min(args.size or (240, 320)) < MIN_FRAME_SIDE:  # a sequence hoi run would refuse
        raise ValueError(f"--size {args.size[1]}x{args.size[0]}: hoi run needs at least {MIN_FRAME_SIDE} pixels on "
                         "each side")
    elif args.targets is not None:
        from .synth.multi import synth_targets

        if not args.targets.strip(","):
            raise ValueError("--targets: an empty list; name the targets, such as object,human")
        out = synth_targets(args.out, kinds=args.targets.split(","), frames=args.frames or 48, seed=args.seed,
                            size=args.size or (240, 320), points=args.points or "estimated")
    else:
        out = synth_sequence(args.out, frames=args.frames or 48, seed=args.seed, size=args.size or (240, 320),
                             target=args.target or "object", points=args.points or "estimated")
    meta = json.loads((Path(out) / "meta.json").read_text())
    ratios = meta["occlusion_ratio"] if "targets" in meta else {"the target": meta["occlusion_ratio"]}
    for name, r in ratios.items():
        print(f"wrote {len(r)} frame{'s' * (len(r) != 1)} to {out}; occlusion ratio of {name} {min(r):.0%}..{max(r):.0%}, "
              f"mean {sum(r) / len(r):.0%}")
    return 0


def _replaces_data(json_file: Path, input_dir: Path, output: Path) -> bool:
    """Whether --json would replace a file that is data: any of the input's, or the output's manifest and frames (a
    scores file the user put in OUT earlier may be written again)."""
    if not json_file.is_file():
        return False
    f = json_file.resolve()
    if input_dir.resolve() in f.parents:
        return True
    return output.resolve() in f.parents and (f.name == "manifest.json" or f.parent != output.resolve())


def cmd_eval(args) -> int:
    """Score an output directory against its input's ground truth."""
    import cv2
    import numpy as np

    from .amodal.targets import target_sequences
    from .contract import check_path_encodes, frame_name, output_dirs, run_manifest
    from .eval.metrics import SequenceScorer

    if args.json and _replaces_data(Path(args.json), Path(args.input), Path(args.output)):
        raise InputError(f"{args.json}: --json names a file of the input or of the output; name a new file")

    output = Path(args.output)
    for given, what in ((Path(args.input), "input"), (output, "output")):
        check_path_encodes(given)  # OpenCV's reader crashes on a name that is not UTF-8
        if given.is_file():
            raise InputError(f"{given}: a file, not an {what} directory")
    if not output.is_dir():
        raise InputError(f"{output}: no such output directory (hoi run INPUT --out {output} makes one)")
    run = run_manifest(output)
    if run is None:  # another tool's frames in this layout are scored as they are, said once
        what = "a manifest.json that is not hoi run's" if (output / "manifest.json").exists() else \
            "no manifest.json of hoi run's"
        print(f"hoi eval: note: {output} has {what}; scoring the frames it holds", file=sys.stderr)
        run = {}
    if run.get("status") == "failed":  # its frames were never written: say why instead
        raise InputError(f"{output}: that run failed, so there is nothing to score: {run.get('error')}")
    made_from = run.get("input")
    if made_from and Path(made_from).resolve() != Path(args.input).resolve():  # the input may since have moved
        print(f"hoi eval: note: {output} was made from {made_from}, not {args.input}", file=sys.stderr)
    results, missing = {}, []
    for seq in target_sequences(args.input):  # each target against its own gt/ (gt/<name>/ with several)
        if not seq.has_ground_truth():
            gt = seq.gt_root.relative_to(seq.root).as_posix()
            missing.append(" and ".join(f"{gt}/{d}" for d in ("amodal", "target_rgb") if not (seq.gt_root / d).is_dir()))
            if seq.target is not None:
                print(f"{seq.target}: no {missing[-1]} to score against")
            continue
        made = Path(args.output) / output_dirs(seq.target)[0]
        extra = sum(not p.name.startswith(".") for p in made.glob("*.png")) - seq.n_frames if made.is_dir() else 0
        if extra > 0:  # fewer are named below, as the first one missing
            raise InputError(f"{made}: {seq.n_frames + extra} frames, but the input has {seq.n_frames}: an output "
                             "of another input?")
        scorer = SequenceScorer(seq)
        for t in range(seq.n_frames):
            path = made / frame_name(t)
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None  # no OpenCV warning
            if img is None or img.ndim != 3 or img.shape[2] != 4:
                fewer = f" ({seq.n_frames + extra} frames, but the input has {seq.n_frames})" if extra < 0 else ""
                raise InputError(f"{path}: missing or not an RGBA image{fewer}")
            if img.dtype != np.uint8:  # scored as 8-bit it gave -42 dB
                raise InputError(f"{path}: {img.dtype.itemsize * 8}-bit; expected an 8-bit RGBA image")
            if img.shape[:2] != (seq.height, seq.width):
                raise InputError(f"{path}: {img.shape[1]}x{img.shape[0]}, but the input's frames are "
                                 f"{seq.width}x{seq.height}: an output of another input?")
            scorer.add(t, cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA))
        r = results[seq.target] = scorer.result()
        print(f"{seq.target + ': ' if seq.target else ''}IoU {_score(r['iou'], '.1f', '%')}  coverage "
              f"{_score(r['coverage'], '.1f', '%')}  PSNR(hidden) {_score(r['psnr_hidden'], '.2f', ' dB')}  "
              f"PSNR(claimed) {_score(r['psnr_claimed'], '.2f', ' dB')}  warp error {_score(r['warp_err'], '.1f', 'e-3')}"
              f"  TC-NCC {_score(r['tc_ncc'], '.3f')}  over {r['frames']} frames")
    if not results:
        raise InputError(f"{args.input}: no {', '.join(missing)} to score against")
    if args.json:  # one target: its scores, as before; several: by name
        write_json(args.json, results[None] if None in results else results)
    return 0


def cmd_bench_amodal(args) -> int:
    from .eval.amodal import (
        AMODAL_ROWS,
        REAL_ROWS,
        bench_amodal,
        format_per_sequence,
        format_table,
        shared_data,
    )

    if args.suite != "synthetic" and not args.data and shared_data() is None:
        print(f"hoi bench amodal --suite {args.suite}: skipped: ../shared/data (or HOI_SHARED_DATA) is not here")
        return 0
    rows = AMODAL_ROWS if args.suite == "synthetic" else REAL_ROWS
    if args.row:
        unknown = [r for r in args.row if r not in rows]
        if unknown:
            raise ValueError(f"--row: unknown {unknown}; rows of this suite: {list(rows)}")
        rows = {r: rows[r] for r in args.row}
    if args.data and args.seed:
        raise ValueError("--seed draws the suite's own sequences; it does not apply to --data")
    result = bench_amodal([Path(d) for d in args.data] if args.data else None, rows=rows, suite=args.suite,
                          work=Path(args.work) if args.work else None, seed=args.seed)
    print(format_table(result))
    print()
    print(format_per_sequence(result))
    if args.json:
        write_json(args.json, result)
    return 0


def cmd_bench_speed(args) -> int:
    from .eval.speed import bench_speed, bench_speed_real

    def show(r, what):
        shares = ", ".join(f"{k} {v:.0%}" for k, v in r["stage_share"].items())
        print(f"{what}: {r['size'][1]}x{r['size'][0]}, {r['frames']} frames, window {r['config']['window']}, flow "
              f"{r['config']['flow']}: {r['fps']:.2f} frames/s on one core{spread(r['fps_runs'])}, peak RSS "
              f"{r['peak_rss_mb']:.0f} MB\n  time: {shares}")

    def spread(runs):
        return f" (median of {len(runs)}: {min(runs):.2f}-{max(runs):.2f})" if len(runs) > 1 else ""

    r = bench_speed(size=args.size, frames=args.frames, data=Path(args.data) if args.data else None,
                    repeat=args.repeat)
    show(r, args.data or "procedural")
    real = [] if args.data or args.no_real else bench_speed_real(repeat=args.repeat)
    for row in real:
        show(row, row["sequence"])
    if not real and not args.data and not args.no_real:
        print("real footage: skipped: ../shared/data (or HOI_SHARED_DATA) is not here")
    if args.json:
        write_json(args.json, {**r, "real": real})
    return 0


def _counts(text: str) -> tuple[str, int]:
    stage, _, n = text.partition("=")
    try:
        return stage, int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected STAGE=COUNT like inpainting=2, not {text!r}") from None


# The service commands live in services/ (the core never imports it); the CLI only reaches them when asked.
def cmd_stack_up(args) -> int:
    from services import stack
    from services.jobs import STAGES

    workers = {s: 1 for s in STAGES}
    for stage, n in args.workers or []:
        if stage not in STAGES:
            raise ValueError(f"--workers: unknown stage {stage!r}; stages are {', '.join(STAGES)}")
        workers[stage] = n
    st = stack.up(args.state_dir, workers=workers, generalists=args.generalists, redis_db=args.redis_db)
    print(f"stack {st.id} up; gateway {st.gateway_url}; logs and state in {st.state_dir}")
    for p in st.processes:
        print(f"  {p['name']:<16} pid {p['pid']}")
    print("for a client of this stack:")
    for k in ("HOI_REDIS_URL", "HOI_S3_ENDPOINT_URL", "HOI_S3_BUCKET", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
        print(f"  export {k}={st.env[k]}")
    print(f"  export HOI_URL={st.gateway_url}  # what hoi submit and hoi jobs read")
    return 0


def cmd_stack_down(args) -> int:
    from services import stack

    stopped = stack.down(args.state_dir)
    print(f"stopped {', '.join(stopped)}" if stopped else f"no stack recorded in {args.state_dir}")
    return 0


def cmd_bench_service(args) -> int:
    from services.bench import bench_service

    r = bench_service(jobs=args.jobs, workers=args.workers, frames=args.frames, size=args.size,
                      chunk_size=args.chunk_size)
    for row in r["rows"]:
        print(f"W={row['workers']}: {row['fps']:.2f} frames/s end to end, job latency {row['latency_mean_s']:.1f}s "
              f"mean, {row['s3_bytes_per_frame'] / 1024:.1f} KiB/frame through S3; CPU s: "
              + ", ".join(f"{k} {v:.1f}" for k, v in sorted(row["cpu_s"].items())) + "; workers busy "
              + ", ".join(f"{k} {v:.0%}" for k, v in row["worker_busy"].items()))
    if "speedup" in r:  # only when W = 1 ran beside a larger W
        print(f"speedup W={r['rows'][-1]['workers']} vs W=1: {r['speedup']:.2f}x")
    if r["overhead"] is not None:  # measured on the W = 1 stack
        print(f"service overhead vs `hoi run` (W=1, one job): {r['overhead']:+.1%}")
    if args.json:
        write_json(args.json, r)
    return 0


def cmd_models_pull(args) -> int:
    from .models.hub import pull

    print(f"{args.name} -> {pull(args.name, args.dir)}")
    return 0


def cmd_segment(args) -> int:
    from .models.segmentation import (
        Prompt,
        SAM2Segmenter,
        check_request,
        parse_numbers,
        segment_sequence,
    )

    prompts = {}
    for role in ("target", "occluder"):
        box = getattr(args, f"{role}_box")
        prompts[role] = Prompt(
            box=parse_numbers(box, 4, f"--{role}-box") if box else None,
            points=[parse_numbers(v, 2, f"--{role}-point") for v in getattr(args, f"{role}_point")],
            negative=[parse_numbers(v, 2, f"--{role}-negative") for v in getattr(args, f"{role}_negative")])
    check_request(args.input, args.frame, prompts, args.force)  # before loading the model
    out = segment_sequence(args.input, SAM2Segmenter(args.sam2, args.sam2_config), args.frame, prompts,
                           force=args.force, progress=not args.quiet)
    print(f"masks -> {out}")
    return 0


# Commands whose code lives in services/ (the core never imports it at module level): each module named here has
# add_commands(sub, bench), which adds its subcommands to `hoi` (sub) and to `hoi bench` (bench), and keeps its own
# imports light until one of them runs.
SERVICE_COMMANDS: tuple[str, ...] = ("services.client", "services.keys", "services.view", "services.faults")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hoi", description="Occlusion-aware, temporally consistent amodal completion of "
                                "human-object interaction video (see README for the data contract).")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="complete the hidden regions of one sequence, in-process (no services)",
                       description="Run flow -> BTF warping -> fusion attention -> occlusion identification -> "
                       "completion over INPUT (a data-contract directory) and write OUT.")
    r.add_argument("input", help="input directory: frames/ or video.mp4, masks/target, masks/occluder, meta.json")
    r.add_argument("--out", required=True, help="output directory: new, empty or an earlier output holding only "
                   "what a run writes; replaced whole when the run ends (by a manifest.json saying why, when it "
                   "fails, unless it held an earlier output that succeeded; an interrupted run leaves it as it was)")
    r.add_argument("--window", type=int, help="n, frames on each side of t in the support set (default 7)")
    r.add_argument("--flow", help="flow backend: dis-medium (default), dis-fast, dis-ultrafast, raft-small:FILE, "
                   "raft-large:FILE")
    r.add_argument("--attention", choices=("per_position", "paper", "mean"), help="fusion attention form")
    r.add_argument("--motion", choices=("target", "rigid", "flow"),
                   help="target layer (default: a person with body/ moves with its mesh, anything else by one "
                        "similarity or affine map a frame pair), that map for a person too (rigid), or raw flow")
    r.add_argument("--completer", choices=("temporal", "spatial", "spatial-target"),
                   help="completion backend: temporal (default), or a per-frame Telea baseline from the whole frame "
                   "(spatial) or from the target's own pixels (spatial-target)")
    r.add_argument("--config", help="JSON file of pipeline config fields (flags override it)")
    r.add_argument("--threads", action="store_true", help="limit OpenCV, BLAS and torch (the splat's training too) to one thread")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--reconstruct", action="store_true",
                   help="then train a 3D Gaussian splat of the completed target (needs camera.json): writes "
                   "object.ply, object.splat, turntable.mp4, reconstruction.json; a human target with body/ gets "
                   "its animatable avatar instead: avatar.npz, avatar.ply, avatar.splat, avatar.mp4, "
                   "reconstruction.json")
    r.add_argument("--recon-config", help="JSON file of reconstruction fields (iterations, sample_fps, crop, "
                   "sh_degree, ...)")
    r.set_defaults(func=cmd_run)

    rd = sub.add_parser("render", help="render a splat along a pose trajectory, or re-animate an avatar",
                        description="Render SPLAT (.ply or .splat) with the intrinsics and each camera-from-object "
                        "pose of a camera.json, to a video. Or re-animate an AVATAR (avatar.npz of `hoi run "
                        "--reconstruct` on a human target): posed on each mesh of --body, with the K of --camera, "
                        "optionally with an --object splat moved by --poses in the same scene; --out X.ply / X.splat "
                        "writes the avatar posed on mesh --frame instead of a video.")
    rd.add_argument("splat", metavar="SPLAT_OR_AVATAR", help="object.ply / object.splat, or avatar.npz")
    rd.add_argument("--poses", help="camera.json with K and camera-from-object poses: the splat's trajectory; with "
                    "an avatar and --object, the object's poses (one per body mesh)")
    rd.add_argument("--body", help="avatar: body/ (00000.ply ...) or body.npz, the meshes to pose it on, one per "
                    "output frame (camera frame, the avatar's topology)")
    rd.add_argument("--camera", help="avatar: camera.json whose K renders it (its poses are not used; default: "
                    "the K of --poses)")
    rd.add_argument("--object", help="avatar: an object splat (.ply or .splat) in the same scene, moved by --poses")
    rd.add_argument("--frame", type=int, help="avatar with --out X.ply or X.splat: the body mesh whose "
                    "pose is written (default 0)")
    rd.add_argument("--out", required=True, help="video file (.mp4); for an avatar also a posed splat (.ply, .splat)")
    rd.add_argument("--size", type=_size, help="WxH (default: twice the principal point; an avatar's one pixel more)")
    rd.add_argument("--fps", type=_fps, default=15.0, help="frames per second of the video (default 15)")
    rd.add_argument("--quiet", action="store_true")
    rd.set_defaults(func=cmd_render)

    s = sub.add_parser("synth", help="write a sequence with exact ground truth",
                       description="A procedural HOI sequence (textured box carried by an articulated figure), or "
                       "with --from-video real footage with the figure composited over its target.")
    s.add_argument("out", help="output sequence directory")
    s.add_argument("--frames", type=_count, help="number of frames (default 48; with --from-video: all)")
    s.add_argument("--seed", type=_seed, default=0, help="draws the scene, or with --from-video the composited "
                   "occluder's track and textures (default 0)")
    s.add_argument("--size", type=_size, help="WxH of a procedural sequence (default 320x240)")
    s.add_argument("--from-video", nargs=2, metavar=("FRAMES", "MASKS"),
                   help="directories of real frames and target masks (0/255 PNG)")
    s.add_argument("--target", choices=("object", "human"),
                   help="procedural: the box is the target, carried by the figure (default), or the figure is the "
                   "target, hidden by the box it holds (non-rigid; its posed mesh per frame as body.npz, camera.json with "
                   "identity poses, no points/)")
    s.add_argument("--targets", metavar="object,human",
                   help="procedural: several targets in one sequence, the multi-target layout: the box (hidden by "
                   "the forearms that carry it) and the figure (hidden by the box), each with its own masks/NAME/, "
                   "gt/NAME/ and camera/NAME.json (box: points/box/; person: body/person.npz)")
    s.add_argument("--points", choices=("estimated", "exact"),
                   help="procedural object: points/ with an estimator's errors (scale, offset, noise, a missing part; "
                   "the exact ones go to gt/points/) (default), or exact; procedural human: body.npz likewise (scale, "
                   "offset, per-frame jitter; the exact one in gt/body.npz)")
    s.add_argument("--occluder", choices=("bars", "hand", "grip"),
                   help="with --from-video: 'bars', the articulated figure sweeping across the target (default); "
                   "'hand', a hand that grips the target, moves with it and slides slowly across it; 'grip', the "
                   "hand holding it at one place for the whole clip, so a part is never seen")
    s.add_argument("--prompt", type=_text, help="with --from-video: what the target is, for meta.json (default 'the "
                   "target'; a diffusion completer is steered by it)")
    s.add_argument("--fps", type=_fps, help="with --from-video: the footage's frame rate, for meta.json (default 30)")
    s.set_defaults(func=cmd_synth)

    e = sub.add_parser("eval", help="score an output directory against the input's ground truth")
    e.add_argument("input", help="input sequence with gt/")
    e.add_argument("output", help="output directory of `hoi run`")
    e.add_argument("--json", help="write the scores here")
    e.set_defaults(func=cmd_eval)

    b = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench", required=True)
    ba = b.add_parser("amodal", help="ablation table on the synthetic suite or given sequences")
    ba.add_argument("--data", action="append", help="sequence directory with gt/ (repeatable; default: the suite's)")
    ba.add_argument("--suite", choices=("synthetic", "real", "grip"), default="synthetic",
                    help="synthetic: procedural sequences (default); real: the DAVIS sequences of ../shared/data with "
                    "the bars and the hand occluder, no points (skipped when ../shared is not there); grip: the same "
                    "held by a hand that never moves off them")
    ba.add_argument("--row", action="append", help="run only this row (repeatable; default: every row of the suite)")
    ba.add_argument("--work", help="where the suite's sequences, and the copies some rows need (a segmenter's noisy "
                    "masks), are made and kept (default: a temporary directory)")
    ba.add_argument("--seed", type=_seed, default=0,
                    help="draw the suite's sequences from this seed: the real suite's occluder tracks, the synthetic "
                    "scenes 3K..3K+2. 0 (default) is the development suite that every constant was chosen on; "
                    "any other gives held-out sequences")
    ba.add_argument("--json", help="write the full results here")
    ba.set_defaults(func=cmd_bench_amodal)
    bs = b.add_parser("speed", help="frames/s and peak memory of the default pipeline on one core")
    bs.add_argument("--size", type=_size, default=(480, 854), help="WxH (default 854x480)")
    bs.add_argument("--frames", type=_count, default=60)
    bs.add_argument("--data", help="use this sequence instead of synthesising one")
    bs.add_argument("--no-real", action="store_true", help="skip the real 854x480 sequences of ../shared/data")
    bs.add_argument("--repeat", type=_count, default=3,
                    help="runs of each sequence, each in its own process; the median is reported (the lower "
                    "of the middle two when even) and the largest peak RSS (default 3)")
    bs.add_argument("--json", help="write the results here")
    bs.set_defaults(func=cmd_bench_speed)
    bv = b.add_parser("service", help="throughput, latency and S3 bytes through a local stack, W=1 and W=2",
                      description="Starts a local stack per worker count (workers that each consume every stage "
                      "queue, one thread each), submits J synthetic jobs over HTTP, and compares with `hoi run`. "
                      "Its stacks use database 14 of the Redis on 127.0.0.1:6379 (when one answers) and empty it "
                      "first.")
    bv.add_argument("--jobs", type=_count, default=4, help="jobs submitted at once per worker count (default 4)")
    bv.add_argument("--workers", type=_count, nargs="+", default=[1, 2], help="worker counts to compare (default 1 2)")
    bv.add_argument("--frames", type=_count, default=300, help="frames per job (default 300)")
    bv.add_argument("--size", type=_size, default=(240, 320), help="WxH (default 320x240)")
    bv.add_argument("--chunk-size", type=_count, default=32)
    bv.add_argument("--json", help="write the results here")
    bv.set_defaults(func=cmd_bench_service)

    br = b.add_parser("recon", help="3D reconstruction: no completion vs per-frame inpainting vs ours",
                      description="Trains a splat on the synthetic suite from raw frames, per-frame Telea "
                      "completions and our completions; scores held-out frames against ground truth. --target "
                      "human: the avatar of the synthetic human (body.npz), also on the ground-truth completed "
                      "frames (upper bound), scored on held-out frames and on held-out poses (the clip's last "
                      "quarter, never trained on, by re-posing the avatar).")
    br.add_argument("--target", choices=("object", "human"), default="object",
                    help="object: the rigid splat of the box (default); human: the avatar of the figure")
    br.add_argument("--frames", type=_count, help="frames of the sequence (default 90; human 64)")
    br.add_argument("--views", type=_count, help="training views per sequence (default 30; human 16)")
    br.add_argument("--iterations", type=_count, help="training iterations (default 1000; human 600)")
    br.add_argument("--crop", type=_count, default=128, help="human: side of the training crops (default 128)")
    br.add_argument("--points", choices=("estimated", "exact"), default="estimated",
                    help="human: train on a body estimator's meshes, with their errors (default), or the exact ones")
    br.add_argument("--seeds", type=_seed, nargs="+", default=[0], help="sequence seeds (human: the first)")
    br.add_argument("--json", help="write the results here")
    br.set_defaults(func=cmd_bench_recon)

    mo = sub.add_parser("models", help="model weights for the learned backends").add_subparsers(dest="models",
                                                                                                  required=True)
    mp = mo.add_parser("pull", help="download a model from its official hub (the only command that downloads)",
                       description="Known: " + "; ".join(f"{k} ({v[1]})" for k, v in MODELS.items()) + ".")
    mp.add_argument("name")
    mp.add_argument("dir", help="where the model directory goes")
    mp.set_defaults(func=cmd_models_pull)

    sg = sub.add_parser("segment", help="make masks/ of a sequence that has none, with SAM 2 from prompts on one "
                        "frame", description="Prompt SAM 2's video predictor on frame --frame with a box and/or "
                        "points for the target and for the occluder, propagate through the video, and write "
                        "INPUT/masks/target (the visible target: the occluder wins where they overlap) and "
                        "INPUT/masks/occluder. Coordinates are pixels of the frame, x then y.")
    sg.add_argument("input", help="input directory: frames/ or video.mp4, and meta.json")
    sg.add_argument("--sam2", required=True, metavar="CHECKPOINT",
                    help="SAM 2 checkpoint file, or the folder `hoi models pull sam2.1-hiera-tiny DIR` made")
    sg.add_argument("--sam2-config", help="its model config (default: from the file name)")
    sg.add_argument("--frame", type=int, default=0, help="the frame the prompts are on (default 0)")
    for role in ("target", "occluder"):
        sg.add_argument(f"--{role}-box", metavar="X0,Y0,X1,Y1", help=f"a box around the {role}")
        sg.add_argument(f"--{role}-point", action="append", default=[], metavar="X,Y",
                        help=f"a click on the {role} (repeatable)")
        sg.add_argument(f"--{role}-negative", action="append", default=[], metavar="X,Y",
                        help=f"a click that is not on the {role} (repeatable)")
    sg.add_argument("--force", action="store_true", help="replace existing masks")
    sg.add_argument("--quiet", action="store_true", help="no progress bar")
    sg.set_defaults(func=cmd_segment)

    st = sub.add_parser("stack", help="the service as local processes (Redis, S3, gateway, workers)")
    stsub = st.add_subparsers(dest="stack", required=True)
    su = stsub.add_parser("up", help="start the stack and wait until every worker consumes",
                          description="Redis (the one on 127.0.0.1:6379 when present, else redis-server), S3 "
                          "(minio when installed, else moto's server), the gateway and the workers, as processes "
                          "recorded in STATE_DIR/stack.json.")
    su.add_argument("--state-dir", default=".hoi-stack", help="where pids and logs go (default .hoi-stack)")
    su.add_argument("--workers", type=_counts, action="append", metavar="STAGE=N",
                    help="workers of one stage (repeatable; default one per stage)")
    su.add_argument("--generalists", type=int, default=0, help="also start N workers that consume every queue")
    su.add_argument("--redis-db", type=int, default=0, help="Redis database number (default 0)")
    su.set_defaults(func=cmd_stack_up)
    sd = stsub.add_parser("down", help="stop exactly what `hoi stack up` started")
    sd.add_argument("--state-dir", default=".hoi-stack")
    sd.set_defaults(func=cmd_stack_down)

    for name in SERVICE_COMMANDS:
        importlib.import_module(name).add_commands(sub, b)
    return p


def _json_out(given: str) -> None:
    if not given.strip():
        raise InputError("--json: an empty path; name the file the results go to")
    _file_out(Path(given), "--json")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if argv is None and args.command in ("run", "synth", "bench"):  # on the command line (a caller keeps its
        # signals): run and synth put a staged folder in place of OUT; the service benchmarks stop the stacks they
        # started in their `finally`
        from .contract import interrupted

        # SIGTERM unwinds like Ctrl-C, so a run removes what it had staged; and either one is remembered, so a run
        # whose interrupt a library swallowed (trimesh imports with `except BaseException`) still leaves OUT alone
        signal.signal(signal.SIGTERM, interrupted)
        signal.signal(signal.SIGINT, interrupted)
    try:
        if isinstance(getattr(args, "json", None), str):  # a file (not keys list's flag), checked before the work
            # (a scoring, a benchmark) whose results it holds
            _json_out(args.json)
        rc = args.func(args)
        sys.stdout.flush()  # a reader that went away (hoi jobs list | head) is met here, not at the exit
        return rc
    except BrokenPipeError as e:
        if not _stdout_gone():
            return _report(args, e)
        return 128 + signal.SIGPIPE  # quietly, as a Unix tool that SIGPIPE ended
    except (InputError, ValueError, OSError, RuntimeError) as e:  # OSError: a full disk, a read-only folder
        return _report(args, e)
    except KeyboardInterrupt:
        from .contract import remove_staged

        remove_staged()
        print(f"hoi {args.command}: interrupted", file=sys.stderr)
        return 130


def _report(args, e: BaseException) -> int:
    print(f"hoi {args.command}: error: {e}", file=sys.stderr)
    for note in getattr(e, "__notes__", []):
        print(f"hoi {args.command}: {note}", file=sys.stderr)
    return 2


def _stdout_gone() -> bool:
    """True when stdout's reader has closed its end (its pipe polls as an error), not some other pipe. Its writes
    fail for good then, so stdout is pointed at /dev/null: Python's flush at the exit would print the error again."""
    import select

    try:
        fd = sys.stdout.fileno()
        poll = select.poll()
        poll.register(fd, select.POLLOUT)
        if not any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poll.poll(0)):
            return False
    except (AttributeError, OSError, ValueError):  # no file behind stdout, or no poll on this system
        return False
    os.dup2(os.open(os.devnull, os.O_WRONLY), fd)
    return True


if __name__ == "__main__":
    sys.exit(main())
