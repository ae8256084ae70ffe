"""Issue 11 (the window on HD video, as a new user met it): one test per obstacle.

Focus after the auto-landmark batch and after an export, the save dialog's place, one frame
numbering, the dragged point's highlight, the Export panel with no clip, what reopening
restores, the record of a window export, result lines in the panels."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt
from PySide6.QtTest import QTest
from PySide6.QtWidgets import QApplication


@pytest.fixture
def labelling(window, demo_clip_path):
    clip_id = window.import_video(demo_clip_path, person="astronaut")
    window.ctx.jobs.wait_all(10)
    return window.panels["Labelling"], clip_id


def fake_batch(demo_clip):
    def batch(path, frames, progress=None, cancel=None):
        for k, _f in enumerate(frames):
            progress(k + 1, len(frames))
            time.sleep(0.01)
        return {f: demo_clip.points[f] for f in frames}, [], False

    return batch


def test_the_keys_work_after_the_auto_landmark_batch(window, labelling, demo_clip, monkeypatch):
    import studio.qt.panels.labelling as lab_mod

    panel, cid = labelling
    doc = window.document
    monkeypatch.setattr(lab_mod, "autolandmark_frames", fake_batch(demo_clip))
    monkeypatch.setattr(type(panel), "can_auto_landmark", lambda self: True)
    panel.set_suggested(cid, [5, 9, 30])
    panel.auto_all_btn.setFocus()  # where the click left it
    QTest.mouseClick(panel.auto_all_btn, Qt.MouseButton.LeftButton)
    window.job_status.cancel.setFocus()  # (the status bar's Cancel, shown meanwhile)
    assert window.ctx.jobs.wait_all(30) and window.errors == []
    QApplication.processEvents()
    assert doc.labelled_frames(cid) == (5, 9, 30)
    assert QApplication.focusWidget() is panel.canvas
    f = doc.current_frame
    QTest.keyClick(QApplication.focusWidget(), Qt.Key.Key_PageDown)
    assert doc.current_frame > f  # PageDown works without a click on the image


def test_frame_box_and_status_bar_count_the_same_way(window, labelling):
    panel, cid = labelling
    window.document.set_current_frame(7)
    n = window.document.clip(cid).n_frames
    assert panel.frame_spin.value() == 7 and panel.frame_spin.maximum() == n - 1
    assert panel.n_label.text() == f"of {n}"
    assert f"frame 7 of {n}" in window.where_label.text()
    tracking = window.panels["Tracking"]
    assert tracking.frame_total.text() == f"of {n}"


def test_the_dragged_point_is_highlighted_on_its_frame_only(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    for f in (3, 4):
        doc.set_landmarks(cid, f, demo_clip.points[f])
    doc.set_current_frame(3)
    canvas = panel.canvas
    p = tuple(demo_clip.points[3][30])
    assert canvas.press(p)
    canvas.drag((p[0] + 2, p[1] + 1))
    canvas.release()
    assert doc.selection == (30,)

    def sizes():
        return [int(s) for s in canvas.points.data["size"]]

    assert sizes().count(11) == 1  # drawn selected on its frame
    doc.set_current_frame(4)
    assert doc.selection == () and sizes().count(11) == 0
    assert np.allclose(doc.get_landmarks(cid, 3)[30], np.add(p, (2, 1)))
    assert np.array_equal(doc.get_landmarks(cid, 4), demo_clip.points[4])


def test_export_panel_without_a_clip_names_no_unknown(window):
    panel = window.panels["Export"]
    labels = [panel.targets_list.item(i).text() for i in range(panel.targets_list.count())]
    assert labels == ["none: the tracked person"]
    assert "?" not in "".join(labels)


def test_the_save_dialog_starts_beside_the_video(window, demo_clip_path, tmp_path, monkeypatch):
    import shutil

    import studio.qt.main_window as mw

    video = tmp_path / "lab" / "speaker e.mp4"
    video.parent.mkdir()
    shutil.copy(demo_clip_path, video)
    window.import_video(video)
    window.ctx.jobs.wait_all(10)
    from studio.qt.panels.model import default_output_dir

    # the models and stimuli of this untitled session go beside the video ...
    assert default_output_dir(window.document, "models") == video.parent / "models"
    seen = []

    def dialog(parent, title, start, filt):
        seen.append(start)
        return "", ""

    monkeypatch.setattr(mw.QFileDialog, "getSaveFileName", dialog)
    assert window.save_as_dialog() is False
    # ... and so does the project, named after the clip
    assert seen == [str(video.parent / "speaker_e.studio.json")]


def test_after_an_export_the_keys_are_not_in_the_file_name(qtbot, session_window):
    w = session_window
    w.docks["Export"].raise_()
    panel = w.panels["Export"]
    panel.renderer_combo.setCurrentIndex(panel.renderer_combo.findData("cpu"))
    QApplication.processEvents()
    panel.export_button.setFocus()
    QTest.mouseClick(panel.export_button, Qt.MouseButton.LeftButton)
    assert panel.job is not None
    assert QApplication.focusWidget() is not panel.out_edit  # (Qt's next in the chain)
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert w.errors == []
    assert QApplication.focusWidget() is panel.export_button
    assert panel.result_line.isVisible() and "Exported" in panel.result_line.plain


def test_a_window_export_records_its_track_and_reopening_restores_it(
    qtbot, session_window, tmp_path
):
    import hashlib

    from studio.pipeline.track import read_track_csv
    from studio.qt.panels.export import track_path_for

    w = session_window
    doc = w.document
    doc.set_manipulation(shape_gain=1.5)
    panel = w.panels["Export"]
    out = tmp_path / "stimuli" / "stim.mp4"
    panel.set_output_path(out)
    panel.renderer_combo.setCurrentIndex(panel.renderer_combo.findData("cpu"))
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert w.errors == []
    record = json.loads(out.with_suffix(".json").read_text())
    track_file = track_path_for(out)
    assert record["track"]["path"] == str(track_file)
    assert record["track"]["sha256"] == hashlib.sha256(track_file.read_bytes()).hexdigest()
    t = read_track_csv(track_file)  # the very track of the session
    dt = doc.tracks["clip"]
    ok = np.asarray(dt.success, bool)
    assert np.array_equal(t.success, ok)
    assert np.allclose(t.points[ok], np.asarray(dt.points)[ok], atol=1e-9)
    # the result line links the stimulus and its folder
    opened = []
    panel.result_line.open_url = opened.append
    assert panel.result_line.links() == [str(out), str(out.parent)]
    panel.result_line.linkActivated.emit(panel.result_line.text().split("href='")[1].split("'")[0])
    assert [u.toLocalFile() for u in opened] == [str(out)]

    # zoom the labelling view, save, reopen: the zoom and the record come back
    lab = w.panels["Labelling"]
    w.docks["Labelling"].raise_()
    QApplication.processEvents()
    from PySide6.QtCore import QRectF

    lab.canvas.view.setRange(QRectF(40, 30, 60, 50), padding=0)
    lab._on_manual_zoom()
    before = lab.canvas.view.targetRect()
    project = tmp_path / "p.studio.json"
    assert w.save_to(project)
    w.new_session()
    assert w.panels["Export"].record_view.toPlainText() == ""
    assert w.open_project(project, ask_save=False)
    QApplication.processEvents()
    lab = w.panels["Labelling"]
    after = lab.canvas.view.targetRect()
    assert abs(after.center().x() - before.center().x()) < 1.0
    assert abs(after.center().y() - before.center().y()) < 1.0
    assert abs(after.width() - before.width()) < 0.05 * before.width()
    panel = w.panels["Export"]
    assert json.loads(panel.record_view.toPlainText()) == record
    assert "stim.json" in panel.record_label.text()


def test_the_export_panel_says_which_settings_are_not_the_defaults(session_window):
    panel = session_window.panels["Export"]
    doc = session_window.document
    assert panel.differences() == []
    assert "every setting is the default" in panel.differences_label.text()
    doc.set_manipulation(shape_gain=1.5)
    doc.set_mode_offset("shape", 0, -0.75)
    panel.background_combo.setCurrentIndex(panel.background_combo.findData("plain"))
    names = panel.differences()
    assert "shape_gain" in names and "background" in names
    assert "shape_mode_offsets" in names
    text = panel.differences_label.text()
    assert "shape_gain</b> 1.5 (default 1)" in text
    # what it lists is what the record's settings hold that the defaults do not
    from studio.pipeline.export import ExportSettings

    rec = ExportSettings.coerce(panel.export_settings()).to_dict()
    assert rec["manipulation"]["shape_gain"] == 1.5 and rec["background"] == "plain"
    doc.reset_manipulation()
    panel.background_combo.setCurrentIndex(0)
    assert panel.differences() == []


def test_the_user_guide_gives_the_panels_defaults(window):
    """The guide's build defaults are the Model panel's (it said 95 % for the shape)."""
    from pathlib import Path

    text = (Path(__file__).parents[2] / "docs" / "user-guide.md").read_text()
    guide = " ".join(text.split())
    panel = window.panels["Model"]
    shape, app = round(panel.shape_var.value()), round(panel.app_var.value())
    assert f"{shape} % of the shape variance" in guide
    assert f"{app} % of the appearance variance" in guide
    assert f"base size {panel.base_size.value()} px" in guide


def test_one_point_moves_on_every_selected_frame_in_one_step(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    for f in (3, 6, 9, 12):
        doc.set_landmarks(cid, f, demo_clip.points[f])
    doc.set_current_frame(6)
    strip = panel.strip
    strip.resize(800, strip.height())

    def click(f, mod):
        x = int(round(strip.x_of(f)))
        QTest.mouseClick(strip, Qt.MouseButton.LeftButton, mod, QPoint(x, 10))

    # Ctrl-click 3 and 9: with the current frame 6, three frames (12 is not selected)
    click(3, Qt.KeyboardModifier.ControlModifier)
    click(9, Qt.KeyboardModifier.ControlModifier)
    assert panel.selected_frames() == [3, 6, 9]
    assert doc.current_frame == 9 and "3 frames selected" in panel.frames_label.text()
    n_steps = len(doc.undo_stack)
    canvas = panel.canvas
    p = tuple(demo_clip.points[9][8])
    assert canvas.press(p)
    for k in range(1, 6):
        canvas.drag((p[0], p[1] + k))  # five mouse moves, 5 px down
    canvas.release()
    assert len(doc.undo_stack) == n_steps + 1
    assert doc.undo_stack.undo_text == "Move point 8 on 3 frames"
    # the selection was for that drag: the next drag moves this frame's point only (in the
    # HD trial two later corrections went to all 20 frames)
    assert panel.selected_frames() == [] and not panel.frames_label.isVisible()
    for f in (3, 6, 9):
        moved = doc.get_landmarks(cid, f)
        expect = np.array(demo_clip.points[f], float)
        expect[8, 1] += 5
        np.testing.assert_allclose(moved, expect, atol=1e-9)  # only point 8, by 5 px
    np.testing.assert_array_equal(doc.get_landmarks(cid, 12), demo_clip.points[12])
    doc.undo()
    for f in (3, 6, 9):
        np.testing.assert_array_equal(doc.get_landmarks(cid, f), demo_clip.points[f])
    # Ctrl+Shift+A selects every labelled frame; a plain click in the strip, or Esc, ends it
    panel.select_labelled_frames()
    assert panel.selected_frames() == [3, 6, 9, 12]
    click(12, Qt.KeyboardModifier.NoModifier)
    assert panel.selected_frames() == []
    panel.select_labelled_frames()
    QTest.keyClick(panel.canvas, Qt.Key.Key_Escape)
    assert panel.selected_frames() == []


def test_a_click_on_the_strip_leaves_the_keys_with_the_canvas(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    panel.canvas.setFocus()
    strip = panel.strip
    QTest.mouseClick(strip, Qt.MouseButton.LeftButton, pos=QPoint(int(strip.x_of(20)), 10))
    assert doc.current_frame == 20
    assert QApplication.focusWidget() is panel.canvas
    doc.set_landmarks(cid, 20, demo_clip.points[20])
    QTest.keyClick(QApplication.focusWidget(), Qt.Key.Key_Z)  # a canvas key works
    assert not panel.canvas.is_whole_frame()


def test_the_side_column_does_not_move_under_the_mouse(window, labelling, demo_clip):
    """Its buttons keep their places whatever the texts above them say (in the HD trial
    the template guide grew and shrank with the column's width)."""
    panel, cid = labelling
    doc = window.document
    QApplication.processEvents()

    def places():
        return [b.mapTo(panel, QPoint(0, 0)).y() for b in (panel.auto_btn, panel.review_btn)]

    before = places()
    width, height = panel.guide.width(), panel.guide.height()
    doc.set_landmarks(cid, 0, demo_clip.points[0])  # "All points placed", longer counts
    panel.set_suggested(cid, [0, 5, 9, 30, 33])
    doc.set_current_frame(5)
    panel.result_line.show_result("a result line of two lines or more, " * 3)
    panel.review_label.setText("a review line " * 8)
    panel.review_label.setVisible(True)
    QApplication.processEvents()
    assert panel.guide.height() == height
    # (within 3 px: the layout's rounding; a button is 25 px high)
    assert np.abs(np.subtract(places(), before)).max() <= 3 and panel.guide.width() == width


def test_review_steps_through_the_frames_worst_first(window, labelling, demo_clip, qtbot):
    """16 frames labelled exactly, one point of one frame 12 px off: the review starts on
    that frame and names that point; each point's line goes to the interim fit."""
    panel, cid = labelling
    doc = window.document
    frames = [int(x) for x in np.linspace(0, 39, 16)]  # 16 frames (15-30 is typical)
    bad_frame, bad_point = frames[7], 57  # (a lower-lip point)
    for f in frames:
        pts = np.array(demo_clip.points[f], float)
        if f == bad_frame:
            pts[bad_point] += (0.0, 12.0)
        doc.set_landmarks(cid, f, pts)
    panel.set_suggested(cid, frames)
    doc.set_current_frame(0)
    panel.canvas.setFocus()
    QTest.keyClick(panel.canvas, Qt.Key.Key_R)  # R starts the review (a job)
    assert window.ctx.jobs.wait_all(180) and window.errors == []
    assert panel.review is not None and [r.frame for r in panel.review][0] == bad_frame
    assert sorted(r.frame for r in panel.review) == frames
    worst = panel.review[0]
    assert worst.worst == bad_point and worst.error[bad_point] > 6.0
    errs = [float(np.nanmax(r.error)) for r in panel.review]
    assert errs == sorted(errs, reverse=True)
    assert doc.current_frame == bad_frame
    assert not panel.canvas.is_whole_frame()  # zoomed to the face: the lines are short
    assert f"worst point <b>{bad_point} " in panel.review_label.text()
    # the line from the mislabelled point to the fit is drawn
    x, y = panel.canvas.review_lines.getData()
    assert x is not None and len(x) >= 2
    lab = doc.get_landmarks(cid, bad_frame)[bad_point]
    assert np.any(np.hypot(x - lab[0], y - lab[1]) < 1e-6)
    # corrected, the point is no longer the worst of its frame
    doc.move_point(cid, bad_frame, bad_point, demo_clip.points[bad_frame][bad_point])
    assert f"worst point <b>{bad_point} " not in panel.review_label.text()
    QTest.keyClick(panel.canvas, Qt.Key.Key_R)
    assert doc.current_frame == panel.review[1].frame
    panel.end_review()
    assert panel.review is None and not panel.review_label.isVisible()
