"""Project-out inverse compositional fitting on synthetic faces with known shapes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from studio.core.builder import build_aam
from studio.core.detect import ModelSearch, detect_faces, initial_shape_from_box
from studio.core.fitter import (
    ProjectOutFitter,
    WarpComposer,
    _face_crop,
    extend_image,
    steepest_descent_images,
    warp_jacobian,
)
from studio.core.model import level_image, scale_points, to_grey
from studio.core.shape import apply_similarity, similarity_from_pose
from studio.core.synthetic import make_training_set
from studio.core.template import face_size
from studio.core.warp import BaseFrame, barycentric

# Square images: the builder's level_image resizes a w x h image to round(w f) x round(h f),
# whose x and y factors differ slightly unless w == h (reported; the fitter crops squares).
SHAPE = (320, 320)


@pytest.fixture(scope="module")
def synth():
    images, shapes, params, face = make_training_set(20, seed=0, image_shape=SHAPE)
    model = build_aam(images, shapes, face.template)
    return model, face


def _folded(model, pts):
    """Does the mesh fold over (a triangle flipped relative to the mean shape)?"""
    t = model.template.triangles

    def area(p):
        a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
        return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])

    return bool(np.any(np.sign(area(pts)) != np.sign(area(model.shape.mean))))


def _test_faces(model, face, n, seed):
    """n new faces with known shapes inside the model's range (|p| < 2.5 sd) whose mesh
    does not fold (the synthetic modes can push the lower lip through the jaw line, which
    no piecewise-affine warp of the model can represent)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        p = rng.normal(0, 0.6, len(face.mode_names))
        p[0] = abs(p[0])
        scale = 160 * (1 + 0.05 * rng.normal())
        centre = (160 + 6 * rng.normal(), 160 + 6 * rng.normal())
        pts = face.shape(p, scale, 3 * rng.normal(), centre)
        if np.abs(model.shape.project(pts)[0]).max() > 2.5 or _folded(model, pts):
            continue
        out.append((face.render(pts, SHAPE), pts))
    return out


def _perturb(rng, pts):
    """5% of the face size in translation and in scale, 5 degrees of rotation."""
    fs, c = face_size(pts), pts.mean(0)
    ang = np.radians(5.0 * rng.choice([-1, 1]))
    sc = 1 + 0.05 * rng.choice([-1, 1])
    d = rng.normal(size=2)
    d *= 0.05 * fs / np.linalg.norm(d)
    R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    return (pts - c) @ R.T * sc + c + d


def test_recovers_shape_from_perturbed_start(synth):
    model, face = synth
    fitter = ProjectOutFitter(model)
    rng = np.random.default_rng(1)
    errors = []
    for img, true in _test_faces(model, face, 40, seed=7):
        start = _perturb(rng, true)
        assert np.linalg.norm(start - true, axis=1).mean() > 5.0  # a real perturbation
        r = fitter.fit(img, start)
        errors.append(np.linalg.norm(r.points - true, axis=1).mean())
    errors = np.asarray(errors)
    assert (errors < 0.5).mean() >= 0.95, np.round(np.sort(errors), 2)
    assert np.median(errors) < 0.2


def test_result_is_consistent_plain_data(synth):
    model, face = synth
    fitter = ProjectOutFitter(model, n_iterations=(20, 20))
    ((img, true),) = _test_faces(model, face, 1, seed=3)
    r = fitter.fit(img, true + [3.0, -2.0])
    assert r.points.shape == (68, 2) and r.pose.shape == (4,)
    assert r.shape_params.shape == (model.n_shape_modes,)
    # points, pose and shape parameters describe the same shape
    np.testing.assert_allclose(model.shape_instance(r.shape_params, r.pose), r.points, atol=1e-6)
    assert r.iterations == sum(lv.iterations for lv in r.levels)
    assert [lv.face_size for lv in r.levels] == [32.0, 64.0]
    assert r.converged and r.levels[-1].update_px < 0.05
    assert 0 < r.residual < 0.05 and 0 < r.relative_residual < 0.3
    assert r.appearance_params.shape == (model.fit_levels[-1].appearance.n_modes,)
    # grey and RGB input agree
    r2 = fitter.fit(to_grey(img), true + [3.0, -2.0])
    np.testing.assert_allclose(r2.points, r.points, atol=1e-3)


def test_no_face_has_high_relative_residual(synth):
    model, face = synth
    fitter = ProjectOutFitter(model)
    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.normal(0.5, 0.2, SHAPE).astype(np.float32), (0, 0), 2)
    flat = np.full(SHAPE, 0.3, np.float32) + rng.normal(0, 0.01, SHAPE).astype(np.float32)
    start = face.shape(None, 160, 0, (160, 160))
    for img in (noise, flat):
        r = fitter.fit(np.clip(img, 0, 1), start)
        assert r.relative_residual > 0.6


def test_level_warp_matches_base_frame_warp(synth):
    model, face = synth
    fitter = ProjectOutFitter(model)
    ((img, true),) = _test_faces(model, face, 1, seed=5)
    grey = to_grey(img)
    for lv in fitter.levels:
        small, f = level_image(grey, face_size(true), lv.face_size)
        pts = scale_points(true, f)
        p, q = lv.params_from_points(pts)
        proj = lv.points_from_params(p, q)
        # the level's projection is the shape model's (p in model units vs sd)
        sp, sq = model.shape.project(pts)
        np.testing.assert_allclose(p / lv.sd, sp, atol=1e-8)
        np.testing.assert_allclose(proj, model.shape.instance(sp, sq), atol=1e-8)
        np.testing.assert_allclose(lv.warp(small, p, q), lv.base.warp(small, proj), atol=1e-4)


def test_extend_image_fills_from_nearest_inside():
    img = np.zeros((5, 6), np.float32)
    mask = np.zeros((5, 6), bool)
    mask[1:4, 2:4] = True
    img[1:4, 2] = [1, 2, 3]
    img[1:4, 3] = [4, 5, 6]
    ext = extend_image(img, mask)
    np.testing.assert_array_equal(ext[mask], img[mask])
    assert ext[2, 0] == 2 and ext[2, 5] == 5 and ext[0, 2] == 1 and ext[4, 3] == 6


def _smooth(xy):
    x, y = xy[..., 0], xy[..., 1]
    return np.sin(0.21 * x + 0.3) * np.cos(0.17 * y - 0.4) + 0.01 * x


def test_steepest_descent_matches_finite_differences(synth):
    """SD_j(x) = d/dt A0(W(x; t e_j)) at t = 0, with the warp evaluated exactly (the
    displaced mesh's piecewise-affine map) and A0 a smooth known function."""
    model, _ = synth
    fitter = ProjectOutFitter(model)
    lv = fitter.levels[-1]
    base = lv.base
    xy = base.pixels[:, ::-1].astype(np.float64)  # (x, y) of the masked pixels
    A0 = _smooth(xy)
    SD, grad = steepest_descent_images(base, A0, lv.basis)
    interior = cv2.erode(base.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    inner = base.from_image(interior)
    eps = 1e-4
    for j in range(lv.n_params):
        # the displaced mesh's warp (BaseFrame.sample_coords in float64: it rounds to f32)
        Pp = (base.base_points + eps * lv.basis[j])[base.pixel_vertices]
        Pm = (base.base_points - eps * lv.basis[j])[base.pixel_vertices]
        plus = np.einsum("mk,mkd->md", base.bary, Pp)
        minus = np.einsum("mk,mkd->md", base.bary, Pm)
        fd = (_smooth(plus) - _smooth(minus)) / (2 * eps)
        # central-difference gradient of a smooth image: a few % error at most
        err = np.abs(SD[inner, j] - fd[inner]).max() / np.abs(fd[inner]).max()
        assert err < 0.03, (j, err)
    # project-out: SD is orthogonal to the appearance basis (incl. gain and bias), and R
    # is its left inverse
    assert np.abs(lv.Q.astype(np.float64) @ lv.SD).max() < 1e-3 * np.abs(lv.SD).max()
    np.testing.assert_allclose(lv.R @ lv.SD, np.eye(lv.n_params), atol=1e-3)
    np.testing.assert_allclose(lv.H, lv.SD.T @ lv.SD)


def test_warp_jacobian_is_barycentric_interpolation():
    pts = np.array([[1.0, 1.0], [9.0, 1.0], [1.0, 9.0], [9.0, 9.0]])
    base = BaseFrame.build(pts, np.array([[0, 1, 2], [1, 3, 2]]), (11, 11))
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(3, 4, 2))
    J = warp_jacobian(base, basis)
    for j in range(3):
        moved = base.sample_coords(pts + basis[j]).astype(np.float64)
        still = base.sample_coords(pts).astype(np.float64)
        np.testing.assert_allclose(J[:, j], moved - still, atol=1e-4)  # the warp is linear


def test_projected_out_error_is_linear_in_small_updates(synth):
    """The IC linearisation: for an image equal to A0 seen through W(x; dp), the
    fitter's first step recovers dp (project-out Jacobian vs the real warp)."""
    model, _ = synth
    fitter = ProjectOutFitter(model)
    lv = fitter.levels[-1]
    base = lv.base
    A0img = cv2.GaussianBlur(extend_image(base.to_image(lv.A0), base.mask), (0, 0), 1.0)
    A0 = base.from_image(A0img).astype(np.float64)
    SD, _ = steepest_descent_images(base, A0, lv.basis)
    Q = lv.Q.astype(np.float64)
    SDp = SD - Q.T @ (Q @ SD)
    R = np.linalg.solve(SDp.T @ SDp, SDp.T)
    rng = np.random.default_rng(2)
    for _ in range(3):
        dp = rng.normal(0, 0.05, lv.n_params)
        moved = base.base_points + np.tensordot(dp, lv.basis, 1)
        xy = base.sample_coords(moved)
        warped = cv2.remap(A0img, xy[:, 0][None], xy[:, 1][None], cv2.INTER_LINEAR).ravel()
        est = R @ (warped - A0)
        assert np.linalg.norm(est - dp) < 0.15 * np.linalg.norm(dp)


def test_composition_with_inverse_increment():
    rng = np.random.default_rng(0)
    base_pts = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0], [5.0, 4.0]])
    tri = np.array([[0, 1, 4], [1, 3, 4], [3, 2, 4], [2, 0, 4]])
    comp = WarpComposer.build(base_pts, tri)
    # an affine current warp: the composition is exact, s - A d
    A = np.array([[1.3, 0.2], [-0.1, 0.9]])
    s = base_pts @ A.T + [3.0, -1.0]
    d = rng.normal(0, 0.3, base_pts.shape)
    np.testing.assert_allclose(comp.compose_inverse(s, d), s - d @ A.T, atol=1e-12)
    # W(x; dp) o W(x; dp)^-1 = identity to second order in dp
    errs = []
    for scale in (0.2, 0.1):
        dd = d * scale / 0.3
        warp_dp = base_pts + dd  # the increment's own vertices
        errs.append(np.abs(comp.compose_inverse(warp_dp, dd) - base_pts).max())
    assert errs[0] < 0.05 and errs[1] < errs[0] / 3.0  # quadratic
    # a piecewise (non-affine) warp, "containing": each vertex is the current warp
    # evaluated exactly at b_i - d_i (the triangle that holds that point); off the mesh
    # (a corner vertex moved outwards) one of its triangles' maps extrapolates
    s = base_pts + rng.normal(0, 1.0, base_pts.shape)
    d = np.array([[-0.1, -0.2], [0.2, -0.1], [-0.3, 0.1], [-0.1, -0.3], [0.4, 0.3]])
    got = comp.compose_inverse(s, d)
    for i in range(len(base_pts)):
        y = base_pts[i] - d[i]
        ring = [t for t in tri if i in t]
        maps = [barycentric(y[None], base_pts[t])[0] @ s[t] for t in ring]
        inside = [t for t in ring if barycentric(y[None], base_pts[t]).min() >= 0]
        if inside:
            want = barycentric(y[None], base_pts[inside[0]])[0] @ s[inside[0]]
            np.testing.assert_allclose(got[i], want, atol=1e-12)
        else:
            assert min(np.abs(got[i] - m).max() for m in maps) < 1e-12
    assert (
        sum(
            any(barycentric((base_pts[i] - d[i])[None], base_pts[t]).min() >= 0 for t in tri)
            for i in range(len(base_pts))
        )
        >= 3
    )  # the check above covered inside points
    # "average" (Matthews & Baker): the mean over the vertex's triangles of their maps
    avg = WarpComposer.build(base_pts, tri, method="average").compose_inverse(s, d)
    for i in range(len(base_pts)):
        y = base_pts[i] - d[i]
        ring = [t for t in tri if i in t]
        want = np.mean([barycentric(y[None], base_pts[t])[0] @ s[t] for t in ring], 0)
        np.testing.assert_allclose(avg[i], want, atol=1e-12)


def test_fit_is_similarity_equivariant(synth):
    """Fitting a rotated, scaled, shifted copy of an image gives the transformed shape."""
    model, face = synth
    fitter = ProjectOutFitter(model)
    ((img, true),) = _test_faces(model, face, 1, seed=9)
    q = similarity_from_pose(0.9, 8.0, 20.0, -10.0)
    M = np.array([[1 + q[0], -q[1], q[2]], [q[1], 1 + q[0], q[3]]])
    img2 = cv2.warpAffine(img, M, SHAPE[::-1], flags=cv2.INTER_LINEAR, borderValue=(40, 40, 40))
    true2 = apply_similarity(q, true)
    r = fitter.fit(img2, true2 + [2.0, 2.0])
    assert np.linalg.norm(r.points - true2, axis=1).mean() < 0.6


def test_model_search_detector_finds_synthetic_face(synth):
    model, face = synth
    ((img, true),) = _test_faces(model, face, 1, seed=11)
    boxes = detect_faces(img, method="model", model=model)
    assert boxes.shape == (1, 4)
    start = initial_shape_from_box(model, boxes[0], method="model")
    assert np.linalg.norm(start.mean(0) - true.mean(0)) < 0.1 * face_size(true)
    assert abs(face_size(start) / face_size(true) - 1) < 0.15
    r = ProjectOutFitter(model).fit(img, start)
    assert np.linalg.norm(r.points - true, axis=1).mean() < 0.5
    box, score = ModelSearch(model).search(img)
    assert score > 0.6


def test_initial_shape_from_box_uses_calibration(synth):
    model, _ = synth
    pts = initial_shape_from_box(model, (100, 50, 200, 200), method="haar")
    from studio.core.detect import BOX_CALIBRATION

    dx, dy, size = BOX_CALIBRATION["haar"]
    np.testing.assert_allclose(pts.mean(0), [200 + dx * 200, 150 + dy * 200], atol=1e-9)
    assert face_size(pts) == pytest.approx(size * 200)


@pytest.mark.parametrize("update", ["containing", "average", "parameters"])
def test_warp_updates_converge(synth, update):
    """The default update, Matthews & Baker's averaged composition and the first-order
    parameter update all converge; on this set only the default gets every face."""
    model, face = synth
    fitter = ProjectOutFitter(model, update=update)
    rng = np.random.default_rng(4)
    errs = np.array(
        [
            np.linalg.norm(fitter.fit(img, _perturb(rng, true)).points - true, axis=1).mean()
            for img, true in _test_faces(model, face, 6, seed=21)
        ]
    )
    assert np.median(errs) < 0.2 and (errs < 0.5).sum() >= 5, np.round(errs, 2)
    if update == "containing":
        assert errs.max() < 0.5
    with pytest.raises(ValueError, match="unknown warp update"):
        ProjectOutFitter(model, update="sideways")


def _level_start(model, face, fitter, seed, offset=(6.0, -4.0)):
    """A face, its finest level image and a shifted start in that image's coordinates."""
    ((img, true),) = _test_faces(model, face, 1, seed=seed)
    lv = fitter.levels[-1]
    small, f = level_image(to_grey(img), face_size(true), lv.face_size)
    return img, true, lv, small, scale_points(true + np.asarray(offset), f)


def test_backtracking_never_raises_the_residual(synth):
    """With backtracking, each iteration's residual is at most the last one's (the runs
    are deterministic, so n iterations extend n - 1); the level's reported residual and
    error image are those of the returned shape."""
    model, face = synth
    fitter = ProjectOutFitter(model)
    _, _, lv, small, start = _level_start(model, face, fitter, seed=13, offset=(9.0, -7.0))
    p0, q0 = lv.params_from_points(start)
    seq = [lv.residual(lv.warp(small, p0, q0) - lv.A0)]
    for n in range(1, 9):
        pts, p, q, info = lv.run(small, start, n, 0.0, 0, backtrack=3)
        np.testing.assert_allclose(pts, lv.points_from_params(p, q), atol=1e-9)
        err = lv.warp(small, p, q) - lv.A0
        assert info.residual == pytest.approx(lv.residual(err), rel=1e-5)
        np.testing.assert_allclose(lv._err, err, atol=1e-6)
        seq.append(info.residual)
    assert np.all(np.diff(seq) <= 1e-9), np.round(seq, 5)
    assert seq[-1] < 0.5 * seq[0]


def test_backtracking_rescues_overshooting_steps(synth):
    """Gauss-Newton steps 2.5 times too long (R scaled) oscillate without backtracking;
    halving the steps that raise the residual converges to the true shape."""
    model, face = synth
    ((img, true),) = _test_faces(model, face, 1, seed=17)
    errs = {}
    for bt in (None, 3):
        fitter = ProjectOutFitter(
            model, n_iterations=(0, 30), pose_iterations=0, backtrack=bt, linearise="mean"
        )
        for lv in fitter.levels:
            lv.R = lv.R * np.float32(2.5)
        r = fitter.fit(img, true + [6.0, -4.0])
        errs[bt] = np.linalg.norm(r.points - true, axis=1).mean()
    assert errs[None] > 1.0 and errs[3] < 0.3, errs


def test_backtracking_stops_when_no_step_helps(synth):
    """An ascent direction (R negated): every halving still raises the residual, so the
    level stops at once, at its start, and says it stopped; without backtracking the
    fit runs away."""
    model, face = synth
    fitter = ProjectOutFitter(model, linearise="mean")  # the steps are R e
    img, true, lv, small, start = _level_start(model, face, fitter, seed=19)
    R = lv.R.copy()
    lv.R = -R
    p0, q0 = lv.params_from_points(start)
    pts, p, q, info = lv.run(small, start, 10, 0.0, 0, backtrack=3)
    np.testing.assert_allclose(pts, lv.points_from_params(p0, q0), atol=1e-9)
    assert info.iterations == 1 and info.converged and info.update_px == 0.0
    assert info.residual == pytest.approx(lv.residual(lv.warp(small, p0, q0) - lv.A0), rel=1e-5)
    away, *_ = lv.run(small, start, 10, 0.0, 0, backtrack=None)
    assert np.linalg.norm(away - pts, axis=1).mean() > 2.0
    lv.R = R


def test_fit_residual_is_that_of_the_returned_shape(synth):
    """The result's residual is the finest level's at the returned shape (the level image
    is the one the fit sampled: cropped round the start, scaled by the start's size)."""
    model, face = synth
    fitter = ProjectOutFitter(model, n_iterations=(0, 20))
    ((img, true),) = _test_faces(model, face, 1, seed=23)
    start = true + [3.0, 2.0]
    r = fitter.fit(img, start)
    lv = fitter.levels[-1]
    crop, origin = _face_crop(img, start)
    small, f = level_image(crop, face_size(start - origin), lv.face_size)
    p, q = lv.params_from_points(scale_points(r.points - origin, f))
    assert r.residual == pytest.approx(lv.residual(lv.warp(small, p, q) - lv.A0), rel=1e-4)
    assert r.residual == r.levels[-1].residual


def test_failed_pose_steps_hand_over_to_the_full_iterations(synth):
    """When no pose-only step lowers the residual (R_pose negated here), the level goes on
    with the full iterations instead of stopping, and still converges."""
    model, face = synth
    fitter = ProjectOutFitter(model)
    img, true, lv, small, start = _level_start(model, face, fitter, seed=29)
    _, f = level_image(to_grey(img), face_size(true), lv.face_size)
    R_pose = lv.R_pose.copy()
    lv.R_pose = -R_pose
    pts, p, q, info = lv.run(small, start, 30, 0.001, 5, backtrack=3)
    lv.R_pose = R_pose
    assert info.converged and info.iterations < 30
    assert np.linalg.norm(pts - scale_points(true, f), axis=1).mean() < 0.3


def test_a_level_at_its_optimum_costs_two_warps(synth, monkeypatch):
    """Started where it converged, a level samples the image twice (the start and one
    step) and stops: a step below the tolerance is not halved, whether or not it helps."""
    model, face = synth
    fitter = ProjectOutFitter(model, linearise="mean")  # the same R at both starts
    _, _, lv, small, start = _level_start(model, face, fitter, seed=31)
    done, *_ = lv.run(small, start, 50, 1e-4, 0, backtrack=3)
    calls = []
    warp = lv._warp_w
    monkeypatch.setattr(lv, "_warp_w", lambda *a: calls.append(1) or warp(*a))
    pts, p, q, info = lv.run(small, done, 10, 0.05, 0, backtrack=3)
    assert info.converged and info.iterations == 1 and len(calls) == 2
    assert np.abs(pts - done).max() < 0.05


# ------------------------------------------------------------------ linearisation, restart


def test_appearance_linearisation_is_the_gradient_of_the_start_appearance(synth):
    """``linearisation(err)`` is ``H^-1 SD^T`` of the template ``A0 + sum c_i A_i`` (``c``
    the projection of ``err`` onto the modes), computed here directly from that template
    with ``steepest_descent_images``, projected out and inverted."""
    model, face = synth
    fitter = ProjectOutFitter(model)
    rng = np.random.default_rng(41)
    for lv in fitter.levels:
        A = lv._A_rows.astype(np.float64)
        err = rng.normal(0, 0.05, lv.base.n_pixels).astype(np.float32)
        H_inv, SDT = lv.linearisation(err)
        c = A @ err.astype(np.float64)
        SD, _ = steepest_descent_images(lv.base, lv.A0.astype(np.float64) + c @ A, lv.basis)
        Q = lv.Q.astype(np.float64)
        SD -= Q.T @ (Q @ SD)
        want = np.linalg.inv(SD.T @ SD) @ SD.T
        got = H_inv @ SDT.astype(np.float64)
        np.testing.assert_allclose(got, want, atol=1e-4 * np.abs(want).max())
        # an error with no appearance component gives the textbook (mean) step
        e0 = (err - A.T @ c).astype(np.float32)
        H0, S0 = lv.linearisation(e0)
        R = lv.R.astype(np.float64)
        np.testing.assert_allclose(H0 @ S0.astype(np.float64), R, atol=1e-4 * np.abs(R).max())
    mean = ProjectOutFitter(model, linearise="mean").levels[-1]
    H_inv, SDT = mean.linearisation(err)
    assert H_inv is None and SDT is mean.R
    with pytest.raises(ValueError, match="linearisation"):
        ProjectOutFitter(model, linearise="median")


def test_appearance_linearisation_fits_where_the_mean_has_no_gradient():
    """Half the training frames contrast-inverted: the mean appearance is nearly flat, so
    the textbook steps (the mean's gradient) go astray, while steps from the start's own
    appearance (one mode: normal or inverted) recover the known shapes."""
    images, shapes, _, face = make_training_set(20, seed=0, image_shape=SHAPE)
    model = build_aam(
        [255 - im if i % 2 else im for i, im in enumerate(images)], shapes, face.template
    )
    assert np.ptp(model.fit_levels[-1].appearance.mean) < 0.05  # grey levels in [0, 1]
    errs = {}
    for lin in ("mean", "appearance"):
        fitter = ProjectOutFitter(model, linearise=lin, restart=False)
        errs[lin] = [
            np.linalg.norm(
                fitter.fit(img, _perturb(np.random.default_rng(7), true)).points - true, axis=1
            ).mean()
            for img, true in _test_faces(model, face, 4, seed=5)
        ]
    assert max(errs["appearance"]) < 0.3 and min(errs["mean"]) > 5.0, errs


def test_restart_starts_from_the_training_frame_nearest_in_appearance(synth):
    model, face = synth
    fitter = ProjectOutFitter(model)
    lam = model.fit_levels[-1].templates
    assert lam.shape == (len(model.training_shape_params), model.fit_levels[-1].appearance.n_modes)
    ((img, true),) = _test_faces(model, face, 1, seed=43)
    r = ProjectOutFitter(model, restart=False).fit(img, true)
    for k in (0, 7):
        r.appearance_params = lam[k] + 1e-3
        pose = r.pose
        got = fitter.restart_shape(r)
        np.testing.assert_allclose(got, model.shape.instance(model.training_shape_params[k], pose))
    # only near a training frame: nearer than half the median (squared, sd) distance
    # from a training frame to its nearest other one
    nn = [
        min(np.sum((lam[i] - lam[j]) ** 2) for j in range(len(lam)) if j != i)
        for i in range(len(lam))
    ]
    assert fitter.restart_limit == pytest.approx(0.5 * np.median(nn), rel=1e-12)
    step = np.zeros_like(lam[7])
    step[0] = np.sqrt(fitter.restart_limit)
    r.appearance_params = lam[7] + 0.99 * step
    assert fitter.restart_shape(r) is not None
    r.appearance_params = lam[7] + 1e3 * step  # far from every training frame
    assert fitter.restart_shape(r) is None
    r.appearance_params = lam[7] + 1e-3
    # where the fit already is, no second start
    r.points = model.shape.instance(model.training_shape_params[7], r.pose)
    assert fitter.restart_shape(r) is None
    r.appearance_params = np.zeros(0)
    assert fitter.restart_shape(r) is None
    # a fit without iterations is the projection of its start, with no second start
    start = true + [2.0, -1.0]
    r0 = fitter.fit(img, start, n_iterations=0)
    np.testing.assert_allclose(r0.points, model.shape.reconstruct(start), atol=1e-6)
    assert not r0.restarted


def test_restart_recovers_a_labelled_frame_from_another_basin(synth):
    """A training image fitted from a start far in expression (the face of another training
    frame at the right pose): the second start, that frame's own shape, lands on its label
    and wins on residual; without it the fit stops farther away."""
    model, face = synth
    images, shapes, _, _ = make_training_set(20, seed=0, image_shape=SHAPE)
    P = model.training_shape_params
    k, j = (
        int(i) for i in np.unravel_index(np.argmax(((P[:, None] - P[None]) ** 2).sum(-1)), (20, 20))
    )
    start = model.shape.instance(P[j], model.shape.project(shapes[k])[1])
    on = ProjectOutFitter(model, n_iterations=(3, 5)).fit(images[k], start)
    off = ProjectOutFitter(model, n_iterations=(3, 5), restart=False).fit(images[k], start)
    e_on = np.linalg.norm(on.points - shapes[k], axis=1).mean()
    e_off = np.linalg.norm(off.points - shapes[k], axis=1).mean()
    assert on.restarted and on.residual < off.residual
    assert e_on < 0.1 < e_off, (e_on, e_off)  # measured 0.06 and 0.21 px


def test_builder_keeps_each_training_frame_appearance_per_level(synth):
    """FitLevel.templates[i] is the level appearance model's projection of training frame
    i sampled under its label (as the builder samples it); fit_templates=False keeps none."""
    from studio.core.builder import _sample

    model, face = synth
    images, shapes, _, _ = make_training_set(20, seed=0, image_shape=SHAPE)
    for lv in model.fit_levels:
        for i in (0, 11):
            g = _sample(to_grey(images[i]), shapes[i], lv.base, lv.face_size, channels=1)
            np.testing.assert_allclose(lv.templates[i], lv.appearance.project(g), atol=1e-9)
    none = build_aam(images[:6], shapes[:6], face.template, fit_templates=False)
    assert all(lv.templates is None for lv in none.fit_levels)
    assert none.meta["settings"]["fit_templates"] is False
    assert (
        ProjectOutFitter(none).restart_shape(ProjectOutFitter(none).fit(images[0], shapes[0]))
        is None
    )
