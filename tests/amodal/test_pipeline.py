import json

import numpy as np
import pytest
from hoi.amodal.pipeline import PipelineConfig, complete_frames, run_sequence
from hoi.contract import frame_name, load_sequence
from hoi.eval.metrics import SequenceScorer


def _run(seq, core=None, **cfg):
    out = []
    complete_frames(seq, PipelineConfig(**cfg), core=core, on_frame=out.append)
    return out


def test_output_does_not_depend_on_chunking(tiny_seq, digest):
    seq = load_sequence(tiny_seq)
    whole = _run(seq)
    for chunk in (4, 5):
        parts = []
        for a in range(0, seq.n_frames, chunk):
            parts += _run(seq, core=range(a, min(a + chunk, seq.n_frames)))
        assert [r.t for r in parts] == list(range(seq.n_frames))
        assert digest(parts) == digest(whole)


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
    # past a bound a run only grows slow: a window of 10^9 hung listing its neighbours
    with pytest.raises(ValueError, match="'window' = 1000000000; expected an integer from 1 to 64"):
        PipelineConfig(window=10**9).validate()
    with pytest.raises(ValueError, match="'occluder_dilation' = 5000; expected an integer from 0 to 64"):
        PipelineConfig(occluder_dilation=5000).validate()


def test_staged_run_with_stored_motions_and_masks_equals_in_process(tiny_seq, digest):
    """What the chunked service does: flow stage -> packed motions, memory stage -> the clip's shape memory, masking
    stage -> masks, then completion."""
    import io

    import cv2
    from hoi.amodal.btf_warping import pack_motions, unpack_motions
    from hoi.amodal.pipeline import clip_memory, identify_frames, pair_motions
    from hoi.amodal.shape_memory import ShapeMemory
    from hoi.contract import encode_png

    seq = load_sequence(tiny_seq)
    cfg = PipelineConfig()
    stored, masks, handed = {}, {}, []
    for a in range(0, seq.n_frames - 1, 6):  # flow chunks of 6 pairs, each handing on one set of arrays
        chunk = {}
        pair_motions(seq, cfg, range(a, min(a + 6, seq.n_frames - 1)), lambda k, f, b: chunk.__setitem__(k, (f, b)))
        handed.append(pack_motions(chunk))
    for arrays in handed:
        stored.update(unpack_motions(arrays))
    assert sorted(stored) == list(range(seq.n_frames - 1))

    def motions(k):
        return stored[k]

    buf = io.BytesIO()  # the memory travels as one npz
    np.savez(buf, **clip_memory(seq, cfg, motions).pack())
    memory = ShapeMemory.unpack(dict(np.load(io.BytesIO(buf.getvalue()))))

    def keep(m):  # masks travel as PNG
        dec = lambda a: cv2.imdecode(np.frombuffer(encode_png(a), np.uint8), cv2.IMREAD_UNCHANGED) > 0
        masks[m.t] = type(m)(m.t, m.roi, dec(m.amodal), dec(m.occlusion))

    staged = []
    for a in range(0, seq.n_frames, 5):
        core = range(a, min(a + 5, seq.n_frames))
        identify_frames(seq, cfg, core, keep, motions=motions, memory=memory)
        complete_frames(seq, cfg, core=core, on_frame=staged.append, motions=motions, masks=masks.__getitem__,
                        memory=memory)
    # parametric pairs travel as 3x3 matrices alone
    assert all(set(a) == {"pairs", "H", "cameras", "body", "size"} and not a["body"].any() for a in handed)
    assert digest(staged) == digest(_run(seq))


def test_the_flow_and_masking_stages_never_encode(tiny_seq, monkeypatch):
    """Only completion needs z = E(I): a flow or masking worker with a VAE encoder configured must not run it."""
    from hoi.amodal import encoders
    from hoi.amodal.pipeline import identify_frames, pair_motions

    seq = load_sequence(tiny_seq)
    cfg = PipelineConfig(projection="temporal")
    calls = []
    real = encoders.IdentityEncoder.encode
    monkeypatch.setattr(encoders.IdentityEncoder, "encode", lambda self, rgb: calls.append(1) or real(self, rgb))
    stored = {}
    pair_motions(seq, cfg, range(seq.n_frames - 1), lambda k, f, b: stored.__setitem__(k, (f, b)))
    identify_frames(seq, cfg, range(seq.n_frames), lambda m: None, motions=stored.__getitem__)
    assert calls == []
    complete_frames(seq, cfg, core=range(2), motions=stored.__getitem__)
    assert calls  # completion does encode


def test_a_human_targets_body_is_its_projected_full_shape(tmp_path):
    """body/ (an estimator's meshes) gives the hidden part of the person its shape, as points/ do for an object: the
    amodal mask covers more of what the box hides than the temporal estimate from the masks alone, carried by the
    rigid layer (the body not used at all)."""
    from hoi.synth.scene import synth_sequence

    seq = load_sequence(synth_sequence(tmp_path / "h", frames=10, seed=0, size=(96, 128), target="human"))
    assert seq.body is not None

    def coverage(**cfg):
        hidden = got = 0
        for r in _run(seq, **cfg):
            h = seq.gt_amodal(r.t) & ~seq.target_mask(r.t)
            hidden, got = hidden + h.sum(), got + (h & r.amodal).sum()
        return got / hidden

    with_body, without = coverage(), coverage(projection="temporal", motion="rigid")
    assert with_body > without + 0.1 and with_body > 0.8, (with_body, without)


def test_a_segmenters_gap_beside_a_neighbours_occluder_is_not_seen_background(tmp_path):
    """A segmenter's target mask often stops a few pixels short of the occluder. A neighbour does not see those
    pixels: they lie at its occluder's edge. When the occluder slides across the target, the same pixels are hidden in
    frame t, and a neighbour that counted its gap as background there outvotes the ones that saw target: here a
    band inside t's occluder was left out, 57% coverage (85 -> 92% on drift-chicane-hand with a segmenter's masks)."""
    from conftest import box_sequence
    from hoi.amodal.btf_warping import dilate

    T, H, W = 24, 64, 112

    def occluder(t, x0, y0):  # slides left across the box, half a pixel a frame
        occ = np.zeros((H, W), bool)
        occ[y0 - 4:y0 + 44, x0 + 50 - t // 2:x0 + 52] = True
        return occ
    root = box_sequence(tmp_path / "seq", occluder, lambda amodal, occ: amodal & ~dilate(occ, 2),  # 2 px short
                        frames=T, size=(H, W), top=12, seed=3)
    seq = load_sequence(root)
    sc = SequenceScorer(seq)
    complete_frames(seq, PipelineConfig(), on_frame=lambda r: 7 <= r.t < T - 7 and sc.add(r.t, r.completed))
    assert sc.result()["coverage"] > 97
