"""Settings of the processes that run the pipeline: thread limits where they report per-core figures or share a
machine's cores, and how freed memory is kept."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

import cv2

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def limit_threads() -> None:
    """One core: the figures are per core, and two workers on two cores must not fight over threads."""
    cv2.setNumThreads(1)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # torch reads OMP_NUM_THREADS when it is imported; one already imported is told directly (importing it here
    # would add its memory to runs that never use it)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def keep_freed_memory() -> bool:
    """Keep freed blocks in the process's heap instead of handing them back to the kernel (glibc; elsewhere nothing
    changes and it returns False).

    Each frame makes temporaries of 1-20 MB (the warped window, the attention's logits, the memory's canvases).
    glibc gives such a block back when it is freed (by its mmap and trim thresholds), so the next frame's is
    faulted in and zeroed by the kernel again. Kept, blackswan-hand at 854x480 ran 1.1x as fast with the same peak
    memory (BENCHMARKS.md, session 11): what is kept is what the next frame reuses."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):  # no C library by that name, or not glibc
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # blocks up to 256 MB from the heap (glibc before 2.35 takes at most 32 MB). Without either, the trim threshold
    # is left alone: set by itself it turns glibc's adaptive mmap threshold off, and every large block is mapped
    # afresh (3.4 frames/s against 6.0)
    if not (mallopt(_M_MMAP_THRESHOLD, 256 << 20) or mallopt(_M_MMAP_THRESHOLD, 32 << 20)):
        return False
    return bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))  # the heap's top given back only past 1 GB free
