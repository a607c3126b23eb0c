"""Several targets in one run (hoi.amodal.targets): outputs per target, one manifest, each pair's flow computed on
each target's box, and each target's output the same bytes as a one-target run of that target."""
import hashlib
import json
import shutil
import sys
from pathlib import Path

import pytest
from hoi.amodal.pipeline import PipelineConfig
from hoi.amodal.targets import run_input
from hoi.contract import InputError

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_multi_target_contract import _two_targets  # noqa: E402


def tree_hash(d: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(d.rglob("*.png")):
        h.update(p.relative_to(d).as_posix().encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def inputs(tiny_seq, tmp_path_factory):
    d = tmp_path_factory.mktemp("targets")
    multi = _two_targets(tiny_seq, d / "multi")
    # the figure's target alone, in the single-target layout: the box's masks swapped, no camera or points
    fig = d / "figure"
    shutil.copytree(tiny_seq / "frames", fig / "frames")
    shutil.copytree(tiny_seq / "masks" / "occluder", fig / "masks" / "target")
    shutil.copytree(tiny_seq / "masks" / "target", fig / "masks" / "occluder")
    (fig / "meta.json").write_text(json.dumps({"prompt": "a person", "fps": 15}))
    return multi, fig


def test_each_target_is_written_under_its_name_as_a_one_target_run_writes_it(inputs, tiny_seq, tmp_path):
    multi, fig = inputs
    m = run_input(multi, tmp_path / "multi")
    run_input(tiny_seq, tmp_path / "box")
    run_input(fig, tmp_path / "figure")
    out = tmp_path / "multi"
    assert sorted(p.name for p in out.iterdir()) == ["completed", "manifest.json", "masks"]
    assert sorted(p.name for p in (out / "completed").iterdir()) == ["box", "box.mp4", "figure", "figure.mp4"]
    for name in ("box", "figure"):
        assert len(list((out / "completed" / name).glob("*.png"))) == 16
        assert tree_hash(out / "completed" / name) == tree_hash(tmp_path / name / "completed")
        for kind in ("amodal", "occlusion"):
            assert tree_hash(out / "masks" / name / kind) == tree_hash(tmp_path / name / "masks" / kind)
    assert m["status"] == "succeeded" and m["frames"] == 16 and "prompt" not in m
    assert [(t["name"], t["prompt"], t["kind"]) for t in m["targets"]] == [("box", "a box", "object"),
                                                                           ("figure", "a person", "human")]
    assert json.loads((out / "manifest.json").read_text())["targets"][1]["self_consistency"] is not None


def test_each_target_flows_on_the_box_around_it(inputs, tmp_path, monkeypatch):
    """Per frame pair, one flow each way on the box around each target in both frames (what a one-target run of it
    computes, so its output does not depend on the others; targets with the same box share it); with raw flow as the
    motion, the whole frame."""
    from hoi.amodal.btf_warping import flow_box
    from hoi.contract import load_sequence
    from hoi.models import backends

    calls = []
    make = backends.make_flow

    def recording(name):
        flow = make(name)
        return lambda a, b, box=None: calls.append(box) or flow(a, b, box)

    monkeypatch.setattr(backends, "make_flow", recording)
    run_input(inputs[0], tmp_path / "out")
    seqs = [load_sequence(inputs[0], target=name) for name in ("box", "figure")]
    expected = []
    for k in range(15):
        boxes = [flow_box([s.target_mask(k), s.target_mask(k + 1)]) for s in seqs]
        assert None not in boxes
        expected += [box for j, box in enumerate(boxes) if box not in boxes[:j] for _ in range(2)]
    assert calls == expected and len(set(calls)) > 1 and len(calls) > 2 * 15  # the targets' boxes differ at times
    calls.clear()
    run_input(inputs[0], tmp_path / "raw", config=PipelineConfig(motion="flow"))
    assert calls == [None] * (2 * 15 * 2)  # an in-process run with raw flow flows each target on its own


def test_a_bad_target_fails_the_run_leaving_only_the_manifest(inputs, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(inputs[0], bad)
    (bad / "masks/figure/occluder/00004.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="masks/figure/occluder/00004.png"):
        run_input(bad, tmp_path / "out")
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["manifest.json"]
    assert json.loads((tmp_path / "out/manifest.json").read_text())["status"] == "failed"
