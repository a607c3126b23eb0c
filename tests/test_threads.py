"""Process settings: freed memory stays in the heap for the next frame's temporaries (glibc)."""
import os
import platform
import subprocess
import sys

import pytest

_FREE = """
import sys
import numpy as np
from hoi.threads import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * 4096
a = np.ones(16 << 20, np.uint8)  # above glibc's first mmap threshold, within any it can be given
before = rss()
del a
print(kept, (before - rss()) >> 20)
"""


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc"
                    or any(k.startswith("MALLOC_") or k == "GLIBC_TUNABLES" for k in os.environ),
                    reason="keep_freed_memory tunes glibc's malloc (and the environment has not tuned it already)")
def test_a_freed_block_is_kept_for_the_next_frame():
    def freed(mode):
        out = subprocess.run([sys.executable, "-c", _FREE, mode], capture_output=True, text=True, check=True).stdout
        kept, mb = out.split()
        return kept == "True", int(mb)

    assert freed("plain") == (False, 16)  # by default a block this large goes back to the kernel when freed
    kept, mb = freed("keep")
    assert kept and mb == 0
