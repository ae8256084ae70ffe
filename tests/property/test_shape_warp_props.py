"""Procrustes, similarities and the piecewise-affine warp: properties over random input."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from studio.core.shape import (
    apply_similarity,
    compose_similarity,
    fit_similarity,
    invert_similarity,
    procrustes_align,
    similarity_from_pose,
)
from studio.core.synthetic import face_layout, face_template
from studio.core.warp import BaseFrame, barycentric, make_base_frame, sample_points

LAYOUT = face_layout()
TEMPLATE = face_template()

scales = st.floats(0.2, 5.0)
angles = st.floats(-179.0, 179.0)
shifts = st.floats(-500.0, 500.0)
seeds = st.integers(0, 2**31 - 1)


def _sim(s, a, tx, ty):
    return similarity_from_pose(s, a, tx, ty)


def _rot(deg, s=1.0):
    r = math.radians(deg)
    return s * np.array([[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]])


@given(scales, angles, shifts, shifts, seeds)
def test_fit_similarity_recovers_a_known_similarity(s, a, tx, ty, seed):
    pts = np.random.default_rng(seed).normal(0, 50, (12, 2))
    dst = pts @ _rot(a, s).T + [tx, ty]  # written out, not apply_similarity
    q = fit_similarity(pts, dst)
    np.testing.assert_allclose(apply_similarity(q, pts), dst, atol=1e-7 * (1 + abs(tx) + abs(ty)))
    np.testing.assert_allclose(q, _sim(s, a, tx, ty), atol=1e-9 * (1 + abs(tx) + abs(ty)))


@given(scales, angles, shifts, shifts, scales, angles, shifts, shifts, seeds)
def test_compose_and_invert_are_those_of_the_maps(s1, a1, x1, y1, s2, a2, x2, y2, seed):
    q1, q2 = _sim(s1, a1, x1, y1), _sim(s2, a2, x2, y2)
    pts = np.random.default_rng(seed).normal(0, 30, (7, 2))
    both = apply_similarity(q1, apply_similarity(q2, pts))
    tol = 1e-8 * (1 + np.abs(both).max())
    np.testing.assert_allclose(apply_similarity(compose_similarity(q1, q2), pts), both, atol=tol)
    back = apply_similarity(invert_similarity(q1), apply_similarity(q1, pts))
    np.testing.assert_allclose(back, pts, atol=1e-8 * (1 + np.abs(pts).max() + abs(x1) + abs(y1)))


@given(seeds, st.floats(0.0, 0.05))
def test_procrustes_mean_is_unit_centred_and_aligns_similar_copies(seed, noise):
    rng = np.random.default_rng(seed)
    shapes = []
    for _ in range(6):
        q = _sim(rng.uniform(0.5, 3), rng.uniform(-40, 40), *rng.uniform(-100, 100, 2))
        shapes.append(apply_similarity(q, LAYOUT + rng.normal(0, noise, LAYOUT.shape)))
    aligned, mean = procrustes_align(np.stack(shapes))
    assert abs(np.linalg.norm(mean) - 1.0) < 1e-9
    np.testing.assert_allclose(mean.mean(0), 0.0, atol=1e-12)
    # the first shape fixes the orientation: the mean is the first shape's, unrotated
    z = (shapes[0] - shapes[0].mean(0)) @ np.array([1, 1j])
    deg = math.degrees(np.angle(np.sum(np.conj(z) * (mean @ np.array([1, 1j])))))
    assert abs(deg) < 1.0 + 200 * noise
    if noise == 0.0:
        # exact similar copies align onto one shape
        np.testing.assert_allclose(aligned, np.broadcast_to(aligned[0], aligned.shape), atol=1e-9)


@given(seeds)
def test_barycentric_weights_reproduce_the_points(seed):
    rng = np.random.default_rng(seed)
    tri = rng.uniform(-50, 50, (1, 3, 2))
    w = rng.dirichlet([1, 1, 1], 20)
    pts = w @ tri[0]
    got = barycentric(pts, tri[0])
    np.testing.assert_allclose(got, w, atol=1e-8)
    np.testing.assert_allclose(got.sum(1), 1.0, atol=1e-12)


BASE = make_base_frame(LAYOUT * 60.0, TEMPLATE.triangles)


@given(scales, angles, shifts, shifts)
def test_a_similarity_warps_every_pixel_by_that_similarity(s, a, tx, ty):
    """A global similarity of the base shape is piecewise affine with one piece: each base
    pixel (x = column, y = row) lands at the similarity of itself."""
    pts = BASE.base_points @ _rot(a, s).T + [tx, ty]
    got = BASE.sample_coords(pts)
    xy = BASE.pixels[:, ::-1].astype(np.float64)
    expect = xy @ _rot(a, s).T + [tx, ty]
    np.testing.assert_allclose(got, expect, atol=2e-3 * (1 + abs(tx) + abs(ty)))


@given(st.floats(-2, 2), st.floats(-2, 2), st.floats(0, 100), st.floats(0.6, 1.6), angles)
def test_warping_a_linear_image_samples_it_exactly(gx, gy, c, s, a):
    """Bilinear sampling of a linear ramp is exact: the warped base frame holds the ramp's
    value at each pixel's image position (the warp and its inverse agree)."""
    h, w = 240, 240
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    image = (gx * xx + gy * yy + c).astype(np.float32)
    pts = (BASE.base_points - BASE.base_points.mean(0)) @ _rot(a, s).T + [w / 2, h / 2]
    xy = BASE.sample_coords(pts)
    vals = sample_points(image, xy)
    np.testing.assert_allclose(vals, gx * xy[:, 0] + gy * xy[:, 1] + c, atol=2e-2)
    np.testing.assert_allclose(BASE.warp(image, pts), vals, atol=1e-4)
    # and back: the base-frame image of the warped values holds them at the pixels
    np.testing.assert_array_equal(BASE.from_image(BASE.to_image(vals)), vals)


@given(scales, angles)
def test_the_inverse_warp_takes_image_pixels_back_to_the_base_frame(s, a):
    """The image shape's own frame (a BaseFrame of the image, as the renderers build it)
    maps each covered image pixel to base-frame coordinates by the inverse similarity."""
    pts = (BASE.base_points - BASE.base_points.mean(0)) @ _rot(a, s).T + [320.0, 240.0]
    dst = BaseFrame.build(pts, TEMPLATE.triangles, (480, 640))
    back = dst.sample_coords(BASE.base_points).astype(np.float64)
    xy = dst.pixels[:, ::-1].astype(np.float64) - [320.0, 240.0]
    expect = xy @ np.linalg.inv(_rot(a, s)).T + BASE.base_points.mean(0)
    np.testing.assert_allclose(back, expect, atol=2e-3 * (1 + 1 / s))


def test_the_base_frame_is_a_base_frame():
    assert isinstance(BASE, BaseFrame) and BASE.n_pixels > 1000
