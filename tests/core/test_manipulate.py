"""Manipulation: gains, limits, copy, map, fold guard and temporal filters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from studio.core import manipulate as M
from studio.core.builder import build_aam
from studio.core.shape import similarity_from_pose
from studio.core.synthetic import SyntheticFace, face_layout, make_training_set
from studio.core.template import delaunay_template
from studio.errors import TemplateError
from tests.core.identities import (
    ROTATION_DEG,
    make_other_person_set,
    similarity_angle_scale,
    similarity_linear,
)


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def face():
    return SyntheticFace.create(0)


@pytest.fixture(scope="module")
def set_a(face):
    return make_training_set(20, seed=1, face=face)


@pytest.fixture(scope="module")
def model_a(face, set_a):
    images, shapes, _, _ = set_a
    return build_aam(images, shapes, face.template, shape_modes=5, fit_sizes=(32.0,))


@pytest.fixture(scope="module")
def set_b():
    """Another person (tests/core/identities.py): another mean shape and texture, filmed
    rotated by 15 degrees and at 0.85 times A's size."""
    return make_other_person_set(20, seed=2)


@pytest.fixture(scope="module")
def model_b(set_b):
    """Person B, a segmented appearance model."""
    images, shapes, _, face_b = set_b
    return build_aam(
        images, shapes, face_b.template, shape_modes=5, fit_sizes=(32.0,), segmented=True
    )


@pytest.fixture(scope="module")
def model_a_other_texture(face, set_a):
    """Another person's texture on exactly model A's training shapes: same base frame."""
    other = SyntheticFace.create(7)
    _, shapes, _, _ = set_a
    images = [other.render(s, (288, 360)) for s in shapes]
    return build_aam(images, shapes, face.template, shape_modes=5, fit_sizes=(32.0,))


@pytest.fixture(scope="module")
def test_frames(face):
    images, shapes, _, _ = make_training_set(8, seed=3, face=face)
    return images, shapes


def _in_model(model, shapes):
    """Shape params and poses of ``shapes`` under ``model``."""
    out = [model.shape.project(s) for s in shapes]
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


# ---------------------------------------------------------------------------- gains
def test_gains_scale_parameters_exactly():
    p = np.array([0.5, -1.25, 2.0, 0.125])
    assert np.array_equal(M.apply_gains(p, 2.0), 2.0 * p)
    assert np.array_equal(M.apply_gains(p, 0.0), np.zeros(4))
    out = M.apply_gains(p, 0.5, mode_gains=[2.0, 0.0], mode_offsets=[0.0, 0.0, 1.0])
    assert np.array_equal(out, np.array([0.5, 0.0, 2.0, 0.0625]))
    # gain vectors longer than the parameters are cut
    assert np.array_equal(M.apply_gains(p, 1.0, mode_gains=np.ones(10) * 3), 3 * p)


def test_segment_mode_gains(model_b):
    g = M.segment_mode_gains(model_b.appearance, {"mouth": 2.0})
    sl = model_b.appearance.mode_slices["mouth"]
    assert np.all(g[sl] == 2.0) and np.sum(g == 2.0) == sl.stop - sl.start
    assert np.all(np.delete(g, np.arange(sl.start, sl.stop)) == 1.0)
    with pytest.raises(ValueError, match="no appearance segment"):
        M.segment_mode_gains(model_b.appearance, {"ears": 2.0})


def test_pose_gain_about_reference():
    ref = similarity_from_pose(1.2, 5.0, 100.0, 80.0)
    q = similarity_from_pose(1.5, 12.0, 110.0, 70.0)
    assert np.allclose(M.apply_pose_gain(q, ref, 1.0), q, atol=0, rtol=0)
    assert np.allclose(M.apply_pose_gain(q, ref, 0.0), ref, atol=1e-12)
    out = M.pose_to_log(M.apply_pose_gain(q, ref, 2.0))
    r, x = M.pose_to_log(ref), M.pose_to_log(q)
    assert np.allclose(out, r + 2 * (x - r), atol=1e-12)
    # separate gains: hold scale and rotation, double translation
    out = M.pose_to_log(M.apply_pose_gain(q, ref, (0.0, 0.0, 2.0)))
    assert np.allclose(out, [r[0], r[1], *(r[2:] + 2 * (x[2:] - r[2:]))], atol=1e-12)


def test_reference_pose_is_the_median():
    poses = np.stack(
        [
            similarity_from_pose(s, a, t, -t)
            for s, a, t in [(1.0, -3, 10), (2.0, 1, 20), (4.0, 2, 30), (np.nan, 0, 0)]
        ]
    )
    ref = M.pose_to_log(M.reference_pose(poses))
    assert np.allclose(ref, [math.log(2.0), math.radians(1), 20, -20], atol=1e-12)


# ---------------------------------------------------------------------------- limits
def test_clamp_per_mode():
    p = np.array([-7.0, -3.0, 0.5, 3.0, 9.0])
    assert np.array_equal(M.clamp_params(p, 3.0), [-3.0, -3.0, 0.5, 3.0, 3.0])
    assert np.array_equal(M.limit_params(p, 2.0), [-2.0, -2.0, 0.5, 2.0, 2.0])


def test_chi2_radius():
    assert M.chi2_radius(1, 3.0) == 3.0
    # two degrees of freedom: the chi-square quantile is -2 ln(1 - P) in closed form
    prob = math.erf(3.0 / math.sqrt(2))
    assert math.isclose(M.chi2_radius(2, 3.0), math.sqrt(-2 * math.log(1 - prob)), rel_tol=1e-9)
    r = [M.chi2_radius(n, 3.0) for n in (1, 2, 5, 10, 50)]
    assert all(a < b for a, b in zip(r, r[1:]))
    assert 5.0 < M.chi2_radius(10, 3.0) < 5.4


def test_joint_limit():
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = rng.normal(0, 4, 10)
        out = M.limit_params(p, 3.0, True)
        assert np.all(np.abs(out) <= 3.0 + 1e-12)
        assert np.linalg.norm(out) <= M.chi2_radius(10, 3.0) + 1e-9
        out = M.limit_params(p, 3.0, 2.5)
        assert np.linalg.norm(out) <= 2.5 + 1e-12
        # a vector inside both limits is untouched
        small = p / np.abs(p).max() * 0.5
        assert np.array_equal(M.limit_params(small, 3.0, True), small)
    # scaled back onto the sphere, direction kept
    p = np.array([3.0, 4.0])
    assert np.allclose(M.limit_joint(p, 2.5), [1.5, 2.0])


# ---------------------------------------------------------------------------- fold guard
def test_fold_guard_unfolds_crossed_lips(model_a):
    shape = model_a.shape
    guard = M.FoldGuard.for_model(shape, model_a.template)
    assert not guard.is_folded(shape.mean)
    # the model's direction that lifts the inner lower lip (a closing mouth), driven on
    # until the lower lip has passed above the upper one
    d = np.zeros_like(shape.mean)
    d[[65, 66, 67], 1] = -1.0
    direction = (d.reshape(-1) @ shape.components.T) / shape.sd
    scale = next(
        c
        for c in np.arange(0.5, 200, 0.5)
        if guard.lips_crossed(shape.instance(c * direction)).any()
    )
    p = 1.5 * scale * direction
    assert guard.lips_crossed(shape.instance(p)).any()
    out, t = M.unfold_shape_params(shape, p, guard)
    assert 0.0 < t < 1.0
    assert np.allclose(out, t * p)
    assert not guard.is_folded(shape.instance(out))
    assert guard.is_folded(shape.instance((t + 2.0**-19) * p))


def test_fold_guard_unfolds_flipped_triangles(model_a):
    from studio.core.render_cpu import folded_triangles

    shape = model_a.shape
    guard = M.FoldGuard.for_model(shape, model_a.template)
    # a huge multiple of every mode flips triangles somewhere
    p = np.full(shape.n_modes, 12.0)
    assert guard.folded_triangles(shape.instance(p)).any()
    # the renderer's definition of a folded triangle, on the triangles the guard checks
    for x in (p, -p, 0.3 * p):
        pts = shape.instance(x)
        expect = folded_triangles(pts, model_a.template.triangles, shape.mean) & guard.checked
        assert np.array_equal(guard.folded_triangles(pts), expect)
    out, t = M.unfold_shape_params(shape, p, guard)
    assert t < 1.0 and not guard.is_folded(shape.instance(out))
    # a shape that is already fine is returned as is
    ok = 0.1 * p
    assert not guard.is_folded(shape.instance(ok))
    same, t1 = M.unfold_shape_params(shape, ok, guard)
    assert t1 == 1.0 and np.array_equal(same, ok)
    # tolerated folds (those of the tracked face) do not trigger the guard
    allowed = guard.problems(shape.instance(p))
    same, t2 = M.unfold_shape_params(shape, p, guard, allowed)
    assert t2 == 1.0


# ---------------------------------------------------------------------------- copy
def test_two_identities_really_differ(model_a, model_b):
    """The copy/map fixtures: B's model frame is rotated by about ROTATION_DEG from A's,
    and B's mean is not a similarity of A's (another mean shape)."""
    deg, _ = similarity_angle_scale(model_a.shape.mean, model_b.shape.mean)
    assert abs(deg - ROTATION_DEG) < 3.0
    lin = similarity_linear(model_a.shape.mean, model_b.shape.mean)
    a = model_a.shape.mean - model_a.shape.mean.mean(0)
    b = model_b.shape.mean - model_b.shape.mean.mean(0)
    assert np.abs(a @ lin.T - b).max() > 0.03 * model_b.face_size


def test_copy_is_mean_substitution_of_shape(model_a, model_b):
    """eq. 6 across a rotation of the model frame: the source's deviation, rotated and
    scaled into the target's frame (a closed-form Procrustes of the two means, not the
    code's), added to the target's mean."""
    c = M.copy_model(model_a, model_b)
    lin = similarity_linear(model_a.shape.mean, model_b.shape.mean)
    rng = np.random.default_rng(1)
    for _ in range(5):
        p = rng.normal(0, 1, model_a.n_shape_modes)
        expect = model_b.shape.mean + (model_a.shape_instance(p) - model_a.shape.mean) @ lin.T
        assert np.allclose(c.shape_instance(p), expect, atol=1e-8)
    # zero parameters give the target's mean face (shape and appearance)
    assert np.array_equal(c.shape_instance(np.zeros(5)), model_b.shape.mean)
    assert np.allclose(c.appearance.mean, model_b.appearance.mean, atol=1e-12)


def test_copy_is_mean_substitution_of_appearance(model_a, model_a_other_texture):
    tgt = model_a_other_texture
    assert tgt.base.shape == model_a.base.shape
    c = M.copy_model(model_a, tgt)
    rng = np.random.default_rng(2)
    for _ in range(5):
        lam = rng.normal(0, 1, model_a.n_appearance_modes)
        expect = tgt.appearance.mean + (model_a.appearance.instance(lam) - model_a.appearance.mean)
        assert np.allclose(c.appearance.instance(lam), expect, atol=1e-12)


def test_copy_across_base_frames_resamples_the_deviation(model_a, model_b):
    """Copy A's appearance deviation onto B (other base frame): the copied deviation at
    B's pixels is A's deviation at the same place on the face."""
    c = M.copy_model(model_a, model_b)
    lam = np.zeros(model_a.n_appearance_modes)
    lam[0] = 2.0
    dev_copy = c.appearance.instance(lam) - model_b.appearance.mean  # (m_b, 3)
    dev_a = model_a.appearance.instance(lam) - model_a.appearance.mean
    # B's pixels mapped into A's base frame, nearest A pixel, interior pixels only
    xy = np.einsum(
        "mk,mkd->md",
        model_b.base.bary,
        model_a.base.base_points[model_b.base.triangles[model_b.base.tri_index]],
    )
    img = model_a.base.to_image(dev_a)
    inside = model_a.base.mask
    r, col = np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int)
    ok = np.array(
        [inside[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2].all() for y, x in zip(r, col)]
    )
    assert ok.mean() > 0.8
    err = np.abs(dev_copy[ok] - img[r[ok], col[ok]])
    scale = np.abs(dev_a).max()
    assert np.median(err) < 0.1 * scale


# ---------------------------------------------------------------------------- map
def test_map_to_itself_is_identity(model_a, model_b):
    for m in (model_a, model_b):
        t = M.build_transfer(m, m)
        assert np.allclose(t.shape_matrix, np.eye(m.n_shape_modes), atol=1e-12)
        assert np.allclose(t.app_matrix, np.eye(m.n_appearance_modes), atol=1e-12)
        assert np.allclose(t.alignment, 0.0, atol=1e-12)
        rng = np.random.default_rng(3)
        p, lam = rng.normal(0, 1, m.n_shape_modes), rng.normal(0, 1, m.n_appearance_modes)
        p2, lam2 = M.apply_transfer(t, p, lam)
        assert np.allclose(p2, p, atol=1e-12) and np.allclose(lam2, lam, atol=1e-12)


def test_map_is_the_projection_of_the_aligned_deviation(model_a, model_b, test_frames):
    """eq. 7 between two people whose model frames differ by ~15 degrees: the mapped
    parameters are the target basis' least-squares coefficients of the source's deviation
    rotated into the target's frame. Expected values from an independent closed form
    (complex Procrustes of the two means, the target's orthonormal modes); a map that does
    not align the source basis is off by ~4% and fails."""
    t = M.build_transfer(model_a, model_b)
    assert t.source_fingerprint == M.model_fingerprint(model_a)
    assert t.target_fingerprint == M.model_fingerprint(model_b)
    lin = similarity_linear(model_a.shape.mean, model_b.shape.mean)
    _, shapes = test_frames
    P, _ = _in_model(model_a, shapes)
    T = model_b.shape.components  # (k_b, 2n), orthonormal rows
    for p in P:
        pt, _ = t.apply(p, np.zeros(model_a.n_appearance_modes))
        dev = (model_a.shape.instance(p) - model_a.shape.mean) @ lin.T
        expect = (T @ dev.reshape(-1)) / model_b.shape.sd
        np.testing.assert_allclose(pt, expect, rtol=1e-7, atol=1e-9)


def test_map_reproduces_the_source_movement_in_the_image(model_a, model_b, test_frames):
    """The mapped face in the image: B's mean where A's face was, plus A's movement as far
    as B's modes express it (B's modes are B's own expressions of the same displacement
    fields: most of the movement, not all)."""
    t = M.build_transfer(model_a, model_b)
    lin = similarity_linear(model_a.shape.mean, model_b.shape.mean)
    _, shapes = test_frames
    P, Q = _in_model(model_a, shapes)
    rel = []
    for p, q in zip(P, Q):
        pt, _ = t.apply(p, np.zeros(model_a.n_appearance_modes))
        dev_a = (model_a.shape.instance(p) - model_a.shape.mean) @ lin.T
        dev_b = model_b.shape.instance(pt) - model_b.shape.mean
        rel.append(np.linalg.norm(dev_b - dev_a) / np.linalg.norm(dev_a))
        # the target's mean lands on the source face: centroid and size as the source's
        img = model_b.shape_instance(np.zeros_like(pt), t.pose_to_target(q))
        src = model_a.shape_instance(np.zeros_like(p), q)
        face_px = math.exp(M.pose_to_log(q)[0]) * model_a.face_size
        assert np.abs(img.mean(0) - src.mean(0)).max() < 0.01 * face_px
        deg, scale = similarity_angle_scale(src, img)
        assert abs(deg) < 0.5 and abs(scale - 1.0) < 0.01
    assert np.median(rel) < 0.05 and max(rel) < 0.1


def test_map_appearance_is_projection_of_the_copied_deviation(model_a, model_a_other_texture):
    """Same base frame: eq. 7 for appearance is the target's projection of the source's
    deviation added to the target's mean."""
    tgt = model_a_other_texture
    t = M.build_transfer(model_a, tgt)
    rng = np.random.default_rng(4)
    lam = rng.normal(0, 1, model_a.n_appearance_modes)
    dev = model_a.appearance.instance(lam) - model_a.appearance.mean
    expect = tgt.appearance.project(tgt.appearance.mean + dev)
    assert np.allclose(t.apply(np.zeros(5), lam)[1], expect, atol=1e-9)


def test_transfer_round_trips_through_arrays(model_a, model_b):
    t = M.build_transfer(model_a, model_b)
    u = M.Transfer.from_arrays(t.to_arrays())
    assert np.array_equal(u.shape_matrix, t.shape_matrix)
    assert np.array_equal(u.app_matrix, t.app_matrix)
    assert u.matches(model_a, model_b) and not u.matches(model_b, model_a)


def test_mapped_parameters_stay_within_target_limits(model_a, model_b):
    rng = np.random.default_rng(5)
    tr = M.build_transfer(model_a, model_b)
    for i in range(60):
        settings = M.Manipulation(
            shape_gain=float(rng.uniform(0, 4)),
            appearance_gain=float(rng.uniform(0, 4)),
            shape_mode_offsets=rng.normal(0, 3, 3),
            limit_sd=float(rng.uniform(0.5, 3.5)),
            joint_limit=bool(i % 2),
            transfer_target="B",
            transfer_mode="map",
        )
        state = M.prepare(model_a, settings, model_b, transfer=tr)
        assert state.transfer is tr
        p = rng.normal(0, 1, model_a.n_shape_modes) * rng.uniform(0, 8)
        lam = rng.normal(0, 1, model_a.n_appearance_modes) * rng.uniform(0, 8)
        q = similarity_from_pose(1.2, 3.0, 180.0, 140.0)
        p2, lam2, _ = M.manipulate_frame(model_a, p, lam, q, settings, state)
        assert p2.shape == (model_b.n_shape_modes,)
        assert lam2.shape == (model_b.n_appearance_modes,)
        k = settings.limit_sd
        # after the gains: +-k joined with its image under the gain (gain_limits)
        for v, g, ref in (
            (p2, settings.shape_gain, state.shape_reference),
            (lam2, settings.appearance_gain, None),
        ):
            lo, hi = M.gain_limits(k, g, None, len(v), ref)
            assert np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12)
            if settings.joint_limit:
                assert np.linalg.norm(v) <= M.chi2_radius(len(v), k) * max(1.0, g) + 1e-9
        assert not state.guard.is_folded(
            model_b.shape.instance(p2), state.source_guard.problems(model_a.shape.instance(p))
        )


def test_different_templates_raise(face, set_a, model_a):
    images, shapes, _, _ = set_a
    other = delaunay_template(face_layout(), name="other")
    assert other.fingerprint() != model_a.template.fingerprint()
    m = build_aam(images, shapes, other, shape_modes=3, appearance_modes=3, fit_sizes=(32.0,))
    with pytest.raises(TemplateError, match="different templates"):
        M.build_transfer(model_a, m)
    with pytest.raises(TemplateError, match="different templates"):
        M.copy_model(m, model_a)


# ---------------------------------------------------------------------------- temporal
def test_one_euro_reduces_jitter_and_follows_a_step():
    rng = np.random.default_rng(6)
    fps = 25.0
    noise = rng.normal(0, 0.2, (200, 3))
    x = 1.0 + noise
    y = M.one_euro(x, fps, min_cutoff=1.0, beta=0.0)
    # an EMA with alpha = 0.2 (1 Hz at 25 fps) keeps sqrt(0.2 / 1.8) = 1/3 of white noise
    assert y[50:].std(0).max() < 0.5 * noise[50:].std(0).min()
    assert np.abs(y[50:].mean(0) - 1.0).max() < 0.05
    step = np.where(np.arange(100)[:, None] < 50, 0.0, 5.0) * np.ones((1, 2))
    y = M.one_euro(step, fps, min_cutoff=1.0, beta=1.0)
    assert np.all(y[:50] == 0.0)
    assert np.all(np.abs(y[60:] - 5.0) < 0.05 * 5.0)
    assert np.all(np.diff(y[:, 0]) >= 0)  # no overshoot in a first-order filter


def test_delay_shifts_exactly():
    d = M.Delay(3)
    out = [d.push(i, i * 10) for i in range(10)]
    assert out == [0, 0, 0, 0, 10, 20, 30, 40, 50, 60]
    d0 = M.Delay(0)
    assert [d0.push(i, i) for i in range(4)] == [0, 1, 2, 3]
    # skipped frames: the latest earlier frame is served
    d = M.Delay(2)
    got = [d.push(i, i) for i in (0, 1, 2, 5, 6, 7)]
    assert got == [0, 0, 0, 2, 2, 5]
    with pytest.raises(ValueError):
        M.Delay(-1)


def test_ramp_endpoints_exact():
    r = M.Ramp(from_gain=0.25, to_gain=1.75, duration_s=2.0, start_s=1.0)
    assert r.value(0.0) == 0.25 and r.value(1.0) == 0.25
    assert r.value(3.0) == 1.75 and r.value(10.0) == 1.75
    assert math.isclose(r.value(2.0), 1.0, rel_tol=1e-12)
    v = [r.value(t) for t in np.linspace(1.0, 3.0, 41)]
    assert all(a <= b for a, b in zip(v, v[1:]))
    assert M.Ramp(0.0, 1.0, 0.0, 2.0).value(2.0) == 0.0
    assert M.Ramp(0.0, 1.0, 0.0, 2.0).value(2.0 + 1e-9) == 1.0


# ---------------------------------------------------------------------------- composition
def test_settings_round_trip_and_document_compatibility():
    m = M.Manipulation(
        shape_gain=1.5,
        shape_mode_gains=[1.0, 0.5],
        smoothing=(2.0, 0.1),
        ramp={"from_gain": 0.0, "to_gain": 1.0, "duration_s": 1.0},
        transfer_target="B",
        transfer_mode="map",
        joint_limit=True,
        delay_frames=2,
    )
    assert M.Manipulation.from_dict(m.to_dict()) == m
    with pytest.raises(ValueError):
        M.Manipulation.from_dict({"shape_gian": 1.0})
    with pytest.raises(ValueError):
        M.Manipulation(transfer_mode="clone")
    doc = pytest.importorskip("studio.document.document")
    d = doc.Manipulation(shape_gain=2.0, appearance_mode_offsets=np.array([0.5]), delay_frames=1)
    c = M.Manipulation.coerce(d)
    assert c.shape_gain == 2.0 and c.delay_frames == 1
    assert np.array_equal(c.appearance_mode_offsets, [0.5])


def test_manipulate_frame_identity_and_gains(model_a, set_a):
    _, shapes, _, _ = set_a
    P, Q = _in_model(model_a, shapes)
    lam = model_a.training_appearance_params
    state = M.prepare(model_a, M.Manipulation())
    for p, lm, q in zip(P, lam, Q):
        out = M.manipulate_frame(model_a, p, lm, q, M.Manipulation(), state)
        # inside the limits and as tracked: untouched, even where the tracked mesh folds
        if np.all(np.abs(p) <= 3) and np.all(np.abs(lm) <= 3):
            assert np.array_equal(out[0], p) and np.array_equal(out[1], lm)
        assert np.array_equal(out[2], q)
    # the paper's eq. 4 (about the mean; the default scales the shape about the neutral
    # face, tests/core/test_gain_fidelity.py)
    s = M.Manipulation(shape_gain=0.5, appearance_gain=0.25, gain_reference="mean")
    p, lm, q = P[2], lam[2], Q[2]
    out = M.manipulate_frame(model_a, p, lm, q, s, state)
    assert np.array_equal(out[0], 0.5 * p) and np.array_equal(out[1], 0.25 * lm)


def test_pipeline_delay_ramp_and_transfer(model_a, model_b, set_a):
    _, shapes, _, _ = set_a
    P, Q = _in_model(model_a, shapes)
    lam = model_a.training_appearance_params
    base = M.ManipulationPipeline(model_a, M.Manipulation(shape_gain=0.5), fps=10)
    delayed = M.ManipulationPipeline(
        model_a, M.Manipulation(shape_gain=0.5, delay_frames=2), fps=10
    )
    a = [base.step(i, P[i], lam[i], Q[i]) for i in range(10)]
    b = [delayed.step(i, P[i], lam[i], Q[i]) for i in range(10)]
    for i in range(10):
        assert np.array_equal(b[i].shape_params, a[max(0, i - 2)].shape_params)
        assert np.array_equal(b[i].pose, a[i].pose)  # the head is not delayed
    ramp = M.ManipulationPipeline(model_a, M.Manipulation(ramp=M.Ramp(0.0, 1.0, 0.5, 0.2)), fps=10)
    r = [ramp.step(i, P[i] * 0.1, lam[i] * 0.1, Q[i]) for i in range(10)]
    # ramp at 0: the shape is the neutral face (the gain's reference), the appearance the mean
    n = M.neutral_shape_params(model_a.shape, model_a.template)
    assert np.allclose(r[0].shape_params, n, rtol=0, atol=1e-12)
    assert np.allclose(r[2].shape_params, n, rtol=0, atol=1e-12)
    assert np.allclose(r[8].shape_params, P[8] * 0.1, atol=0)
    # copy and map output the target frame's pose: the target face sits where the source was
    for mode in ("copy", "map"):
        pipe = M.ManipulationPipeline(
            model_a, M.Manipulation(transfer_target="B", transfer_mode=mode), model_b, fps=10
        )
        out = pipe.step(0, P[0], lam[0], Q[0])
        img = pipe.output_model.shape_instance(out.shape_params, out.pose)
        face_px = math.exp(M.pose_to_log(Q[0])[0]) * model_a.face_size
        # another person's face: where the source's was, at its size and angle
        assert np.abs(img.mean(0) - shapes[0].mean(0)).max() < 0.02 * face_px
        deg, scale = similarity_angle_scale(shapes[0], img)
        assert abs(deg) < 2.0 and abs(scale - 1.0) < 0.05
    with pytest.raises(ValueError, match="no target model"):
        M.ManipulationPipeline(model_a, M.Manipulation(transfer_target="B"))


def test_pipeline_smoothing_runs_on_params_and_pose(model_a, set_a):
    _, shapes, _, _ = set_a
    P, Q = _in_model(model_a, shapes)
    lam = model_a.training_appearance_params
    pipe = M.ManipulationPipeline(model_a, M.Manipulation(smoothing=M.Smoothing(0.5, 0.0)), fps=25)
    out = [pipe.step(i, P[i], lam[i], Q[i]) for i in range(len(P))]
    sm = np.stack([o.shape_params for o in out])
    assert sm[1:].std(0).max() < P[1:].std(0).min()
    assert np.array_equal(out[0].shape_params, P[0])
