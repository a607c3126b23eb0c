import json
import shutil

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
])
def test_bad_input_is_named(seq_copy, breakage, expected):
    breakage(seq_copy)
    with pytest.raises(InputError, match=expected.replace("(", r"\(")):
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
    assert seq.frame(5).shape == (h, w, 3) and seq.frame(2).shape == (h, w, 3)  # a backwards seek reopens


def test_failed_run_leaves_only_a_manifest(seq_copy, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("from an earlier run")
    cv2.imwrite(str(seq_copy / "masks/target/00007.png"), np.full((96, 128), 7, np.uint8))
    with pytest.raises(InputError):
        run_sequence(seq_copy, out)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]
    m = json.loads((out / "manifest.json").read_text())
    assert m["status"] == "failed" and "00007.png" in m["error"]
    assert not list(tmp_path.glob(".out.partial-*"))
