"""A one-line progress display for the command line (only on a terminal)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressLine:
    """``progress(done, total)`` callback that redraws ``\\r<label>: done/total (pct) rate``
    on ``stream`` at most ten times a second, when ``stream`` is a terminal; silent
    otherwise (pipes, logs, tests). Call :meth:`close` to end the line."""

    def __init__(self, label: str, unit: str = "", stream: TextIO | None = None):
        self.label = label
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.perf_counter()
        self._last = 0.0
        self._drawn = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and done < total:
            return
        self._last = now
        pct = f" ({100 * done / total:.0f}%)" if total else ""
        rate = done / (now - self._t0) if now > self._t0 else 0.0
        per = f" {rate:.0f} {self.unit}/s" if self.unit else ""
        self.stream.write(f"\r{self.label}: {done}/{total}{pct}{per}   ")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self.enabled and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
