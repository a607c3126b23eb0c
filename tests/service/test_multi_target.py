"""Several targets in one job through the service (`hoi stack up`, its own Redis database): the box and the figure
of `hoi synth --targets object,human` in one job give `hoi run`'s output byte for byte, whatever the chunking, the
flow stage computes each pair's flow once for both, and a single-target job is unchanged."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from local_stack import running_stack
from hoi.amodal.targets import run_input
from hoi.synth.multi import synth_targets

REDIS_DB = 9  # this module's own database on a shared Redis (test_web 10, test_client 12, test_service 13)


def _hoi(*args, env=None, timeout=240):
    base = {k: v for k, v in os.environ.items() if k not in ("HOI_URL", "HOI_API_KEY", "HOI_REDIS_URL", "REDIS_URL")}
    return subprocess.run([sys.executable, "-m", "hoi.cli", *map(str, args)], env={**base, **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with running_stack(tmp_path_factory, "multi-stack", REDIS_DB, workers="inpainting=2") as st:
        yield st


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A multi-target input and `hoi run`'s output of it."""
    d = tmp_path_factory.mktemp("multi")
    seq = synth_targets(d / "pair", frames=12, seed=5, size=(96, 128))
    run_input(seq, d / "local")
    return seq, d / "local"


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _assert_same_output(out: Path, local: Path, pngs: int):
    """Every file `hoi run` wrote, with the same bytes (its manifest records its own run); nothing else."""
    got, want = _files(out), _files(local)
    assert set(got) == set(want), set(got) ^ set(want)
    assert len([n for n in want if n.endswith(".png")]) == pngs
    for name in want:
        if name != "manifest.json":
            assert got[name] == want[name], name


def _submit_and_fetch(stack, seq, out, chunk_size, reconstruction=False):
    from services.client import Client

    with Client(stack.gateway_url) as c:
        job = c.submit(seq, chunk_size=chunk_size, reconstruction=reconstruction)
        done = c.wait(job["id"])
        c.fetch(job["id"], out)
    return done


@pytest.mark.parametrize("chunk_size", [5, 32])
def test_multi_target_job_equals_hoi_run(stack, pair, tmp_path, chunk_size):
    seq, local = pair
    job = _submit_and_fetch(stack, seq, tmp_path / "out", chunk_size)
    _assert_same_output(tmp_path / "out", local, pngs=2 * 3 * 12)  # per target: completed, amodal, occlusion
    assert sorted(p.name for p in (tmp_path / "out/completed").iterdir()) == ["box", "box.mp4", "person",
                                                                              "person.mp4"]
    assert [(t["name"], t["kind"]) for t in job["targets"]] == [("box", "object"), ("person", "human")]
    manifest = json.loads((tmp_path / "out/manifest.json").read_text())
    local_manifest = json.loads((local / "manifest.json").read_text())
    assert manifest["status"] == "succeeded" and manifest["frames"] == 12
    assert [t["self_consistency"] for t in manifest["targets"]] == \
        [t["self_consistency"] for t in local_manifest["targets"]]
    n = -(-12 // chunk_size)
    assert {s: v["chunks_done"] for s, v in job["progress"].items()} == \
        {"flow": n, "memory": 1, "masking": n, "inpainting": n, "reconstruction": 1}


def test_one_flow_chunk_covers_both_targets(stack, pair):
    """One flow chunk makes the pairs of both targets in one pass over the frames (shared_pair_motions, whose flow
    calls per pair tests/amodal/test_targets.py counts): its pairs are the clip's 11, not 22."""
    seq, _ = pair
    from services.client import Client

    with Client(stack.gateway_url) as c:
        job = c.wait(c.submit(seq, chunk_size=12, reconstruction=False)["id"])
    flow = job["progress"]["flow"]["per_chunk"][0]
    assert flow["frames_done"] == 11 and set(flow["steps"]) == {"read", "flow", "write"}


def test_each_object_target_gets_its_splat(stack, pair, tmp_path):
    seq, _ = pair
    recon = {"iterations": 10, "crop": 32, "sample_fps": 7.5, "hull_points": 300}
    _submit_and_fetch(stack, seq, tmp_path / "out", 6, reconstruction=recon)
    got = sorted(p.relative_to(tmp_path / "out").as_posix() for p in (tmp_path / "out/splat").rglob("*"))
    # the person is a human target with its body: its avatar, not a rigid splat
    assert got == ["splat/box", "splat/box/object.ply", "splat/box/object.splat", "splat/box/reconstruction.json",
                   "splat/box/turntable.mp4", "splat/person", "splat/person/avatar.mp4", "splat/person/avatar.npz",
                   "splat/person/avatar.ply", "splat/person/avatar.splat", "splat/person/reconstruction.json"]
    assert json.loads((tmp_path / "out/splat/box/reconstruction.json").read_text())["iterations"] == 10


def test_single_target_job_is_unchanged(stack, tiny_seq, tmp_path):
    run_input(tiny_seq, tmp_path / "local")
    job = _submit_and_fetch(stack, tiny_seq, tmp_path / "out", 5)
    _assert_same_output(tmp_path / "out", tmp_path / "local", pngs=3 * 16)
    assert "targets" not in json.loads((tmp_path / "out/manifest.json").read_text()) and job.get("targets") is None


def test_a_human_target_with_its_body_gets_its_avatar(stack, tmp_path):
    from hoi.splat.avatar import pose, read_avatar
    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(tmp_path / "human", frames=8, seed=2, size=(96, 128), target="human")
    _submit_and_fetch(stack, seq, tmp_path / "out", 4, reconstruction={"iterations": 10, "crop": 32,
                                                                        "sample_fps": 7.5})
    out = tmp_path / "out"
    assert {"avatar.npz", "avatar.ply", "avatar.splat", "avatar.mp4", "reconstruction.json"} <= \
        {p.name for p in out.iterdir()}
    assert not (out / "object.ply").exists()
    stats = json.loads((out / "reconstruction.json").read_text())
    assert stats["iterations"] == 10
    import numpy as np

    body = np.load(seq / "body.npz")["vertices"]
    assert np.isfinite(pose(read_avatar(out / "avatar.npz"), body[3]).means.detach().numpy()).all()


def test_human_target_with_body_plys_equals_hoi_run(stack, tmp_path):
    """body/ as one PLY per frame: the gateway keeps it as one job-wide body.npz for the workers, whose masks (the
    body's silhouette is the person's projected full shape) are the ones `hoi run` makes from the PLYs."""
    import numpy as np
    import trimesh
    from hoi.synth.scene import synth_sequence

    seq = synth_sequence(tmp_path / "human", frames=8, seed=1, size=(96, 128), target="human")
    z = np.load(seq / "body.npz")
    (seq / "body").mkdir()
    for t, v in enumerate(z["vertices"]):
        trimesh.Trimesh(v, z["faces"], process=False).export(seq / "body" / f"{t:05d}.ply")
    (seq / "body.npz").unlink()
    run_input(seq, tmp_path / "local")
    _submit_and_fetch(stack, seq, tmp_path / "out", 3)
    _assert_same_output(tmp_path / "out", tmp_path / "local", pngs=3 * 8)


@pytest.mark.parametrize("breakage, expected", [
    (lambda d: (d / "meta.json").write_text(json.dumps({"targets": [{"name": "../x", "prompt": "p", "kind": "object"}]})),
     r"meta.json: field 'targets[0].name' = '../x'"),
    (lambda d: shutil.rmtree(d / "masks/person/occluder"), "masks/person/occluder: missing mask directory"),
    (lambda d: shutil.copytree(d / "masks/box", d / "masks/cup"), "masks/cup: belongs to no target"),
])
def test_bad_multi_target_input_is_refused(stack, pair, tmp_path, breakage, expected):
    from services.client import Client, ServiceError

    bad = tmp_path / "pair"
    shutil.copytree(pair[0], bad)
    breakage(bad)
    before = httpx.get(stack.gateway_url + "/v1/jobs").json()["total"]
    with Client(stack.gateway_url) as c, pytest.raises(ServiceError) as e:
        c.submit(bad, chunk_size=4, reconstruction=False)
    # named as the caller named the directory; the gateway's own folder (hoi-upload-*) is not the caller's business
    assert e.value.status == 422 and f"{bad}/{expected}" in str(e.value) and "hoi-upload-" not in str(e.value)
    assert httpx.get(stack.gateway_url + "/v1/jobs").json()["total"] == before
