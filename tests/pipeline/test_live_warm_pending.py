"""The live warm-up covers what the session will begin with, including what a slider set
after the session was made and before it began (a request the first frame applies):
``render="video"`` then draws the video-pixel render at the warm-up (so the first video
frame does not pay llvmpipe's first-use work), and a target face no condition names is
made at the warm-up (its copy model, not mid-session)."""

from __future__ import annotations

import numpy as np
import pytest

from studio.pipeline.live import LiveSession, LiveSettings
from studio.pipeline.live.schedule import Condition, Schedule
from tests.pipeline.live_helpers import H, ListSource, OracleTracker, W, talking_clip


@pytest.fixture(scope="module")
def clip(synthetic_set):
    return talking_clip(synthetic_set[3], 4)


def _session(model, clip, **kw) -> LiveSession:
    frames, pts = clip
    return LiveSession(
        ListSource(frames),
        model,
        tracker=OracleTracker(model, pts, (), ()),
        renderer="gl",
        **kw,
    )


def _video_draws(s: LiveSession) -> list[str]:
    """Spy on the session's draws: the list of modes drawn (filled as it draws)."""
    modes: list[str] = []
    draw = s.faces.draw

    def spy(key, values, p, lam, q, mode="model", *args):
        modes.append(mode)
        return draw(key, values, p, lam, q, mode, *args)

    s.faces.draw = spy
    return modes


def test_upcoming_is_the_values_with_the_pending_requests():
    ls = LiveSettings({"shape_gain": 1.0})
    assert ls.upcoming() == ls.values
    ls.set(render="video")
    ls.set(shape_gain=1.5)
    assert ls.values.render == "model"  # not applied yet
    up = ls.upcoming()
    assert up.render == "video" and up.shape_gain == 1.5
    assert ls.values.render == "model" and ls.values.shape_gain == 1.0  # nothing applied
    frame = ls.advance(0.0)
    assert frame.values == up and ls.upcoming() == ls.values == up
    # a render=video made while no target was in force, refused when a target comes first
    ls.set(render="model")
    ls.advance(0.04)
    ls.set(target="b", transfer="copy")
    ls.set(render="video")
    up = ls.upcoming()
    assert up.target == "b" and up.render == "model"
    assert ls.advance(0.08).values == up


def test_a_video_render_set_before_begin_is_warmed_up(synthetic_model, clip):
    s = _session(synthetic_model, clip)
    try:
        assert not s.video_render_used()
        s.settings.set(render="video")  # a control, after the session was made
        assert s.video_render_used()
        modes = _video_draws(s)
        s.warm_up((W, H))
        assert modes.count("video") == 3  # as with render="video" in the start settings
        n = len(modes)
        s.step(timeout=2.0)  # and the first frame is drawn with it
        assert modes[n:] == ["video"]
    finally:
        s.close()


def test_the_warm_up_follows_the_last_request(synthetic_model, clip):
    """Video set and then set back before the session began: it begins model-only, and
    the warm-up draws no video frame."""
    s = _session(synthetic_model, clip)
    try:
        s.settings.set(render="video")
        s.settings.set(render="model")
        assert not s.video_render_used()
        modes = _video_draws(s)
        s.warm_up((W, H))
        assert "video" not in modes and modes
    finally:
        s.close()


def test_a_target_chosen_before_begin_is_made_at_the_warm_up(synthetic_model, clip):
    """A schedule whose conditions name no target: the face a control chose before the
    session began is made (its copy model) and drawn at the warm-up; a render=video
    requested after it is refused there as at the frame (a copy is model-only)."""
    conditions = {"baseline": Condition("baseline", {"shape_gain": 1.0})}
    s = _session(
        synthetic_model,
        clip,
        target_model={"b": synthetic_model},
        schedule=Schedule(conditions=conditions),
    )
    try:
        assert list(s._identities) == [(None, None)]
        s.settings.set(target="b", transfer="copy")
        s.settings.set(render="video")
        assert not s.video_render_used()
        modes = _video_draws(s)
        s.warm_up((W, H))
        assert ("b", "copy") in s._identities
        assert "video" not in modes and len(modes) == 4  # two faces, two draws each
        out = s._identities[("b", "copy")].state.output_model
        assert out.meta.get("copy_onto")  # the copy model, made before any frame
        assert np.isfinite(out.shape.mean).all()
    finally:
        s.close()
