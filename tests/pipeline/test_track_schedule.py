"""The tracker's re-detection back-off after long absences, and track timestamps at frame
rates other than 25 fps (issue 12).

Back-off, as documented in :class:`studio.pipeline.track.Tracker`: while the face is lost
the detector runs on every frame at first, then less often, but at least every
``redetect_every`` frames however long the absence. The expected schedule below is written
from that description (every frame for the first three misses, then a wait that grows by
one frame every three misses up to ``redetect_every - 1``), not from the code.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.synthetic import make_training_set
from studio.io.video import VideoWriter
from studio.pipeline import track as T

H, W = 288, 360


@pytest.fixture(scope="module")
def synth():
    images, shapes, _, face = make_training_set(20, seed=0, image_shape=(H, W))
    return build_aam(images, shapes, face.template), face


def expected_attempts(n_frames: int, every: int) -> list[int]:
    """Frames (1-based) on which a tracker with no face in view asks the detector."""
    out, frame, misses = [], 1, 0
    while frame <= n_frames:
        out.append(frame)
        misses += 1
        wait = min(misses // 3, every - 1)  # 0, 0, 1, 1, 1, 2, 2, 2, 3, ...
        frame += 1 + wait
    return out


def test_expected_schedule_reads_as_documented():
    got = expected_attempts(60, 5)
    assert got[:6] == [1, 2, 3, 5, 7, 9]
    gaps = np.diff(got)
    assert gaps.max() == 5 and np.all(gaps[-3:] == 5)  # capped at redetect_every


def _count_detections(monkeypatch, tracker):
    calls = []

    def no_face(grey, typical, near=None):
        calls.append(tracker._frame)
        return None, "no face detected"

    monkeypatch.setattr(tracker, "_try_detection", no_face)
    return calls


@pytest.mark.parametrize("every", [1, 3, 5, 8])
def test_redetection_backs_off_but_never_beyond_redetect_every(synth, monkeypatch, every):
    model, _ = synth
    tracker = T.Tracker(model, detector="haar", redetect_every=every)
    calls = _count_detections(monkeypatch, tracker)
    grey = np.full((H, W), 60, np.uint8)
    steps = [tracker.step(grey) for _ in range(120)]
    assert calls == expected_attempts(120, every)
    assert all(s.lost for s in steps)
    waiting = [i + 1 for i, s in enumerate(steps) if s.reason == "lost (detector waiting)"]
    assert sorted(set(range(1, 121)) - set(waiting)) == calls
    # a frame the detector skipped costs nothing and reports no residual
    assert all(np.isnan(steps[i - 1].residual) for i in waiting)


def test_the_back_off_starts_again_after_the_face_was_found(synth, monkeypatch):
    """A face found by the detector resets the count of misses: the next absence is
    searched on every frame at first again."""
    model, face = synth
    tracker = T.Tracker(model, detector="haar", redetect_every=5)
    pts = face.shape(np.zeros(5), 144.0, 0.0, (180.0, 144.0))
    face_img = face.render(pts, (H, W))[..., 1]
    calls = []

    def detector(grey, typical, near=None):
        # a detector that finds the known face when it is in view
        calls.append(tracker._frame)
        if grey.std() == 0:
            return None, "no face detected"
        return tracker._try([pts], grey, tracker.init_iterations, 5, typical)

    monkeypatch.setattr(tracker, "_try_detection", detector)
    blank = np.full((H, W), 60, np.uint8)
    steps = [tracker.step(blank) for _ in range(30)]
    steps += [tracker.step(face_img) for _ in range(6)]
    assert calls[: len(expected_attempts(30, 5))] == expected_attempts(30, 5)
    assert steps[-1].success and steps[-2].success
    calls.clear()
    for _ in range(12):
        tracker.step(blank)
    # frame 37 is fitted from the previous shape, rejected, and the detector asked at once
    # (a fresh absence): then the back-off from its start
    assert [c - 36 for c in calls] == expected_attempts(12, 5)


# ---------------------------------------------------------------------------- rates
def _write(path, face, fps, n):
    pts = face.shape(np.zeros(5), 144.0, 0.0, (180.0, 144.0))
    frame = face.render(pts, (H, W))
    with VideoWriter(path, fps, W, H) as w:
        for _ in range(n):
            w.write(frame)
    return pts


@pytest.mark.parametrize(
    "fps", [Fraction(30000, 1001), Fraction(12), Fraction(50), Fraction(25, 2)]
)
def test_timestamps_follow_the_video_rate(synth, tmp_path, fps):
    """Timestamps are frame / fps at the file's own rate, in the track, the CSV and the
    sidecar, for NTSC 29.97, 12, 50 and 12.5 fps."""
    model, face = synth
    n = 6
    path = tmp_path / f"v{float(fps):.2f}.mp4"
    pts = _write(path, face, fps, n)
    track = T.track_video(path, model, init_points=pts, appearance=False)
    assert track.n_frames == n
    expect = np.array([float(Fraction(i) / fps) for i in range(n)])
    np.testing.assert_allclose(track.timestamps, expect, rtol=0, atol=1e-6)
    assert track.meta["fps"] == pytest.approx(float(fps), rel=1e-6)
    csv = T.write_track_csv(tmp_path / "t.csv", track, model)
    rows = [line.split(",") for line in csv.read_text().splitlines()[1:]]
    assert [r[1] for r in rows] == [f"{float(Fraction(i) / fps):.6f}" for i in range(n)]
    back = T.read_track_csv(csv)
    np.testing.assert_allclose(back.timestamps, expect, rtol=0, atol=1e-6)
    assert back.meta["fps"] == pytest.approx(float(fps), rel=1e-6)


# ---------------------------------------------------------------------------- timing
class _Clock:
    """A fake ``time`` module for track.py: ``perf_counter`` advances 7 ms per call."""

    def __init__(self):
        self.t = 100.0
        self.strftime = __import__("time").strftime

    def perf_counter(self):
        self.t += 0.007
        return self.t


def test_fit_ms_is_the_frame_time_in_milliseconds(synth, monkeypatch):
    """With a clock that advances 7 ms between reads, a step that reads it on entry and
    once when done reports exactly 7 ms: fitted, lost, and waiting frames alike."""
    model, face = synth
    pts = face.shape(np.zeros(5), 144.0, 0.0, (180.0, 144.0))
    tracker = T.Tracker(model, init_points=pts, detector="haar")
    monkeypatch.setattr(tracker, "_try_detection", lambda g, t, near=None: (None, "none"))
    monkeypatch.setattr(T, "time", _Clock())
    img = face.render(pts, (H, W))[..., 1]
    blank = np.full((H, W), 60, np.uint8)
    steps = [tracker.step(img), tracker.step(img)] + [tracker.step(blank) for _ in range(8)]
    assert steps[0].success and steps[1].success and steps[-1].lost
    assert any(s.reason == "lost (detector waiting)" for s in steps)
    assert [s.fit_ms for s in steps] == pytest.approx([7.0] * len(steps), abs=1e-9)
