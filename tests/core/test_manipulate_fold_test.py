"""The fold guard's fast path (``manipulate._FoldTest``) and the remembered chi-square
radius answer exactly what the plain computations answer.

``unfold_shape_params`` bisects with ``_FoldTest``, which takes what does not change
between the bisection's 21 questions once; these tests hold it to the public
``FoldGuard.is_folded(ShapeModel.instance(p), allowed)`` on a 68-point face with the
synthetic face's expression modes (folded and unfolded shapes, with and without tolerated
folds), and ``unfold_shape_params`` to a plain bisection written out here, bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import manipulate as M
from studio.core.pca import PCA
from studio.core.shape import ShapeModel
from studio.core.synthetic import SyntheticFace, expression_modes, face_layout


@pytest.fixture(scope="module")
def face_model() -> tuple[ShapeModel, M.FoldGuard, object]:
    """A 68-point shape model (face size 100 px) whose modes are the synthetic face's
    expression modes made orthonormal, sd 4..1 px."""
    template = SyntheticFace.create(0).template
    mean = face_layout() * 100.0
    mean = mean - mean.mean(0)
    modes = np.stack([m.reshape(-1) for m in expression_modes().values()])
    q, _ = np.linalg.qr(modes.T)
    comps = q.T.copy()
    k = len(comps)
    var = np.linspace(4.0, 1.0, k) ** 2
    shape = ShapeModel(mean=mean, pca=PCA(mean.reshape(-1), comps, var, float(var.sum())))
    return shape, M.FoldGuard.for_model(shape, template), template


def _samples(k: int, n: int, seed: int) -> np.ndarray:
    """Parameters (sd) from small to huge, so both folded and unfolded shapes come up."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, k)) * rng.choice([0.5, 3.0, 10.0, 40.0], size=(n, 1))


def test_the_fast_fold_test_answers_as_the_guard(face_model):
    shape, guard, _ = face_model
    P = _samples(shape.n_modes, 600, 0)
    tolerated = guard.problems(shape.instance(P[np.argmax(np.abs(P).max(1))]))
    assert tolerated[0].any()  # a face with folds to tolerate
    for allowed in (None, tolerated):
        fast = M._FoldTest(shape, guard, allowed)
        got = np.array([fast(p) for p in P])
        want = np.array([guard.is_folded(shape.instance(p), allowed) for p in P])
        assert np.array_equal(got, want)
        assert 50 < got.sum() < len(P) - 50  # both answers are tested
    # the lips alone (no triangle checked): the crossing is decided where the guard does
    lips_only = M.FoldGuard(
        guard.reference,
        guard.triangles,
        np.zeros(len(guard.triangles), dtype=bool),
        guard.lip_pairs,
        guard.lip_tolerance,
    )
    lips = np.zeros_like(shape.mean)
    lips[guard.lip_pairs[:, 1], 1] = -1.0  # the lower inner lip up
    d = (lips.reshape(-1) @ shape.components.T) / shape.sd
    fast = M._FoldTest(shape, lips_only, None)
    cs = np.linspace(0.0, 30.0, 601)
    got = [fast(c * d) for c in cs]
    assert got == [lips_only.is_folded(shape.instance(c * d)) for c in cs]
    assert 10 < sum(got) < len(cs) - 10
    # and at the crossing itself: the last uncrossed and first crossed factors, to 1e-12
    lo, hi = cs[got.index(True) - 1], cs[got.index(True)]
    while hi - lo > 1e-12:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if lips_only.is_folded(shape.instance(mid * d)) else (mid, hi)
    assert not fast(lo * d) and fast(hi * d)


def _plain_unfold(shape, p, guard, allowed=None, iterations=20, toward=None):
    """unfold_shape_params as it was written before the fast path: the reference."""
    p = np.asarray(p, dtype=np.float64)
    if not guard.is_folded(shape.instance(p), allowed):
        return p.copy(), 1.0
    r = np.zeros_like(p) if toward is None else np.asarray(toward, dtype=np.float64)
    d = p - r
    lo, hi = 0.0, 1.0
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if guard.is_folded(shape.instance(r + mid * d), allowed):
            hi = mid
        else:
            lo = mid
    return r + lo * d, lo


def test_unfold_returns_exactly_the_plain_bisection(face_model):
    shape, guard, template = face_model
    neutral = M.neutral_shape_params(shape, template)
    P = _samples(shape.n_modes, 150, 1)
    tolerated = guard.problems(shape.instance(P[0] * 0.8))
    shrunk = 0
    for p in P:
        for allowed, toward in ((None, None), (tolerated, None), (None, neutral)):
            out, t = M.unfold_shape_params(shape, p, guard, allowed, toward=toward)
            ref_out, ref_t = _plain_unfold(shape, p, guard, allowed, toward=toward)
            assert t == ref_t
            assert np.array_equal(out, ref_out)
            shrunk += t < 1.0
    assert shrunk > 100


def test_a_model_without_modes_or_lips(face_model):
    """No modes: the mean itself is asked about; no lip pairs: only the triangles."""
    shape, _, template = face_model
    flat = ShapeModel(
        mean=shape.mean, pca=PCA(shape.mean.reshape(-1), np.zeros((0, 136)), np.zeros(0), 0.0)
    )
    g = M.FoldGuard.for_model(flat, template)
    assert M._FoldTest(flat, g, None)(np.zeros(0)) is False
    squashed = shape.mean * [1.0, 0.0]  # every triangle collapsed
    flat2 = ShapeModel(mean=squashed, pca=flat.pca)
    assert M._FoldTest(flat2, g, None)(np.zeros(0)) is g.is_folded(squashed) is True
    no_lips = M.FoldGuard(g.reference, g.triangles, g.checked, np.zeros((0, 2), np.int32), 0.0)
    p = _samples(shape.n_modes, 200, 2)
    fast = M._FoldTest(shape, no_lips, None)
    assert [fast(x) for x in p] == [no_lips.is_folded(shape.instance(x)) for x in p]


def test_the_remembered_chi2_radius_is_the_computed_one():
    compute = M._chi2_radius.__wrapped__
    for n, k in ((2, 3.0), (7, 3.0), (12, 2.5), (40, 1.0), (1, 2.0), (0, 3.0)):
        want = compute(n, k)
        assert M.chi2_radius(n, k) == want
        assert M.chi2_radius(n, k) == want  # from the cache
        assert M.chi2_radius(np.int64(n), np.float64(k)) == want
