"""A worker's memory of decoded input: bounded in bytes, per job, and never changed by a reader."""
import numpy as np
import pytest
from hoi.contract import describe_sequence, load_sequence, open_described


def test_decoded_cache_keeps_recent_arrays_within_its_budget():
    from services.worker import DecodedCache

    cache = DecodedCache(budget_bytes=3000)
    a, b = cache.of_job("a"), cache.of_job("b")
    a[("frames", 0)] = np.zeros(1000, np.uint8)
    b[("frames", 0)] = np.ones(1000, np.uint8)  # the same key of another job is another entry
    a[("frames", 1)] = np.zeros(1000, np.uint8)
    assert b[("frames", 0)][0] == 1 and len(a) == 2 and cache.size == 3000
    a[("frames", 2)] = np.zeros(1000, np.uint8)  # over budget: the least recently used, a's frame 0, goes
    assert a.get(("frames", 0)) is None and ("frames", 0) in b and cache.size == 3000
    DecodedCache(0).of_job("a")[("frames", 0)] = np.zeros(10)  # a zero budget keeps nothing


def test_a_sequence_decodes_each_file_once_and_hands_out_read_only_arrays(tiny_seq):
    from services.worker import DecodedCache

    view = DecodedCache(2**30).of_job("j")
    seq = open_described(tiny_seq, describe_sequence(load_sequence(tiny_seq)), decoded=view)
    first = seq.frame(3)
    assert seq.frame(3) is first and np.array_equal(first, load_sequence(tiny_seq).frame(3))
    with pytest.raises(ValueError, match="read-only"):
        first[0, 0] = 0
    seq.target_mask(3), seq.occluder_mask(3), seq.points(3)
    assert {k[0] for k in view} == {"frames", "target", "occluder", "points"}


def test_workers_sharing_a_cache_dir_each_keep_a_folder_of_their_own(tmp_path, monkeypatch):
    """HOI_CACHE_DIR shared by several worker processes: each keeps its inputs in hoi-cache-PID there (each removes
    its least recently used jobs, which another's chunk could still be reading), and what a dead process left
    there is removed as it is in the temporary directory."""
    import os
    import subprocess

    from services import worker
    from services.settings import settings

    monkeypatch.setenv("HOI_CACHE_DIR", str(tmp_path))
    settings.cache_clear()
    try:
        assert worker.input_cache("j1") == tmp_path / f"hoi-cache-{os.getpid()}" / "j1" / "input"
        dead = subprocess.Popen(["true"])
        dead.wait()
        (tmp_path / f"hoi-cache-{dead.pid}" / "j0" / "input").mkdir(parents=True)
        assert f"hoi-cache-{dead.pid}" in worker.remove_dead_dirs()  # (the temporary directory's dead go too)
        assert sorted(p.name for p in tmp_path.iterdir()) == [f"hoi-cache-{os.getpid()}"]
    finally:
        settings.cache_clear()
