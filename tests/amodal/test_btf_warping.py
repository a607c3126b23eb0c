import numpy as np
from hoi.amodal.btf_warping import (
    PairMotion,
    compose_positions,
    fit_target_motion,
    recentre,
    register_masks,
    support_set,
    warp_support,
)


def test_support_set_is_bidirectional_and_truncated():
    assert support_set(10, 3, 100) == [9, 8, 7, 11, 12, 13]
    assert support_set(0, 3, 100) == [1, 2, 3]
    assert support_set(99, 2, 100) == [98, 97]
    assert support_set(0, 7, 1) == []


def _const(h, w, dx, dy):
    f = np.zeros((h, w, 2), np.float32)
    f[..., 0], f[..., 1] = dx, dy
    return PairMotion(f)


def test_composed_flow_adds_up_and_checks_consistency():
    h, w = 40, 50
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    steps = [_const(h, w, 1.0, 0.5)] * 3
    back = [_const(h, w, -1.0, -0.5)] * 3
    out = list(compose_positions(steps, back, gx, gy, (h, w)))
    x, y, ok = out[-1]
    np.testing.assert_allclose(x, gx + 3.0, atol=1e-5)
    np.testing.assert_allclose(y, gy + 1.5, atol=1e-5)
    assert ok[: h - 2, : w - 4].all() and not ok[:, -1].any() and not ok[-1].any()  # points that leave the frame are invalid
    # a backward flow that disagrees fails the forward-backward check
    _, _, ok_bad = list(compose_positions(steps, [_const(h, w, 2.0, 0.0)] * 3, gx, gy, (h, w)))[-1]
    assert not ok_bad.any()


def test_parametric_steps_are_evaluated_exactly_and_not_fb_tested():
    h, w = 40, 50
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    a = np.deg2rad(1.0)  # forward: 1 degree about the origin; the independent backward fit is off by 3 degrees
    rot = lambda t: np.array([[np.cos(t), -np.sin(t), 0.5], [np.sin(t), np.cos(t), 0.2], [0, 0, 1]])
    F, B = PairMotion.parametric(rot(a), (h, w)), PairMotion.parametric(np.linalg.inv(rot(a * 4)), (h, w))
    dx, dy = F.sample(gx, gy)
    ref = rot(a) @ np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    np.testing.assert_allclose(gx + dx, ref[0].reshape(h, w), atol=1e-3)
    assert dx.dtype == np.float32 and F._flow is None  # no dense field was made
    x, y, ok = list(compose_positions([F] * 2, [B] * 2, gx, gy, (h, w)))[-1]
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    assert np.array_equal(ok, inside)  # only the frame's bounds decide
    dense_f, dense_b = PairMotion(F.flow), PairMotion(B.flow)  # the same motions as dense flow are tested
    _, _, ok_dense = list(compose_positions([dense_f] * 2, [dense_b] * 2, gx, gy, (h, w)))[-1]
    assert ok_dense.sum() < ok.sum()


def test_target_layer_follows_the_target_under_the_occluder():
    """Flow of a target moving right, with an occluder moving left over its middle: the target-layer motion in the
    occluded region moves right with the target, the raw flow does not."""
    h, w = 60, 80
    flow = np.zeros((h, w, 2), np.float32)
    target = np.zeros((h, w), bool)
    target[10:50, 10:70] = True
    occluder = np.zeros((h, w), bool)
    occluder[:, 30:50] = True
    flow[target] = (2.0, 0.0)
    flow[occluder] = (-5.0, 0.0)
    layer = fit_target_motion(flow, target & ~occluder, occluder)
    np.testing.assert_allclose(layer.flow[30, 40], (2.0, 0.0), atol=1e-3)
    np.testing.assert_allclose(flow[30, 40], (-5.0, 0.0))


def test_warp_support_brings_neighbours_into_frame_t():
    h, w = 30, 40
    rng = np.random.default_rng(0)
    base = rng.random((h, w + 10, 3)).astype(np.float32)
    frames = {k: np.ascontiguousarray(base[:, k:k + w]) for k in range(3)}  # content shifts left by 1 px per frame
    fwd = {k: _const(h, w, -1.0, 0.0) for k in range(2)}
    bwd = {k: _const(h, w, 1.0, 0.0) for k in range(2)}
    ones = {k: np.ones((h, w), bool) for k in range(3)}
    zeros = {k: np.zeros((h, w), bool) for k in range(3)}
    sup = warp_support(1, [0, 2], (0, h, 0, w), (h, w), fwd, bwd, frames, ones, zeros)
    inner = np.s_[:, 2:-2]
    for i in range(2):
        np.testing.assert_allclose(sup.features[i][inner], frames[1][inner], atol=1e-5)
    assert sup.visible[:, :, 2:-2].all()


def test_a_neighbour_that_saw_the_target_observed_it_on_its_grown_occluders_edge():
    """The pipeline hands warp_support each neighbour's occluder grown, which covers the edge of its visible
    target beside the occluder. A point landing there is target to the vote, so it must count among the observers:
    otherwise the share of target among them exceeds 1 and the window claims the occluder's edge."""
    h, w = 20, 30
    still = {k: _const(h, w, 0.0, 0.0) for k in range(2)}
    visible = np.zeros((h, w), bool)
    visible[5:15, 5:15] = True
    occluder = np.zeros((h, w), bool)
    occluder[:, 15:25] = True
    grown = np.zeros((h, w), bool)
    grown[:, 14:26] = True
    visible_f = {k: visible.astype(np.float32) for k in range(3)}
    sup = warp_support(1, [0, 2], (0, h, 0, w), (h, w), still, still, None, visible_f,
                       {k: grown.astype(np.float32) for k in range(3)})
    assert sup.visible[:, 5:15, 14].all()  # the target's edge column, under the grown occluder
    assert (sup.observed >= sup.visible).all()
    assert not sup.observed[:, :, 15:25].any()  # the occluder itself stays unobserved


def _bicycle(h, w, H):
    """Two wheel rims and a frame bar (thin, like the parts that flow misses), moved by the 3x3 motion H."""
    import cv2

    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    inv = np.linalg.inv(H)  # a point of the moved shape came from inv @ p
    sx = inv[0, 0] * gx + inv[0, 1] * gy + inv[0, 2]
    sy = inv[1, 0] * gx + inv[1, 1] * gy + inv[1, 2]
    mask = np.zeros((h, w), np.uint8)
    for cx in (40, 90):
        cv2.circle(mask, (cx, 70), 18, 1, 4)
    cv2.line(mask, (40, 70), (90, 70), 1, 3)
    cv2.line(mask, (65, 70), (65, 35), 1, 6)
    return cv2.remap(mask, sx.astype(np.float32), sy.astype(np.float32), cv2.INTER_NEAREST) > 0


def _bicycle_pair():
    """The bicycle moved 4 px right, 2 px down and turned 3 degrees, each frame with an occluder: (the true motion,
    the source's visible mask and occluder, the destination's)."""
    h, w = 110, 140
    a = np.deg2rad(3.0)
    c, s = np.cos(a), np.sin(a)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    centre = np.array([[1, 0, 65], [0, 1, 60], [0, 0, 1.0]])
    true = np.array([[1, 0, 4.0], [0, 1, 2.0], [0, 0, 1]]) @ centre @ R @ np.linalg.inv(centre)
    src_occ, dst_occ = np.zeros((h, w), bool), np.zeros((h, w), bool)
    src_occ[:, 75:95], dst_occ[:, 70:88] = True, True
    src_vis = _bicycle(h, w, np.eye(3)) & ~src_occ
    dst_vis = _bicycle(h, w, true) & ~dst_occ
    return true, src_vis, src_occ, dst_vis, dst_occ


def test_mask_registration_recovers_the_motion_that_flow_missed():
    """The flow says the target stands still (as DIS says of thin parts over a background it smooths across); the
    visible masks say it moved 4 px right, 2 px down and turned 3 degrees. Registering them finds that motion,
    with an occluder hiding part of the target in each frame."""
    true, src_vis, src_occ, dst_vis, dst_occ = _bicycle_pair()
    h, w = src_vis.shape
    still = np.zeros((h, w, 2), np.float32)
    from_flow = fit_target_motion(still, src_vis, src_occ)
    layer = fit_target_motion(still, src_vis, src_occ, dst_vis, dst_occ)
    pts = np.array([[40.0, 70.0], [90.0, 70.0], [65.0, 35.0]])  # both wheel hubs and the top of the bar
    moved = lambda H: (pts @ H[:2, :2].T) + H[:2, 2]
    assert np.abs(moved(from_flow.H) - pts).max() < 1e-6  # flow alone: no motion
    np.testing.assert_allclose(moved(layer.H), moved(true), atol=0.75)
    # a motion that is already right stays right
    np.testing.assert_allclose(moved(register_masks(true, src_vis, src_occ, dst_vis, dst_occ)), moved(true), atol=0.75)


def test_a_fast_target_that_the_flow_missed_is_found_from_its_masks_centroids():
    """A car 50 px further right in the next frame, more than its own width, and a flow that says it stood still
    (DIS on a small fast target at a low frame rate): registering the masks from the flow's motion finds no overlap to
    climb, so the pair motion is registered again from the shift between the visible masks' centroids, each frame with
    an occluder over part of the car (so the centroids alone are a few px off)."""
    import cv2

    h, w = 100, 200
    true = np.array([[1, 0, 50.0], [0, 1, 4.0], [0, 0, 1]])
    car = np.zeros((h, w), np.uint8)
    cv2.ellipse(car, (50, 50), (22, 14), 0, 0, 360, 1, -1)
    cv2.rectangle(car, (38, 30), (62, 42), 1, -1)  # the cabin: the car is not symmetric about its centre
    src_occ, dst_occ = np.zeros((h, w), bool), np.zeros((h, w), bool)
    src_occ[:, 58:66], dst_occ[:, 92:100] = True, True
    src_vis = (car > 0) & ~src_occ
    dst_vis = _moved(car, true).astype(bool) & ~dst_occ
    still = np.zeros((h, w, 2), np.float32)
    pts = np.array([[30.0, 50.0], [70.0, 50.0], [50.0, 32.0]])
    moved = lambda H: (pts @ H[:2, :2].T) + H[:2, 2]
    registered = register_masks(np.eye(3), src_vis, src_occ, dst_vis, dst_occ)
    assert np.abs(moved(registered) - moved(true)).max() > 10  # what the flow's start gives
    layer = fit_target_motion(still, src_vis, src_occ, dst_vis, dst_occ)
    np.testing.assert_allclose(moved(layer.H), moved(true), atol=1.0)
    # a motion that lines the masks up well enough (IoU over 0.8) is left as it is, though the centroids' is better
    off = true.copy()
    off[0, 2] += 2
    assert recentre(off, src_vis, src_occ, dst_vis, dst_occ) is off
    # given frames whose colours say the car did not move, the centroids' motion is refused; given frames that moved
    # as the masks did, it is taken
    frame = _textured(h, w, np.random.default_rng(5))
    trusted = src_vis & ~src_occ
    kept = recentre(np.eye(3), src_vis, src_occ, dst_vis, dst_occ, colours=((frame, frame), trusted))
    assert np.abs(moved(kept) - pts).max() < 1e-6
    taken = recentre(np.eye(3), src_vis, src_occ, dst_vis, dst_occ, colours=((frame, _moved(frame, true)), trusted))
    np.testing.assert_allclose(moved(taken), moved(true), atol=1.0)
    # and fit_target_motion hands recentre its frames
    refused = fit_target_motion(still, src_vis, src_occ, dst_vis, dst_occ, frames=(frame, frame))
    assert np.abs(moved(refused.H) - moved(true)).max() > 10
    followed = fit_target_motion(still, src_vis, src_occ, dst_vis, dst_occ, frames=(frame, _moved(frame, true)))
    np.testing.assert_allclose(moved(followed.H), moved(true), atol=1.0)


def _textured(h, w, rng):
    import cv2

    return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3)).astype(np.uint8), (0, 0), 1.5)


def _moved(img, H):
    """img as seen after the motion H (3x3, source pixels -> destination pixels)."""
    import cv2

    return cv2.warpPerspective(img, H, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR)


def test_an_affine_motion_replaces_the_similarity_where_the_colours_say_so():
    """A car that recedes and turns: squeezed 12% across, 3% down, and sheared. Given the frames, the pair motion
    is the affine fit of the flow (the similarity can follow neither the squeeze nor the shear); without them, the
    registered similarity as before."""
    h, w = 120, 160
    rng = np.random.default_rng(3)
    true = np.array([[0.88, 0.06, 12.0], [0.0, 0.97, 3.0], [0, 0, 1.0]])
    body = np.zeros((h, w), bool)
    body[30:90, 30:130] = True
    src_occ, dst_occ = np.zeros((h, w), bool), np.zeros((h, w), bool)
    src_occ[:, 95:110], dst_occ[:, 85:100] = True, True
    frame = _textured(h, w, rng)
    src_vis = body & ~src_occ
    dst_vis = _moved(body.astype(np.uint8), true).astype(bool) & ~dst_occ
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    flow = np.stack([true[0, 0] * gx + true[0, 1] * gy + true[0, 2] - gx,
                     true[1, 1] * gy + true[1, 2] - gy], -1).astype(np.float32)
    frames = (frame, _moved(frame, true))
    pts = np.array([[30.0, 30.0], [129.0, 89.0], [80.0, 60.0]])
    moved = lambda H: (pts @ H[:2, :2].T) + H[:2, 2]
    chosen = fit_target_motion(flow, src_vis, src_occ, dst_vis, dst_occ, frames=frames)
    np.testing.assert_allclose(moved(chosen.H), moved(true), atol=0.5)
    similarity = fit_target_motion(flow, src_vis, src_occ, dst_vis, dst_occ)
    assert np.abs(moved(similarity.H) - moved(true)).max() > 3  # what the frames changed


def test_the_registered_similarity_stays_where_the_masks_disagree_with_the_flow():
    """The bicycle of test_mask_registration_recovers_the_motion_that_flow_missed, whose flow says it stands still,
    over a frame that does not change: the affine fit of that flow (the identity) matches the colours exactly, but
    lines the masks up far worse than the registration, so the registered motion is kept."""
    rng = np.random.default_rng(4)
    _, src_vis, src_occ, dst_vis, dst_occ = _bicycle_pair()
    h, w = src_vis.shape
    frame = _textured(h, w, rng)
    still = np.zeros((h, w, 2), np.float32)
    kept = fit_target_motion(still, src_vis, src_occ, dst_vis, dst_occ, frames=(frame, frame))
    registered = fit_target_motion(still, src_vis, src_occ, dst_vis, dst_occ)
    np.testing.assert_array_equal(kept.H, registered.H)


def test_points_are_sampled_as_one_row_would_and_beyond_remaps_column_limit():
    """A 1920x1080 frame's target gives more than 32,767 trusted pixels, and cv2.remap refuses a map that wide:
    _remap_points lays them out in rows, with the values one row gives where one row is allowed."""
    import cv2

    from hoi.amodal.btf_warping import _colour_error, _remap_points, _trusted_grey

    rng = np.random.default_rng(0)
    grey = rng.uniform(0, 255, (300, 500)).astype(np.float32)
    mask = (rng.uniform(size=(300, 500)) > 0.7).astype(np.uint8)
    for n in (12, 4096, 4097, 32766):
        x = rng.uniform(-3, 503, n).astype(np.float32)
        y = rng.uniform(-3, 303, n).astype(np.float32)
        for img, interp, border in ((grey, cv2.INTER_LINEAR, -1.0), (mask, cv2.INTER_NEAREST, 1)):
            one_row = cv2.remap(img, x[None], y[None], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)[0]
            np.testing.assert_array_equal(_remap_points(img, x, y, interp, border), one_row)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (420, 700, 3), dtype=np.uint8), (0, 0), 2)
    trusted = np.zeros((420, 700), bool)
    trusted[10:410, 10:690] = True
    points = _trusted_grey(frame, trusted)
    assert len(points[0]) > 32767
    H = np.array([[1.0, 0.02, 3.2], [-0.01, 1.0, -1.7], [0.0, 0.0, 1.0]])
    assert 0 < _colour_error(H, points, frame, np.zeros((420, 700), bool)) < 50


def test_the_flow_box_holds_the_target_in_both_frames_with_a_margin_clipped_to_the_frame():
    from hoi.amodal.btf_warping import flow_box

    a, b = np.zeros((100, 200), bool), np.zeros((100, 200), bool)
    a[10:30, 150:170] = True  # the target moves left and down between the two frames
    b[40:60, 120:140] = True
    assert flow_box([a, b], margin=16) == (0, 76, 104, 186)
    assert flow_box([a, np.zeros_like(b)], margin=4) == (6, 34, 146, 174)
    assert flow_box([np.zeros_like(a), np.zeros_like(b)]) is None  # nothing trusted: the whole frame
