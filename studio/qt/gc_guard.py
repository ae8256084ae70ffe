"""Python's cyclic garbage collector runs only in the GUI thread while the window is open.

The collector runs in whichever thread happens to allocate when a threshold is crossed:
with the jobs' worker threads (export, tracking, building) allocating all the time, it can
free a Qt object that sat in a reference cycle from a worker thread, and Qt crashes (seen
once in the test suite: a segfault inside an export job's worker thread). So while the
window is open automatic collection is off, and a timer in the GUI thread collects each
generation when its count passes Python's own threshold (as pyqtgraph's GarbageCollector,
after Erik Janssens). Reference counting frees everything outside cycles at once, as usual.
"""

from __future__ import annotations

import gc

from PySide6.QtCore import QObject, QTimer

__all__ = ["GuiThreadCollector"]


class GuiThreadCollector(QObject):
    """Collect garbage cycles in the GUI thread only (see the module docstring).

    Parameters
    ----------
    interval_ms : how often the GUI thread checks the collector's counts
    parent : the QObject (usually the application) the timer lives with

    :meth:`close` turns automatic collection back on as it was, after a last collection.
    """

    def __init__(self, interval_ms: int = 500, parent: QObject | None = None):
        super().__init__(parent)
        self.threshold = gc.get_threshold()
        self._was_enabled = gc.isenabled()
        gc.disable()
        self.collections = 0
        self.timer = QTimer(self)
        self.timer.timeout.connect(self.check)
        self.timer.start(int(interval_ms))

    def check(self) -> None:
        """Collect the generations whose counts passed their thresholds (GUI thread)."""
        c0, c1, c2 = gc.get_count()
        t0, t1, t2 = self.threshold
        if c0 <= t0:
            return
        generation = 0
        if c1 > t1:
            generation = 2 if c2 > t2 else 1
        gc.collect(generation)
        self.collections += 1

    def close(self) -> None:
        """Stop the timer, collect once here, and give automatic collection back."""
        self.timer.stop()
        gc.collect()
        if self._was_enabled:
            gc.enable()
