"""hoi synth --targets object,human: the box and the figure holding it, both targets of one sequence, each hidden by
the other, with exact ground truth per target in the multi-target layout."""
import hashlib

import numpy as np
import pytest
from hoi.contract import list_targets, load_sequence
from hoi.synth.multi import synth_targets


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    return synth_targets(tmp_path_factory.mktemp("pair") / "seq", frames=10, seed=4, size=(96, 128))


def test_both_targets_in_the_multi_target_layout(pair):
    assert [(t.name, t.kind) for t in list_targets(pair)] == [("box", "object"), ("person", "human")]
    box, person = load_sequence(pair, target="box"), load_sequence(pair, target="person")
    assert box.camera is not None and box.points_files is not None and box.body is None
    assert person.body is not None and person.body.n_frames == 10 and person.points_files is None
    assert np.allclose(person.camera.poses, np.eye(4)) and np.allclose(person.camera.K, box.camera.K)
    assert box.has_ground_truth() and person.has_ground_truth()
    exact = np.load(pair / "gt/person/body.npz")["vertices"]
    given = person.body.all_vertices()
    assert exact.shape == given.shape and 0 < np.abs(exact - given).mean() < 0.1  # an estimator's, a few cm off


def test_ground_truth_is_exact_and_each_is_hidden_by_the_other(pair):
    box, person = load_sequence(pair, target="box"), load_sequence(pair, target="person")
    hidden = {"box": 0, "person": 0}
    for t in range(10):
        assert (box.target_mask(t) == person.occluder_mask(t)).all()
        assert (person.target_mask(t) == box.occluder_mask(t)).all()
        for seq in (box, person):
            vis, amodal = seq.target_mask(t), seq.gt_amodal(t)
            assert not (vis & ~amodal).any()  # what shows is part of the whole
            assert not (amodal & ~vis & ~seq.occluder_mask(t)).any()  # what is hidden lies under the other
            assert (seq.gt_target_rgb(t)[vis] == seq.frame(t)[vis]).all()  # the target alone looks the same
            hidden[seq.target] += int((amodal & ~vis).sum())
    assert hidden["box"] > 0 and hidden["person"] > 0


def test_deterministic_and_checked(pair, tmp_path):
    again = synth_targets(tmp_path / "again", frames=10, seed=4, size=(96, 128))
    digest = lambda d: hashlib.sha256(b"".join(p.relative_to(d).as_posix().encode() + p.read_bytes()
                                                for p in sorted(d.rglob("*")) if p.is_file())).hexdigest()
    assert digest(again) == digest(pair)
    one = synth_targets(tmp_path / "one", kinds=["human"], frames=3, size=(48, 64))
    assert [t.name for t in list_targets(one)] == ["person"] and not (one / "points").exists()
    for bad in ([], ["object", "object"], ["robot"]):
        with pytest.raises(ValueError, match="expected object and/or human"):
            synth_targets(tmp_path / "bad", kinds=bad, frames=2)
