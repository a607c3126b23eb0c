"""The animatable avatar (hoi/splat/avatar.py): Gaussians attached to body-mesh triangles follow them, training on
the completed frames lowers the loss, the file round-trips, and `hoi render` re-animates it."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from hoi.body import load_body
from hoi.contract import InputError, load_sequence
from hoi.splat.avatar import (
    avatar_views,
    init_avatar,
    pose,
    read_avatar,
    render_scene,
    rotmat_to_quat,
    train_avatar,
    write_avatar,
)
from hoi.splat.files import read_ply, write_ply
from hoi.splat.gaussians import Gaussians
from hoi.splat.rasterizer import quat_to_rotmat, render, render_reference
from hoi.splat.reconstruction import ReconConfig, full_frame_camera
from hoi.synth.scene import box_mesh, rotation, synth_sequence

K = np.array([[120.0, 0, 32], [0, 120.0, 24], [0, 0, 1]])
SIZE = (48, 64)


def _box_avatar(n=300, seed=0):
    """An avatar on a box mesh 3 units in front of the camera, its local parameters scrambled (offsets off the
    surface, rotations and anisotropic scales in the triangles' frames, colours), so nothing is trivially aligned."""
    v, f, _, _ = box_mesh((0.8, 0.6, 0.5))
    verts = v + [0.05, -0.02, 3.0]
    gen = torch.Generator().manual_seed(seed)
    av = init_avatar(f, verts, n, gen)
    g = av.local
    r = lambda *s: torch.randn(*s, generator=gen)
    av.local = g.replace(means=torch.cat([g.means[:, :2], 0.02 * r(n, 1)], 1), quats=r(n, 4),
                         log_scales=torch.log(torch.full((n, 3), 0.04)) + 0.4 * r(n, 3),
                         logit_opacity=torch.full((n,), 1.0), sh_dc=r(n, 3))
    return av, verts


def _rigid(seed=1):
    T = np.eye(4)
    T[:3, :3] = rotation(0.4, -0.3, 0.25)
    # about the box's centre, so it stays in view
    c = np.array([0.05, -0.02, 3.0])
    T[:3, 3] = c - T[:3, :3] @ c + [0.1, 0.05, 0.2]
    return T


def test_gaussians_move_exactly_with_a_rigidly_moved_mesh():
    av, verts = _box_avatar()
    T = _rigid()
    a = pose(av, verts)
    b = pose(av, verts @ T[:3, :3].T + T[:3, 3])
    R = torch.tensor(T[:3, :3], dtype=torch.float32)
    torch.testing.assert_close(b.means, a.means @ R.T + torch.tensor(T[:3, 3], dtype=torch.float32), atol=1e-5, rtol=0)
    torch.testing.assert_close(quat_to_rotmat(b.quats), R @ quat_to_rotmat(a.quats), atol=1e-5, rtol=0)
    for f in ("log_scales", "logit_opacity", "sh_dc"):
        assert torch.equal(getattr(a, f), getattr(b, f))
    # the Gaussians lie on their triangles: with the normal offset removed, every one is inside the box's surface
    flat = av.local.replace(means=torch.cat([av.local.means[:, :2], torch.zeros(len(av), 1)], 1))
    on = pose(type(av)(av.faces, av.rest_vertices, av.face_id, flat), verts).means.numpy() - [0.05, -0.02, 3.0]
    assert (np.abs(on) <= np.array([0.4, 0.3, 0.25]) + 1e-5).all()
    assert np.isclose(np.abs(on) / [0.4, 0.3, 0.25], 1, atol=1e-4).any(1).all()


def test_render_of_the_reposed_avatar_is_the_rigidly_moved_splat():
    """Posing on the moved mesh and rendering from the camera == rendering the first pose's splat with the camera
    moved by the same transform (where the answer is known); and the tiled render equals the per-pixel reference."""
    av, verts = _box_avatar()
    T = _rigid()
    moved = render_scene([(pose(av, verts @ T[:3, :3].T + T[:3, 3]), np.eye(4))], K, SIZE, "torch")
    known = render_scene([(pose(av, verts), T)], K, SIZE, "torch")
    assert moved[..., 3].astype(bool).mean() > 0.2  # the box fills a good part of the image
    assert np.abs(moved.astype(int) - known.astype(int)).max() <= 2
    unmoved = render_scene([(pose(av, verts), np.eye(4))], K, SIZE, "torch")
    assert np.abs(moved.astype(int) - unmoved.astype(int)).mean() > 5  # the motion shows
    g = pose(av, verts)
    cam = full_frame_camera(K, np.eye(4), *SIZE)
    args = (g.means, torch.exp(g.log_scales), g.quats, torch.sigmoid(g.logit_opacity), g.colors(cam), cam)
    with torch.no_grad():
        img, cover, _ = render(*args)
        ref, ref_cover = render_reference(*args)
    torch.testing.assert_close(img, ref, atol=1e-4, rtol=0)
    torch.testing.assert_close(cover, ref_cover, atol=1e-4, rtol=0)


def test_rotmat_to_quat_inverts_quat_to_rotmat():
    q = torch.randn(500, 4, generator=torch.Generator().manual_seed(0))
    q = q / q.norm(dim=1, keepdim=True)
    back = rotmat_to_quat(quat_to_rotmat(q))
    torch.testing.assert_close(back * torch.sign((back * q).sum(1, keepdim=True)), q, atol=1e-5, rtol=0)


def test_avatar_file_round_trips_and_a_bad_one_is_refused(tmp_path):
    av, verts = _box_avatar()
    write_avatar(av, tmp_path / "a.npz")
    back = read_avatar(tmp_path / "a.npz")
    assert torch.equal(back.face_id, av.face_id) and torch.equal(back.faces, av.faces)
    z = np.load(tmp_path / "a.npz")
    np.testing.assert_allclose(z["barycentric"].sum(1), 1, atol=1e-6)
    assert (z["barycentric"] >= -1e-6).all()
    T = _rigid()
    for v in (verts, verts @ T[:3, :3].T + T[:3, 3]):
        a, b = pose(av, v), pose(back, v)
        for f, x in a.tensors().items():
            torch.testing.assert_close(getattr(b, f), x, atol=2e-6, rtol=0)
    # the posed splat is a standard 3DGS PLY
    write_ply(pose(av, verts), tmp_path / "posed.ply")
    torch.testing.assert_close(read_ply(tmp_path / "posed.ply").means, pose(av, verts).means)
    np.savez(tmp_path / "bad.npz", **{**{k: z[k] for k in z.files}, "face_id": z["face_id"] + 100})
    with pytest.raises(InputError, match="bad.npz: faces, rest_vertices and face_id"):
        read_avatar(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match=r"junk.npz: not an avatar file \(an .npz is a zip archive"):
        read_avatar(tmp_path / "junk.npz")


@pytest.fixture(scope="module")
def human_seq(tmp_path_factory):
    return synth_sequence(tmp_path_factory.mktemp("human") / "h", frames=12, seed=1, size=(72, 96), target="human")


def _cfg(iterations):
    return ReconConfig(iterations=iterations, crop=32, hull_points=300, densify_from=10, densify_every=10,
                       rasterizer="torch")


def test_short_training_lowers_the_loss_and_is_repeatable(human_seq):
    seq = load_sequence(human_seq)
    gt = lambda t: np.dstack([seq.gt_target_rgb(t) * seq.gt_amodal(t)[..., None],
                              seq.gt_amodal(t) * 255]).astype(np.uint8)
    views, verts = avatar_views(gt, [0, 3, 6, 9], seq.camera.K, seq.body, 32)
    threads = torch.get_num_threads()
    try:  # the same avatar twice, and on one thread as on three: `hoi run` trains on all cores, a worker on one
        torch.set_num_threads(3)
        av, st = train_avatar(views, verts, seq.body.faces, _cfg(80), "t")
        b, _ = train_avatar(views, verts, seq.body.faces, _cfg(80), "t")
        torch.set_num_threads(1)
        c, _ = train_avatar(views, verts, seq.body.faces, _cfg(80), "t")
    finally:
        torch.set_num_threads(threads)
    assert st["final_loss"] < 0.8 * st["first_loss"] and st["gaussians"] != 300  # it learned; density control ran
    for f, x in av.local.tensors().items():
        assert torch.equal(x, getattr(b.local, f)) and torch.equal(x, getattr(c.local, f)), f
    assert torch.equal(av.face_id, b.face_id)


def _hoi(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "hoi.cli", *map(str, args)], capture_output=True, text=True, timeout=300)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def test_run_reconstruct_makes_an_avatar_and_render_reanimates_it(human_seq, tmp_path):
    cfg = tmp_path / "recon.json"
    cfg.write_text(json.dumps({"iterations": 20, "crop": 32, "hull_points": 200, "rasterizer": "torch",
                               "densify_from": 10, "densify_every": 10}))
    out = tmp_path / "out"
    _hoi("run", human_seq, "--out", out, "--quiet", "--threads", "--reconstruct", "--recon-config", cfg)
    for name in ("avatar.npz", "avatar.ply", "avatar.splat", "avatar.mp4", "reconstruction.json"):
        assert (out / name).stat().st_size > 0, name
    assert not (out / "object.ply").exists()
    rec = json.loads((out / "manifest.json").read_text())["reconstruction"]
    assert rec["kind"] == "avatar" and rec["reference"] == "ground truth" and rec["held_out"]["frames"] > 0

    # another pose sequence: the body of the clip played backwards and shifted; with the object moved by its poses
    body = load_body(human_seq / "body.npz")
    other = body.all_vertices()[::-1] + [0.1, 0, 0]
    np.savez(tmp_path / "other.npz", vertices=other, faces=body.faces)
    video = tmp_path / "reanimated.mp4"
    r = _hoi("render", out / "avatar.npz", "--body", tmp_path / "other.npz", "--camera", human_seq / "camera.json",
             "--out", video, "--quiet")
    assert "12 frames" in r.stdout and video.stat().st_size > 0
    import cv2

    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    cap.release()
    g = Gaussians.from_points(np.random.default_rng(0).normal(0, 0.1, (50, 3)), None, 1)
    write_ply(g, tmp_path / "object.ply")
    poses = [np.eye(4) + np.pad([[0, 0, 0, 0.2 * (t / 11 - 0.5)], [0, 0, 0, 0], [0, 0, 0, 2.5]], ((0, 1), (0, 0)))
             for t in range(12)]
    cam = json.loads((human_seq / "camera.json").read_text())
    (tmp_path / "object_poses.json").write_text(json.dumps({"K": cam["K"], "poses": [p.tolist() for p in poses]}))
    both = tmp_path / "both.mp4"
    r = _hoi("render", out / "avatar.npz", "--body", tmp_path / "other.npz", "--object", tmp_path / "object.ply",
             "--poses", tmp_path / "object_poses.json", "--out", both, "--quiet")
    assert "with the object" in r.stdout and both.stat().st_size > 0
    before = (tmp_path / "object.ply").read_bytes()  # --out naming the --object splat replaced it
    r = _hoi("render", out / "avatar.npz", "--body", tmp_path / "other.npz", "--object", tmp_path / "object.ply",
             "--poses", tmp_path / "object_poses.json", "--out", tmp_path / "object.ply", check=False)
    assert r.returncode == 2 and "--out names one of the files read" in r.stderr, r.stderr
    assert (tmp_path / "object.ply").read_bytes() == before
    _hoi("render", out / "avatar.npz", "--body", tmp_path / "other.npz", "--frame", 4, "--out", tmp_path / "p4.ply")
    np.testing.assert_allclose(read_ply(tmp_path / "p4.ply").means.numpy(),
                               pose(read_avatar(out / "avatar.npz"), other[4]).means.numpy(), atol=1e-5)

    # bad input: a clear error naming the file, exit status 2
    np.savez(tmp_path / "nan.npz", vertices=np.where(np.arange(12)[:, None, None] == 2, np.nan, other),
             faces=body.faces)
    r = _hoi("render", out / "avatar.npz", "--body", tmp_path / "nan.npz", "--camera", human_seq / "camera.json",
             "--out", tmp_path / "x.mp4", check=False)
    assert r.returncode == 2 and "nan.npz: 'vertices' holds NaN or infinity (frame 2)" in r.stderr
    tetra = np.broadcast_to(np.array([[0, 0, 3.0], [0.2, 0, 3], [0, 0.2, 3], [0, 0, 3.2]]), (3, 4, 3))
    np.savez(tmp_path / "tetra.npz", vertices=tetra, faces=np.array([[0, 1, 2], [0, 2, 3]]))
    r = _hoi("render", out / "avatar.npz", "--body", tmp_path / "tetra.npz", "--camera", human_seq / "camera.json",
             "--out", tmp_path / "x.mp4", check=False)
    assert r.returncode == 2 and "tetra.npz: its meshes (4 vertices, 2 faces) are not the avatar's topology" in r.stderr
    r = _hoi("render", out / "avatar.npz", "--body", tmp_path / "other.npz", "--object", tmp_path / "object.ply",
             "--poses", human_seq / "camera.json", "--out", tmp_path / "x.mp4", check=False)
    assert r.returncode == 0  # 12 identity poses for 12 meshes: fine
    r = _hoi("render", tmp_path / "object.ply", "--body", tmp_path / "other.npz", "--out", tmp_path / "x.mp4",
             check=False)
    assert r.returncode == 2 and "go with an avatar" in r.stderr


def test_a_person_without_a_body_gets_no_rigid_splat(tmp_path):
    """`hoi run --reconstruct` of a human target without body/: nothing is reconstructed (as in the service), since
    a rigid splat of a person cannot be right."""
    import json
    import shutil

    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(tmp_path / "h", frames=6, seed=0, size=(64, 80), target="human")
    (seq / "body.npz").unlink()
    shutil.rmtree(seq / "gt")
    meta = json.loads((seq / "meta.json").read_text())
    (seq / "meta.json").write_text(json.dumps({**meta, "kind": "human"}))
    r = _hoi("run", seq, "--out", tmp_path / "out", "--reconstruct", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "without body/: no 3D reconstruction" in r.stdout
    assert not (tmp_path / "out" / "object.ply").exists() and (tmp_path / "out" / "completed").is_dir()


def test_an_avatar_on_meshes_behind_the_camera_is_refused_before_training(human_seq):
    """body.npz with z negated (OpenGL's camera looks down -z): no Gaussian lands in a view, and torch refused the
    loss ("element 0 of tensors does not require grad") with a message that names no input."""
    seq = load_sequence(human_seq)
    gt = lambda t: np.dstack([seq.gt_target_rgb(t) * seq.gt_amodal(t)[..., None],
                              seq.gt_amodal(t) * 255]).astype(np.uint8)
    views, verts = avatar_views(gt, [0, 3, 6, 9], seq.camera.K, seq.body, 32)
    with pytest.raises(ValueError) as e:
        train_avatar(views, [v * [1, 1, -1] for v in verts], seq.body.faces, _cfg(5), "t", camera_file="h/camera.json",
                     body_file="h/body.npz")
    msg = str(e.value)
    assert msg.startswith("t: none of the 300 Gaussians that training starts from (on the meshes of h/body.npz) "
                          "lands in any of its 4 training views")
    assert "h/camera.json's camera" in msg and "z negated" in msg
