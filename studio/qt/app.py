"""Start the studio's window: ``studio``, ``studio PROJECT``, ``studio --demo``, and
``studio [--demo | PROJECT] --screenshot FILE`` (render the window to a PNG and exit; works
with ``QT_QPA_PLATFORM=offscreen``).

:func:`main` accepts what the CLI (:mod:`studio.cli.main`) hands over when no subcommand is
given -- an ``argparse.Namespace`` -- or a list of strings (parsed with
:func:`add_arguments`). It reads these attributes, each optional:

``project``    path of a ``.studio.json`` to open
``demo``       open the bundled demo session (generated on first use)
``screenshot`` write the window to this PNG and exit

Nothing here imports Qt at module level, so the CLI may import :func:`add_arguments`.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

SCREENSHOT_SIZE = (1600, 1000)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the window's options (``project``, ``--demo``, ``--screenshot``) to a parser."""
    parser.add_argument("project", nargs="?", default=None, help="a project (.studio.json) to open")
    parser.add_argument(
        "--demo", action="store_true", help="open the bundled demo session (made on first use)"
    )
    parser.add_argument(
        "--screenshot",
        metavar="FILE",
        default=None,
        help="render the window to FILE (PNG) and exit (works with QT_QPA_PLATFORM=offscreen)",
    )
    return parser


def build_parser() -> argparse.ArgumentParser:
    return add_arguments(
        argparse.ArgumentParser(prog="studio", description="Stimulus Studio: the window")
    )


def _options(args: argparse.Namespace | Sequence[str] | None) -> argparse.Namespace:
    if args is None:
        args = sys.argv[1:]
    if isinstance(args, argparse.Namespace):
        ns = args
    else:
        ns = build_parser().parse_args(list(args))
    project = getattr(ns, "project", None) or getattr(ns, "path", None)
    return argparse.Namespace(
        project=None if project is None else Path(project),
        demo=bool(getattr(ns, "demo", False)),
        screenshot=None if getattr(ns, "screenshot", None) is None else Path(ns.screenshot),
    )


def _process_events(ms: int = 100) -> None:
    from PySide6.QtCore import QCoreApplication, QThread

    end = time.monotonic() + ms / 1000
    while time.monotonic() < end:
        QCoreApplication.processEvents()
        QThread.msleep(10)


def prepare_for_screenshot(window: Any) -> None:
    """Put something in every panel: a labelled frame on the canvas, the current model,
    the first panels raised; wait for background jobs (thumbnails) to finish."""
    doc = window.ctx.document
    if doc.current_clip_id is None and doc.clips:
        doc.set_current(doc.clips[0].id, doc.current_frame)
    cid = doc.current_clip_id
    if cid is not None and not doc.is_labelled(cid, doc.current_frame):
        lab = doc.labelled_frames(cid)
        if lab:
            doc.set_current_frame(lab[len(lab) // 2])
    if doc.current_model is None and doc.models:
        doc.set_current_model(next(iter(doc.models)))
    for dock in getattr(window, "_first_docks", {}).values():
        dock.raise_()
    window.ctx.jobs.wait_all(60.0)
    _process_events(400)
    window.ctx.jobs.wait_all(60.0)
    _process_events(200)


def save_screenshot(window: Any, path: Path) -> tuple[int, int]:
    """Grab the window to ``path`` (PNG); returns (width, height)."""
    pix = window.grab()
    path.parent.mkdir(parents=True, exist_ok=True)
    if not pix.save(str(path), "PNG"):
        raise OSError(f"cannot write the screenshot {path}")
    return pix.width(), pix.height()


def main(args: argparse.Namespace | Sequence[str] | None = None) -> int:
    """Open the window (see the module docstring); returns the exit code."""
    opts = _options(args)
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    from studio.qt.context import StudioContext
    from studio.qt.main_window import APP_NAME, MainWindow

    app = QApplication.instance() or QApplication([sys.argv[0] if sys.argv else "studio"])
    app.setApplicationName(APP_NAME)
    app.setOrganizationName("StimulusStudio")
    from studio.qt.gc_guard import GuiThreadCollector

    # garbage cycles (Qt objects among them) are freed in the GUI thread, never in a job's
    collector = GuiThreadCollector(parent=app)
    shot = opts.screenshot
    ctx = StudioContext(show_dialogs=shot is None)
    kwargs: dict[str, Any] = {}
    tmp = None
    if shot is not None:  # leave the user's settings and autosaves alone
        tmp = tempfile.TemporaryDirectory(prefix="studio-shot-")
        kwargs["settings"] = QSettings(
            os.path.join(tmp.name, "settings.ini"), QSettings.Format.IniFormat
        )
        kwargs["autosave_dir"] = Path(tmp.name) / "autosave"
    window = MainWindow(ctx, **kwargs)

    previous_hook = sys.excepthook

    def hook(exc_type, exc, tb):  # an exception in a slot: a message, not a dead window
        if shot is not None or not issubclass(exc_type, Exception):
            previous_hook(exc_type, exc, tb)
            return
        exc.__traceback__ = tb
        ctx.report_error("Unexpected error", exc)

    sys.excepthook = hook
    if shot is not None:
        ctx.error_reported.connect(
            lambda title, msg, details: print(f"{title}: {msg}\n{details}", file=sys.stderr)
        )
        window.resize(*SCREENSHOT_SIZE)
    window.show()
    ok = True
    # after a crash, the unsaved work comes first (not offered for a screenshot)
    recovered = shot is None and window.offer_recovery()
    if recovered:
        pass
    elif opts.demo:
        ok = window.open_demo(wait=True)
    elif opts.project is not None:
        ok = window.open_project(opts.project, ask_save=False)
    if shot is None:
        try:
            return int(app.exec())
        finally:
            sys.excepthook = previous_hook
            collector.close()
    try:
        prepare_for_screenshot(window)
        w, h = save_screenshot(window, shot)
        print(f"wrote {shot} ({w}x{h})")
        return 0 if ok else 1
    finally:
        window.shutdown()
        window.hide()  # (not close(): that would ask about unsaved changes)
        collector.close()
        sys.excepthook = previous_hook
        if tmp is not None:
            # QSettings writes lazily (and again when it is destroyed): write it now, so
            # nothing re-creates the folder after it is removed
            window.settings.sync()
            tmp.cleanup()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
