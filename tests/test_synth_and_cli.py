import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import SHARED_DATA
from hoi.contract import InputError, load_sequence
from hoi.synth.from_video import synth_from_video


def test_synthetic_ground_truth_is_consistent(tiny_seq):
    seq = load_sequence(tiny_seq)
    ratios = np.array(json.loads((tiny_seq / "meta.json").read_text())["occlusion_ratio"])
    assert ((ratios >= 0.15) & (ratios <= 0.7)).mean() >= 0.6
    for t in (0, 8, 15):
        vis, occ, amodal = seq.target_mask(t), seq.occluder_mask(t), seq.gt_amodal(t)
        assert not (vis & occ).any() and not (vis & ~amodal).any()
        free = ~occ
        np.testing.assert_array_equal(seq.frame(t)[free], seq.gt_target_rgb(t)[free])


def _hoi(*args, **kw):
    return subprocess.run([sys.executable, "-m", "hoi.cli", *map(str, args)], capture_output=True, text=True, **kw)


def test_cli_help_explains_each_command():
    r = _hoi("--help")
    assert r.returncode == 0 and all(c in r.stdout for c in ("run", "synth", "eval", "bench"))
    assert "--window" in _hoi("run", "--help").stdout


def test_cli_run_and_eval(tiny_seq, tmp_path):
    r = _hoi("run", tiny_seq, "--out", tmp_path / "out", "--quiet")
    assert r.returncode == 0, r.stderr
    r = _hoi("eval", tiny_seq, tmp_path / "out", "--json", tmp_path / "scores.json")
    assert r.returncode == 0 and "IoU" in r.stdout and "note" not in r.stderr, r.stderr
    assert json.loads((tmp_path / "scores.json").read_text())["frames"] == 16
    # scored against another input (a copy, or a failed run that kept the earlier output): said, then scored
    import shutil

    shutil.copytree(tiny_seq, tmp_path / "other")
    r = _hoi("eval", tmp_path / "other", tmp_path / "out")
    assert r.returncode == 0 and f"was made from {tiny_seq}, not {tmp_path / 'other'}" in r.stderr, r.stderr
    (tmp_path / "out" / "manifest.json").unlink()  # another tool's frames in this layout: scored, with a note
    r = _hoi("eval", tiny_seq, tmp_path / "out")
    assert r.returncode == 0 and "IoU" in r.stdout and "no manifest.json of hoi run's" in r.stderr, r.stderr
    # helper-39's sweep: --json onto the input's own meta.json replaced it (exit 0); a 16-bit frame scored -42 dB
    meta = (tmp_path / "other" / "meta.json").read_bytes()
    r = _hoi("eval", tmp_path / "other", tmp_path / "out", "--json", tmp_path / "other" / "meta.json")
    assert r.returncode == 2 and "--json names a file of the input or of the output" in r.stderr, r.stderr
    assert (tmp_path / "other" / "meta.json").read_bytes() == meta
    r = _hoi("eval", tmp_path / "other", tmp_path / "out", "--json", tmp_path / "out" / "scores.json")  # a new file
    assert r.returncode == 0 and json.loads((tmp_path / "out" / "scores.json").read_text())["frames"] == 16
    # a pipe where a ground-truth image belongs hung the scoring, waiting for a writer
    gt = tmp_path / "other" / "gt" / "target_rgb" / "00003.png"
    gt.unlink()
    os.mkfifo(gt)
    r = _hoi("eval", tmp_path / "other", tmp_path / "out", timeout=60)
    assert r.returncode == 2 and "00003.png: not a regular file (a pipe or a device?)" in r.stderr, r.stderr
    import cv2

    first = tmp_path / "out" / "completed" / "00000.png"
    cv2.imwrite(str(first), cv2.imread(str(first), cv2.IMREAD_UNCHANGED).astype(np.uint16) * 257)
    r = _hoi("eval", tiny_seq, tmp_path / "out")
    assert r.returncode == 2 and "00000.png: 16-bit; expected an 8-bit RGBA image" in r.stderr, r.stderr


def test_run_shows_the_progress_of_each_stage(tiny_seq, tmp_path):
    """The flow and the memory come before the first completed frame: each has its bar, not a bar standing at 0."""
    r = _hoi("run", tiny_seq, "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    for shown in ("flow: 100%", "15/15", "memory: 100%", "32/32", "completing: 100%", "16/16"):
        assert shown in r.stderr, shown
    # stderr is no terminal here (a log): lines, not tqdm's carriage-return redraws; each bar starts and ends
    assert "\r" not in r.stderr and "\x1b[" not in r.stderr, repr(r.stderr[-300:])
    assert [line.split(":")[0] for line in r.stderr.splitlines() if "%|" in line] == \
        ["flow", "flow", "memory", "memory", "completing", "completing"], r.stderr


def test_a_bar_without_a_terminal_writes_a_line_at_most_every_log_seconds():
    import io

    from hoi import progress

    f = io.StringIO()
    b = progress.bar(total=1000, desc="upload", file=f, position=3)  # no position: its escapes move a terminal's cursor
    for _ in range(1000):
        b.update(1)
    b.close()
    lines = f.getvalue().splitlines()
    assert len(lines) == 2 and "0/1000" in lines[0] and "1000/1000" in lines[1], lines
    # several bars at once (hoi submit --wait has one a stage): tqdm stacked them by cursor escapes, which a log keeps
    f = io.StringIO()
    bars = [progress.bar(total=4, desc=name, file=f) for name in ("flow", "memory", "masking")]
    for b in bars:
        b.update(4)
    for b in bars:
        b.close()
    assert "\x1b" not in f.getvalue() and "\r" not in f.getvalue(), repr(f.getvalue())
    assert [line.split(":")[0] for line in f.getvalue().splitlines()] == ["flow", "memory", "masking"] * 2


def test_run_says_which_of_frames_and_video_it_reads_and_eval_refuses_an_output_of_more_frames(tiny_seq, tmp_path):
    import shutil

    seq, out = tmp_path / "in", tmp_path / "out"
    shutil.copytree(tiny_seq, seq)
    (seq / "video.mp4").write_bytes(b"not read")
    r = _hoi("run", seq, "--out", out, "--quiet")
    assert r.returncode == 0 and "both frames/ and video.mp4; reading frames/" in r.stderr
    shutil.copy(out / "completed" / "00000.png", out / "completed" / "00016.png")  # as another, longer input's
    r = _hoi("eval", seq, out)
    assert r.returncode == 2 and "completed: 17 frames, but the input has 16" in r.stderr


def test_cli_bad_input_is_a_clear_error(tmp_path):
    (tmp_path / "in").mkdir()
    r = _hoi("run", tmp_path / "in", "--out", tmp_path / "out")
    assert r.returncode == 2 and "meta.json: missing" in r.stderr and "Traceback" not in r.stderr
    # a file where a folder goes, or a folder where a file goes, is named as such (it read 'in/meta.json/meta.json:
    # missing', 'FILE/manifest.json: not found', 'DIR: no such splat file')
    (tmp_path / "in" / "meta.json").write_text("{}")
    for args, said in ((("eval", tmp_path / "in" / "meta.json", tmp_path), "meta.json: a file, not an input directory"),
                       (("eval", tmp_path / "in", tmp_path / "in" / "meta.json"), "a file, not an output directory"),
                       (("view", tmp_path / "in" / "meta.json"), "meta.json: a file; `hoi view` takes the output"),
                       (("render", tmp_path, "--poses", tmp_path / "c.json", "--out", tmp_path / "x.mp4"),
                        "a directory, not a splat file")):
        (tmp_path / "c.json").write_text('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "poses": [%s]}'
                                         % str(np.eye(4).tolist()))
        r = _hoi(*args)
        assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_eval_of_one_frame_says_what_is_undefined_and_writes_valid_json(tmp_path):
    seq, out = tmp_path / "one", tmp_path / "out"
    assert _hoi("synth", seq, "--frames", "1", "--size", "160x120").returncode == 0
    assert _hoi("run", seq, "--out", out, "--quiet").returncode == 0
    r = _hoi("eval", seq, out, "--json", tmp_path / "s.json")
    assert r.returncode == 0 and "warp error n/a  TC-NCC n/a  over 1 frames" in r.stdout
    scores = json.loads((tmp_path / "s.json").read_text(), parse_constant=lambda c: pytest.fail(f"bare {c}"))
    assert scores["warp_err"] is None and scores["tc_ncc"] is None and scores["iou"] > 50


def test_synth_refuses_sizes_and_counts_it_cannot_make(tmp_path):
    for args, said in ((["--frames", "0"], "--frames: a count is a whole number >= 1"),
                       (["--size", "0x0"], "--size: size must be at least 1x1"),
                       (["--seed", "-2"], "--seed: a seed is a whole number >= 0"),
                       (["--size", "10x10"], "hoi run needs at least 12 pixels")):
        r = _hoi("synth", tmp_path / "s", *args)
        assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "s").exists()


def test_synth_writes_only_into_a_new_empty_or_earlier_synthetic_folder(tmp_path):
    """hoi synth replaced whatever OUT held: a project's folder, or the footage --from-video was to read."""
    from hoi.synth.from_video import synth_from_video
    from hoi.synth.scene import synth_sequence

    project = tmp_path / "project"
    project.mkdir()
    (project / "thesis.txt").write_text("precious")
    with pytest.raises(InputError, match="not empty and not an earlier sequence"):
        synth_sequence(project, frames=2, size=(32, 32))
    assert (project / "thesis.txt").read_text() == "precious"
    earlier = synth_sequence(tmp_path / "s", frames=2, size=(32, 32))
    assert len(list((synth_sequence(earlier, frames=3, size=(32, 32)) / "frames").iterdir())) == 3  # replaced
    footage = tmp_path / "footage"
    shutil.copytree(earlier / "frames", footage / "frames")
    shutil.copytree(earlier / "masks" / "target", footage / "masks")
    for out in (footage, footage / "frames"):
        with pytest.raises(InputError, match="holds the footage|not empty"):
            synth_from_video(footage / "frames", footage / "masks", out)
    assert len(list((footage / "frames").iterdir())) == 3


def test_synth_keeps_what_it_did_not_write_and_a_failed_synth_leaves_out_as_it_was(tmp_path):
    """An earlier sequence was deleted whole, a user's notes and a .git with it; and a synth that failed part way
    (a frame that does not decode) had already deleted it, leaving a half-written folder it then refused."""
    from hoi.synth.from_video import synth_from_video
    from hoi.synth.scene import synth_sequence

    def files(d):
        return {p.relative_to(d): p.read_bytes() for p in d.rglob("*") if p.is_file()}

    earlier = synth_sequence(tmp_path / "s", frames=3, size=(32, 32))
    (earlier / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match=r"also holds notes\.txt, which hoi synth does not write"):
        synth_sequence(earlier, frames=2, size=(32, 32))
    (earlier / "notes.txt").unlink()
    (tmp_path / "repo" / ".git").mkdir(parents=True)
    with pytest.raises(InputError, match="not empty and not an earlier sequence"):
        synth_sequence(tmp_path / "repo", frames=2, size=(32, 32))
    assert (tmp_path / "repo" / ".git").is_dir()
    footage = tmp_path / "footage"
    shutil.copytree(earlier / "frames", footage / "frames")
    shutil.copytree(earlier / "masks" / "target", footage / "masks")
    (footage / "frames" / "00001.png").write_bytes(b"\x89PNG broken")
    before = files(earlier)
    with pytest.raises(InputError, match="frames/00001.png: cannot decode image"):
        synth_from_video(footage / "frames", footage / "masks", earlier)
    assert files(earlier) == before and sorted(p.name for p in tmp_path.iterdir()) == ["footage", "repo", "s"]


def test_an_interrupt_during_the_reconstruction_leaves_the_earlier_output(tiny_seq, tmp_path, monkeypatch, capsys):
    """Ctrl-C while the splat trains: OUT is as it was (the completion had already replaced it, its manifest saying
    succeeded, before the reconstruction was staged with it)."""
    from hoi import cli

    out = tmp_path / "out"
    assert cli.main(["run", str(tiny_seq), "--out", str(out), "--quiet"]) == 0
    (out / "completed" / "00099.png").write_bytes(b"an earlier output's file")  # (replaced whole)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_reconstruct_one", interrupted)
    assert cli.main(["run", str(tiny_seq), "--out", str(out), "--reconstruct", "--quiet"]) == 130
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging directory left
    assert "interrupted" in capsys.readouterr().err


def test_a_reconstruction_that_fails_is_in_the_manifest(tmp_path):
    """Three frames give one training view: the completion succeeded, the splat did not, and the manifest says both."""
    seq, out = tmp_path / "three", tmp_path / "out"
    assert _hoi("synth", seq, "--frames", "3", "--size", "160x120").returncode == 0
    r = _hoi("run", seq, "--out", out, "--reconstruct", "--quiet")
    assert r.returncode == 2 and "1 training view(s)" in r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "succeeded" and m["reconstruction"]["status"] == "failed"
    assert "1 training view(s)" in m["reconstruction"]["error"]
    # onto an earlier output that succeeded (its splat, say), a reconstruction that fails leaves that one as it was
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    r = _hoi("run", seq, "--out", out, "--reconstruct", "--quiet")
    assert r.returncode == 2 and f"{out}: the earlier output there is kept as it was" in r.stderr, r.stderr
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert "frames ->" not in r.stdout


def test_reconstruct_without_a_camera_is_refused_before_the_run(tiny_seq, tmp_path):
    import shutil

    seq = tmp_path / "nocam"
    shutil.copytree(tiny_seq, seq)
    (seq / "camera.json").unlink()
    shutil.rmtree(seq / "points")  # points/ need the camera too: the run itself could not start
    r = _hoi("run", seq, "--out", tmp_path / "out", "--reconstruct", "--quiet")
    assert r.returncode == 2 and "--reconstruct needs camera.json" in r.stderr and "Traceback" not in r.stderr
    assert "frames ->" not in r.stdout and not (tmp_path / "out").exists()  # nothing was completed, nothing written
    (seq / "masks" / "target" / "00003.png").unlink()  # bad input: the run says so, in OUT/manifest.json as ever
    r = _hoi("run", seq, "--out", tmp_path / "out", "--reconstruct", "--quiet")
    assert r.returncode == 2 and "15 masks for 16 frames" in r.stderr
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["status"] == "failed"


@pytest.mark.skipif(not (SHARED_DATA / "davis-bmx-trees").is_dir(), reason="../shared/data/davis-bmx-trees is not here")
def test_from_video_keeps_the_hidden_pixels(tmp_path):
    src = SHARED_DATA / "davis-bmx-trees"
    out = synth_from_video(src / "frames", src / "masks", tmp_path / "real", max_frames=6)
    seq = load_sequence(out)
    assert seq.n_frames == 6 and seq.has_ground_truth()
    t = 3
    hidden = seq.gt_amodal(t) & seq.occluder_mask(t)
    assert hidden.any() and not (seq.target_mask(t) & seq.occluder_mask(t)).any()


def test_from_video_says_which_of_its_folders_is_wrong(tmp_path, capsys):
    """It said "[Errno 2] No such file or directory: 'nope'", not which argument that was."""
    from hoi.cli import main

    (tmp_path / "frames").mkdir()
    (tmp_path / "a.txt").write_text("")
    cases = [(tmp_path / "nope", tmp_path / "frames", "nope: does not exist (the frames folder"),
             (tmp_path / "frames", tmp_path / "a.txt", "a.txt: not a folder (the masks folder")]
    for frames, masks, message in cases:
        assert main(["synth", "--from-video", str(frames), str(masks), str(tmp_path / "out")]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_bad_splat_body_and_config_files_are_errors_that_name_the_file(tiny_seq, tmp_path, capsys):
    """Each of these printed a traceback (StopIteration, a numpy buffer error, TypeError, IndexError) before."""
    from hoi.cli import main

    no_count = tmp_path / "no_count.ply"
    no_count.write_bytes(b"ply\nformat binary_little_endian 1.0\nproperty float x\nend_header\n")
    cut = tmp_path / "cut.ply"
    cut.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nend_header\n1234")
    scalar = tmp_path / "body.npz"
    np.savez(scalar, vertices=np.float32(1), faces=np.zeros((1, 3), np.int64))
    bad_config = tmp_path / "config.json"
    bad_config.write_text('{"occluder_dilation": "3"}')
    bad_recon = tmp_path / "recon.json"
    bad_recon.write_text('{"iterations": 0}')
    cam = tiny_seq / "camera.json"
    # helper-39's sweep: a NaN pose (TypeError), NaN or non-float splats and a camera whose principal point makes a
    # frame of 2,000,000² pixels (numpy's allocation error) rendered nothing, blank videos or library messages
    from hoi.splat.files import write_ply
    from hoi.splat.gaussians import Gaussians

    c = json.loads(cam.read_text())
    c["poses"][3][0][0] = float("nan")
    (tmp_path / "nan_pose.json").write_text(json.dumps(c))
    c = json.loads(cam.read_text())
    c["K"][0][2] = c["K"][1][2] = 1e6
    (tmp_path / "far.json").write_text(json.dumps(c))
    c["K"][0][2], c["K"][1][2], c["K"][2] = 64, 48, [0, 0, 2]
    (tmp_path / "k_row.json").write_text(json.dumps(c))
    g = Gaussians.from_points(np.random.default_rng(0).normal(size=(20, 3)), None, 0)
    write_ply(g, tmp_path / "good.ply")
    raw = (tmp_path / "good.ply").read_bytes()
    end = raw.find(b"end_header\n") + len(b"end_header\n")
    data = np.frombuffer(raw[end:], "<f4").reshape(20, -1).copy()
    data[4, 0] = np.nan
    (tmp_path / "nan.ply").write_bytes(raw[:end] + data.tobytes())
    (tmp_path / "uchar.ply").write_bytes(raw[:end].replace(b"property float nx", b"property uchar nx") + raw[end:])
    (tmp_path / "empty.ply").write_bytes(raw[:end].replace(b"element vertex 20", b"element vertex 0"))
    cases = [
        (["render", tmp_path / "good.ply", "--poses", tmp_path / "nan_pose.json", "--out", tmp_path / "a.mp4"],
         "nan_pose.json: field 'poses' holds NaN or infinity (pose 3)"),
        (["render", tmp_path / "nan.ply", "--poses", cam, "--out", tmp_path / "a.mp4"],
         "nan.ply: splat 4's position is not finite"),
        (["render", tmp_path / "uchar.ply", "--poses", cam, "--out", tmp_path / "a.mp4"],
         "uchar.ply: property 'uchar nx'; a splat PLY's properties are all float"),
        (["render", tmp_path / "empty.ply", "--poses", cam, "--out", tmp_path / "a.mp4"], "empty.ply: no splats"),
        (["render", tmp_path / "good.ply", "--poses", tmp_path / "far.json", "--out", tmp_path / "a.mp4"],
         "far.json: K's principal point (1e+06, 1e+06) makes a 2000000x2000000 frame"),
        (["render", tmp_path / "good.ply", "--poses", tmp_path / "k_row.json", "--out", tmp_path / "a.mp4"],
         "k_row.json: field 'K' has the last row [0.0, 0.0, 2.0]"),
        (["render", tmp_path / "good.ply", "--poses", cam, "--out", tmp_path / "a.mp4", "--frame", 3],
         "--frame go with an avatar"),
        (["synth", tmp_path / "out", "--targets", ""], "--targets: an empty list"),
        (["render", no_count, "--poses", cam, "--out", tmp_path / "a.mp4"], "no_count.ply: no 'element vertex'"),
        (["render", cut, "--poses", cam, "--out", tmp_path / "a.mp4"], "cut.ply: 4 bytes of data for 10 splats"),
        (["render", scalar, "--object", cut, "--out", tmp_path / "a.mp4"], "--object needs --poses"),
        (["run", tiny_seq, "--out", tmp_path / "out", "--config", bad_config],
         "config.json: config field 'occluder_dilation' = '3'"),
        (["run", tiny_seq, "--out", tmp_path / "out", "--reconstruct", "--recon-config", bad_recon],
         "recon.json: reconstruction field 'iterations' = 0"),
        (["run", tiny_seq, "--out", tmp_path / "out", "--config", tmp_path], "not a readable JSON file"),
    ]
    for argv, message in cases:
        assert main([str(a) for a in argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / "out").exists() and not (tmp_path / "a.mp4").exists()
    import torch
    from hoi.splat.files import read_ply  # PLY's other name of the type, float32, is the same float

    (tmp_path / "f32.ply").write_bytes(raw[:end].replace(b"property float ", b"property float32 ") + raw[end:])
    assert torch.equal(read_ply(tmp_path / "f32.ply").means, read_ply(tmp_path / "good.ply").means)
    from hoi.body import load_body
    from hoi.contract import InputError

    with pytest.raises(InputError, match=r"body.npz: 'vertices' has shape \(\); expected \[T, V, 3\]"):
        load_body(scalar, 16)


def test_the_usual_slips_get_a_pointer(tiny_seq, tmp_path, capsys):
    """An input's frames/ given for the input, an input without masks, hoi eval of a failed run or of nothing."""
    from hoi.cli import main

    seq = tmp_path / "seq"
    shutil.copytree(tiny_seq, seq)
    cases = [(["run", seq / "frames", "--out", tmp_path / "a"], f"is a folder of the input {seq}: give that")]
    shutil.rmtree(seq / "masks")
    cases += [(["run", seq, "--out", tmp_path / "b"], "`hoi segment` makes them"),
              (["eval", tiny_seq, tmp_path / "b"], "that run failed, so there is nothing to score"),
              (["eval", tiny_seq, tmp_path / "none"], "none: no such output directory")]
    for argv, message in cases:
        assert main([str(a) for a in argv]) == 2, argv
        assert message in capsys.readouterr().err, argv


def test_outputs_and_sizes_that_cannot_be_written_are_refused_up_front(tiny_seq, tmp_path):
    """helper-26's sweep: hoi render printed "4 frames of object.splat -> OUT" and wrote nothing for a folder, another
    extension, a missing parent or --fps 0; a name that is not UTF-8 crashed OpenCV (rc 139); --size 20000x20000
    grew to 24 GB before the OOM killer; --port 99999 was a traceback."""
    (tmp_path / "folder").mkdir()
    render = ("render", tmp_path / "object.splat", "--poses", tiny_seq / "camera.json", "--quiet", "--out")
    for out, said in ((tmp_path / "folder", "--out is a .mp4 file"), (tmp_path / "x.txt", "--out is a .mp4 file"),
                      (tmp_path / "absent" / "x.mp4", "no such folder to hold --out")):
        r = _hoi(*render, out)
        assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, r.stderr
    for args, said in ((("--fps", "0"), "a frame rate is a number > 0"), (("--size", "20000x20000"), "over the limit")):
        r = _hoi(*render, tmp_path / "x.mp4", *args)
        assert r.returncode == 2 and said in r.stderr, r.stderr
    assert not list(tmp_path.glob("x*"))
    r = _hoi("synth", tmp_path / "s", "--size", "100000x100000")
    assert r.returncode == 2 and "over the limit of 16777216 (4096x4096)" in r.stderr and not (tmp_path / "s").exists()
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "run", str(tiny_seq), "--out", os.fsencode(tmp_path) + b"/o\xff",
                        "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and "the name is not valid UTF-8" in r.stderr, r.stderr
    r = _hoi("view", tmp_path, "--port", "99999")
    assert r.returncode == 2 and "a port is a whole number from 0 to 65535" in r.stderr and "Traceback" not in r.stderr


def test_models_pull_offline_into_a_folder_with_files_is_an_error(tmp_path):
    """Offline, huggingface_hub's snapshot_download returns a non-empty local_dir as if fetched: pull printed
    "sd-inpainting -> DIR" and exited 0 with nothing downloaded. HF_HUB_OFFLINE: the test never downloads."""
    pytest.importorskip("huggingface_hub")
    (tmp_path / "notes.txt").write_text("mine")
    r = _hoi("models", "pull", "sd-inpainting", tmp_path, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert r.returncode == 2 and "cannot fetch sd-inpainting" in r.stderr and "Offline?" in r.stderr, r.stdout + r.stderr


def test_an_empty_splat_a_json_path_that_cannot_be_written_and_a_limit_under_one_are_refused(tiny_seq, tmp_path):
    (tmp_path / "zero.splat").write_bytes(b"")
    r = _hoi("render", tmp_path / "zero.splat", "--poses", tiny_seq / "camera.json", "--out", tmp_path / "z.mp4")
    assert r.returncode == 2 and "zero.splat: an empty file, no splats" in r.stderr and not (tmp_path / "z.mp4").exists()
    # checked before the scoring, not after it
    for given, said in (("", "--json: an empty path"), (str(tmp_path), "a directory; --json names the file"),
                        (str(tmp_path / "absent" / "s.json"), "no such folder to hold --json's file")):
        r = _hoi("eval", tiny_seq, tmp_path / "no-output", "--json", given)
        assert r.returncode == 2 and said in r.stderr and "no such output directory" not in r.stderr, r.stderr
    # a camera file's problem in words, not as a KeyError's or TypeError's repr
    for name, text, said in (("nop", '{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}', "no field 'poses'"),
                             ("list", "[1, 2]", "a JSON list, expected an object"),
                             ("none", '{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "poses": []}', "'poses' is empty")):
        (tmp_path / f"{name}.json").write_text(text)
        r = _hoi("render", tmp_path / "zero.splat", "--poses", tmp_path / f"{name}.json", "--out", tmp_path / "z.mp4")
        assert r.returncode == 2 and said in r.stderr and "Error(" not in r.stderr, r.stderr
    for limit in ("0", "-1"):  # a tenant that could submit nothing; 0 was listed as the default
        r = _hoi("keys", "create", "t", "--jobs-in-flight", limit)
        assert r.returncode == 2 and "a limit is a whole number >= 1" in r.stderr, r.stderr
