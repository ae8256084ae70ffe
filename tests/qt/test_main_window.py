"""The main window: title, menus and history, first-run page, save/close/reopen, autosave
recovery after a crash, errors as messages."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from PySide6.QtWidgets import QMessageBox

from studio.document import Autosaver, Document, find_recoverable

B = QMessageBox.StandardButton


def test_first_run_page_until_a_video_is_imported(window, demo_clip_path):
    assert window.welcome.isVisible() and not window.docks["Labelling"].isVisible()
    assert window.docks["Model"].isVisible()
    assert window.windowTitle() == "Untitled \u2014 Stimulus Studio"
    assert not window.act_undo.isEnabled() and not window.act_import_lm.isEnabled()
    window.import_video(demo_clip_path, person="astronaut")
    assert window.welcome.isHidden() and window.docks["Labelling"].isVisible()
    assert window.windowTitle() == "Untitled* \u2014 Stimulus Studio"
    assert window.act_undo.text() == "&Undo Add clip astronaut"
    window.act_undo.trigger()
    assert window.document.clips == () and window.welcome.isVisible()
    assert window.act_redo.text() == "&Redo Add clip astronaut" and window.act_redo.isEnabled()
    window.act_redo.trigger()
    assert window.document.clip_ids == ("astronaut",)


def test_menus_and_panels(window):
    titles = [a.text() for a in window.menuBar().actions()]
    assert titles == ["&File", "&Edit", "&View", "&Live", "&Help"]
    file_items = [a.text() for a in window.menuBar().actions()[0].menu().actions() if a.text()]
    for want in (
        "&New",
        "&Open\u2026",
        "Open &Recent",
        "&Save",
        "Save &As\u2026",
        "&Import Video\u2026",
        "Import &Landmarks\u2026",
        "&Export Landmarks\u2026",
        "&Quit",
    ):
        assert want in file_items
    view = [a.text() for a in window.view_menu.actions() if a.text()]
    assert "Labelling" in view and "Model" in view
    window.docks["Model"].toggleViewAction().trigger()
    assert not window.docks["Model"].isVisible()
    from PySide6.QtGui import QKeySequence

    assert window.act_undo.shortcut() == QKeySequence(QKeySequence.StandardKey.Undo)


def test_save_close_and_reopen_give_the_same_session(window, demo_clip_path, demo_clip, tmp_path):
    doc = window.document
    cid = window.import_video(demo_clip_path, person="astronaut")
    doc.import_landmarks(cid, {3: demo_clip.points[3], 9: demo_clip.points[9]})
    doc.move_point(cid, 3, 30, (200.5, 201.25))
    doc.set_manipulation(shape_gain=1.5)
    doc.set_current(cid, 9)
    doc.set_selection([1, 2])
    path = tmp_path / "study" / "s1.studio.json"
    path.parent.mkdir()
    assert window.save_to(path)
    assert not doc.dirty and window.windowTitle() == "s1 \u2014 Stimulus Studio"
    assert window.recent_projects()[0] == str(path.resolve())
    window.new_session()  # clean: no question
    assert window.document is not doc and window.document.clips == ()
    assert window.welcome.isVisible()
    assert window.open_project(path)
    d2 = window.document
    assert d2.clip_ids == (cid,) and d2.clip(cid) == doc.clip(cid)
    for f in (3, 9):
        assert np.array_equal(d2.get_landmarks(cid, f), doc.get_landmarks(cid, f))
    assert d2.manipulation == doc.manipulation
    assert (d2.current_clip_id, d2.current_frame, d2.selection) == (cid, 9, (1, 2))
    assert window.panels["Labelling"].frame_spin.value() == 9  # the new panels show it
    assert window.panels["Labelling"].doc is d2
    # closing with unsaved changes asks; Cancel keeps the window open
    d2.set_point(cid, 9, 0, (1.0, 2.0))
    window.answers = [B.Cancel]
    assert not window.close() and window.isVisible()
    window.answers = [B.Save]
    assert window.close() and not window.isVisible()
    from studio.document import load_project

    assert np.array_equal(load_project(path).get_landmarks(cid, 9)[0], (1.0, 2.0))


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_autosave_recovery_after_a_crash_is_offered_and_accepted(window, demo_clip_path, demo_clip):
    # a session that crashed: its autosave and lock stay, the lock names a dead process
    crashed = Document()
    c = crashed.add_clip(demo_clip_path, person="astronaut", n_frames=40)
    crashed.set_landmarks(c.id, 5, demo_clip.points[5])
    saver = Autosaver(crashed, window.autosave_dir, session_id="crashed")
    assert saver.save_now() and saver.flush(10)
    saver.close(keep=True)
    lock = json.loads(saver.lock_path.read_text())
    lock["pid"] = _dead_pid()
    saver.lock_path.write_text(json.dumps(lock))
    assert [r.session_id for r in find_recoverable(window.autosave_dir)] == ["crashed"]

    window.answers = [B.Yes]
    assert window.offer_recovery()
    doc = window.document
    assert doc.dirty and doc.clip_ids == (c.id,)
    assert np.array_equal(doc.get_landmarks(c.id, 5), demo_clip.points[5])
    assert window.windowTitle().startswith("Untitled*")
    assert window.panels["Labelling"].doc is doc
    assert not saver.json_path.exists()  # the crashed session's files are gone ...
    assert window.autosaver.json_path.exists()  # ... and ours holds the recovered work
    assert find_recoverable(window.autosave_dir) == []
    assert not window.offer_recovery()  # nothing more to offer


def test_declining_recovery_discards_the_autosave(window):
    crashed = Document()
    crashed.add_clip("/nowhere/clip.mp4", n_frames=10)
    saver = Autosaver(crashed, window.autosave_dir, session_id="old")
    saver.save_now()
    saver.flush(10)
    saver.close(keep=True)
    saver.lock_path.unlink()  # no lock: not running
    window.answers = [B.Discard]
    assert not window.offer_recovery()
    assert find_recoverable(window.autosave_dir) == [] and window.document.clips == ()


def test_the_autosave_timer_saves_a_changed_session(window, demo_clip_path):
    window.autosaver.interval_s = 0.0
    window.import_video(demo_clip_path)
    window._autosave_tick()
    assert window.autosaver.flush(10) and window.autosaver.json_path.exists()
    window.save_to(window.autosave_dir.parent / "p.studio.json")
    assert window.autosaver.flush(10) and not window.autosaver.json_path.exists()


def test_errors_become_messages(window, tmp_path):
    bad = tmp_path / "bad.studio.json"
    bad.write_text("{ not json")
    assert not window.open_project(bad)
    title, msg = window.errors[-1]
    assert title == "Cannot open the project" and str(bad) in msg
    assert window.import_video(tmp_path / "missing.mp4") is None
    assert window.errors[-1][0] == "Cannot import the video"
    assert window.document.clips == ()


def test_the_first_run_page_opens_the_demo(window, stub_demo):
    from PySide6.QtWidgets import QApplication

    window.welcome.demo_btn.click()
    assert window.ctx.jobs.wait_all(60)
    QApplication.processEvents()
    doc = window.document
    assert doc.clip_ids == ("astronaut",) and doc.path.parent == stub_demo
    assert doc.current_model == "astronaut" and not doc.dirty
    assert window.welcome.isHidden() and window.errors == []
    assert window.panels["Model"].model_box.currentData() == "astronaut"
