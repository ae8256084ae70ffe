"""Issue 9 point 5 in the window: the wheel over an unfocused slider / spin box / combo box
of a scrollable panel changes nothing (it scrolls the panel); every change of the document
marks the title unsaved; ``--screenshot`` leaves no folder in the temp directory."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QApplication

from tests.qt.events import send_wheel
from tests.qt.preview_data import close_main_window, session_main_window


@pytest.fixture
def pwindow(qtbot, preview_data, tmp_path):
    """A main window over a session with a clip, models A and B and a track."""
    w = session_main_window(preview_data, tmp_path)
    w.ask = lambda *a, **k: pytest.fail("unexpected question")
    w.show()
    qtbot.waitExposed(w)
    w.docks["Parameters"].raise_()
    QApplication.processEvents()
    yield w
    close_main_window(w)


def wheel(widget, notches: int) -> None:
    """``notches`` wheel steps (down when negative) over the middle of ``widget``."""
    for _ in range(abs(notches)):
        send_wheel(widget, up=notches > 0)
    QApplication.processEvents()


def test_wheel_over_unfocused_controls_changes_nothing(pwindow):
    panel = pwindow.panels["Parameters"]
    doc = pwindow.document
    before = doc.manipulation
    row = panel.mode_rows["shape"][0]
    others = [row.offset, row.gain, panel.shape_gain.slider, panel.shape_gain.spin]
    others.append(panel.target_combo)
    pwindow.panels["Export"].setFocus()
    for w in others:
        assert not w.hasFocus()
        assert w.focusPolicy() == Qt.FocusPolicy.StrongFocus  # the wheel gives no focus
        wheel(w, -15)
        assert not w.hasFocus()
    assert doc.manipulation == before
    assert row.offset.value() == 0 and panel.target_combo.currentIndex() == 0
    assert not doc.dirty and "*" not in pwindow.windowTitle()
    # focused, the wheel works as before (and the change marks the title)
    row.offset.setFocus()
    assert row.offset.hasFocus()
    wheel(row.offset, -3)
    assert doc.manipulation.mode_offsets("shape", 1)[0] < 0
    assert doc.dirty and pwindow.windowTitle().startswith("Untitled*")


def test_the_wheel_is_left_to_the_panel(pwindow):
    """An unfocused control leaves the event unaccepted, which is what makes QApplication
    hand a real (spontaneous) wheel event on to the parents: the scroll area scrolls.
    (A synthetic event is never propagated by Qt, so this checks the hand-over.)"""
    panel = pwindow.panels["Parameters"]
    slider = panel.mode_rows["shape"][0].offset

    pwindow.panels["Export"].setFocus()
    assert not send_wheel(slider, up=False) and slider.value() == 0
    slider.setFocus()
    assert send_wheel(slider, up=False) and slider.value() < 0


def edits(doc, data):
    """Changes of every kind a session has (each one undoable)."""
    cid = doc.current_clip_id
    yield "a gain", lambda: doc.set_manipulation(shape_gain=1.5)
    yield "a mode offset", lambda: doc.set_mode_offset("shape", 0, -0.5)
    yield "a landmark", lambda: doc.set_landmarks(cid, 3, data.points[3])
    yield "a point", lambda: doc.set_point(cid, 5, 0, [10.0, 12.0])
    yield "the person", lambda: doc.update_clip(cid, person="someone else")
    yield "the track", lambda: doc.set_track(cid, None)
    yield "a model removed", lambda: doc.remove_model("B")


def test_every_change_marks_the_title(pwindow, preview_data):
    doc = pwindow.document
    title = pwindow.windowTitle()
    assert "*" not in title
    for what, change in edits(doc, preview_data):
        doc.undo_stack.set_clean()
        assert "*" not in pwindow.windowTitle(), what
        change()
        assert doc.dirty, what
        assert pwindow.windowTitle().startswith("Untitled*"), what
        doc.undo()
        assert "*" not in pwindow.windowTitle(), what  # back to the saved state


def test_a_change_through_a_panel_marks_the_title(pwindow):
    panel = pwindow.panels["Parameters"]
    panel.shape_gain.spin.setValue(1.75)
    assert pwindow.document.manipulation.shape_gain == 1.75
    assert pwindow.windowTitle().startswith("Untitled*")


def test_screenshot_leaves_no_folder_in_the_temp_dir(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, TMPDIR=str(tmp), QT_QPA_PLATFORM="offscreen", HOME=str(tmp_path))
    shot = tmp_path / "shot.png"
    r = subprocess.run(
        [sys.executable, "-m", "studio.qt.app", "--screenshot", str(shot)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert shot.exists()
    assert sorted(p.name for p in tmp.iterdir()) == []
