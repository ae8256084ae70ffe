"""Live and export agree: a participant sees exactly what the export of the same video makes.

A recorded video is played through a :class:`~studio.pipeline.live.LiveSession` (decoded as
the live file source decodes it, every frame handed over in order) and tracked by the real
tracker; the export of the same video with the same settings, given the points the live
session tracked, renders every frame to the same RGB bytes before encoding (the export's
writer is replaced by one that keeps the frames it is given). The face is larger than the
model's base frame, so both shrink it before projecting the appearance: there the live
session's old crop projection (``project_appearance_cropped``) differed from the export's
face-box projector by up to 0.12 sd and the frames by a few grey levels.

At 720p the model-only faces are compared directly, wherever the face is: live draws them
in a box round the face, the export in the whole frame (on GL they differed by one grey
level on a few pixels a frame until both drew the face in its own box's coordinates).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from studio.core.template import face_size
from studio.io.camera import CapturedFrame
from studio.io.video import VideoReader
from studio.pipeline import export as E
from studio.pipeline.export.frame import FaceBoxProjector, FrameRenderer
from studio.pipeline.live import LiveSession
from studio.pipeline.live.rendering import BoxedCompositor, FaceRenderer
from tests.pipeline.large_face_clip import FPS, H, N, W, record_large_face

GAINS = {"shape_gain": 1.4, "appearance_gain": 1.3}
BACKGROUND = (128, 128, 128)


class FileFrames:
    """The recorded video decoded as the live session's file source decodes it
    (``cv2.VideoCapture``, BGR -> RGB), every frame handed over in order (a paced file
    source drops frames a slow consumer misses; here none may be missing)."""

    is_file = True
    fps = FPS

    def __init__(self, path: Path):
        cap = cv2.VideoCapture(str(path))
        self.frames = []
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            self.frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        cap.release()
        self.width, self.height = W, H
        self.i = self.captured = self.dropped = 0
        self.ended = False

    def latest(self, timeout=None):
        if self.i >= len(self.frames):
            self.ended = True
            return None
        f = CapturedFrame(self.i, time.perf_counter(), self.frames[self.i])
        self.i += 1
        self.captured += 1
        return f

    def stop(self, timeout=5.0):
        return True


class KeptFrames:
    """Stands in for the export's video writer: keeps the RGB frames it is given."""

    x264_asm = None

    def __init__(self):
        self.images: list[np.ndarray] = []

    def write(self, image):
        assert isinstance(image, np.ndarray), "the RGB path was expected"
        self.images.append(image.copy())

    def close(self):
        pass

    def abort(self):
        pass


@pytest.fixture(scope="module")
def recorded(synthetic_set, tmp_path_factory):
    """A lossless recording of the synthetic person talking, their face twice the model's
    size; returns (path, true points)."""
    path = tmp_path_factory.mktemp("live_export") / "recorded.mp4"
    return path, record_large_face(path, synthetic_set[3])


def _live(model, path, init, render, renderer):
    """The participant images and tracked points of a live session over the recording."""
    source = FileFrames(path)
    images: dict[int, np.ndarray] = {}
    points: dict[int, np.ndarray | None] = {}
    s = LiveSession(
        source,
        model,
        settings={**GAINS, "render": render},
        renderer=renderer,
        init_points=init,
        background=BACKGROUND,
        feather_px=4.0,
    )
    s.participant_sinks.append(lambda pf: images.__setitem__(pf.frame_index, pf.image.copy()))
    s.monitor_sinks.append(lambda mon: points.__setitem__(mon.frame_index, mon.points))
    try:
        summary = s.run()
    finally:
        s.close()
    assert summary.frames == N and summary.lost == 0 and summary.held == 0
    assert type(s._project) is FaceBoxProjector  # the export's class, not a copy
    return source.frames, images, np.stack([points[i] for i in range(N)])


def _export(model, path, track, render, renderer, tmp_path, monkeypatch):
    """The export's RGB frames before encoding (the RGB path: the source's planes are not
    passed through, so each frame reaches the writer as the compositor drew it)."""
    import studio.io.video as video_io
    import studio.pipeline.export.video as export_video

    kept = KeptFrames()
    monkeypatch.setattr(export_video, "_open_writer", lambda *a, **k: (kept, None))
    monkeypatch.setattr(video_io, "yuv_colour_of", lambda *a, **k: None)
    settings = E.ExportSettings.from_dict(
        {
            **GAINS,
            "render": render,
            # live draws the model-only face on its plain background colour
            "background": "plain" if render == "model" else "composite",
            "background_colour": list(BACKGROUND),
            "feather_px": 4.0,
        }
    )
    res = E.export_video(
        path, model, track, tmp_path / "out.mp4", settings, renderer=renderer, record=False
    )
    assert res.failed_frames == [] and len(kept.images) == N
    return kept.images


def _renderer(name: str) -> str:
    if name == "gl":
        from studio.render.gl import GLUnavailable, create_context

        try:
            create_context().release()
        except GLUnavailable as e:
            pytest.skip(f"no OpenGL context: {e}")
    return name


@pytest.mark.parametrize("renderer", ["cpu", pytest.param("gl", marks=pytest.mark.gl)])
@pytest.mark.parametrize("render", ["video", "model"])
def test_the_live_frame_is_the_exported_frame(
    synthetic_model, recorded, render, renderer, tmp_path, monkeypatch
):
    renderer = _renderer(renderer)
    path, truth = recorded
    m = synthetic_model
    # the case where the two projections differed: the face is shrunk to the model's size
    assert m.face_size / face_size(truth[0]) < 0.75
    live_frames, live_images, tracked = _live(m, path, truth[0], render, renderer)
    with VideoReader(path) as r:  # the export decodes the same pixels
        for (_, _, a), b in zip(r.frames(), live_frames, strict=True):
            np.testing.assert_array_equal(a, b)
    exported = _export(m, path, tracked, render, renderer, tmp_path, monkeypatch)
    for i, image in enumerate(exported):
        assert not np.array_equal(image, live_frames[i])  # the gains changed the face
        np.testing.assert_array_equal(live_images[i], image, err_msg=f"frame {i}")


@pytest.mark.parametrize("renderer", ["cpu", pytest.param("gl", marks=pytest.mark.gl)])
def test_the_live_model_face_is_the_exported_face_at_720p(synthetic_model, renderer):
    """Live's model-only compositor (a :class:`BoxedCompositor`, the face drawn in a box
    round it) and the export's (the whole frame) give the same bytes at 720p for faces at
    random places and scales (every fraction of a pixel), at the frame's four edges
    (partly outside) and one that outgrows live's box."""
    renderer = _renderer(renderer)
    m = synthetic_model
    w, h = 1280, 720
    faces = FaceRenderer(m, {}, renderer=renderer, background=BACKGROUND, feather_px=4.0)
    faces.resize((w, h))
    live = faces.compositor(faces.identity((None, None)), "model")
    settings = E.ExportSettings.from_dict(
        {
            **GAINS,
            "render": "model",
            "background": "plain",
            "background_colour": list(BACKGROUND),
            "feather_px": 4.0,
        }
    )
    export = FrameRenderer(m, settings, size=(w, h), renderer=renderer).compositor
    try:
        assert isinstance(live, BoxedCompositor) and live.name == export.name == renderer
        rng = np.random.default_rng(8)
        base = m.base.base_points - m.base.base_points.mean(0)
        cases = []
        for _ in range(12):
            cases.append(base * rng.uniform(1.5, 3.0) + rng.uniform([150, 150], [w - 150, h - 150]))
        s = 2.0
        cases += [base * s + [20, h / 2], base * s + [w / 2, 15], base * s + [w - 25, h / 2]]
        cases += [base * s + [w / 2, h - 10], base * s + [-40.3, -30.7]]
        cases.append(base * 4.5 + [w / 2 + 0.37, h / 2 - 0.61])  # past live's box
        for k, dst in enumerate(cases):
            lam = rng.normal(0, 0.7, m.n_appearance_modes)
            a = live.compose(None, None, dst, lam)
            b = export.compose(None, None, dst, lam)
            assert (b != BACKGROUND).any(axis=2).sum() > 500, k  # a face was drawn
            np.testing.assert_array_equal(a, b, err_msg=f"face {k}")
        assert live.remade == 1 and live.box[0] * live.box[1] < w * h
    finally:
        faces.release()
        export.close()
