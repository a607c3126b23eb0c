import json
import os
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from hoi.amodal.pipeline import run_sequence
from hoi.contract import InputError, load_sequence


@pytest.fixture
def seq_copy(tiny_seq, tmp_path):
    d = tmp_path / "in"
    shutil.copytree(tiny_seq, d)
    return d


def test_valid_sequence_loads(tiny_seq):
    seq = load_sequence(tiny_seq)
    assert (seq.n_frames, seq.height, seq.width) == (16, 96, 128)
    assert seq.prompt == "a box" and seq.camera is not None and seq.points(0).shape[1] == 3
    assert seq.frame(0).dtype == np.uint8 and seq.target_mask(0).dtype == bool


@pytest.mark.parametrize("breakage, expected", [
    (lambda d: (d / "masks/target/00003.png").unlink(), "masks/target: 15 masks for 16 frames"),
    (lambda d: cv2.imwrite(str(d / "masks/occluder/00002.png"), np.zeros((10, 10), np.uint8)), "00002.png: mask is 10x10"),
    (lambda d: cv2.imwrite(str(d / "masks/target/00001.png"), np.full((96, 128), 128, np.uint8)), "00001.png: mask is not binary"),
    (lambda d: (d / "meta.json").write_text(json.dumps({"fps": 3})), "meta.json: field 'prompt' is missing"),
    (lambda d: (d / "meta.json").write_text("{nope"), "meta.json: not valid JSON"),
    (lambda d: [p.unlink() for p in (d / "frames").iterdir()], "frames: no frames"),
    (lambda d: (d / "masks/target/00004.png").rename(d / "masks/target/00099.png"), "00005.png: does not pair with frame 00004.png"),
    (lambda d: (d / "camera.json").write_text(json.dumps({"K": [[1, 0], [0, 1]], "poses": []})), "field 'K' has shape"),
    (lambda d: (d / "meta.json").write_text('["a box"]'), "meta.json: expected a JSON object"),
    (lambda d: (d / "meta.json").write_text('{"prompt": 5}'), "meta.json: field 'prompt' must be text, not 5"),
    (lambda d: [p.unlink() for p in (d / "frames").iterdir()] and (d / "video.mp4").write_bytes(b"x"),
     "frames: no frames (expected 00000.png ..., PNG or JPEG); video.mp4 is not read while frames/ is there"),
])
def test_bad_input_is_named(seq_copy, breakage, expected):
    breakage(seq_copy)
    with pytest.raises(InputError, match=re.escape(expected)):
        load_sequence(seq_copy)


def test_undecodable_video(seq_copy):
    shutil.rmtree(seq_copy / "frames")
    (seq_copy / "video.mp4").write_bytes(b"\x00not a video" * 100)
    with pytest.raises(InputError, match="video.mp4"):
        load_sequence(seq_copy)


def test_video_input_matches_frames(seq_copy, tmp_path):
    """frames/ and video.mp4 are both inputs; a lossless-enough check: the video decodes to the right count and size."""
    frames = sorted((seq_copy / "frames").glob("*.png"))
    h, w = cv2.imread(str(frames[0])).shape[:2]
    vw = cv2.VideoWriter(str(seq_copy / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for f in frames:
        vw.write(cv2.imread(str(f)))
    vw.release()
    shutil.rmtree(seq_copy / "frames")
    seq = load_sequence(seq_copy)
    assert (seq.n_frames, seq.height, seq.width) == (16, h, w)
    assert seq.frame(5).shape == (h, w, 3) and seq.frame(2).shape == (h, w, 3)


def test_a_video_read_backwards_is_decoded_twice_not_once_per_step(seq_copy, monkeypatch):
    """The shape memory's backward pass reads the clip last to first: past the reader's cache the video is decoded
    once more into a raw copy, not from the start again for every step back (quadratic in the clip's length)."""
    from hoi import contract
    from conftest import video_clip

    clip = video_clip(seq_copy, seq_copy.parent / "clip", 16)
    decodes, VideoCapture = [], cv2.VideoCapture

    class Counted:  # not a subclass: a Python subclass of cv2.VideoCapture crashed a later test when collected
        def __init__(self, path):
            self.cap = VideoCapture(path)

        def read(self):
            decodes.append(1)
            return self.cap.read()

        def release(self):
            self.cap.release()

    monkeypatch.setattr(contract.cv2, "VideoCapture", Counted)
    reader = contract._VideoReader(clip / "video.mp4", keep=2)
    forward = [reader.read(t) for t in range(16)]
    backward = [reader.read(t) for t in range(15, -1, -1)][::-1]
    assert all(np.array_equal(a, b) for a, b in zip(forward, backward))
    assert len(decodes) <= 2 * 16 + 1  # one failed read ends the copy
    with pytest.raises(InputError, match="cannot decode frame 16"):
        reader.read(16)

    # a disk that fills up while the copy is made: an error that says where, and a reader that still reads right
    TemporaryFile = contract.tempfile.TemporaryFile

    class Full:
        def __init__(self, *a, **kw):
            self.file, self.writes = TemporaryFile(*a, **kw), 0

        def write(self, data):
            self.writes += 1
            if self.writes > 3:
                raise OSError(28, "No space left on device")
            return self.file.write(data)

        def close(self):
            self.file.close()

    monkeypatch.setattr(contract.tempfile, "TemporaryFile", Full)
    reader = contract._VideoReader(clip / "video.mp4", keep=2)
    assert all(np.array_equal(reader.read(t), forward[t]) for t in range(10))
    with pytest.raises(RuntimeError, match="video.mp4: cannot keep a raw copy .* set TMPDIR"):
        reader.read(1)
    monkeypatch.setattr(contract.tempfile, "TemporaryFile", TemporaryFile)
    assert all(np.array_equal(reader.read(t), forward[t]) for t in [10, 11, 15, 3, 0])


def test_a_video_opened_again_is_not_decoded_again_until_it_changes(seq_copy, monkeypatch):
    """A run opens its input once per target, and again to reconstruct; counting a video's frames decodes all of
    them, so that is done once while the file stays as it was."""
    from hoi import contract
    from conftest import video_clip

    clip = video_clip(seq_copy, seq_copy.parent / "clip", 12)
    decodes, VideoCapture = [], cv2.VideoCapture

    class Counted:
        def __init__(self, path):
            self.cap = VideoCapture(path)

        def read(self):
            decodes.append(1)
            return self.cap.read()

        def __getattr__(self, name):
            return getattr(self.cap, name)

    monkeypatch.setattr(contract.cv2, "VideoCapture", Counted)
    assert [load_sequence(clip).n_frames for _ in range(3)] == [12, 12, 12]
    assert len(decodes) == 13  # 12 frames and the read that finds the end
    other = video_clip(seq_copy, seq_copy.parent / "other", 10)  # another video, written over the first
    for kind in ("target", "occluder"):
        for t in (10, 11):
            (clip / "masks" / kind / contract.frame_name(t)).unlink()
    (other / "video.mp4").replace(clip / "video.mp4")
    assert load_sequence(clip).n_frames == 10


def test_failed_run_leaves_only_a_manifest_and_an_earlier_good_output_as_it_was(seq_copy, tmp_path, capsys):
    from hoi import cli

    cv2.imwrite(str(seq_copy / "masks/target/00007.png"), np.full((96, 128), 7, np.uint8))  # found mid-run
    for earlier in (None, '{"status": "failed", "error": "an earlier failure"}'):
        out = tmp_path / "out"
        if earlier:
            (out / "completed").mkdir(parents=True)
            (out / "manifest.json").write_text(earlier)
            (out / "completed" / "00099.png").write_bytes(b"from an earlier, longer run")
        with pytest.raises(InputError):
            run_sequence(seq_copy, out)
        assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]
        m = json.loads((out / "manifest.json").read_text())
        assert m["status"] == "failed" and "00007.png" in m["error"]
        assert not list(tmp_path.glob(".out.partial-*"))

    # an earlier output that succeeded is a user's last good result: a later run that fails does not cost it
    good = tmp_path / "good"
    (good / "completed").mkdir(parents=True)
    (good / "manifest.json").write_text('{"status": "succeeded"}')
    (good / "completed" / "00000.png").write_bytes(b"a good frame")
    before = {p.relative_to(good): p.read_bytes() for p in good.rglob("*") if p.is_file()}
    with pytest.raises(InputError) as e:
        run_sequence(seq_copy, good)
    assert {p.relative_to(good): p.read_bytes() for p in good.rglob("*") if p.is_file()} == before
    assert e.value.__notes__ == [f"{good}: the earlier output there is kept as it was"]
    assert not list(tmp_path.glob(".good.partial-*"))
    assert cli.main(["run", str(seq_copy), "--out", str(good), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "00007.png" in err and f"hoi run: {good}: the earlier output there is kept as it was" in err, err


def _meta(d, text):
    (d / "meta.json").write_text(text)


def _camera(d, change):
    cam = json.loads((d / "camera.json").read_text())
    change(cam)
    (d / "camera.json").write_text(json.dumps(cam))


def _shrink(d, side):
    for sub in ("frames", "masks/target", "masks/occluder"):
        for p in sorted((d / sub).iterdir()):
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(p), cv2.resize(img, (side, side), interpolation=cv2.INTER_NEAREST))


def _alpha_mask(path):
    mask = cv2.imread(str(path), 0)
    cv2.imwrite(str(path), np.dstack([np.full_like(mask, 255)] * 3 + [mask]))


def _patch_ihdr(path, width, height):
    """The PNG's header says width x height (the pixel data stays small: only the header may be read)."""
    import struct

    data = bytearray(path.read_bytes())
    data[16:24] = struct.pack(">II", width, height)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("breakage, expected", [
    (lambda d: _meta(d, '{"prompt": "a box", "fps": 0}'), "meta.json: field 'fps' = 0; expected a number > 0 and at most 1000"),
    # OpenCV's mp4 writer does not open past 65535 frames/s: the run "succeeded" without its preview
    (lambda d: _meta(d, '{"prompt": "a box", "fps": 100000}'), "field 'fps' = 100000"),
    (lambda d: (d / "frames/00016.png").mkdir(), "frames/00016.png: a folder, not an image"),
    # an image editor's export: white pixels, the mask in the alpha channel, read as all target before
    (lambda d: _alpha_mask(d / "masks/target/00002.png"), "00002.png: mask's alpha channel says otherwise than its grey"),
    (lambda d: _meta(d, '{"prompt": "a box", "fps": NaN}'), "field 'fps' = nan"),
    (lambda d: _meta(d, '{"prompt": "a box", "fps": -Infinity}'), "field 'fps' = -inf"),
    (lambda d: _meta(d, '{"prompt": "a box", "fps": "abc"}'), "field 'fps' = 'abc'"),
    (lambda d: _meta(d, '{"prompt": "a box", "fps": true}'), "field 'fps' = True"),
    (lambda d: _meta(d, "[" * 100_000 + "]" * 100_000), "meta.json: JSON nested 100000 deep is over the limit of 64"),
    (lambda d: _camera(d, lambda c: c["K"][1].__setitem__(1, float("nan"))), "camera.json: field 'K' holds NaN"),
    (lambda d: _camera(d, lambda c: c["poses"][5][2].__setitem__(3, float("inf"))), "'poses' holds NaN or infinity (pose 5)"),
    (lambda d: _camera(d, lambda c: c.__setitem__("K", [[1, 2, 3], [2, 4, 6], [0, 0, 1]])), "field 'K' is not invertible"),
    (lambda d: _camera(d, lambda c: c["poses"].__setitem__(4, [[0] * 4] * 4)),
     "field 'poses': pose 4 is not a camera-from-object transform (its last row is not 0 0 0 1)"),
    (lambda d: _camera(d, lambda c: c["poses"].__setitem__(2, [[0, 0, 0, 1]] * 3 + [[0, 0, 0, 1]])),
     "pose 2 is not a camera-from-object transform (its 3x3 part is not invertible)"),
    (lambda d: _shrink(d, 11), "frames are 11x11; the pipeline needs at least 12 pixels on each side"),
    (lambda d: (d / "points/00004.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\ngarbage"),
     "points/00004.ply: cannot read point cloud"),
    (lambda d: (d / "points/00002.ply").write_bytes(os.urandom(2000)), "points/00002.ply: cannot read point cloud"),
    (lambda d: _patch_ihdr(d / "frames/00006.png", 20000, 20000), "00006.png: frame is 20000x20000"),
    (lambda d: cv2.imwrite(str(d / "frames/00003.png"), np.zeros((50, 60, 3), np.uint8)),
     "00003.png: frame is 60x50, expected 128x96 like the first frame"),
    (lambda d: (d / "frames/00000.png").write_bytes(cv2.imencode(".bmp", np.zeros((96, 128, 3), np.uint8))[1].tobytes()),
     "00000.png: not a PNG or JPEG image"),
    (lambda d: _meta(d, json.dumps({"prompt": "a box", "name": ["x"]})), "field 'name'"),
])
def test_input_the_pipeline_would_fail_on_late_is_named(seq_copy, breakage, expected):
    breakage(seq_copy)
    with pytest.raises(InputError, match=re.escape(expected)):
        load_sequence(seq_copy)


def test_limits_name_the_setting_and_are_checked_from_headers(seq_copy):
    from hoi.contract import Limits

    limits = Limits(max_frames=10, max_frame_pixels=100 * 100, max_prompt_chars=3, setting_prefix="HOI_")
    with pytest.raises(InputError, match=r"16 frames is over the limit of 10 frames \(HOI_MAX_FRAMES = 10\)"):
        load_sequence(seq_copy, limits=Limits(max_frames=10, setting_prefix="HOI_"))
    with pytest.raises(InputError, match=r"field 'prompt' of 5 characters is over the limit of 3 characters"):
        load_sequence(seq_copy, limits=limits)
    # the header alone decides: a frame whose header says 20000 x 20000 is refused without decoding it
    _patch_ihdr(seq_copy / "masks/target/00009.png", 20000, 20000)
    with pytest.raises(InputError, match=r"00009.png: mask is 20000x20000 = 400000000 pixels, over the limit of "
                                         r"16777216 per frame \(max_frame_pixels = 16777216\)"):
        load_sequence(seq_copy, limits=Limits(max_frame_pixels=4096 * 4096))


def test_image_size_from_headers(tmp_path):
    from hoi.contract import image_size, json_depth

    img = np.zeros((37, 51, 3), np.uint8)
    for ext in (".png", ".jpg"):
        p = tmp_path / f"a{ext}"
        cv2.imwrite(str(p), img)
        assert image_size(p) == (51, 37)
    (tmp_path / "cut.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    assert image_size(tmp_path / "cut.png") is None  # left to the decoder, which names it
    assert json_depth('{"a": [1, {"b": "[[[["}]}') == 3 and json_depth("1") == 0


def test_twelve_pixel_frames_run(seq_copy, tmp_path):
    """The smallest size the contract takes is one the pipeline runs on."""
    _shrink(seq_copy, 12)
    shutil.rmtree(seq_copy / "points")
    (seq_copy / "camera.json").unlink()
    run_sequence(seq_copy, tmp_path / "out")
    assert len(list((tmp_path / "out" / "completed").iterdir())) == 16


def test_frames_named_by_ffmpegs_percent_d_come_in_number_order(seq_copy):
    """0.png ... 15.png (ffmpeg's %d.png): text order would take 10 before 2. A macOS ._ file is not a frame."""
    expected = [load_sequence(seq_copy).frame(t) for t in range(16)]
    for d in ("frames", "masks/target", "masks/occluder"):
        for t in range(16):
            os.rename(seq_copy / d / f"{t:05d}.png", seq_copy / d / f"{t}.png")
    (seq_copy / "masks" / "target" / "._0.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    seq = load_sequence(seq_copy)
    assert [p.name for p in seq.frame_files][:4] == ["0.png", "1.png", "2.png", "3.png"]
    for t in range(16):
        np.testing.assert_array_equal(seq.frame(t), expected[t])


def test_out_is_never_a_file_a_folder_of_other_things_or_the_input(seq_copy, tmp_path):
    """The output replaces its directory whole: --out may be new, empty or an earlier output, nothing else."""
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    theirs = tmp_path / "thesis"
    theirs.mkdir()
    (theirs / "chapter1.tex").write_text("mine too")
    web_app = tmp_path / "app"  # a manifest.json that is not a run's
    web_app.mkdir()
    (web_app / "manifest.json").write_text('{"name": "my app", "start_url": "/"}')
    for out, said in ((a_file, "is a file"), (a_file / "out", "notes.txt is a file, not a folder"), (theirs, "not empty and not an earlier output"),
                      (web_app, "not an earlier output"),
                      (seq_copy, "holds the input"), (seq_copy.parent, "holds the input")):
        with pytest.raises(InputError, match=said):
            run_sequence(seq_copy, out)
    assert a_file.read_text() == "mine" and (theirs / "chapter1.tex").read_text() == "mine too"
    assert json.loads((web_app / "manifest.json").read_text())["name"] == "my app"
    from hoi.contract import check_output_dir

    fetched = tmp_path / "fetched"  # what the service client fetched of a job that had not ended
    fetched.mkdir()
    (fetched / "manifest.json").write_text('{"status": "queued", "id": "abc"}')
    (fetched / "completed.tar").write_bytes(b"")
    check_output_dir(fetched)  # an earlier output: replaced by the next
    (fetched / ".DS_Store").write_bytes(b"a file browser's")  # hidden: no one's work
    (fetched / "completed").mkdir()
    (fetched / "completed" / "00000.png").write_bytes(b"")
    (fetched / "splat" / "box").mkdir(parents=True)
    (fetched / "splat" / "box" / "object.splat").write_bytes(b"")
    check_output_dir(fetched)
    # but not once someone put their own files there, at the top or beside a target's splat
    for mine in ("turn.mp4", "splat/box/turn.mp4", "completed/notes.txt"):
        (fetched / mine).write_bytes(b"a render of its splat")
        with pytest.raises(InputError, match=f"also holds {mine}, which no run writes"):
            run_sequence(seq_copy, fetched)
        assert (fetched / mine).read_bytes() == b"a render of its splat"
        (fetched / mine).unlink()
    assert load_sequence(seq_copy).n_frames == 16 and not list(tmp_path.glob(".*.partial-*"))
    link = tmp_path / "link"
    link.symlink_to(theirs)
    with pytest.raises(InputError, match="a symbolic link"):
        run_sequence(seq_copy, link)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / ".DS_Store").write_bytes(b"finder")  # a file browser's litter does not make a folder someone's
    assert run_sequence(seq_copy, empty)["status"] == "succeeded"
    # other hidden entries do: a new git repository, a home folder's dotfiles, notes beside an earlier output
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    (repo / ".git" / "HEAD").write_text("ref: refs/heads/main")
    with pytest.raises(InputError, match="not empty and not an earlier output"):
        run_sequence(seq_copy, repo)
    for mine in (".notes", ".git/HEAD"):
        (empty / mine).parent.mkdir(exist_ok=True)
        (empty / mine).write_text("mine")
    with pytest.raises(InputError, match=r"also holds \.git/, \.notes, which no run writes"):
        run_sequence(seq_copy, empty)
    assert (repo / ".git" / "HEAD").is_file() and (empty / ".git" / "HEAD").is_file() and (empty / ".notes").is_file()


def test_out_is_never_a_mount_point_or_the_current_directory(seq_copy, tmp_path, monkeypatch):
    """Neither can be renamed aside for the new output to take its place: refused before any work, not after it."""
    from hoi.contract import check_output_dir

    with pytest.raises(InputError, match="a mount point"):
        check_output_dir(Path("/"))
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    for out in (".", "..", str(here)):
        with pytest.raises(InputError, match="the current directory or one that holds it"):
            run_sequence(seq_copy, out)
    assert run_sequence(seq_copy, "out")["status"] == "succeeded"


def test_a_bind_mounted_out_is_refused_before_any_work(tmp_path):
    """`docker run -v ./out:/out`: a bind mount of a folder on the same file system, which os.path.ismount does not
    see; the run did all its work, then failed to rename it with 'Device or resource busy'."""
    import subprocess

    from hoi.contract import check_output_dir

    src, out = tmp_path / "host out", tmp_path / "out in a container"
    src.mkdir()
    out.mkdir()
    r = subprocess.run(["mount", "--bind", str(src), str(out)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot bind-mount here (needs root with CAP_SYS_ADMIN): {r.stderr.strip()}")
    try:
        with pytest.raises(InputError, match="a mount point"):
            check_output_dir(out)
        check_output_dir(out / "out")  # a folder inside it is fine
    finally:
        subprocess.run(["umount", str(out)], check=True)


def test_a_run_keeps_the_mode_of_its_output_directory(seq_copy, tmp_path):
    """A results folder a group shares stays shared: the staging directory (mkdtemp's, owner-only) takes OUT's mode,
    or a new folder's."""
    new = tmp_path / "new"
    run_sequence(seq_copy, new)
    umask = os.umask(0)
    os.umask(umask)
    assert new.stat().st_mode & 0o7777 == 0o777 & ~umask
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o2775)
    run_sequence(seq_copy, shared)
    run_sequence(seq_copy, shared)  # an earlier output, replaced
    assert shared.stat().st_mode & 0o7777 == 0o2775


def test_a_signal_a_library_swallowed_still_leaves_out_as_it_was(seq_copy, tmp_path):
    """trimesh imports an optional module inside `except BaseException`: a Ctrl-C landing there is lost, and the
    run went on to replace OUT. hoi run's handler remembers the signal, and the output is not put in place."""
    from hoi import contract

    out = tmp_path / "out"
    run_sequence(seq_copy, out)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    try:
        contract.interrupted(2, None)
    except KeyboardInterrupt:
        pass  # swallowed, as trimesh does
    try:
        with pytest.raises(KeyboardInterrupt):
            run_sequence(seq_copy, out)
    finally:
        contract._signalled = False
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not list(tmp_path.glob(".out.partial-*"))


def test_an_interrupted_run_leaves_the_earlier_output_and_no_staging(seq_copy, tmp_path, monkeypatch):
    import hoi.amodal.pipeline as pipeline
    import hoi.amodal.targets  # noqa: F401  imported before the patch: it binds complete_frames by name, for good
    from hoi.cli import main

    out = tmp_path / "out"
    run_sequence(seq_copy, out)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))

    def interrupted(seq, config, on_frame=None, **kw):
        raise KeyboardInterrupt  # Ctrl-C, or SIGTERM as the command line turns it

    monkeypatch.setattr(pipeline, "complete_frames", interrupted)
    assert main(["run", str(seq_copy), "--out", str(out), "--quiet"]) == 130
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert json.loads((out / "manifest.json").read_text())["status"] == "succeeded"
    assert not list(tmp_path.glob(".out.partial-*"))


def test_a_file_given_as_the_input_is_named_as_a_file(tmp_path):
    z = tmp_path / "seq.zip"
    z.write_bytes(b"PK")
    with pytest.raises(InputError, match="a file, not an input directory .hoi submit takes a .zip"):
        load_sequence(z)


def test_a_killed_runs_staging_is_removed_by_the_next_run_onto_its_out(seq_copy, tmp_path):
    import subprocess
    import sys

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()  # a process id no process has now
    import socket

    host = socket.gethostname()
    orphan = tmp_path / f".out.partial-{host}-{gone}-x1"
    live = tmp_path / f".out.partial-{host}-{os.getpid()}-x2"  # a run still going (this process)
    elsewhere = tmp_path / f".out.partial-another-host-{gone}-x3"  # its processes cannot be seen from here
    for d in (orphan, live, elsewhere):
        (d / "completed").mkdir(parents=True)
        (d / "completed" / "00000.png").write_bytes(b"half")
    run_sequence(seq_copy, tmp_path / "out")
    assert not orphan.exists() and live.is_dir() and elsewhere.is_dir()
    assert sorted(p.name for p in tmp_path.glob(".out.partial-*")) == sorted([live.name, elsewhere.name])


def test_a_run_onto_an_out_another_live_run_is_writing_is_refused_and_leaves_it(seq_copy, tmp_path):
    # two runs onto one OUT each wrote all their frames, and the last to finish replaced the other's output
    import socket
    import subprocess
    import sys

    out = tmp_path / "out"
    run_sequence(seq_copy, out)
    before = sorted(p.name for p in out.rglob("*"))
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    from hoi.contract import _start_time, check_output_dir

    try:
        host = socket.gethostname()
        theirs = tmp_path / f".out.partial-{host}-{other.pid}.{_start_time(other.pid)}-x1"
        (theirs / "completed").mkdir(parents=True)
        message = rf"out: another run \(process {other.pid}\) is writing it now, staging beside it in {theirs.name}"
        for attempt in (lambda: run_sequence(seq_copy, out), lambda: check_output_dir(out)):  # also before any work
            with pytest.raises(InputError, match=message):
                attempt()
            assert theirs.is_dir() and [p.name for p in tmp_path.glob(".out.partial-*")] == [theirs.name]
            assert sorted(p.name for p in out.rglob("*")) == before
        # the same process id with another start time is a later process: what the earlier one left is an orphan
        (theirs / "completed").rmdir()
        theirs.rename(tmp_path / f".out.partial-{host}-{other.pid}.1-x1")
        run_sequence(seq_copy, out)
        assert not list(tmp_path.glob(".out.partial-*"))
    finally:
        other.kill()
        other.wait()


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc: a folder no one can make one in")
def test_an_out_whose_folder_cannot_be_written_is_refused_before_any_work(tmp_path):
    # permissions alone do not tell (root writes anywhere they allow; a read-only mount): `hoi submit --wait` ran the
    # whole job and then failed on a bare "[Errno 2] ... '/proc/.hoi_out.partial-...'"
    from hoi.contract import check_output_dir, staging_dir

    for check in (check_output_dir, staging_dir):
        with pytest.raises(InputError, match=r"^/proc: cannot write there \(No such file or directory\); a run "
                                             r"stages its output beside hoi_out"):
            check(Path("/proc/hoi_out"))
    check_output_dir(tmp_path / "new" / "out")  # a new folder in a writable one: fine, and nothing left behind
    assert not list(tmp_path.iterdir())


def test_an_out_with_a_long_name_is_written_and_replaced(seq_copy, tmp_path):
    # the staging name beside OUT, and the earlier output's while it is set aside, carry OUT's name, this host's, a
    # process id and more: with a name of 224 characters the second run failed, "File name too long"
    out = tmp_path / ("r" * 250)
    for _ in range(2):
        run_sequence(seq_copy, out)
        assert json.loads((out / "manifest.json").read_text())["status"] == "succeeded"
        assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # nothing staged left


def test_an_earlier_output_a_killed_run_had_set_aside_is_put_back(tmp_path):
    """A run killed outright between put_in_place's two renames leaves the earlier output aside and none in place:
    the next run onto that OUT puts it back, where it removes what was only staged."""
    import socket
    import subprocess
    import sys

    from hoi.contract import staging_dir

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    prefix = f".out.partial-{socket.gethostname()}-{gone}-x1"
    aside, staged = tmp_path / f"{prefix}-replaced", tmp_path / prefix
    for d in (aside, staged):
        d.mkdir()
        (d / "manifest.json").write_text(f'{{"status": "succeeded", "was": "{d.name}"}}')
    stage = staging_dir(tmp_path / "out")
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["was"] == aside.name
    assert sorted(p.name for p in tmp_path.glob(".out.partial-*")) == [stage.name]


def test_sigterm_mid_run_exits_130_and_leaves_the_earlier_output(tmp_path):
    """SIGTERM (a timeout, a supervisor stopping it) unwinds hoi run as Ctrl-C does: exit 130, nothing staged left."""
    import signal
    import subprocess
    import sys
    import time

    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(tmp_path / "seq", frames=48, seed=1)  # 320x240: seconds of work after the stage appears
    out = tmp_path / "out"
    run_sequence(seq, out)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    proc = subprocess.Popen([sys.executable, "-m", "hoi.cli", "run", str(seq), "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not list(tmp_path.glob(".out.partial-*")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
    after = sorted(p.relative_to(out) for p in out.rglob("*"))
    assert after == before, (set(after) ^ set(before), err)
    assert not list(tmp_path.glob(".out.partial-*"))


def test_a_ctrl_c_while_the_command_is_still_importing_is_no_traceback(tmp_path):
    """Importing the command takes most of a second; a Ctrl-C then came before cli.main could catch it. Here the
    interrupt lands while OpenCV is imported, as it would at 0.3 s."""
    import subprocess
    import sys

    code = ("import sys\n"
            "class Interrupt:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'cv2':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, Interrupt())\n"
            "from hoi.__main__ import main\n"
            "sys.exit(main())\n")
    r = subprocess.run([sys.executable, "-c", code, "run", str(tmp_path / "in"), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 130 and r.stderr == "hoi: interrupted\n", r.stderr
    assert not list(tmp_path.iterdir())


def test_an_interrupt_before_the_writers_block_leaves_nothing_staged(seq_copy, tmp_path, monkeypatch):
    """Ctrl-C or SIGTERM can land after the staging directory is made and before `with` has the writer (its
    __enter__ has not run, so its __exit__ never will): hoi run still removes what it staged. The SIGTERM test
    above hit that window about once in fifteen runs."""
    from hoi import cli
    from hoi.contract import OutputWriter

    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(OutputWriter, "__enter__", interrupted)
    assert cli.main(["run", str(seq_copy), "--out", str(tmp_path / "out"), "--quiet"]) == 130
    assert not list(tmp_path.glob(".out.partial-*")) and not (tmp_path / "out").exists()


def test_the_writer_leaves_a_failed_manifest_on_error_and_the_earlier_output_on_interrupt(tmp_path, monkeypatch):
    """OutputWriter as the context of a run (run_sequence and the multi-target run_input alike)."""
    from hoi.contract import OutputWriter

    out, frame = tmp_path / "out", (np.zeros((4, 4, 4), np.uint8), np.zeros((4, 4), bool), np.zeros((4, 4), bool))
    with OutputWriter(out, targets=["a", "b"], source=tmp_path / "in") as w:
        w.write_frame(0, *frame, target="a")
        w.write_frame(0, *frame, target="b")
        w.manifest["status"] = "succeeded"
        w.finish(5.0)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    assert json.loads((out / "manifest.json").read_text()) == {"status": "succeeded", "input": str(tmp_path / "in")}

    with pytest.raises(KeyboardInterrupt), OutputWriter(out, targets=["a", "b"]) as w:
        w.write_frame(0, *frame, target="a")
        raise KeyboardInterrupt
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    with OutputWriter(out) as w:  # left without finishing: as an interrupt
        w.write_frame(0, *frame)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert not list(tmp_path.glob(".out.partial-*"))

    renames, replace = [], os.replace

    def interrupted_between_the_renames(a, b):
        renames.append(b)
        if len(renames) == 2:  # the earlier output is aside, this one not yet in its place
            raise KeyboardInterrupt
        replace(a, b)

    with pytest.raises(KeyboardInterrupt), OutputWriter(out, targets=["a", "b"]) as w:
        w.write_frame(0, *frame, target="a")
        monkeypatch.setattr(os, "replace", interrupted_between_the_renames)
        try:
            w.finish(5.0)
        finally:
            monkeypatch.undo()
    # the third rename puts the earlier output back
    assert len(renames) == 3 and sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert not list(tmp_path.glob(".out.partial-*"))

    with pytest.raises(ValueError) as e, OutputWriter(out) as w:
        w.write_frame(0, *frame)
        raise ValueError("the frame is wrong")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # it had succeeded: kept
    assert e.value.__notes__ == [f"{out}: the earlier output there is kept as it was"]
    (out / "manifest.json").write_text('{"status": "failed"}')
    with pytest.raises(ValueError), OutputWriter(out) as w:
        w.write_frame(0, *frame)
        raise ValueError("the frame is wrong")
    assert [p.name for p in out.iterdir()] == ["manifest.json"]
    failed = json.loads((out / "manifest.json").read_text())
    assert failed["status"] == "failed" and failed["error"] == "ValueError: the frame is wrong"
    assert failed["wall_seconds"] >= 0 and not list(tmp_path.glob(".out.partial-*"))


DATA = Path(__file__).parent / "data"  # small videos made with ffmpeg (tests/data/README.md)


def _masks_for(root: Path, n: int, h: int, w: int) -> None:
    for kind in ("target", "occluder"):
        (root / "masks" / kind).mkdir(parents=True)
        for t in range(n):
            m = np.zeros((h, w), np.uint8)
            m[h // 4:h // 2, w // 4:w // 2] = 255 if kind == "target" else 0
            m[h // 2:3 * h // 4, w // 4:w // 2] = 255 if kind == "occluder" else 0
            cv2.imwrite(str(root / "masks" / kind / f"{t:05d}.png"), m)
    (root / "meta.json").write_text('{"prompt": "a green box"}')


def test_a_rotated_video_is_read_as_shown_and_masks_drawn_on_it_as_stored_are_refused_saying_why(tmp_path):
    import subprocess
    import sys

    stored = tmp_path / "stored"  # 64x48 masks: the video's frames as stored, before its rotation
    stored.mkdir()
    shutil.copy(DATA / "rotated_90.mp4", stored / "video.mp4")
    _masks_for(stored, 16, 48, 64)
    with pytest.raises(InputError, match="270° display rotation.*masks must be 48x64 as the video is shown, not 64x48"):
        load_sequence(stored)
    shown = tmp_path / "shown"
    shown.mkdir()
    shutil.copy(DATA / "rotated_90.mp4", shown / "video.mp4")
    _masks_for(shown, 16, 64, 48)
    seq = load_sequence(shown)
    assert (seq.width, seq.height) == (48, 64) and seq.frame(3).shape == (64, 48, 3)
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "run", str(shown), "--out", str(tmp_path / "out"),
                        "--quiet"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "hoi run: note:" in r.stderr and "carries a 270° display rotation" in r.stderr
    from hoi.contract import input_notes  # what hoi submit says too

    assert input_notes(shown) == [f"{shown / 'video.mp4'} carries a 270° display rotation, which is applied as it "
                                  "is read: its masks must be in the orientation it is shown in"]
    assert input_notes(stored.parent / "no such input") == []
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["fps"] == 10.0  # the container's: meta.json gives none


def test_a_truncated_or_empty_video_says_so_not_only_that_the_masks_do_not_pair(tmp_path):
    cut = tmp_path / "cut"
    cut.mkdir()
    shutil.copy(DATA / "truncated_6_of_16.mp4", cut / "video.mp4")
    _masks_for(cut, 16, 48, 64)
    with pytest.raises(InputError, match="16 masks for 6 frames.*decoded 6 of the 16 frames its container lists"):
        load_sequence(cut)
    (cut / "video.mp4").write_bytes(b"")
    with pytest.raises(InputError, match=r"video.mp4: an empty file \(0 bytes\)"):
        load_sequence(cut)


def test_the_preview_of_an_odd_sized_clip_keeps_every_pixel(tmp_path):
    """The mp4v writer drops an odd size's last row or column: the preview is padded to even sides."""
    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(tmp_path / "odd", frames=4, seed=1, size=(97, 129))
    run_sequence(seq, tmp_path / "out")
    cap = cv2.VideoCapture(str(tmp_path / "out" / "completed.mp4"))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (98, 130, 3)


def test_masks_made_for_a_video_are_named_as_the_contract_reads_them(seq_copy):
    """hoi segment writes masks/ beside the frames: for video.mp4 input they are 00000.png ... (they were
    00000.png.png), and load_sequence pairs them with the video's frames."""
    from conftest import video_clip
    from hoi.models.segmentation import Prompt, segment_sequence

    class Boxes:  # the segmenter's interface (SAM 2's is tested with its weights), a fixed box per role
        def segment(self, jpeg_dir, n_frames, frame, prompts, on_frame):
            for t in range(n_frames):
                first = cv2.imread(str(jpeg_dir / f"{t:05d}.jpg"))
                target, occluder = np.zeros(first.shape[:2], bool), np.zeros(first.shape[:2], bool)
                target[10:40, 10:60], occluder[20:30, 30:50] = True, True
                on_frame(t, target & ~occluder, occluder)

    clip = video_clip(seq_copy, seq_copy.parent / "clip", 6)
    shutil.rmtree(clip / "masks")
    prompts = {"target": Prompt(box=(10, 10, 60, 40)), "occluder": Prompt(points=[(40, 25)])}
    segment_sequence(clip, Boxes(), 0, prompts, progress=False)
    assert sorted(p.name for p in (clip / "masks" / "target").iterdir()) == [f"{t:05d}.png" for t in range(6)]
    seq = load_sequence(clip)
    assert seq.target_mask(3)[15, 15] and not seq.target_mask(3)[25, 40] and seq.occluder_mask(3)[25, 40]


def test_a_target_mask_drawn_over_the_occluder_is_read_as_the_visible_part_and_said(seq_copy, tmp_path):
    """A pixel in both masks is the occluder's (it is in front): a target mask that covers the occluder too, a common
    mistake, gives the output of the right masks, and hoi run says so before it runs; so does an empty target."""
    from hoi.contract import frame_name, input_notes

    right = run_sequence(seq_copy, tmp_path / "right")
    assert right["status"] == "succeeded" and input_notes(seq_copy) == []
    gap = seq_copy / "masks" / "occluder" / frame_name(7)
    kept = gap.read_bytes()
    gap.unlink()  # the masks were paired by place: every target mask after the gap met the next frame's occluder
    assert input_notes(seq_copy) == []
    gap.write_bytes(kept)
    for t in range(16):
        name = frame_name(t)
        target, occluder = (cv2.imread(str(seq_copy / "masks" / k / name), 0) for k in ("target", "occluder"))
        cv2.imwrite(str(seq_copy / "masks" / "target" / name), np.maximum(target, occluder))
    [note] = input_notes(seq_copy)
    assert "masks/target overlaps" in note and "in 16 of 16 frames (up to 100% of the occluder)" in note
    run_sequence(seq_copy, tmp_path / "over")
    for d in ("completed", "masks/amodal", "masks/occlusion"):
        for t in range(16):
            assert (tmp_path / "right" / d / frame_name(t)).read_bytes() == \
                (tmp_path / "over" / d / frame_name(t)).read_bytes(), (d, t)
    for t in range(16):
        cv2.imwrite(str(seq_copy / "masks" / "target" / frame_name(t)), np.zeros((96, 128), np.uint8))
    assert [n.split(": ", 1)[1] for n in input_notes(seq_copy)] == [
        "empty in every frame; there is no visible target to complete"]


def test_an_rgba_mask_whose_alpha_agrees_with_its_grey_level_is_read_as_it(seq_copy):
    path = seq_copy / "masks/target/00002.png"
    mask = cv2.imread(str(path), 0)
    cv2.imwrite(str(path), np.dstack([mask] * 4))  # black and transparent off the mask
    occluder = cv2.imread(str(seq_copy / "masks/occluder/00002.png"), 0) > 0
    assert (load_sequence(seq_copy).target_mask(2) == ((mask > 0) & ~occluder)).all()


def test_a_name_that_is_not_utf8_is_refused_by_name_not_a_crash(seq_copy):
    """OpenCV takes UTF-8 names: it died with a segmentation fault on an old zip's Latin-1 name, before any message."""
    from hoi.contract import input_notes

    latin1 = os.fsdecode(b"0000\xe93.png")
    for d in ("frames", "masks/target", "masks/occluder"):
        (seq_copy / d / "00003.png").rename(seq_copy / d / latin1)
    for read in (load_sequence, input_notes):
        with pytest.raises(InputError, match="the name is not valid UTF-8"):
            read(seq_copy)
    folder = seq_copy.parent / os.fsdecode(b"caf\xe9")
    for d in ("frames", "masks/target", "masks/occluder"):
        (seq_copy / d / latin1).rename(seq_copy / d / "00003.png")
    seq_copy.rename(folder)
    for read in (load_sequence, input_notes):
        with pytest.raises(InputError, match="caf.*the name is not valid UTF-8"):
            read(folder)


def test_a_phones_jpeg_frames_are_read_upright_as_their_exif_orientation_says(seq_copy):
    """A phone stores an upright photo on its side with EXIF orientation 6; OpenCV turns it as it decodes, so the
    size its header gives must be turned too (every frame after the first was refused as the wrong size)."""
    import struct

    ifd = struct.pack("<HHHIHH", 1, 0x0112, 3, 1, 6, 0) + struct.pack("<I", 0)
    exif = b"Exif\0\0" + b"II*\0" + struct.pack("<I", 8) + ifd
    app1 = b"\xff\xe1" + struct.pack(">H", len(exif) + 2) + exif
    for p in sorted((seq_copy / "frames").iterdir()):
        stored = cv2.rotate(cv2.imread(str(p)), cv2.ROTATE_90_COUNTERCLOCKWISE)  # what the phone stores
        jpeg = cv2.imencode(".jpg", stored, [cv2.IMWRITE_JPEG_QUALITY, 98])[1].tobytes()
        p.unlink()
        p.with_suffix(".jpg").write_bytes(jpeg[:2] + app1 + jpeg[2:])
    seq = load_sequence(seq_copy)  # the masks are drawn on the frames as shown
    assert (seq.height, seq.width) == (96, 128) and seq.frame(5).shape == (96, 128, 3)


def test_point_clouds_named_in_capitals_are_read(seq_copy):
    for p in (seq_copy / "points").iterdir():
        p.rename(p.with_suffix(".PLY"))
    assert load_sequence(seq_copy).points(3).shape[1] == 3


def test_a_mask_that_is_not_0_or_255_says_what_it_looks_like(seq_copy):
    name = "masks/target/00003"
    mask = cv2.imread(str(seq_copy / f"{name}.png"), 0)
    cv2.imwrite(str(seq_copy / f"{name}.png"), (mask > 0).astype(np.uint8))
    with pytest.raises(InputError, match="00003.png: mask is not binary .*looks like a 0/1 mask: write it times 255"):
        load_sequence(seq_copy)
    (seq_copy / f"{name}.png").unlink()
    cv2.imwrite(str(seq_copy / f"{name}.jpg"), mask)
    with pytest.raises(InputError, match="00003.jpg: mask is not binary .*JPEG's compression .* save masks as PNG"):
        load_sequence(seq_copy)
    from hoi.contract import input_notes

    for p in (seq_copy / "masks/target").iterdir():  # every mask 0/1: not "empty in every frame" before the error
        cv2.imwrite(str(p), (cv2.imread(str(p), 0) > 0).astype(np.uint8))
    assert not any("empty in every frame" in note for note in input_notes(seq_copy))


def test_an_interrupt_inside_staging_dir_leaves_no_stage(tmp_path, monkeypatch):
    """SIGTERM as hoi run's stage appears (the CLI's handler raises KeyboardInterrupt, and remove_staged cleans up):
    landing as mkdtemp returns, before the stage's path is known, or just after, the stage still goes."""
    import tempfile

    from hoi import contract

    real = tempfile.mkdtemp

    def interrupted_as_it_returns(*args, **kwargs):
        real(*args, **kwargs)
        raise KeyboardInterrupt

    def interrupted_after(*args, **kwargs):
        raise KeyboardInterrupt

    for patch in (("tempfile.mkdtemp", interrupted_as_it_returns), ("os.chmod", interrupted_after)):
        out = tmp_path / patch[0] / "out"
        with monkeypatch.context() as m:
            m.setattr(*patch)
            with pytest.raises(KeyboardInterrupt):
                contract.staging_dir(out)
        assert list(out.parent.glob(".out.partial-*")), patch[0]  # what the interrupt left
        contract.remove_staged()
        assert not list(out.parent.glob(".out.partial-*")), patch[0]
        assert not out.exists()


def test_a_file_is_written_whole_or_not_at_all(tmp_path):
    """helper-39's sweep: on a full disk hoi render left a truncated .ply and an mp4 no player opens (exit 0), and the
    error ("[Errno 28] No space left on device") named no file."""
    import errno

    import numpy as np
    from hoi.contract import check_video, written
    from hoi.splat.reconstruction import write_video

    with pytest.raises(OSError, match=r"a\.ply: No space left on device$"):
        with written(tmp_path / "a.ply") as part:
            part.write_bytes(b"ply\n")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "real.json").write_text("old")
    (tmp_path / "link.json").symlink_to(tmp_path / "real.json")  # written through, the link kept (as /dev/stdout)
    with written(tmp_path / "link.json") as part:
        part.write_text("new")
    assert (tmp_path / "link.json").is_symlink() and (tmp_path / "real.json").read_text() == "new"
    long = tmp_path / ("x" * 250 + ".json")  # its staging name stays within the file system's 255 bytes
    with written(long) as part:
        part.write_text("{}")
    assert long.read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["real.json", "link.json", long.name])
    frames = [np.full((32, 48, 4), 200, np.uint8)] * 5
    write_video(frames, tmp_path / "v.mp4", 10)  # checked as it is written: every frame reads back
    raw = (tmp_path / "v.mp4").read_bytes()
    (tmp_path / "v.mp4").write_bytes(raw[:len(raw) // 2])  # what a full disk leaves
    with pytest.raises(OSError, match="v.mp4: the video was not written whole"):
        check_video(tmp_path / "v.mp4", 5)
