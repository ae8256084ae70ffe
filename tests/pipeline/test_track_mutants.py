"""The tracker's decisions, one at a time, with a scripted fitter, detector and video
(issue 12: the mutation run of pipeline/track.py).

A tiny model (12 frames of a 64 px face) gives the Tracker its sizes and training figures;
the fits themselves are scripted :class:`FitResult` values, so every rule of the module
docstring (accept, retry, re-detect, reject for each reason, back off, keep the history)
is checked exactly against the documented thresholds, without fitting an image. The
whole-video loop runs on a fake :class:`VideoReader` and a scripted Tracker, so its
metadata, progress, cancellation and truncation rules are checked row by row.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import studio
import studio.io.video as video_mod
from studio.core.builder import build_aam
from studio.core.fitter import FitResult
from studio.core.synthetic import make_training_set
from studio.errors import Cancelled
from studio.pipeline import track as T

H, W = 48, 64  # image shape for the rejection tests (h != w: the bounds are not swapped)


@pytest.fixture(scope="module")
def tiny():
    images, shapes, _, face = make_training_set(12, seed=0, image_shape=(64, 64))
    return build_aam(images, shapes, face.template, base_size=32.0, fit_sizes=(16.0, 24.0))


def face_points(model, size=20.0, centre=(32.0, 24.0)):
    """The model's mean shape as a face of ``size`` (bounding-box mean) at ``centre``."""
    m = model.shape.mean - model.shape.mean.mean(0)
    wh = m.max(0) - m.min(0)
    return m * (size / wh.mean()) + np.asarray(centre)


def result(model, points, residual, rel=0.15, sp=None, seed=0):
    rng = np.random.default_rng(seed)
    k = model.n_shape_modes
    m = model.fit_levels[-1].appearance.n_modes
    return FitResult(
        points=np.asarray(points, np.float64),
        shape_params=np.zeros(k) if sp is None else np.asarray(sp, np.float64),
        pose=rng.normal(size=4),
        iterations=3,
        residual=float(residual),
        relative_residual=float(rel),
        converged=True,
        appearance_params=rng.normal(size=m),
    )


class ScriptedFitter:
    """Stands in for the tracker's ProjectOutFitter: returns the queued results in order
    and records each call (start, keyword arguments)."""

    def __init__(self, results=()):
        self.queue = list(results)
        self.calls = []

    def fit(self, grey, start, **kw):
        self.calls.append((np.array(start, copy=True), kw, grey))
        return self.queue.pop(0)


def tracker_with(model, results=(), train_rms=0.01, **options):
    tr = T.Tracker(model, detector="haar", **options)
    tr.fitter = ScriptedFitter(results)
    tr.train_rms = train_rms  # typical residual before any history: expected_factor * 0.01
    return tr


def no_detection(tr):
    calls = []

    def detect(grey, typical, near=None):
        calls.append((tr._frame, None if near is None else np.array(near), typical))
        return None, "no face detected"

    tr._try_detection = detect
    return calls


GREY = np.full((H, W), 90, np.uint8)


# ------------------------------------------------------------------ settings
def test_documented_defaults_and_the_fitter_they_make(tiny):
    tr = T.Tracker(tiny, detector="haar")
    assert tr.max_relative_residual == 0.45 and tr.recovery_factor == 1.6
    assert tr.redetect_factor == 2.5 and tr.lost_factor == 4.0 and tr.expected_factor == 4.0
    assert tr.redetect_every == 5 and tr.min_face == 80.0 and tr._history.maxlen == 60
    assert tr.fitter.n_iterations == (3, 5) and tr.init_iterations == (30, 30)
    assert tr.fitter.tol == 0.05 and tr.fitter.pose_iterations == 0
    assert tr.detector == "haar"
    assert tr.train_rms == tr.fitter.levels[-1].train_rms
    # Hotelling's bound for the model's modes and training frames
    assert tr._chi2 == T._shape_limit(tiny.n_shape_modes, len(tiny.training_shape_params))
    assert math.isfinite(tr._chi2)
    # the residual limit before any history: lost_factor * expected_factor * train_rms
    assert tr.residual_limit == pytest.approx(16.0 * tr.train_rms, rel=1e-12)
    assert T.Tracker(tiny, detector="auto").detector == "auto"


def test_options_are_kept_and_normalised(tiny):
    tr = T.Tracker(
        tiny,
        detector="haar",
        n_iterations=(2, 4),
        init_iterations=(7, 9),
        tol=0.2,
        max_relative_residual=0.3,
        recovery_factor=1.2,
        redetect_factor=2.0,
        lost_factor=3.0,
        expected_factor=2.0,
        redetect_every=2.7,
        min_face=33,
        history=7,
    )
    assert tr.fitter.n_iterations == (2, 4) and tr.init_iterations == (7, 9)
    assert tr.fitter.tol == 0.2
    assert (tr.max_relative_residual, tr.recovery_factor, tr.redetect_factor) == (0.3, 1.2, 2.0)
    assert (tr.lost_factor, tr.expected_factor, tr.min_face) == (3.0, 2.0, 33.0)
    assert tr.redetect_every == 2 and tr._history.maxlen == 7
    assert T.Tracker(tiny, detector="haar", redetect_every=0).redetect_every == 1
    assert T.Tracker(tiny, detector="haar", init_iterations=4).init_iterations == (4, 4)


# ------------------------------------------------------------------ _shape_limit
def test_shape_limit_is_hotellings_closed_form():
    from scipy.stats import chi2, f

    for k, n, prob in [(1, 2, 0.9), (5, 20, 0.9999), (7, 20, 0.99), (3, 10_000, 0.95)]:
        want = k * (n - 1) * (n + 1) / (n * (n - k)) * f.ppf(prob, k, n - k)
        assert T._shape_limit(k, n, prob) == pytest.approx(want, rel=1e-9)
    assert T._shape_limit(5, 20) == pytest.approx(T._shape_limit(5, 20, 0.9999), rel=1e-12)
    # beyond 10,000 frames: the chi-square quantile
    assert T._shape_limit(4, 10_001, 0.99) == pytest.approx(chi2.ppf(0.99, 4), rel=1e-9)
    assert T._shape_limit(4, 10_001) == pytest.approx(chi2.ppf(0.9999, 4), rel=1e-9)
    assert T._shape_limit(1, 1) == math.inf and T._shape_limit(3, 3) == math.inf
    assert T._shape_limit(0, 20) == math.inf and T._shape_limit(3, 4) < math.inf


# ------------------------------------------------------------------ _reject
def test_a_plausible_fit_has_no_reason(tiny):
    tr = tracker_with(tiny)
    pts = face_points(tiny)
    assert tr._reject(result(tiny, pts, 0.02), (H, W), None, 0.04) == ""
    assert tr._reject(result(tiny, pts, 0.02), (H, W), pts, 0.04) == ""


def test_non_finite_fits_fail(tiny):
    tr = tracker_with(tiny)
    pts = face_points(tiny)
    bad = pts.copy()
    bad[3, 1] = np.nan
    assert tr._reject(result(tiny, bad, 0.02), (H, W), None, 0.04) == "fit failed"
    assert tr._reject(result(tiny, pts, np.inf), (H, W), None, 0.04) == "fit failed"


def test_relative_residual_limit(tiny):
    tr = tracker_with(tiny)
    pts = face_points(tiny)
    assert tr._reject(result(tiny, pts, 0.02, rel=0.45), (H, W), None, 0.04) == ""
    why = tr._reject(result(tiny, pts, 0.02, rel=0.4561), (H, W), None, 0.04)
    assert why == "no face (relative residual 0.46)"


def test_residual_limit_applies_only_with_five_good_frames(tiny):
    tr = tracker_with(tiny)
    pts = face_points(tiny)
    r = result(tiny, pts, 0.5)  # far above 4 x typical
    tr._history.extend([0.01] * 4)
    assert tr._reject(r, (H, W), None, 0.04) == ""
    tr._history.append(0.01)
    assert tr._reject(r, (H, W), None, 0.04) == "residual 0.5000 above 0.1600"
    # at the limit itself the fit is kept
    assert tr._reject(result(tiny, pts, 4.0 * 0.04), (H, W), None, 0.04) == ""


def test_implausible_shape_beyond_the_bound(tiny):
    tr = tracker_with(tiny)
    tr._chi2 = 10.0
    pts = face_points(tiny)
    k = tiny.n_shape_modes
    at = np.zeros(k)
    at[:2] = [3.0, 1.0]  # squared length exactly 10
    assert tr._reject(result(tiny, pts, 0.02, sp=at), (H, W), None, 0.04) == ""
    above = at.copy()
    above[1] = 1.0001
    assert tr._reject(result(tiny, pts, 0.02, sp=above), (H, W), None, 0.04) == (
        "implausible shape"
    )
    # the sum over the modes, not one of them: (2, 2, 2) has length 12 > 10
    spread = np.zeros(k)
    spread[:3] = 2.0
    assert tr._reject(result(tiny, pts, 0.02, sp=spread), (H, W), None, 0.04) == (
        "implausible shape"
    )


@pytest.mark.parametrize(
    "axis, inside, outside",
    [
        (0, 0.0, -0.01),  # left edge: x = 0 is the first pixel
        (1, 0.0, -0.01),  # top edge
        (0, W - 1.0, W - 0.99),  # right edge: x = w - 1 is the last pixel
        (1, H - 1.0, H - 0.99),  # bottom edge (h, not w)
    ],
)
def test_face_left_the_frame_when_over_a_quarter_is_outside(tiny, axis, inside, outside):
    tr = tracker_with(tiny)
    pts = face_points(tiny)
    n = len(pts)
    quarter = n // 4  # 17 of 68: exactly a quarter
    assert quarter / n == 0.25
    on_edge = pts.copy()
    on_edge[: quarter + 5, axis] = inside
    assert tr._reject(result(tiny, on_edge, 0.02), (H, W), None, 0.04) == ""
    a_quarter = pts.copy()
    a_quarter[:quarter, axis] = outside
    assert tr._reject(result(tiny, a_quarter, 0.02), (H, W), None, 0.04) == ""
    more = pts.copy()
    more[: quarter + 1, axis] = outside
    assert tr._reject(result(tiny, more, 0.02), (H, W), None, 0.04) == "face left the frame"


def test_the_image_bounds_are_width_for_x_and_height_for_y(tiny):
    tr = tracker_with(tiny)
    pts = face_points(tiny)
    wide = pts.copy()
    wide[:30, 0] = 55.0  # inside the 64 px width, beyond the 48 px height
    assert tr._reject(result(tiny, wide, 0.02), (H, W), None, 0.04) == ""
    low = pts.copy()
    low[:30, 1] = 55.0  # below the 48 px height
    assert tr._reject(result(tiny, low, 0.02), (H, W), None, 0.04) == "face left the frame"


def test_scale_jump_against_the_previous_face(tiny):
    tr = tracker_with(tiny)
    prev = face_points(tiny, size=10.0)
    c = prev.mean(0)
    for ratio, why in [(1.29, ""), (1.31, "scale jump"), (0.78, ""), (0.76, "scale jump")]:
        pts = (prev - c) * ratio + c
        assert tr._reject(result(tiny, pts, 0.02), (H, W), prev, 0.04) == why, ratio
    # exactly 1.3 times (13 px over 10 px) is kept
    box = np.array([[0.0, 0.0], [10.0, 10.0]] + [[5.0, 5.0]] * (len(prev) - 2)) + 10
    big = np.array([[0.0, 0.0], [13.0, 13.0]] + [[5.0, 5.0]] * (len(prev) - 2)) + 10
    assert tr._reject(result(tiny, big, 0.02), (H, W), box, 0.04) == ""
    # a previous shape of no size: any face is a jump
    dot = np.full_like(prev, 20.0)
    small = (prev - c) * 0.12 + c  # a 1.2 px face
    assert tr._reject(result(tiny, small, 0.02), (H, W), dot, 0.04) == "scale jump"


# ------------------------------------------------------------------ _try
def test_try_keeps_the_best_plausible_fit_and_stops_when_good_enough(tiny):
    pts = face_points(tiny)
    a, b, c = pts + 1.0, pts + 2.0, pts + 3.0
    typical = 0.04  # good enough: <= 1.6 * 0.04 = 0.064
    tr = tracker_with(tiny, [result(tiny, a, 0.09), result(tiny, b, 0.07), result(tiny, c, 0.08)])
    best, why = tr._try([pts, pts + 0.5, pts + 0.25], GREY, (4, 6), 5, typical)
    assert why == "" and best.residual == 0.07 and np.array_equal(best.points, b)
    assert len(tr.fitter.calls) == 3
    for (start, kw, grey), want in zip(tr.fitter.calls, [pts, pts + 0.5, pts + 0.25]):
        assert np.array_equal(start, want) and grey is GREY
        assert kw == {"n_iterations": (4, 6), "pose_iterations": 5, "tol": 0.01}
    # the first fit at the good-enough residual ends the search
    tr = tracker_with(tiny, [result(tiny, a, 0.09), result(tiny, b, 1.6 * typical)])
    best, why = tr._try([pts, pts, pts], GREY, (4, 6), 0, typical)
    assert np.array_equal(best.points, b) and len(tr.fitter.calls) == 2
    # equal residuals: the first is kept
    tr = tracker_with(tiny, [result(tiny, a, 0.09), result(tiny, b, 0.09)])
    best, _ = tr._try([pts, pts], GREY, (4, 6), 0, typical)
    assert np.array_equal(best.points, a)


def test_try_reports_the_first_reason_when_nothing_is_plausible(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny)
    tr._chi2 = 1.0
    far = np.full(tiny.n_shape_modes, 5.0)
    tr.fitter.queue = [
        result(tiny, pts, 0.02, rel=0.9),
        result(tiny, pts, 0.02, sp=far),
        result(tiny, pts, 0.02, rel=0.8),
    ]
    best, why = tr._try([pts] * 3, GREY, (3, 3), 5, 0.04)
    assert best is None and why == "no face (relative residual 0.90)"
    # a rejected start does not stop the search: a later plausible one is found
    tr.fitter.queue = [result(tiny, pts, 0.02, rel=0.9), result(tiny, pts + 1, 0.03)]
    best, why = tr._try([pts] * 2, GREY, (3, 3), 5, 0.04)
    assert why == "" and best.residual == 0.03
    assert tr._try([], GREY, (3, 3), 5, 0.04) == (None, "no face detected")


def test_better_prefers_the_lower_residual_and_the_first_on_a_tie(tiny):
    pts = face_points(tiny)
    lo, hi, tie = result(tiny, pts, 0.01), result(tiny, pts, 0.02), result(tiny, pts, 0.01)
    assert T._better(None, None) is None
    assert T._better(None, lo) is lo and T._better(lo, None) is lo
    assert T._better(hi, lo) is lo and T._better(lo, hi) is lo
    assert T._better(lo, tie) is lo and T._better(tie, lo) is tie


# ------------------------------------------------------------------ step
def test_first_frame_from_the_given_points(tiny):
    pts = face_points(tiny)
    r = result(tiny, pts + 0.5, 0.02)
    tr = T.Tracker(tiny, init_points=pts, detector="haar")
    tr.fitter = ScriptedFitter([r])
    st = tr.step(GREY)
    ((start, kw, grey),) = tr.fitter.calls
    assert np.array_equal(start, pts) and grey is GREY
    assert kw == {"n_iterations": (30, 30), "pose_iterations": 5, "tol": 0.01}
    assert st.success and not st.lost and st.reinitialised and st.reason == ""
    assert np.array_equal(st.points, r.points) and st.residual == 0.02
    assert st.relative_residual == r.relative_residual
    assert np.array_equal(st.shape_params, r.shape_params)
    assert np.array_equal(st.pose, r.pose)
    assert np.array_equal(st.appearance_params, r.appearance_params)
    assert list(tr._history) == [0.02] and tr._since_typical == 1


def test_next_frames_fit_from_the_last_fit_with_the_tracking_schedule(tiny):
    pts = face_points(tiny)
    typical = 4.0 * 0.01
    rs = [result(tiny, pts + i, 0.02 + 0.001 * i) for i in range(3)]
    rs.append(result(tiny, pts + 3, 1.6 * typical))  # at the retry threshold: accepted
    tr = tracker_with(tiny, rs, init_points=None)
    tr.reset(pts)
    steps = [tr.step(GREY) for _ in range(4)]
    assert all(s.success and s.reason == "" for s in steps)
    assert [s.reinitialised for s in steps] == [True, False, False, False]
    assert len(tr.fitter.calls) == 4  # no retries
    for i in (1, 2, 3):
        start, kw, _ = tr.fitter.calls[i]
        assert kw == {} and np.array_equal(start, rs[i - 1].points)
    assert tr._lost_run == 0


def test_an_rgb_frame_is_fitted_in_grey(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny, [result(tiny, pts, 0.02)])
    tr.reset(pts)
    rgb = np.empty((H, W, 3), np.uint8)
    rgb[...] = (100, 150, 200)
    tr.step(rgb)
    grey = tr.fitter.calls[0][2]
    # ITU-R 601 luma: 0.299 R + 0.587 G + 0.114 B = 140.75
    assert grey.shape == (H, W) and np.all(grey == 141)


def test_a_worse_fit_is_retried_with_the_full_schedule_from_the_last_fit(tiny):
    pts = face_points(tiny)
    typical = 0.04
    first = result(tiny, pts, 0.02)
    high = result(tiny, pts + 1, 0.08)  # above 1.6 x typical, below 2.5 x: retried only
    retry = result(tiny, pts + 2, 0.07)
    tr = tracker_with(tiny, [first, high, retry])
    det = no_detection(tr)
    tr.reset(pts)
    tr.step(GREY)
    st = tr.step(GREY)
    start, kw, _ = tr.fitter.calls[2]
    assert np.array_equal(start, first.points)
    assert kw == {"n_iterations": (30, 30), "pose_iterations": 0, "tol": 0.01}
    assert st.success and st.residual == 0.07 and np.array_equal(st.points, retry.points)
    assert not st.reinitialised and det == []
    # the retry worse than the first attempt: the first is kept
    tr = tracker_with(tiny, [first, high, result(tiny, pts + 2, 0.09)])
    no_detection(tr)
    tr.reset(pts)
    tr.step(GREY)
    st = tr.step(GREY)
    assert st.success and np.array_equal(st.points, high.points) and typical == 0.04


def test_a_fit_far_above_usual_asks_the_detector_when_due(tiny):
    pts = face_points(tiny)
    first = result(tiny, pts, 0.02)
    high = result(tiny, pts + 1, 0.2)  # above 2.5 x 0.04: bad
    tr = tracker_with(tiny, [first, high, result(tiny, pts + 2, 0.3)], redetect_every=3)
    found = result(tiny, pts + 3, 0.05)
    asked = []

    def detect(grey, typical, near=None):
        asked.append((tr._frame, np.array(near), typical))
        return found, ""

    tr._try_detection = detect
    tr.reset(pts)
    tr.step(GREY)
    st = tr.step(GREY)  # frame 2: never asked before, so due
    assert len(asked) == 1 and asked[0][0] == 2 and asked[0][2] == pytest.approx(0.04)
    assert np.array_equal(asked[0][1], first.points)  # the expected face: the last fit
    assert st.success and st.reinitialised and np.array_equal(st.points, found.points)
    assert tr._last_detect == 2


@pytest.mark.parametrize("every, want", [(2, [2, 4]), (3, [2, 5])])
def test_the_detector_is_asked_at_most_every_redetect_every_frames(tiny, every, want):
    pts = face_points(tiny)
    tr = tracker_with(tiny, redetect_every=every)
    asked = []
    worse = result(tiny, pts + 9, 0.5)

    def detect(grey, typical, near=None):
        asked.append(tr._frame)
        return worse, ""  # found, but worse than the fit: the fit is kept

    tr._try_detection = detect
    tr.reset(pts)
    tr.fitter.queue = [result(tiny, pts, 0.02)]
    tr.step(GREY)
    # frames 2..5 (before 5 good frames the typical residual stays 0.04): each fit and
    # its retry are bad (above 2.5 x 0.04) but plausible
    for _ in range(4):
        tr.fitter.queue += [result(tiny, pts, 0.2), result(tiny, pts, 0.21)]
        st = tr.step(GREY)
        assert st.success and st.residual == 0.2 and not st.reinitialised
        assert tr.fitter.queue == []
    assert asked == want


def test_a_rejected_fit_asks_the_detector_at_once(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny, redetect_every=50)
    asked = []

    def detect(grey, typical, near=None):
        asked.append(tr._frame)
        return None, "no face detected"

    tr._try_detection = detect
    tr.reset(pts)
    tr.fitter.queue = [result(tiny, pts, 0.02)]
    tr.step(GREY)
    tr._last_detect = 1  # asked just now: not due for 50 frames
    tr.fitter.queue = [result(tiny, pts, 0.02, rel=0.9), result(tiny, pts + 1, 0.2)]
    st = tr.step(GREY)  # the retry is bad but plausible: kept after the detector
    assert asked == [2] and st.success and st.residual == 0.2 and not st.reinitialised
    # rejected fit, rejected retry, no detection: lost with the fit's own reason
    tr.fitter.queue = [result(tiny, pts, 0.02, rel=0.8), result(tiny, pts, 0.02, rel=0.7)]
    st = tr.step(GREY)
    assert asked == [2, 3] and st.lost and st.reason == "no face (relative residual 0.80)"
    assert math.isnan(st.residual) and not st.reinitialised


def test_a_kept_fit_survives_a_failed_retry_and_detection(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny)
    asked = no_detection(tr)
    tr.reset(pts)
    tr.fitter.queue = [
        result(tiny, pts, 0.02),
        result(tiny, pts + 1, 0.3),  # plausible but bad
        result(tiny, pts, 0.02, rel=0.9),  # retry rejected
    ]
    tr.step(GREY)
    st = tr.step(GREY)
    assert len(asked) == 1 and st.success and st.residual == 0.3
    assert np.array_equal(st.points, pts + 1) and st.reason == ""


def test_a_lost_frame_and_the_search_after_it(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny)
    asked = no_detection(tr)
    k, m = tiny.n_shape_modes, tiny.fit_levels[-1].appearance.n_modes
    tr.reset(pts)
    tr.fitter.queue = [result(tiny, pts, 0.02), result(tiny, pts, 0.02, rel=0.6)]
    tr.fitter.queue.append(result(tiny, pts, 0.5, rel=0.61))
    tr.step(GREY)
    st = tr.step(GREY)
    assert st.lost and st.reason == "no face (relative residual 0.60)"
    assert st.points.shape == (tiny.shape.n_points, 2) and np.isnan(st.points).all()
    assert st.shape_params.shape == (k,) and np.isnan(st.shape_params).all()
    assert st.pose.shape == (4,) and np.isnan(st.pose).all()
    assert st.appearance_params.shape == (m,) and np.isnan(st.appearance_params).all()
    assert tr._prev is None and tr._lost_run == 1 and list(tr._history) == [0.02]
    # no previous fit now: the next frame goes to the detector, without an expected face
    st = tr.step(GREY)
    assert st.lost and st.reason == "no face detected" and st.reinitialised
    assert [a[1] for a in asked[1:]] == [None] and len(tr.fitter.calls) == 3


def test_a_lost_frame_reports_its_best_attempt(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny)

    def detect(grey, typical, near=None):
        return None, ""

    tr._try_detection = detect
    st = tr._finish(result(tiny, pts, 0.3, rel=0.7), "scale jump", True, 0.0)
    assert st.lost and st.residual == 0.3 and st.relative_residual == 0.7
    assert st.reinitialised and st.reason == "scale jump" and np.isnan(st.points).all()
    st = tr._finish(None, "", False, 0.0)
    assert st.reason == "lost" and math.isnan(st.residual) and math.isnan(st.relative_residual)
    assert not st.reinitialised


def test_reset_starts_again_from_the_given_points_or_the_detector(tiny):
    pts = face_points(tiny)
    tr = tracker_with(tiny)
    asked = no_detection(tr)
    for _ in range(7):
        tr.step(GREY)
    assert tr._lost_run == 5 and tr._wait == 1  # waiting
    tr.reset()
    assert tr._lost_run == 0 and tr._wait == 0 and tr._prev is None
    tr.step(GREY)
    assert asked[-1][0] == 8  # asked at once
    tr.fitter.queue = [result(tiny, pts + 2, 0.02)]
    tr.reset(pts)
    st = tr.step(GREY)
    assert st.success and st.reinitialised and np.array_equal(tr.fitter.calls[0][0], pts)
    assert len(asked) == 6


# ------------------------------------------------------------------ the typical residual
def test_the_typical_residual_is_the_median_of_recent_good_frames(tiny):
    """Before 5 good frames: expected_factor x the training residual; then the median of
    the last ``history`` good residuals, refreshed once 8 more frames were added."""
    pts = face_points(tiny)
    rng = np.random.default_rng(5)
    res = rng.uniform(0.02, 0.03, 40)  # never above 1.6 x the median: no retries
    tr = tracker_with(tiny, history=6)
    tr.reset(pts)
    seen, cached, added = [], None, 0
    for i, r in enumerate(res):
        tr.fitter.queue = [result(tiny, pts, r)]
        st = tr.step(GREY)
        assert st.success
        # the plain rule: what the next frame's limit is
        done = res[: i + 1]
        if len(done) < 5:
            want = 4.0 * 0.01
        else:
            if cached is None or added >= 8:
                cached, added = float(np.median(done[-6:])), 0
            want = cached
        got = tr.residual_limit
        assert got == pytest.approx(4.0 * want, rel=1e-12), i
        seen.append(got)
        added += 1
    assert len(set(seen)) > 4


# ------------------------------------------------------------------ the detector
class FakeSearch:
    made = 0

    def __init__(self, model):
        FakeSearch.made += 1
        self.model = model
        self.calls = []
        self.hit = None

    def search(self, grey, min_size=40.0, max_size=None):
        self.calls.append((min_size, max_size))
        return self.hit


@pytest.fixture
def fake_detector(monkeypatch, tiny):
    log = {"detect": [], "init": []}
    boxes = np.array([[1.0, 2.0, 30.0, 30.0], [3, 4, 31, 31], [5, 6, 32, 32], [7, 8, 33, 33]])
    log["boxes"] = boxes

    def detect_faces(grey, method, min_size=40.0):
        log["detect"].append((method, min_size))
        return log["boxes"]

    def initial_shape_from_box(model, box, method):
        assert model is tiny  # the tracker's model places the mean shape in the box
        log["init"].append((tuple(np.asarray(box, float)), method))
        return face_points(tiny) + box[0]

    monkeypatch.setattr(T, "detect_faces", detect_faces)
    monkeypatch.setattr(T, "initial_shape_from_box", initial_shape_from_box)
    monkeypatch.setattr(T, "resolve_method", lambda m: "dlib" if m == "auto" else m)
    monkeypatch.setattr(T, "ModelSearch", FakeSearch)
    FakeSearch.made = 0
    return log


def test_detection_fits_from_the_first_three_boxes(tiny, fake_detector):
    pts = face_points(tiny)
    tr = T.Tracker(tiny, detector="haar", min_face=12)
    tr.fitter = ScriptedFitter(
        [result(tiny, pts, 0.5), result(tiny, pts + 1, 0.4), result(tiny, pts + 2, 0.6)]
    )
    best, why = tr._try_detection(GREY, 0.04)
    assert fake_detector["detect"] == [("haar", 12.0)]
    boxes = fake_detector["boxes"]
    assert fake_detector["init"] == [(tuple(b), "haar") for b in boxes[:3]]
    assert [c[1] for c in tr.fitter.calls] == [
        {"n_iterations": (30, 30), "pose_iterations": 5, "tol": 0.01}
    ] * 3
    for c, b in zip(tr.fitter.calls, boxes):
        assert np.array_equal(c[0], pts + b[0])
    assert why == "" and best.residual == 0.4
    assert FakeSearch.made == 0  # haar only: no search for the model's appearance


def test_detection_near_the_last_face_looks_for_its_size(tiny, fake_detector):
    tr = T.Tracker(tiny, detector="auto", min_face=12)
    near = face_points(tiny, size=30.0)
    fake_detector["boxes"] = np.zeros((0, 4))
    tr.fitter = ScriptedFitter()
    best, why = tr._try_detection(GREY, 0.04, near=near)
    assert best is None and why == "no face detected"
    assert fake_detector["detect"] == [("dlib", pytest.approx(18.0))]  # 0.6 x 30 > 12
    (search,) = [tr._search]
    assert search.calls == [(pytest.approx(18.0), pytest.approx(51.0))]  # up to 1.7 x 30
    tr._try_detection(GREY, 0.04, near=face_points(tiny, size=10.0))
    assert fake_detector["detect"][-1] == ("dlib", 12.0)  # not below min_face
    assert search.calls[-1] == (12.0, pytest.approx(17.0))
    tr._try_detection(GREY, 0.04)
    assert search.calls[-1] == (12.0, None) and FakeSearch.made == 1  # the search is kept


def test_the_model_search_when_the_detector_finds_nothing(tiny, fake_detector):
    pts = face_points(tiny)
    fake_detector["boxes"] = np.zeros((0, 4))
    tr = T.Tracker(tiny, detector="model", min_face=12)
    tr.fitter = ScriptedFitter([result(tiny, pts, 0.03)])
    tr._try_detection(GREY, 0.04)  # creates the search; it finds nothing
    assert fake_detector["detect"] == [] and tr.fitter.calls == []
    tr._search.hit = (np.array([9.0, 8.0, 20.0, 20.0]), 0.9)
    best, why = tr._try_detection(GREY, 0.04)
    assert fake_detector["init"] == [((9.0, 8.0, 20.0, 20.0), "model")]
    assert why == "" and best.residual == 0.03
    assert tr.fitter.calls[0][1] == {"n_iterations": (30, 30), "pose_iterations": 5, "tol": 0.01}
    assert np.array_equal(tr.fitter.calls[0][0], pts + 9.0)
    # the search's fit rejected: its reason
    tr.fitter.queue = [result(tiny, pts, 0.03, rel=0.95)]
    assert tr._try_detection(GREY, 0.04) == (None, "no face (relative residual 0.95)")


def test_the_detectors_rejected_fits_give_their_reason(tiny, fake_detector):
    pts = face_points(tiny)
    tr = T.Tracker(tiny, detector="haar", min_face=12)
    tr.fitter = ScriptedFitter([result(tiny, pts, 0.03, rel=0.99)] * 3)
    assert tr._try_detection(GREY, 0.04) == (None, "no face (relative residual 0.99)")
    # "auto": when the boxes' fits are all rejected, the model search is tried too
    tr = T.Tracker(tiny, detector="auto", min_face=12)
    tr.fitter = ScriptedFitter([result(tiny, pts, 0.03, rel=0.99)] * 3)
    assert tr._try_detection(GREY, 0.04) == (None, "no face (relative residual 0.99)")
    assert FakeSearch.made == 1 and tr._search.calls == [(12.0, None)]


# ------------------------------------------------------------------ whole videos
class FakeReader:
    """Stands in for VideoReader: ``decodable`` frames decode, the header says ``n``."""

    opened: list = []

    def __init__(self, path, n=20, decodable=None, fps=12.5, truncated_at=None):
        self.path = Path(path)
        self.n_frames, self.fps, self.width, self.height = n, fps, W, H
        self.decodable = n if decodable is None else decodable
        self.truncated_at = truncated_at
        self.problem = None if truncated_at is None else "damaged at the end"
        self.note = "a note"
        self.header_frames = n + 3
        self.frames_args = None
        self.closed = False
        FakeReader.opened.append(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.closed = True

    def frames(self, start, end, grey=True, on_error="raise"):
        import threading

        self.frames_args = (start, end, grey, on_error)
        self.thread = threading.current_thread().name
        for i in range(start, min(end, self.decodable)):
            yield i, i / self.fps, np.full((H, W), i, np.uint8)


class ScriptedTracker:
    """Stands in for Tracker in the whole-video loop: frame i (its grey value) is found
    unless listed in ``lost`` (with that reason)."""

    made: list = []
    lost: dict = {}
    fitter_name = "scripted"  # what the run's metadata names as the fitter, where it does

    def __init__(self, model, init_points=None, detector="auto", **options):
        self.model, self.init_points, self.detector, self.options = (
            model,
            init_points,
            detector,
            options,
        )
        ScriptedTracker.made.append(self)
        self.n = model.shape.n_points
        self.k = model.n_shape_modes
        self.m = model.fit_levels[-1].appearance.n_modes

    def step(self, grey):
        i = int(grey[0, 0])
        reason = ScriptedTracker.lost.get(i)
        ok = reason is None
        v = float(i) if ok else np.nan
        return T.TrackStep(
            points=np.full((self.n, 2), v),
            success=ok,
            residual=0.001 * (i + 1),
            relative_residual=0.1,
            shape_params=np.full(self.k, v),
            pose=np.array([v, 0.0, v, -v]),
            appearance_params=np.full(self.m, v),
            fit_ms=1.0 + i,
            reinitialised=(i % 4 == 0),
            reason=reason or "",
        )


def _settings(meta):
    """The run's settings but the fitter's name (newer trackers record it too)."""
    out = dict(meta["settings"])
    assert out.pop("fitter", "scripted") == "scripted"
    return out


@pytest.fixture
def fake_video(monkeypatch):
    FakeReader.opened = []
    ScriptedTracker.made = []
    ScriptedTracker.lost = {}
    settings = {}

    def reader(path, **options):
        r = FakeReader(path, **settings)
        r.options = options  # prime, threads
        return r

    monkeypatch.setattr(video_mod, "VideoReader", reader)
    monkeypatch.setattr(T, "Tracker", ScriptedTracker)
    return settings


@pytest.mark.parametrize("prefetch", [0, 3])
def test_track_video_rows_and_metadata(tiny, fake_video, prefetch):
    ScriptedTracker.lost = {5: "scale jump", 6: "scale jump", 9: "no face detected"}
    calls, totals = [], []
    init = face_points(tiny)
    tr = T.track_video(
        "v.mp4",
        tiny,
        init_points=init,
        progress=lambda d, t: calls.append((d, t)),
        start=2,
        stop=19,
        detector="dlib",
        prefetch=prefetch,
        tol=0.2,
        n_iterations=(2, 3),
        weights=np.array([1.0, 2.0]),
    )
    del totals
    (reader,) = FakeReader.opened
    assert reader.frames_args == (2, 19, True, "stop") and reader.closed
    # from frame 2 the opening check's decoder is not kept; decoding ahead, one thread
    assert reader.options == {"prime": False, "threads": 1 if prefetch else 0}
    (made,) = ScriptedTracker.made
    assert made.model is tiny and made.init_points is init and made.detector == "dlib"
    assert set(made.options) == {"tol", "n_iterations", "weights"}
    frames = np.arange(2, 19)
    assert tr.n_frames == 17 and np.array_equal(tr.frame_index, frames)
    np.testing.assert_allclose(tr.timestamps, frames / 12.5, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(tr.fit_ms, 1.0 + frames)
    lost = np.isin(frames, [5, 6, 9])
    np.testing.assert_array_equal(tr.success, ~lost)
    np.testing.assert_allclose(tr.residual, 0.001 * (frames + 1))
    assert np.isnan(tr.points[lost]).all() and np.isnan(tr.shape_params[lost]).all()
    np.testing.assert_array_equal(tr.points[~lost, 0, 0], frames[~lost].astype(float))
    np.testing.assert_array_equal(tr.pose[~lost, 3], -frames[~lost].astype(float))
    np.testing.assert_array_equal(tr.appearance_params[~lost, 0], frames[~lost].astype(float))
    assert calls == [(8, 17), (16, 17), (17, 17)]
    meta = tr.meta
    assert meta["format"] == "studio-track" and meta["version"] == T.TRACK_VERSION
    assert meta["studio_version"] == studio.__version__ and meta["video"] == "v.mp4"
    assert (meta["fps"], meta["width"], meta["height"]) == (12.5, W, H)
    assert meta["video_frames"] == 20 and meta["header_frames"] == 23
    assert meta["video_note"] == "a note" and meta["decoded_frames"] == 17
    assert (meta["start"], meta["stop"]) == (2, 19)
    assert meta["truncated"] is False and meta["truncated_at"] is None
    assert meta["problem"] is None and meta["cancelled"] is False and meta["complete"] is True
    assert meta["n_success"] == 14 and meta["lost_reasons"] == {
        "scale jump": 2,
        "no face detected": 1,
    }
    assert meta["n_reinitialised"] == sum(1 for i in frames if i % 4 == 0) == 4
    assert _settings(meta) == {
        "detector": "dlib",
        "init_points": True,
        "tol": 0.2,
        "n_iterations": [2, 3],
        "weights": [1.0, 2.0],
    }
    assert meta["appearance"] == "grey fit level"
    assert meta["model"]["n_points"] == tiny.shape.n_points
    assert meta["seconds"] >= 0 and meta["fps_end_to_end"] is None or meta["fps_end_to_end"] > 0
    assert tr.complete and not tr.truncated


def test_range_is_clamped_and_counted_from_decoding(tiny, fake_video):
    fake_video.update(n=10)
    calls = []
    tr = T.track_video(
        "v.mp4",
        tiny,
        progress=lambda d, t: calls.append((d, t)),
        start=-4,
        stop=50,
        appearance=False,
    )
    assert FakeReader.opened[0].frames_args[:2] == (0, 10)
    assert FakeReader.opened[0].options == {"prime": True, "threads": 1}  # -4 is frame 0
    assert tr.n_frames == 10 and tr.appearance_params is None
    assert (tr.meta["start"], tr.meta["stop"]) == (0, 10) and tr.meta["appearance"] is None
    assert _settings(tr.meta) == {"detector": "auto", "init_points": False}
    assert calls == [(8, 10), (10, 10)]
    # fewer frames decode than the header promised: not truncated, not complete
    fake_video.update(n=12, decodable=9)
    tr = T.track_video("v.mp4", tiny, progress=lambda d, t: calls.append((d, t)))
    assert tr.n_frames == 9 and tr.meta["decoded_frames"] == 9
    assert not tr.truncated and not tr.complete and tr.meta["complete"] is False
    assert calls[-1] == (8, 12)


def test_truncation_inside_the_range_only(tiny, fake_video):
    fake_video.update(n=12, decodable=7, truncated_at=7)
    tr = T.track_video("v.mp4", tiny)
    assert tr.truncated and tr.meta["truncated_at"] == 7 and not tr.complete
    assert tr.meta["problem"] == "damaged at the end"
    tr = T.track_video("v.mp4", tiny, stop=7)  # the damage is at the range's end: complete
    assert not tr.truncated and tr.complete and tr.n_frames == 7
    tr = T.track_video("v.mp4", tiny, stop=8)
    assert tr.truncated and not tr.complete


def test_cancel_is_polled_before_each_frame(tiny, fake_video):
    fake_video.update(n=12, decodable=7, truncated_at=7)
    polls = []
    tr = T.track_video("v.mp4", tiny, cancel=lambda: polls.append(1) or len(polls) > 3)
    assert tr.n_frames == 3 and len(polls) == 4
    assert tr.meta["cancelled"] is True and not tr.truncated and not tr.complete
    assert tr.meta["decoded_frames"] == 3


def test_lost_reasons_are_counted_up_to_a_limit(tiny, fake_video):
    n = T._MAX_REASONS + 6
    fake_video.update(n=n + 2)
    ScriptedTracker.lost = {i: f"reason {i}" for i in range(n)}
    ScriptedTracker.lost[n] = "reason 0"  # a reason already counted keeps counting
    ScriptedTracker.lost[n + 1] = "reason 70"
    tr = T.track_video("v.mp4", tiny)
    reasons = tr.meta["lost_reasons"]
    assert len(reasons) == T._MAX_REASONS + 1 and T._MAX_REASONS == 64
    assert reasons["reason 0"] == 2 and reasons["reason 63"] == 1
    assert "reason 64" not in reasons and reasons["other"] == n - 64 + 1
    assert sum(reasons.values()) == n + 2 and tr.meta["n_success"] == 0


def test_track_video_to_csv_writes_the_rows_and_the_summary(tiny, fake_video, tmp_path):
    ScriptedTracker.lost = {3: "scale jump"}
    fake_video.update(n=6)
    out = tmp_path / "t.csv"
    run = T.track_video_to_csv("v.mp4", tiny, out, stop=5)
    assert run.path == out and run.n_frames == 5 and run.n_success == 4
    assert run.complete and not run.truncated and run.meta["stop"] == 5
    back = T.read_track_csv(out)
    np.testing.assert_array_equal(back.frame_index, np.arange(5))
    np.testing.assert_array_equal(back.success, [True, True, True, False, True])
    np.testing.assert_allclose(back.points[4, 0], [4.0, 4.0], atol=1e-4)
    assert back.appearance_params.shape == (5, tiny.fit_levels[-1].appearance.n_modes)
    np.testing.assert_allclose(back.appearance_params[2], 2.0, atol=1e-5)
    assert back.meta["stop"] == 5 and back.meta["model"]["n_points"] == tiny.shape.n_points
    # without appearance: no appearance columns
    run = T.track_video_to_csv("v.mp4", tiny, tmp_path / "n.csv", appearance=False)
    assert T.read_track_csv(tmp_path / "n.csv").appearance_params is None
    fake_video.update(n=4, truncated_at=3, decodable=3)
    run = T.track_video_to_csv("v.mp4", tiny, tmp_path / "c.csv")
    assert run.truncated and not run.complete
    with pytest.raises(Cancelled, match="tracking v.mp4 was cancelled"):
        T.track_video_to_csv("v.mp4", tiny, tmp_path / "x.csv", cancel=lambda: True)
    assert not (tmp_path / "x.csv").exists()


def test_summary_and_track_flags_default():
    s = T.TrackSummary(path=Path("a.csv"), n_frames=1, n_success=1, meta={})
    assert s.complete and not s.truncated
    s.meta.update(truncated=1, complete=0)
    assert s.truncated is True and s.complete is False


# ------------------------------------------------------------------ rows and the document
def test_rows_keep_only_found_frames_fields(tiny):
    n, k, m = tiny.shape.n_points, tiny.n_shape_modes, 3
    rows = T._Rows(n, k, m)
    assert rows.cap == 0 and rows.size == 0
    rows.reserve(3)
    assert rows.cap == 3
    rows.reserve(2)
    assert rows.cap == 3  # never shrinks
    for i in range(20):
        ok = i % 3 != 1
        st = T.TrackStep(
            np.full((n, 2), i + 0.5),
            ok,
            0.01 * i,
            0.1,
            np.full(k, -i + 0.0),
            np.array([i, 1.0, 2.0, 3.0]),
            np.full(m, 2.0 * i),
            3.0 * i,
            False,
        )
        rows.add(100 + i, i / 7, st)
        if i == 3:
            assert rows.cap == 16  # grown from 3 to 16 (then doubling)
    assert rows.cap == 32 and rows.size == 20
    t = rows.track({"k": 1}, appearance=True)
    assert t.n_frames == 20 and t.meta == {"k": 1} and t.n_points == n
    ok = np.arange(20) % 3 != 1
    np.testing.assert_array_equal(t.success, ok)
    np.testing.assert_array_equal(t.frame_index, 100 + np.arange(20))
    np.testing.assert_allclose(t.timestamps, np.arange(20) / 7)
    np.testing.assert_allclose(t.fit_ms, 3.0 * np.arange(20))
    np.testing.assert_allclose(t.residual, 0.01 * np.arange(20))
    np.testing.assert_array_equal(t.points[ok, 3, 1], np.arange(20)[ok] + 0.5)
    assert np.isnan(t.points[~ok]).all() and np.isnan(t.pose[~ok]).all()
    assert np.isnan(t.shape_params[~ok]).all() and np.isnan(t.appearance_params[~ok]).all()
    np.testing.assert_array_equal(t.shape_params[ok, -1], -np.arange(20)[ok])
    np.testing.assert_array_equal(t.pose[ok, 0], np.arange(20)[ok])
    np.testing.assert_array_equal(t.appearance_params[ok, 1], 2.0 * np.arange(20)[ok])
    assert t.frame_index.dtype == np.int64 and t.success.dtype == bool
    assert t.points.shape == (20, n, 2) and t.appearance_params.shape == (20, m)


def test_track_flags_follow_the_metadata(tiny):
    rows = T._Rows(tiny.shape.n_points, tiny.n_shape_modes, 0)
    t = rows.track({}, appearance=False)
    assert t.n_frames == 0 and t.complete and not t.truncated
    t = rows.track({"truncated": True, "complete": False}, appearance=False)
    assert t.truncated and not t.complete


def test_track_to_document_places_rows_by_frame(tiny):
    n, k = tiny.shape.n_points, tiny.n_shape_modes
    idx = np.array([2, 5, 6])
    pts = np.stack([np.full((n, 2), v) for v in (1.0, np.nan, 3.0)])
    t = T.Track(
        points=pts,
        success=np.array([True, False, True]),
        residual=np.array([0.1, 0.2, np.nan]),  # found but no residual: not usable
        shape_params=np.array([np.full(k, 1.0), np.full(k, np.nan), np.full(k, 3.0)]),
        pose=np.array([[1.0, 0, 0, 0], [np.nan] * 4, [3.0, 0, 0, 0]]),
        appearance_params=np.ones((3, 2)),
        timestamps=idx / 25.0,
        fit_ms=np.ones(3),
        frame_index=idx,
    )
    doc = T.track_to_document(t, "person")
    assert doc.n_frames == 7 and doc.model == "person"
    np.testing.assert_array_equal(doc.success, [0, 0, 1, 0, 0, 0, 1])
    np.testing.assert_array_equal(doc.residual, [np.inf, np.inf, 0.1] + [np.inf] * 4)
    assert np.isnan(doc.points[[0, 1, 3, 4, 5]]).all()
    np.testing.assert_array_equal(doc.points[2], 1.0)
    np.testing.assert_array_equal(doc.points[6], 3.0)
    np.testing.assert_array_equal(doc.shape_params[6], 3.0)
    np.testing.assert_array_equal(doc.pose[2], [1.0, 0, 0, 0])
    assert doc.appearance_params.shape == (7, 0)
    empty = T.Track(
        np.zeros((0, n, 2)),
        np.zeros(0, bool),
        np.zeros(0),
        np.zeros((0, k)),
        np.zeros((0, 4)),
        None,
        np.zeros(0),
        np.zeros(0),
        np.zeros(0, np.int64),
    )
    assert T.track_to_document(empty, "x").n_frames == 0


def test_prefetched_depth_and_exhaustion():
    pulled = []

    def source():
        for i in range(100):
            pulled.append(i)
            yield (i, 0.0, None)

    it = T._prefetched(source(), 0)  # at least one item of buffer
    assert it._queue.maxsize == 1
    assert next(it)[0] == 0
    it.close()
    it = T._prefetched(source(), 4)
    assert it._queue.maxsize == 4
    items = list(it)
    assert [x[0] for x in items] == list(range(100))
    with pytest.raises(StopIteration):
        next(it)  # stays exhausted
    with pytest.raises(StopIteration):
        next(it)
    it.close()


def test_jsonable_settings():
    assert T._jsonable(np.array([[1, 2]])) == [[1, 2]]
    assert T._jsonable((1, 2)) == [1, 2]
    assert T._jsonable("x") == "x" and T._jsonable(3) == 3


@pytest.mark.parametrize("to_csv", [False, True])
def test_both_entry_points_pass_their_arguments(tiny, fake_video, tmp_path, to_csv):
    fake_video.update(n=10)
    init = face_points(tiny)
    calls = []

    def run(*args, **kw):
        if to_csv:
            out = tmp_path / f"t{len(FakeReader.opened)}.csv"
            T.track_video_to_csv("v.mp4", tiny, out, *args, **kw)
            return T.read_track_csv(out)
        return T.track_video("v.mp4", tiny, *args, **kw)

    tr = run(
        init,
        lambda d, t: calls.append((d, t)),
        lambda: False,
        start=2,
        stop=9,
        detector="haar",
        appearance=False,
        prefetch=0,
        tol=0.3,
    )
    reader, made = FakeReader.opened[-1], ScriptedTracker.made[-1]
    assert reader.frames_args == (2, 9, True, "stop") and reader.thread == "MainThread"
    assert made.init_points is init and made.detector == "haar" and made.options == {"tol": 0.3}
    assert made.model is tiny and calls == [(7, 7)] and tr.appearance_params is None
    assert _settings(tr.meta) == {"detector": "haar", "init_points": True, "tol": 0.3}
    assert tr.meta["appearance"] is None and list(tr.frame_index) == list(range(2, 9))
    # the defaults: the whole video from the detector, decoded ahead in a second thread
    tr = run()
    reader, made = FakeReader.opened[-1], ScriptedTracker.made[-1]
    assert reader.frames_args == (0, 10, True, "stop") and reader.thread == "track-decode"
    assert made.init_points is None and made.detector == "auto" and made.options == {}
    assert _settings(tr.meta) == {"detector": "auto", "init_points": False}
    assert tr.meta["appearance"] == "grey fit level" and tr.n_frames == 10
    assert tr.appearance_params.shape == (10, tiny.fit_levels[-1].appearance.n_modes)


class _Clock:
    """A fake ``time`` for track.py: ``perf_counter`` advances 7 ms per call."""

    def __init__(self):
        self.t = 50.0
        self.strftime = __import__("time").strftime

    def perf_counter(self):
        self.t += 0.007
        return self.t


def test_run_timing_and_creation_time_in_the_metadata(tiny, fake_video, monkeypatch):
    """The loop reads the clock once at its start and once at its end (the scripted
    tracker reads none): 0.007 s for 17 frames, 2428.6 frames a second (one decimal);
    ``created`` is an ISO 8601 local time with its offset."""
    import re

    monkeypatch.setattr(T, "time", _Clock())
    fake_video.update(n=17)
    tr = T.track_video("v.mp4", tiny)
    assert tr.meta["seconds"] == 0.007
    assert tr.meta["fps_end_to_end"] == 2428.6 == round(17 / 0.007, 1)
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d[+-]\d{4}", tr.meta["created"])


def test_closing_the_prefetcher_closes_its_source():
    class Source:
        closed = False

        def __init__(self):
            self.items = iter([(i, 0.0, None) for i in range(1000)])

        def __iter__(self):
            return self

        def __next__(self):
            return next(self.items)

        def close(self):
            self.closed = True

    src = Source()
    it = T._prefetched(src, 2)
    assert next(it)[0] == 0
    it.close()
    assert src.closed and not it._thread.is_alive()
