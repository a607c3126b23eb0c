"""`hoi bench amodal --suite real` without ../shared/data says it skipped; with a sequence, every row runs."""
import json
import shutil

import hoi.eval.amodal as amodal
from hoi.cli import main


def test_real_suite_skips_cleanly_without_shared_data(monkeypatch, capsys):
    monkeypatch.setattr(amodal, "shared_data", lambda: None)
    assert main(["bench", "amodal", "--suite", "real"]) == 0
    assert "skipped" in capsys.readouterr().out


def test_real_rows_run_on_a_given_sequence(tiny_seq, tmp_path, capsys):
    out = tmp_path / "r.json"
    rows = ["ours", "propagation, flow on occluder-free frames (oracle)",
            "ceiling: hidden shape from t±1's true masks, registered in-sample"]
    assert main(["bench", "amodal", "--suite", "real", "--data", str(tiny_seq), "--json", str(out)]
                + [a for row in rows for a in ("--row", row)]) == 0
    r = json.loads(out.read_text())
    assert set(r["rows"]) == set(rows)
    for row in r["rows"].values():
        assert 0 <= row["coverage"] <= 100 and row["psnr_claimed"] > 0
    # exact synthetic masks change from frame to frame only as the box moves: the ceiling is above the method there
    assert r["rows"][rows[2]]["iou"] > max(r["rows"]["ours"]["iou"], 97.0)
    assert "| sequence | method |" in capsys.readouterr().out


def test_a_rows_copy_is_made_under_work_never_beside_the_given_sequence(tiny_seq, tmp_path):
    data = tmp_path / "mine"
    shutil.copytree(tiny_seq, data)
    out = tmp_path / "r.json"
    assert main(["bench", "amodal", "--data", str(data), "--row", "ours, noisy masks", "--work", str(tmp_path / "w"),
                 "--json", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "r.json", "w"]
    assert (tmp_path / "w" / "mine-noisy-masks" / "meta.json").is_file()
    assert json.loads(out.read_text())["rows"]["ours, noisy masks"]["iou"] > 50
