"""The clip's shape memory: a part hidden for longer than the window is still found, and filled with the colour it had
when it was seen; the output does not depend on the chunking."""
import json

import numpy as np
import pytest
from conftest import box_sequence
from hoi.amodal.pipeline import PipelineConfig, clip_memory, complete_frames, identify_frames, pair_motions
from hoi.contract import encode_png, frame_name, load_sequence
from hoi.eval.metrics import SequenceScorer

T, H, W = 30, 72, 112


def _write(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(img))


@pytest.fixture(scope="module")
def held_seq(tmp_path_factory):
    """A textured box drifting right; from frame 6 on, a hand-like occluder moving with it hides its right half, so
    after frame 13 no frame of the ±7 window shows that half. No points/: the shape must come from the masks."""
    def occluder(t, x0, y0):
        occ = np.zeros((H, W), bool)
        if t >= 6:
            occ[y0 - 4:y0 + 44, x0 + 24:x0 + 52] = True
        return occ
    return box_sequence(tmp_path_factory.mktemp("held") / "seq", occluder, frames=T, size=(H, W))


def _score(seq, frames, **cfg):
    sc = SequenceScorer(seq)
    complete_frames(seq, PipelineConfig(**cfg), on_frame=lambda r: r.t in frames and sc.add(r.t, r.completed))
    return sc.result()


def test_a_part_hidden_beyond_the_window_is_found_and_filled_from_memory(held_seq):
    seq = load_sequence(held_seq)
    late = range(14, T)  # no frame within ±7 shows the right half
    ours, window_only = _score(seq, late), _score(seq, late, memory=False)
    assert window_only["coverage"] < 40
    assert ours["coverage"] > 95 and ours["iou"] > 95
    # the colour it had when seen, not a smear of its left half
    telea = _score(seq, late, completer="spatial-target")
    assert ours["psnr_claimed"] > telea["psnr_claimed"] + 3


def test_memory_chunked_and_staged_equal_in_process(held_seq):
    seq = load_sequence(held_seq)
    cfg = PipelineConfig()
    whole = []
    complete_frames(seq, cfg, on_frame=whole.append)
    stored = {}
    pair_motions(seq, cfg, range(T - 1), lambda k, f, b: stored.__setitem__(k, (f, b)))
    memory = clip_memory(seq, cfg, stored.__getitem__)
    masks, staged = {}, []
    for a in range(0, T, 7):
        core = range(a, min(a + 7, T))
        identify_frames(seq, cfg, core, lambda m: masks.__setitem__(m.t, m), motions=stored.__getitem__, memory=memory)
        complete_frames(seq, cfg, core=core, on_frame=staged.append, motions=stored.__getitem__,
                        masks=masks.__getitem__, memory=memory)
    for a, b in zip(whole, staged):
        assert a.t == b.t
        np.testing.assert_array_equal(a.completed, b.completed)


def test_memory_is_bounded_by_its_canvas_and_round_trips(held_seq):
    from hoi.amodal.shape_memory import ShapeMemory

    seq = load_sequence(held_seq)
    cfg = PipelineConfig()
    stored = {}
    pair_motions(seq, cfg, range(T - 1), lambda k, f, b: stored.__setitem__(k, (f, b)))
    memory = clip_memory(seq, cfg, stored.__getitem__)
    packed = memory.pack()
    # what it keeps: the box of each frame's grown occluder, compressed; nothing for the frames with no occluder
    assert packed["boxes"].shape == (T, 4) and (packed["sizes"][:6] == 0).all()
    areas = (packed["boxes"][:, 1] - packed["boxes"][:, 0]) * (packed["boxes"][:, 3] - packed["boxes"][:, 2])
    assert (packed["sizes"] <= 5 * areas + 64).all()  # at most 5 bytes a pixel of the box, not of the clip or frame
    again = ShapeMemory.unpack(packed)
    for a, b in zip(memory.project(20, (0, H, 0, W)), again.project(20, (0, H, 0, W))):
        np.testing.assert_array_equal(a, b)
    older = {k: v for k, v in packed.items() if k != "format"}  # as a worker of format 1 stored it
    with pytest.raises(ValueError, match="format 1, this code reads format 2"):
        ShapeMemory.unpack(older)
    assert clip_memory(seq, PipelineConfig(memory=False), stored.__getitem__) is None
    assert clip_memory(seq, PipelineConfig(motion="flow"), stored.__getitem__) is None


def test_memory_is_kept_only_under_the_grown_occluder():
    """What frame t may not show, and nothing of its box beyond: a diagonal bar's box is mostly target in view."""
    import cv2
    from hoi.amodal.btf_warping import PairMotion, dilate
    from hoi.amodal.shape_memory import build_shape_memory

    n, rng = 12, np.random.default_rng(1)
    visible, occluders = [], []
    target = np.zeros((H, W), bool)
    target[10:60, 20:90] = True
    for t in range(n):
        bar = np.zeros((H, W), np.uint8)
        cv2.line(bar, (20 + 4 * t, 8), (50 + 4 * t, 64), 1, 6)
        occluders.append(bar > 0)
        visible.append(target & (bar == 0))
    frame = (rng.uniform(0, 255, (H, W, 3))).astype(np.uint8)
    still = PairMotion.parametric(np.eye(3), (H, W))
    memory = build_shape_memory(n, (H, W), lambda t: (visible[t], occluders[t]), lambda t: frame,
                                lambda k: (still, still), occluder_dilation=3)
    for t in range(1, n):
        grown = dilate(occluders[t], 3)
        shape, observed, colour, has = memory.project(t, (0, H, 0, W))
        assert shape[grown].any() and has[grown].any()  # the bar hides target that other frames saw
        assert observed[grown].all() and not (shape & ~observed).any()  # every point under it was seen earlier
        for kept in (shape, observed, colour, has):
            assert not kept[~grown].any()


def test_a_part_no_frame_saw_is_filled_from_the_occluders_edge(tmp_path, monkeypatch):
    """A palm wider and taller than the closure bridges (2 x 40 px) holds the middle of a box for the whole clip, its fingers
    reaching past the box's top: no frame saw what it hides, so the box's edge all round the palm tells."""
    import cv2
    import hoi.amodal.pipeline as pipeline

    rng = np.random.default_rng(1)
    n, h, w = 12, 190, 300
    texture = (rng.uniform(0, 1, (130, 220, 3)) * 255).astype(np.uint8)
    for t in range(n):
        x0, y0 = 20 + 2 * t, 30
        frame = np.full((h, w, 3), 70, np.uint8)
        frame[y0:y0 + 130, x0:x0 + 220] = texture
        amodal = np.zeros((h, w), bool)
        amodal[y0:y0 + 130, x0:x0 + 220] = True
        palm = np.zeros((h, w), np.uint8)
        cv2.ellipse(palm, (x0 + 110, y0 + 70), (60, 45), 0, 0, 360, 1, -1)
        for dx in (-24, 0, 24):
            cv2.line(palm, (x0 + 110 + dx, y0 + 40), (x0 + 110 + dx, 4), 1, 12)
        occ = palm > 0
        composite = frame.copy()
        composite[occ] = (200, 170, 140)
        _write(tmp_path / "seq" / "frames" / frame_name(t), composite)
        _write(tmp_path / "seq" / "masks" / "target" / frame_name(t), amodal & ~occ)
        _write(tmp_path / "seq" / "masks" / "occluder" / frame_name(t), occ)
        _write(tmp_path / "seq" / "gt" / "amodal" / frame_name(t), amodal)
        _write(tmp_path / "seq" / "gt" / "target_rgb" / frame_name(t), frame)
    (tmp_path / "seq" / "meta.json").write_text(json.dumps({"prompt": "a box", "fps": 10}))
    seq = load_sequence(tmp_path / "seq")
    ours = _score(seq, range(n))
    assert ours["coverage"] > 95 and ours["iou"] > 97  # the fingers above the box are not claimed
    monkeypatch.setattr(pipeline, "boundary_fill", lambda visible, occluder: np.zeros_like(visible))
    assert _score(seq, range(n))["coverage"] < 50  # without it: the closure alone does not reach across the palm
