"""`hoi view` serves the input frames of a run from a video.mp4: right in any order, and under concurrent requests
(the input is loaded once and its reader decodes in sequence, one request at a time)."""
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
from conftest import video_clip
from local_stack import hoi_view
from hoi.amodal.pipeline import run_sequence
from hoi.contract import load_sequence


def test_view_serves_a_video_inputs_frames_in_any_order_and_at_once(tiny_seq, tmp_path, monkeypatch):
    clip = video_clip(tiny_seq, tmp_path / "clip", 16)
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    manifest = run_sequence("clip", out)  # named relative to here; the manifest keeps where it is
    assert manifest["status"] == "succeeded" and manifest["input"] == str(clip.resolve())
    seq = load_sequence(clip)
    expected = [seq.frame(t).copy() for t in range(16)]
    with hoi_view(out, cwd="/") as (_, base):
        def frame(t: int) -> np.ndarray:
            r = httpx.get(f"{base}/v1/jobs/local/input/frames/{t}", timeout=30)
            r.raise_for_status()
            return cv2.cvtColor(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

        order = [9, 3, 15, 0, 8, 8, 1, 14]  # backwards and forwards
        assert all(np.array_equal(frame(t), expected[t]) for t in order)
        with ThreadPoolExecutor(8) as pool:
            ts = list(range(15, -1, -1)) * 2
            assert all(np.array_equal(got, expected[t]) for t, got in zip(ts, pool.map(frame, ts)))
        r = httpx.get(f"{base}/v1/jobs/local/input/frames/16", timeout=30)
        assert r.status_code == 404 and "frames 0..15" in r.json()["detail"]
        # the input changed since it was loaded: read again, not the frames of before
        vw = cv2.VideoWriter(str(clip / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, expected[0].shape[1::-1])
        for t in range(8):
            vw.write(cv2.cvtColor(np.ascontiguousarray(expected[t][::-1]), cv2.COLOR_RGB2BGR))
        vw.release()
        again = load_sequence(clip, check_masks=False, masks=False)
        assert again.n_frames == 8 and np.array_equal(frame(3), again.frame(3))
        r = httpx.get(f"{base}/v1/jobs/local/input/frames/10", timeout=30)
        assert r.status_code == 404 and "frames 0..7" in r.json()["detail"]
