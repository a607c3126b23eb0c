"""Progress bars for every command: tqdm's own on a terminal. Without one (a log file, CI, a pipe) tqdm would still
redraw its line ten times a second with carriage returns, which a log keeps as one line of thousands; there each bar
writes a plain line when it starts, at most every LOG_SECONDS, and when it ends."""
from __future__ import annotations

import re
import sys

LOG_SECONDS = 30.0


class _Lines:
    """A file for tqdm that writes each of its redraws as a line of its own (and no line twice in a row)."""

    def __init__(self, f):
        self.f, self.last = f, None

    def write(self, s: str) -> None:
        for line in re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", s).replace("\r", "\n").split("\n"):
            line = line.rstrip()
            if line and line != self.last:
                self.f.write(line + "\n")
                self.last = line

    def flush(self) -> None:
        self.f.flush()


def bar(iterable=None, **kw):
    """tqdm(iterable, **kw), with what a log needs when the bar's file (stderr by default) is no terminal: one bar
    per line (position 0, no cursor escapes), plain ASCII, a fixed width and a redraw every LOG_SECONDS at most."""
    from tqdm import tqdm

    f = kw.pop("file", None) or sys.stderr
    if kw.get("disable") or getattr(f, "isatty", lambda: False)():
        return tqdm(iterable, file=f, **kw)
    kw.pop("dynamic_ncols", None)
    kw["position"] = 0  # with several bars at once tqdm places each on a line of its own by cursor escapes
    return tqdm(iterable, file=_Lines(f), mininterval=LOG_SECONDS, maxinterval=LOG_SECONDS, ascii=True, ncols=100,
                **kw)
