"""The multi-target layout of the data contract: masks/<name>/target and masks/<name>/occluder per target that
meta.json lists (with its prompt and kind), per-target camera/<name>.json, points/<name>/ and gt/<name>/."""
import json
import shutil

import numpy as np
import pytest
from hoi.contract import InputError, list_targets, load_sequence


def _two_targets(src, d):
    """The tiny sequence as two targets: the box (occluded by the figure) and the figure (occluded by the box)."""
    shutil.copytree(src / "frames", d / "frames")
    for name, (tgt, occ) in (("box", ("target", "occluder")), ("figure", ("occluder", "target"))):
        shutil.copytree(src / "masks" / tgt, d / "masks" / name / "target")
        shutil.copytree(src / "masks" / occ, d / "masks" / name / "occluder")
    (d / "camera").mkdir()
    shutil.copy(src / "camera.json", d / "camera" / "box.json")
    (d / "points").mkdir()
    shutil.copytree(src / "points", d / "points" / "box")
    shutil.copytree(src / "gt" / "amodal", d / "gt" / "box" / "amodal")
    shutil.copytree(src / "gt" / "target_rgb", d / "gt" / "box" / "target_rgb")
    (d / "meta.json").write_text(json.dumps({"name": "pair", "fps": 15, "targets": [
        {"name": "box", "prompt": "a box", "kind": "object"},
        {"name": "figure", "prompt": "a person", "kind": "human"}]}))
    return d


@pytest.fixture
def multi(tiny_seq, tmp_path):
    return _two_targets(tiny_seq, tmp_path / "in")


def _meta(d, **change):
    meta = json.loads((d / "meta.json").read_text())
    meta.update(change)
    (d / "meta.json").write_text(json.dumps(meta))


def _target(d, i, **change):
    meta = json.loads((d / "meta.json").read_text())
    meta["targets"][i].update(change)
    for k, v in change.items():
        if v is None:
            del meta["targets"][i][k]
    (d / "meta.json").write_text(json.dumps(meta))


def test_each_target_opens_as_its_own_sequence(multi, tiny_seq):
    targets = list_targets(multi)
    assert [(t.name, t.prompt, t.kind) for t in targets] == [("box", "a box", "object"),
                                                              ("figure", "a person", "human")]
    box, fig = (load_sequence(multi, target=t.name) for t in targets)
    single = load_sequence(tiny_seq)
    assert (box.target, box.kind, box.prompt, box.name) == ("box", "object", "a box", "pair/box")
    assert (fig.target, fig.kind, fig.prompt, fig.name) == ("figure", "human", "a person", "pair/figure")
    assert (box.target_mask(3) == single.target_mask(3)).all() and (fig.target_mask(3) == single.occluder_mask(3)).all()
    assert (fig.occluder_mask(5) == single.target_mask(5)).all()
    assert box.camera is not None and np.allclose(box.camera.poses, single.camera.poses)
    assert box.points_files is not None and fig.camera is None and fig.points_files is None
    assert box.has_ground_truth() and not fig.has_ground_truth()
    assert (box.gt_amodal(2) == single.gt_amodal(2)).all()


def test_single_target_layout_is_its_one_default_target(tiny_seq):
    [t] = list_targets(tiny_seq)
    assert (t.name, t.prompt, t.kind) == (None, "a box", "object")
    seq = load_sequence(tiny_seq)
    assert seq.target is None and seq.name == "synth-3" and seq.gt_root == tiny_seq / "gt"


def test_targets_sharing_a_decoded_store_keep_their_own_masks(multi):
    store = {}
    box = load_sequence(multi, target="box")
    fig = load_sequence(multi, target="figure")
    box.decoded = fig.decoded = store
    a, b = box.target_mask(4), fig.target_mask(4)
    assert not (a == b).all() and (box.frame(4) is fig.frame(4))  # frames are shared, masks are not


def test_opening_needs_a_target_name(multi):
    with pytest.raises(InputError, match=r"meta.json: lists 2 targets \(box, figure\); name the one"):
        load_sequence(multi)
    with pytest.raises(InputError, match="no target named 'cup'"):
        load_sequence(multi, target="cup")
    assert load_sequence(multi, masks=False).n_frames == 16  # frames only (hoi segment, hoi view) need no target


@pytest.mark.parametrize("breakage, expected", [
    (lambda d: _target(d, 1, name="../up"), r"meta.json: field 'targets\[1\].name' = '../up'; expected"),
    (lambda d: _target(d, 1, name="a/b"), r"field 'targets\[1\].name' = 'a/b'"),
    (lambda d: _target(d, 1, name=""), r"field 'targets\[1\].name' = ''"),
    (lambda d: _target(d, 1, name=7), r"field 'targets\[1\].name' = 7"),
    (lambda d: _target(d, 1, name="occluder"), r"field 'targets\[1\].name' = 'occluder'"),
    (lambda d: _target(d, 1, name="Box"), r"field 'targets\[1\].name' = 'Box' repeats the name of targets\[0\]"),
    (lambda d: _target(d, 0, kind="robot"), r"field 'targets\[0\].kind' = 'robot'; expected 'object' or 'human'"),
    (lambda d: _target(d, 0, kind=None), r"field 'targets\[0\].kind' is missing"),
    (lambda d: _target(d, 1, prompt=" "), r"field 'targets\[1\].prompt' is missing or empty"),
    (lambda d: _target(d, 1, colour="red"), r"field 'targets\[1\]' has unknown field\(s\) \['colour'\]"),
    (lambda d: _meta(d, targets=[]), "field 'targets' must be a non-empty list"),
    (lambda d: _meta(d, targets={"box": "a box"}), "field 'targets' must be a non-empty list"),
    (lambda d: _meta(d, targets=["box"]), r"field 'targets\[0\]' must be an object"),
    (lambda d: shutil.rmtree(d / "masks/figure/occluder"), "masks/figure/occluder: missing mask directory"),
    (lambda d: (d / "masks/figure/target/00003.png").unlink(), "masks/figure/target: 15 masks for 16 frames"),
    (lambda d: shutil.copytree(d / "masks/box", d / "masks/cup"), "masks/cup: belongs to no target meta.json lists"),
    (lambda d: shutil.copytree(d / "masks/box/target", d / "masks/target"), "masks/target: the single-target layout's"),
    (lambda d: shutil.copy(d / "camera/box.json", d / "camera.json"), "camera.json: the single-target layout's"),
    (lambda d: shutil.copy(d / "camera/box.json", d / "camera/cup.json"), "camera/cup.json: belongs to no target"),
    (lambda d: shutil.copytree(d / "points/box", d / "points/cup"), "points/cup: belongs to no target"),
    (lambda d: shutil.rmtree(d / "camera"), "points/box: point clouds given without camera/box.json"),
    (lambda d: (d / "masks/box/occluder/00002.png").write_bytes(b"junk"), "masks/box/occluder/00002.png"),
])
def test_bad_multi_target_input_is_named(multi, breakage, expected):
    breakage(multi)
    with pytest.raises(InputError, match=expected):
        for t in ("box", "figure"):
            load_sequence(multi, target=t)


def test_a_broken_target_is_found_when_another_is_opened(multi):
    """Folders are checked for every target whichever is opened, so a job's submission refuses the input whole."""
    shutil.rmtree(multi / "masks/figure/target")
    with pytest.raises(InputError, match="masks/figure/target: missing mask directory"):
        load_sequence(multi, target="box")


def test_single_target_kind_is_checked(tiny_seq, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(tiny_seq, d)
    _meta(d, kind="human")
    assert load_sequence(d).kind == "human"
    _meta(d, kind="dog")
    with pytest.raises(InputError, match="meta.json: field 'kind' = 'dog'"):
        load_sequence(d)


def test_targets_with_dots_in_their_names_get_a_preview_each(tmp_path):
    """completed/<name>.mp4 for names like box.1 and box.2 (with_suffix would have made both completed/box.mp4)."""
    import numpy as np
    from hoi.contract import OutputWriter

    with OutputWriter(tmp_path / "out", targets=["box.1", "box.2"]) as w:
        for name in ("box.1", "box.2"):
            for t in range(2):
                w.write_frame(t, np.zeros((8, 8, 4), np.uint8), np.zeros((8, 8), bool), np.zeros((8, 8), bool),
                              target=name)
        w.manifest["status"] = "succeeded"
        w.finish(5.0)
    assert sorted(p.name for p in (tmp_path / "out" / "completed").iterdir()) == ["box.1", "box.1.mp4", "box.2",
                                                                                 "box.2.mp4"]
