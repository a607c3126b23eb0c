import numpy as np
import pytest
import torch
from hoi.splat.files import read_ply, read_splat, write_ply, write_splat
from hoi.splat.gaussians import Gaussians
from hoi.splat.rasterizer import Camera, render
from hoi.splat.reconstruction import render_view


def _splat(degree=2, n=50):
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(n, 3, generator=g) - 0.5).numpy() * 0.5
    s = Gaussians.from_points(pts, np.random.default_rng(0).uniform(0.1, 0.9, (n, 3)), degree, opacity=0.6)
    return s.replace(quats=torch.randn(n, 4, generator=g), sh_rest=torch.randn(s.sh_rest.shape, generator=g) * 0.1)


def _cam():
    pose = torch.eye(4)
    pose[2, 3] = 2.0
    return Camera(torch.tensor([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]]), pose, 64, 64)


def test_ply_round_trip_renders_the_same_image(tmp_path):
    g = _splat()
    write_ply(g, tmp_path / "a.ply")
    back = read_ply(tmp_path / "a.ply")
    assert back.degree == 2 and len(back) == len(g)
    for k, v in g.tensors().items():
        torch.testing.assert_close(getattr(back, k), v)
    np.testing.assert_array_equal(render_view(back, _cam(), "torch"), render_view(g, _cam(), "torch"))
    header = (tmp_path / "a.ply").read_bytes()[:2000].split(b"end_header")[0].decode()
    for p in ("property float f_dc_0", "property float f_rest_23", "property float opacity",
              "property float scale_2", "property float rot_3", "property float nx"):
        assert p in header


def test_splat_round_trip_is_the_degree_0_image_up_to_8_bits(tmp_path):
    g = _splat()
    write_splat(g, tmp_path / "a.splat")
    assert (tmp_path / "a.splat").stat().st_size == 32 * len(g)
    back = read_splat(tmp_path / "a.splat")
    cam = _cam()
    ref, _, _ = render(g.means, torch.exp(g.log_scales), g.quats, torch.sigmoid(g.logit_opacity), g.colors(cam, 0), cam)
    img, _, _ = render(back.means, torch.exp(back.log_scales), back.quats, torch.sigmoid(back.logit_opacity),
                       back.colors(cam), cam)
    assert (img - ref).abs().max() < 0.03 and (img - ref).abs().mean() < 0.004


def test_bad_files_are_named(tmp_path):
    (tmp_path / "x.ply").write_bytes(b"not a ply")
    with pytest.raises(ValueError, match="x.ply: not a PLY"):
        read_ply(tmp_path / "x.ply")
    (tmp_path / "x.splat").write_bytes(b"\0" * 33)
    with pytest.raises(ValueError, match="33 bytes"):
        read_splat(tmp_path / "x.splat")
