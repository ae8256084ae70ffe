"""Copy and map between two people who really differ (tests/core/identities.py):
invariants over random parameters. Expected values from a closed-form Procrustes of the
two means (complex numbers), not the module's own alignment."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from studio.core import manipulate as M
from studio.core.builder import build_aam
from studio.core.synthetic import SyntheticFace, make_training_set
from tests.core.identities import make_other_person_set, similarity_linear


@pytest.fixture(scope="module")
def pair():
    face = SyntheticFace.create(0)
    images, shapes, _, _ = make_training_set(16, seed=1, face=face)
    a = build_aam(images, shapes, face.template, shape_modes=4, fit_sizes=(32.0,))
    images, shapes, _, fb = make_other_person_set(16, seed=2)
    b = build_aam(images, shapes, fb.template, shape_modes=4, fit_sizes=(32.0,))
    return a, b, M.copy_model(a, b), M.build_transfer(a, b)


vec4 = arrays(np.float64, 4, elements=st.floats(-3, 3))
scalars = st.floats(-3, 3)


@given(vec4)
def test_copy_carries_the_rotated_deviation_onto_the_target_mean(pair, p):
    a, b, c, _ = pair
    lin = similarity_linear(a.shape.mean, b.shape.mean)
    expect = b.shape.mean + (a.shape.instance(p) - a.shape.mean) @ lin.T
    np.testing.assert_allclose(c.shape.instance(p), expect, atol=1e-8)


@given(st.integers(0, 2**31 - 1))
def test_copy_appearance_is_the_target_mean_plus_a_deviation_linear_in_lambda(pair, seed):
    a, b, c, _ = pair
    rng = np.random.default_rng(seed)
    l1, l2 = rng.normal(0, 1, (2, a.n_appearance_modes))
    x, y = rng.uniform(-2, 2, 2)
    np.testing.assert_allclose(c.appearance.instance(0 * l1), b.appearance.mean, atol=1e-12)
    dev = lambda lam: c.appearance.instance(lam) - b.appearance.mean  # noqa: E731
    np.testing.assert_allclose(dev(x * l1 + y * l2), x * dev(l1) + y * dev(l2), atol=1e-9)


@given(vec4, vec4, scalars, scalars)
def test_map_is_linear_and_zero_maps_to_zero(pair, p1, p2, x, y):
    a, _, _, t = pair
    lam = np.zeros(a.n_appearance_modes)
    f = lambda p: t.apply(p, lam)[0]  # noqa: E731
    np.testing.assert_allclose(f(x * p1 + y * p2), x * f(p1) + y * f(p2), atol=1e-10)
    assert np.array_equal(f(np.zeros(4)), np.zeros(t.shape_matrix.shape[0]))


@given(vec4)
def test_map_gives_the_target_basis_coefficients_of_the_aligned_deviation(pair, p):
    a, b, _, t = pair
    lin = similarity_linear(a.shape.mean, b.shape.mean)
    dev = (a.shape.instance(p) - a.shape.mean) @ lin.T
    expect = (b.shape.components @ dev.reshape(-1)) / b.shape.sd
    np.testing.assert_allclose(t.apply(p, np.zeros(a.n_appearance_modes))[0], expect, atol=1e-8)


@pytest.fixture(scope="module")
def to_itself(pair):
    return M.build_transfer(pair[0], pair[0])


@given(vec4)
def test_map_to_itself_is_the_identity(pair, to_itself, p):
    a, t = pair[0], to_itself
    np.testing.assert_allclose(t.apply(p, np.zeros(a.n_appearance_modes))[0], p, atol=1e-10)


def test_the_transfer_round_trips_through_plain_arrays(pair):
    a, b, _, t = pair
    u = M.Transfer.from_arrays({k: np.array(v) for k, v in t.to_arrays().items()})
    assert np.array_equal(u.shape_matrix, t.shape_matrix)
    assert np.array_equal(u.app_matrix, t.app_matrix)
    assert u.matches(a, b) and not u.matches(b, a)
