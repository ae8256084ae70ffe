"""The live warm-up draws the video-pixel render with its eyes and mouth opened past the
canvas's too, so the fill, cavity and teeth runs meet the GL driver before frame 0."""

from __future__ import annotations

import numpy as np

from studio.core.render_video import RingMesh
from studio.pipeline.live import LiveSession
from studio.pipeline.live.session import _narrowed
from tests.pipeline.live_helpers import H, ListSource, OracleTracker, W, talking_clip

GROUPS = ("mouth_inner", "right_eye", "left_eye")


def test_narrowed_closes_eyes_and_mouth_about_their_centres_only(synthetic_model):
    pts = synthetic_model.shape_instance(np.zeros(synthetic_model.n_shape_modes))
    got = _narrowed(synthetic_model, pts, 0.4)
    groups = synthetic_model.template.groups
    inside = np.zeros(len(pts), bool)
    for g in GROUPS:
        idx = np.asarray(groups[g])
        inside[idx] = True
        np.testing.assert_allclose(np.ptp(got[idx, 1]), 0.4 * np.ptp(pts[idx, 1]), rtol=1e-12)
        np.testing.assert_allclose(got[idx, 1].mean(), pts[idx, 1].mean(), atol=1e-9)
        np.testing.assert_array_equal(got[idx, 0], pts[idx, 0])
    np.testing.assert_array_equal(got[~inside], pts[~inside])


def test_warm_up_draws_a_video_frame_with_the_fill_on(synthetic_model, synthetic_set):
    frames, pts = talking_clip(synthetic_set[3], 4)
    s = LiveSession(
        ListSource(frames),
        synthetic_model,
        settings={"render": "video"},
        tracker=OracleTracker(synthetic_model, pts, (), ()),
        renderer="gl",
    )
    calls = []
    draw = s.faces.draw

    def spy(key, values, p, lam, q, mode="model", frame=None, points=None, app=None):
        if mode == "video":
            out = synthetic_model.shape_instance(np.asarray(p), q)
            calls.append((np.array(points), out, frame))
        return draw(key, values, p, lam, q, mode, frame, points, app)

    s.faces.draw = spy
    try:
        s.warm_up((W, H))
    finally:
        s.close()
    assert len(calls) == 3
    mesh = RingMesh(synthetic_model)
    fill_on = []
    for canvas_points, out_points, canvas in calls:
        m = mesh.frame(canvas_points, out_points, canvas)
        fill_on.append(bool((m.weight[: mesh.n_template_kept, :, 1] > 0).any()))
    # the first draws are at gain 1 (nothing stretched), the last opens eyes and mouth
    assert fill_on == [False, False, True]
