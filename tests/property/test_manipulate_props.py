"""Manipulation: gain 1 is the identity, gains compose, limits hold after the gains, the
ramp's endpoints are exact for every gain; over random parameters and settings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from studio.core import manipulate as M
from studio.core.shape import similarity_from_pose

finite = st.floats(-1e3, 1e3, allow_nan=False)
gains = st.floats(-4.0, 4.0, allow_nan=False)
params = st.integers(1, 12).flatmap(lambda n: arrays(np.float64, n, elements=st.floats(-8, 8)))
limits = st.floats(0.25, 5.0)
Q = similarity_from_pose(1.0, 0.0, 150.0, 120.0)


@given(params)
def test_gain_one_is_the_identity(p):
    assert np.array_equal(M.apply_gains(p, 1.0), p)
    assert np.array_equal(M.apply_gains(p, 1.0, np.ones(3), np.zeros(5)), p)


@given(params, gains, gains)
def test_gains_compose(p, a, b):
    np.testing.assert_allclose(
        M.apply_gains(M.apply_gains(p, a), b), M.apply_gains(p, a * b), rtol=1e-12, atol=1e-12
    )


@given(params, gains, st.lists(gains, max_size=14), st.lists(finite, max_size=14))
def test_gains_and_offsets_by_mode(p, g, mode_gains, offsets):
    out = M.apply_gains(p, g, mode_gains, offsets)
    n = len(p)
    mg = np.array((list(mode_gains) + [1.0] * n)[:n])
    off = np.array((list(offsets) + [0.0] * n)[:n])
    np.testing.assert_allclose(out, g * mg * p + off, rtol=1e-12, atol=1e-12)


@given(params, limits)
def test_clamp_holds_and_keeps_what_is_inside(p, k):
    out = M.clamp_params(p, k)
    assert np.all(np.abs(out) <= k)
    inside = np.abs(p) <= k
    assert np.array_equal(out[inside], p[inside])
    assert np.array_equal(out[~inside], np.sign(p[~inside]) * k)


@given(params, limits, st.booleans())
def test_joint_limit_holds(p, k, joint):
    out = M.limit_params(p, k, joint)
    assert np.all(np.abs(out) <= k + 1e-12)
    if joint:
        assert np.linalg.norm(out) <= M.chi2_radius(len(p), k) * (1 + 1e-12)


@pytest.fixture(scope="module")
def state(synthetic_model):
    return M.prepare(synthetic_model, M.Manipulation())


@given(
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 3.0),
    limits,
    st.lists(st.floats(-6, 6), max_size=4),
)
def test_limits_hold_after_the_gains(synthetic_model, seed, g, k, offsets):
    """The appearance after the gains (about 0) and offsets stays within the limit joined
    with its image under the gain and with the tracked value itself (a tracked face is
    never pulled back): per mode ``[min(-k, -g k, lam), max(k, g k, lam)]``."""
    m = synthetic_model
    rng = np.random.default_rng(seed)
    lam = rng.normal(0, 4, m.n_appearance_modes)
    p = np.zeros(m.n_shape_modes)
    s = M.Manipulation(appearance_gain=g, appearance_mode_offsets=offsets, limit_sd=k)
    st_ = M.prepare(m, s)
    _, out, _ = M.manipulate_frame(m, p, lam, Q, s, st_)
    off = np.zeros_like(lam)
    off[: len(offsets)] = offsets
    hi = np.maximum(max(k, g * k), lam)
    lo = np.minimum(-max(k, g * k), lam)
    np.testing.assert_allclose(out, np.clip(g * lam + off, lo, hi), rtol=1e-12, atol=1e-12)


@given(st.integers(0, 2**31 - 1))
def test_default_settings_leave_an_in_limit_face_as_tracked(synthetic_model, state, seed):
    m = synthetic_model
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.5, 0.5, m.n_shape_modes)
    lam = rng.uniform(-3, 3, m.n_appearance_modes)
    out = M.manipulate_frame(m, p, lam, Q, M.Manipulation(), state)
    assert np.array_equal(out[0], p) and np.array_equal(out[1], lam)
    assert np.array_equal(out[2], Q)


@given(gains, gains, st.floats(0.0, 20.0), st.floats(-5.0, 50.0))
def test_ramp_endpoints_are_exact_for_every_gain(a, b, duration, start):
    r = M.Ramp(a, b, duration, start)
    assert r.value(start) == a and r.value(start - 1.0) == a
    end = start + duration
    assert r.value(end + 1e-6) == b and r.value(end + 7.0) == b
    if end > start:
        assert r.value(end) == b
    if duration > 1e-6:
        mid = r.value(start + duration / 2)
        assert math.isclose(mid, (a + b) / 2, rel_tol=1e-9, abs_tol=1e-9)
        ts = np.linspace(start, start + duration, 9)
        v = np.array([r.value(t) for t in ts])
        assert np.all(np.diff(v) * np.sign(b - a) >= -1e-12)  # monotone toward b
        assert np.all((v >= min(a, b) - 1e-12) & (v <= max(a, b) + 1e-12))


@given(st.floats(-2.0, 3.0))
def test_ease_is_the_raised_cosine(u):
    e = M.ease(u)
    expect = 0.0 if u <= 0 else 1.0 if u >= 1 else (1 - math.cos(math.pi * u)) / 2
    assert e == pytest.approx(expect, abs=1e-15)
