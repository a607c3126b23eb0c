import numpy as np
from hoi.amodal.completion import (
    CompletionRequest,
    SpatialCompleter,
    TemporalCompleter,
    frame_seed,
    smooth_fill,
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


def test_the_memorys_colour_is_averaged_with_a_smooth_fill_where_only_it_saw_the_point():
    """Where no neighbour of the window saw a point but the shape memory did: the mean of the memory's colour and a
    smooth fill from the target's own pixels (either alone was worse on the real suite); Telea for the rest."""
    from dataclasses import replace

    req = _request()
    rest = req.occlusion_mask & ~req.fused_valid
    memory_valid = rest.copy()
    memory_valid[:8] = False  # the memory saw the lower part of what the window did not
    memory_rgb = np.full((32, 32, 3), 200, np.uint8)
    telea = TemporalCompleter(IdentityEncoder())(req)  # no memory: Telea on all of `rest`
    out = TemporalCompleter(IdentityEncoder())(replace(req, memory_rgb=memory_rgb, memory_valid=memory_valid))
    seen = rest & memory_valid
    known = (req.union_mask & ~req.occlusion_mask) | (req.occlusion_mask & req.fused_valid)
    smooth = smooth_fill(out, known)  # the box around `seen` with its margin covers this whole 32x32 frame
    assert seen.any() and (rest & ~memory_valid).any()
    np.testing.assert_array_equal(out[seen], np.rint((200 + smooth[seen]) / 2).astype(np.uint8))
    assert np.abs(out[seen].astype(int) - 200).max() > 10  # not the memory's colour alone
    untouched = ~req.occlusion_mask | (req.occlusion_mask & req.fused_valid)
    np.testing.assert_array_equal(out[untouched], telea[untouched])


def test_smooth_fill_keeps_the_known_pixels_and_interpolates_between_them():
    image = np.zeros((40, 60, 3), np.uint8)
    image[:, :30] = 100
    image[:, 30:] = 200
    known = np.ones((40, 60), bool)
    known[10:30, 10:50] = False
    image[~known] = 0  # what is unknown is not read
    fill = smooth_fill(image, known)
    np.testing.assert_array_equal(fill[known], image[known].astype(np.float32))
    row = fill[20, 10:50, 0]
    assert np.isfinite(fill).all() and row.min() >= 100 and row.max() <= 200
    assert (np.diff(row) >= -1e-3).all() and row[0] < 120 and row[-1] > 180  # a ramp from one side to the other


def test_frame_seed_is_stable_and_distinct():
    assert frame_seed("job-a", 3) == frame_seed("job-a", 3)
    assert len({frame_seed("job-a", t) for t in range(100)}) == 100
    assert frame_seed("job-a", 3) != frame_seed("job-b", 3)


def test_smooth_fill_reaches_every_pixel_of_a_thin_box():
    # a 2-row box with its known pixels at one end: its rows run out at the pyramid's second level, its hole not
    image = np.full((2, 200, 3), 100, np.uint8)
    known = np.zeros((2, 200), bool)
    known[:, :3] = True
    np.testing.assert_allclose(smooth_fill(image * known[..., None], known), 100, rtol=1e-4)


def test_smooth_fill_is_the_known_colour_far_from_it_in_a_large_box():
    # known pixels in a 3-column strip at one side of a 150x150 box: the coarse levels' weights far from it are
    # under 1e-6, and a floor under them made the fill there as dark as 47 of a known 200
    image = np.zeros((150, 150, 3), np.uint8)
    known = np.zeros((150, 150), bool)
    known[:, :3] = True
    image[known] = 200
    for box in (np.s_[:, :], np.s_[:40, :]):
        np.testing.assert_allclose(smooth_fill(image[box], known[box]), 200, rtol=1e-4)


def test_fused_colour_is_blended_with_a_smooth_fill_where_even_the_best_neighbour_lines_up_badly():
    """fused_residual (fusion_attention's best local residual) at or under RESIDUAL_LOW keeps the window's colour;
    at RESIDUAL_HIGH and over, the mean of it and a smooth fill from the rest of the target; inf (no visible context
    near the point) says nothing, so the window's colour stays."""
    from dataclasses import replace

    req = _request()
    c = TemporalCompleter(IdentityEncoder())
    take = req.occlusion_mask & req.fused_valid
    residual = np.zeros((32, 32), np.float32)
    residual[:, 16:] = 1.0  # far over RESIDUAL_HIGH: the right half of the fused pixels is doubtful
    residual[26:, :16] = np.inf
    out = c(replace(req, fused_residual=residual))
    fused = IdentityEncoder().decode(req.fused)
    doubtful = take & (residual > c.RESIDUAL_HIGH) & np.isfinite(residual)
    kept = take & ~doubtful
    assert doubtful.any() and (kept & np.isinf(residual)).any()
    np.testing.assert_array_equal(out[kept], fused[kept])
    before = req.occludee.copy()
    before[take] = fused[take]
    known = (req.union_mask & ~req.occlusion_mask) | kept
    smooth = smooth_fill(before, known)  # the box with its margin covers this whole 32x32 frame
    half = np.float32(0.5)
    expected = np.rint(half * fused[doubtful] + half * smooth[doubtful]).astype(np.uint8)
    np.testing.assert_array_equal(out[doubtful], expected)
    assert np.abs(out[doubtful].astype(int) - fused[doubtful]).max() > 10  # not the window's colour alone
    # without a residual (the paper's and the mean attention give none) nothing changes
    np.testing.assert_array_equal(c(req)[take], fused[take])
