"""The fitter's bookkeeping, checked exactly on a tiny model (issue 12: the mutation run
of core/fitter.py).

Expected values come from outside the fitter: the shape model's own projection
(:meth:`ShapeModel.project` / ``instance``), the base frame's warp
(:meth:`BaseFrame.warp`), float64 least squares and QR for the projected-out residual,
brute-force barycentric evaluation of the piecewise-affine warp for the composition, and
the crop rule of :func:`_face_crop`'s docstring written out with ``np.pad``. A fit with
zero iterations must return the model's projection of its start, with the residual,
contrast and appearance parameters of the image warped there: that pins the coordinate
bookkeeping of every level (crop origin, level scale, pixel centres, pose) without
relying on a fit's accuracy.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from studio.core import fitter as F
from studio.core.builder import build_aam
from studio.core.model import level_image, scale_points, to_grey
from studio.core.synthetic import make_training_set
from studio.core.template import face_size
from studio.core.warp import barycentric


@pytest.fixture(scope="module")
def tiny():
    images, shapes, _, face = make_training_set(12, seed=0, image_shape=(64, 64))
    model = build_aam(
        images, shapes, face.template, base_size=32.0, fit_sizes=(12.0, 20.0), fit_variance=0.9
    )
    return model, face


# The one-pass textbook path: newer fitters add a second start and a linearisation about
# the start's appearance (options ``restart`` and ``linearise``, tested where they were
# added); these tests pin the per-level bookkeeping, which both paths share.
_OPTIONS = inspect.signature(F.ProjectOutFitter).parameters
ONE_PASS = {k: v for k, v in {"restart": False, "linearise": "mean"}.items() if k in _OPTIONS}


def _in_model_shape(model, rng, size, centre, sd=1.0):
    sp = rng.normal(0, sd, model.n_shape_modes)
    m = model.shape.instance(sp)
    s0 = face_size(m)
    a = size / s0 * np.cos(np.radians(rng.normal(0, 5)))
    b = size / s0 * np.sin(np.radians(rng.normal(0, 5)))
    c = m.mean(0)
    R = np.array([[a, -b], [b, a]])
    return (m - c) @ R.T + np.asarray(centre)


def _crop(image, pts):
    """The documented crop: a square of side ceil(largest extent + fs / 2 + 8) centred on
    the bounding box, floor-aligned, zero beyond the image; grey float32."""
    fs = face_size(pts)
    lo, hi = pts.min(0), pts.max(0)
    side = math.ceil(float((hi - lo).max()) + 0.5 * fs + 8.0)
    x0, y0 = (int(math.floor(v)) for v in ((lo + hi) / 2 - side / 2))
    grey = to_grey(image)
    h, w = grey.shape
    pad = side + 2
    big = np.pad(grey, pad)
    sub = big[y0 + pad : y0 + pad + side, x0 + pad : x0 + pad + side]
    return sub, np.array([x0, y0], float)


def _projected_out(model, level_index, err):
    """RMS of err with [appearance modes, A0, 1] projected out (float64 QR)."""
    app = model.fit_levels[level_index].appearance
    A0 = app.mean.reshape(-1)
    B = np.concatenate([app.basis(), A0[None], np.ones((1, len(A0)))])
    Qm, _ = np.linalg.qr(B.T)
    e = err - Qm @ (Qm.T @ err)
    return float(np.sqrt(np.mean(e**2)))


# ------------------------------------------------------------------ zero iterations
@pytest.mark.parametrize(
    "image_size, face, centre",
    [
        (64, 24.0, (32.0, 32.0)),  # no resize at the fine level
        (128, 60.0, (60.0, 66.0)),  # both levels shrink the crop (f < 0.75)
        (64, 24.0, (12.0, 52.0)),  # near the corner: the crop is padded with zeros
    ],
)
def test_a_fit_without_iterations_is_the_projection_of_its_start(tiny, image_size, face, centre):
    model, synth = tiny
    rng = np.random.default_rng(int(face + centre[0]))
    truth = _in_model_shape(model, rng, face, centre)
    img = synth.render(truth, (image_size, image_size), background=70)
    start = truth + rng.normal(0, 0.7, truth.shape)
    fitter = F.ProjectOutFitter(model)
    r = fitter.fit(img, start, n_iterations=(0, 0))
    sp, q = model.shape.project(start)
    want = model.shape.instance(sp, q)
    np.testing.assert_allclose(r.points, want, atol=1e-6)
    np.testing.assert_allclose(r.shape_params, sp, atol=1e-6)
    np.testing.assert_allclose(model.shape_instance(r.shape_params, r.pose), r.points, atol=1e-6)
    assert r.iterations == 0 and not r.converged
    assert len(r.levels) == 2 and math.isnan(r.levels[0].residual)
    assert r.levels[0].iterations == 0 and not r.levels[0].converged
    assert r.levels[0].face_size == 12.0 and r.levels[1].face_size == 20.0
    assert r.levels[1].iterations == 0 and r.levels[1].update_px == 0.0
    # the residual, contrast and appearance of the image warped at the returned shape
    crop, origin = _crop(img, start)
    lv = model.fit_levels[1]
    small, f = level_image(crop, face_size(start - origin), lv.face_size)
    assert (f == 1.0) == (image_size == 64)
    warped = lv.base.warp(small, scale_points(r.points - origin, f)).astype(np.float64)
    A0 = lv.appearance.mean.reshape(-1)
    want_res = _projected_out(model, 1, warped - A0)
    assert r.residual == pytest.approx(want_res, rel=2e-3)
    assert r.levels[1].residual == r.residual
    assert r.relative_residual == pytest.approx(want_res / warped.std(), rel=2e-3)
    np.testing.assert_allclose(
        r.appearance_params, lv.appearance.project(warped), rtol=2e-3, atol=2e-3
    )


def test_a_coarse_level_hands_its_shape_to_the_next(tiny, monkeypatch):
    """One iteration at the coarse level, none at the fine: the result is the projection
    of the coarse level's shape mapped back to the image (x = (x_l + 0.5) / f - 0.5)."""
    model, synth = tiny
    rng = np.random.default_rng(3)
    truth = _in_model_shape(model, rng, 60.0, (64.0, 64.0))
    img = synth.render(truth, (128, 128), background=70)
    start = truth + [2.0, -1.5]
    fitter = F.ProjectOutFitter(model, **ONE_PASS)
    calls = []
    for lv in fitter.levels:
        run = lv.run

        def spy(small, pl, n_it, tol, n_pose, bt, _run=run, _lv=lv):
            out = _run(small, pl, n_it, tol, n_pose, bt)
            calls.append(
                (_lv.face_size, np.array(pl), out[0].copy(), out[3], n_it, tol, n_pose, bt)
            )
            return out

        monkeypatch.setattr(lv, "run", spy)
    r = fitter.fit(img, start, n_iterations=(1, 0))
    (c0, c1) = calls
    crop, origin = _crop(img, start)
    f0 = c0[0] / face_size(start)
    np.testing.assert_allclose(c0[1], (start - origin + 0.5) * f0 - 0.5, atol=1e-9)
    back = (c0[2] + 0.5) / f0 - 0.5 + origin
    sp, q = model.shape.project(back)
    np.testing.assert_allclose(r.points, model.shape.instance(sp, q), atol=1e-6)
    f1 = c1[0] / face_size(back - origin)
    np.testing.assert_allclose(c1[1], (back - origin + 0.5) * f1 - 0.5, atol=1e-9)
    assert r.iterations == 1 == c0[3].iterations
    # the coarse level's update is reported in image pixels
    assert r.levels[0].update_px == pytest.approx(c0[3].update_px, rel=1e-12)
    assert c0[3].update_px > 0
    rms_level = float(np.sqrt(((c0[2] - c0[1]) ** 2).sum(1).mean()))
    assert r.levels[0].update_px == pytest.approx(rms_level / f0, rel=1e-6)


def test_schedule_tolerance_and_pose_iterations_reach_the_levels(tiny, monkeypatch):
    model, synth = tiny
    rng = np.random.default_rng(4)
    truth = _in_model_shape(model, rng, 30.0, (32.0, 32.0))
    img = synth.render(truth, (64, 64), background=70)
    fitter = F.ProjectOutFitter(
        model, n_iterations=(3, 4), tol=0.02, pose_iterations=2, backtrack=1, **ONE_PASS
    )
    calls = []
    for lv in fitter.levels:
        run = lv.run

        def spy(small, pl, n_it, tol, n_pose, bt, _run=run):
            calls.append((n_it, tol, n_pose, bt))
            return _run(small, pl, n_it, tol, n_pose, bt)

        monkeypatch.setattr(lv, "run", spy)
    r = fitter.fit(img, truth)
    assert calls == [(3, 0.02, 2, 1), (4, 0.02, 0, 1)]
    assert r.iterations == sum(lv.iterations for lv in r.levels)
    assert r.converged == r.levels[-1].converged
    calls.clear()
    fitter.fit(img, truth, n_iterations=(0, 5), tol=0.5, pose_iterations=1)
    assert calls == [(5, 0.5, 1, 1)]  # the pose iterations go to the first level that runs
    calls.clear()
    fitter.fit(img, truth, n_iterations=0)
    assert calls == [(0, 0.02, 2, 1)]
    calls.clear()
    fitter.fit(img, truth, n_iterations=7, pose_iterations=0)
    assert calls == [(7, 0.02, 0, 1), (7, 0.02, 0, 1)]


def test_a_start_off_the_image_fails_without_fitting(tiny):
    model, synth = tiny
    img = np.full((64, 64), 100, np.uint8)
    fitter = F.ProjectOutFitter(model)
    rng = np.random.default_rng(5)
    away = _in_model_shape(model, rng, 30.0, (200.0, 32.0))
    r = fitter.fit(img, away)
    np.testing.assert_array_equal(r.points, away)
    assert r.points is not away
    sp, q = model.shape.project(away)
    np.testing.assert_allclose(r.shape_params, sp)
    np.testing.assert_allclose(r.pose, q)
    assert r.iterations == 0 and r.residual == math.inf and r.relative_residual == math.inf
    assert not r.converged and r.levels == [] and len(r.appearance_params) == 0
    nan = away.copy()
    nan[0, 0] = np.nan
    assert fitter.fit(img, nan).residual == math.inf
    with pytest.raises(ValueError, match=r"initial_points must be \(68, 2\), got \(67, 2\)"):
        fitter.fit(img, away[:67])


# ------------------------------------------------------------------ the crop
@pytest.mark.parametrize(
    "centre, size",
    [((40.0, 30.0), 24.0), ((6.0, 8.0), 20.0), ((75.0, 55.0), 22.0), ((40.0, 30.0), 9.3)],
)
def test_face_crop_is_the_documented_square(tiny, centre, size):
    model, _ = tiny
    rng = np.random.default_rng(6)
    pts = _in_model_shape(model, rng, size, centre)
    yy, xx = np.mgrid[:60, :80]
    grey8 = ((7 * xx + 13 * yy) % 251).astype(np.uint8)
    rgb = np.stack([grey8, np.roll(grey8, 3, 1), np.roll(grey8, 5, 0)], -1)
    for img in (grey8, rgb, grey8.astype(np.float32) / 255.0):
        crop, origin = F._face_crop(img, pts)
        want, want_origin = _crop(img, pts)
        assert crop.dtype == np.float32 and crop.shape == want.shape
        assert crop.shape[0] == crop.shape[1]
        np.testing.assert_array_equal(origin, want_origin)
        np.testing.assert_allclose(crop, want, atol=1e-7)


def test_face_crop_refuses_what_it_cannot_crop(tiny):
    model, _ = tiny
    img = np.zeros((60, 80), np.uint8)
    rng = np.random.default_rng(7)
    pts = _in_model_shape(model, rng, 20.0, (40.0, 30.0))
    for bad in (np.full_like(pts, 10.0), pts + [500.0, 0.0], pts - [0.0, 500.0]):
        crop, origin = F._face_crop(img, bad)
        assert crop is None and np.array_equal(origin, [0.0, 0.0])
    inf = pts.copy()
    inf[2, 1] = np.inf
    assert F._face_crop(img, inf)[0] is None


# ------------------------------------------------------------------ residual, contrast
def test_residual_contrast_and_appearance_of_an_error_image(tiny):
    model, _ = tiny
    fitter = F.ProjectOutFitter(model)
    rng = np.random.default_rng(8)
    for i, lv in enumerate(fitter.levels):
        app = model.fit_levels[i].appearance
        A0 = app.mean.reshape(-1)
        m = len(A0)
        err = rng.normal(0, 0.1, m).astype(np.float32)
        assert lv.residual(err) == pytest.approx(
            _projected_out(model, i, err.astype(np.float64)), rel=1e-4
        )
        w = err.astype(np.float64) + A0
        assert lv.contrast(err) == pytest.approx(w.std(), rel=1e-5)
        np.testing.assert_allclose(lv.appearance_params(err), app.project(w), rtol=1e-4, atol=1e-4)
        # an error inside the appearance subspace leaves nothing
        inside = (0.3 * app.basis()[0] + 0.2 * A0 + 0.05).astype(np.float32)
        assert lv.residual(inside) < 1e-4
        assert lv.contrast(np.zeros(m, np.float32) - lv.A0 + 0.5) == pytest.approx(0.0, abs=1e-6)


def test_training_figures_from_the_appearance_models_variance(tiny):
    """train_rms: the per-pixel RMS the appearance modes leave out of the training data
    (population variance); train_relative: over the training data's own contrast."""
    model, _ = tiny
    fitter = F.ProjectOutFitter(model)
    n = len(model.training_shape_params)
    for i, (lv, stats) in enumerate(zip(fitter.levels, fitter.residual_stats)):
        app = model.fit_levels[i].appearance
        (seg,) = app.segments
        m = app.base.n_pixels
        left = seg.pca.total_variance - seg.pca.variances.sum()
        want = math.sqrt(left * (n - 1) / n / m)
        assert lv.train_rms == pytest.approx(want, rel=1e-12) and want > 0
        contrast = math.sqrt(np.var(app.mean) + seg.pca.total_variance * (n - 1) / n / m)
        assert lv.train_relative == pytest.approx(want / contrast, rel=1e-9)
        assert stats == {
            "face_size": lv.face_size,
            "train_rms": lv.train_rms,
            "train_relative": lv.train_relative,
        }


# ------------------------------------------------------------------ the level's precomputation
def test_level_precomputation_identities(tiny):
    model, _ = tiny
    fitter = F.ProjectOutFitter(model)
    for i, lv in enumerate(fitter.levels):
        k, n = model.n_shape_modes, model.shape.n_points
        assert lv.k == k and lv.n_params == 4 + k and lv.basis.shape == (4 + k, n, 2)
        B = lv.basis.reshape(4 + k, -1)
        np.testing.assert_allclose(B @ B.T, np.eye(4 + k), atol=1e-10)
        np.testing.assert_allclose(B[:4], model.shape.similarity_basis(), atol=1e-12)
        np.testing.assert_allclose(B[4:], model.shape.components, atol=1e-12)
        np.testing.assert_allclose(lv.s0, model.shape.mean - model.shape.mean.mean(0))
        np.testing.assert_allclose(lv.sd, model.shape.sd)
        app = model.fit_levels[i].appearance
        np.testing.assert_allclose(lv.A0, app.mean.reshape(-1), atol=1e-7)
        np.testing.assert_allclose(lv.app_sd, app.sd)
        Q = lv.Q.astype(np.float64)
        np.testing.assert_allclose(Q @ Q.T, np.eye(len(Q)), atol=1e-5)
        assert len(Q) == app.n_modes + 2
        for v in (app.mean.reshape(-1), np.ones(len(lv.A0)), *app.basis()):
            assert np.linalg.norm(v - Q.T @ (Q @ v)) < 1e-4 * np.linalg.norm(v)
        SD_raw, grad = F.steepest_descent_images(lv.base, lv.A0.astype(np.float64), lv.basis)
        np.testing.assert_allclose(lv.SD_raw, SD_raw, atol=1e-6)
        np.testing.assert_allclose(lv.grad, grad, atol=1e-6)
        np.testing.assert_allclose(lv.dW_dp, F.warp_jacobian(lv.base, lv.basis))
        # project-out: SD is SD_raw without its part in the appearance subspace
        np.testing.assert_allclose(lv.SD, SD_raw - Q.T @ (Q @ SD_raw), atol=1e-5)
        np.testing.assert_allclose(lv.H, lv.SD.T @ lv.SD, rtol=1e-12)
        np.testing.assert_allclose(lv.H_inv @ lv.H, np.eye(4 + k), atol=1e-8)
        pinv = np.linalg.pinv(lv.SD)
        np.testing.assert_allclose(lv.R, pinv, atol=1e-5 * np.abs(pinv).max())
        pinv_q = np.linalg.pinv(lv.SD[:, :4])
        np.testing.assert_allclose(lv.R_pose[:4], pinv_q, atol=1e-5 * np.abs(pinv_q).max())
        assert not lv.R_pose[4:].any() and lv.R.dtype == np.float32
        # the base frame is the model frame scaled: base = scale * s0 + c
        bp = lv.base.base_points
        np.testing.assert_allclose(bp - bp.mean(0), lv.model_scale * lv.s0, atol=1e-8)
        assert lv.face_size == model.fit_levels[i].face_size


@pytest.mark.parametrize("clamp, want", [(3.5, 3.5), (2.0, 2.0), (None, 5.0)])
def test_shape_parameters_are_clamped_to_clamp_sd(tiny, clamp, want):
    model, _ = tiny
    fitter = F.ProjectOutFitter(model, clamp_sd=clamp)
    sp = np.zeros(model.n_shape_modes)
    sp[0], sp[-1] = 5.0, -5.0
    pose = np.array([0.1, 0.05, 30.0, 31.0])
    pts = model.shape_instance(sp, pose)
    for lv in fitter.levels:
        assert lv.clamp_sd == clamp
        p, q = lv.params_from_points(pts)
        got = p / lv.sd
        assert got[0] == pytest.approx(want, rel=1e-9)
        assert got[-1] == pytest.approx(-want, rel=1e-9)
        np.testing.assert_allclose(got[1:-1], 0.0, atol=1e-9)
        # the shape the clamped parameters give, in the same pose
        np.testing.assert_allclose(
            lv.points_from_params(p, q),
            model.shape.instance(np.clip(sp, -want, want), pose),
            atol=1e-8,
        )


def _similarity(P, Q):
    """The exact similarity z -> a z + t taking points P to Q (complex least squares)."""
    zp, zq = P @ [1, 1j], Q @ [1, 1j]
    cp, cq = zp.mean(), zq.mean()
    a = np.sum((zq - cq) * np.conj(zp - cp)) / np.sum(np.abs(zp - cp) ** 2)
    return a, cq - a * cp


def test_update_parameters_composes_the_similarity_exactly(tiny):
    """update="parameters": the similarity is N(q) o N(dq)^-1 exactly: for a shape of the
    mean under a similarity (the warp is then that similarity A), the new shape is
    A(T^-1(b)) with T the increment's similarity of the base frame; the shape part is
    p - dp / scale, clamped."""
    model, _ = tiny
    fitter = F.ProjectOutFitter(model, update="parameters")
    lv = fitter.levels[-1]
    assert lv.update == "parameters"
    rng = np.random.default_rng(9)
    k = lv.k
    q = np.array([0.2, -0.1, 14.0, 12.0])
    p0 = np.zeros(k)
    v = lv.points_from_params(p0, q)
    b = lv.base.base_points
    a_w, t_w = _similarity(b, v)
    for _ in range(3):
        dp = np.concatenate([rng.normal(0, 0.5, 4), np.zeros(k)])
        p1, q1 = lv._update_parameters(p0, q, dp)
        delta = (dp @ lv._basis_flat).reshape(-1, 2)
        a_i, t_i = _similarity(b, b + delta)
        zb = b @ [1, 1j]
        z_new = a_w * ((zb - t_i) / a_i) + t_w
        want = np.stack([z_new.real, z_new.imag], 1)
        np.testing.assert_allclose(lv.points_from_params(p1, q1), want, atol=1e-9)
        np.testing.assert_allclose(p1, 0.0, atol=1e-12)
    dp = np.concatenate([np.zeros(4), rng.normal(0, 2.0, k)])
    p = rng.normal(0, 1.0, k) * lv.sd
    p1, q1 = lv._update_parameters(p, q, dp)
    np.testing.assert_allclose(q1, q, atol=1e-12)
    want = np.clip(p - dp[4:] / lv.model_scale, -3.5 * lv.sd, 3.5 * lv.sd)
    np.testing.assert_allclose(p1, want, rtol=1e-12, atol=1e-12)
    big = np.concatenate([np.zeros(4), np.full(k, -1e3)])
    p1, _ = lv._update_parameters(np.zeros(k), q, big)
    np.testing.assert_allclose(p1, 3.5 * lv.sd, rtol=1e-12)


def test_a_level_without_iterations_returns_its_start_projected(tiny):
    model, synth = tiny
    fitter = F.ProjectOutFitter(model)
    lv = fitter.levels[-1]
    rng = np.random.default_rng(10)
    truth = _in_model_shape(model, rng, 20.0, (30.0, 30.0))
    img = to_grey(synth.render(truth, (60, 60), background=70))
    start = truth + rng.normal(0, 0.5, truth.shape)
    for n_it in (0, -2):
        pts, p, q, info = lv.run(img, start, n_it, 0.1, 3, 3)
        sp, sq = model.shape.project(start)
        np.testing.assert_allclose(pts, model.shape.instance(sp, sq), atol=1e-8)
        np.testing.assert_allclose(p / lv.sd, sp, atol=1e-8)
        warped = lv.base.warp(img, pts).astype(np.float64)
        assert info.iterations == 0 and info.update_px == 0.0 and not info.converged
        assert info.face_size == lv.face_size
        assert info.residual == pytest.approx(
            _projected_out(model, 1, warped - lv.A0.astype(np.float64)), rel=1e-3
        )
        np.testing.assert_allclose(lv._err, warped - lv.A0, atol=1e-4)


def test_plain_steps_without_backtracking_are_all_taken(tiny):
    """backtrack=None: every Gauss-Newton step is applied (the plain algorithm), so n
    iterations are n plain steps from the start, each the vertex composition of R e."""
    model, synth = tiny
    fitter = F.ProjectOutFitter(model, **ONE_PASS)
    lv = fitter.levels[-1]
    rng = np.random.default_rng(11)
    truth = _in_model_shape(model, rng, 20.0, (30.0, 30.0))
    img = to_grey(synth.render(truth, (60, 60), background=70))
    start = truth + [1.5, -1.0]
    v = start
    for n in range(1, 4):
        # one plain step by hand: error, dp = R e, compose, project back onto the model
        p, q = lv.params_from_points(v)
        v0 = lv.points_from_params(p, q)
        e = lv.warp(img, p, q) - lv.A0
        dp = (lv.R @ e).astype(np.float64)
        delta = (dp @ lv._basis_flat).reshape(-1, 2)
        p1, q1 = lv.params_from_points(lv.composer.compose_inverse(v0, delta))
        v = lv.points_from_params(p1, q1)
        pts, *_, info = lv.run(img, start, n, 0.0, 0, None)
        np.testing.assert_allclose(pts, v, atol=1e-6)
        assert info.iterations == n and not info.converged
        assert info.update_px == pytest.approx(
            float(np.sqrt(((v - v0) ** 2).sum(1).mean())), rel=1e-6
        )


# ------------------------------------------------------------------ the composition
def _ring(tri, i):
    return [t for t in tri if i in t]


def test_composition_on_the_face_mesh_is_the_warp_evaluated_exactly(tiny):
    """containing: vertex i of W(x; p) o W(x; dp)^-1 is the current piecewise-affine
    warp evaluated at b_i - d_i, in the triangle of i's ring that holds that point;
    average: the mean of the ring's affine maps there (Matthews & Baker)."""
    model, _ = tiny
    base = model.fit_levels[-1].base
    b = base.base_points
    tri = model.template.triangles
    comp = F.WarpComposer.build(b, tri)
    avg = F.WarpComposer.build(b, tri, method="average")
    assert comp.method == "containing" and avg.method == "average"
    rng = np.random.default_rng(12)
    s = b * 1.1 + rng.normal(0, 0.4, b.shape) + [3.0, -2.0]  # a piecewise warp
    checked = 0
    for _ in range(4):
        d = rng.normal(0, 0.3, b.shape)
        got = comp.compose_inverse(s, d)
        got_avg = avg.compose_inverse(s, d)
        np.testing.assert_allclose(F.WarpComposer.compose(comp, s, -d), got, atol=1e-12)
        for i in range(len(b)):
            y = b[i] - d[i]
            ring = _ring(tri, i)
            maps = [barycentric(y[None], b[t])[0] @ s[t] for t in ring]
            np.testing.assert_allclose(got_avg[i], np.mean(maps, 0), atol=1e-9)
            inside = [t for t in ring if barycentric(y[None], b[t]).min() >= -1e-12]
            if inside:
                want = barycentric(y[None], b[inside[0]])[0] @ s[inside[0]]
                np.testing.assert_allclose(got[i], want, atol=1e-9)
                checked += 1
            else:  # off the mesh: one of the ring's maps extrapolates
                assert min(np.abs(got[i] - m).max() for m in maps) < 1e-9
    assert checked > 3 * len(b)


def test_jacobians_average_each_vertexs_triangles_and_lonely_points_use_all(tiny):
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0], [30.0, 30.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])  # vertex 4 is in no triangle
    comp = F.WarpComposer.build(pts, tri)
    rng = np.random.default_rng(13)
    s = pts + rng.normal(0, 1.0, pts.shape)

    def affine(t):  # the linear part of the map of triangle t: base -> s
        X = np.c_[pts[t], np.ones(3)]
        return np.linalg.solve(X, s[t])[:2].T

    J = comp.jacobians(s)
    A = [affine(t) for t in tri]
    np.testing.assert_allclose(J[0], A[0], atol=1e-12)
    np.testing.assert_allclose(J[3], A[1], atol=1e-12)
    np.testing.assert_allclose(J[1], (A[0] + A[1]) / 2, atol=1e-12)
    np.testing.assert_allclose(J[4], (A[0] + A[1]) / 2, atol=1e-12)
    d = rng.normal(0, 0.2, pts.shape)
    out = comp.compose_inverse(s, d)
    np.testing.assert_allclose(out[4], s[4] - J[4] @ d[4], atol=1e-12)
    assert comp.ring_valid.sum() == 6 and not comp.ring_valid[4].any()
    np.testing.assert_allclose(comp.average.sum(1), 1.0)
    with pytest.raises(ValueError, match="unknown composition method 'nearest'"):
        F.WarpComposer.build(pts, tri, method="nearest")


def test_extend_image_copies_when_nothing_or_everything_is_masked():
    img = np.arange(12, dtype=np.float64).reshape(3, 4)
    for mask in (np.ones((3, 4), bool), np.zeros((3, 4), bool)):
        out = F.extend_image(img, mask)
        assert out.dtype == np.float32 and np.array_equal(out, img)
        out[0, 0] = 99
        assert img[0, 0] == 0
    mask = np.zeros((3, 4), bool)
    mask[1, 1] = True
    out = F.extend_image(img, mask)
    assert np.all(out == img[1, 1])


# ------------------------------------------------------------------ settings
def test_fitter_settings_and_their_checks(tiny):
    model, _ = tiny
    f = F.ProjectOutFitter(model)
    assert f.n_iterations == (30, 30) and f.tol == 0.01 and f.pose_iterations == 5
    assert f.backtrack == 3 and f.level_indices == [0, 1] and f.shape is model.shape
    assert f.model is model
    assert [lv.clamp_sd for lv in f.levels] == [3.5, 3.5]
    assert [lv.update for lv in f.levels] == ["containing"] * 2
    assert all(lv.composer.method == "containing" for lv in f.levels)
    f = F.ProjectOutFitter(
        model,
        n_iterations=np.int64(4),
        levels=[1],
        tol=1,
        backtrack=None,
        pose_iterations=2.0,
        update="average",
    )
    assert f.n_iterations == (4,) and f.level_indices == [1] and len(f.levels) == 1
    assert f.levels[0].face_size == 20.0 and f.tol == 1.0 and isinstance(f.tol, float)
    assert f.backtrack is None and f.pose_iterations == 2 and isinstance(f.pose_iterations, int)
    assert f.levels[0].composer.method == "average"
    assert F.ProjectOutFitter(model, backtrack=2.0).backtrack == 2
    assert F.ProjectOutFitter(model, update="parameters").levels[0].composer.method == (
        "containing"
    )
    f = F.ProjectOutFitter(model)
    assert f._iterations((2, 3)) == (2, 3) and f._iterations([5, 6]) == (5, 6)
    with pytest.raises(ValueError, match="n_iterations needs 2 values, got 3"):
        f._iterations((1, 2, 3))
    import dataclasses

    empty = dataclasses.replace(model, fit_levels=[])
    with pytest.raises(ValueError, match="the model has no fit levels"):
        F.ProjectOutFitter(empty)
    with pytest.raises(ValueError, match="unknown warp update 'sideways'"):
        F.ProjectOutLevel(model, model.fit_levels[0], update="sideways")


def test_a_level_on_its_own_has_the_documented_defaults(tiny):
    """ProjectOutLevel is public: clamp 3.5 sd, the "containing" update, and run() with no
    tolerance (every iteration runs), no pose-only iterations and 3 halvings."""
    model, synth = tiny
    lv = F.ProjectOutLevel(model, model.fit_levels[1])
    assert lv.clamp_sd == 3.5 and lv.update == "containing"
    np.testing.assert_allclose(lv._lim, 3.5 * lv.sd)
    rng = np.random.default_rng(14)
    truth = _in_model_shape(model, rng, 20.0, (30.0, 30.0))
    img = to_grey(synth.render(truth, (60, 60), background=70))
    start = truth + [1.0, 0.5]
    pts, p, q, info = lv.run(img, start, 6)
    pts2, *_, info2 = lv.run(img, start, 6, 0.0, 0, 3)
    np.testing.assert_array_equal(pts, pts2)
    assert info == info2
    # no tolerance: a converging run that never stalls uses all its iterations
    _, *_, plain = lv.run(img, start, 6, backtrack=None)
    assert plain.iterations == 6 and not plain.converged
