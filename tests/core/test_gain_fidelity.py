"""Gains that do what they say (issue 8, point 7): the shape gain scales about the neutral
face, the limit after the gains never flattens the gain, and a mouth movement grows by
exactly the gain.

On real talking faces (bench/gain_diagnosis.py, docs/benchmarks.md "Gains that do what they
say") a gain of 1.5 about the model mean moved the drawn mouth only 1.16-1.34 times: the
mean's mouth is half open, so every closed mouth was driven through closed and stopped by
the fold guard, and the +-3 sd limit after the gains flattened the widest openings. These
tests rebuild both on a synthetic face whose mean mouth is open.
"""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import manipulate as M
from studio.core.builder import build_aam
from studio.core.synthetic import SyntheticFace, make_training_set


@pytest.fixture(scope="module")
def face():
    return SyntheticFace.create(0)


@pytest.fixture(scope="module")
def model(face):
    images, shapes, _, _ = make_training_set(20, seed=1, face=face)
    return build_aam(images, shapes, face.template, shape_modes=5, fit_sizes=(32.0,))


def _gaps(model, points):
    pairs = M.lip_pairs_for(model.template)
    return points[pairs[:, 0], 1] - points[pairs[:, 1], 1]


def _track(face, model, n=60, seed=3):
    """Tracked shapes of a talking face: like speech, half the frames with the mouth
    (nearly) closed, the mouth-open weight in [-0.12, -0.02] (the synthetic layout is parted
    by 0.17 of it), the others open up to 0.8 (the
    training frames' |N(0, 0.6)| spans about that); the other modes small; each projected
    onto the model as the export does."""
    rng = np.random.default_rng(seed)
    P, Q = [], []
    for w in np.r_[np.linspace(-0.12, -0.02, n // 2), np.linspace(0.0, 0.8, n - n // 2)]:
        true = np.zeros(len(face.mode_names))
        true[0] = w
        true[1:] = rng.normal(0, 0.1, len(true) - 1)
        pts = face.shape(true, 150.0, float(rng.normal(0, 2)), (180.0, 144.0))
        p, q = model.shape.project(pts)
        P.append(p)
        Q.append(q)
    return np.array(P), np.array(Q)


def test_the_synthetic_mean_has_an_open_mouth(model):
    """The premise: as on real talking faces, the model mean's inner lips are apart."""
    assert np.all(_gaps(model, model.shape.mean) < -0.02 * model.face_size)


def test_neutral_face_closes_the_lips_with_the_least_change(model):
    n = M.neutral_shape_params(model.shape, model.template)
    gaps = _gaps(model, model.shape.instance(n))
    mean_gaps = _gaps(model, model.shape.mean)
    # the lips meet: the first pair is within a pixel of touching (the fold guard stops
    # it where the inner-mouth triangles would collapse), none crosses
    assert -1.0 < gaps.max() <= 0.0
    assert gaps.max() > 0.1 * mean_gaps.max()
    # along the minimum-norm direction of the average gap (independently: finite
    # differences of the average gap per sd of each mode), so every other way of closing
    # the lips as far on average is longer
    k = model.n_shape_modes
    g0 = _gaps(model, model.shape.instance(np.zeros(k))).mean()
    j = np.array([_gaps(model, model.shape.instance(np.eye(k)[i])).mean() - g0 for i in range(k)])
    assert np.allclose(n, (n @ j) / (j @ j) * j, atol=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(5):
        v = rng.normal(size=k)
        v -= (v @ j) / (j @ j) * j
        assert np.linalg.norm(n + v) > np.linalg.norm(n)
        avg = _gaps(model, model.shape.instance(n + v)).mean()
        assert avg == pytest.approx(gaps.mean(), abs=1e-6)
    # not folded: the guard keeps it as it is
    guard = M.FoldGuard.for_model(model.shape, model.template)
    assert not guard.is_folded(model.shape.instance(n))
    assert np.array_equal(M.prepare(model, M.Manipulation()).shape_reference, n)


def test_neutral_face_is_the_mean_without_lips_to_close(model, monkeypatch):
    """A template without inner lips keeps the mean as its neutral face."""
    monkeypatch.setattr(M, "lip_pairs_for", lambda template: np.zeros((0, 2), np.int32))
    assert np.array_equal(M.neutral_shape_params(model.shape, model.template), np.zeros(5))


def test_shape_gain_scales_about_the_neutral_face_exactly(face, model):
    P, Q = _track(face, model)
    s = M.Manipulation(shape_gain=1.5)
    st = M.prepare(model, s)
    n = M.neutral_shape_params(model.shape, model.template)
    assert np.array_equal(st.shape_reference, n)
    lam = np.zeros(model.n_appearance_modes)
    checked = 0
    for p, q in zip(P, Q):
        e = n + 1.5 * (p - n)
        if np.any(np.abs(p) > 3.0) or st.guard.is_folded(model.shape.instance(e)):
            continue
        p2, lam2, q2 = M.manipulate_frame(model, p, lam, q, s, st)
        assert np.allclose(p2, e, rtol=0, atol=1e-12)
        assert np.array_equal(q2, q)
        checked += 1
    assert checked >= 0.9 * len(P)  # the guard stops only a few of the most closed
    # gain 0 is the neutral face; "mean" keeps the paper's eq. 4 (gain 0 is the mean)
    p = P[len(P) // 2]
    s0 = M.Manipulation(shape_gain=0.0)
    assert np.allclose(M.manipulate_frame(model, p, lam, Q[0], s0, M.prepare(model, s0))[0], n)
    sm = M.Manipulation(shape_gain=0.5, gain_reference="mean")
    stm = M.prepare(model, sm)
    assert np.array_equal(M.manipulate_frame(model, p, lam, Q[0], sm, stm)[0], 0.5 * p)


def _signed_opening(model, p):
    """Lower inner lip (66) below the upper (62) in the model frame: > 0 open, < 0 the lips
    crossed (the opening a landmarker reads is its absolute value)."""
    pts = model.shape.instance(p)
    return float(pts[66, 1] - pts[62, 1])


def test_mouth_opening_grows_by_the_gain(face, model):
    """The drawn mouth's opening varies exactly 1.5 (0.5) times the tracked one: about the
    neutral face the lips meet at gain 0 and open linearly with the gain, so no frame is
    driven through closed, and no frame is clipped by the limit. About the mean (the
    studio before) the most closed frames are driven through closed and stopped by the
    fold guard, and the widest flattened by the limit after the gains (here +-2.5 sd):
    the ratio falls short."""
    P, Q = _track(face, model)
    lam = np.zeros(model.n_appearance_modes)
    tracked = np.array([_signed_opening(model, p) for p in P])
    n = M.neutral_shape_params(model.shape, model.template)
    assert np.all(np.abs(P) <= 2.5)  # every frame in limit as tracked
    assert np.any(np.abs(n + 1.5 * (P - n)) > 2.5)  # ... but not all of them after the gain

    def ratio(settings):
        st = M.prepare(model, settings)
        out = [
            _signed_opening(model, M.manipulate_frame(model, p, lam, q, settings, st)[0])
            for p, q in zip(P, Q)
        ]
        return np.std(out) / np.std(tracked)

    for g in (1.5, 0.5):
        assert ratio(M.Manipulation(shape_gain=g, limit_sd=2.5)) == pytest.approx(g, abs=0.005)
    # the studio before: about the mean, limited to +-2.5 sd after the gain
    st = M.prepare(model, M.Manipulation(gain_reference="mean"))
    old = []
    for p in P:
        p2 = M.limit_params(1.5 * M.limit_params(p, 2.5), 2.5)
        allowed = st.source_guard.problems(model.shape.instance(p))
        p2, _ = M.unfold_shape_params(model.shape, p2, st.guard, allowed)
        old.append(_signed_opening(model, p2))
    assert np.std(old) / np.std(tracked) < 1.4


def test_limit_after_gains_bounds_the_offsets_not_the_gain(model):
    k = model.n_shape_modes
    n = M.neutral_shape_params(model.shape, model.template)
    p = np.full(k, 2.8)  # in limit as tracked
    lo, hi = M.gain_limits(3.0, 1.5, None, k, n)
    assert np.allclose(hi, np.maximum(3.0, n + 1.5 * (3.0 - n)))
    assert np.allclose(lo, np.minimum(-3.0, n + 1.5 * (-3.0 - n)))
    out = M.limit_after_gains(n + 1.5 * (p - n), 3.0, False, 1.5, None, n)
    assert np.array_equal(out, n + 1.5 * (p - n))  # beyond 3 sd, and kept
    # an offset beyond the widened interval is clipped to it
    out = M.limit_after_gains(n + 1.5 * (p - n) + 10.0, 3.0, False, 1.5, None, n)
    assert np.allclose(out, hi)
    # at gain 1 the limit is the old +-limit_sd; negative gains flip the interval
    assert np.allclose(M.gain_limits(3.0, 1.0, None, k, n)[1], 3.0, rtol=0, atol=1e-12)
    lo, hi = M.gain_limits(3.0, -2.0, [1.0, 0.5], 2)
    assert np.array_equal(lo, [-6.0, -3.0]) and np.array_equal(hi, [6.0, 3.0])
    # the joint limit widens with the gain
    v = np.full(k, 4.0)
    r = M.chi2_radius(k, 3.0)
    got = M.limit_after_gains(v, 3.0, True, 2.0)
    assert np.linalg.norm(got) == pytest.approx(min(np.linalg.norm(v), 2.0 * r))


def test_fold_guard_shrinks_toward_the_neutral_face(model):
    """A gain that would cross the lips is stopped on the way from the neutral face, not
    from the mean (which would re-open a closed mouth toward the mean's)."""
    shape = model.shape
    guard = M.FoldGuard.for_model(shape, model.template)
    n = M.neutral_shape_params(shape, model.template)
    assert not guard.is_folded(shape.instance(n))
    # past closed along the closing direction: the lips cross
    p = 3.0 * n
    assert guard.is_folded(shape.instance(p))
    out, t = M.unfold_shape_params(shape, p, guard, toward=n)
    assert 0.0 <= t < 1.0
    assert np.allclose(out, n + t * (p - n))
    assert not guard.is_folded(shape.instance(out))
    # toward the mean instead, the mouth is stopped wider open than the neutral face's
    wide, _ = M.unfold_shape_params(shape, p, guard)
    assert not guard.is_folded(shape.instance(wide))
    assert _gaps(model, shape.instance(wide)).max() < _gaps(model, shape.instance(out)).max()


def test_gain_reference_setting_round_trips_and_is_checked():
    m = M.Manipulation(shape_gain=1.5, gain_reference="mean")
    assert M.Manipulation.from_dict(m.to_dict()) == m
    assert m.to_dict()["gain_reference"] == "mean"
    assert M.Manipulation().gain_reference == "neutral"
    assert M.Manipulation.from_dict({"shape_gain": 2.0}).gain_reference == "neutral"
    with pytest.raises(ValueError, match="gain_reference"):
        M.Manipulation(gain_reference="median")


def test_gain_1_keeps_a_face_tracked_beyond_the_limits(face, model):
    """The limits stop the gains from pushing a face further out; they never pull a
    tracked face back: at gain 1 it is exactly as tracked (the video render is then the
    frame itself), at 1.5 no mode ends nearer the reference than it was tracked."""
    P, Q = _track(face, model)
    lam = np.zeros(model.n_appearance_modes)
    s1, s15 = M.Manipulation(limit_sd=1.0), M.Manipulation(shape_gain=1.5, limit_sd=1.0)
    st1, st15 = M.prepare(model, s1), M.prepare(model, s15)
    beyond = 0
    for p, q in zip(P, Q):
        beyond += bool(np.any(np.abs(p) > 1.0))
        lam_out = lam.copy()
        lam_out[0] = 5.0  # an appearance mode tracked far out
        p1, l1, q1 = M.manipulate_frame(model, p, lam_out, q, s1, st1)
        assert np.array_equal(p1, p) and np.array_equal(l1, lam_out) and np.array_equal(q1, q)
        p2, _, _ = M.manipulate_frame(model, p, lam, q, s15, st15)
        if not st15.guard.is_folded(
            model.shape.instance(st15.shape_reference + 1.5 * (p - st15.shape_reference))
        ):
            far = np.abs(p) > 1.0
            assert np.all(np.abs(p2[far]) >= np.abs(p[far]) - 1e-12)
    assert beyond > len(P) // 2  # most frames have a mode beyond 1 sd
