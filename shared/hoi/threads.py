"""Thread limits of the processes that report per-core figures or share a machine's cores."""
from __future__ import annotations

import os
import sys

import cv2


def limit_threads() -> None:
    """One core: the figures are per core, and two workers on two cores must not fight over threads."""
    cv2.setNumThreads(1)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # torch reads OMP_NUM_THREADS when it is imported; one already imported is told directly (importing it here
    # would add its memory to runs that never use it)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
