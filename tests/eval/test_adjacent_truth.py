"""The real suite's ceiling row: the hidden shape carried one frame from the true masks of t - 1 and t + 1."""
import numpy as np

from hoi.eval.amodal import adjacent_truth_shape


class _Truth:
    """Just what adjacent_truth_shape reads: the true amodal masks of a clip."""

    def __init__(self, masks):
        self.masks, self.n_frames = masks, len(masks)

    def gt_amodal(self, t):
        return self.masks[t]


def _box(t, flicker=False):
    m = np.zeros((80, 120), bool)
    m[20:60, 20 + 2 * t:60 + 2 * t] = True  # moves 2 px right a frame
    if flicker and t % 2 == 0:  # a part the annotation has in even frames only
        m[10:20, 30 + 2 * t:45 + 2 * t] = True
    return m


def test_a_moving_shape_is_carried_exactly():
    seq = _Truth([_box(t) for t in range(6)])
    for t in range(6):
        shape, truth = adjacent_truth_shape(seq, t), seq.gt_amodal(t)
        assert (shape ^ truth).sum() <= 0.01 * truth.sum(), t


def test_an_annotation_that_flickers_caps_it():
    """A part the annotation has in every other frame: carried from the neighbours, it is wrong in every frame (the
    in-sample fit bends to take part of it away, and no further)."""
    seq = _Truth([_box(t, flicker=True) for t in range(6)])
    for t in range(6):
        shape, truth = adjacent_truth_shape(seq, t), seq.gt_amodal(t)
        assert (shape & truth).sum() / (shape | truth).sum() < 0.95, t
