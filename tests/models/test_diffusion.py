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
    z = enc.encode(np.zeros((29, 37, 3), np.uint8))
    assert z.shape == (4, 5, 4) and enc.scale == 1 / 8  # ceil(29/8) x ceil(37/8), 4 channels
    assert enc.decode(np.zeros((29, 37, 4), np.float32)).shape == (29, 37, 3)  # padded and cropped back


def test_starts_from_the_fused_latent_at_step_s_and_changes_only_the_hole(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter, _to_latent_grid, pad8

    comp = DiffusionCompleter(tiny_sd, steps=10, start=4, end=6)
    req = _request()
    out = comp(req)
    assert out.shape == req.frame.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[~req.occlusion_mask], req.occludee[~req.occlusion_mask])
    assert (out[req.occlusion_mask] != req.occludee[req.occlusion_mask]).any()
    # the initial latent is the fused latent (x the downsampled union) noised to timestep s, with the frame's seed
    z = torch.from_numpy(_to_latent_grid(pad8(req.fused, True))).permute(2, 0, 1)
    u = torch.from_numpy(_to_latent_grid(pad8(req.union_mask.astype(np.float32), False)[..., None]) > 0.5)
    noise = torch.randn(z.shape, generator=torch.Generator().manual_seed(req.seed))
    comp.scheduler.set_timesteps(10)
    expected = comp.scheduler.add_noise((z * u.permute(2, 0, 1))[None], noise[None], comp.scheduler.timesteps[4:5])
    torch.testing.assert_close(comp.initial_latents, expected)


def test_first_step_is_pure_noise(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter

    comp = DiffusionCompleter(tiny_sd, steps=10, start=0, end=2)
    req = _request()
    comp(req)
    noise = torch.randn(comp.initial_latents.shape[1:], generator=torch.Generator().manual_seed(req.seed))
    torch.testing.assert_close(comp.initial_latents[0], noise * comp.scheduler.init_noise_sigma)


def test_seeds_and_batches(tiny_sd):
    from hoi.models.diffusion import DiffusionCompleter

    comp = DiffusionCompleter(tiny_sd, steps=10, start=5, end=8)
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


def test_pipeline_runs_with_the_vae_and_the_diffusion_completer(tiny_sd, tiny_seq):
    from hoi.amodal.pipeline import PipelineConfig, complete_frames
    from hoi.contract import load_sequence

    seq = load_sequence(tiny_seq)
    out = []
    cfg = PipelineConfig(encoder=f"vae:{tiny_sd}", completer=f"diffusion:{tiny_sd}")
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
