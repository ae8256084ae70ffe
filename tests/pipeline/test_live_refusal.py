"""The video-pixel render with a copy or map is refused with a StudioError naming what asked.

The refusal itself is older (the participant must never see the tracked person's camera
pixels carried onto another face); these tests pin that it is a
:class:`~studio.pipeline.live.VideoRenderRefused` (a StudioError, shown in one line by the
control window and the CLI, and still a ValueError) whose message names who asked (the start
settings, a condition), the copy or map and the target.
"""

from __future__ import annotations

import pytest

from studio.errors import StudioError
from studio.pipeline.live import LiveSession, Schedule, VideoRenderRefused
from studio.pipeline.live.settings import VIDEO_REFUSED, LiveValues
from tests.pipeline.live_helpers import ListSource, OracleTracker, talking_clip

N = 3


@pytest.fixture(scope="module")
def clip(synthetic_set):
    return talking_clip(synthetic_set[3], N)


def _session(model, clip, **kw):
    frames, pts = clip
    return LiveSession(
        ListSource(frames),
        model,
        tracker=OracleTracker(model, pts),
        renderer="cpu",
        target_model={"other": model},
        **kw,
    )


@pytest.mark.parametrize(
    ("kw", "mode"),
    [
        ({"settings": {"render": "video"}, "transfer": "copy"}, "copy"),
        ({"settings": {"render": "video", "target": "other", "transfer": "map"}}, "map"),
    ],
)
def test_start_settings_asking_for_video_pixels_with_a_transfer(synthetic_model, clip, kw, mode):
    with pytest.raises(VideoRenderRefused) as e:
        _session(synthetic_model, clip, **kw)
    assert isinstance(e.value, StudioError) and isinstance(e.value, ValueError)
    assert str(e.value) == (
        f"the session's start settings: render 'video' with a {mode} onto 'other' is "
        f"refused: {VIDEO_REFUSED}"
    )
    assert "\n" not in str(e.value)


def test_a_condition_asking_for_video_pixels_while_a_copy_is_in_force(synthetic_model, clip):
    sched = Schedule.from_json({"conditions": {"pixels": {"set": {"render": "video"}}}})
    s = _session(synthetic_model, clip, transfer="copy", schedule=sched)
    try:
        with pytest.raises(VideoRenderRefused) as e:
            s.apply_condition("pixels")
        assert str(e.value) == (
            f"condition 'pixels': render 'video' with a copy onto 'other' is refused: "
            f"{VIDEO_REFUSED}"
        )
        # a setting (a slider, the GUI's render box): the same error, without a condition
        with pytest.raises(VideoRenderRefused, match="^render 'video' with a copy onto 'other'"):
            s.settings.set(render="video")
        assert s.step().output.render == "model"  # nothing refused was applied
    finally:
        s.close()


def test_live_values_refuse_with_the_target_named():
    with pytest.raises(VideoRenderRefused) as e:
        LiveValues(target="b", transfer="map", render="video")
    assert e.value.problem == f"render 'video' with a map onto 'b' is refused: {VIDEO_REFUSED}"
