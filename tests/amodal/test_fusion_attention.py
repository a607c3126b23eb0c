import numpy as np
import pytest
from hoi.amodal.btf_warping import WarpedSupport
from hoi.amodal.fusion_attention import fuse


def _support(h=20, w=20):
    rng = np.random.default_rng(1)
    z_t = rng.random((h, w, 3)).astype(np.float32)
    good = z_t + 0.01 * rng.standard_normal(z_t.shape).astype(np.float32)
    bad = rng.random((h, w, 3)).astype(np.float32)
    visible = np.ones((2, h, w), np.float32)
    return z_t, WarpedSupport([4, 6], np.stack([good, bad]), visible, visible.copy())


def test_paper_form_weights_the_matching_neighbour():
    z_t, sup = _support()
    fused, valid, _ = fuse("paper", z_t, sup, np.ones(z_t.shape[:2], bool), t=5)
    assert np.abs(fused - sup.features[0]).mean() < np.abs(fused - sup.features[1]).mean()
    assert valid.all()


@pytest.mark.parametrize("mode", ["per_position", "mean"])
def test_per_position_forms_attend_only_where_the_point_was_visible(mode):
    z_t, sup = _support()
    sup.visible[0, :, :10] = 0  # the good neighbour did not see the left half
    sup.visible[1, :, 15:] = 0  # the bad one did not see the right quarter
    sup.visible[:, 0, 0] = 0  # nobody saw this point
    fused, valid, _ = fuse(mode, z_t, sup, np.ones(z_t.shape[:2], bool), t=5)
    np.testing.assert_allclose(fused[1:, :10], sup.features[1][1:, :10], atol=1e-6)  # only the bad one saw it
    np.testing.assert_allclose(fused[:, 15:], sup.features[0][:, 15:], atol=1e-6)
    assert not valid[0, 0] and valid[1:].all()


def test_per_position_prefers_the_neighbour_that_matches_nearby():
    z_t, sup = _support()
    fused, _, _ = fuse("per_position", z_t, sup, np.ones(z_t.shape[:2], bool), t=5)
    assert np.abs(fused - sup.features[0]).mean() < 0.05


def test_per_position_residual_is_the_best_seeing_neighbours_local_match():
    """The residual the completion reads as its confidence: the good neighbour's (3 x 0.01^2 on average) where it saw
    the point, the bad one's (3 x 1/6 on average, two uniform draws) where only the bad one did, inf where nobody did."""
    z_t, sup = _support()
    sup.visible[0, :, :10] = 0
    sup.visible[:, 0, 0] = 0
    _, _, residual = fuse("per_position", z_t, sup, np.ones(z_t.shape[:2], bool), t=5)
    assert residual[:, 12:].max() < 0.002
    assert 0.2 < residual[1:, :6].min() and residual[1:, :6].max() < 1.0
    assert np.isinf(residual[0, 0])
    assert fuse("mean", z_t, sup, np.ones(z_t.shape[:2], bool), t=5)[2] is None


def test_empty_support_is_invalid_everywhere():
    z_t = np.zeros((5, 5, 3), np.float32)
    sup = WarpedSupport([], np.zeros((0, 5, 5, 3), np.float32), np.zeros((0, 5, 5), np.float32), np.zeros((0, 5, 5), np.float32))
    for mode in ("per_position", "paper", "mean"):
        _, valid, _ = fuse(mode, z_t, sup, np.ones((5, 5), bool), t=0)
        assert not valid.any()
    with pytest.raises(ValueError, match="attention must be one of"):
        fuse("nope", z_t, sup, np.ones((5, 5), bool), t=0)
