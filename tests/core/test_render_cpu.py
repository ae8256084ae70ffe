"""The CPU face renderer (the GL renderer's test oracle): exact numeric checks."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from studio.core import render_cpu as rc
from studio.core.template import delaunay_template


def _mesh(seed=0, n=30, lo=6.0, hi=90.0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(lo, hi, (n, 2))
    return pts, delaunay_template(pts).triangles


def _smooth_texture(shape=(100, 100), seed=0):
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((*shape, 3)).astype(np.float32), (0, 0), 3.0)
    return (tex - tex.min()) / (tex.max() - tex.min())


def _edge_margins(pts, tri, shape):
    """(n_triangles, H, W): for each triangle and pixel centre, the smallest signed distance
    to the triangle's edges (positive inside), by plain float geometry."""
    ys, xs = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    out = []
    for t in tri:
        a, b, c = pts[t]
        sign = np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        m = np.full(shape, np.inf)
        for p, q in ((a, b), (b, c), (c, a)):
            e = (q[0] - p[0]) * (ys - p[1]) - (q[1] - p[1]) * (xs - p[0])
            m = np.minimum(m, sign * e / np.hypot(*(q - p)))
        out.append(m)
    return np.array(out)


# ---------------------------------------------------------------------------- rendering
def test_identity_mapping_reproduces_texture_inside_mesh():
    pts, tri = _mesh()
    rng = np.random.default_rng(1)
    tex = rng.random((100, 100, 3)).astype(np.float32)
    mask = rc.rasterise_triangles(pts, tri, (100, 100)) >= 0
    rgb, cov = rc.render_face(tex, pts, tri, pts, (100, 100), tex_mask=mask)
    assert np.array_equal(cov > 0, mask)
    assert np.abs(rgb[mask] - tex[mask]).max() < 1e-6
    assert np.all(rgb[~mask] == 0)


def test_uint8_texture_is_scaled_to_unit_range():
    pts, tri = _mesh()
    tex = np.random.default_rng(2).integers(0, 256, (100, 100, 3), dtype=np.uint8)
    rgb, cov = rc.render_face(tex, pts, tri, pts, (100, 100))
    m = cov > 0
    assert np.abs(rgb[m] * 255.0 - tex[m]).max() < 1e-3


def _affine(angle=0.4, scale=1.7, t=(60.0, 25.0)):
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    return np.array([[c, -s, t[0]], [s, c, t[1]]])


def test_affine_dst_matches_warp_affine():
    pts, tri = _mesh(3)
    tex = _smooth_texture()
    m = _affine()
    dst = pts @ m[:, :2].T + m[:, 2]
    rgb, cov = rc.render_face(tex, pts, tri, dst, (200, 240))
    ref = cv2.warpAffine(
        tex, m, (240, 200), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    inside = cov > 0
    assert inside.sum() > 5000
    # exact bilinear on both sides with OpenCV 5; OpenCV 4 quantises positions to 1/32 px
    assert np.abs(rgb[inside] - ref[inside]).max() < 2e-3


def test_affine_dst_on_a_linear_texture_is_exact():
    """Bilinear interpolation reproduces a linear function exactly, so the rendered value
    is the texture's formula at the mapped point: a check independent of OpenCV."""
    pts, tri = _mesh(4)
    yy, xx = np.mgrid[0:100, 0:100].astype(np.float64)
    coef = np.array([[0.004, 0.003, 0.1], [-0.002, 0.006, 0.3], [0.005, -0.004, 0.5]])
    tex = np.stack([a * xx + b * yy + c for a, b, c in coef], axis=-1).astype(np.float32)
    m = _affine(-0.7, 0.8, (30.0, 90.0))
    dst = pts @ m[:, :2].T + m[:, 2]
    rgb, cov = rc.render_face(tex, pts, tri, dst, (160, 160))
    ys, xs = np.nonzero(cov)
    inv = np.linalg.inv(np.vstack([m, [0, 0, 1]]))[:2]
    u = inv[0, 0] * xs + inv[0, 1] * ys + inv[0, 2]
    v = inv[1, 0] * xs + inv[1, 1] * ys + inv[1, 2]
    expect = np.stack([a * u + b * v + c for a, b, c in coef], axis=-1)
    assert np.abs(rgb[ys, xs] - expect).max() < 1e-5


def test_texels_outside_mask_do_not_bleed_into_the_border():
    pts, tri = _mesh(5)
    mask = rc.rasterise_triangles(pts, tri, (100, 100)) >= 0
    tex = np.zeros((100, 100, 3), np.float32)
    tex[mask] = (0.2, 0.6, 0.9)  # black outside the mask
    dst = pts * 1.9 + 3.0  # magnified: samples between border texels
    rgb, cov = rc.render_face(tex, pts, tri, dst, (200, 200), tex_mask=mask)
    assert np.abs(rgb[cov > 0] - (0.2, 0.6, 0.9)).max() < 1e-6
    prepared = rc.prepare_texture(tex, mask)
    assert np.array_equal(prepared[mask], tex[mask])
    assert np.abs(prepared - (0.2, 0.6, 0.9)).max() < 1e-5  # filled everywhere


def test_out_of_frame_mesh_is_clipped():
    pts, tri = _mesh(6)
    tex = _smooth_texture()
    dst = pts * 2.0 - 60.0  # partly above/left of the frame
    rgb, cov = rc.render_face(tex, pts, tri, dst, (80, 120))
    full_rgb, full_cov = rc.render_face(tex, pts, tri, dst + 100.0, (300, 300))
    assert np.array_equal(cov, full_cov[100:180, 100:220])
    assert np.abs(rgb - full_rgb[100:180, 100:220]).max() < 1e-5
    assert 0 < cov.sum() < full_cov.sum()
    rgb, cov = rc.render_face(tex, pts, tri, dst - 500.0, (80, 120))  # entirely outside
    assert cov.sum() == 0 and rgb.max() == 0


# ---------------------------------------------------------------------------- coverage
def test_coverage_follows_pixel_centres_and_top_left_rule():
    # a square with corners on pixel centres: centres on the left and top edges are in,
    # on the right and bottom edges out; the shared diagonal goes to exactly one triangle
    sq = np.array([[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]])
    for tri in ([[0, 1, 2], [0, 2, 3]], [[0, 2, 1], [3, 2, 0]], [[1, 3, 0], [1, 2, 3]]):
        lab = rc.rasterise_triangles(sq, np.array(tri), (8, 8))
        expect = np.zeros((8, 8), bool)
        expect[2:5, 2:5] = True
        assert np.array_equal(lab >= 0, expect), tri
    # a centre on a vertex or edge shared by many triangles is claimed exactly once
    fan = np.array([[4.0, 4.0], [8.0, 4.0], [4.0, 8.0], [0.0, 4.0], [4.0, 0.0]])
    tri = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    lab = rc.rasterise_triangles(fan, tri, (10, 10))
    per_tri = [rc.rasterise_triangles(fan, tri[[t]], (10, 10)) >= 0 for t in range(4)]
    assert np.array_equal(np.sum(per_tri, axis=0), (lab >= 0).astype(int))
    assert lab[4, 4] >= 0


def test_random_mesh_is_watertight():
    pts, tri = _mesh(7, n=40, lo=3.0, hi=60.0)
    shape = (64, 64)
    lab = rc.rasterise_triangles(pts, tri, shape)
    per_tri = np.sum(
        [rc.rasterise_triangles(pts, tri[[t]], shape) >= 0 for t in range(len(tri))], 0
    )
    assert per_tri.max() == 1  # no pixel in two triangles
    assert np.array_equal(per_tri > 0, lab >= 0)
    margin = _edge_margins(pts, tri, shape).max(0)
    assert np.all(lab[margin > 1e-2] >= 0)  # no gaps: centres well inside some triangle
    assert np.all(lab[margin < -1e-2] < 0)  # centres well outside every triangle


def test_lowest_triangle_wins_where_triangles_overlap():
    pts = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]])
    a, b = [0, 1, 2], [0, 1, 3]  # top-left and top-right halves: they overlap at the top
    in_a = rc.rasterise_triangles(pts, np.array([a]), (24, 24)) >= 0
    in_b = rc.rasterise_triangles(pts, np.array([b]), (24, 24)) >= 0
    both = in_a & in_b
    assert both.sum() > 20
    for first, second, m_second in ((a, b, in_b), (b, a, in_a)):
        lab = rc.rasterise_triangles(pts, np.array([first, second]), (24, 24))
        assert np.all(lab[both] == 0)
        assert np.all(lab[m_second & ~both] == 1)


def test_zero_area_triangles_cover_nothing():
    pts = np.array([[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]])
    lab = rc.rasterise_triangles(pts, np.array([[0, 1, 2]]), (24, 24))
    assert np.all(lab < 0)


# ---------------------------------------------------------------------------- folds
def test_folded_triangles_flags_flips_and_collapses_only():
    pts, tri = _mesh(8)
    assert not rc.folded_triangles(pts, tri, pts).any()
    # a uniformly smaller, rotated, shifted face is not folded
    m = _affine(1.1, 0.3, (5.0, 7.0))
    assert not rc.folded_triangles(pts @ m[:, :2].T + m[:, 2], tri, pts).any()
    # a mirrored face flips every triangle
    assert rc.folded_triangles(pts * [-1.0, 1.0], tri, pts).all()
    # drag one interior vertex far across its neighbours: only its triangles can fold
    v = int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))
    moved = pts.copy()
    moved[v] += 200.0
    f = rc.folded_triangles(moved, tri, pts)
    touching = np.any(tri == v, axis=1)
    assert f.any() and not f[~touching].any()
    # collapse: three vertices of one triangle onto a line
    t = tri[0]
    flat = pts.copy()
    flat[t[2]] = 0.5 * (flat[t[0]] + flat[t[1]])
    assert rc.folded_triangles(flat, tri, pts)[0]


def test_signed_areas_sign_and_boundary_edges():
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0], [4.0, 3.0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    np.testing.assert_allclose(rc.signed_areas(pts, tri), [6.0, 6.0])
    np.testing.assert_allclose(rc.signed_areas(pts, tri[:, ::-1]), [-6.0, -6.0])
    e = rc.boundary_edges(tri)
    assert sorted(map(tuple, e.tolist())) == [(0, 1), (0, 2), (1, 3), (2, 3)]


# ---------------------------------------------------------------------------- distance
def test_face_distance_is_exact_up_to_the_limit_even_out_of_frame():
    pts, tri = _mesh(9)
    for shift in (0.0, -40.0):
        dst = pts * 1.5 + shift
        d = rc.face_distance(dst, tri, (120, 140), 7.0)
        e = rc.boundary_edges(tri)
        seg = np.concatenate([dst[e[:, 0]], dst[e[:, 1]]], axis=1)
        ys, xs = np.mgrid[0:120, 0:140]
        full = rc.distance_to_segments(xs.ravel() * 1.0, ys.ravel() * 1.0, seg).reshape(120, 140)
        assert np.abs(d - np.minimum(full, 7.0)).max() < 1e-4


# ---------------------------------------------------------------------------- compositing
def _scene(seed=10, feather=5.0):
    pts, tri = _mesh(seed, n=40, lo=10.0, hi=110.0)
    tex = _smooth_texture((120, 120), seed)
    mask = rc.rasterise_triangles(pts, tri, (120, 120)) >= 0
    dst = pts * 1.4 + [20.0, 10.0]
    rng = np.random.default_rng(seed)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (190, 210, 3), dtype=np.uint8), (0, 0), 2)
    rgb, cov = rc.render_face(tex, pts, tri, dst, frame.shape, mask)
    dist = rc.face_distance(dst, tri, frame.shape, feather + 1.0)
    return frame, rgb, cov, dist


def test_composite_leaves_outside_unchanged_and_inside_replaced():
    frame, rgb, cov, dist = _scene()
    out = rc.composite(frame, rgb, cov, feather_px=5.0, distance=dist)
    outside = cov == 0
    assert np.array_equal(out[outside], frame[outside])
    deep = (cov > 0) & (dist >= 5.0)
    assert np.array_equal(out[deep], np.floor(rgb[deep] * 255 + 0.5).astype(np.uint8))
    band = (cov > 0) & (dist < 5.0)
    w = rc.feather_weight(dist, 5.0)[band][:, None]
    expect = rgb[band] * w + frame[band] / 255.0 * (1 - w)
    assert np.abs(out[band] / 255.0 - expect).max() <= 0.5 / 255 + 1e-6
    # hard paste, and the coverage-only distance estimate
    hard = rc.composite(frame, rgb, cov, feather_px=0.0)
    assert np.array_equal(hard[cov > 0], np.floor(rgb[cov > 0] * 255 + 0.5).astype(np.uint8))
    est = rc.composite(frame, rgb, cov, feather_px=5.0)
    assert np.array_equal(est[outside], frame[outside])
    assert np.abs(est.astype(int) - out).mean() < 1.0


def test_composite_onto_plain_background():
    frame, rgb, cov, dist = _scene()
    out = rc.composite(None, rgb, cov, 4.0, background=(10, 200, 30), distance=dist)
    assert np.all(out[cov == 0] == (10, 200, 30))
    deep = (cov > 0) & (dist >= 4.0)
    assert np.array_equal(out[deep], np.floor(rgb[deep] * 255 + 0.5).astype(np.uint8))
    with pytest.raises(ValueError, match="frame or a background"):
        rc.composite(None, rgb, cov)
    with pytest.raises(ValueError, match="needs the original frame"):
        rc.composite(None, rgb, cov, background=(0, 0, 0), colour_match="mean")


@pytest.mark.parametrize("mode", ["mean", "meanstd"])
def test_colour_match_moves_band_statistics_to_the_frame(mode):
    frame, rgb, cov, dist = _scene(11)
    band = (cov > 0) & (dist <= 6.0)
    # a face darker and flatter than the frame's skin in the band
    face = (0.3 + 0.5 * (rgb - 0.5)).astype(np.float32)
    out = rc.composite(frame, face, cov, 0.0, colour_match=mode, distance=dist, band_px=6.0)
    got = out[band] / 255.0
    ref = frame[band] / 255.0
    np.testing.assert_allclose(got.mean(0), ref.mean(0), atol=1.5 / 255)
    if mode == "meanstd":
        np.testing.assert_allclose(got.std(0), ref.std(0), rtol=0.05, atol=1 / 255)
    before = np.abs(face[band].mean(0) - ref.mean(0)).max()
    assert before > 0.05  # the test moved something
    none = rc.composite(frame, face, cov, 0.0, distance=dist)
    assert np.abs(none[band] / 255.0 - face[band]).max() <= 0.5 / 255 + 1e-6


def test_colour_transfer_formulae():
    g, o = rc.colour_transfer("mean", [0.2, 0.4, 0.6], [0.1] * 3, [0.3, 0.3, 0.3], [0.2] * 3)
    np.testing.assert_allclose(g, 1.0)
    np.testing.assert_allclose(o, [0.1, -0.1, -0.3])
    g, o = rc.colour_transfer("meanstd", [0.5] * 3, [0.1, 0.1, 0.0], [0.4] * 3, [0.2, 1.0, 0.2])
    np.testing.assert_allclose(g, [2.0, 4.0, 1.0])  # 10x clipped to 4; flat band: gain 1
    np.testing.assert_allclose(o, 0.4 - g * 0.5)
    g, o = rc.colour_transfer("none", [0.5] * 3, [0.1] * 3, [0.4] * 3, [0.2] * 3)
    assert np.all(g == 1) and np.all(o == 0)
    with pytest.raises(ValueError, match="colour_match"):
        rc.colour_transfer("median", [0] * 3, [0] * 3, [0] * 3, [0] * 3)


def test_render_composited_equals_its_parts():
    pts, tri = _mesh(12)
    tex = _smooth_texture()
    frame = np.full((120, 130, 3), 90, np.uint8)
    dst = pts + 10.0
    out = rc.render_composited(tex, pts, tri, dst, frame, 3.0, "mean")
    rgb, cov = rc.render_face(tex, pts, tri, dst, frame.shape)
    d = rc.face_distance(dst, tri, frame.shape, 5.0)
    assert np.array_equal(out, rc.composite(frame, rgb, cov, 3.0, colour_match="mean", distance=d))
    bg = rc.render_composited(
        tex, pts, tri, dst, None, 3.0, background=(1, 2, 3), out_shape=(50, 60)
    )
    assert bg.shape == (50, 60, 3)


def test_bad_inputs_raise_value_errors():
    pts, tri = _mesh(13)
    tex = _smooth_texture()
    with pytest.raises(ValueError, match="differ in shape"):
        rc.render_face(tex, pts, tri, np.vstack([pts, [0.0, 0.0]]), (50, 50))
    with pytest.raises(ValueError, match="outside"):
        rc.render_face(tex, pts, tri + 100, pts, (50, 50))
    with pytest.raises(ValueError, match="NaN"):
        rc.render_face(tex, pts, tri, pts * np.nan, (50, 50))
    with pytest.raises(ValueError, match="tex_mask"):
        rc.prepare_texture(tex, np.ones((5, 5), bool))
    rgb, cov = rc.render_face(tex, pts, tri, pts, (100, 100))
    with pytest.raises(ValueError, match="frame must be"):
        rc.composite(np.zeros((10, 10, 3), np.uint8), rgb, cov)


def test_core_renderer_imports_without_gl_or_qt():
    code = (
        "import sys; import studio.core.render_cpu, studio.render.gl; "
        "bad = [m for m in ('moderngl', 'PySide6', 'pyqtgraph') if m in sys.modules]; "
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
