"""hjgym's one progress bar: tqdm on a terminal, a few plain lines anywhere else.

Written to a file or a CI log, a tqdm bar pours hundreds of carriage-return updates into one line.
`progress_bar` gives tqdm as usual when stderr is a terminal; otherwise the same bar, refreshed at
most every 30 seconds, each refresh on a line of its own (a caller's ``mininterval``, a terminal's
redraw rate, applies only where it is longer).
"""

from __future__ import annotations

import math
import sys
import time

__all__ = ["progress_bar"]


class _Lines:
    """A text stream for tqdm that turns its redraws into plain lines: the first, then at most one
    every ``interval`` seconds, and the bar's end (once)."""

    def __init__(self, stream, interval: float):
        self.stream, self.interval = stream, interval
        self._last, self._at = "", -math.inf

    def write(self, text: str) -> int:
        line = text.replace("\r", "").strip()
        now = time.monotonic()
        finished = "100%" in line
        if line and line != self._last and (finished or now - self._at >= self.interval):
            self.stream.write(line + "\n")
            self._last, self._at = line, now
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(**kwargs):
    """A ``tqdm`` bar with ``kwargs`` (``total``, ``desc``, ``unit``, ...), plain lines off a terminal."""
    from tqdm.auto import tqdm

    stream = kwargs.get("file", sys.stderr)
    if not (hasattr(stream, "isatty") and stream.isatty()):
        interval = kwargs["mininterval"] = max(float(kwargs.get("mininterval", 0.0)), 30.0)
        kwargs.update(file=_Lines(stream, interval), ascii=True, dynamic_ncols=False, ncols=kwargs.get("ncols", 100))
    return tqdm(**kwargs)
