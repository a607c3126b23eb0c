"""`hoi view` serves the input frames of a run from a video.mp4: right in any order, and under concurrent requests
(the input is loaded once and its reader decodes in sequence, one request at a time)."""
import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
from conftest import video_clip
from local_stack import hoi, hoi_view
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
    with hoi_view(out, cwd="/") as (_, base, _):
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
        def rewrite(n):
            vw = cv2.VideoWriter(str(clip / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, expected[0].shape[1::-1])
            for t in range(n):
                vw.write(cv2.cvtColor(np.ascontiguousarray(expected[t][::-1]), cv2.COLOR_RGB2BGR))
            vw.release()

        rewrite(16)
        again = load_sequence(clip, check_masks=False, masks=False)
        assert again.n_frames == 16 and np.array_equal(frame(3), again.frame(3))
        rewrite(8)  # no longer the input the output was made from: not served as if it were
        r = httpx.get(f"{base}/v1/jobs/local/input/frames/3", timeout=30)
        assert r.status_code == 409 and "8 frames of 128 x 96, but" in r.json()["detail"], r.text


def test_the_page_runs_only_its_own_scripts_and_an_outputs_files_are_data(tiny_seq, tmp_path):
    """The page keeps its API key in the browser's storage for its origin: no framing, scripts only from its own
    files, and a file of the output served as data (an .html or .svg there would otherwise run on that origin);
    a link out of the output is not listed; a name with '#' is a link that works."""
    out = tmp_path / "out"
    assert run_sequence(tiny_seq, out)["status"] == "succeeded"
    (out / "x.html").write_text("<script>document.title = localStorage.getItem('hoi.apiKey')</script>")
    (out / "a#b.txt").write_text("mine")
    (out / "outside").symlink_to(tiny_seq / "meta.json")
    (out / os.fsdecode(b"\xff.txt")).write_text("a name no URL carries")  # the listing was a 500 (quote() of it)
    with hoi_view(out) as (_, base, _):
        page = httpx.get(base + "/", timeout=30)
        csp = page.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "frame-ancestors 'none'" in csp and "'unsafe-inline'" not in csp
        assert page.headers["x-content-type-options"] == "nosniff" and page.headers["x-frame-options"] == "DENY"
        html = httpx.get(base + "/files/x.html", timeout=30)
        assert html.status_code == 200 and html.headers["content-security-policy"].startswith("sandbox")
        listed = {a["name"]: a["url"] for a in httpx.get(base + "/v1/jobs/local/artifacts", timeout=30).json()["artifacts"]}
        assert "outside" not in listed and httpx.get(base + "/files/outside", timeout=30).status_code == 404
        assert httpx.get(base + listed["a#b.txt"], timeout=30).text == "mine"
        assert httpx.get(base + "/docs", timeout=30).status_code == 404
        assert len(listed) > 10 and not any(name.endswith(".txt") and name != "a#b.txt" for name in listed)
        (out / "manifest.json").rename(out / "manifest.aside")  # moved away while served (or being replaced)
        r = httpx.get(base + "/v1/jobs/local", timeout=30)
        assert r.status_code == 404 and "manifest.json: not found" in r.json()["detail"], r.text


def test_another_sites_page_can_not_reach_hoi_view_or_post_to_it(tiny_seq, tmp_path):
    """Bound to this machine, hoi view answers only for its names (DNS rebinding), and a browser's cross-site POST
    is refused (the gateway's too, through the same middleware)."""
    out = tmp_path / "out"
    assert run_sequence(tiny_seq, out)["status"] == "succeeded"
    with hoi_view(out) as (_, base, _):
        port = base.rsplit(":", 1)[1]
        assert httpx.get(base + "/v1/jobs/local", timeout=30).status_code == 200
        assert httpx.get(base + "/v1/jobs/local", headers={"Host": f"evil.example:{port}"}, timeout=30).status_code == 400
        r = httpx.post(base + "/v1/jobs", headers={"Origin": "http://evil.example"}, timeout=30)
        assert r.status_code == 403 and "evil.example" in r.json()["detail"]
        # behind a proxy that rewrites Host, the name it was asked for is the page's
        proxied = httpx.post(base + "/v1/jobs", timeout=30, headers={"Origin": "https://hoi.example",
                                                                    "X-Forwarded-Host": "hoi.example"})
        assert proxied.status_code == 405
        assert httpx.post(base + "/v1/jobs", timeout=30).status_code == 405  # not a browser: its own answer


def test_view_refuses_what_is_not_a_runs_output_naming_its_manifest(tmp_path):
    import pytest
    from hoi.contract import InputError
    from services.view import make_app

    for text in ("garbage{", "[1, 2]", '{"name": "my app", "start_url": "/"}'):
        (tmp_path / "manifest.json").write_text(text)
        with pytest.raises(InputError, match=f"{tmp_path / 'manifest.json'}: not the manifest of a run"):
            make_app(tmp_path)


def test_a_fetched_output_shows_the_input_given_with_input(tiny_seq, tmp_path):
    """A fetched job's manifest names no local input: without --input the frames' answer says to give it; with it
    they come from there; an input of another length is refused at the start, naming both counts."""
    import json
    import subprocess
    import sys

    out = tmp_path / "out"
    assert run_sequence(tiny_seq, out)["status"] == "succeeded"
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["input"]  # as `hoi jobs fetch` writes it: the service's record, which knows no local path
    (out / "manifest.json").write_text(json.dumps(manifest))
    with hoi_view(out) as (_, base, said):
        r = httpx.get(f"{base}/v1/jobs/local/input/frames/0", timeout=30)
        assert r.status_code == 404 and "--input" in r.json()["detail"]
        assert "names no input" in said.readline()
    with hoi_view(out, "--input", tiny_seq) as (_, base, _):
        r = httpx.get(f"{base}/v1/jobs/local/input/frames/3", timeout=30)
        got = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(got, load_sequence(tiny_seq).frame(3))
    short = video_clip(tiny_seq, tmp_path / "short", 8)
    r = subprocess.run([sys.executable, "-m", "hoi.cli", "view", str(out), "--input", str(short)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "8 frames of 128 x 96" in r.stderr and "made from an input of 16 frames of 128 x 96" in r.stderr


def test_a_port_in_use_or_a_host_that_does_not_resolve_is_an_error_before_any_url(tiny_seq, tmp_path):
    """The URL was printed first, then uvicorn failed to bind: a script waiting for that line got a dead address."""
    import socket

    run_sequence(tiny_seq, tmp_path)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        r = hoi("view", tmp_path, "--port", taken.getsockname()[1], timeout=60)
    assert r.returncode == 2 and "cannot listen there" in r.stderr and "http://" not in r.stdout, r.stdout + r.stderr
    r = hoi("view", tmp_path, "--host", "256.1.1.1", timeout=60)
    assert r.returncode == 2 and "cannot listen there" in r.stderr and "http://" not in r.stdout, r.stdout + r.stderr


def test_an_input_changed_since_the_run_is_not_served_as_its_frames(tiny_seq, tmp_path):
    """The manifest's input, rewritten since (another hoi synth into it): its frames were served beside the output
    as if they were its input, where --input DIR checks the same thing and refuses."""
    import shutil

    from hoi.synth.scene import synth_sequence

    seq, out = tmp_path / "seq", tmp_path / "out"
    shutil.copytree(tiny_seq, seq)
    run_sequence(seq, out)
    synth_sequence(seq, frames=4, size=(120, 160), seed=5)
    with hoi_view(out) as (_, base, _):
        r = httpx.get(f"{base}/v1/jobs/local/input/frames/0", timeout=30)
        assert r.status_code == 409 and "4 frames of 160 x 120, but" in r.json()["detail"], r.text
