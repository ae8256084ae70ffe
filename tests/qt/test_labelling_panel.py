"""The labelling panel, bound both ways to the document, through the main window."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QPointF, Qt
from PySide6.QtGui import QMouseEvent
from PySide6.QtTest import QTest


@pytest.fixture
def labelling(window, demo_clip_path):
    clip_id = window.import_video(demo_clip_path, person="astronaut")
    window.ctx.jobs.wait_all(10)
    panel = window.panels["Labelling"]
    return panel, clip_id


def send_mouse(widget, kind, pos, button, buttons):
    """A mouse event with the buttons held (QTest.mouseMove does not carry them)."""
    from PySide6.QtGui import QMouseEvent
    from PySide6.QtWidgets import QApplication

    ev = QMouseEvent(
        kind,
        QPointF(pos),
        QPointF(widget.mapToGlobal(pos)),
        button,
        buttons,
        Qt.KeyboardModifier.NoModifier,
    )
    QApplication.sendEvent(widget, ev)


def screen_pos(canvas, xy):
    """Viewport pixel of image position ``xy``."""
    scene = canvas.view.mapViewToScene(QPointF(*xy))
    return canvas.mapFromScene(scene)


def test_document_drives_the_widgets(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    assert window.welcome.isHidden() and window.docks["Labelling"].isVisible()
    assert panel.clip_box.currentData() == cid and panel.person.text() == "astronaut"
    doc.set_current_frame(7)
    assert panel.frame_spin.value() == 7
    assert window.where_label.text().startswith(f"{cid} \u00b7 frame 7 of 40")
    assert panel.canvas.image.image.shape == (384, 384, 3)
    assert np.array_equal(panel.canvas.image.image, window.ctx.video(cid).read(7))
    doc.set_landmarks(cid, 7, demo_clip.points[7])
    pos = np.array([[s.pos().x(), s.pos().y()] for s in panel.canvas.points.points()])
    assert np.allclose(np.sort(pos, 0), np.sort(demo_clip.points[7], 0))
    assert "labelled 68/68" in panel.state_label.text()
    assert panel.next_point() is None
    doc.set_selection([3, 4])
    sel = [s for s in panel.canvas.points.points() if s.data() in (3, 4)]
    assert all(s.size() > 8 for s in sel)
    doc.update_clip(cid, person="Eileen")
    assert panel.person.text() == "Eileen"
    doc.set_current(None, 0)
    assert panel.clip_box.currentIndex() == -1


def test_widgets_drive_the_document(window, labelling):
    panel, cid = labelling
    doc = window.document
    panel.frame_spin.setValue(9)
    assert doc.current_frame == 9
    panel.person.setText("Collins")
    panel.person.editingFinished.emit()
    assert doc.clip(cid).person == "Collins"
    QTest.keyClick(panel.canvas, Qt.Key.Key_Right)
    assert doc.current_frame == 10
    QTest.keyClick(panel.canvas, Qt.Key.Key_Left, Qt.KeyboardModifier.ShiftModifier)
    assert doc.current_frame == 0
    panel.strip.resize(400, panel.strip.height())
    panel.frame_spin.setFocus()
    panel.frame_spin.selectAll()
    QTest.keyClicks(panel.frame_spin, "12")
    QTest.keyClick(panel.frame_spin, Qt.Key.Key_Return)  # commits; places no point
    assert doc.current_frame == 12 and doc.labelled_frames(cid) == ()
    QTest.mouseClick(panel.strip, Qt.MouseButton.LeftButton, pos=panel.strip.rect().center())
    assert doc.current_frame == panel.strip.frame_at(panel.strip.rect().center().x())
    assert 15 <= doc.current_frame <= 25


def test_clicks_place_points_in_template_order(window, labelling):
    panel, cid = labelling
    doc = window.document
    doc.set_current_frame(3)
    canvas = panel.canvas
    for k, xy in enumerate([(100.0, 120.0), (104.0, 150.0), (110.0, 180.0)]):
        assert panel.next_point() == k
        QTest.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton, pos=screen_pos(canvas, xy))
        pts = doc.get_landmarks(cid, 3)
        assert np.allclose(pts[k], xy, atol=1.0)  # one screen pixel at this zoom
    assert np.isnan(pts[3:]).all() and panel.next_point() == 3
    assert panel.predicted_next() is not None  # the template predicts point 3
    QTest.keyClick(canvas, Qt.Key.Key_Return)  # accept the prediction
    assert np.isfinite(doc.get_landmarks(cid, 3)[3]).all()
    assert doc.undo_stack.undo_text == "Set point 3"
    panel.set_active_point(1)  # re-place point 1 (chosen in the guide)
    canvas.click((140.0, 160.0))
    assert np.allclose(doc.get_landmarks(cid, 3)[1], (140, 160))
    assert panel.next_point() == 4
    doc.set_selection([0, 1])
    QTest.keyClick(canvas, Qt.Key.Key_Delete)
    assert np.isnan(doc.get_landmarks(cid, 3)[:2]).all() and doc.selection == ()
    doc.undo()
    assert np.isfinite(doc.get_landmarks(cid, 3)[:2]).all()


def test_a_drag_moves_a_point_and_is_one_undo_step(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    doc.set_current_frame(5)
    doc.set_landmarks(cid, 5, demo_clip.points[5])
    before = np.array(doc.get_landmarks(cid, 5))
    n_steps = len(doc.undo_stack)
    canvas = panel.canvas
    i = 30  # nose tip
    start = screen_pos(canvas, before[i])
    vp, left, none = canvas.viewport(), Qt.MouseButton.LeftButton, Qt.MouseButton.NoButton
    send_mouse(vp, QMouseEvent.Type.MouseButtonPress, start, left, left)
    for k in range(1, 9):
        QTest.qWait(15)  # pyqtgraph drops moves closer than 10 ms apart (mouseRateLimit)
        send_mouse(vp, QMouseEvent.Type.MouseMove, start + QPoint(3 * k, 2 * k), none, left)
    send_mouse(vp, QMouseEvent.Type.MouseButtonRelease, start + QPoint(24, 16), left, none)
    after = np.array(doc.get_landmarks(cid, 5))
    moved = np.flatnonzero(np.any(after != before, axis=1))
    assert moved.tolist() == [i]
    pw, ph = canvas.view.viewPixelSize()
    assert np.allclose(after[i] - before[i], (24 * pw, 16 * ph), atol=2 * max(pw, ph))
    assert len(doc.undo_stack) == n_steps + 1
    assert doc.undo_stack.undo_text == "Move point 30"
    assert window.act_undo.text() == "&Undo Move point 30"
    window.act_undo.trigger()
    assert np.array_equal(doc.get_landmarks(cid, 5), before)
    window.act_redo.trigger()
    assert np.array_equal(doc.get_landmarks(cid, 5), after)


def test_dragging_a_selection_through_the_handlers(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    doc.set_current_frame(6)
    doc.set_landmarks(cid, 6, demo_clip.points[6])
    before = np.array(doc.get_landmarks(cid, 6))
    idx = list(range(48, 60))  # outer mouth
    doc.set_selection(idx)
    c = panel.canvas
    assert c.press(tuple(before[50]))
    for k in range(1, 6):
        c.drag(tuple(before[50] + [0, 2 * k]))
    c.release()
    after = doc.get_landmarks(cid, 6)
    assert np.allclose(after[idx] - before[idx], [0, 10])
    assert np.array_equal(np.delete(after, idx, 0), np.delete(before, idx, 0))
    assert doc.undo_stack.undo_text == "Move 12 points"
    doc.undo()
    assert np.array_equal(doc.get_landmarks(cid, 6), before)
    c.begin_rubber_band((0.0, 0.0))
    c.update_rubber_band((383.0, 230.0))
    c.end_rubber_band()
    assert set(doc.selection) == set(np.flatnonzero(before[:, 1] <= 230).tolist())


def test_suggest_frames_marks_the_strip_and_goes_to_the_first(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    doc.set_landmarks(cid, 0, demo_clip.points[0])
    job = panel.suggest_frames(4, "kmeans", face_only=True)
    assert window.ctx.jobs.wait_all(30) and job.error is None
    sugg = panel.suggested()
    assert len(sugg) == 4 and 0 not in sugg
    assert doc.current_frame == sugg[0]
    doc.set_current_frame(0)
    QTest.keyClick(panel.canvas, Qt.Key.Key_PageDown)
    assert doc.current_frame == sugg[0]


def test_copy_and_fit_from_the_nearest_labelled_frame(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    doc.import_landmarks(cid, {f: demo_clip.points[f] for f in (0, 10, 20, 30)})
    doc.set_current_frame(12)
    assert not panel.copy_btn.isHidden() and panel.fit_btn.isEnabled()
    panel.copy_nearest()
    assert np.array_equal(doc.get_landmarks(cid, 12), demo_clip.points[10])
    assert doc.undo_stack.undo_text == "Copy landmarks from frame 10"
    doc.undo()
    n = doc.undo_stack.index
    panel.fit_from_nearest()
    assert window.ctx.jobs.wait_all(60)
    assert window.errors == []
    fitted = doc.get_landmarks(cid, 12)
    err_fit = np.linalg.norm(fitted - demo_clip.points[12], axis=1).mean()
    err_copy = np.linalg.norm(demo_clip.points[10] - demo_clip.points[12], axis=1).mean()
    assert err_fit < max(2.0, 0.7 * err_copy)
    assert doc.undo_stack.undo_text == "Fit frame 12 from frame 10"
    assert doc.undo_stack.index == n + 1
    doc.undo()
    assert not doc.is_labelled(cid, 12)


def test_auto_landmark_is_one_undoable_suggestion(window, labelling, demo_clip):
    from studio.pipeline import autolandmark

    panel, cid = labelling
    if not autolandmark.available():
        assert not panel.auto_btn.isEnabled()
        pytest.skip("dlib predictor not installed")
    doc = window.document
    doc.set_current_frame(4)
    assert panel.auto_btn.isEnabled() and "non-commercial" in panel.licence.text()
    panel.auto_landmark()
    assert window.ctx.jobs.wait_all(60)
    pts = doc.get_landmarks(cid, 4)
    assert pts is not None
    assert np.linalg.norm(pts - demo_clip.points[4], axis=1).mean() < 6.0
    assert doc.undo_stack.undo_text == "Auto-landmark frame 4"
    doc.undo()
    assert not doc.is_labelled(cid, 4)


def test_landmark_folders_round_trip(window, labelling, demo_clip, tmp_path):
    from studio.errors import LandmarkFileError
    from studio.qt.panels.labelling import export_landmark_files, import_landmark_files

    panel, cid = labelling
    doc = window.document
    pts = np.array(demo_clip.points[2])
    pts[5] = np.nan  # a point not placed yet survives (.ljson null)
    doc.import_landmarks(cid, {2: pts, 9: demo_clip.points[9]})
    for ext in (".pts", ".ljson"):
        if ext == ".pts":
            doc.set_landmarks(cid, 2, demo_clip.points[2])
        folder = tmp_path / ext[1:]
        written = export_landmark_files(
            doc, cid, folder, ext, images=lambda f: window.ctx.video(cid).read(f)
        )
        assert sorted(p.name for p in written) == sorted(
            [f"{cid}_000002{ext}", f"{cid}_000009{ext}", f"{cid}_000002.png", f"{cid}_000009.png"]
        )
        other = doc.add_clip(doc.clip(cid).path, n_frames=40)
        assert import_landmark_files(doc, other.id, folder) == [2, 9]
        for f in (2, 9):
            assert np.allclose(
                doc.get_landmarks(other.id, f), doc.get_landmarks(cid, f), atol=1e-3, equal_nan=True
            )
        assert doc.undo_stack.undo_text == f"Import landmarks from {ext[1:]}"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "nonumber.pts").write_text("version: 1\nn_points: 68\n{\n}\n")
    with pytest.raises(LandmarkFileError, match="frame number"):
        import_landmark_files(doc, cid, tmp_path / "bad")
