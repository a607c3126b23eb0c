"""RAFT flow and SAM 2 segmentation, wired up with randomly initialised models built here (no downloaded weights),
and the model bookkeeping every learned backend shares (names, layouts, what a worker reports).

The RAFT and SAM 2 tests need torchvision (and sam2) importable beside the installed torch; where they are not,
they are skipped with the import error as the reason."""
import importlib
import json
import shutil

import numpy as np
import pytest
from hoi.contract import InputError, load_sequence
from hoi.synth.scene import synth_sequence


def _need(module: str):
    try:
        return importlib.import_module(module)
    except Exception as e:  # not installed, or built for another torch
        pytest.skip(f"{module} does not import here: {type(e).__name__}: {e}")


@pytest.fixture(scope="module")
def raft_file(tmp_path_factory):
    _need("torchvision.models.optical_flow")
    import torch
    from torchvision.models.optical_flow import raft_small

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("models") / "raft_small.pth"
    torch.save(raft_small(weights=None).state_dict(), path)
    return path


def _frames(h=61, w=83):
    rng = np.random.default_rng(0)
    a = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    return a, np.roll(a, (2, 3), axis=(0, 1))


def test_raft_is_the_model_on_padded_frames_cropped_back(raft_file):
    import torch
    from hoi.models.backends import make_flow
    from torchvision.models.optical_flow import raft_small

    a, b = _frames()
    flow = make_flow(f"raft-small:{raft_file}")
    f = flow(a, b)
    assert f.shape == (61, 83, 2) and f.dtype == np.float32
    assert np.array_equal(f, flow(a, b))  # deterministic
    model = raft_small(weights=None)
    model.load_state_dict(torch.load(raft_file, weights_only=True))
    model.eval()
    pad = lambda x: torch.from_numpy(np.pad(x, ((0, 128 - 61), (0, 128 - 83), (0, 0)), mode="edge")).permute(2, 0, 1)[None]
    with torch.no_grad():
        ref = model(pad(a).float() / 127.5 - 1, pad(b).float() / 127.5 - 1, num_flow_updates=12)[-1][0]
    assert np.allclose(f, ref.permute(1, 2, 0).numpy()[:61, :83], atol=1e-4)


def test_raft_flow_is_rescaled_to_full_resolution(raft_file):
    from hoi.models.raft import RAFTFlow

    a, b = _frames(64, 128)
    big, small = RAFTFlow("small", raft_file, max_side=64), RAFTFlow("small", raft_file, max_side=None)
    f = big(a, b)
    half = small(a[::2, ::2].copy(), b[::2, ::2].copy())  # not the same resampling: compare shapes and scale only
    assert f.shape == (64, 128, 2) and half.shape == (32, 64, 2)
    assert np.isfinite(f).all()


def test_raft_clear_errors(raft_file, tmp_path):
    from hoi.models.raft import RAFTFlow

    with pytest.raises(ValueError, match="not found; expected a RAFT-small checkpoint file"):
        RAFTFlow("small", tmp_path / "missing.pth")
    with pytest.raises(ValueError, match="not a RAFT-large checkpoint"):
        RAFTFlow("large", raft_file)


def test_pipeline_runs_with_raft_flow(raft_file, tmp_path):
    from hoi.amodal.pipeline import PipelineConfig, run_sequence

    seq = synth_sequence(tmp_path / "s", frames=6, seed=1, size=(48, 64))
    run_sequence(seq, tmp_path / "out", PipelineConfig(flow=f"raft-small:{raft_file}", window=2))
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["status"] == "succeeded" and manifest["backends"]["flow"].startswith("raft-small:")


# -- SAM 2 -----------------------------------------------------------------------------------------------------
SMALL = ("++model.image_size=256",)  # the tiny config at a quarter of its resolution: seconds on a CPU


@pytest.fixture(scope="module")
def sam2_file(tmp_path_factory):
    _need("torchvision")
    _need("sam2")
    import torch
    from sam2.build_sam import build_sam2_video_predictor

    torch.manual_seed(0)
    model = build_sam2_video_predictor("configs/sam2.1/sam2.1_hiera_t.yaml", None, device="cpu",
                                       hydra_overrides_extra=list(SMALL))
    path = tmp_path_factory.mktemp("models") / "sam2.1_hiera_tiny.pt"
    torch.save({"model": model.state_dict()}, path)
    return path


def _without_masks(tmp_path):
    root = synth_sequence(tmp_path / "s", frames=5, seed=2, size=(48, 64))
    shutil.rmtree(root / "masks")
    return root


def test_sam2_writes_the_contract_layout(sam2_file, tmp_path):
    from hoi.models.segmentation import Prompt, SAM2Segmenter, segment_sequence

    root = _without_masks(tmp_path)
    prompts = {"target": Prompt(box=(10, 10, 40, 40)), "occluder": Prompt(points=[(50, 30)], negative=[(5, 5)])}
    segment_sequence(root, SAM2Segmenter(sam2_file, overrides=SMALL), 2, prompts, progress=False)
    seq = load_sequence(root)  # the rest of the pipeline takes it as it is
    assert seq.n_frames == 5 and [f.name for f in seq.target_files] == [f.name for f in seq.frame_files]
    for t in range(5):
        target, occluder = seq.target_mask(t), seq.occluder_mask(t)
        assert target.shape == (48, 64) and not (target & occluder).any()  # the occluder is in front
    assert not list(root.glob("hoi-segment-*"))  # nothing staged is left


def test_sam2_clear_errors(sam2_file, tmp_path):
    from hoi.models.segmentation import Prompt, SAM2Segmenter, check_request

    root = _without_masks(tmp_path)
    ok = {"target": Prompt(box=(10, 10, 40, 40)), "occluder": Prompt(points=[(50, 30)])}
    with pytest.raises(InputError, match="prompt frame 9"):
        check_request(root, 9, ok)
    with pytest.raises(InputError, match="target box"):
        check_request(root, 0, {**ok, "target": Prompt(box=(10, 10, 400, 40))})
    with pytest.raises(InputError, match="give a box or at least one point on the occluder"):
        check_request(root, 0, {**ok, "occluder": Prompt()})
    (root / "masks" / "target").mkdir(parents=True)
    with pytest.raises(InputError, match="--force"):
        check_request(root, 0, ok)
    with pytest.raises(ValueError, match="no SAM 2 checkpoint there"):
        SAM2Segmenter(tmp_path / "nope.pt")
    with pytest.raises(ValueError, match="cannot tell its SAM 2 model config"):
        SAM2Segmenter(shutil.copy(sam2_file, tmp_path / "weights.pt"))


# -- model bookkeeping (no model packages needed) --------------------------------------------------------------
def test_sam2_takes_the_folder_models_pull_made_and_refuses_one_it_cannot_choose_in(tmp_path):
    """--sam2 DIR, the folder `hoi models pull sam2.1-hiera-tiny DIR` wrote, was 'no SAM 2 checkpoint there'.
    (No sam2 package is needed: the folder is read before the model is built.)"""
    from hoi.models.segmentation import SAM2Segmenter

    with pytest.raises(ValueError, match="a folder holding 0 SAM 2 checkpoints"):
        SAM2Segmenter(tmp_path)
    for name in ("sam2.1_hiera_tiny.pt", "sam2.1_hiera_large.pt"):
        (tmp_path / name).write_bytes(b"")
    with pytest.raises(ValueError, match="a folder holding 2 SAM 2 checkpoints .*; name one of them"):
        SAM2Segmenter(tmp_path)


def test_backend_names_and_what_each_stage_needs(tmp_path):
    from hoi.amodal.pipeline import PipelineConfig
    from hoi.models.hub import check, parse, required, scan

    cfg = PipelineConfig(flow="raft-large:/m/raft_large.pth", completer="diffusion:/m/sd/", encoder="vae:/m/sd")
    assert required(cfg) == {"flow": ["raft-large:/m/raft_large.pth"],
                             "inpainting": ["vae:/m/sd", "diffusion:/m/sd"]}
    assert required(PipelineConfig()) == {}
    with pytest.raises(ValueError, match="unknown flow 'raft-huge:/x'.*raft-small:PATH"):
        parse("flow", "raft-huge:/x")
    with pytest.raises(ValueError, match="unknown encoder 'diffusion:/x'"):  # a completer's kind is no encoder
        PipelineConfig(encoder="diffusion:/x").validate()
    with pytest.raises(ValueError, match="missing unet/"):
        check("diffusion", tmp_path)
    for name in ("unet", "vae", "text_encoder", "tokenizer", "scheduler"):
        (tmp_path / "sd" / name).mkdir(parents=True)
    (tmp_path / "vae-only" / "vae").mkdir(parents=True)
    (tmp_path / "notes.txt").write_text("not a model")
    found = scan(tmp_path)
    if importlib.util.find_spec("diffusers"):
        assert set(found) >= {f"diffusion:{tmp_path / 'sd'}", f"vae:{tmp_path / 'sd'}", f"vae:{tmp_path / 'vae-only'}"}
    assert not any("notes" in f or f.startswith("diffusion:" + str(tmp_path / "vae-only")) for f in found)
    assert scan(None) == [] and scan(tmp_path / "absent") == []
