import pytest
import torch
from hoi.splat.rasterizer import Camera, make_rasterizer, render, render_reference


def _scene(n=6, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([0.6, 0.6, 0.4], dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.06 + 0.05
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.5 + 0.3
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    K = torch.tensor([[40.0, 0, 11.5], [0, 40.0, 9.5], [0, 0, 1]], dtype=dtype)
    pose = torch.eye(4, dtype=dtype)
    pose[2, 3] = 2.0
    return [means, scales, quats, opac, colors], Camera(K, pose, 20, 24)


def test_tiles_equal_the_per_pixel_definition():
    params, cam = _scene(n=40, seed=1, dtype=torch.float32)
    img, cover, _ = render(*params, cam)
    ref, ref_cover = render_reference(*params, cam)
    assert cover.max() > 0.5  # the scene is really in view
    torch.testing.assert_close(img, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(cover, ref_cover, atol=1e-5, rtol=0)


def test_tiny_memory_budget_gives_the_same_image():
    params, cam = _scene(n=40, seed=2, dtype=torch.float32)
    a, _, _ = render(*params, cam, memory_mb=256)
    b, _, _ = render(*params, cam, memory_mb=0.01)  # one tile per batch
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_gradients_match_finite_differences():
    params, cam = _scene(n=5, seed=4)
    for p in params:
        p.requires_grad_(True)
    weights = torch.rand(cam.height, cam.width, 4, generator=torch.Generator().manual_seed(9), dtype=torch.float64)

    def loss(*ps):
        img, cover, _ = render(*ps, cam)
        return (torch.cat([img, cover[..., None]], -1) * weights).sum()

    # the method's clamps (3-sigma cut, alpha < 1/255 dropped, alpha <= 0.99) are steps, where the image is not
    # differentiable; the scene is one where no central difference of 1e-6 straddles one (seed 3 has a pixel
    # within 1e-6 of the 1/255 cut, and fails as it should)
    assert torch.autograd.gradcheck(loss, params, eps=1e-6, atol=1e-5, rtol=1e-3)


def test_gradients_come_out_the_same_over_several_threads():
    # a Gaussian in many tiles is gathered many times; indexing's backward added those gradients from several
    # threads in whatever order they came, so two backward passes over the same scene differed in the last digits
    # and a splat trained twice came out different
    params, _ = _scene(n=1500, seed=5, dtype=torch.float32)
    params[1] = params[1] * 0.6
    K = torch.tensor([[120.0, 0, 47.5], [0, 120.0, 47.5], [0, 0, 1]])
    pose = torch.eye(4)
    pose[2, 3] = 2.0
    cam = Camera(K, pose, 96, 96)
    weights = torch.rand(96, 96, 3, generator=torch.Generator().manual_seed(3))
    threads = torch.get_num_threads()
    try:
        grads = set()
        for n in (4, 4, 4, 4, 4, 1):  # and on one thread the same
            torch.set_num_threads(n)
            ps = [p.clone().requires_grad_(True) for p in params]
            img, _, _ = render(*ps, cam)
            (img * weights).sum().backward()
            grads.add(b"".join(p.grad.numpy().tobytes() for p in ps))
    finally:
        torch.set_num_threads(threads)
    assert len(grads) == 1


def test_background_and_empty_view():
    params, cam = _scene(n=3)
    behind = cam.pose.clone()
    behind[2, 3] = -5.0  # everything behind the camera
    img, cover, proj = render(*params, Camera(cam.K, behind, cam.height, cam.width),
                              background=torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64))
    assert len(proj.index) == 0 and cover.abs().max() == 0
    assert torch.allclose(img[3, 4], torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64))


def test_rasterizer_choice():
    name, _ = make_rasterizer("torch")
    assert name == "torch"
    with pytest.raises(ValueError, match="unknown rasterizer"):
        make_rasterizer("optix")
