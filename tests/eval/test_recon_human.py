"""hoi bench recon --target human at a toy size: every row trains an avatar and is scored on held-out frames and
on held-out poses that lie further from the training poses."""
from hoi.eval.recon_human import ROWS, UPPER, bench_recon_human, format_recon_human


def test_human_recon_bench_rows_and_splits():
    r = bench_recon_human(frames=16, views=4, iterations=30, crop=32, size=(72, 96), initial=200, max_gaussians=400)
    assert list(r["rows"]) == list(ROWS) and UPPER in r["rows"]
    assert r["held_out_poses"] == list(range(12, 16)) and max(r["train_frames"]) < 12
    assert not set(r["train_frames"]) & set(r["held_out_frames"])
    for v in r["rows"].values():
        assert v["held_out_frames"]["frames"] == len(r["held_out_frames"]) and v["held_out_poses"]["frames"] == 4
        assert 5 < v["held_out_poses"]["psnr_m"] < 60
    assert r["pose_distance"]["held_out_poses"] > r["pose_distance"]["held_out_frames"] > 0
    assert "held-out poses" in format_recon_human(r)
