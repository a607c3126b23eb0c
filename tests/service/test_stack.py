"""`hoi stack down` stops what `hoi stack up` started, and nothing else: a pid recorded before a reboot may name
another process by then."""
import subprocess
from pathlib import Path

import pytest
from services import stack


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="no /proc: down can't tell a reused pid there")
def test_down_stops_its_own_processes_and_not_one_that_took_a_recorded_pid(tmp_path):
    mine = subprocess.Popen(["sleep", "60"], start_new_session=True)
    other = subprocess.Popen(["sleep", "60"], start_new_session=True)
    try:
        s = stack.Stack(tmp_path, "t", {}, "")
        s.processes = [{"name": "gateway", "pid": mine.pid, "started": stack._started(mine.pid)},
                       # as if `up` had started a process with this pid before a reboot: another start time
                       {"name": "flow1", "pid": other.pid, "started": stack._started(other.pid) - 1}]
        s.save()
        assert stack.down(tmp_path) == ["gateway"]
        assert mine.wait(timeout=15) is not None and other.poll() is None
        assert not (tmp_path / stack.STATE_FILE).exists()
    finally:
        for p in (mine, other):
            p.kill()
            p.wait()
