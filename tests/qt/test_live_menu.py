"""The main window's Live menu: the start dialog (source, model, participant screen), a
session run from it on a video file with the Parameters panel's settings, and its end."""

from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtTest import QTest

from tests.qt.preview_data import setup_document


def live_actions(window):
    menu = next(a.menu() for a in window.menuBar().actions() if a.text() == "&Live")
    return [a for a in menu.actions() if a.text()]


def test_the_live_menu_and_its_dialog_without_a_model(window):
    acts = live_actions(window)
    assert [a.text() for a in acts] == ["&Start Live Session\u2026", "S&top Live Session"]
    assert acts[0].isEnabled() and not acts[1].isEnabled()
    dlg = window.make_live_dialog()
    assert dlg.model_box.count() == 0 and not dlg.start_button.isEnabled()
    assert "no model" in dlg.problem.text()
    assert window.start_live({"model": None, "source": 0}) is None
    assert "model" in window.statusBar().currentMessage() and window.live is None
    dlg.deleteLater()


def test_a_live_session_from_the_dialog(window, qtbot, preview_data, tmp_path):
    doc = window.document
    setup_document(doc, preview_data, track=False)
    doc.set_manipulation(shape_gain=1.3, pose_gain=0.5)
    dlg = window.make_live_dialog()
    dlg.show()  # (not exec(): the test goes on while it is open)
    qtbot.waitExposed(dlg)
    assert dlg.model_box.currentData() == "A"  # the current model
    assert dlg.camera_radio.isChecked() and dlg.start_button.isEnabled()
    assert "shape 1.3" in dlg.use_parameters.text() and dlg.use_parameters.isChecked()
    QTest.mouseClick(dlg.file_radio, Qt.MouseButton.LeftButton)
    assert not dlg.start_button.isEnabled() and "video file" in dlg.problem.text()
    dlg.file_edit.setText(str(tmp_path / "missing.mp4"))
    assert not dlg.start_button.isEnabled() and "no file" in dlg.problem.text()
    dlg.file_edit.setText(str(preview_data.clip_path))
    assert dlg.start_button.isEnabled() and dlg.problem.isHidden()
    dlg.fullscreen.setChecked(False)
    dlg.log_edit.setText(str(tmp_path / "live.csv"))
    opts = dlg.options()
    assert opts["source"] == str(preview_data.clip_path) and opts["model"] == "A"
    assert opts["participant_screen"] == 0 and opts["use_parameters"]
    dlg.close()
    dlg.deleteLater()

    wins = window.start_live(
        opts,
        renderer="cpu",
        pace=False,
        init_points=preview_data.points[0],
        start=False,
    )
    assert wins is not None and window.live is wins
    qtbot.addWidget(wins.control)
    qtbot.addWidget(wins.participant)
    v = wins.session.settings.values
    assert (v.shape_gain, v.appearance_gain, v.pose_gain) == (1.3, 1.0, 0.5)
    assert list(wins.session.targets) == ["B"]  # the session's other model, to switch to
    assert not wins.participant.isFullScreen()
    assert live_actions(window)[1].isEnabled()
    assert live_actions(window)[0].text() == "Show the Live Session"
    with qtbot.waitSignal(wins.finished, timeout=30000):
        wins.start(max_frames=6)
    qtbot.waitUntil(lambda: wins.participant.frames_shown >= 1, timeout=5000)
    assert (tmp_path / "live.csv").is_file()
    summary = wins.summary
    assert summary is not None and summary.frames >= 1
    window.stop_live()  # Live > Stop Live Session
    assert window.live is None and not live_actions(window)[1].isEnabled()
    n = summary.frames
    assert window.statusBar().currentMessage() == (
        f"Live session ended: {n} frame{'s' if n != 1 else ''} shown, {summary.lost} lost"
    )
    assert window.errors == []


def test_a_session_that_cannot_start_is_reported(window, preview_data):
    setup_document(window.document, preview_data, track=False)
    wins = window.start_live(
        {"source": str(preview_data.clip_path) + ".nope", "model": "A", "fullscreen": False},
        renderer="cpu",
    )
    assert wins is None and window.live is None
    assert window.errors and window.errors[0][0] == "Cannot start the live session"


def test_the_dialog_offers_the_video_pixels_for_the_own_face_only(window, qtbot, preview_data):
    doc = window.document
    setup_document(doc, preview_data, track=False)
    dlg = window.make_live_dialog()
    qtbot.addWidget(dlg)
    assert [dlg.render_box.itemData(i) for i in range(dlg.render_box.count())] == [
        "model",
        "video",
    ]
    assert dlg.options()["render"] == "model"  # the default: never a camera pixel
    dlg.render_box.setCurrentIndex(1)
    assert dlg.render_box.isEnabled() and dlg.options()["render"] == "video"
    dlg.deleteLater()

    # with the Parameters panel's copy onto B taken over, only the model-only face is offered
    doc.set_manipulation(transfer_target="B", transfer_mode="copy")
    dlg = window.make_live_dialog()
    qtbot.addWidget(dlg)
    dlg.render_box.setCurrentIndex(1)
    dlg._check()
    assert not dlg.render_box.isEnabled() and dlg.options()["render"] == "model"
    dlg.use_parameters.setChecked(False)  # the own face again: the choice comes back
    assert dlg.render_box.isEnabled()
    dlg.render_box.setCurrentIndex(1)
    assert dlg.options()["render"] == "video"
    dlg.deleteLater()


def test_a_session_started_with_video_pixels_renders_them(window, qtbot, preview_data):
    setup_document(window.document, preview_data, track=False)
    opts = {
        "source": str(preview_data.clip_path),
        "model": "A",
        "fullscreen": False,
        "use_parameters": True,
        "render": "video",
    }
    wins = window.start_live(
        opts, renderer="cpu", pace=False, init_points=preview_data.points[0], start=False
    )
    assert wins is not None
    qtbot.addWidget(wins.control)
    qtbot.addWidget(wins.participant)
    assert wins.session.settings.values.render == "video"
    assert wins.control.render_box.currentIndex() == 1  # shown in the control window
    window.stop_live()
    # a copy onto B asked with video pixels is refused before anything starts
    window.document.set_manipulation(transfer_target="B", transfer_mode="copy")
    assert window.start_live(opts, renderer="cpu", pace=False, start=False) is None
    assert window.live is None
    assert "own face only" in window.statusBar().currentMessage()
