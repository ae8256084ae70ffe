"""Make the documentation screenshots of the window (docs/images/) on the demo session:
the overview, the labelling panel in the middle of labelling a frame, the model panel.

    QT_QPA_PLATFORM=offscreen .venv/bin/python tests/qt/make_screenshots.py docs/images
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np


def main(out: Path) -> None:
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from PySide6.QtCore import QRectF, QSettings
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication([])
    from studio.qt.app import _process_events, prepare_for_screenshot, save_screenshot
    from studio.qt.context import StudioContext
    from studio.qt.main_window import MainWindow
    from studio.qt.panels.labelling import nearest_labelled

    tmp = Path(tempfile.mkdtemp(prefix="studio-shots-"))
    ctx = StudioContext(show_dialogs=False)
    ctx.error_reported.connect(lambda *a: print("error:", *a, file=sys.stderr))
    settings = QSettings(str(tmp / "settings.ini"), QSettings.Format.IniFormat)
    w = MainWindow(ctx, autosave_dir=tmp / "autosave", settings=settings)
    w.resize(1600, 1000)
    w.show()
    if not w.open_demo(wait=True):
        raise SystemExit("the demo session could not be opened")
    prepare_for_screenshot(w)
    save_screenshot(w, out / "window-overview.png")

    # labelling in progress: half the points of an unlabelled frame, the next one ringed,
    # a point hovered, some suggested frames in the strip, zoomed on the face
    doc = ctx.document
    cid = doc.current_clip_id
    lab = w.panels["Labelling"]
    f = 57
    doc.set_current_frame(f)
    pts = np.array(doc.get_landmarks(cid, nearest_labelled(doc, cid, f)))
    pts[36:] = np.nan
    doc.set_landmarks(cid, f, pts)
    lab.set_suggested(cid, [5, 33, 57, 101, 127])
    lab.canvas.view.setRange(QRectF(80, 70, 230, 230), padding=0)
    lab.canvas.hover = 30
    lab.canvas.redraw()
    _process_events(300)
    save_screenshot(w.docks["Labelling"], out / "labelling-panel.png")

    w.docks["Model"].raise_()
    mp = w.panels["Model"]
    mp.mode_box.setCurrentIndex(1)
    mp._step = 12  # +3 sd
    mp._render_step()
    _process_events(100)
    save_screenshot(w.docks["Model"], out / "model-panel.png")
    w.shutdown()
    w.hide()
    del app


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/images"))
