import hashlib
import json

import numpy as np
import pytest

from hoi.contract import frame_name, load_sequence
from hoi.metrics import SequenceScorer
from hoi.pipeline import PipelineConfig, complete_frames, run_sequence


def _digest(results):
    h = hashlib.sha256()
    for r in results:
        for a in (r.completed, r.amodal, r.occlusion):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _run(seq, core=None, **cfg):
    out = []
    complete_frames(seq, PipelineConfig(**cfg), core=core, on_frame=out.append)
    return out


def test_output_does_not_depend_on_chunking(tiny_seq):
    seq = load_sequence(tiny_seq)
    whole = _run(seq)
    for chunk in (4, 5):
        parts = []
        for a in range(0, seq.n_frames, chunk):
            parts += _run(seq, core=range(a, min(a + chunk, seq.n_frames)))
        assert [r.t for r in parts] == list(range(seq.n_frames))
        assert _digest(parts) == _digest(whole)


def test_rerun_is_byte_identical(tiny_seq, tmp_path):
    run_sequence(tiny_seq, tmp_path / "a")
    run_sequence(tiny_seq, tmp_path / "b")
    for t in range(16):
        for sub in ("completed", "masks/amodal", "masks/occlusion"):
            assert (tmp_path / "a" / sub / frame_name(t)).read_bytes() == (tmp_path / "b" / sub / frame_name(t)).read_bytes()
    m = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert m["status"] == "succeeded" and m["frames"] == 16 and "btf_warping" in m["stage_seconds"]
    assert (tmp_path / "a" / "completed.mp4").stat().st_size > 0


def test_alpha_is_the_amodal_mask_and_visible_pixels_are_kept(tiny_seq):
    seq = load_sequence(tiny_seq)
    for r in _run(seq, core=range(6, 9)):
        np.testing.assert_array_equal(r.completed[..., 3] > 0, r.amodal)
        keep = r.amodal & ~r.occlusion
        np.testing.assert_array_equal(r.completed[..., :3][keep], seq.frame(r.t)[keep])
        assert not (r.occlusion & ~r.amodal).any()


def _score(seq, **cfg):
    sc = SequenceScorer(seq)
    complete_frames(seq, PipelineConfig(**cfg), on_frame=lambda r: sc.add(r.t, r.completed))
    return sc.result()


def test_temporal_completion_beats_per_frame_inpainting_on_ground_truth(tiny_seq):
    seq = load_sequence(tiny_seq)
    ours, spatial = _score(seq), _score(seq, completer="spatial")
    assert ours["iou"] > 90
    assert ours["psnr_hidden"] > spatial["psnr_hidden"] + 1.0
    assert ours["warp_err"] < spatial["warp_err"]


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="'attention'"):
        PipelineConfig(attention="softmax").validate()
    with pytest.raises(ValueError, match="unknown config field"):
        PipelineConfig.from_dict({"windw": 3})
    with pytest.raises(ValueError, match="'window'"):
        PipelineConfig(window=0).validate()
