"""Live windows (studio.qt.live): the participant window shows only rendered frames, the
control window's hotkeys and sliders reach the session, frames cross threads newest-first."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from PySide6.QtCore import Qt
from PySide6.QtGui import QImage
from PySide6.QtWidgets import QLabel

from studio.pipeline.live import LiveSession, Schedule
from studio.qt.live import (
    ControlWindow,
    FrameRelay,
    LiveWindows,
    ParticipantWindow,
    open_live_windows,
    qimage_from_rgb,
)
from tests.pipeline.live_helpers import H, ListSource, OracleTracker, W, resembles, talking_clip

N = 12


@pytest.fixture(scope="module")
def clip(synthetic_set):
    return talking_clip(synthetic_set[3], N, no_face={6, 7})


def _session(model, clip, **kw):
    frames, pts = clip
    src = ListSource(frames)
    kw.setdefault("renderer", "cpu")
    return LiveSession(src, model, tracker=OracleTracker(model, pts, lost={6, 7}), **kw), src


def _grab_rgb(widget) -> np.ndarray:
    img = widget.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
    w, h = img.width(), img.height()
    buf = np.frombuffer(img.constBits(), np.uint8, count=img.bytesPerLine() * h)
    return buf.reshape(h, img.bytesPerLine())[:, : 3 * w].reshape(h, w, 3).copy()


def test_relay_delivers_the_newest_frame_without_a_queue(qtbot):
    relay = FrameRelay()
    got = []
    relay.frame.connect(got.append)
    t = threading.Thread(target=lambda: [relay.push(i) for i in range(100)])
    t.start()
    t.join()
    qtbot.waitUntil(lambda: bool(got) and got[-1] == 99, timeout=2000)
    assert got == [0, 99] and relay.skipped == 98


def test_qimage_keeps_its_pixels():
    a = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    img = qimage_from_rgb(a)
    assert (img.width(), img.height()) == (5, 4)
    assert img.pixelColor(2, 1).getRgb()[:3] == tuple(int(v) for v in a[1, 2])


def test_participant_window_shows_only_rendered_frames(qtbot, synthetic_model, clip):
    session, src = _session(synthetic_model, clip)
    win = ParticipantWindow()
    qtbot.addWidget(win)
    assert win.windowFlags() & Qt.WindowType.FramelessWindowHint
    assert win.cursor().shape() == Qt.CursorShape.BlankCursor
    assert win.view.cursor().shape() == Qt.CursorShape.BlankCursor
    assert not win.findChildren(QLabel)  # no text anywhere
    win.resize(W, H)
    win.show()
    qtbot.waitExposed(win)
    seen = []
    session.participant_sinks.append(win.show_frame)
    session.monitor_sinks.append(seen.append)
    for _ in range(N):
        session.step()
        shown = _grab_rgb(win)
        mon = seen[-1]
        assert shown.shape == (H, W, 3)
        assert np.array_equal(shown, mon.output.image)  # the rendered frame, pixel for pixel
        assert not resembles(shown, mon.camera)
    assert [m.output.held for m in seen] == [i in (6, 7) for i in range(N)]
    with pytest.raises(TypeError, match="rendered frames"):
        win.show_frame(seen[-1])  # a MonitorFrame (it carries the camera image)
    session.close()


def test_participant_window_goes_full_screen_on_a_chosen_screen(qtbot):
    from PySide6.QtGui import QGuiApplication

    win = ParticipantWindow()
    qtbot.addWidget(win)
    win.show_on_screen(0)
    qtbot.waitExposed(win)
    assert win.isFullScreen()
    assert win.geometry() == QGuiApplication.screens()[0].geometry()
    with pytest.raises(ValueError, match="no screen"):
        win.show_on_screen(99)


def test_control_window_hotkeys_sliders_and_readout(qtbot, synthetic_model, clip):
    sched = Schedule.from_json([{"t": 0.2, "set": {"pose_gain": 0.5}, "name": "half pose"}])
    session, _ = _session(synthetic_model, clip, schedule=sched)
    ctl = ControlWindow(session)
    qtbot.addWidget(ctl)
    ctl.show()
    qtbot.waitExposed(ctl)
    relay = FrameRelay()
    relay.frame.connect(ctl.show_frame)
    session.monitor_sinks.append(relay.push)
    assert [b.text() for b in ctl.condition_buttons] == ["1  half pose"]

    session.step()
    qtbot.waitUntil(lambda: ctl.frames_shown == 1, timeout=2000)
    assert "fps" in ctl.readout.text() and "latency" in ctl.readout.text()

    ctl.sliders["shape_gain"].setValue(150)  # the experimenter drags the slider
    m = session.step()
    assert m.settings.values.shape_gain == 1.5 and m.settings.values.condition == "manual"

    qtbot.keyClick(ctl, Qt.Key.Key_1)  # hotkey 1
    for _ in range(5):
        m = session.step()
    assert m.settings.values.condition == "half pose" and m.settings.values.pose_gain == 0.5
    qtbot.waitUntil(lambda: ctl.last_frame is m, timeout=2000)
    assert ctl.sliders["pose_gain"].value() == 50  # the slider follows the schedule/hotkey
    assert ctl.condition_buttons[0].isChecked()
    assert "half pose" in ctl.status_line.text()
    session.close()


def test_open_live_windows_runs_a_session(qtbot, synthetic_model, clip, tmp_path):
    from studio.qt.context import StudioContext

    ctx = StudioContext(show_dialogs=False)
    session, src = _session(synthetic_model, clip, log_path=tmp_path / "live.csv")
    wins = open_live_windows(ctx, session=session, fullscreen=False, start=False)
    assert isinstance(wins, LiveWindows)
    qtbot.addWidget(wins.control)
    qtbot.addWidget(wins.participant)
    assert wins.participant.isVisible() and wins.control.isVisible()
    with qtbot.waitSignal(wins.finished, timeout=30000) as sig:
        wins.start()
    summary = sig.args[0]
    assert summary.frames == N and summary.lost == 2
    qtbot.waitUntil(lambda: wins.participant.frames_shown >= 1, timeout=2000)
    last = wins.participant.last_frame
    assert last is not None and last.frame_index == N - 1
    assert (tmp_path / "live.csv").exists()
    assert "session ended" in wins.control.status_line.text()
    wins.close()


def test_open_live_windows_reports_a_missing_model(qtbot):
    from studio.qt.context import StudioContext

    ctx = StudioContext(show_dialogs=False)
    errors = []
    ctx.error_reported.connect(lambda *a: errors.append(a))
    assert open_live_windows(ctx, source=0) is None
    assert errors and "no model" in errors[0][1]


def test_control_window_render_choice_is_shown_and_refused_for_a_copy(qtbot, synthetic_model, clip):
    from studio.core.builder import build_aam
    from studio.core.synthetic import make_training_set

    images, shapes, _, face = make_training_set(12, seed=5)
    other = build_aam(images, shapes, face.template, person="other")
    session, _ = _session(synthetic_model, clip, target_model=other)
    ctl = ControlWindow(session)
    qtbot.addWidget(ctl)
    relay = FrameRelay()
    relay.frame.connect(ctl.show_frame)
    session.monitor_sinks.append(relay.push)
    assert ctl.render_box.currentIndex() == 0 and ctl.render_box.isEnabled()

    ctl.render_box.setCurrentIndex(1)  # video pixels, own face
    m = session.step()
    assert m.settings.values.render == "video" and m.output.render == "video"
    qtbot.waitUntil(lambda: ctl.last_frame is m, timeout=2000)
    assert "VIDEO PIXELS" in ctl.readout.text()

    ctl.target_box.setCurrentIndex(1)  # other (copy): implies the model-only render
    m = session.step()
    assert m.settings.values.target == "other" and m.output.render == "model"
    qtbot.waitUntil(lambda: ctl.last_frame is m, timeout=2000)
    assert ctl.render_box.currentIndex() == 0 and not ctl.render_box.isEnabled()
    assert "model-only" in ctl.readout.text()
    ctl._on_render(1)  # forced (the box is disabled): refused, said in the status line
    assert "never used for a copy or map" in ctl.status_line.text()
    assert session.step().output.render == "model"
    session.close()
