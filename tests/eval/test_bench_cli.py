"""`hoi bench amodal --suite real` without ../shared/data says it skipped; with a sequence, every row runs."""
import json
import shutil

import hoi.eval.amodal as amodal
from hoi.cli import main


def test_real_suite_skips_cleanly_without_shared_data(monkeypatch, capsys):
    monkeypatch.setattr(amodal, "shared_data", lambda: None)
    assert main(["bench", "amodal", "--suite", "real"]) == 0
    assert "skipped" in capsys.readouterr().out
    assert main(["bench", "amodal", "--suite", "grip"]) == 0
    assert "--suite grip: skipped" in capsys.readouterr().out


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


def test_a_seed_draws_the_real_suite_with_new_occluders(tmp_path):
    """--seed K composites the same footage under occluder tracks no constant was chosen on; seed 0 stays the
    development suite, under its old names."""
    import numpy as np

    from hoi.contract import encode_png, frame_name, load_sequence

    src = tmp_path / "data" / "davis-car-roundabout"
    for t in range(6):
        mask = np.zeros((60, 100), bool)
        mask[15:45, 20 + 3 * t:60 + 3 * t] = True
        frame = np.full((60, 100, 3), 90, np.uint8)
        frame[mask] = (200, 60, 60)
        for d, img in (("frames", frame), ("masks", mask)):
            (src / d).mkdir(parents=True, exist_ok=True)
            (src / d / frame_name(t)).write_bytes(encode_png(img))
    dev = amodal.real_suite(tmp_path / "w", tmp_path / "data")
    held = amodal.real_suite(tmp_path / "w", tmp_path / "data", seed=1)
    assert [d.name for d in dev] == ["car-roundabout-bars", "car-roundabout-hand"]
    assert [d.name for d in held] == ["car-roundabout-bars-seed1", "car-roundabout-hand-seed1"]
    for a, b in zip(dev, held):
        sa, sb = load_sequence(a), load_sequence(b)
        np.testing.assert_array_equal(sa.gt_amodal(3), sb.gt_amodal(3))  # the same target
        assert (sa.occluder_mask(3) != sb.occluder_mask(3)).any()  # behind another occluder
    grip = amodal.real_suite(tmp_path / "w", tmp_path / "data", occluders=("grip",))
    assert [d.name for d in grip] == ["car-roundabout-grip"] and load_sequence(grip[0]).occluder_mask(3).any()


def test_seed_is_for_the_suites_own_sequences(tiny_seq, capsys):
    assert main(["bench", "amodal", "--data", str(tiny_seq), "--seed", "2"]) == 2
    assert "--seed" in capsys.readouterr().err
    import pytest

    with pytest.raises(SystemExit):
        main(["bench", "amodal", "--seed", "-1"])
    assert "whole number >= 0" in capsys.readouterr().err


def test_speed_reports_the_median_of_its_runs(tiny_seq, tmp_path, capsys):
    """`hoi bench speed --repeat 3`: three runs in their own processes, the middle one reported; the machine's speed
    drifts, so the figures are checked for their relation, not their size."""
    out = tmp_path / "s.json"
    assert main(["bench", "speed", "--data", str(tiny_seq), "--repeat", "3", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert len(r["fps_runs"]) == 3 and all(f > 0 for f in r["fps_runs"])
    assert r["fps"] == sorted(r["fps_runs"])[1]
    assert "frames/s on one core (median of 3: " in capsys.readouterr().out


def test_a_benchmark_count_of_zero_is_refused_before_it_starts(capsys):
    """`hoi bench service --jobs 0` died on an IndexError, `--workers 0` waited forever on a stack with no worker, and
    `hoi bench recon --views 0` / `--iterations -1` trained for nothing."""
    import pytest

    for args in (["service", "--jobs", "0"], ["service", "--workers", "1", "0"], ["recon", "--views", "0"],
                 ["recon", "--iterations", "-1"]):
        with pytest.raises(SystemExit):
            main(["bench", *args])
        assert "a count is a whole number >= 1" in capsys.readouterr().err, args
