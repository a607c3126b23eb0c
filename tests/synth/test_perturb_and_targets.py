"""The synthetic inputs that do not hand the method the answer: estimated points, a segmenter's masks, the human as
the target, and the hand occluder over real-looking footage."""
import json

import numpy as np
from hoi.contract import encode_png, frame_name, load_sequence
from hoi.synth.from_video import hand_mask, synth_from_video
from hoi.synth.perturb import BODY_SCALE_ERROR, MISSING, estimated_body, estimated_points, noisy_masks
from hoi.synth.scene import sample_box_surface, synth_sequence


def test_estimated_points_have_an_estimators_errors_and_are_repeatable():
    rng = np.random.default_rng(0)
    exact = sample_box_surface((0.8, 0.6, 0.5), 3000, rng)
    a = estimated_points(exact, np.random.default_rng(1))
    b = estimated_points(exact, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert 0.75 * len(exact) < len(a) < len(exact)  # a part is missing
    size = np.ptp(exact, 0).max()
    assert MISSING * size > 0.05
    # off the true surface: every point moved (noise), and not by a mere shuffle
    assert np.abs(np.ptp(a, 0) / np.ptp(exact, 0) - 1).max() > 0.005


def test_synthetic_sequence_points_are_estimated_by_default_and_exact_in_gt(tmp_path):
    seq = load_sequence(synth_sequence(tmp_path / "s", frames=3, seed=0, size=(48, 64)))
    est, exact = seq.points(0), None
    import trimesh

    exact = np.asarray(trimesh.load(tmp_path / "s" / "gt" / "points" / "00000.ply").vertices)
    assert len(est) < len(exact)
    exact_seq = synth_sequence(tmp_path / "e", frames=3, seed=0, size=(48, 64), points="exact")
    # the frames do not depend on the points' kind
    assert (tmp_path / "s" / "frames" / "00002.png").read_bytes() == (exact_seq / "frames" / "00002.png").read_bytes()


def test_human_target_sequence_has_the_figure_as_target_and_the_box_as_occluder(tmp_path):
    root = synth_sequence(tmp_path / "h", frames=6, seed=0, size=(96, 128), target="human")
    seq = load_sequence(root)
    assert seq.points_files is None and (seq.camera.poses == np.eye(4)).all()  # the body is in the camera frame
    assert seq.body.n_frames == 6 and seq.body.n_vertices == 240 and len(seq.body.faces) == 120  # 10 box parts
    # the body is the figure that was rendered: its vertices project onto the amodal mask
    for t in (0, 5):
        uv = seq.body.vertices(t) @ seq.camera.K.T
        u, v = (uv[:, :2] / uv[:, 2:]).round().astype(int).T
        inside = (u >= 0) & (u < 128) & (v >= 0) & (v < 96)
        assert inside.mean() > 0.5 and seq.gt_amodal(t)[v[inside].clip(1, 94), u[inside].clip(1, 126)].mean() > 0.5
    assert json.loads((root / "meta.json").read_text())["prompt"] == "a person"
    hidden = [(seq.gt_amodal(t) & seq.occluder_mask(t)).sum() for t in range(6)]
    assert max(hidden) > 50  # the box hides part of the figure
    for t in range(6):
        assert not (seq.target_mask(t) & seq.occluder_mask(t)).any()
        assert (seq.target_mask(t) <= seq.gt_amodal(t)).all()


def test_human_body_is_estimated_by_default_and_exact_in_gt(tmp_path):
    est = synth_sequence(tmp_path / "h", frames=4, seed=0, size=(48, 64), target="human")
    exact = synth_sequence(tmp_path / "e", frames=4, seed=0, size=(48, 64), target="human", points="exact")
    given, truth = np.load(est / "body.npz"), np.load(est / "gt" / "body.npz")
    np.testing.assert_array_equal(truth["vertices"], np.load(exact / "body.npz")["vertices"])
    np.testing.assert_array_equal(given["faces"], truth["faces"])
    size = np.ptp(truth["vertices"][0], 0).max()
    err = np.linalg.norm(given["vertices"] - truth["vertices"], axis=-1)
    assert 0.002 * size < err.mean() < 0.15 * size  # off, by an estimator's few %
    assert (est / "frames" / "00003.png").read_bytes() == (exact / "frames" / "00003.png").read_bytes()
    v = truth["vertices"].astype(np.float64)
    np.testing.assert_array_equal(estimated_body(v, np.random.default_rng(3)), estimated_body(v, np.random.default_rng(3)))
    assert BODY_SCALE_ERROR < 0.1


def test_noisy_masks_differ_keep_the_layout_and_never_overlap(tiny_seq, tmp_path):
    noisy = load_sequence(noisy_masks(tiny_seq, tmp_path / "n"))
    exact = load_sequence(tiny_seq)
    assert noisy.n_frames == exact.n_frames
    changed = 0
    for t in range(exact.n_frames):
        v, o = noisy.target_mask(t), noisy.occluder_mask(t)
        assert not (v & o).any()
        changed += int((v != exact.target_mask(t)).sum())
        np.testing.assert_array_equal(noisy.gt_amodal(t), exact.gt_amodal(t))
    assert changed > 100


def _drifting_target(src, H, W, T):
    """frames/ and masks/ of a red box drifting right by 2 px a frame, at rows 30-70, columns 30 + 2t .. 90 + 2t."""
    for t in range(T):
        frame = np.full((H, W, 3), 90, np.uint8)
        mask = np.zeros((H, W), bool)
        mask[30:70, 30 + 2 * t:90 + 2 * t] = True
        frame[mask] = (200, 60, 60)
        for d, img in (("frames", frame), ("masks", mask)):
            (src / d).mkdir(parents=True, exist_ok=True)
            (src / d / frame_name(t)).write_bytes(encode_png(img))


def test_hand_occluder_grips_the_target_for_many_frames(tmp_path):
    """A target drifting right; the hand follows it, so the same side stays hidden for most of the clip."""
    H, W, T = 90, 160, 20
    _drifting_target(tmp_path / "src", H, W, T)
    out = synth_from_video(tmp_path / "src" / "frames", tmp_path / "src" / "masks", tmp_path / "out", occluder="hand")
    seq = load_sequence(out)
    ratios = json.loads((out / "meta.json").read_text())["occlusion_ratio"]
    assert min(ratios) > 0.1 and len(ratios) == T
    for t in range(T):
        assert not (seq.target_mask(t) & seq.occluder_mask(t)).any()
        np.testing.assert_array_equal(seq.gt_amodal(t), seq.target_mask(t) | (seq.gt_amodal(t) & seq.occluder_mask(t)))
    m = hand_mask(80, 45, 30, 0.0, H, W)
    assert m[45, 80] and not m[0, 0] and 0.05 < m.mean() < 0.3


def test_grip_holds_one_part_of_the_target_hidden_for_the_whole_clip(tmp_path):
    """The grip follows the target and never slides: in the target's own coordinates some of it is hidden in every
    frame. The sliding hand leaves nothing hidden in all of them."""
    H, W, T = 90, 160, 20
    _drifting_target(tmp_path / "src", H, W, T)
    never = {}
    for occluder in ("grip", "hand"):
        out = synth_from_video(tmp_path / "src" / "frames", tmp_path / "src" / "masks", tmp_path / occluder,
                               occluder=occluder)
        seq = load_sequence(out)
        hidden = np.ones((40, 60), bool)  # the target's own pixels, hidden in every frame so far
        for t in range(T):
            assert not (seq.target_mask(t) & seq.occluder_mask(t)).any()
            hidden &= seq.occluder_mask(t)[30:70, 30 + 2 * t:90 + 2 * t]
        never[occluder] = hidden.mean()
    assert never["grip"] > 0.05 and never["hand"] == 0


def test_synth_from_video_writes_the_prompt_and_frame_rate_it_is_given(tmp_path):
    import subprocess
    import sys

    _drifting_target(tmp_path / "src", 90, 160, 4)

    def synth(*args):
        return subprocess.run([sys.executable, "-m", "hoi.cli", "synth", *map(str, args)], capture_output=True,
                              text=True)

    frames, masks = tmp_path / "src" / "frames", tmp_path / "src" / "masks"
    r = synth("--from-video", frames, masks, tmp_path / "out", "--prompt", "a red box", "--fps", "25")
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "out" / "meta.json").read_text())
    assert (meta["prompt"], meta["fps"]) == ("a red box", 25.0)
    r = synth("--from-video", frames, masks, tmp_path / "out2", "--fps", "0")
    assert r.returncode == 2 and "a frame rate is a number > 0" in r.stderr and not (tmp_path / "out2").exists()
    for args, said in ((("--prompt", "a box"), "--prompt, --fps and --occluder go with --from-video"),
                       (("--occluder", "hand"), "--prompt, --fps and --occluder go with --from-video"),
                       (("--from-video", frames, masks, "--target", "human", "--size", "96x72"),
                        "--size, --target: for a procedural sequence")):
        r = synth(tmp_path / "out3", *args)  # refused, not ignored: the output was the default's, byte for byte
        assert r.returncode == 2 and said in r.stderr, r.stderr
        assert not (tmp_path / "out3").exists()
    defaults = synth_from_video(frames, masks, tmp_path / "out4")
    meta = json.loads((defaults / "meta.json").read_text())
    assert (meta["prompt"], meta["fps"]) == ("the target", 30.0)
    other = tmp_path / "other-masks"  # another clip's masks, as many: paired by name, as the data contract does
    other.mkdir()
    for i, m in enumerate(sorted(masks.iterdir())):
        (other / f"{10000 + i:05d}.png").write_bytes(m.read_bytes())
    r = synth("--from-video", frames, other, tmp_path / "out5")
    assert r.returncode == 2 and "10000.png: does not pair with frame 00000.png" in r.stderr, r.stderr
