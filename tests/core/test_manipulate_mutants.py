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
    FoldGuard,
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
    # mode 2's gain 0.5 keeps its limits at +-2 (a gain of 1.5 there would allow -2.5)
    got = limit_after_gains(np.array([0.0, 0.0, -2.4, 0.0]), 2.0, False, 1.5, MG, REF)
    np.testing.assert_array_equal(got, [0.0, 0.0, -2.0, 0.0])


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
    for joint in (True, np.True_):  # numpy's True is the chi-square radius too, not 1.0
        got = limit_after_gains(p, 2.0, joint, 1.5, MG, REF)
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


def test_limits_after_the_gains_of_a_model_without_modes():
    for joint in (False, True, 2.0):
        got = limit_after_gains(np.zeros(0), 3.0, joint, 1.5, None, None, np.zeros(0))
        assert got.shape == (0,) and got.dtype == np.float64


@pytest.mark.parametrize("n", [0, -2, 1])
def test_chi2_radius_of_one_mode_or_none_is_the_limit(n):
    assert chi2_radius(n, 2.5) == 2.5 and type(chi2_radius(n, 2)) is float
    assert chi2_radius(n) == 3.0


@pytest.mark.parametrize(
    "n, limit_sd",
    [
        (2, 3.0),
        (2, 1.0),
        (2, 0.5),  # a radius below 1
        (3, 2.0),
        (4, 2.0),
        (10, 3.0),
        (7, 2.5),
        (200, 1.0),
        (60, 4.0),
    ],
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


# ============================================================================ resampling
from studio.core.model import AppearanceModel, SegmentAppearance  # noqa: E402
from studio.core.pca import PCA  # noqa: E402
from studio.core.warp import BaseFrame  # noqa: E402
from studio.errors import TemplateError  # noqa: E402

TRI = np.array([[0, 1, 2], [0, 2, 3]])


def _square(side: int) -> np.ndarray:
    """Corners of a base frame whose mesh holds every pixel centre (0..side-1)."""
    s = side - 1.0
    return np.array([[0.0, 0.0], [s, 0.0], [s, s], [0.0, s]])


def _frame(side: int) -> BaseFrame:
    base = BaseFrame.build(_square(side), TRI, (side, side))
    assert base.n_pixels == side * side  # every pixel, row-major
    return base


def _xy(side: int) -> np.ndarray:
    """(side**2, 2) x, y of the pixels in row-major order."""
    i = np.arange(side * side)
    return np.stack([i % side, i // side], 1).astype(np.float64)


def _upper(side: int) -> np.ndarray:
    """Pixels of triangle 0 ((0,0), (s,0), (s,s)): column >= row (the diagonal is the
    first triangle's)."""
    i = np.arange(side * side)
    return i[i % side >= i // side]


def _linear_rows(coef: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """coef (rows, channels, 3): value = c0 + c1 x + c2 y per row and channel ->
    (rows, m * channels), pixel-major, channel-minor."""
    v = (
        coef[:, None, :, 0]
        + coef[:, None, :, 1] * xy[None, :, 0, None]
        + coef[:, None, :, 2] * xy[None, :, 1, None]
    )
    return v.reshape(len(coef), -1)


COEF = np.random.default_rng(5).normal(size=(3, 3, 3))  # mean + 2 modes, 3 channels


def _linear_appearance(side: int = 8) -> AppearanceModel:
    rows = _linear_rows(COEF, _xy(side))
    pca = PCA(rows[0], rows[1:], np.array([2.0, 0.5]), 3.0)
    seg = SegmentAppearance("face", np.arange(side * side), pca)
    return AppearanceModel(base=_frame(side), channels=3, segments=[seg])


def test_resampling_a_linear_appearance_onto_a_larger_frame_is_exact():
    app = _linear_appearance(8)
    res = M.resample_appearance(app, _frame(12))
    # target pixel (x, y) sits at (7 x / 11, 7 y / 11) of the source frame; bilinear
    # sampling reproduces a linear ramp exactly
    want = _linear_rows(COEF, _xy(12) * 7.0 / 11.0)
    assert res.channels == 3 and res.base.shape == (12, 12) and res.segment_names == ("face",)
    s = res.segments[0]
    np.testing.assert_array_equal(s.pixel_index, np.arange(144))
    np.testing.assert_allclose(s.pca.mean, want[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.pca.components, want[1:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s.pca.variances, [2.0, 0.5])
    assert s.pca.total_variance == 3.0
    assert not np.shares_memory(s.pca.variances, app.segments[0].pca.variances)


def test_resampling_onto_a_smaller_frame_is_exact():
    app = _linear_appearance(12)
    res = M.resample_appearance(app, _frame(5))
    want = _linear_rows(COEF, _xy(5) * 11.0 / 4.0)
    np.testing.assert_allclose(res.segments[0].pca.mean, want[0], rtol=0, atol=1e-11)
    np.testing.assert_allclose(res.segments[0].pca.components, want[1:], rtol=0, atol=1e-11)


def test_resampled_segments_do_not_bleed_into_each_other():
    base = _frame(8)
    up = _upper(8)
    lo = np.setdiff1d(np.arange(64), up)
    np.testing.assert_array_equal(np.flatnonzero(base.tri_index == 0), up)  # the geometry
    segs = [
        SegmentAppearance(
            "upper",
            up,
            PCA(np.full(len(up) * 3, 1.0), np.full((1, len(up) * 3), 0.5), np.ones(1), 1.0),
        ),
        SegmentAppearance(
            "lower",
            lo,
            PCA(np.full(len(lo) * 3, -1.0), np.full((1, len(lo) * 3), -2.0), np.ones(1), 1.0),
        ),
    ]
    res = M.resample_appearance(AppearanceModel(base, 3, segs), _frame(12))
    up12 = _upper(12)
    assert res.segment_names == ("upper", "lower")
    np.testing.assert_array_equal(res.segments[0].pixel_index, up12)
    np.testing.assert_array_equal(res.segments[1].pixel_index, np.setdiff1d(np.arange(144), up12))
    np.testing.assert_allclose(res.segments[0].pca.mean, np.full(len(up12) * 3, 1.0), atol=1e-14)
    np.testing.assert_allclose(res.segments[0].pca.components, np.full((1, len(up12) * 3), 0.5))
    n_lo = 144 - len(up12)
    np.testing.assert_allclose(res.segments[1].pca.mean, np.full(n_lo * 3, -1.0), atol=1e-14)
    np.testing.assert_allclose(
        res.segments[1].pca.components, np.full((1, n_lo * 3), -2.0), atol=1e-14
    )


def test_resampling_onto_the_same_frame_keeps_the_segments():
    app = _linear_appearance(8)
    other = _frame(8)  # an equal frame, another object
    res = M.resample_appearance(app, other)
    assert res.base is other and res.channels == 3
    assert res.segments[0] is app.segments[0] and res.segments is not app.segments
    # the same points in a larger image is another frame: resampled (the same values)
    big = BaseFrame.build(_square(8), TRI, (9, 10))
    res = M.resample_appearance(app, big)
    assert res.segments[0] is not app.segments[0] and res.base is big
    np.testing.assert_allclose(res.segments[0].pca.mean, app.segments[0].pca.mean, atol=1e-12)
    # points moved by a pixel: another frame
    moved = BaseFrame.build(_square(8) + [[0, 0], [0, 0], [0, 0], [0.5, 0]], TRI, (8, 8))
    assert M.resample_appearance(app, moved).segments[0] is not app.segments[0]


def test_resampling_onto_another_mesh_is_refused():
    other = BaseFrame.build(_square(8), np.array([[0, 1, 3], [1, 2, 3]]), (8, 8))
    with pytest.raises(TemplateError) as e:
        M.resample_appearance(_linear_appearance(8), other)
    assert str(e.value) == "cannot resample an appearance model onto a different mesh"


def test_same_frame_compares_shape_points_and_mesh():
    a = _frame(8)
    assert M._same_frame(a, _frame(8))
    assert not M._same_frame(a, BaseFrame.build(_square(8), TRI, (8, 9)))
    assert not M._same_frame(a, BaseFrame.build(_square(8) * 0.5, TRI, (8, 8)))
    assert not M._same_frame(a, BaseFrame.build(_square(8), TRI[:, [0, 2, 1]], (8, 8)))
    five = np.vstack([_square(8), [[3.0, 3.0]]])
    assert not M._same_frame(a, BaseFrame.build(five, TRI, (8, 8)))


def test_nearest_inside_is_the_nearest_mask_pixel():
    mask = np.zeros((9, 11), bool)
    seeds = [(0, 0), (8, 10), (4, 5), (1, 9)]
    for r, c in seeds:
        mask[r, c] = True
    got = M._nearest_inside(mask)
    assert got.shape == (9, 11)
    rr, cc = np.mgrid[0:9, 0:11]
    d = np.stack([np.hypot(rr - r, cc - c) for r, c in seeds])  # brute force, Euclidean
    order = np.sort(d, axis=0)
    clear = order[1] - order[0] > 1.0  # pixels whose nearest seed is clear
    want = np.array([r * 11 + c for r, c in seeds])[np.argmin(d, axis=0)]
    assert clear.sum() > 60
    np.testing.assert_array_equal(got[clear], want[clear])
    for r, c in seeds:
        assert got[r, c] == r * 11 + c


@pytest.mark.parametrize("shape", [(6, 7), (1, 5), (4, 1), (1, 1)])
def test_bilinear_is_scipys_order_1_interpolation_with_clamped_edges(shape):
    from scipy.ndimage import map_coordinates

    h, w = shape
    img = np.random.default_rng(3).normal(size=(h, w, 2))
    xy = np.array(
        [
            [0.0, 0.0],
            [w - 1.0, h - 1.0],
            [0.3, 0.7],
            [w - 1.5, 0.25],
            [-2.0, 0.5],
            [w + 3.0, h + 1.0],
            [0.5 * w, 0.5 * h],
            [w - 1.0, 0.0],
            [1.0, h - 1.0],
        ]
    )
    got = M._bilinear(img, xy)
    want = np.stack(
        [
            map_coordinates(img[..., k], [xy[:, 1], xy[:, 0]], order=1, mode="nearest")
            for k in range(2)
        ],
        1,
    )
    assert got.shape == (len(xy), 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


# ============================================================================ copy and map
from studio.core.model import AAM  # noqa: E402
from studio.core.shape import ShapeModel  # noqa: E402
from studio.core.template import Template  # noqa: E402

TEMPLATE = Template(name="sq4", point_names=("a", "b", "c", "d"), triangles=TRI)
ANGLE = math.radians(30.0)
ROT = np.array([[math.cos(ANGLE), -math.sin(ANGLE)], [math.sin(ANGLE), math.cos(ANGLE)]])
SCALE = 1.5  # the target's model frame is the source's rotated by 30 degrees, times 1.5


def _orthonormal(seed: int, k: int, d: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(d, k)))
    return q.T


def _pca_shape(mean_pts, comps, variances):
    return ShapeModel(
        mean=mean_pts,
        pca=PCA(
            mean_pts.reshape(-1), comps, np.asarray(variances, float), float(sum(variances)) + 1
        ),
    )


def source_model(appearance: AppearanceModel | None = None, person: str = "ann") -> AAM:
    mean = _square(8) - 3.5  # centred, side 7
    app = appearance if appearance is not None else _linear_appearance(8)
    return AAM(
        template=TEMPLATE,
        shape=_pca_shape(mean, _orthonormal(1, 2, 8), [4.0, 1.0]),
        appearance=app,
        fit_levels=[],
        training_shape_params=np.arange(6.0).reshape(3, 2),
        training_appearance_params=np.arange(6.0).reshape(3, 2) / 10,
        training_poses=np.zeros((3, 4)),
        meta={"person": person} if person else {},
    )


TARGET_APP_MEAN = np.random.default_rng(9).uniform(size=144 * 3)
TARGET_APP_COMP = _orthonormal(10, 2, 144 * 3)


def target_model(person: str = "bea") -> AAM:
    mean = SCALE * (_square(8) - 3.5) @ ROT.T
    seg = SegmentAppearance(
        "face", np.arange(144), PCA(TARGET_APP_MEAN, TARGET_APP_COMP, np.array([0.09, 0.04]), 1.0)
    )
    return AAM(
        template=TEMPLATE,
        shape=_pca_shape(mean, _orthonormal(2, 3, 8), [9.0, 4.0, 1.0]),
        appearance=AppearanceModel(_frame(12), 3, [seg]),
        fit_levels=[],
        training_shape_params=np.zeros((2, 3)),
        training_appearance_params=np.zeros((2, 2)),
        training_poses=np.zeros((2, 4)),
        meta={"person": person} if person else {},
    )


def _rotated(comps: np.ndarray) -> np.ndarray:
    """Each point's displacement in a mode rotated by the 30 degrees of the construction."""
    return (comps.reshape(len(comps), -1, 2) @ ROT.T).reshape(len(comps), -1)


def test_the_copy_carries_the_source_modes_rotated_onto_the_target_mean():
    src, tgt = source_model(), target_model()
    c = M.copy_model(src, tgt)
    np.testing.assert_allclose(c.shape.mean, tgt.shape.mean, rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.shape.pca.mean, tgt.shape.mean.reshape(-1), atol=1e-15)
    np.testing.assert_allclose(c.shape.components, _rotated(src.shape.components), atol=1e-12)
    np.testing.assert_allclose(c.shape.pca.variances, [4.0 * 2.25, 1.0 * 2.25], rtol=1e-12)
    np.testing.assert_allclose(c.shape.pca.total_variance, 6.0 * 2.25, rtol=1e-12)
    # the source's parameters move the copy as they move the source, rotated and scaled
    p = np.array([1.2, -0.7])
    d_src = src.shape.instance(p) - src.shape.mean
    np.testing.assert_allclose(
        c.shape.instance(p) - tgt.shape.mean, SCALE * d_src @ ROT.T, atol=1e-12
    )
    assert not np.shares_memory(c.shape.mean, tgt.shape.mean)


def test_the_copy_carries_the_resampled_appearance_modes_onto_the_target_mean():
    src, tgt = source_model(), target_model()
    c = M.copy_model(src, tgt)
    a = c.appearance
    assert a.base is tgt.base and a.channels == 3 and a.segment_names == ("face",)
    s = a.segments[0]
    np.testing.assert_array_equal(s.pixel_index, np.arange(144))
    np.testing.assert_allclose(s.pca.mean, TARGET_APP_MEAN, rtol=0, atol=0)
    want = _linear_rows(COEF, _xy(12) * 7.0 / 11.0)[1:]
    np.testing.assert_allclose(s.pca.components, want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s.pca.variances, [2.0, 0.5])
    assert s.pca.total_variance == 3.0
    assert c.fit_levels == [] and c.template is tgt.template
    assert c.training_shape_params is src.training_shape_params
    assert c.training_appearance_params is src.training_appearance_params
    assert c.training_poses is src.training_poses
    assert c.meta == {
        "person": "bea",
        "copy_of": M.model_fingerprint(src),
        "copy_onto": M.model_fingerprint(tgt),
        "source_person": "ann",
    }
    assert M.model_fingerprint(src) != M.model_fingerprint(tgt)


def test_the_copy_of_unnamed_people_and_the_blend_of_the_source():
    app = _linear_appearance(8)
    app.blend_px = 2.5
    c = M.copy_model(source_model(app, person=""), target_model(person=""))
    assert c.meta["person"] == "" and c.meta["source_person"] == ""
    assert c.appearance.blend_px == 2.5


def test_target_pixels_no_source_segment_covers_keep_the_target_mean():
    up = _upper(8)
    seg = SegmentAppearance(
        "upper",
        up,
        PCA(np.full(len(up) * 3, 0.25), np.full((1, len(up) * 3), 0.5), np.ones(1), 2.0),
    )
    src = source_model(AppearanceModel(_frame(8), 3, [seg]))
    tgt = target_model()
    a = M.copy_model(src, tgt).appearance
    up12 = _upper(12)
    lo12 = np.setdiff1d(np.arange(144), up12)
    assert a.segment_names == ("upper", "uncovered")
    np.testing.assert_array_equal(a.segments[0].pixel_index, up12)
    np.testing.assert_allclose(a.segments[0].pca.components, 0.5, atol=1e-14)
    u = a.segments[1]
    np.testing.assert_array_equal(u.pixel_index, lo12)
    want = TARGET_APP_MEAN.reshape(144, 3)[lo12].reshape(-1)
    np.testing.assert_array_equal(u.pca.mean, want)
    assert u.pca.components.shape == (0, len(lo12) * 3) and u.pca.variances.shape == (0,)
    assert u.pca.total_variance == 0.0
    # the copy's mean appearance is the target's everywhere
    np.testing.assert_allclose(a.mean, TARGET_APP_MEAN.reshape(144, 3), atol=0)


def test_the_map_is_the_inner_products_of_the_aligned_bases():
    src, tgt = source_model(), target_model()
    t = M.build_transfer(src, tgt)
    np.testing.assert_allclose(
        t.R_shape, tgt.shape.components @ _rotated(src.shape.components).T, atol=1e-12
    )
    np.testing.assert_allclose(t.shape_scale, SCALE, rtol=1e-12)
    np.testing.assert_allclose(
        t.alignment,
        [SCALE * math.cos(ANGLE) - 1.0, SCALE * math.sin(ANGLE), 0.0, 0.0],
        atol=1e-12,
    )
    resampled = _linear_rows(COEF, _xy(12) * 7.0 / 11.0)[1:]
    np.testing.assert_allclose(t.R_app, TARGET_APP_COMP @ resampled.T, atol=1e-11)
    np.testing.assert_array_equal(t.source_shape_sd, [2.0, 1.0])
    np.testing.assert_array_equal(t.target_shape_sd, [3.0, 2.0, 1.0])
    np.testing.assert_allclose(t.source_app_sd, [math.sqrt(2.0), math.sqrt(0.5)], rtol=1e-15)
    np.testing.assert_allclose(t.target_app_sd, [0.3, 0.2], rtol=1e-15)
    assert t.source_fingerprint == M.model_fingerprint(src)
    assert t.target_fingerprint == M.model_fingerprint(tgt)
    assert t.matches(src, tgt) and not t.matches(tgt, src)
    assert not t.matches(src, src) and not t.matches(tgt, tgt)
    assert not np.shares_memory(t.source_shape_sd, src.shape.pca.variances)


def test_transfer_matrices_in_sd_units():
    t = M.Transfer(
        R_shape=np.array([[1.0, 2.0], [3.0, 4.0]]),
        R_app=np.array([[1.0, -1.0, 2.0]]),
        shape_scale=2.0,
        alignment=np.zeros(4),
        source_shape_sd=np.array([1.0, 0.5]),
        target_shape_sd=np.array([2.0, 4.0]),
        source_app_sd=np.array([1.0, 2.0, 0.5]),
        target_app_sd=np.array([4.0]),
        source_fingerprint="s",
        target_fingerprint="t",
    )
    # scale * R[i, j] * sd_source[j] / sd_target[i]
    np.testing.assert_array_equal(t.shape_matrix, [[1.0, 1.0], [1.5, 1.0]])
    np.testing.assert_array_equal(t.app_matrix, [[0.25, -0.5, 0.25]])
    p, lam = t.apply([1, 2], [4, 0, 8])
    np.testing.assert_array_equal(p, [3.0, 3.5])
    np.testing.assert_array_equal(lam, [3.0])
    p2, lam2 = M.apply_transfer(t, np.array([1.0, 2.0]), np.array([4.0, 0.0, 8.0]))
    np.testing.assert_array_equal(p2, p)
    np.testing.assert_array_equal(lam2, lam)


def test_a_source_pose_as_the_targets():
    # pose: scale 2, rotation 10 deg, translation (5, -3); alignment: scale 1.5, 30 deg, (1, 2)
    def sim(s, deg, tx, ty):
        r = math.radians(deg)
        return np.array([s * math.cos(r) - 1.0, s * math.sin(r), tx, ty])

    pose, align = sim(2.0, 10.0, 5.0, -3.0), sim(1.5, 30.0, 1.0, 2.0)
    got = M.pose_to_target_frame(pose, align)
    # N(A^-1(x); pose) for target-frame points x: scale 2 / 1.5, rotation -20 deg, and
    # translation pose(A^-1(0))
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [3.0, -2.0]])
    r_a = np.array([[math.cos(ANGLE), -math.sin(ANGLE)], [math.sin(ANGLE), math.cos(ANGLE)]])
    src_pts = (x - [1.0, 2.0]) @ r_a / 1.5  # A^-1
    r10 = math.radians(10.0)
    r_p = 2.0 * np.array([[math.cos(r10), -math.sin(r10)], [math.sin(r10), math.cos(r10)]])
    want = src_pts @ r_p.T + [5.0, -3.0]
    a, b, tx, ty = got
    np.testing.assert_allclose(
        x @ np.array([[1 + a, -b], [b, 1 + a]]).T + [tx, ty], want, atol=1e-12
    )
    np.testing.assert_allclose(got, sim(2.0 / 1.5, -20.0, *want[0]), atol=1e-12)
    t = M.Transfer(
        np.eye(1), np.eye(1), 1.0, align, np.ones(1), np.ones(1), np.ones(1), np.ones(1), "", ""
    )
    np.testing.assert_allclose(t.pose_to_target(pose), got, atol=0)


def test_models_on_other_templates_are_refused_with_both_named():
    other = Template(name="sq4b", point_names=("a", "b", "c", "e"), triangles=TRI)
    tgt = dataclasses.replace(target_model(), template=other)
    fs, ft = TEMPLATE.fingerprint(), other.fingerprint()
    msg = (
        f"cannot transfer between models on different templates: source 'ann' uses 'sq4' "
        f"(4 points, fingerprint {fs}), target 'bea' uses 'sq4b' (4 points, fingerprint {ft}); "
        "rebuild one of them on the other's template"
    )
    for f in (M.copy_model, M.build_transfer, M.check_same_template):
        with pytest.raises(TemplateError) as e:
            f(source_model(), tgt)
        assert str(e.value) == msg
    unnamed = dataclasses.replace(tgt, meta={})
    with pytest.raises(TemplateError) as e:
        M.check_same_template(source_model(person=""), unnamed)
    assert "source 'model' uses" in str(e.value) and "target 'model' uses" in str(e.value)
    M.check_same_template(source_model(), target_model())  # same template: no error


def _changed(model: AAM, what: str) -> AAM:
    m = dataclasses.replace(model)
    sh, app = model.shape, model.appearance
    seg = app.segments[0]
    if what == "template":
        return dataclasses.replace(
            m, template=Template(name="sq4", point_names=("a", "b", "c", "x"), triangles=TRI)
        )
    if what in ("mean", "components", "variances"):
        mean = sh.mean + (0.01 if what == "mean" else 0.0)
        comps = sh.components * (-1.0 if what == "components" else 1.0)
        var = sh.pca.variances * (1.1 if what == "variances" else 1.0)
        pca = PCA(sh.pca.mean, comps, var, sh.pca.total_variance)
        return dataclasses.replace(m, shape=ShapeModel(mean, pca))
    if what == "base points":
        base = BaseFrame.build(app.base.base_points * 0.99, TRI, app.base.shape)
        return dataclasses.replace(m, appearance=AppearanceModel(base, 3, app.segments))
    pca = seg.pca
    if what == "segment name":
        seg = SegmentAppearance("other", seg.pixel_index, pca)
    elif what == "pixel index":
        seg = SegmentAppearance(seg.name, seg.pixel_index[::-1].copy(), pca)
    elif what == "appearance mean":
        seg = SegmentAppearance(
            seg.name, seg.pixel_index, PCA(pca.mean + 0.01, pca.components, pca.variances, 1.0)
        )
    elif what == "appearance components":
        seg = SegmentAppearance(
            seg.name, seg.pixel_index, PCA(pca.mean, -pca.components, pca.variances, 1.0)
        )
    elif what == "appearance variances":
        seg = SegmentAppearance(
            seg.name, seg.pixel_index, PCA(pca.mean, pca.components, pca.variances * 2, 1.0)
        )
    return dataclasses.replace(m, appearance=AppearanceModel(app.base, 3, [seg]))


@pytest.mark.parametrize(
    "what",
    [
        "template",
        "mean",
        "components",
        "variances",
        "base points",
        "segment name",
        "pixel index",
        "appearance mean",
        "appearance components",
        "appearance variances",
    ],
)
def test_the_fingerprint_changes_with_what_a_transfer_depends_on(what):
    m = source_model()
    f = M.model_fingerprint(m)
    assert len(f) == 16 and int(f, 16) >= 0
    assert M.model_fingerprint(source_model()) == f  # an equal model: the same
    assert M.model_fingerprint(_changed(m, what)) != f


def test_the_fingerprint_ignores_what_a_transfer_does_not_depend_on():
    m = source_model()
    other = dataclasses.replace(
        m,
        training_shape_params=np.zeros((5, 2)),
        training_poses=np.ones((5, 4)),
        meta={"person": "someone else"},
    )
    assert M.model_fingerprint(other) == M.model_fingerprint(m)


# ============================================================================ fold guard
# A mouth: a 10 x 10 square (points 0-3), the upper inner lip at (5, 4), the lower at
# (5, 6), and a sliver at the top edge (point 6, triangle 6: area 5e-4, below 1e-3 of the
# median area 20, so never checked). Mode 0 moves the lower lip up by 1 px per sd, mode 1
# the corner (10, 10) right by 2 px per sd. With the lower lip at y = 6 - p, triangles 1
# and 5 have area 2.5 |2 - p| (5 at p = 0) and the total stays 100.0005 for p < 2, so they
# count as collapsed exactly when |2 - p| / 2 < 1e-3, i.e. p > 1.998, flipped past p = 2;
# the lips cross (gap p - 2 above the tolerance 0.005 * face size 10) past p = 2.05.
MOUTH_PTS = np.array(
    [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [5.0, 4.0], [5.0, 6.0], [5.0, 1e-4]]
)
MOUTH_TRI = np.array([[0, 1, 4], [1, 5, 4], [1, 2, 5], [2, 3, 5], [3, 0, 4], [3, 4, 5], [0, 6, 1]])
MOUTH = Template(
    name="mouth7",
    point_names=tuple(f"p{i}" for i in range(7)),
    triangles=MOUTH_TRI,
    groups={"inner_lip_upper": [4], "inner_lip_lower": [5]},
)
THRESHOLD = 1.998  # mode 0 beyond this: triangles 1 and 5 collapsed


def _mouth_shape(var0: float = 1.0, mean: np.ndarray = MOUTH_PTS) -> ShapeModel:
    comps = np.zeros((2, 14))
    comps[0, 5 * 2 + 1] = -1.0  # point 5, y: up
    comps[1, 2 * 2 + 0] = 1.0  # point 2, x: right
    return ShapeModel(mean=mean, pca=PCA(mean.reshape(-1), comps, np.array([var0, 4.0]), 6.0))


def _areas(pts: np.ndarray, tri: np.ndarray = MOUTH_TRI) -> np.ndarray:
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    u, v = b - a, c - a
    return 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])


def _lower_lip_at(y: float) -> np.ndarray:
    pts = MOUTH_PTS.copy()
    pts[5, 1] = y
    return pts


def test_the_fold_guard_of_a_model():
    g = FoldGuard.for_model(_mouth_shape(), MOUTH)
    np.testing.assert_array_equal(g.reference, MOUTH_PTS)
    np.testing.assert_array_equal(g.triangles, MOUTH_TRI)
    np.testing.assert_array_equal(g.checked, [True] * 6 + [False])
    np.testing.assert_array_equal(g.lip_pairs, [[4, 5]])
    np.testing.assert_allclose(g.lip_tolerance, 0.05, rtol=1e-12)
    assert g.min_area_ratio == 1e-3
    assert FoldGuard.for_model(_mouth_shape(), MOUTH, min_area_ratio=0.1).min_area_ratio == 0.1
    np.testing.assert_allclose(np.abs(_areas(MOUTH_PTS)), [20, 5, 25, 20, 25, 5, 5e-4])


def test_the_lip_tolerance_includes_a_crossing_already_in_the_mean():
    crossed = _lower_lip_at(3.5)  # the upper lip 0.5 below the lower in the mean
    g = FoldGuard.for_model(_mouth_shape(mean=crossed), MOUTH)
    np.testing.assert_allclose(g.lip_tolerance, 0.5 + 0.05, rtol=1e-12)
    plain = Template(name="mouth7", point_names=MOUTH.point_names, triangles=MOUTH_TRI)
    g = FoldGuard.for_model(_mouth_shape(mean=crossed), plain)  # no lips: face size only
    assert g.lip_pairs.shape == (0, 2)
    np.testing.assert_allclose(g.lip_tolerance, 0.05, rtol=1e-12)
    assert g.lips_crossed(crossed).shape == (0,) and g.lips_crossed(crossed).dtype == bool


def test_the_lip_tolerance_does_not_depend_on_where_the_face_is():
    moved = MOUTH_PTS + [100.0, -50.0]
    g = FoldGuard.for_model(_mouth_shape(mean=moved), MOUTH)
    np.testing.assert_allclose(g.lip_tolerance, 0.05, rtol=1e-12)


@pytest.mark.parametrize(
    "y, folded",
    [
        (6.0, []),
        (6.0 - 1.997, []),
        (6.0 - 1.999, [1, 5]),  # collapsed
        (6.0 - 2.5, [1, 5]),  # flipped
        (6.0 - 2.0, [1, 5]),  # zero area
    ],
)
def test_folded_triangles_are_the_flipped_or_collapsed_checked_ones(y, folded):
    g = FoldGuard.for_model(_mouth_shape(), MOUTH)
    got = g.folded_triangles(_lower_lip_at(y))
    assert got.dtype == bool
    np.testing.assert_array_equal(np.flatnonzero(got), folded)


def test_folded_triangles_are_judged_relative_to_the_face_size():
    g = FoldGuard.for_model(_mouth_shape(), MOUTH)
    for f in (0.01, 2.0, 100.0):  # a face of another size: nothing collapsed
        assert not g.folded_triangles(MOUTH_PTS * f).any()
    mirrored = MOUTH_PTS * [-1.0, 1.0]  # every triangle flipped
    np.testing.assert_array_equal(g.folded_triangles(mirrored), [True] * 6 + [False])
    sliver_flipped = MOUTH_PTS.copy()
    sliver_flipped[6, 1] = -1e-4
    assert not g.folded_triangles(sliver_flipped).any()  # not checked


def test_collapsed_means_strictly_below_the_area_ratio():
    g = FoldGuard.for_model(_mouth_shape(), MOUTH, min_area_ratio=0.5)
    pts = _lower_lip_at(5.0)  # triangles 1 and 5 at exactly half their area (2.5 of 5)
    a, r = _areas(pts), _areas(MOUTH_PTS)
    assert np.abs(a).sum() == np.abs(r).sum()  # the face size is unchanged: scale 1
    np.testing.assert_array_equal(np.abs(a[[1, 5]]), [2.5, 2.5])
    assert not g.folded_triangles(pts).any()
    np.testing.assert_array_equal(np.flatnonzero(g.folded_triangles(_lower_lip_at(4.99))), [1, 5])


def test_lips_cross_beyond_the_tolerance():
    g = FoldGuard.for_model(_mouth_shape(), MOUTH)
    assert g.lips_crossed(_lower_lip_at(4.0)).tolist() == [False]  # touching
    assert g.lips_crossed(_lower_lip_at(3.96)).tolist() == [False]  # 0.04 below
    assert g.lips_crossed(_lower_lip_at(3.94)).tolist() == [True]  # 0.06 below


def test_lips_at_exactly_the_tolerance_do_not_cross():
    g = dataclasses.replace(FoldGuard.for_model(_mouth_shape(), MOUTH), lip_tolerance=0.25)
    assert g.lips_crossed(_lower_lip_at(3.75)).tolist() == [False]  # 4 - 3.75 = 0.25
    assert g.lips_crossed(_lower_lip_at(3.5)).tolist() == [True]


def test_is_folded_with_and_without_the_allowed_problems():
    g = FoldGuard.for_model(_mouth_shape(), MOUTH)
    pts = _lower_lip_at(3.5)  # flipped and crossed
    tri, lips = g.problems(pts)
    np.testing.assert_array_equal(np.flatnonzero(tri), [1, 5])
    assert lips.tolist() == [True]
    assert g.is_folded(pts) is True
    assert g.is_folded(pts, (tri, lips)) is False
    assert g.is_folded(pts, (tri, np.zeros(1, bool))) is True  # the lips still cross
    assert g.is_folded(pts, (np.zeros(7, bool), lips)) is True  # the triangles still fold
    assert g.is_folded(MOUTH_PTS) is False


def test_unfolding_bisects_to_the_last_unfolded_factor():
    shape = _mouth_shape()
    g = FoldGuard.for_model(shape, MOUTH)
    p, t = M.unfold_shape_params(shape, np.array([3.0, 0.0]), g)
    t_star = THRESHOLD / 3.0
    assert t_star - 2.0**-20 <= t <= t_star
    np.testing.assert_allclose(p, [3.0 * t, 0.0], rtol=1e-15)
    # three halvings: 0.5 (unfolded), 0.75 (folded), 0.625 (unfolded)
    p, t = M.unfold_shape_params(shape, np.array([3.0, 0.0]), g, iterations=3)
    assert t == 0.625
    np.testing.assert_array_equal(p, [1.875, 0.0])


def test_unfolding_toward_a_reference():
    shape = _mouth_shape()
    g = FoldGuard.for_model(shape, MOUTH)
    toward = np.array([1.0, 0.0])
    # 1 + 2 t: 0.5 -> 2.0 (folded), 0.25 -> 1.5, 0.375 -> 1.75
    p, t = M.unfold_shape_params(shape, np.array([3.0, 0.0]), g, iterations=3, toward=toward)
    assert t == 0.375
    np.testing.assert_array_equal(p, [1.75, 0.0])
    p, t = M.unfold_shape_params(shape, np.array([3.0, 0.0]), g, toward=toward)
    assert (THRESHOLD - 1.0) / 2.0 - 2.0**-20 <= t <= (THRESHOLD - 1.0) / 2.0
    np.testing.assert_allclose(p, [1.0 + 2.0 * t, 0.0], rtol=1e-15)


def test_unfolding_tolerates_the_allowed_problems_along_the_way():
    # the tracked face: lips crossed and triangles 1, 5 flipped (mode 0 at 2.5), allowed;
    # mode 1 at -6 moves the corner (10, 10) to x = -2 and flips triangle 3 (area
    # 3.25 (10 + 2 q) at mode 0 = 2.5), which is not allowed: only mode 1 is shrunk,
    # to just short of q = -5 (triangle 3 collapsed below 1e-3 of its area)
    shape = _mouth_shape()
    g = FoldGuard.for_model(shape, MOUTH)
    allowed = g.problems(shape.instance(np.array([2.5, 0.0])))
    np.testing.assert_array_equal(np.flatnonzero(allowed[0]), [1, 5])
    toward = np.array([2.5, 0.0])
    p, t = M.unfold_shape_params(shape, np.array([2.5, -6.0]), g, allowed, toward=toward)
    assert p[0] == 2.5 and -5.0 < p[1] < -4.99
    np.testing.assert_allclose(p[1], -6.0 * t, rtol=1e-15)
    assert not g.is_folded(shape.instance(p), allowed)


def test_an_unfolded_or_allowed_face_is_kept():
    shape = _mouth_shape()
    g = FoldGuard.for_model(shape, MOUTH)
    p0 = np.array([1.5, 0.5])
    p, t = M.unfold_shape_params(shape, p0, g)
    assert t == 1.0 and p is not p0
    np.testing.assert_array_equal(p, p0)
    folded = np.array([3.0, 0.0])
    allowed = g.problems(shape.instance(folded))
    p, t = M.unfold_shape_params(shape, folded, g, allowed)
    assert t == 1.0
    np.testing.assert_array_equal(p, folded)


def test_the_neutral_face_closes_the_lips_as_far_as_the_guard_allows():
    # gap(p) = -2 + p (mode 0 moves the lower lip 1 px per sd): closed at p = 2, where
    # the inner-mouth triangles collapse; the guard takes it back to just below 1.998
    n = M.neutral_shape_params(_mouth_shape(), MOUTH)
    assert n.shape == (2,) and n[1] == 0.0
    assert THRESHOLD - 2 * 2.0**-20 <= n[0] <= THRESHOLD
    # mode 0 with sd 2: 2 px per sd, so half the parameter
    n = M.neutral_shape_params(_mouth_shape(var0=4.0), MOUTH)
    assert THRESHOLD / 2 - 2.0**-20 <= n[0] <= THRESHOLD / 2 and n[1] == 0.0


def test_no_neutral_face_without_lips_or_modes_that_move_them():
    plain = Template(name="mouth7", point_names=MOUTH.point_names, triangles=MOUTH_TRI)
    np.testing.assert_array_equal(M.neutral_shape_params(_mouth_shape(), plain), [0.0, 0.0])
    s = _mouth_shape()
    corner_only = ShapeModel(s.mean, PCA(s.pca.mean, s.components[1:], np.array([4.0]), 4.0))
    np.testing.assert_array_equal(M.neutral_shape_params(corner_only, MOUTH), [0.0])
    none = ShapeModel(s.mean, PCA(s.pca.mean, np.zeros((0, 14)), np.zeros(0), 0.0))
    assert M.neutral_shape_params(none, MOUTH).shape == (0,)
    # a mode that opens the lips moves them apart: the neutral face is still where they meet
    opening = ShapeModel(s.mean, PCA(s.pca.mean, -s.components[:1], np.ones(1), 1.0))
    n = M.neutral_shape_params(opening, MOUTH)
    assert -THRESHOLD <= n[0] <= -THRESHOLD + 2 * 2.0**-20


# ============================================================================ "training" limits
def _mouth_model() -> AAM:
    base = BaseFrame.build(MOUTH_PTS, MOUTH_TRI, (11, 11))
    n = base.n_pixels
    seg = SegmentAppearance(
        "face", np.arange(n), PCA(np.full(n, 0.5), _orthonormal(4, 2, n), np.array([1.0, 1.0]), 2.0)
    )
    return AAM(
        template=MOUTH,
        shape=_mouth_shape(),
        appearance=AppearanceModel(base, 1, [seg]),
        fit_levels=[],
        training_shape_params=np.zeros((2, 2)),
        training_appearance_params=np.zeros((2, 2)),
        training_poses=np.zeros((2, 4)),
    )


def _frame_out(settings: Manipulation, p, lam, time_s: float = 0.0):
    model = _mouth_model()
    state = M.prepare(model, settings)
    state.time_s = time_s
    q = np.array([0.1, 0.2, 3.0, 4.0])
    p2, lam2, q2 = M.manipulate_frame(model, np.array(p), np.array(lam), q, settings, state)
    np.testing.assert_array_equal(q2, q)
    return p2, lam2, state


def _scaled_to(v: np.ndarray, r: float) -> np.ndarray:
    n = math.sqrt(float(v @ v))
    return v * (r / n) if n > r else v


def test_training_limits_clamp_before_and_after_the_gains():
    m = Manipulation(
        limit_mode="training",
        gain_reference="mean",
        limit_sd=1.0,
        shape_gain=0.5,
        shape_mode_offsets=[0.25],
        appearance_gain=2.0,
        appearance_mode_offsets=[0.0, 0.1],
    )
    p, lam, _ = _frame_out(m, [2.5, -1.0], [3.0, -0.5])
    # clamp to +-1: (1, -1); 0.5 (1, -1) + (0.25, 0) = (0.75, -0.5); within the limits
    np.testing.assert_allclose(p, [0.75, -0.5], rtol=1e-15)
    # clamp: (1, -0.5); 2 (1, -0.5) + (0, 0.1) = (2, -0.9); clamp: (1, -0.9)
    np.testing.assert_allclose(lam, [1.0, -0.9], rtol=1e-15)


def test_training_limits_with_a_joint_radius():
    m = Manipulation(
        limit_mode="training",
        gain_reference="mean",
        limit_sd=1.0,
        joint_limit=0.5,
        shape_gain=2.0,
        shape_mode_offsets=[0.25],
        appearance_gain=2.0,
        appearance_mode_offsets=[0.0, 0.1],
    )
    p, lam, _ = _frame_out(m, [2.5, -1.0], [3.0, -0.5])
    # clamp to +-1, onto the sphere of 0.5, gains, clamp, onto the sphere again
    want_p = _scaled_to(np.array([1.0, -1.0]), 0.5) * 2.0 + [0.25, 0.0]
    assert np.linalg.norm(want_p) > 0.5  # the second joint limit matters too
    want_p = _scaled_to(np.clip(want_p, -1, 1), 0.5)
    np.testing.assert_allclose(p, want_p, rtol=1e-12)
    want_l = _scaled_to(np.array([1.0, -0.5]), 0.5) * 2.0 + [0.0, 0.1]
    want_l = _scaled_to(np.clip(want_l, -1, 1), 0.5)
    np.testing.assert_allclose(lam, want_l, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(lam), 0.5, rtol=1e-12)


@pytest.mark.parametrize("reference", ["mean", "neutral"])
def test_training_limits_keep_a_face_folded_as_tracked_at_gain_1(reference):
    m = Manipulation(limit_mode="training", gain_reference=reference)
    # 2.5: the inner-mouth triangles flipped and the lips crossed, as tracked
    p, _, _ = _frame_out(m, [2.5, 0.0], [0.0, 0.0])
    np.testing.assert_allclose(p, [2.5, 0.0], rtol=1e-15)


def test_training_limits_follow_the_ramp():
    m = Manipulation(
        limit_mode="training",
        gain_reference="mean",
        limit_sd=3.0,
        shape_gain=2.0,
        appearance_gain=3.0,
        ramp=Ramp(0.0, 1.0, 2.0),
    )
    # at 1 s of a 2 s ramp from 0 to 1 the raised cosine is 0.5: gains 1.0 and 1.5
    p, lam, _ = _frame_out(m, [0.5, -0.25], [1.0, -1.0], time_s=1.0)
    np.testing.assert_allclose(p, [0.5, -0.25], rtol=1e-12)
    np.testing.assert_allclose(lam, [1.5, -1.5], rtol=1e-12)


def test_training_limits_about_the_neutral_face():
    m = Manipulation(
        limit_mode="training", limit_sd=1.0, shape_gain=0.5, shape_mode_offsets=[-0.25]
    )
    p, lam, state = _frame_out(m, [2.5, -1.0], [0.0, 0.0])
    assert THRESHOLD - 2 * 2.0**-20 <= state.shape_reference[0] <= THRESHOLD
    # the reference clamped to +-1: (1, 0); p clamped (1, -1); 1 + 0.5 (1 - 1) - 0.25 = 0.75,
    # 0 + 0.5 (-1 - 0) = -0.5
    np.testing.assert_allclose(p, [0.75, -0.5], rtol=1e-12)


def test_training_limits_bound_the_neutral_face_jointly_too():
    m = Manipulation(limit_mode="training", joint_limit=1.0, shape_gain=0.5)
    p, _, state = _frame_out(m, [0.5, 0.0], [0.0, 0.0])
    ref = state.shape_reference
    assert ref[0] > 1.9 and ref[1] == 0.0
    # the neutral face limited to the radius 1: (1, 0); 1 + 0.5 (0.5 - 1) = 0.75
    np.testing.assert_allclose(p, [0.75, 0.0], rtol=1e-12)


def test_training_limits_unfold_toward_the_mean():
    m = Manipulation(limit_mode="training", gain_reference="mean", shape_gain=1.5)
    p, _, _ = _frame_out(m, [1.5, 0.0], [0.0, 0.0])
    # 1.5 * 1.5 = 2.25 folds (flipped); shrunk toward the mean to just below 1.998
    assert THRESHOLD - 2.25 * 2.0**-20 <= p[0] <= THRESHOLD and p[1] == 0.0


def test_training_limits_unfold_toward_the_neutral_face():
    m = Manipulation(limit_mode="training", shape_gain=-1.0)
    p, _, state = _frame_out(m, [1.0, 0.0], [0.0, 0.0])
    ref = state.shape_reference[0]
    # ref - (1 - ref) = 2 ref - 1 ~ 2.996 folds; back toward the neutral face, not the mean
    assert ref - 1e-12 <= p[0] <= THRESHOLD and p[1] == 0.0
