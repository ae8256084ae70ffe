"""CPU seconds per main-window construction, as the Qt tests build it, with the wheel guard
installed per value widget, application-wide (as before), or left out (issue 12).

Each round makes a :class:`studio.qt.main_window.MainWindow` over a session with a clip,
models A and B and a track (tests/qt/preview_data.py, made once in a temporary folder),
shows it, raises the Parameters panel (its per-mode sliders), lets the events settle,
closes and deletes it: the work a Qt test's window fixture does. ``--variant``:

* ``per-widget`` (default): the studio's :func:`studio.qt.widgets.install_wheel_guard`
  (the style's polish hands each value widget to the guard, whose filter sits on those
  widgets only);
* ``app-wide``: the guard as it was up to 7a78d66, one event filter on the application
  (every event of every object through Python), reproduced here;
* ``none``: no guard at all (what the guard costs, either way, is the difference).

Printed: the CPU time (process_time, every thread) per round, median and minimum, and
how many events an application-wide filter sees in one more, untimed, window. The machine
is shared: run the variants in turns, several times, and compare medians of the same
minutes (one process per variant: a process keeps the style it installed).

Usage: ``QT_QPA_PLATFORM=offscreen .venv/bin/python bench/qt_window_cost.py [--rounds 8]
[--variant per-widget|app-wide|none]``.
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _machine import ROOT, load_average, print_machine

sys.path.insert(0, str(ROOT))  # tests.qt.preview_data


VARIANTS = ("per-widget", "app-wide", "none")


def one_window(data, folder: Path) -> None:
    from PySide6.QtWidgets import QApplication

    from tests.qt.preview_data import close_main_window, session_main_window

    w = session_main_window(data, folder)
    w.show()
    for _ in range(3):
        QApplication.processEvents()
    w.docks["Parameters"].raise_()  # the per-mode sliders shown and polished
    QApplication.processEvents()
    close_main_window(w)
    QApplication.processEvents()
    gc.collect()


def app_wide_guard():
    """The application-wide wheel guard of 7a78d66 (studio/qt/widgets.py then)."""
    from PySide6.QtCore import QEvent, QObject, Qt

    from studio.qt.widgets import _VALUE_WIDGETS, _is_scroll_bar, in_scroll_area

    class AppWideGuard(QObject):
        def eventFilter(self, obj, ev):  # noqa: N802 - Qt override
            t = ev.type()
            if t == QEvent.Type.Wheel:
                if (
                    isinstance(obj, _VALUE_WIDGETS)
                    and not _is_scroll_bar(obj)
                    and not obj.hasFocus()
                    and in_scroll_area(obj)
                ):
                    ev.ignore()
                    return True
            elif t == QEvent.Type.Polish:
                if isinstance(obj, _VALUE_WIDGETS) and not _is_scroll_bar(obj):
                    if obj.focusPolicy() == Qt.FocusPolicy.WheelFocus:
                        obj.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
            return False

    return AppWideGuard()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--variant", choices=VARIANTS, default="per-widget")
    args = ap.parse_args()
    from PySide6.QtCore import QObject
    from PySide6.QtWidgets import QApplication

    import studio
    import studio.qt.main_window as MW

    app = QApplication.instance() or QApplication(["bench"])
    print_machine(
        ("Qt platform", app.platformName()),
        ("Qt style", app.style().name()),
        ("studio timed", str(Path(studio.__file__).parent)),
        ("wheel guard", args.variant),
    )
    if args.variant == "app-wide":
        old = app_wide_guard()
        MW.install_wheel_guard = lambda: app.installEventFilter(old)
    elif args.variant == "none":
        MW.install_wheel_guard = lambda: None
    from tests.qt.preview_data import make_preview_data

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        data = make_preview_data(folder / "data")
        one_window(data, folder)  # imports, first-use work
        times = []
        for _ in range(args.rounds):
            c = time.process_time()
            one_window(data, folder)
            times.append(time.process_time() - c)

        class Count(QObject):
            n = 0

            def eventFilter(self, obj, ev):  # noqa: N802 - Qt override
                Count.n += 1
                return False

        counter = Count()  # one more round, counted, not timed
        app.installEventFilter(counter)
        one_window(data, folder)
        app.removeEventFilter(counter)
    print(
        f"{args.variant}: CPU s per window median {statistics.median(times):.3f}, "
        f"min {min(times):.3f} ({' '.join(f'{t:.3f}' for t in times)})"
    )
    print(f"events an application-wide filter sees in one window: {Count.n}")
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
