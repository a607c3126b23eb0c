import numpy as np
from hoi.amodal.btf_warping import WarpedSupport
from hoi.amodal.occlusion import (
    alpha_shape_mask,
    boundary_fill,
    identify_occlusion,
    mesh_mask,
    project_points,
    silhouette_closure,
    temporal_projected_mask,
)


def test_alpha_shape_keeps_concavities():
    """An L-shaped point set: its convex hull would fill the missing quadrant, the alpha shape must not."""
    g = np.stack(np.meshgrid(np.arange(10, 90, 2.0), np.arange(10, 90, 2.0)), -1).reshape(-1, 2)
    pts = g[~((g[:, 0] > 50) & (g[:, 1] < 50))]
    m = alpha_shape_mask(pts, 100, 100)
    assert m[70, 30] and m[30, 30] and m[70, 70]  # inside the L
    assert not m[25, 75]  # the missing quadrant
    assert not m[5, 5] and not m[95, 95]


def test_mesh_mask_fills_overlapping_triangles_and_drops_what_is_behind():
    """A closed cube seen face-on: its front and back faces overlap in the image, and the silhouette is the whole
    projected square (an even-odd fill would cancel them out)."""
    from hoi.synth.scene import box_mesh

    verts, faces = box_mesh((1.0, 1.0, 1.0))[:2]
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    m = mesh_mask(verts + [0, 0, 3.0], faces, K, 100, 100)
    # the front face (z = 2.5) spans 50 +- 20 px, the back one (z = 3.5) 50 +- 14 px
    assert m[31:70, 31:70].all() and not m[:28].any() and not m[73:].any()
    assert not mesh_mask(verts - [0, 0, 3.0], faces, K, 100, 100).any()


def test_project_points_pinhole():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    uv = project_points(np.array([[0.0, 0, 2], [0.2, -0.2, 2], [0, 0, -1]]), K)
    np.testing.assert_allclose(uv, [[50, 40], [60, 30]])  # the point behind the camera is dropped


def test_union_and_occlusion_masks():
    visible = np.zeros((20, 20), bool)
    visible[5:15, 2:8] = True
    occluder = np.zeros((20, 20), bool)
    occluder[:, 8:12] = True
    projected = np.zeros((20, 20), bool)
    projected[5:15, 2:16] = True  # the full shape; its part right of the occluder would be visible if it were there
    union, occl = identify_occlusion(visible, occluder, projected, occluder_dilation=1)
    assert union[10, 9] and union[10, 11] and occl[10, 9]
    assert not union[10, 15]  # outside the (dilated) occluder the visible mask is the truth
    assert not occl[10, 3] and not occl[2, 10]  # visible pixels far from the occluder, and occluder off the target


def test_temporal_estimate_is_a_vote_of_the_neighbours_that_saw_the_point():
    visible = np.zeros((3, 12, 12), np.float32)
    observed = np.zeros((3, 12, 12), np.float32)
    observed[:, 2:10, 2:10] = 1
    visible[:2, 2:10, 2:6] = 1  # two of three observers saw the target on the left
    visible[2, 2:10, 6:10] = 1  # one of three on the right
    hidden = np.ones((12, 12), bool)  # frame t's target wholly hidden: every neighbour counts the same
    est = temporal_projected_mask(WarpedSupport([0, 1, 2], None, visible, observed), np.zeros((12, 12), bool), hidden)
    assert est[2:10, 2:6].all() and not est[:, 6:].any() and not est[0].any()


def test_temporal_estimate_trusts_the_neighbours_that_line_up_with_frame_t():
    """Frame t sees the top half of a bar; the occluder hides the bottom half. One neighbour lines up with t and
    saw the whole bar; two went astray (their bar lies 4 px to the right) and saw background where t's is hidden.
    Counted equally, the two outvote the one; weighted by agreement with t, the one that lines up wins."""
    h, w = 24, 16
    bar = np.zeros((h, w), bool)
    bar[2:22, 4:9] = True
    occluder = np.zeros((h, w), bool)
    occluder[12:, :] = True
    visible_t = bar & ~occluder
    shifted = np.roll(bar, 4, axis=1)
    visible = np.stack([bar, shifted, shifted]).astype(np.float32)
    observed = np.ones((3, h, w), np.float32)
    est = temporal_projected_mask(WarpedSupport([0, 1, 2], None, visible, observed), visible_t, occluder,
                                  occluder_dilation=1)
    assert est[14:20, 5:8].all()  # the hidden half of the bar
    assert not est[14:20, 10:13].any()  # where the strays put it


def test_temporal_estimate_lets_one_neighbour_that_lines_up_outvote_two_that_line_up_less():
    """Frame t sees the top of a 10 x 10 block; the rest is hidden. One neighbour lines up with it at IoU 0.8 and saw
    the target under the occluder; two line up at 0.6 and saw background there. By IoU squared the two win (0.72
    against 0.64); by IoU to the fourth the one does (0.41 against 0.26): a thin target's neighbours that are a few
    pixels off (bmx-trees' rims) count for less against the one that lands on t."""
    h, w = 24, 12
    occluder = np.zeros((h, w), bool)
    occluder[12:, :] = True
    visible_t = np.zeros((h, w), bool)
    visible_t[:10, :10] = True
    visible = np.zeros((3, h, w), np.float32)
    visible[0, :10, :8] = 1
    visible[0, 12:, :10] = 1
    visible[1:, :10, :6] = 1
    est = temporal_projected_mask(WarpedSupport([0, 1, 2], None, visible, np.ones((3, h, w), np.float32)), visible_t,
                                  occluder, occluder_dilation=1)
    assert est[14:22, 1:9].all()


def test_mesh_mask_clips_a_triangle_that_reaches_the_camera():
    """A corner 1 mm from the camera projects 100,000 px away: the triangle is clipped, not its corner clamped, so
    what shows in the frame is the triangle's own part (checked against ray casting through every pixel)."""
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    v = np.array([[0, 0, 1.0], [1, 0.1, 0.001], [0, 0.2, 1.0]])
    m = mesh_mask(v, np.array([[0, 1, 2]]), K, 100, 100)
    ys, xs = np.mgrid[:100, :100]
    rays = np.stack([(xs - 50) / 100, (ys - 50) / 100, np.ones((100, 100))], -1)
    a, e1, e2 = v[0], v[1] - v[0], v[2] - v[0]
    n = np.cross(e1, e2)
    w = rays * ((a @ n) / (rays @ n))[..., None] - a
    g = np.linalg.inv(np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]]))
    bary = np.stack([w @ e1, w @ e2], -1) @ g
    exact = (bary >= 0).all(-1) & (bary.sum(-1) <= 1)
    assert exact.sum() > 900 and (m ^ exact).sum() < 0.08 * exact.sum()


def _closed_over_the_whole_frame(visible, occluder, r):
    """The closing by a disk of radius r by its definition: exact distance transforms over the whole frame, padded."""
    import cv2

    pad = int(r) + 1
    v = cv2.copyMakeBorder(visible.astype(np.uint8), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    dilated = cv2.distanceTransform(1 - v, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) <= r
    closed = cv2.distanceTransform(dilated.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) > r
    return closed[pad:-pad, pad:-pad] & occluder


def test_the_silhouette_is_closed_across_the_occluder_as_over_the_whole_frame():
    """Computed near the occluder alone, the closure is what the whole frame's gives, at the frame's edges too."""
    import cv2

    rng = np.random.default_rng(0)
    bridged = 0
    for _ in range(60):
        h, w = (int(n) for n in rng.integers(20, 160, 2))
        v, o = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 5))):
            centre = (int(rng.integers(-10, w + 10)), int(rng.integers(-10, h + 10)))
            axes = (int(rng.integers(3, 50)), int(rng.integers(3, 50)))
            cv2.ellipse(v, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        ends = [(int(rng.integers(-20, w + 20)), int(rng.integers(-20, h + 20))) for _ in range(2)]
        cv2.line(o, ends[0], ends[1], 1, int(rng.integers(1, 40)))
        visible, occluder = (v > 0) & (o == 0), o > 0
        if not occluder.any() or not visible.any():
            continue
        thick = cv2.distanceTransform(o, cv2.DIST_L2, 3).max()
        for max_radius in (40, 6):
            r = float(min(max_radius, np.ceil(thick) + 2))
            expected = _closed_over_the_whole_frame(visible, occluder, r)
            np.testing.assert_array_equal(silhouette_closure(visible, occluder, max_radius), expected)
            bridged += int(expected.any())
    assert bridged > 20  # most cases close something across the bar


def test_a_wide_occluder_is_filled_from_its_edge():
    """A palm of 120 px over the middle of a car is filled (the closure bridges 80 px at most); the fingers that reach
    past the car's roof, with background round them, are not; where the palm's edge is half car, half background,
    the filled part ends between them."""
    import cv2
    from hoi.amodal.btf_warping import dilate

    H, W = 240, 400
    car = np.zeros((H, W), bool)
    car[80:200, 40:360] = True
    palm = np.zeros((H, W), np.uint8)
    cv2.ellipse(palm, (200, 140), (60, 50), 0, 0, 360, 1, -1)
    for x in (170, 200, 230):
        cv2.line(palm, (x, 100), (x, 40), 1, 14)  # the fingers reach 40 px past the roof
    occluder = palm > 0
    visible = car & ~occluder
    assert not silhouette_closure(visible, occluder)[140, 200]  # too wide to bridge
    filled = boundary_fill(visible, occluder)
    assert not (filled & ~occluder).any()
    hidden = car & occluder
    assert (filled & hidden).sum() > 0.97 * hidden.sum()  # the palm's part of the car
    assert (filled & ~car).sum() < 0.1 * (occluder & ~car).sum()  # the fingers above the roof stay background
    # the car's end under the palm: target to its left, background to its right
    end = car.copy()
    end[:, 200:] = False
    got = boundary_fill(end & ~occluder, occluder)
    assert got[140, 170] and not got[140, 230]
    assert not dilate(boundary_fill(np.zeros((H, W), bool), occluder), 1).any()  # no target anywhere: nothing
