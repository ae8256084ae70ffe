import cv2
import numpy as np

from studio.core.template import delaunay_template
from studio.core.warp import BaseFrame, barycentric, make_base_frame


def _mesh(seed=0, n=25):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-40, 40, (n, 2))
    return pts, delaunay_template(pts).triangles


def test_barycentric_reconstructs_points():
    tri = np.array([[0.0, 0.0], [10.0, 1.0], [3.0, 8.0]])
    p = np.array([[2.0, 2.0], [5.0, 3.0]])
    b = barycentric(p, tri)
    np.testing.assert_allclose(b.sum(1), 1.0)
    np.testing.assert_allclose(b @ tri, p)


def test_base_frame_mask_covers_mesh_once():
    pts, tri = _mesh()
    bf = make_base_frame(pts, tri)
    # each masked pixel is inside its own triangle
    for t in np.unique(bf.tri_index)[:20]:
        sel = bf.tri_index == t
        xy = bf.pixels[sel][:, ::-1].astype(float)
        b = barycentric(xy, bf.base_points[bf.triangles[t]])
        assert np.all(b >= -1e-9)
    # the mask equals the rasterised union of the triangles (pixel centres inside)
    poly = np.zeros(bf.shape, np.uint8)
    for t in bf.triangles:
        cv2.fillConvexPoly(poly, np.round(bf.base_points[t] * 16).astype(np.int32), 1, shift=4)
    differ = np.count_nonzero(poly.astype(bool) != bf.mask)
    boundary = cv2.morphologyEx(poly, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    assert differ <= boundary.sum()  # only pixels on the outline may differ (rounding)


def test_identity_warp_reproduces_image():
    pts, tri = _mesh(1)
    bf = make_base_frame(pts, tri)
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, bf.shape).astype(np.float32)
    v = bf.warp(img, bf.base_points)
    np.testing.assert_allclose(v, img[bf.mask], atol=1e-5)
    np.testing.assert_allclose(bf.from_image(bf.to_image(v)), v)


def test_warp_matches_exact_per_triangle_affine_reference():
    pts, tri = _mesh(2)
    bf = make_base_frame(pts, tri)
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 1, (300, 320)).astype(np.float32), (0, 0), 2)
    dst = bf.base_points * 1.3 + [60, 40] + rng.normal(0, 2.0, bf.base_points.shape)
    got = bf.warp(img, dst)
    ref = np.empty_like(got)
    for t, (i, j, k) in enumerate(bf.triangles):
        sel = bf.tri_index == t
        if not sel.any():
            continue
        src = bf.base_points[[i, j, k]].astype(np.float32)
        M = cv2.getAffineTransform(src, dst[[i, j, k]].astype(np.float32))  # base -> image
        full = cv2.warpAffine(
            img, M, (bf.shape[1], bf.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        )
        rows, cols = bf.pixels[sel].T
        ref[sel] = full[rows, cols]
    # the same bilinear sampler at the same positions; OpenCV's fixed-point coordinate
    # rounding (1/32 px) bounds the difference
    assert np.abs(got - ref).max() < 0.02
    assert np.abs(got - ref).mean() < 2e-3


def test_colour_warp_and_rescale():
    pts, tri = _mesh(4)
    bf = make_base_frame(pts, tri)
    img = np.zeros((*bf.shape, 3), np.float32)
    img[..., 0], img[..., 1], img[..., 2] = 0.2, 0.5, 0.9
    v = bf.warp(img, bf.base_points)
    assert v.shape == (bf.n_pixels, 3)
    np.testing.assert_allclose(v, [[0.2, 0.5, 0.9]] * bf.n_pixels, atol=1e-6)
    half = bf.rescaled(0.5)
    assert isinstance(half, BaseFrame)
    assert abs(half.n_pixels - bf.n_pixels / 4) < 0.15 * bf.n_pixels / 4 + 20
