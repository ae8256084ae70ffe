"""Details of studio.core.manipulate that mutation testing found unpinned (docs/dev/
mutation.md): the inner-lip pairs a template names, the one-euro filter's exact
recursion, a Transfer read back from arrays of other dtypes, the pose gain inside
manipulate_frame. Expected values are written out from the formulas in the docstrings and
the papers they cite."""

from __future__ import annotations

import math

import numpy as np
import pytest

from studio.core import manipulate as M
from studio.core.shape import similarity_from_pose
from studio.core.synthetic import face_layout
from studio.core.template import Template, delaunay_template

# ---------------------------------------------------------------------------- lip pairs
IBUG_PAIRS = [[61, 67], [62, 66], [63, 65]]  # iBUG-68, 0-based: inner upper / inner lower


def _with_groups(n_points, groups):
    layout = (
        face_layout()[:n_points]
        if n_points <= 68
        else np.random.default_rng(0).random((n_points, 2))
    )
    t = delaunay_template(layout, name="t")
    return Template(
        name="t",
        point_names=t.point_names,
        triangles=t.triangles,
        groups={k: np.asarray(v) for k, v in groups.items()},
    )


@pytest.mark.parametrize(
    "up, lo", [("inner_lip_upper", "inner_lip_lower"), ("upper_inner_lip", "lower_inner_lip")]
)
def test_lip_pairs_come_from_the_template_groups(up, lo):
    t = _with_groups(30, {up: [3, 4, 5], lo: [9, 8, 7]})
    got = M.lip_pairs_for(t)
    assert got.dtype == np.int32 and got.shape == (3, 2)
    assert got.tolist() == [[3, 9], [4, 8], [5, 7]]


def test_lip_pairs_of_a_68_point_template_without_groups_are_ibugs():
    t = _with_groups(68, {})
    assert M.lip_pairs_for(t).tolist() == IBUG_PAIRS
    assert M.lip_pairs_for(t).dtype == np.int32


def test_no_lip_pairs_without_groups_or_with_unpaired_groups():
    assert M.lip_pairs_for(_with_groups(30, {})).shape == (0, 2)
    one_sided = _with_groups(30, {"inner_lip_upper": [3, 4, 5]})
    assert M.lip_pairs_for(one_sided).shape == (0, 2)
    unequal = _with_groups(30, {"inner_lip_upper": [3, 4, 5], "inner_lip_lower": [9, 8]})
    assert M.lip_pairs_for(unequal).shape == (0, 2)


# ---------------------------------------------------------------------------- one euro
def _alpha(fc, dt):
    return 1.0 / (1.0 + 1.0 / (2 * math.pi * fc) / dt)


def test_one_euro_follows_casiez_recursion_exactly():
    """Casiez et al. 2012, fig. 1: dx_hat = a_d dx + (1 - a_d) dx_hat; fc = min_cutoff +
    beta |dx_hat|; x_hat = a(fc) x + (1 - a(fc)) x_hat; the first sample passes."""
    f = M.OneEuroFilter(min_cutoff=0.8, beta=0.3, d_cutoff=2.0)
    xs = [np.array([0.0, 1.0]), np.array([1.0, 1.5]), np.array([3.0, 1.0]), np.array([2.0, 4.0])]
    ts = [0.0, 0.1, 0.25, 0.3]
    out = [f(x, t) for x, t in zip(xs, ts)]
    x_hat, dx_hat = xs[0].copy(), np.zeros(2)
    expect = [x_hat.copy()]
    for x, t0, t1 in zip(xs[1:], ts, ts[1:]):
        dt = t1 - t0
        dx = (x - x_hat) / dt
        a_d = _alpha(2.0, dt)
        dx_hat = a_d * dx + (1 - a_d) * dx_hat
        a = _alpha(0.8 + 0.3 * np.abs(dx_hat), dt)
        x_hat = a * x + (1 - a) * x_hat
        expect.append(x_hat.copy())
    for o, e in zip(out, expect):
        np.testing.assert_allclose(o, e, rtol=1e-12, atol=1e-15)


def test_one_euro_ignores_a_sample_that_is_not_later_and_restarts_on_a_new_shape():
    f = M.OneEuroFilter(1.0, 0.0)
    f(np.array([1.0, 2.0]), 0.0)
    y = f(np.array([3.0, 2.0]), 0.1)
    np.testing.assert_array_equal(f(np.array([100.0, 100.0]), 0.1), y)  # same time
    np.testing.assert_array_equal(f(np.array([100.0, 100.0]), 0.05), y)  # earlier
    # another length: the filter starts again from that sample
    np.testing.assert_array_equal(f(np.array([5.0, 6.0, 7.0]), 0.2), [5.0, 6.0, 7.0])
    z = f(np.array([6.0, 6.0, 7.0]), 0.3)
    a = _alpha(1.0, 0.1)
    np.testing.assert_allclose(z, [a * 6 + (1 - a) * 5, 6.0, 7.0], rtol=1e-12)
    f.reset()
    np.testing.assert_array_equal(f(np.array([9.0]), 5.0), [9.0])
    with pytest.raises(ValueError):
        M.OneEuroFilter(0.0)
    with pytest.raises(ValueError):
        M.OneEuroFilter(1.0, -0.1)


def test_one_euro_series_at_a_frame_rate():
    x = np.array([[0.0], [1.0], [1.0]])
    y = M.one_euro(x, 10.0, min_cutoff=1.0)
    a = _alpha(1.0, 0.1)
    np.testing.assert_allclose(y[:, 0], [0.0, a, a + (1 - a) * a], rtol=1e-12)
    assert M.one_euro(np.zeros((0, 3)), 25.0).shape == (0, 3)


# ---------------------------------------------------------------------------- transfer
def test_a_transfer_from_arrays_of_other_dtypes_is_float64():
    rng = np.random.default_rng(0)
    arrays = {
        "R_shape": rng.normal(size=(3, 4)).astype(np.float32),
        "R_app": rng.normal(size=(2, 5)).astype(np.float32),
        "shape_scale": np.array(2, dtype=np.int64),
        "alignment": np.array([1, 0, 3, 4], dtype=np.int32),
        "source_shape_sd": np.array([1, 2, 3, 4], dtype=np.int16),
        "target_shape_sd": np.array([2.0, 4.0, 8.0], dtype=np.float32),
        "source_app_sd": np.arange(1, 6, dtype=np.int64),
        "target_app_sd": np.array([1.0, 0.5], dtype=np.float32),
        "source_fingerprint": np.array("abc"),
        "target_fingerprint": np.array("def"),
    }
    t = M.Transfer.from_arrays(arrays)
    for name in ("R_shape", "R_app", "alignment", "source_shape_sd", "target_shape_sd"):
        v = getattr(t, name)
        assert v.dtype == np.float64, name
        np.testing.assert_array_equal(v, arrays[name].astype(np.float64))
    for name in ("source_app_sd", "target_app_sd"):
        assert getattr(t, name).dtype == np.float64
    assert t.shape_scale == 2.0 and isinstance(t.shape_scale, float)
    assert t.source_fingerprint == "abc" and t.target_fingerprint == "def"
    # sd units: scale * R * sd_source / sd_target, written out
    R = arrays["R_shape"].astype(np.float64)
    expect = 2.0 * R * np.array([1, 2, 3, 4.0])[None, :] / np.array([2.0, 4.0, 8.0])[:, None]
    np.testing.assert_allclose(t.shape_matrix, expect, rtol=1e-12)
    Ra = arrays["R_app"].astype(np.float64)
    np.testing.assert_allclose(
        t.app_matrix, Ra * np.arange(1, 6)[None, :] / np.array([1.0, 0.5])[:, None], rtol=1e-12
    )
    np.testing.assert_allclose(t.apply(np.ones(4), np.ones(5))[0], expect @ np.ones(4), rtol=1e-12)


# ---------------------------------------------------------------------------- pose gain
def test_the_pose_gain_inside_manipulate_frame(synthetic_model):
    """Gain 0 holds the head at the reference pose; gain 2 doubles each movement from it
    (log scale, angle, translation); without a reference, the median training pose."""
    m = synthetic_model
    ref = similarity_from_pose(1.2, 4.0, 150.0, 130.0)
    q = similarity_from_pose(1.5, 10.0, 170.0, 120.0)
    p, lam = np.zeros(m.n_shape_modes), np.zeros(m.n_appearance_modes)
    state = M.prepare(m, M.Manipulation(), reference=ref)
    out = M.manipulate_frame(m, p, lam, q, M.Manipulation(pose_gain=0.0), state)[2]
    np.testing.assert_allclose(out, ref, atol=1e-9)
    out = M.manipulate_frame(m, p, lam, q, M.Manipulation(pose_gain=2.0), state)[2]
    s, a = math.hypot(1 + out[0], out[1]), math.degrees(math.atan2(out[1], 1 + out[0]))
    assert s == pytest.approx(1.2 * (1.5 / 1.2) ** 2, rel=1e-9)
    assert a == pytest.approx(16.0, abs=1e-9)
    np.testing.assert_allclose(out[2:], [190.0, 110.0], atol=1e-9)
    # no reference given: the median of the model's training poses (of the log scale)
    state = M.prepare(m, M.Manipulation())
    out = M.manipulate_frame(m, p, lam, q, M.Manipulation(pose_gain=0.0), state)[2]
    P = m.training_poses
    scale = math.exp(np.median(np.log(np.hypot(1 + P[:, 0], P[:, 1]))))
    assert math.hypot(1 + out[0], out[1]) == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(out[2:], np.median(P[:, 2:], axis=0), atol=1e-9)


def test_a_copy_is_limited_before_the_gains(synthetic_model):
    """A copy's parameters are not a tracked face of the output model: clamped to
    +-limit_sd first, then the gain (5 sd at limit 3, gain 0.5: 1.5, not 2.5)."""
    m = synthetic_model
    s = M.Manipulation(appearance_gain=0.5, limit_sd=3.0, transfer_target="self")
    state = M.prepare(m, s, target_model=m)
    lam = np.zeros(m.n_appearance_modes)
    lam[:3] = [5.0, -4.0, 1.0]
    out = M.manipulate_frame(m, np.zeros(m.n_shape_modes), lam, Q_POSE, s, state)[1]
    np.testing.assert_allclose(out[:3], [1.5, -1.5, 0.5], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[3:], 0.0)


Q_POSE = similarity_from_pose(1.1, 2.0, 170.0, 140.0)


# ---------------------------------------------------------------------------- more details
def test_pose_gain_per_component_and_not_a_whole_number():
    """(scale, rotation, translation) gains apply to their own component; a gain of 0.5
    halves the rotation away from the reference (the angle is wrapped to +-180 first)."""
    ref = similarity_from_pose(1.0, 170.0, 0.0, 0.0)
    q = similarity_from_pose(2.0, -170.0, 10.0, -4.0)  # 20 degrees from ref, across 180

    def parts(v):
        return math.hypot(1 + v[0], v[1]), math.degrees(math.atan2(v[1], 1 + v[0])), v[2], v[3]

    s, a, tx, ty = parts(M.apply_pose_gain(q, ref, 0.5))
    assert s == pytest.approx(math.sqrt(2.0), rel=1e-12)
    assert a == pytest.approx(180.0, abs=1e-9) or a == pytest.approx(-180.0, abs=1e-9)
    assert (tx, ty) == pytest.approx((5.0, -2.0), abs=1e-12)
    s, a, tx, ty = parts(M.apply_pose_gain(q, ref, (0.0, 2.0, 1.0)))
    assert s == pytest.approx(1.0, rel=1e-12)
    assert a == pytest.approx(-150.0, abs=1e-9)  # 170 + 2 * 20, wrapped
    assert (tx, ty) == pytest.approx((10.0, -4.0), abs=1e-12)


def test_reference_pose_of_one_finite_pose_and_of_none():
    q = similarity_from_pose(1.3, 7.0, 3.0, 4.0)
    np.testing.assert_allclose(M.reference_pose(np.stack([q, np.full(4, np.nan)])), q, atol=1e-12)
    with pytest.raises(ValueError, match="no finite poses"):
        M.reference_pose(np.full((3, 4), np.nan))


def test_delay_of_one_frame_and_its_reset():
    d = M.Delay(1)
    assert [d.push(i, i) for i in range(4)] == [0, 0, 1, 2]
    d.reset()
    assert d.push(10, "a") == "a" and d.push(11, "b") == "a" and d.push(13, "c") == "b"
    with pytest.raises(ValueError, match="whole number of frames"):
        M.Delay(1.5)


def test_settings_replace_and_dict_form():
    m = M.Manipulation(shape_gain=1.5, shape_mode_gains=[2.0, 0.5])
    r = m.replace(appearance_gain=0.5)
    assert r.appearance_gain == 0.5 and r.shape_gain == 1.5 and m.appearance_gain == 1.0
    with pytest.raises(ValueError, match="no manipulation setting"):
        m.replace(shape_gian=2.0)
    d = m.to_dict()
    assert d["shape_mode_gains"] == [2.0, 0.5] and isinstance(d["shape_mode_gains"], list)
    with pytest.raises(ValueError, match="unknown manipulation settings"):
        M.Manipulation.from_dict({**d, "colour": 1})
    with pytest.raises(ValueError, match="d_cutoff"):
        M.Smoothing(1.0, 0.0, 0.0)


def test_the_pipeline_takes_its_reference_pose_again_after_a_reset(synthetic_model):
    m = synthetic_model
    p, lam = np.zeros(m.n_shape_modes), np.zeros(m.n_appearance_modes)
    q1 = similarity_from_pose(1.0, 0.0, 100.0, 100.0)
    q2 = similarity_from_pose(1.2, 5.0, 140.0, 90.0)
    pipe = M.ManipulationPipeline(m, M.Manipulation(pose_gain=0.0), fps=25.0)
    np.testing.assert_allclose(pipe.step(0, p, lam, q1).pose, q1, atol=1e-9)
    np.testing.assert_allclose(pipe.step(1, p, lam, q2).pose, q1, atol=1e-9)  # held at q1
    pipe.reset()
    np.testing.assert_allclose(pipe.step(2, p, lam, q2).pose, q2, atol=1e-9)
    # a reference given to the pipeline survives a reset
    pipe = M.ManipulationPipeline(m, M.Manipulation(pose_gain=0.0), fps=25.0, reference=q2)
    pipe.step(0, p, lam, q1)
    pipe.reset()
    np.testing.assert_allclose(pipe.step(1, p, lam, q1).pose, q2, atol=1e-9)
    with pytest.raises(ValueError, match="fps"):
        M.ManipulationPipeline(m, M.Manipulation(), fps=0.0)


def _one_euro_reference(xs, ts, min_cutoff, beta, d_cutoff):
    """Casiez et al.'s filter, written out again (a second implementation)."""
    out, x_hat, dx_hat = [], None, None
    for x, t, t_prev in zip(xs, ts, [None, *ts[:-1]]):
        x = np.asarray(x, dtype=np.float64)
        if x_hat is None:
            x_hat, dx_hat = x.copy(), np.zeros_like(x)
        else:
            dt = t - t_prev
            dx_hat = _alpha(d_cutoff, dt) * (x - x_hat) / dt + (1 - _alpha(d_cutoff, dt)) * dx_hat
            a = _alpha(min_cutoff + beta * np.abs(dx_hat), dt)
            x_hat = a * x + (1 - a) * x_hat
        out.append(x_hat.copy())
    return out


def test_the_pipeline_smooths_parameters_and_the_pose_in_face_units(synthetic_model):
    """Shape and appearance parameters are one-euro filtered as they are; the pose as
    (log scale, rotation, translation in face sizes), the face size being the first
    frame's (``exp(log scale) * model.face_size``): with beta > 0 the units matter."""
    m = synthetic_model
    fps, sm = 10.0, M.Smoothing(min_cutoff=0.7, beta=0.4, d_cutoff=1.5)
    rng = np.random.default_rng(3)
    n = 6
    P = rng.normal(0, 0.3, (n, m.n_shape_modes))
    L = rng.normal(0, 0.5, (n, m.n_appearance_modes))
    Q = [
        similarity_from_pose(1.5 + 0.1 * i, 3.0 * i, 100.0 + 9.0 * i, 80.0 - 5.0 * i)
        for i in range(n)
    ]
    pipe = M.ManipulationPipeline(m, M.Manipulation(smoothing=sm), fps=fps)
    out = [pipe.step(i, P[i], L[i], Q[i]) for i in range(n)]
    ts = [i / fps for i in range(n)]
    args = (sm.min_cutoff, sm.beta, sm.d_cutoff)
    exp_p = _one_euro_reference(P, ts, *args)
    exp_l = _one_euro_reference(L, ts, *args)

    def units(q):
        s, r = math.hypot(1 + q[0], q[1]), math.atan2(q[1], 1 + q[0])
        return np.array([math.log(s), r, q[2], q[3]])

    face = 1.5 * m.face_size  # the first frame's scale times the model's face size
    V = [units(q) / [1, 1, face, face] for q in Q]
    exp_v = _one_euro_reference(V, ts, *args)
    for o, ep, el, ev in zip(out, exp_p, exp_l, exp_v):
        np.testing.assert_allclose(o.shape_params, ep, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(o.appearance_params, el, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(units(o.pose) / [1, 1, face, face], ev, rtol=1e-9, atol=1e-12)


def test_pose_logs_of_faces_smaller_than_the_model_frame():
    """Scales below 1 (a face smaller in the image than in the model frame) have negative
    log scales: the reference and the pose gain must keep them."""
    q = similarity_from_pose(0.4, -20.0, 50.0, 60.0)
    v = M.pose_to_log(q)
    np.testing.assert_allclose(v, [math.log(0.4), math.radians(-20.0), 50.0, 60.0], atol=1e-12)
    np.testing.assert_allclose(M.pose_from_log(v), q, atol=1e-12)
    poses = np.stack([similarity_from_pose(s, 0.0, 0.0, 0.0) for s in (0.25, 0.5, 0.8)])
    ref = M.reference_pose(poses)
    assert math.hypot(1 + ref[0], ref[1]) == pytest.approx(0.5, rel=1e-12)
    out = M.apply_pose_gain(similarity_from_pose(0.25, 0.0, 0.0, 0.0), ref, 2.0)
    assert math.hypot(1 + out[0], out[1]) == pytest.approx(0.125, rel=1e-12)
