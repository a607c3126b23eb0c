"""The hoi command on a multi-target input: hoi synth --targets, hoi run (with --reconstruct), hoi eval."""
import json

from hoi.cli import main


def test_synth_run_reconstruct_and_eval_each_target(tmp_path, capsys):
    seq, out = tmp_path / "seq", tmp_path / "out"
    assert main(["synth", str(seq), "--targets", "object,human", "--frames", "8", "--size", "96x72"]) == 0
    assert "occlusion ratio of person" in capsys.readouterr().out
    recon = tmp_path / "recon.json"
    recon.write_text(json.dumps({"iterations": 10, "crop": 32, "hull_points": 300, "max_gaussians": 500}))
    assert main(["run", str(seq), "--out", str(out), "--quiet", "--reconstruct", "--recon-config", str(recon)]) == 0
    assert sorted(p.name for p in (out / "splat").iterdir()) == ["box", "person"]
    assert (out / "splat/box/object.splat").is_file() and (out / "splat/person/avatar.npz").is_file()
    manifest = json.loads((out / "manifest.json").read_text())
    assert [t["reconstruction"]["iterations"] for t in manifest["targets"]] == [10, 10]
    capsys.readouterr()
    assert main(["eval", str(seq), str(out), "--json", str(tmp_path / "s.json")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("box: IoU") and lines[1].startswith("person: IoU")
    scores = json.loads((tmp_path / "s.json").read_text())
    assert sorted(scores) == ["box", "person"] and all(s["frames"] == 8 for s in scores.values())


def test_eval_of_a_single_target_output_is_unchanged(tiny_seq, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(tiny_seq), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", str(tiny_seq), str(out), "--json", str(tmp_path / "s.json")]) == 0
    assert capsys.readouterr().out.startswith("IoU ")
    assert json.loads((tmp_path / "s.json").read_text())["frames"] == 16


def test_a_targets_reconstruction_that_fails_is_in_its_entry(tmp_path, capsys):
    """Three frames give the box one training view: the completion of both targets succeeded, the box's splat did
    not, and the box's entry of the manifest says why (the run stops there, with the command's error)."""
    seq, out = tmp_path / "seq", tmp_path / "out"
    assert main(["synth", str(seq), "--targets", "object,human", "--frames", "3", "--size", "96x72"]) == 0
    assert main(["run", str(seq), "--out", str(out), "--quiet", "--reconstruct"]) == 2
    assert "1 training view(s)" in capsys.readouterr().err
    manifest = json.loads((out / "manifest.json").read_text())
    box, person = manifest["targets"]
    assert manifest["status"] == "succeeded" and box["name"] == "box"
    assert box["reconstruction"]["status"] == "failed" and "1 training view(s)" in box["reconstruction"]["error"]
    assert "reconstruction" not in person and sorted(p.name for p in (out / "completed").iterdir()) == [
        "box", "box.mp4", "person", "person.mp4"]
