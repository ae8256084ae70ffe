"""The live windows show a refused video-pixel render (with a copy or map) in one line.

The control window's status line shows a refused condition's error as is (it names the
condition, the copy and the target); a session that cannot start because its start
settings ask for it is reported by its own message, never as "Something went wrong" with
a traceback.
"""

from __future__ import annotations

import pytest

from studio.pipeline.live import LiveSession, Schedule
from studio.pipeline.live.settings import VIDEO_REFUSED
from studio.qt.context import StudioContext
from studio.qt.live import ControlWindow, open_live_windows
from tests.pipeline.live_helpers import ListSource, OracleTracker, talking_clip

N = 3


@pytest.fixture(scope="module")
def clip(synthetic_set):
    return talking_clip(synthetic_set[3], N)


def test_the_control_window_shows_a_refused_condition_in_one_line(qtbot, synthetic_model, clip):
    frames, pts = clip
    sched = Schedule.from_json({"conditions": {"pixels": {"set": {"render": "video"}}}})
    session = LiveSession(
        ListSource(frames),
        synthetic_model,
        tracker=OracleTracker(synthetic_model, pts),
        renderer="cpu",
        target_model={"other": synthetic_model},
        transfer="copy",
        schedule=sched,
    )
    try:
        ctl = ControlWindow(session)
        qtbot.addWidget(ctl)
        ctl.apply_condition("pixels")  # its hotkey
        assert ctl.status_line.text() == (
            f"condition 'pixels': render 'video' with a copy onto 'other' is refused: "
            f"{VIDEO_REFUSED}"
        )
        assert session.step().output.render == "model"
    finally:
        session.close()


def test_a_session_refused_at_the_start_is_reported_by_its_message(qtbot, synthetic_model, clip):
    frames, pts = clip
    ctx = StudioContext(show_dialogs=False)
    reported = []
    ctx.error_reported.connect(lambda title, msg, details: reported.append((title, msg, details)))
    wins = open_live_windows(
        ctx,
        source=ListSource(frames),
        model=synthetic_model,
        start=False,
        settings={"render": "video"},
        target_model={"other": synthetic_model},
        transfer="map",
        renderer="cpu",
        tracker=OracleTracker(synthetic_model, pts),
    )
    assert wins is None
    assert reported == [
        (
            "Cannot start the live session",
            f"the session's start settings: render 'video' with a map onto 'other' is "
            f"refused: {VIDEO_REFUSED}",
            "",  # no traceback
        )
    ]
