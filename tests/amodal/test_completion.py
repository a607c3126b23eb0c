import numpy as np
from hoi.amodal.completion import (
    CompletionRequest,
    SpatialCompleter,
    TemporalCompleter,
    frame_seed,
)
from hoi.amodal.encoders import IdentityEncoder


def _request():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
    union = np.zeros((32, 32), bool)
    union[4:28, 4:28] = True
    occ = np.zeros((32, 32), bool)
    occ[:, 12:20] = True
    fused = rng.random((32, 32, 3)).astype(np.float32)
    valid = np.ones((32, 32), bool)
    valid[:16] = False
    return CompletionRequest(frame=frame, occludee=frame * union[..., None], occlusion_mask=union & occ,
                             occluder_mask=occ, union_mask=union, fused=fused, fused_valid=valid, prompt="a box", seed=1)


def test_completers_change_only_the_occlusion_mask():
    req = _request()
    for completer in (TemporalCompleter(IdentityEncoder()), SpatialCompleter()):
        out = completer(req)
        np.testing.assert_array_equal(out[~req.occlusion_mask], req.occludee[~req.occlusion_mask])


def test_temporal_completer_takes_fused_features_where_valid():
    req = _request()
    out = TemporalCompleter(IdentityEncoder())(req)
    take = req.occlusion_mask & req.fused_valid
    np.testing.assert_array_equal(out[take], IdentityEncoder().decode(req.fused)[take])


def test_frame_seed_is_stable_and_distinct():
    assert frame_seed("job-a", 3) == frame_seed("job-a", 3)
    assert len({frame_seed("job-a", t) for t in range(100)}) == 100
    assert frame_seed("job-a", 3) != frame_seed("job-b", 3)
