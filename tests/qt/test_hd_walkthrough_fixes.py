"""The desktop studio walked through on HD footage (speaker-f, 720p; session five): a test
per fault found, each failing before its fix, and beside some a test of what the fix keeps
(a name the user chose, the hue of a darkened colour)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.qt.panels.export import ExportPanel


@pytest.fixture
def export_panel(qtbot, panel_ctx, tmp_path):
    panel_ctx.document._set_path(tmp_path / "proj" / "p.studio.json")  # stimuli/ beside it
    p = ExportPanel(panel_ctx)
    qtbot.addWidget(p)
    p.show()
    p.renderer_combo.setCurrentIndex(p.renderer_combo.findData("cpu"))
    return p


def test_after_an_export_the_suggested_name_still_follows_the_gains(
    qtbot, export_panel, panel_ctx, tmp_path
):
    doc, panel = panel_ctx.document, export_panel
    doc.set_manipulation(shape_gain=1.5)
    first = tmp_path / "proj" / "stimuli" / f"{doc.current_clip_id}_shape1.5.mp4"
    assert panel.out_edit.text() == str(first)
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert panel_ctx.errors == [] and first.is_file()
    assert panel.out_edit.text() == str(first)  # (what was written stays shown)
    doc.set_manipulation(shape_gain=2.0)  # the next stimulus: a new name, not a replace
    assert panel.out_edit.text() == str(first.with_name(f"{doc.current_clip_id}_shape2.mp4"))


def test_a_name_the_user_chose_stays_after_an_export(qtbot, export_panel, panel_ctx, tmp_path):
    doc, panel = panel_ctx.document, export_panel
    mine = tmp_path / "mine.mp4"
    panel.out_edit.setText(str(mine))
    panel.out_edit.textEdited.emit(str(mine))
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert panel_ctx.errors == [] and mine.is_file()
    doc.set_manipulation(shape_gain=2.0)
    assert panel.out_edit.text() == str(mine)


def test_an_export_onto_the_clips_own_video_is_refused(export_panel, panel_ctx):
    doc, panel = panel_ctx.document, export_panel
    video = doc.current_clip.path
    before = video.read_bytes()
    panel.set_output_path(video)
    panel.export_button.click()
    assert panel.job is None
    assert len(panel_ctx.errors) == 1
    title, message = panel_ctx.errors[0]
    assert title == "Cannot export" and str(video) in message and "own video" in message
    assert video.read_bytes() == before


def test_a_long_manipulated_title_wraps_inside_its_view(qtbot, panel_ctx):
    from PySide6.QtWidgets import QApplication

    from studio.qt.panels.tracking import TrackingPanel

    panel = TrackingPanel(panel_ctx)
    qtbot.addWidget(panel)
    panel.resize(1000, 650)  # (each view ~330 px wide, as at 1080p beside the docks)
    panel.show()
    qtbot.waitExposed(panel)
    doc = panel_ctx.document
    doc.set_manipulation(
        shape_gain=1.5, pose_gain=0.5, transfer_target="B", transfer_mode="map", delay_frames=2
    )
    panel.render_now()
    QApplication.processEvents()
    view = panel.manipulated_view
    full = "Manipulated (α 1.5, β 1, pose 0.5, map onto B, over time; model only)"
    assert view.title.text == full and view.title.toolTip() == full
    shown = view.title.item.toPlainText()
    assert "\n" in shown or "\u2028" in shown  # wrapped onto lines ...
    assert " ".join(shown.split()) == full  # ... with every word kept
    assert view.title.item.boundingRect().width() <= view.width()  # and inside the view
    panel.resize(2400, 650)  # room enough: one line again
    QApplication.processEvents()
    assert view.title.item.toPlainText() == full


def _colours(text: str) -> list[tuple[int, int, int]]:
    import re

    out = []
    for h in re.findall(r"color:\s*#([0-9a-fA-F]{6}|[0-9a-fA-F]{3})\b", text):
        if len(h) == 3:
            h = "".join(c * 2 for c in h)
        out.append((int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)))
    return out


def test_every_hint_and_coloured_word_in_the_panels_is_readable(window, demo_clip_path, demo_clip):
    """Each colour a panel's label sets (its style sheet or its rich text) has at least
    4.5:1 contrast against what is behind it, and no hint is set below 11 px (the dlib
    licence note was #a0a0a0 at 10 px: 2.3:1; the frame-selection note yellow: 1.3:1)."""
    import re

    from PySide6.QtGui import QPalette
    from PySide6.QtWidgets import QApplication, QLabel

    from studio.qt.panels.style import contrast
    from studio.qt.widgets import ResultLine

    cid = window.import_video(demo_clip_path, person="astronaut")
    window.ctx.jobs.wait_all(10)
    doc = window.document
    panel = window.panels["Labelling"]
    half = demo_clip.points[3].copy()
    half[40:] = np.nan
    doc.set_landmarks(cid, 3, half)  # (a partly labelled frame: the orange state)
    for f in (5, 9):
        doc.set_landmarks(cid, f, demo_clip.points[f])
    panel.select_frames([5, 9])  # the frame-selection note
    doc.set_current_frame(3)
    QApplication.processEvents()
    assert panel.frames_label.text() and "labelled 40/68" in panel.state_label.text()
    w = QApplication.palette().color(QPalette.ColorRole.Window)
    window_rgb = (w.red(), w.green(), w.blue())
    checked = 0
    for label in window.findChildren(QLabel):
        if any(isinstance(p, ResultLine) for p in _ancestors(label)):
            continue  # (studio/qt/widgets.py's, reported)
        sheet = label.styleSheet()
        bg = re.search(r"background(?:-color)?:\s*#([0-9a-fA-F]{6})", sheet)
        back = (
            window_rgb if bg is None else tuple(int(bg.group(1)[i : i + 2], 16) for i in (0, 2, 4))
        )
        for c in _colours(sheet) + _colours(label.text()):
            assert contrast(c, back) >= 4.5, (label.text()[:60], sheet, c)
            checked += 1
        size = re.search(r"font-size:\s*(\d+)px", sheet)
        assert size is None or int(size.group(1)) >= 11, (label.text()[:60], sheet)
    assert checked >= 8  # (the hints, the licence note, the state, the selection note)


def _ancestors(w):
    p = w.parentWidget()
    while p is not None:
        yield p
        p = p.parentWidget()


def test_readable_keeps_the_hue_and_reaches_the_contrast():
    from studio.qt.panels.style import contrast, readable

    assert contrast((0, 0, 0), (255, 255, 255)) == pytest.approx(21.0)
    assert contrast((119, 119, 119), (255, 255, 255)) == pytest.approx(4.48, abs=0.01)
    light, dark = (239, 239, 239), (53, 53, 53)
    for rgb in [(255, 214, 10), (52, 199, 89), (255, 45, 185), (160, 160, 160)]:
        for bg in (light, dark):
            h = readable(rgb, bg)
            out = tuple(int(h[i : i + 2], 16) for i in (1, 3, 5))
            assert contrast(out, bg) >= 4.5
    assert readable((0, 0, 0), light) == "#000000"  # already readable: unchanged
    y = readable((255, 214, 10), light)  # yellow darkened: red stays above green above blue
    r, g, b = (int(y[i : i + 2], 16) for i in (1, 3, 5))
    assert r > g > b


def test_one_frame_of_delay_is_one_frame(qtbot, panel_ctx):
    from studio.qt.panels.parameters import ParametersPanel, manipulation_summary

    panel = ParametersPanel(panel_ctx)
    qtbot.addWidget(panel)
    doc = panel_ctx.document
    doc.set_manipulation(delay_frames=1)
    assert panel.delay_spin.text() == "1 frame"
    assert manipulation_summary(doc.manipulation).endswith("delay 1 frame")
    doc.set_manipulation(delay_frames=3)
    assert panel.delay_spin.text() == "3 frames"
    assert manipulation_summary(doc.manipulation).endswith("delay 3 frames")


def test_the_suggested_name_tells_per_mode_and_render_conditions_apart(
    export_panel, panel_ctx, tmp_path
):
    """At gain 1.5 with shape mode 2 at +1.2 sd the panel proposed the plain gain-1.5
    stimulus's name (so 'Replace it?'): the name now carries what else differs."""
    doc, panel = panel_ctx.document, export_panel
    stem = doc.current_clip_id
    d = tmp_path / "proj" / "stimuli"
    doc.set_manipulation(shape_gain=1.5)
    assert panel.out_edit.text() == str(d / f"{stem}_shape1.5.mp4")
    doc.set_manipulation(shape_mode_offsets=np.array([0.0, 1.2]))
    assert panel.out_edit.text() == str(d / f"{stem}_shape1.5_s2+1.2.mp4")
    doc.set_manipulation(appearance_mode_gains=np.array([1.0, 1.0, 2.0]), delay_frames=2)
    assert panel.out_edit.text() == str(d / f"{stem}_shape1.5_s2+1.2_a3x2_delay2.mp4")
    panel.render_combo.setCurrentIndex(panel.render_combo.findData("model"))
    assert panel.out_edit.text() == str(d / f"{stem}_shape1.5_s2+1.2_a3x2_delay2_model.mp4")
    doc.set_manipulation(shape_mode_offsets=np.array([0.5, 0.5, 0.5, 0.5, 0.5]))
    name = Path(panel.out_edit.text()).name
    assert name.startswith(f"{stem}_shape1.5_modes-") and name.endswith("_delay2_model.mp4")


def test_while_the_clip_is_tracked_the_views_say_so(qtbot, panel_ctx, monkeypatch):
    """During Track clip (17 s on speaker-f) the re-rendered and manipulated views said
    'Not tracked yet. Press Track clip' beside the running progress bar."""
    import threading

    import studio.pipeline.track as pipeline_track
    from studio.errors import Cancelled
    from studio.qt.panels.tracking import TrackingPanel

    release = threading.Event()

    def slow_track_video(video_path, model, init_points=None, progress=None, cancel=None):
        while not release.wait(0.01):
            if cancel is not None and cancel():
                break
        raise Cancelled()

    monkeypatch.setattr(pipeline_track, "track_video", slow_track_video)
    doc = panel_ctx.document
    doc.set_track("clip", None)
    panel = TrackingPanel(panel_ctx)
    qtbot.addWidget(panel)
    panel.show()
    panel.render_now()

    def said():
        return (
            panel.rerendered_view.message.textItem.toPlainText(),
            panel.manipulated_view.message.textItem.toPlainText(),
        )

    assert all(m.startswith("Not tracked yet") for m in said())
    panel.track_button.click()
    panel.render_now()
    assert all(m.startswith("Tracking …") for m in said())
    assert panel.tracking_clip() == "clip"
    release.set()
    qtbot.waitUntil(lambda: panel.job is None, timeout=10000)
    panel.render_now()
    assert all(m.startswith("Not tracked yet") for m in said())  # (cancelled: as before)


def test_the_status_bar_counts_a_running_job(window, qtbot):
    """The status bar showed a bar and 'Auto-landmark suggested frames…' but not how far
    the batch had got."""
    import threading
    import time

    release = threading.Event()

    import studio.qt.jobs as jobs_mod

    def job(progress=None, cancel=None):
        for k in range(3):  # (spaced: the runner passes one report per interval)
            time.sleep(jobs_mod._PROGRESS_INTERVAL_S + 0.02)
            progress(k + 1, 20)
        release.wait(10)
        return None

    window.ctx.jobs.start("Auto-landmark suggested frames", job)
    qtbot.waitUntil(lambda: " 3 / 20" in window.job_status.label.text(), timeout=5000)
    assert window.job_status.label.text() == "Auto-landmark suggested frames\u2026 3 / 20"
    release.set()
    assert window.ctx.jobs.wait_all(10)


def test_a_maximised_window_gives_the_video_panels_their_share(session_window, qtbot):
    """Maximised from 1600 to 1920 px, all 320 px went to the right dock (the settings
    800 px wide, the three video views as small as before)."""
    from PySide6.QtWidgets import QApplication

    w = session_window
    w.resize(1600, 1000)
    for _ in range(5):
        QApplication.processEvents()
    left, right = w.docks["Tracking"], w.docks["Export"]
    left.raise_()
    right.raise_()
    QApplication.processEvents()
    share = left.width() / (left.width() + right.width())
    assert 0.6 < share < 0.8  # (the window's 70 / 30 start)
    for width in (1920, 1760, 1840):  # (the right docks above their minimum width)
        w.resize(width, 1000)
        qtbot.wait(200)  # (the share is restored once the window's layout settled)
        now = left.width() / (left.width() + right.width())
        assert abs(now - share) < 0.01, (width, share, now)
        share = now


def test_a_result_lines_time_and_failure_are_readable(qtbot):
    """The result line's time stamp (was #888: 3.2:1 on the window colour) and a failed
    job's red both have at least 4.5:1 against the window."""
    import re

    from studio.qt.panels.style import contrast, window_rgb
    from studio.qt.widgets import ResultLine

    line = ResultLine()
    qtbot.addWidget(line)
    for ok in (True, False):
        line.show_result("exported", "/tmp/out.mp4", ok=ok)
        colours = _colours(line.text())
        assert len(colours) == (1 if ok else 2)
        for c in colours:
            assert contrast(c, window_rgb()) >= 4.5, (ok, c)
    assert re.search(r"\d\d:\d\d", line.text())
