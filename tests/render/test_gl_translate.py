"""The composited GL face is the same bytes wherever it is drawn: moved by whole pixels, in a
frame of another size, or larger than its frame.

``GLRenderer.render_composited`` draws the face in its own box's coordinates, so live's
model-only face (drawn in a box round the face) is the export's (the whole frame) byte for
byte; before, the vertex coordinates rounded differently and a few pixels differed by one
level.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from studio.core import render_cpu as rc
from studio.core.template import delaunay_template

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def ctx(gl_ctx):
    return gl_ctx


def _face(seed, scale):
    """A random mesh (base frame 120 x 120) and texture, and its points rotated and scaled
    about the origin (the caller places them)."""
    rng = np.random.default_rng(seed)
    tex_pts = rng.uniform(8, 110, (int(rng.integers(14, 40)), 2))
    tri = delaunay_template(tex_pts).triangles
    tex = cv2.GaussianBlur(rng.random((120, 120, 3)).astype(np.float32), (0, 0), 1.0)
    ang = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) * scale
    dst = (tex_pts - 60) @ rot.T + rng.normal(0, 1.0, tex_pts.shape)
    return tex, tex_pts, tri, dst


def _renderer(ctx, size, tex, tex_pts, tri):
    from studio.render.gl import GLRenderer

    r = GLRenderer(*size, ctx=ctx)
    r.set_mesh(tex_pts, tri)
    r.set_texture(tex, _mask(tex_pts, tri))
    return r


def _mask(tex_pts, tri):
    return rc.rasterise_triangles(tex_pts, tri, (120, 120)) >= 0


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("mode", ["plain", "none", "mean", "meanstd"])
def test_a_face_moved_by_whole_pixels_into_another_frame_is_the_same_bytes(ctx, seed, mode):
    rng = np.random.default_rng(100 + seed)
    tex, tex_pts, tri, dst = _face(seed, rng.uniform(1.2, 2.4))
    big = (1280, 720)
    small = (int(rng.integers(330, 420)), int(rng.integers(300, 380)))
    # the face anywhere in the big frame (any fraction of a pixel); the small frame is
    # the part of the big one at a whole-pixel offset round it
    c = rng.uniform([250, 250], [big[0] - 250, big[1] - 250])
    pts = dst + c
    off = np.floor(c - np.array(small) / 2).astype(int)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (big[1], big[0], 3), np.uint8), (0, 0), 2)
    crop = np.ascontiguousarray(frame[off[1] : off[1] + small[1], off[0] : off[0] + small[0]])
    a_r = _renderer(ctx, big, tex, tex_pts, tri)
    b_r = _renderer(ctx, small, tex, tex_pts, tri)
    try:
        if mode == "plain":
            a = a_r.render_composited(pts, None, 4.0, background=(10, 200, 30))
            b = b_r.render_composited(pts - off, None, 4.0, background=(10, 200, 30))
        else:
            a = a_r.render_composited(pts, frame, 4.0, colour_match=mode)
            b = b_r.render_composited(pts - off, crop, 4.0, colour_match=mode)
    finally:
        a_r.release()
        b_r.release()
    inside = a[off[1] : off[1] + small[1], off[0] : off[0] + small[0]]
    if mode != "plain":
        assert (inside != crop).any(axis=2).sum() > 1000  # a face was drawn over the frame
    np.testing.assert_array_equal(inside, b)
    rest = a.copy()
    rest[off[1] : off[1] + small[1], off[0] : off[0] + small[0]] = 0
    expect = np.full_like(frame, (10, 200, 30)) if mode == "plain" else frame.copy()
    expect[off[1] : off[1] + small[1], off[0] : off[0] + small[0]] = 0
    np.testing.assert_array_equal(rest, expect)  # nothing drawn outside the face's box


def test_a_face_larger_than_its_frame(ctx):
    """A face whose box is larger than the frame, after a small one (the render targets
    grow past the frame's size): the frame's part of it is the CPU oracle's to a level or
    two, and the same bytes as that part of the face drawn whole in a larger frame (whose
    targets were made at once at the large face's size)."""
    tex, tex_pts, tri, dst = _face(7, 3.2)
    small, big = (200, 150), (640, 560)
    off = np.array([220, 200])
    pts_small = dst + np.array(small) / 2 + [0.3, -0.4]
    assert np.all(np.ptp(pts_small, axis=0) > small)  # larger than the frame both ways
    rng = np.random.default_rng(5)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (big[1], big[0], 3), np.uint8), (0, 0), 2)
    crop = np.ascontiguousarray(frame[off[1] : off[1] + small[1], off[0] : off[0] + small[0]])
    s_r = _renderer(ctx, small, tex, tex_pts, tri)
    b_r = _renderer(ctx, big, tex, tex_pts, tri)
    try:
        c = pts_small.mean(0)
        s_r.render_composited((pts_small - c) * 0.2 + c, crop, 4.0)  # a small face first
        before = s_r._face.size
        first = s_r.render_composited(pts_small, crop, 4.0)
        grown = s_r._face.size
        again = s_r.render_composited(pts_small, crop, 4.0)
        whole = b_r.render_composited(pts_small + off, frame, 4.0)
    finally:
        s_r.release()
        b_r.release()
    assert before[0] < grown[0] and before[1] < grown[1]
    assert grown[0] > small[0] and grown[1] > small[1]
    np.testing.assert_array_equal(first, again)
    part = whole[off[1] : off[1] + small[1], off[0] : off[0] + small[0]]
    np.testing.assert_array_equal(first, part)
    mask = _mask(tex_pts, tri)
    cpu = rc.render_composited(tex, tex_pts, tri, pts_small, crop, 4.0, tex_mask=mask)
    d = np.abs(first.astype(int) - cpu.astype(int))
    assert d.max() <= 2 and (d > 1).sum() <= 4
    assert (first != crop).any(axis=2).mean() > 0.5  # the face fills most of the frame


def test_the_plain_frame_is_a_new_array_each_time(ctx):
    """The plain background is copied from a kept frame: what a caller does to one output
    never reaches the next, and a new colour makes a new frame."""
    tex, tex_pts, tri, dst = _face(2, 1.5)
    r = _renderer(ctx, (160, 120), tex, tex_pts, tri)
    try:
        a = r.render_composited(dst + [80, 60], None, 4.0, background=(1, 2, 3))
        assert (a != (1, 2, 3)).any(axis=2).sum() > 500 and (a[0, 0] == (1, 2, 3)).all()
        a[:] = 99
        b = r.render_composited(dst + 5000.0, None, 4.0, background=(1, 2, 3))  # off-frame
        c = r.render_composited(dst + 5000.0, None, 4.0, background=(7, 8, 9))
    finally:
        r.release()
    np.testing.assert_array_equal(b, np.full((120, 160, 3), (1, 2, 3), np.uint8))
    np.testing.assert_array_equal(c, np.full((120, 160, 3), (7, 8, 9), np.uint8))
    assert b.flags.writeable and c.flags.writeable
