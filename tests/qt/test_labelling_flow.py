"""What the new-user trial (docs/user-trial.md) added to the labelling panel: auto-landmark
every suggested frame in one job and one undo step, the keys that go with it (A, N, Z / F),
a side column that does not move under the mouse, suggestions kept in the document (and
the project file), and placing a point on top of another (closed lips)."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPointF, Qt
from PySide6.QtTest import QTest

from studio.pipeline import autolandmark


@pytest.fixture
def labelling(window, demo_clip_path):
    clip_id = window.import_video(demo_clip_path, person="astronaut")
    window.ctx.jobs.wait_all(10)
    return window.panels["Labelling"], clip_id


needs_predictor = pytest.mark.skipif(
    not autolandmark.available(), reason="dlib's 68-point predictor is not installed"
)


def screen_pos(canvas, xy):
    return canvas.mapFromScene(canvas.view.mapViewToScene(QPointF(*xy)))


@needs_predictor
def test_auto_landmark_suggested_frames_is_one_job_and_one_undo_step(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    assert panel.auto_all_btn.isHidden()  # nothing suggested yet
    panel.set_suggested(cid, [3, 8, 15])
    doc.set_landmarks(cid, 8, demo_clip.points[8] + 0.5)  # labelled by hand: kept
    assert panel.auto_all_btn.isVisible() and panel.auto_all_btn.isEnabled()
    assert panel.auto_all_btn.text() == "Auto-landmark 2 suggested frames"
    n_steps = len(doc.undo_stack)
    QTest.mouseClick(panel.auto_all_btn, Qt.MouseButton.LeftButton)
    assert not panel.auto_all_btn.isEnabled()  # busy
    assert window.ctx.jobs.wait_all(60) and window.errors == []
    for f in (3, 15):
        err = np.linalg.norm(doc.get_landmarks(cid, f) - demo_clip.points[f], axis=1).mean()
        assert err < 6.0
    assert np.array_equal(doc.get_landmarks(cid, 8), demo_clip.points[8] + 0.5)
    assert len(doc.undo_stack) == n_steps + 1
    assert doc.undo_stack.undo_text == "Auto-landmark 2 suggested frames"
    assert not panel.auto_all_btn.isEnabled() and panel.to_label() == []
    assert "Next:" in panel.count_label.text() and "Build model" in panel.count_label.text()
    doc.undo()
    assert doc.labelled_frames(cid) == (8,)


def test_a_cancelled_batch_keeps_the_frames_it_did(
    window, labelling, demo_clip, monkeypatch, qtbot
):
    import studio.qt.panels.labelling as lab_mod

    panel, cid = labelling
    doc = window.document

    def slow_batch(path, frames, progress=None, cancel=None):
        """Labels the first frame, then waits to be cancelled."""
        import time

        found = {frames[0]: demo_clip.points[frames[0]]}
        progress(1, len(frames))
        deadline = time.monotonic() + 20
        while not cancel() and time.monotonic() < deadline:
            time.sleep(0.01)
        return found, [], True

    monkeypatch.setattr(lab_mod, "autolandmark_frames", slow_batch)
    monkeypatch.setattr(type(panel), "can_auto_landmark", lambda self: True)
    panel.set_suggested(cid, [5, 9, 30])
    job = panel.auto_landmark_suggested()
    # the status bar shows the job (after 250 ms; later on a busy machine)
    qtbot.waitUntil(window.job_status.isVisible, timeout=10000)
    assert window.job_status.isVisible() and "Auto-landmark" in window.job_status.label.text()
    QTest.mouseClick(window.job_status.cancel, Qt.MouseButton.LeftButton)  # its Cancel
    assert window.ctx.jobs.wait_all(30) and job.cancel_requested
    assert doc.labelled_frames(cid) == (5,)
    assert np.array_equal(doc.get_landmarks(cid, 5), demo_clip.points[5])
    assert "cancelled" in window.statusBar().currentMessage()
    assert "auto" not in panel._busy  # the buttons work again
    assert panel.to_label() == [9, 30]


def test_the_batch_job_stops_when_cancelled(demo_clip_path):
    from studio.qt.panels.labelling import autolandmark_frames

    if not autolandmark.available():
        pytest.skip("dlib's 68-point predictor is not installed")
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 2  # after two frames

    found, no_face, stopped = autolandmark_frames(demo_clip_path, [1, 2, 3, 4], cancel=cancel)
    assert stopped and sorted(found) == [1, 2] and no_face == []


def test_keys_go_to_the_next_frame_to_label_and_zoom_to_the_face(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    canvas = panel.canvas
    panel.set_suggested(cid, [4, 12, 30])
    doc.set_landmarks(cid, 12, demo_clip.points[12])
    doc.set_current_frame(0)
    canvas.setFocus()
    keys = []
    for _ in range(3):
        QTest.keyClick(canvas, Qt.Key.Key_N)
        keys.append(doc.current_frame)
    assert keys == [4, 30, 4]  # the labelled 12 is skipped; it wraps round
    doc.set_current_frame(12)
    assert canvas.is_whole_frame()
    QTest.keyClick(canvas, Qt.Key.Key_Z)
    r = canvas.view.viewRect()
    lo, hi = demo_clip.points[12].min(0), demo_clip.points[12].max(0)
    assert r.left() <= lo[0] and r.top() <= lo[1] and r.right() >= hi[0] and r.bottom() >= hi[1]
    assert not canvas.is_whole_frame() and r.width() < 0.8 * 384
    doc.set_landmarks(cid, 30, demo_clip.points[30] + [40.0, 0.0])
    doc.set_current_frame(30)  # the zoom follows the face to the next frame
    r = canvas.view.viewRect()
    assert r.right() >= demo_clip.points[30, :, 0].max() + 40
    QTest.keyClick(canvas, Qt.Key.Key_F)
    assert canvas.is_whole_frame()
    doc.set_current_frame(12)  # no longer following
    assert canvas.is_whole_frame()


def test_the_side_column_does_not_move_when_the_hint_grows(window, labelling, demo_clip):
    panel, cid = labelling
    doc = window.document
    y = panel.auto_btn.mapTo(panel, panel.auto_btn.rect().topLeft()).y()
    texts = set()
    for setup in (
        lambda: None,  # nothing labelled: the "start" hint
        lambda: panel.set_suggested(cid, [2, 7]),
        lambda: doc.import_landmarks(cid, {f: demo_clip.points[f] for f in (0, 10, 20)}),
        lambda: doc.set_current_frame(5),  # not labelled: fit (and auto-landmark) offered
    ):
        setup()
        QTest.qWait(20)
        texts.add(panel.next_label.text())
        assert panel.auto_btn.mapTo(panel, panel.auto_btn.rect().topLeft()).y() == y
    assert len(texts) == 4


def test_the_first_thing_to_do_is_suggested(window, labelling):
    panel, cid = labelling
    assert "Suggest frames" in panel.next_label.text()
    assert "bold" in panel.suggest_btn.styleSheet()
    panel.set_suggested(cid, [3])
    assert panel.suggest_btn.styleSheet() == "" and "Next point" in panel.next_label.text()


def test_suggested_frames_survive_save_and_open(window, labelling, tmp_path):
    panel, cid = labelling
    panel.set_suggested(cid, [3, 17, 25])
    path = tmp_path / "p.studio.json"
    assert window.save_to(path)
    window.new_session()
    assert window.panels["Labelling"].suggested() == []
    assert window.open_project(path)
    assert window.panels["Labelling"].suggested(cid) == [3, 17, 25]
    assert window.errors == []


def test_a_point_can_be_placed_on_top_of_another(window, labelling, demo_clip):
    """Closed lips: iBUG's inner lip points coincide; a click places, Shift selects."""
    panel, cid = labelling
    doc = window.document
    pts = np.array(demo_clip.points[6])
    pts[65:] = np.nan
    doc.set_landmarks(cid, 6, pts)
    doc.set_current_frame(6)
    canvas = panel.canvas
    assert panel.next_point() == 65
    on_63 = screen_pos(canvas, pts[63])
    QTest.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton, pos=on_63)
    assert np.allclose(doc.get_landmarks(cid, 6)[65], pts[63], atol=1.0)
    assert doc.selection == () and panel.next_point() == 66
    QTest.mouseClick(
        canvas.viewport(), Qt.MouseButton.LeftButton, Qt.KeyboardModifier.ShiftModifier, on_63
    )
    assert len(doc.selection) == 1 and doc.selection[0] in (63, 65)
    assert panel.next_point() == 66


def test_no_empty_label_box_on_the_canvas(window, labelling, demo_clip):
    panel, cid = labelling
    window.document.set_landmarks(cid, 0, demo_clip.points[0])
    panel.canvas.hover = None
    panel.canvas.redraw()
    assert not panel.canvas.label.isVisible()
    panel.canvas.hover = 30
    panel.canvas.redraw()
    assert panel.canvas.label.isVisible() and "30" in panel.canvas.label.toPlainText()
