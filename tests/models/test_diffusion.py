"""The diffusion backends, wired up with tiny random models built here (no downloaded weights), as diffusers' own
tests do: this checks the wiring, not the quality. Skipped, with the reason, where diffusers is not installed."""
import json

import numpy as np
import pytest

diffusers = pytest.importorskip("diffusers", reason="diffusers is not installed (pip install 'hoi-amodal[diffusion]')")
pytest.importorskip("transformers", reason="transformers is not installed (pip install 'hoi-amodal[diffusion]')")

import torch  # noqa: E402
from hoi.amodal.completion import CompletionRequest  # noqa: E402


@pytest.fixture(scope="module")
def tiny_sd(tmp_path_factory):
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    root = tmp_path_factory.mktemp("tiny-sd")
    torch.manual_seed(0)
    UNet2DConditionModel(block_out_channels=(8, 16), layers_per_block=1, sample_size=8, in_channels=9,
                         out_channels=4, down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
                         up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"), cross_attention_dim=16,
                         norm_num_groups=4, attention_head_dim=4).save_pretrained(root / "unet")
    AutoencoderKL(block_out_channels=(4, 4, 4, 4), in_channels=3, out_channels=3, latent_channels=4,
                  down_block_types=["DownEncoderBlock2D"] * 4, up_block_types=["UpDecoderBlock2D"] * 4,
                  norm_num_groups=2, sample_size=32).save_pretrained(root / "vae")
    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, "!": 2}
    for c in letters:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    tok = root / "tokenizer"
    tok.mkdir()
    (tok / "vocab.json").write_text(json.dumps(vocab))
    (tok / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(tok / "vocab.json"), str(tok / "merges.txt"), model_max_length=16).save_pretrained(tok)
    CLIPTextModel(CLIPTextConfig(vocab_size=len(vocab), hidden_size=16, intermediate_size=32, num_attention_heads=2,
                                 num_hidden_layers=1, max_position_embeddings=16, bos_token_id=0, eos_token_id=1,
                                 pad_token_id=1)).save_pretrained(root / "text_encoder")
    DDIMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False,
                  set_alpha_to_one=False).save_pretrained(root / "scheduler")
    return root


def _request(h=29, w=37, seed=5, shift=0):
    rng = np.random.default_rng(seed + shift)
    frame = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    union = np.zeros((h, w), bool)
    union[4:25, 5:33] = True
    occl = np.zeros((h, w), bool)
    occl[10:20, 12:26] = True
    fused = np.zeros((h, w, 4), np.float32)
    fused[union] = rng.normal(size=(int(union.sum()), 4))
    return CompletionRequest(frame=frame, occludee=frame * union[..., None], occlusion_mask=occl,
                             occluder_mask=occl, union_mask=union, fused=fused, fused_valid=occl, prompt="a box",
                             seed=seed)


def test_vae_encoder_latent_grid_and_padding(tiny_sd):
    from hoi.models.diffusion import VAEEncoder

    enc = VAEEncoder(tiny_sd)
    rgb = np.random.default_rng(0).integers(0, 255, (29, 37, 3), dtype=np.uint8)
    cells = enc.latent(rgb)
    assert cells.shape == (4, 5, 4)  # ceil(29/8) x ceil(37/8), 4 channels
    z = enc.encode(rgb)  # at image resolution, each pixel carrying its cell's latent
    assert z.shape == (29, 37, 4)
    np.testing.assert_array_equal(z[8:16, 16:24], np.broadcast_to(cells[1, 2], (8, 8, 4)))
    np.testing.assert_array_equal(z[24:, 32:], np.broadcast_to(cells[3, 4], (5, 5, 4)))  # the padded corner cell
    assert enc.decode(z).shape == (29, 37, 3)  # padded and cropped back


def test_starts_from_the_fused_latent_at_step_s_and_changes_only_the_hole(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter, _to_latent_grid, pad8

    comp = DiffusionCompleter(tiny_sd, steps=10, start=4, end=6)
    # a region whose long side is the working size (512): SD runs on it as it is, so the initial latent is the fused
    # latent itself
    req = _request(384, 512)
    # fused as the pipeline makes it with E = the VAE: a latent per 8x8 cell, times the union mask at pixel resolution
    cells = np.random.default_rng(3).normal(size=(48, 64, 4)).astype(np.float32)
    req.fused = np.repeat(np.repeat(cells, 8, 0), 8, 1) * req.union_mask[..., None]
    out = comp(req)
    assert out.shape == req.frame.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[~req.occlusion_mask], req.occludee[~req.occlusion_mask])
    assert (out[req.occlusion_mask] != req.occludee[req.occlusion_mask]).any()
    # the initial latent is z_fused x M^_union noised to timestep s, with the frame's seed; M^_union is the union
    # mask downsampled to the latent grid and kept as it is (the union covers part of some cells), not binarised
    u = _to_latent_grid(pad8(req.union_mask.astype(np.float32), False)[..., None])
    assert ((u > 0) & (u <= 0.5)).any()  # cells that a binarised mask would drop
    z = torch.from_numpy(cells * u).permute(2, 0, 1)
    noise = torch.randn(z.shape, generator=torch.Generator().manual_seed(req.seed))
    comp.scheduler.set_timesteps(10)
    expected = comp.scheduler.add_noise(z[None], noise[None], comp.scheduler.timesteps[4:5])
    torch.testing.assert_close(comp.initial_latents, expected)


def _spy_unet(comp):
    """The inputs the UNet is called with, recorded as it runs."""
    seen = []
    comp.unet.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach().clone()))
    return seen


def test_masked_image_condition_has_the_hole_at_zero(tiny_sd, monkeypatch):
    """As SD inpainting was trained (and diffusers' pipeline feeds it): the masked image is the image normalised to
    [-1, 1] times the keep-mask, so the hole is 0, not black (-1)."""
    from hoi.models.diffusion import DiffusionCompleter

    comp = DiffusionCompleter(tiny_sd, steps=10, start=4, end=5)
    encoded, encode = [], comp.vae.encode
    monkeypatch.setattr(comp.vae, "encode", lambda x: encoded.append(x.detach().clone()) or encode(x))
    unet_inputs = _spy_unet(comp)
    req = _request(384, 512)  # the working size: no resampling
    comp(req)
    x = torch.from_numpy(req.occludee).permute(2, 0, 1).float() / 127.5 - 1
    expected = x * torch.from_numpy(~req.occlusion_mask)
    assert (expected[:, torch.from_numpy(req.occlusion_mask)] == 0).all()
    masked = [img for img in encoded if img.shape[1:] == (3, 384, 512) and torch.equal(img[0], expected)]
    assert masked, "the VAE never encoded the image x keep-mask with the hole at 0"
    lat = encode(masked[0]).latent_dist.mean * comp.sf
    torch.testing.assert_close(unet_inputs[0][:1, 5:9], lat)  # and that latent is the UNet's masked-image input


def test_the_unet_runs_at_the_working_size_and_the_result_is_mapped_back(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter

    req = _request()  # 29 x 37
    # default: 512 on the long side, aspect kept (29 x 37 -> 401 x 512), padded to multiples of 8 (408 x 512)
    for working, latent in ((512, (51, 64)), (64, (7, 8)), (None, (4, 5))):  # 64: 50 x 64 -> 56 x 64; None: as is
        comp = DiffusionCompleter(tiny_sd, steps=10, start=4, end=6, **({} if working == 512 else
                                                                        {"working_size": working}))
        seen = _spy_unet(comp)
        out = comp(req)
        assert seen and all(tuple(s.shape[2:]) == latent for s in seen), (working, seen[0].shape)
        assert tuple(comp.initial_latents.shape[2:]) == latent
        assert out.shape == req.frame.shape  # back at the region's size, only the hole changed
        np.testing.assert_array_equal(out[~req.occlusion_mask], req.occludee[~req.occlusion_mask])
        assert (out[req.occlusion_mask] != req.occludee[req.occlusion_mask]).any()


def test_latent_round_trip_is_the_identity_at_an_odd_roi_origin(tiny_sd, tiny_seq):
    """With the VAE as E, the pipeline puts the ROI on the latent's 8-pixel grid and the features a latent cell
    gets back are that cell's latent: exactly, where the motion is the identity, and bilinearly interpolated on the
    latent grid where it is a translation."""
    from hoi.amodal.btf_warping import PairMotion, warp_support
    from hoi.amodal.pipeline import PipelineConfig, identify_frames
    from hoi.contract import load_sequence
    from hoi.models.diffusion import VAEEncoder, _to_latent_grid, pad8

    seq, t = load_sequence(tiny_seq), 7
    rois = {}
    for enc_name in ("identity", f"vae:{tiny_sd}"):
        identify_frames(seq, PipelineConfig(encoder=enc_name, roi_margin=3), range(t, t + 1),
                        lambda m: rois.__setitem__(enc_name, m.roi))
    assert rois["identity"] == (22, 74, 13, 119)  # the ROI of the default path, at an odd origin, is untouched
    roi = rois[f"vae:{tiny_sd}"]
    assert roi == (16, 80, 8, 120)  # snapped outwards to the latent grid
    enc = VAEEncoder(tiny_sd)
    rgb = seq.frame(t)
    with torch.no_grad():
        x = torch.from_numpy(pad8(rgb, True)).permute(2, 0, 1)[None].float() / 127.5 - 1
        lat = (enc.vae.encode(x).latent_dist.mean[0] * enc.sf).permute(1, 2, 0).numpy()  # [12, 16, 4]
    cells = lat[roi[0] // 8:roi[1] // 8, roi[2] // 8:roi[3] // 8]
    H, W = rgb.shape[:2]
    eye, shift = PairMotion.parametric(np.eye(3), (H, W)), np.eye(3)
    shift[:2, 2] = 3, 1  # the target moves 3 px right, 1 px down from t to t + 1
    fwd, bwd = {t - 1: eye, t: PairMotion.parametric(shift, (H, W))}, {t - 1: eye, t: eye}
    ones = {k: np.ones((H, W), np.float32) for k in (t - 1, t, t + 1)}
    sup = warp_support(t, [t - 1, t + 1], roi, (H, W), fwd, bwd, {k: enc.encode(rgb) for k in ones}, ones,
                       {k: 0 * v for k, v in ones.items()})
    round_trip = _to_latent_grid(pad8(sup.features[0], True))  # tau = t - 1: identity motion
    np.testing.assert_allclose(round_trip, cells, atol=1e-5)
    moved = _to_latent_grid(pad8(sup.features[1], True))[:-1, :-1]  # tau = t + 1; the last row, column: neighbours
    i0, j0 = roi[0] // 8, roi[2] // 8
    a, b = lat[i0:i0 + moved.shape[0]], lat[i0 + 1:i0 + 1 + moved.shape[0]]
    rows = 7 / 8 * a + 1 / 8 * b  # bilinear on the latent grid at (i + 1/8, j + 3/8)
    expected = 5 / 8 * rows[:, j0:j0 + moved.shape[1]] + 3 / 8 * rows[:, j0 + 1:j0 + 1 + moved.shape[1]]
    np.testing.assert_allclose(moved, expected, atol=1e-5)


def test_first_step_is_pure_noise(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter

    comp = DiffusionCompleter(tiny_sd, steps=10, start=0, end=2)
    req = _request()
    comp(req)
    noise = torch.randn(comp.initial_latents.shape[1:], generator=torch.Generator().manual_seed(req.seed))
    torch.testing.assert_close(comp.initial_latents[0], noise * comp.scheduler.init_noise_sigma)


def test_seeds_and_batches(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter

    comp = DiffusionCompleter(tiny_sd, steps=10, start=5, end=8, working_size=64)
    a, b = _request(seed=1), _request(seed=2, shift=7)
    np.testing.assert_array_equal(comp(a), comp(a))
    assert (comp(a) != comp(_request(seed=9))).any()
    one_by_one = [comp(a), comp(b)]
    batched = comp.batch([a, b])
    for x, y in zip(batched, one_by_one):
        assert np.abs(x.astype(int) - y.astype(int)).max() <= 1  # batched float32 arithmetic, rounded to 8 bits


def test_clear_errors(tiny_sd, tmp_path):
    from hoi.models.diffusion import DiffusionCompleter

    with pytest.raises(ValueError, match="not a diffusers model directory"):
        DiffusionCompleter(tmp_path)
    with pytest.raises(ValueError, match="start < end"):
        DiffusionCompleter(tiny_sd, steps=10, start=8, end=4)


def test_pipeline_runs_with_the_vae_and_the_diffusion_completer(tiny_sd, tiny_seq, monkeypatch):
    from hoi.amodal.pipeline import PipelineConfig, complete_frames
    from hoi.contract import load_sequence
    from hoi.models import hub
    from hoi.models.backends import make_encoder
    from hoi.models.diffusion import DiffusionCompleter

    seq = load_sequence(tiny_seq)
    out = []
    cfg = PipelineConfig(encoder=f"vae:{tiny_sd}", completer=f"diffusion:{tiny_sd}")
    # the completer this process loads for that name, at a small working size (512 takes minutes with tiny models)
    monkeypatch.setitem(hub._LOADED, cfg.completer, DiffusionCompleter(tiny_sd, make_encoder(cfg.encoder),
                                                                       working_size=64))
    complete_frames(seq, cfg, core=range(7, 9), on_frame=out.append)
    for r in out:
        keep = r.amodal & ~r.occlusion
        np.testing.assert_array_equal(r.completed[..., :3][keep], seq.frame(r.t)[keep])


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory, tiny_sd):
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    root = tmp_path_factory.mktemp("tiny-clip")
    torch.manual_seed(0)
    cfg = CLIPConfig(text_config={"vocab_size": 56, "hidden_size": 16, "intermediate_size": 32,
                                  "num_attention_heads": 2, "num_hidden_layers": 1, "max_position_embeddings": 16,
                                  "bos_token_id": 0, "eos_token_id": 1, "pad_token_id": 1},
                     vision_config={"image_size": 32, "patch_size": 8, "hidden_size": 16, "intermediate_size": 32,
                                    "num_attention_heads": 2, "num_hidden_layers": 1},
                     projection_dim=8)
    CLIPModel(cfg).save_pretrained(root)
    CLIPTokenizer.from_pretrained(tiny_sd / "tokenizer").save_pretrained(root)
    return root


def test_clip_scores(tiny_clip):
    from hoi.models.clip import ClipScorer

    scorer = ClipScorer(tiny_clip)
    rng = np.random.default_rng(0)
    a = np.zeros((40, 50, 4), np.uint8)
    a[5:30, 10:40] = np.dstack([rng.integers(0, 255, (25, 30, 3)), np.full((25, 30), 255)])
    b = a.copy()
    b[5:30, 10:40, :3] = 255 - b[5:30, 10:40, :3]
    same = scorer.scores([a, a, a], "a box")
    assert same["tc_score"] == pytest.approx(1.0, abs=1e-5) and 0 <= same["clip_score"] <= 100
    assert scorer.scores([a, b, a], "a box")["tc_score"] < 1 - 1e-4
    shifted = np.zeros((60, 70, 4), np.uint8)
    shifted[20:45, 30:60] = a[5:30, 10:40]  # the same target elsewhere in the frame: the tight box makes it equal
    assert scorer.scores([a, shifted], "a box")["tc_score"] == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="not a CLIP model directory"):
        ClipScorer(tiny_clip / "nope")


def test_bench_amodal_gains_clip_columns(tiny_clip, tiny_seq, monkeypatch):
    from hoi.eval.amodal import bench_amodal, format_table

    monkeypatch.setenv("HOI_CLIP_MODEL", str(tiny_clip))
    r = bench_amodal([tiny_seq], rows={"ours": {}}, progress=False)
    assert "clip_score" in r["rows"]["ours"] and "CLIP score" in format_table(r)


def test_models_pull_fails_clearly_offline(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "models", "pull", "sd-inpainting", str(tmp_path / "m")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "cannot fetch sd-inpainting" in r.stderr and "Offline?" in r.stderr
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "models", "pull", "nope", str(tmp_path / "m")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "unknown model 'nope'" in r.stderr


def test_model_directories_are_checked_without_loading(tiny_sd, tmp_path):
    from hoi.amodal.pipeline import PipelineConfig
    from hoi.models.hub import check

    check("diffusion", tiny_sd), check("vae", tiny_sd)
    with pytest.raises(ValueError, match="missing unet/"):
        check("diffusion", tmp_path)
    with pytest.raises(ValueError, match="unknown completer"):
        PipelineConfig(completer="magic").validate()
