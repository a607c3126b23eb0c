"""`hoi bench amodal --suite real` without ../shared/data says it skipped; with a sequence, every row runs."""
import json

import hoi.eval.amodal as amodal
from hoi.cli import main


def test_real_suite_skips_cleanly_without_shared_data(monkeypatch, capsys):
    monkeypatch.setattr(amodal, "shared_data", lambda: None)
    assert main(["bench", "amodal", "--suite", "real"]) == 0
    assert "skipped" in capsys.readouterr().out


def test_real_rows_run_on_a_given_sequence(tiny_seq, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["bench", "amodal", "--suite", "real", "--data", str(tiny_seq), "--json", str(out),
                 "--row", "ours", "--row", "propagation, flow on occluder-free frames (oracle)"]) == 0
    r = json.loads(out.read_text())
    assert set(r["rows"]) == {"ours", "propagation, flow on occluder-free frames (oracle)"}
    for row in r["rows"].values():
        assert 0 <= row["coverage"] <= 100 and row["psnr_claimed"] > 0
    assert "| sequence | method |" in capsys.readouterr().out
