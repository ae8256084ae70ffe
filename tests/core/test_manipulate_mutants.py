"""core/manipulate.py's limits, fold guard, copy/map and settings helpers, checked on tiny
hand-made models with expected values written out or from an independent computation
(scipy's chi-square and incomplete gamma, closed forms, bilinear reproduction of linear
ramps): issue 12, the mutation survivors of the functions outside the first rated subset.

Every model here is built by hand (a 4- or 6-point template, a base frame of at most 12 x
12 pixels), so the file runs in a few seconds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.special import gammainc
from scipy.stats import chi2

from studio.core import manipulate as M
from studio.core.manipulate import (
    Manipulation,
    Ramp,
    Smoothing,
    chi2_radius,
    clamp_params,
    gain_limits,
    limit_after_gains,
    limit_joint,
    limit_params,
    settings_of_old_file,
)


def _chi2_radius(n: int, limit_sd: float) -> float:
    """The radius from scipy: sqrt of the chi-square quantile at erf(limit_sd / sqrt 2)."""
    return math.sqrt(chi2.ppf(math.erf(limit_sd / math.sqrt(2.0)), n))


# ============================================================================ limits
def test_gain_limits_join_the_interval_and_its_image_under_the_gains():
    # L = 2, gain 1.5, mode gains (1, -1, 0.5, [1]); a = r + g (-L - r), b = r + g (L - r)
    lo, hi = gain_limits(2.0, 1.5, [1.0, -1.0, 0.5], 4)
    np.testing.assert_array_equal(lo, [-3.0, -3.0, -2.0, -3.0])
    np.testing.assert_array_equal(hi, [3.0, 3.0, 2.0, 3.0])
    lo, hi = gain_limits(2.0, 1.5, [1.0, -1.0, 0.5], 4, reference=np.array([1, 0, -1, 0.5]))
    np.testing.assert_array_equal(lo, [-3.5, -3.0, -2.0, -3.25])
    np.testing.assert_array_equal(hi, [2.5, 3.0, 2.0, 2.75])
    # gain 1: exactly +-limit_sd, about any reference
    lo, hi = gain_limits(3.0, 1.0, None, 3, reference=np.array([0.5, -2.0, 1.0]))
    np.testing.assert_array_equal(lo, [-3.0, -3.0, -3.0])
    np.testing.assert_array_equal(hi, [3.0, 3.0, 3.0])
    # gain 0.5 inside the interval: still +-limit_sd (the interval itself is kept)
    lo, hi = gain_limits(2.0, 0.5, None, 2)
    np.testing.assert_array_equal(lo, [-2.0, -2.0])
    np.testing.assert_array_equal(hi, [2.0, 2.0])


REF = np.array([1.0, 0.0, -1.0, 0.5])
MG = [1.0, -1.0, 0.5]


def test_limit_after_gains_clamps_each_mode_to_the_gain_limits():
    p = np.array([4.0, -4.0, 1.9, -3.3])
    got = limit_after_gains(p, 2.0, False, 1.5, MG, REF)
    np.testing.assert_array_equal(got, [2.5, -3.0, 1.9, -3.25])
    np.testing.assert_array_equal(limit_after_gains(p, 2.0, np.False_, 1.5, MG, REF), got)
    np.testing.assert_array_equal(p, [4.0, -4.0, 1.9, -3.3])  # the input is not changed


def test_limit_after_gains_widens_to_hold_the_tracked_face():
    p = np.array([4.0, -4.0, 1.9, -3.3])
    tracked = np.array([3.0, -3.5, 0.0, 0.0])
    got = limit_after_gains(p, 2.0, False, 1.5, MG, REF, tracked)
    # lo = min(lo, tracked) = (-3.5, -3.5, -2, -3.25), hi = max(hi, tracked) = (3, 3, 2, 2.75)
    np.testing.assert_array_equal(got, [3.0, -3.5, 1.9, -3.25])


def test_limit_after_gains_joint_radius_grows_with_the_largest_gain():
    p = np.array([4.0, -4.0, 1.9, -3.3])
    clipped = np.array([2.5, -3.0, 1.9, -3.25])
    radius = _chi2_radius(4, 2.0) * 1.5  # the largest |gain * mode gain| is 1.5
    assert np.linalg.norm(clipped) > radius
    got = limit_after_gains(p, 2.0, True, 1.5, MG, REF)
    np.testing.assert_allclose(got, clipped * radius / np.linalg.norm(clipped), rtol=1e-10)
    got = limit_after_gains(p, 2.0, 2.0, 1.5, MG, REF)  # a radius: 2 sd times 1.5
    np.testing.assert_allclose(got, clipped * 3.0 / np.linalg.norm(clipped), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(got), 3.0, rtol=1e-12)


def test_limit_after_gains_joint_radius_is_not_shrunk_by_small_gains():
    p = np.array([1.8, -1.8, 1.8, 1.8])  # inside +-2, |p| = 3.6
    got = limit_after_gains(p, 2.0, 2.5, 0.5, None, None)  # gains 0.5: the radius stays 2.5
    np.testing.assert_allclose(got, p * 2.5 / 3.6, rtol=1e-12)
    got = limit_after_gains(p, 2.0, 2.5, 1.0, [0.2, 0.2, 0.2, 0.2], None)
    np.testing.assert_allclose(got, p * 2.5 / 3.6, rtol=1e-12)
    got = limit_after_gains(p, 2.0, 2.5, 1.0, [0.2, 0.2, 3.0, 0.2], None)  # 2.5 * 3 > 3.6
    np.testing.assert_array_equal(got, p)


def test_limit_after_gains_joint_radius_holds_the_tracked_face():
    tracked = np.array([6.0, 8.0])  # |tracked| = 10
    p = np.array([6.0, 8.0])
    got = limit_after_gains(p, 10.0, 2.0, 1.0, None, None, tracked)
    np.testing.assert_array_equal(got, p)  # kept: a tracked face is never pulled back
    p2 = np.array([9.0, 12.0])  # |p2| = 15 > 10, within the per-mode limits (10 and 12)
    got = limit_after_gains(p2, 10.0, 2.0, 1.0, None, None, np.array([6.0, 12.0]))
    n = math.hypot(6.0, 12.0)
    np.testing.assert_allclose(got, p2 * n / 15.0, rtol=1e-12)


@pytest.mark.parametrize("n", [0, -2, 1])
def test_chi2_radius_of_one_mode_or_none_is_the_limit(n):
    assert chi2_radius(n, 2.5) == 2.5 and type(chi2_radius(n, 2)) is float
    assert chi2_radius(n) == 3.0


@pytest.mark.parametrize(
    "n, limit_sd",
    [(2, 3.0), (2, 1.0), (3, 2.0), (4, 2.0), (10, 3.0), (7, 2.5), (200, 1.0), (60, 4.0)],
)
def test_chi2_radius_is_scipys_quantile(n, limit_sd):
    np.testing.assert_allclose(chi2_radius(n, limit_sd), _chi2_radius(n, limit_sd), rtol=1e-10)


def test_chi2_radius_defaults_to_three_sd():
    np.testing.assert_allclose(chi2_radius(10), _chi2_radius(10, 3.0), rtol=1e-10)
    # two modes in closed form: P(r) = 1 - exp(-r^2 / 2)
    p = math.erf(3.0 / math.sqrt(2.0))
    np.testing.assert_allclose(chi2_radius(2), math.sqrt(-2.0 * math.log(1.0 - p)), rtol=1e-10)


@pytest.mark.parametrize("a", [0.5, 1.0, 2.5, 5.0, 30.0, 100.0])
@pytest.mark.parametrize("x", [1e-3, 0.5, 1.0, 3.0, 5.9, 6.1, 10.0, 31.5, 40.0, 150.0])
def test_lower_incomplete_gamma_is_scipys(a, x):
    np.testing.assert_allclose(M._gammainc_lower(a, x), gammainc(a, x), rtol=1e-12, atol=1e-15)


def test_lower_incomplete_gamma_at_and_below_zero():
    assert M._gammainc_lower(2.0, 0.0) == 0.0 and M._gammainc_lower(2.0, -1.0) == 0.0
    # P(1, x) = 1 - exp(-x) (series branch at x < 2, continued fraction at x >= 2)
    for x in (0.25, 1.9, 2.0, 7.0):
        np.testing.assert_allclose(M._gammainc_lower(1.0, x), -math.expm1(-x), rtol=1e-13)


def test_clamp_params_per_mode_and_by_default_three_sd():
    np.testing.assert_array_equal(clamp_params([5.0, -5.0, 1.0]), [3.0, -3.0, 1.0])
    np.testing.assert_array_equal(clamp_params(np.array([5, -5, 1]), 2), [2.0, -2.0, 1.0])
    np.testing.assert_array_equal(
        clamp_params([5.0, -5.0, 1.0], np.array([1.0, 4.0, 0.5])), [1.0, -4.0, 0.5]
    )
    assert clamp_params([1, 2], 3).dtype == np.float64


def test_limit_joint_scales_onto_the_sphere_only_outside_it():
    np.testing.assert_allclose(limit_joint(np.array([3.0, 4.0]), 2.5), [1.5, 2.0], rtol=1e-15)
    p = np.array([3.0, 4.0])
    on = limit_joint(p, 5.0)  # on the sphere: unchanged
    np.testing.assert_array_equal(on, [3.0, 4.0])
    on[0] = 99.0
    assert p[0] == 3.0  # a copy, not the caller's array
    np.testing.assert_array_equal(limit_joint([1, 1], 3), [1.0, 1.0])


def test_limit_params_per_mode_then_joint():
    p = np.array([5.0, -1.0, 2.5, 2.5])
    np.testing.assert_array_equal(limit_params(p), [3.0, -1.0, 2.5, 2.5])
    np.testing.assert_array_equal(limit_params(p, 2.0), [2.0, -1.0, 2.0, 2.0])
    c = np.array([2.0, -1.0, 2.0, 2.0])  # |c| = sqrt(13)
    r = _chi2_radius(4, 2.0)
    assert np.linalg.norm(c) > r
    for joint in (True, np.True_):
        np.testing.assert_allclose(limit_params(p, 2.0, joint), c * r / math.sqrt(13), rtol=1e-10)
    np.testing.assert_allclose(limit_params(p, 2.0, 1.5), c * 1.5 / math.sqrt(13), rtol=1e-12)
    for joint in (False, np.False_, 0.0):
        np.testing.assert_array_equal(limit_params(p, 2.0, joint), c)


# ============================================================================ settings
def test_settings_of_old_files():
    assert settings_of_old_file({}) == {"gain_reference": "mean", "limit_mode": "training"}
    assert settings_of_old_file({"shape_gain": 2.0}) == {
        "shape_gain": 2.0,
        "gain_reference": "mean",
        "limit_mode": "training",
    }
    assert settings_of_old_file({"gain_reference": "neutral"}) == {
        "gain_reference": "neutral",
        "limit_mode": "gain",
    }
    assert settings_of_old_file({"gain_reference": "mean"}) == {
        "gain_reference": "mean",
        "limit_mode": "gain",
    }
    assert settings_of_old_file({"limit_mode": "gain"}) == {
        "gain_reference": "mean",
        "limit_mode": "gain",
    }
    d = {"gain_reference": "neutral", "limit_mode": "training"}
    out = settings_of_old_file(d)
    assert out == d and out is not d
    src = {"shape_gain": 1.5}
    settings_of_old_file(src)
    assert src == {"shape_gain": 1.5}  # the caller's dict is not changed


@pytest.mark.parametrize(
    "value, message",
    [
        (True, "shape_gain must be a number, got True"),
        (np.False_, "shape_gain must be a number, got np.False_"),
        ("abc", "shape_gain must be a number, got 'abc'"),
        (None, "shape_gain must be a number, got None"),
        ([1.0], "shape_gain must be a number, got [1.0]"),
        (float("inf"), "shape_gain must be finite, got inf"),
        (float("nan"), "shape_gain must be finite, got nan"),
    ],
)
def test_a_gain_that_is_not_a_finite_number_is_named(value, message):
    with pytest.raises(ValueError) as e:
        Manipulation(shape_gain=value)
    assert str(e.value) == message


def test_numbers_as_text_and_integers_are_floats():
    m = Manipulation(shape_gain="1.5", appearance_gain=2, limit_sd=np.float32(2.5))
    assert m.shape_gain == 1.5 and type(m.shape_gain) is float
    assert m.appearance_gain == 2.0 and type(m.appearance_gain) is float
    assert m.limit_sd == 2.5 and type(m.limit_sd) is float


@pytest.mark.parametrize(
    "field, value, stored",
    [
        ("shape_mode_gains", [1.5, 1.0, 1.0], [1.5]),
        ("shape_mode_gains", [1, 1], []),
        ("shape_mode_gains", [1, 2, 1, 3, 1], [1.0, 2.0, 1.0, 3.0]),
        ("shape_mode_gains", [0.0, 0.0], [0.0, 0.0]),
        ("shape_mode_offsets", [0, 0.5, 0, 0], [0.0, 0.5]),
        ("shape_mode_offsets", [1.0, 1.0], [1.0, 1.0]),
        ("appearance_mode_gains", (2, 1), [2.0]),
        ("appearance_mode_offsets", np.array([0.0, -1.0]), [0.0, -1.0]),
        ("appearance_mode_offsets", None, []),
        ("appearance_mode_offsets", 0.5, [0.5]),
    ],
)
def test_mode_arrays_are_kept_without_trailing_neutral_entries(field, value, stored):
    a = getattr(Manipulation(**{field: value}), field)
    assert a.dtype == np.float64 and a.ndim == 1
    np.testing.assert_array_equal(a, stored)
    assert not a.flags.writeable


def test_mode_arrays_that_are_not_flat_finite_numbers_are_named():
    with pytest.raises(ValueError) as e:
        Manipulation(shape_mode_gains=[[1.0, 2.0]])
    assert str(e.value) == "shape_mode_gains must be 1-D, got shape (1, 2)"
    with pytest.raises(ValueError) as e:
        Manipulation(appearance_mode_offsets=[1.0, float("nan")])
    assert str(e.value) == "appearance_mode_offsets must be finite"
    with pytest.raises(ValueError) as e:
        Manipulation(shape_mode_offsets=[float("-inf")])
    assert str(e.value) == "shape_mode_offsets must be finite"


def test_default_mode_arrays_are_empty_read_only_floats():
    m = Manipulation()
    for n in Manipulation.ARRAY_FIELDS:
        a = getattr(m, n)
        assert a.shape == (0,) and a.dtype == np.float64 and not a.flags.writeable
    ro = M._ro([1, 2])
    assert ro.dtype == np.float64 and not ro.flags.writeable
    np.testing.assert_array_equal(ro, [1.0, 2.0])
    np.testing.assert_array_equal(M._ro([[1, 2], [3, 4]]), [1.0, 2.0, 3.0, 4.0])
    assert M._ro(None).shape == (0,)


@dataclasses.dataclass
class _OtherSmoothing:
    min_cutoff: float
    beta: float
    d_cutoff: float


@pytest.mark.parametrize(
    "value",
    [
        Smoothing(2.0, 0.5, 3.0),
        {"min_cutoff": 2.0, "beta": 0.5, "d_cutoff": 3.0},
        (2.0, 0.5, 3.0),
        [2.0, 0.5, 3.0],
        _OtherSmoothing(2.0, 0.5, 3.0),
    ],
)
def test_smoothing_settings_from_any_form(value):
    s = Manipulation(smoothing=value).smoothing
    assert type(s) is Smoothing and (s.min_cutoff, s.beta, s.d_cutoff) == (2.0, 0.5, 3.0)


def test_ramp_settings_from_any_form_and_bad_forms_named():
    r = Manipulation(ramp={"from_gain": 1, "to_gain": 2, "duration_s": 3}).ramp
    assert r == Ramp(1.0, 2.0, 3.0, 0.0)
    assert Manipulation(ramp=(1, 2, 3, 4)).ramp == Ramp(1.0, 2.0, 3.0, 4.0)
    assert Manipulation(ramp=None).ramp is None and Manipulation().smoothing is None
    same = Ramp(0.5, 1.5, 2.0)
    assert Manipulation(ramp=same).ramp is same
    with pytest.raises(ValueError) as e:
        Manipulation(smoothing=5)
    assert str(e.value) == "expected Smoothing settings, got 5"
    with pytest.raises(ValueError) as e:
        Manipulation(ramp="fast")
    assert str(e.value) == "expected Ramp settings, got 'fast'"
