import numpy as np
import pytest

from studio.core.pca import fit_pca, n_modes_for, orthonormalise
from studio.core.shape import (
    apply_similarity,
    build_shape_model,
    compose_similarity,
    fit_similarity,
    invert_similarity,
    pose_from_similarity,
    procrustes_align,
    similarity_basis,
    similarity_from_pose,
)


def test_pca_reconstructs_low_rank_data_exactly():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(50, 3)))[0].T  # 3 orthonormal rows in 50-D
    w = rng.normal(size=(30, 3)) * [5.0, 2.0, 1.0]
    X = 7.0 + w @ basis
    pca = fit_pca(X, variance=None)
    assert pca.n_modes == 3
    np.testing.assert_allclose(pca.reconstruct(pca.project(X)), X, atol=1e-9)
    np.testing.assert_allclose(pca.components @ pca.components.T, np.eye(3), atol=1e-12)
    assert pca.retained == pytest.approx(1.0)
    # variances descend and equal the sample variances along the components
    assert np.all(np.diff(pca.variances) <= 0)
    np.testing.assert_allclose(pca.variances, np.var(pca.project(X), axis=0, ddof=1))


def test_pca_variance_fraction_and_sd_units():
    v = np.array([6.0, 3.0, 1.0])
    assert n_modes_for(v, 0.6, None) == 1
    assert n_modes_for(v, 0.9, None) == 2
    assert n_modes_for(v, 0.95, None) == 3
    assert n_modes_for(v, None, 2) == 2
    rng = np.random.default_rng(1)
    X = rng.normal(size=(40, 6)) * [4, 3, 2, 1, 0.5, 0.1]
    pca = fit_pca(X, variance=0.9)
    w = pca.project_sd(X)
    np.testing.assert_allclose(w.std(0, ddof=1), 1.0, atol=1e-9)
    assert pca.retained >= 0.9


def test_orthonormalise_against():
    rng = np.random.default_rng(2)
    A = np.linalg.qr(rng.normal(size=(10, 2)))[0].T
    B = orthonormalise(rng.normal(size=(3, 10)), against=A)
    np.testing.assert_allclose(B @ A.T, 0, atol=1e-12)
    np.testing.assert_allclose(B @ B.T, np.eye(3), atol=1e-12)


def test_similarity_algebra():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(20, 2))
    q = similarity_from_pose(1.7, 23.0, 5.0, -2.0)
    pose = pose_from_similarity(q)
    assert pose["scale"] == pytest.approx(1.7)
    assert pose["rotation_deg"] == pytest.approx(23.0)
    moved = apply_similarity(q, pts)
    np.testing.assert_allclose(fit_similarity(pts, moved), q, atol=1e-12)
    np.testing.assert_allclose(apply_similarity(invert_similarity(q), moved), pts, atol=1e-12)
    q2 = similarity_from_pose(0.5, -40.0, 1.0, 1.0)
    np.testing.assert_allclose(
        apply_similarity(compose_similarity(q2, q), pts),
        apply_similarity(q2, apply_similarity(q, pts)),
        atol=1e-12,
    )


def test_similarity_basis_is_orthonormal():
    rng = np.random.default_rng(4)
    s0 = rng.normal(size=(68, 2))
    B = similarity_basis(s0)
    np.testing.assert_allclose(B @ B.T, np.eye(4), atol=1e-12)


def test_procrustes_removes_similarity_exactly():
    rng = np.random.default_rng(5)
    base = rng.normal(size=(30, 2))
    shapes = np.stack(
        [
            apply_similarity(similarity_from_pose(s, r, tx, ty), base)
            for s, r, tx, ty in rng.uniform([0.5, -60, -50, -50], [3, 60, 50, 50], (12, 4))
        ]
    )
    aligned, mean = procrustes_align(shapes)
    assert np.linalg.norm(mean) == pytest.approx(1.0)
    np.testing.assert_allclose(mean.mean(0), 0, atol=1e-12)
    for a in aligned:
        np.testing.assert_allclose(a, mean, atol=1e-9)


def test_shape_model_separates_pose_from_expression():
    rng = np.random.default_rng(6)
    base = rng.normal(size=(40, 2))
    mode = rng.normal(size=(40, 2)) * 0.05
    shapes, ws = [], rng.normal(size=15)
    for w in ws:
        q = similarity_from_pose(
            rng.uniform(50, 150), rng.uniform(-20, 20), *rng.uniform(0, 300, 2)
        )
        shapes.append(apply_similarity(q, base + w * mode))
    model = build_shape_model(np.stack(shapes), size=100.0, variance=0.99)
    assert model.n_modes == 1  # one expression mode; pose is not in the modes
    B = model.similarity_basis()
    np.testing.assert_allclose(model.components @ B.T, 0, atol=1e-10)
    for s in shapes:
        p, q = model.project(s)
        # one mode keeps 99% of the variance; the rest is Procrustes' second-order curvature
        size = (s.max(0) - s.min(0)).mean()
        assert np.abs(model.instance(p, q) - s).max() < 0.003 * size
    # params are in sd units: the training set has unit sd along the mode
    P = np.array([model.project(s)[0][0] for s in shapes])
    assert P.std(ddof=1) == pytest.approx(1.0, rel=1e-6)
    assert abs(np.corrcoef(P, ws)[0, 1]) > 0.999
