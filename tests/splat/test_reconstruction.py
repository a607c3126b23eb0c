import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from hoi.contract import load_sequence
from hoi.splat.files import read_ply, read_splat
from hoi.splat.reconstruction import ReconConfig, make_view, reconstruct, split_frames


def test_crop_moves_the_intrinsics_with_the_pixels():
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    pose = np.eye(4)
    pose[2, 3] = 3.0
    rgba = np.zeros((240, 320, 4), np.uint8)
    rgba[100:140, 150:200] = 255
    v = make_view(0, rgba, K, pose, 64)
    p = np.array([0.1, -0.05, 0.2])  # a point, projected by the full camera and by the crop's camera
    pc = p + pose[:3, 3]
    u_full = K[:2, :2] @ (pc[:2] / pc[2]) + K[:2, 2]
    Kc = v.cam.K.numpy().astype(np.float64)
    u_crop = Kc[:2, :2] @ (pc[:2] / pc[2]) + Kc[:2, 2]
    side = 50 * 1.2
    x0, y0 = 174.5 - side / 2, 119.5 - side / 2
    np.testing.assert_allclose(u_crop, (u_full - [x0, y0]) * 64 / side, atol=1e-4)
    assert v.rgba.shape == (64, 64, 4) and float(v.rgba[32, 32, 3]) == 1.0


def test_held_out_frames_are_not_trained_on():
    train, held = split_frames(90, 15.0, ReconConfig(sample_fps=5))
    assert len(train) == 30 and train[:3] == [0, 3, 6] and held[:2] == [1, 4] and not set(train) & set(held)


def _fit(seq, iterations, seed_name="s", crop=32):
    gt = lambda t: np.dstack([seq.gt_target_rgb(t) * seq.gt_amodal(t)[..., None], seq.gt_amodal(t) * 255]).astype(np.uint8)
    cfg = ReconConfig(sample_fps=seq.fps / 2, iterations=iterations, crop=crop, densify_from=20, densify_every=20,
                      hull_points=400, sh_degree=0, rasterizer="torch")
    return reconstruct(gt, seq.n_frames, seq.camera.K, seq.camera.poses, seq.fps, seed_name, cfg, None,
                       lambda t: (seq.gt_target_rgb(t), seq.gt_amodal(t)))


def test_training_fits_held_out_views_and_is_repeatable(tiny_seq):
    seq = load_sequence(tiny_seq)
    g0, before = _fit(seq, 1)
    g, st = _fit(seq, 250)
    assert st["held_out"]["frames"] == 7 and st["rasterizer"] == "torch"
    assert st["held_out"]["psnr_m"] > before["held_out"]["psnr_m"] + 3  # it learned the target, not just noise
    assert st["gaussians"] != 400  # density control ran
    # the same splat twice, and on one thread as on three: `hoi run` trains on the machine's cores and a worker on
    # one, and the two must give the same splat (rasterizer._take; torch on several threads gave a splat that
    # changed from run to run)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        a, sa = _fit(seq, 70)  # densification included: at iteration 40, before densify_until (0.6 of them)
        b, _ = _fit(seq, 70)
        torch.set_num_threads(1)
        c, _ = _fit(seq, 70)
    finally:
        torch.set_num_threads(threads)
    assert sa["gaussians"] != 400
    for k, v in a.tensors().items():
        assert torch.equal(v, getattr(b, k)) and torch.equal(v, getattr(c, k)), k


def test_run_reconstruct_then_render_another_trajectory(tiny_seq, tmp_path):
    cfg = tmp_path / "recon.json"
    cfg.write_text(json.dumps({"iterations": 15, "crop": 32, "sample_fps": 7.5, "hull_points": 300}))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "run", str(tiny_seq), "--out", str(out), "--quiet",
                        "--reconstruct", "--recon-config", str(cfg)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for name in ("object.ply", "object.splat", "turntable.mp4", "reconstruction.json"):
        assert (out / name).stat().st_size > 0, name
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["reconstruction"]["reference"] == "ground truth" and manifest["reconstruction"]["gaussians"] > 0
    assert len(read_ply(out / "object.ply")) == len(read_splat(out / "object.splat"))
    video = tmp_path / "reanimated.mp4"
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "render", str(out / "object.splat"), "--poses",
                        str(tiny_seq / "camera.json"), "--out", str(video), "--size", "128x96", "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 16
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "render", str(tmp_path / "nope.ply"), "--poses",
                        str(tiny_seq / "camera.json"), "--out", str(video)], capture_output=True, text=True)
    assert r.returncode == 2 and "nope.ply: no such splat file" in r.stderr


def test_short_clips_get_enough_views():
    from hoi.splat.reconstruction import sample_frames

    assert sample_frames(48, 15.0, 1.0, 47) == [0, 15, 30, 45]
    short = sample_frames(48, 15.0, 1.0, 47, min_views=15)
    assert len(short) == 15 and short[0] == 0 and short[-1] == 47
    assert len(sample_frames(10, 15.0, 1.0, 47, min_views=15)) == 5  # half the frames, the rest held out


def test_gsplat_backend_where_cuda_is():
    import pytest
    from hoi.splat.rasterizer import gsplat_available, make_rasterizer

    if not gsplat_available():
        pytest.skip("gsplat needs CUDA and the gsplat package; neither is on this machine")
    assert make_rasterizer("auto")[0] == "gsplat"


def test_masked_scores_use_the_tight_box_scaled_1_2_not_a_square():
    """The paper's PSNR-M / SSIM-M box: the mask's axis-aligned tight box scaled x1.2 about its centre. On an elongated
    target, a square of side 1.2 max(w, h) would add mostly background."""
    from hoi.splat.reconstruction import masked_scores

    mask = np.zeros((200, 200), bool)
    mask[50:60, 50:150] = True  # 10 x 100: the box is rows 49..60, columns 40..159 (12 x 120 pixels)
    ref = np.zeros((200, 200, 3), np.uint8)
    ref[mask] = 200
    pred = ref.copy()
    pred[0:40, :] = pred[70:110, 60:140] = 255  # inside the old square (rows 0..114), outside the box: not scored
    assert masked_scores(pred, ref, mask)["psnr_m"] == 100.0  # identical inside the box (the 1e-10 floor)
    assert masked_scores(pred, ref, mask)["ssim_m"] == 1.0
    pred[49, 40] = pred[60, 159] = 255  # the box's corners (background in ref): 2 pixels off by 1, of 12 x 120
    mse = 2 / (12 * 120)
    assert masked_scores(pred, ref, mask)["psnr_m"] == pytest.approx(10 * np.log10(1 / mse), abs=1e-9)
    pred[48, 40] = pred[49, 39] = pred[61, 159] = pred[60, 160] = 255  # just outside the box: no change
    assert masked_scores(pred, ref, mask)["psnr_m"] == pytest.approx(10 * np.log10(1 / mse), abs=1e-9)


@pytest.mark.parametrize("fields, said", [
    ({"iterations": "abc"}, "'iterations' = 'abc'; expected a whole number"),
    ({"iterations": 10.5}, "'iterations' = 10.5; expected a whole number"),
    ({"sample_fps": True}, "'sample_fps' = True; expected a finite number"),
    ({"rasterizer": 3}, "'rasterizer' = 3; expected a string"),
    ({"lr": []}, "'lr' = []; expected a JSON object"),
])
def test_a_reconstruction_field_of_the_wrong_type_is_named(fields, said):
    """--recon-config is a JSON file, which can hold anything: a wrong type is named, not a TypeError later."""
    from hoi.splat.reconstruction import recon_config

    with pytest.raises(ValueError, match=re.escape(said)):
        recon_config(fields)
    assert recon_config({"sample_fps": 2, "iterations": 200}).sample_fps == 2


def _gt_frames(seq):
    return lambda t: np.dstack([seq.gt_target_rgb(t) * seq.gt_amodal(t)[..., None],
                                seq.gt_amodal(t) * 255]).astype(np.uint8)


_OPENGL = np.diag([1.0, -1, -1, 1])  # OpenCV's camera axes <-> OpenGL's


@pytest.mark.parametrize("poses, shift, said", [
    (lambda p: _OPENGL @ p, 0.0, "any of its"),  # every view misses: the object is behind each camera
    (lambda p: p, 1e6, "frame(s) ["),  # wrong units: the far points project about the principal point
])
def test_a_splat_that_lands_in_no_view_is_refused_before_training(tiny_seq, poses, shift, said):
    """points/ or camera.json's poses in another frame, units or convention: no Gaussian lands in a view, and torch
    refused the loss ("element 0 of tensors does not require grad") with a message that names no input."""
    seq = load_sequence(tiny_seq)
    cfg = ReconConfig(sample_fps=seq.fps / 2, iterations=5, crop=32, hull_points=400, sh_degree=0,
                      rasterizer="torch")
    with pytest.raises(ValueError) as e:
        reconstruct(_gt_frames(seq), seq.n_frames, seq.camera.K, np.stack([poses(p) for p in seq.camera.poses]),
                    seq.fps, "s", cfg, seq.object_points(0) + [0, 0, shift], camera_file="seq/camera.json",
                    points_file="seq/points/00000.ply")
    msg = str(e.value)
    assert msg.startswith("s: none of the 400 Gaussians that training starts from (seq/points/00000.ply) lands in")
    assert said in msg and "seq/camera.json's poses" in msg and "OpenGL" in msg and "other units" in msg


@pytest.mark.parametrize("n, scales", [
    (1, [1e-4]),  # a lone point: no neighbour, the floor
    (2, [1, 1]),
    (3, [1.5, 1, 1.5]),  # the mean distance to the two neighbours there are
])
def test_gaussians_from_fewer_than_4_points_have_finite_scales(n, scales):
    """Sized by the neighbours a point has: querying 3 of them in a smaller cloud gave infinite scales."""
    from hoi.splat.gaussians import Gaussians

    points = np.arange(3 * n, dtype=np.float64).reshape(n, 3) / np.sqrt(27)  # one unit apart, along a line
    g = Gaussians.from_points(points, None, 1)
    np.testing.assert_allclose(torch.exp(g.log_scales).numpy(), np.repeat(np.array(scales)[:, None], 3, 1),
                               rtol=1e-5)


def test_a_point_cloud_of_fewer_than_4_points_is_refused_by_name(tiny_seq):
    """One point per frame in points/: it gives the splat no shape nor size (and crashed in the rasteriser)."""
    seq = load_sequence(tiny_seq)
    cfg = ReconConfig(sample_fps=seq.fps / 2, iterations=5, crop=32, hull_points=400, rasterizer="torch")
    with pytest.raises(ValueError, match=re.escape("seq/points/00000.ply: 1 point(s); the splat starts from this "
                                                   "point cloud and needs at least 4")):
        reconstruct(_gt_frames(seq), seq.n_frames, seq.camera.K, seq.camera.poses, seq.fps, "s", cfg,
                    np.zeros((1, 3)), points_file="seq/points/00000.ply")


@pytest.mark.parametrize("fields, said", [
    ({"lr": {"means": "0.0001"}}, "reconstruction field 'lr.means' = '0.0001'; expected a finite number above 0"),
    ({"lr": {"quats": 0}}, "'lr.quats' = 0; expected a finite number above 0"),
    ({"lr": {"quats": float("inf")}}, "'lr.quats' = inf; expected a finite number above 0"),
    ({"lr": {"mean": 1e-4}}, "unknown learning rate(s) in reconstruction field 'lr': ['mean']"),
    ({"hull_points": 0}, "reconstruction field 'hull_points' = 0; expected at least 10"),
    ({"crop": 8}, "reconstruction field 'crop' = 8; expected at least 16"),
    ({"sh_degree": 4}, "reconstruction field 'sh_degree' = 4; expected 0, 1, 2 or 3"),
    ({"densify_every": 0}, "reconstruction field 'densify_every' = 0; expected at least 1"),
    ({"sample_fps": float("nan")}, "reconstruction field 'sample_fps' = nan; expected a finite number"),
])
def test_a_reconstruction_field_out_of_range_is_named_with_its_value(fields, said):
    """Values of the right type that training could not take (a TypeError, a reduction over zero points, a modulo by
    zero) are refused by recon_config, naming the field and its value."""
    from hoi.splat.reconstruction import recon_config

    with pytest.raises(ValueError, match=re.escape(said)):
        recon_config(fields)


def test_a_partial_lr_keeps_the_other_default_rates(tiny_seq):
    """{"lr": {"means": 0.0001}} changes one rate; it replaced the whole table, and training died on a KeyError."""
    from hoi.splat.reconstruction import recon_config

    cfg = recon_config({"lr": {"means": 1e-4}, "iterations": 2, "crop": 32, "hull_points": 100,
                        "rasterizer": "torch"})
    assert cfg.lr == {**ReconConfig().lr, "means": 1e-4}
    seq = load_sequence(tiny_seq)
    _, st = reconstruct(_gt_frames(seq), seq.n_frames, seq.camera.K, seq.camera.poses, seq.fps, "s", cfg,
                        seq.object_points(0))
    assert st["iterations"] == 2 and st["config"]["lr"]["log_scales"] == ReconConfig().lr["log_scales"]


def test_pruning_every_gaussian_is_an_error_that_says_why():
    """Every Gaussian nearly transparent at a density step (a target missing from the views): named, not torch's
    "element 0 of tensors does not require grad" at the next backward."""
    from hoi.splat.gaussians import DensityControl, Gaussians

    g = Gaussians.from_points(np.random.default_rng(0).normal(size=(20, 3)), None, 0)
    g = g.replace(logit_opacity=torch.full_like(g.logit_opacity, -20.0))
    d = DensityControl(extent=1.0)
    d.grad_sum, d.count, d.max_radius = torch.zeros(20), torch.zeros(20), torch.zeros(20)
    with pytest.raises(ValueError, match="s: every Gaussian was pruned .* missing from the training views"):
        d.step(g, torch.Generator().manual_seed(0), "s")
