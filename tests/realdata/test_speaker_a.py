"""Real-footage tier: build, track and export speaker-a (../shared/data/video) and check
the figures docs/benchmarks.md prints stay within their documented bounds.

* 20 frames spread over the clip, auto-labelled (dlib, ``studio.pipeline.autolandmark``),
  build with the defaults;
* track from the face detector; error against dlib on the other frames in % of the
  interocular distance: issue 2's bounds, mean <= 3% and < 2% of the frames lost
  (documented: 1.56%, none lost);
* export at gain 1 and 1.5 (H.264, as a user gets it): face PSNR at gain 1 >= 25 dB
  (documented 29.9-31); the std of the inner-lip opening (dlib on the export) at gain 1.5
  over the source's within 1.2-1.9 (documented 1.19-1.30 for speaker-a).

The measurements are written here, not taken from bench/. Skipped when the shared data or
the dlib predictor is absent. Every fourth unseen frame is measured (45 of the clip's 179
unseen frames; dlib on a 700 px frame is most of the tier's CPU time). Measured on all 179
at 2026-12-17 (/tmp figures, not kept): error 1.43% of the IOD, face PSNR 40.2 dB, opening
ratio 1.334; on every fourth frame, each of the four offsets: error 1.40-1.53%, PSNR
40.21-40.25 dB, ratio 1.325-1.342 (every other frame, as before: 1.40-1.47%, 40.21-40.25,
1.326-1.341), no frame lost, dlib finding every face.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.realdata

VIDEO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "video" / "speaker-a.mp4"
N_TRAIN = 20
EVERY = 4  # measure every fourth unseen frame


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    if not VIDEO.exists():
        pytest.skip(f"shared data {VIDEO} not present")
    from studio.pipeline import autolandmark

    if not autolandmark.available():
        pytest.skip("the dlib 68-point predictor is not installed")
    from studio.core.builder import build_aam
    from studio.core.template import load_template
    from studio.io.model_file import save_model
    from studio.io.video import VideoReader
    from studio.pipeline.export import export_video
    from studio.pipeline.track import track_video, write_track_csv

    d = tmp_path_factory.mktemp("speaker-a")
    with VideoReader(VIDEO) as r:
        frames = [img for _, _, img in r.frames()]
    n = len(frames)
    train = np.linspace(0, n - 1, N_TRAIN).round().astype(int)
    unseen = np.setdiff1d(np.arange(n), train)[::EVERY]

    def dlib(imgs):
        out = []
        for img in imgs:
            found = autolandmark.detect_landmarks(img, min_size=80)
            out.append(found[0] if found else np.full((68, 2), np.nan))
        return np.stack(out)

    train_pts = dlib([frames[i] for i in train])
    assert np.isfinite(train_pts).all(), "dlib found no face in a training frame"
    model = build_aam([frames[i] for i in train], list(train_pts), load_template("ibug68"))
    save_model(d / "a.npz", model)
    track = track_video(VIDEO, model)
    write_track_csv(d / "a.csv", track, model)
    truth = dlib([frames[i] for i in unseen])
    exports = {}
    for g in (1.0, 1.5):
        out = d / f"gain{g}.mp4"
        export_video(VIDEO, d / "a.npz", d / "a.csv", out, {"shape_gain": g, "appearance_gain": g})
        with VideoReader(out) as r:
            exports[g] = [img for i, _, img in r.frames() if i in set(unseen.tolist())]
    return {
        "frames": [frames[i] for i in unseen],
        "truth": truth,
        "track": track,
        "unseen": unseen,
        "exports": exports,
        "exported_lips": dlib(exports[1.5]),
    }


def _interocular(p):
    return np.linalg.norm(p[36:42].mean(0) - p[42:48].mean(0))


def test_tracking_error_against_dlib(run):
    track, truth, unseen = run["track"], run["truth"], run["unseen"]
    ok = np.isfinite(truth[:, 0, 0])
    lost = ~track.success[unseen]
    assert lost.mean() < 0.02
    err = [
        np.linalg.norm(track.points[i] - t, axis=1).mean() / _interocular(t)
        for i, t, good, gone in zip(unseen, truth, ok, lost)
        if good and not gone
    ]
    assert len(err) > 0.9 * len(unseen)
    assert 100 * np.mean(err) <= 3.0


def _hull_mask(points, shape):
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(cv2.convexHull(points.astype(np.float32))).astype(np.int32)], 1)
    e = max(2, int(round(0.02 * (points.max(0) - points.min(0)).mean())))
    return cv2.erode(m, np.ones((2 * e + 1, 2 * e + 1), np.uint8)).astype(bool)


def test_face_psnr_at_gain_1(run):
    values = []
    for src, out, t in zip(run["frames"], run["exports"][1.0], run["truth"]):
        if not np.isfinite(t).all():
            continue
        m = _hull_mask(t, src.shape[:2])
        mse = np.mean((src[m].astype(np.float64) - out[m]) ** 2)
        values.append(10 * np.log10(255.0**2 / mse))
    assert len(values) > 0.9 * len(run["frames"])
    assert np.mean(values) >= 25.0


def test_mouth_opening_at_gain_1_5(run):
    def opening(p):
        return np.linalg.norm(p[:, 62] - p[:, 66], axis=1)

    src, out = opening(run["truth"]), opening(run["exported_lips"])
    ok = np.isfinite(src) & np.isfinite(out)
    assert ok.mean() > 0.9
    ratio = np.std(out[ok]) / np.std(src[ok])
    assert 1.2 <= ratio <= 1.9, ratio
