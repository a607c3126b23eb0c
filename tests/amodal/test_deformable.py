"""The deformable target layer: a person with body/ moves with its mesh (hoi.amodal.deformable)."""
import cv2
import numpy as np
import pytest
from hoi.amodal.btf_warping import pack_motions, unpack_motions
from hoi.amodal.deformable import BodyMotion, FittedBody, body_motions, body_pair, fit_camera, mesh_flow
from hoi.amodal.pipeline import PipelineConfig, clip_memory, complete_frames, identify_frames, pair_motions
from hoi.contract import load_sequence
from hoi.synth.scene import synth_sequence

K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])


@pytest.fixture(scope="module")
def person(tmp_path_factory):
    """A small synthetic person behind the box it holds, with an estimator's body.npz."""
    return load_sequence(synth_sequence(tmp_path_factory.mktemp("p") / "human", frames=14, seed=2, size=(96, 128),
                                        target="human"))


def _square(z, dx=0.0, dy=0.0):
    v = np.array([[-0.1, -0.1, z], [0.1, -0.1, z], [0.1, 0.1, z], [-0.1, 0.1, z]]) + [dx, dy, 0]
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_a_pixel_goes_where_its_point_of_the_mesh_goes():
    """A square 2 m away moved 4 cm right and 2 cm down: every covered pixel moves 4 px right and 2 px down; a square
    turned about its centre: each pixel moves as its point does."""
    v0, f = _square(2.0)
    v1, _ = _square(2.0, 0.04, 0.02)
    flow, on = mesh_flow(v0, v1, f, K, K, (120, 160))
    assert on.sum() > 300 and not on[0, 0]
    np.testing.assert_allclose(flow[on], np.tile([4.0, 2.0], (on.sum(), 1)), atol=1e-4)
    a = np.deg2rad(10)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    v2 = (v0 - [0, 0, 2.0]) @ R.T + [0, 0, 2.0]
    flow, on = mesh_flow(v0, v2, f, K, K, (120, 160))
    ys, xs = np.nonzero(on)
    # the point under pixel (x, y) is ((x - 80) z / 200, (y - 60) z / 200, z); turned, it projects back here:
    p = np.stack([(xs - 80) / 100.0, (ys - 60) / 100.0, np.full(len(xs), 2.0)], 1)
    q = (p - [0, 0, 2.0]) @ R.T + [0, 0, 2.0]
    expect = np.stack([200 * q[:, 0] / q[:, 2] + 80 - xs, 200 * q[:, 1] / q[:, 2] + 60 - ys], 1)
    np.testing.assert_allclose(flow[ys, xs], expect, atol=0.05)


def test_the_nearer_triangle_wins():
    """Two squares, the near one smaller and moving: its pixels move, the far square's pixels around it do not."""
    far, f = _square(3.0)
    near = np.array([[-0.03, -0.03, 1.0], [0.03, -0.03, 1.0], [0.03, 0.03, 1.0], [-0.03, 0.03, 1.0]])
    v0 = np.vstack([far, near])
    v1 = np.vstack([far, near + [0.02, 0, 0]])
    faces = np.vstack([f, f + 4])
    flow, on = mesh_flow(v0, v1, faces, K, K, (120, 160))
    assert np.allclose(flow[60, 80], [4.0, 0.0], atol=1e-4)  # the near square, 2 cm at 1 m
    assert np.allclose(flow[60, 80 + 15], [0.0, 0.0], atol=1e-4)  # the far one, outside the near


def test_the_camera_moves_the_mesh_onto_the_visible_mask():
    """A square mesh whose projection lies 3 px right and 2 px up (or 6 px left and 1 px down) of the target's mask,
    a quarter of which an occluder hides: the fitted camera moves its silhouette back onto the mask (to 0.05 px), from
    the part the occluder leaves; a mesh already on its mask keeps the camera it came with."""
    from types import SimpleNamespace

    from hoi.amodal.occlusion import mesh_mask

    v, f = _square(2.0)
    v = (v - [0, 0, 2.0]) * 3 + [0, 0, 2.0]  # 60 px across
    body = SimpleNamespace(vertices=lambda t: v, faces=f)
    truth = mesh_mask(v, f, K, 120, 160)
    K_off = K.copy()
    K_off[:2, 2] += [3.0, -2.0]
    occluder = np.zeros_like(truth)
    occluder[:, 95:] = True  # the square's right quarter
    fitted = fit_camera(body, K_off, 0, truth & ~occluder, occluder)
    np.testing.assert_allclose(fitted[:2, 2], K[:2, 2], atol=0.05)
    K_left = K.copy()  # the other way, away from the occluder: the occluder's margin stays in the mask's pixels
    K_left[:2, 2] += [-6.0, 1.0]
    np.testing.assert_allclose(fit_camera(body, K_left, 0, truth & ~occluder, occluder)[:2, 2], K[:2, 2], atol=0.05)
    np.testing.assert_array_equal(fitted[[0, 0, 1, 1, 2], [0, 1, 0, 1, 2]], K_off[[0, 0, 1, 1, 2], [0, 1, 0, 1, 2]])
    np.testing.assert_allclose(fit_camera(body, K, 0, truth & ~occluder, occluder), K, atol=0.05)
    assert fit_camera(body, K_off, 0, np.zeros_like(truth), occluder) is K_off  # nothing to fit to


def test_a_fitted_body_projects_onto_its_frames_mask():
    """FittedBody (what the avatar is trained on): each frame's vertices moved parallel to the image plane so that
    the mesh's silhouette lands on that frame's mask; a frame already on its mask keeps its vertices."""
    from types import SimpleNamespace

    from hoi.amodal.occlusion import mesh_mask

    v, f = _square(2.0)
    v = (v - [0, 0, 2.0]) * 3 + [0, 0, 2.0]
    K_off = K.copy()
    K_off[:2, 2] += [3.0, -2.0]  # frame 0's mask is where the mesh would project 3 px right and 2 px up
    masks = {0: mesh_mask(v, f, K_off, 120, 160), 1: mesh_mask(v, f, K, 120, 160)}
    fitted = FittedBody(SimpleNamespace(vertices=lambda t: v, faces=f, n_vertices=4, n_frames=2, source=None), K,
                        masks.__getitem__)
    u = fitted.vertices(0) @ K.T
    np.testing.assert_allclose((u[:, :2] / u[:, 2:]).mean(0), (v @ K_off.T)[:, :2].mean(0) / 2.0, atol=0.05)
    np.testing.assert_allclose(fitted.vertices(1), v, atol=1e-3)
    assert (mesh_mask(fitted.vertices(0), f, K, 120, 160) == masks[0]).mean() > 0.999


def _true_alignment(seq, motion_of):
    """Mean IoU of the true amodal mask of k and that of k + 1 brought back into k by the motion k -> k+1."""
    h, w = seq.height, seq.width
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    scores = []
    for k in range(seq.n_frames - 1):
        f = motion_of(k).flow
        b = cv2.remap(seq.gt_amodal(k + 1).astype(np.float32), gx + f[..., 0], gy + f[..., 1], cv2.INTER_LINEAR) > 0.5
        a = seq.gt_amodal(k)
        scores.append((a & b).sum() / (a | b).sum())
    return float(np.mean(scores))


def test_the_mesh_follows_the_person_better_than_one_similarity(person):
    """With an estimator's meshes (scale, offset, per-frame jitter and noise), the mesh's motion lines consecutive true
    masks up better than the rigid layer's similarity does (0.91 against 0.84 on the benchmark's person)."""
    found = {}
    for motion in ("target", "rigid"):
        got = {}
        pair_motions(person, PipelineConfig(motion=motion), range(person.n_frames - 1),
                     lambda k, f, b: got.__setitem__(k, f))
        found[motion] = got
    assert all(isinstance(m, BodyMotion) for m in found["target"].values())
    assert all(m.H is not None for m in found["rigid"].values())
    body, rigid = (_true_alignment(person, found[m].__getitem__) for m in ("target", "rigid"))
    assert body > rigid + 0.02, (body, rigid)


def test_a_staged_run_of_a_person_equals_the_in_process_one(person, digest):
    """As the service runs it: the flow stage hands on each pair's two fitted cameras, never a dense field; the
    workers downstream make the fields again from the meshes; the output is the same bytes."""
    cfg = PipelineConfig()
    handed, stored = [], {}
    for a in range(0, person.n_frames - 1, 5):
        chunk = {}
        pair_motions(person, cfg, range(a, min(a + 5, person.n_frames - 1)),
                     lambda k, f, b: chunk.__setitem__(k, (f, b)))
        handed.append(pack_motions(chunk))
    assert all(a["body"].all() and not any(k.startswith("flow/") for k in a) for a in handed)
    for arrays in handed:
        stored.update(unpack_motions(arrays, body_motions(person)))
    with pytest.raises(ValueError, match="no body"):
        unpack_motions(handed[0])
    memory = clip_memory(person, cfg, stored.__getitem__)
    masks, staged = {}, []
    for a in range(0, person.n_frames, 4):
        core = range(a, min(a + 4, person.n_frames))
        identify_frames(person, cfg, core, lambda m: masks.__setitem__(m.t, m), motions=stored.__getitem__,
                        memory=memory)
        complete_frames(person, cfg, core=core, on_frame=staged.append, motions=stored.__getitem__,
                        masks=masks.__getitem__, memory=memory)
    whole = []
    complete_frames(person, cfg, on_frame=whole.append)
    assert digest(staged) == digest(whole)


class _Behind:
    """A person's pair of meshes mirrored behind the camera."""

    def __init__(self, pair):
        self.pair = pair

    def meshes(self):
        v0, v1, faces, K0, K1 = self.pair.meshes()
        return v0 * [1, 1, -1], v1 * [1, 1, -1], faces, K0, K1

    def reversed(self):
        return _Behind(self.pair.reversed())


def test_a_pair_the_mesh_misses_falls_back_to_the_similarity(person):
    """A mesh that covers no pixel of the frame (here, behind the camera) gives no mesh motion: the rigid layer's."""
    from hoi.amodal.flow import DISFlow
    from hoi.amodal.pipeline import pair_motion

    a = (person.frame(0), person.target_mask(0), person.occluder_mask(0))
    b = (person.frame(1), person.target_mask(1), person.occluder_mask(1))
    f, bk = pair_motion(DISFlow(), PipelineConfig(), a, b, lambda: _Behind(body_pair(person, 0)))
    assert f.H is not None and bk.H is not None
    f, bk = pair_motion(DISFlow(), PipelineConfig(), a, b, lambda: body_pair(person, 0))
    assert isinstance(f, BodyMotion) and isinstance(bk, BodyMotion)


def test_a_persons_motions_hold_no_meshes(person):
    """A clip's motions stay referenced (the memory, a worker's cache): each holds its frame index, not vertices."""
    got = {}
    pair_motions(person, PipelineConfig(), range(person.n_frames - 1), lambda k, f, b: got.__setitem__(k, (f, b)))
    for k, (f, b) in got.items():
        assert f.pair.k == b.pair.k == k and not f.pair.reverse and b.pair.reverse
        assert not any(isinstance(v, np.ndarray) and v.size > 9 for m in (f, f.pair) for v in vars(m).values()
                       if v is not m.__dict__.get("_flow"))
