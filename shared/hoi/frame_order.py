"""The order of an input's per-frame files: defined apart from contract.py, so that body.py (which contract.py reads
body/ with) takes its meshes in the same order without importing contract.py back."""
from __future__ import annotations

import re
from pathlib import Path


def in_order(paths) -> list[Path]:
    """Files in frame order: the numbers in their names compare as numbers (ffmpeg's %d.png writes 0.png, 1.png,
    ... 10.png, which text order would take as 0, 1, 10, 11, ..., 2), the name itself breaks ties. Hidden files
    (macOS's ._00000.png beside 00000.png) are not frames and are left out."""
    return sorted((p for p in paths if not p.name.startswith(".")),
                  key=lambda p: ([int(s) if s.isdecimal() else s for s in re.split(r"(\d+)", p.name)], p.name))


def list_plys(d: Path) -> list[Path]:
    """The PLY files of d (points/, body/) in frame order, .ply in any case, as frames' extensions are."""
    return in_order(p for p in d.iterdir() if p.suffix.lower() == ".ply")
