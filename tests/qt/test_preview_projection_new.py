"""The window's preview projects the appearance as the export does.

The tracking job stores each frame's colour appearance in the document's track
(:func:`studio.qt.panels.tracking.colour_appearance`), and the preview steps its smoothing
and delay over those values before the frame it shows (``PreviewEngine._catch_up``); the
export projects every frame with its face-box projector
(:class:`studio.pipeline.export.frame.FaceBoxProjector`) at the points of the track's file.
On a face larger than the model's base frame (shrunk before it is sampled) the job's old
whole-frame projection (``AAM.project_appearance``) differed from the export's by about
1e-3 sd, so a smoothed preview was not the exported frame.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from studio.core.manipulate import Manipulation, Smoothing
from studio.core.template import face_size
from studio.io.video import VideoReader
from studio.pipeline.export.frame import FaceBoxProjector, FrameRenderer, track_reference
from studio.qt.panels.tracking import PreviewEngine, track_clip_job, track_points
from tests.pipeline.large_face_clip import FPS, N, record_large_face


@pytest.fixture(scope="module")
def tracked(synthetic_set, synthetic_model, tmp_path_factory):
    """The large-face recording, its frames and the document track the tracking job makes."""
    path = tmp_path_factory.mktemp("preview_projection") / "recorded.mp4"
    truth = record_large_face(path, synthetic_set[3])
    assert synthetic_model.face_size / face_size(truth[0]) < 0.75  # the shrinking case
    with VideoReader(path) as r:
        frames = [img for _, _, img in r.frames()]
    track = track_clip_job(str(path), synthetic_model, "synthetic", init_points=truth[0])
    assert track.success.all()
    return path, frames, track


def test_the_tracking_job_projects_with_the_exports_projector(synthetic_model, tracked):
    _, frames, track = tracked
    pts, ok = track_points(track)  # as the export reads the track's file
    project = FaceBoxProjector(synthetic_model)
    for i, frame in enumerate(frames):
        assert ok[i]
        np.testing.assert_array_equal(track.appearance_params[i], project(frame, pts[i]))


def test_a_smoothed_preview_frame_is_the_exported_frame(synthetic_model, tracked):
    """With smoothing the preview steps the track's stored appearance over frames 0..i-1
    (without drawing them) and then draws frame i; the export steps and draws them all."""
    _, frames, track = tracked
    m = synthetic_model
    manip = Manipulation(
        shape_gain=1.4, appearance_gain=1.3, smoothing=Smoothing(min_cutoff=0.5, beta=0.3)
    )
    settings = {"manipulation": manip.to_dict(), "render": "video"}
    engine = PreviewEngine(SimpleNamespace())
    try:
        shown = engine.render(
            "manipulated", m, track, N - 1, frames[-1], settings, manip, None, FPS, "cpu"
        )
    finally:
        engine.release()
    pts, ok = track_points(track)
    with FrameRenderer(
        m,
        settings,
        size=frames[0].shape[1::-1],
        renderer="cpu",
        fps=FPS,
        reference=track_reference(m, pts, ok),
    ) as fr:
        exported = [fr.render(i, f, pts[i]) for i, f in enumerate(frames)][-1]
    np.testing.assert_array_equal(shown.appearance_params, exported.appearance_params)
    np.testing.assert_array_equal(shown.shape_params, exported.shape_params)
    np.testing.assert_array_equal(shown.image, exported.image)
