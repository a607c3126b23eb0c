"""Step 1, the flow: a frame flowed to and from both neighbours is shrunk once, only where it cannot change; a box
of the frame is flowed at the whole frame's scale."""
import cv2
import numpy as np
from hoi.amodal.flow import DISFlow


def _pair():
    rng = np.random.default_rng(0)
    a = (rng.uniform(0, 255, (24, 40, 3)).repeat(4, 0).repeat(4, 1)).astype(np.uint8)  # 96 x 160, blocky texture
    return a, np.roll(a, (2, 3), (0, 1))


def test_a_read_only_frame_is_shrunk_once_with_the_same_flow():
    a, b = _pair()
    fresh = DISFlow(max_side=64)
    expected = fresh(a.copy(), b.copy()), fresh(b.copy(), a.copy())
    a.flags.writeable = b.flags.writeable = False  # as the sequence's decoded frames are
    flow = DISFlow(max_side=64)
    got = flow(a, b), flow(b, a)
    assert len(flow._inputs) == 2  # one shrunk copy of each frame, used both ways
    for e, g in zip(expected, got):
        assert g.shape == (96, 160, 2)
        np.testing.assert_array_equal(e, g)


def test_a_writeable_frame_is_shrunk_anew_each_time():
    a, b = _pair()
    flow = DISFlow(max_side=64)
    first = flow(a, b)
    a[:] = np.roll(a, (3, 2), (0, 1))  # a caller may change its own array between calls
    assert not flow._inputs
    np.testing.assert_array_equal(flow(a, b), DISFlow(max_side=64)(a.copy(), b))
    assert not np.array_equal(first, flow(a, b))


def test_the_flow_is_dis_on_the_shrunk_grey_frames_scaled_back_up():
    a, b = _pair()
    grey = [cv2.resize(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), (64, 38), interpolation=cv2.INTER_AREA) for x in (a, b)]
    small = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(grey[0], grey[1], None)
    expected = cv2.resize(small, (160, 96), interpolation=cv2.INTER_LINEAR)
    expected[..., 0] *= 160 / 64  # in size and in magnitude, each axis by its own factor
    expected[..., 1] *= 96 / 38
    np.testing.assert_array_equal(DISFlow(max_side=64)(a, b), expected)


def test_a_box_is_flowed_at_the_whole_frames_scale_and_is_zero_outside_it():
    """The target layer reads the flow on the target only (pipeline.pair_flows): the box's part of the shrunk frames
    is flowed, not the box shrunk on its own (at a finer scale it would cost more than the whole frame)."""
    a, b = _pair()
    grey = [cv2.resize(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), (64, 38), interpolation=cv2.INTER_AREA) for x in (a, b)]
    part = np.s_[1:37, 8:56]  # the box (5, 91, 20, 140) of the 96x160 frame at the 64x38 frame's scale
    small = np.zeros((38, 64, 2), np.float32)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    small[part] = dis.calc(np.ascontiguousarray(grey[0][part]), np.ascontiguousarray(grey[1][part]), None)
    expected = cv2.resize(small, (160, 96), interpolation=cv2.INTER_LINEAR)
    expected[..., 0] *= 160 / 64
    expected[..., 1] *= 96 / 38
    got = DISFlow(max_side=64)(a, b, (5, 91, 20, 140))
    np.testing.assert_array_equal(got, expected)
    assert not got[0].any() and not got[:, 145:].any()
    inside = got[30:70, 50:110]
    assert abs(np.median(inside[..., 0]) - 3) < 0.5 and abs(np.median(inside[..., 1]) - 2) < 0.5  # the shift


_WIDE = """
import sys
import cv2, numpy as np
from hoi.amodal.flow import DISFlow
rng = np.random.default_rng(0)
for h, w in ((12, 240), (20, 480), (31, 240), (24, 3000), (240, 12), (3000, 24), (30, 120), (30, 90), (12, 48)):
    a = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (0, 0), 2)
    b = np.roll(a, 2, 1)  # dst(p) = src(p - 2): the flow src -> dst is +2 in x
    for preset, side in (("medium", 480), ("fast", 240)):
        f = DISFlow(preset, side)(a, b)
        assert f.shape == (h, w, 2) and np.isfinite(f).all(), (h, w, preset)
        inner = f[2:-2, 4:-4, 0] if w > h else f[4:-4, 2:-2, 0]
        print(h, w, preset, round(float(np.median(inner)), 1))
"""


def test_dis_takes_frames_far_wider_than_high_and_small_ones():
    """OpenCV's DIS crashes the process on such frames (its coarsest level has too few rows); run in a child so a
    crash fails this test instead of the session."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _WIDE], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    shifts = [float(line.split()[-1]) for line in r.stdout.split("\n") if line]
    assert len(shifts) == 18
    assert sum(abs(s - 2.0) < 0.6 for s in shifts) >= 14  # the shift is found through the padding
