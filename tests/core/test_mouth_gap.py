"""The mouth's gap where a gain opens it wider than the frame (studio.core.render_video.
MouthStrips): the dark between the rows reflected without stretching it into streaks, the
tongue drawn once, the cavity colour where the frame has no more dark to show."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from studio.core import mouth_strips as ms
from studio.core import render_video as rv
from studio.core.texture import Texturer


def _scene(model, paint):
    """A big mouth (4x the base frame, opening ~40 px): skin, and the inner mouth painted
    by ``paint(t)`` -> (H, W, 3) colours, ``t`` each pixel's fraction of the way from the
    upper inner lip to the lower (the lips are near horizontal: interpolated along x)."""
    g = model.template.groups["mouth_inner"]
    src = model.base.base_points * 4 + [40, 30]
    h, w = int(src[:, 1].max()) + 40, int(src[:, 0].max()) + 40
    img = np.full((h, w, 3), (200, 140, 120), np.uint8)
    up = src[[g[0], g[1], g[2], g[3], g[4]]]
    low = src[[g[0], g[7], g[6], g[5], g[4]]]
    mask = np.zeros((h, w), np.uint8)
    poly = np.concatenate([up, low[::-1]])
    cv2.fillPoly(mask, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    yy = np.mgrid[0:h, 0:w][0].astype(np.float64)
    y_u = np.interp(np.arange(w), up[:, 0], up[:, 1])[None, :]
    y_l = np.interp(np.arange(w), low[:, 0], low[:, 1])[None, :]
    t = (yy - y_u) / np.maximum(y_l - y_u, 1e-6)
    col = paint(t)
    m = mask.astype(bool)
    img[m] = np.clip(np.round(col[m]), 0, 255).astype(np.uint8)
    return src, img


def _bands(*bands):
    """``paint`` for :func:`_scene`: a reddish cavity with ``((t0, t1), rgb)`` bands over it."""

    def paint(t):
        col = np.empty(t.shape + (3,))
        col[:] = (150, 80, 80)
        for (t0, t1), rgb in bands:
            col[(t >= t0) & (t < t1)] = rgb
        return col

    return paint


def _tongue_paint(t):
    """Upper teeth to 0.25, a dark band to 0.45, then a tongue whose green rises row by row
    (its rows told apart: 100 + 250 * (t - 0.45), 100-175), the lower teeth from 0.75."""
    col = np.empty(t.shape + (3,))
    col[:] = (240, 240, 240)
    col[(t >= 0.25) & (t < 0.45)] = (20, 15, 15)
    tongue = (t >= 0.45) & (t < 0.75)
    col[tongue, 0] = 215
    col[tongue, 1] = 100 + 250 * (t[tongue] - 0.45)
    col[tongue, 2] = 80
    return col


def _opened(model, src, img, factor):
    """The lower inner lip, the outer lower lip and the chin moved down so the opening is
    ``factor`` times the canvas's (what a gain does to the jaw); the frame's mesh."""
    g = model.template.groups["mouth_inner"]
    ring = rv.RingMesh(model)
    o = ring.strips._opening(src, ring.strips.sign)
    dst = src.copy()
    dst[[g[5], g[6], g[7]], 1] += (factor - 1.0) * o
    dst[[55, 56, 57, 58, 59], 1] += (factor - 1.0) * o.mean()
    dst[[5, 6, 7, 8, 9, 10, 11], 1] += 0.5 * (factor - 1.0) * o.mean()
    return ring, dst, ring.frame(src, dst, img), o


def _render(model, img, mesh):
    k = model.n_appearance_modes
    delta, _ = rv.change_for(model, Texturer(model))(np.zeros(k), np.zeros(k), False)
    return rv.render_video(img, mesh, delta, None)


THIN_DARK = _bands(((0.0, 0.45), (240, 240, 240)), ((0.45, 1.0), (25, 12, 14)))
"""speaker-b's widest mouths: big upper teeth over a dark cavity down to the lower lip."""

TONGUE = _tongue_paint


@pytest.mark.parametrize("paint", [THIN_DARK, TONGUE], ids=["thin-dark", "tongue"])
@pytest.mark.parametrize("factor", [1.5, 2.0, 2.5])
def test_no_canvas_row_is_drawn_over_more_than_the_stretch_where_the_texture_shows(
    synthetic_model, paint, factor
):
    """Vertical streaks come from a few canvas rows drawn over many output rows. Every gap
    triangle in which the reflection shows (a corner's cavity weight below 1) maps the
    output to the canvas with no direction shrunk by more than ``CAVITY_STRETCH[1]`` (or,
    where the canvas has less dark than the cavity colour's fade-in needs, than the
    fade-in's ``CAVITY_RAMP`` of the face size over the least depth): the smallest singular
    value of d(canvas)/d(output), from its corners, is at least the inverse (to 2%). (Before,
    speaker-b frame 73 at gain 2 drew 2.7-4.3 canvas px of dark into 18 output px.)"""
    model = synthetic_model
    src, img = _scene(model, paint)
    ring, dst, mesh, _ = _opened(model, src, img, factor)
    depth = ring.strips.vertices(src, dst, model.base.base_points, img)[3]
    ramp = ms.CAVITY_RAMP * rv.face_size(src)
    bound = max(ms.CAVITY_STRETCH[1], ramp / depth.min())
    assert depth.min() > 1.0
    if paint is THIN_DARK:  # enough dark for the stretch's own bound
        assert ms.CAVITY_STRETCH[1] * depth.min() >= ramp and bound == ms.CAVITY_STRETCH[1]
    gap = np.nonzero(ring.kind == 2)[0]
    d, s, w = mesh.dst[gap], mesh.src[gap], mesh.weight[gap, :, 2]
    e_d = np.stack([d[:, 1] - d[:, 0], d[:, 2] - d[:, 0]], axis=2)  # (n, 2, 2) columns
    e_s = np.stack([s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]], axis=2)
    area = np.abs(np.linalg.det(e_d))
    shows = (area > 1e-6) & (w < 1.0 - 1e-9).any(axis=1)
    # (away from the mouth's corners: a corner is one canvas point shared by every chain,
    # so the fans there shear as the lips part; see the module's docstring)
    corner = np.isin(ring.triangles[gap], ring.strips.corners).any(axis=1)
    shows &= ~corner
    assert shows.sum() >= 8
    jac = e_s[shows] @ np.linalg.inv(e_d[shows])
    smallest = np.linalg.svd(jac, compute_uv=False)[:, -1]
    # (2%: the depth and the gap are measured along the corners' normal, the segments
    # between the lips lean a little off it)
    assert smallest.min() >= 0.98 / bound
    # and where it would be stretched more, the gap is the cavity colour: the triangles
    # between the reflections' ends and the middle have weight 1 at every corner
    flat = (area > 1e-6) & ~shows & ~corner
    assert np.allclose(w[flat], 1.0)


@pytest.mark.parametrize("factor", [1.5, 2.0])
def test_the_tongue_is_drawn_once_below_the_gap_not_folded(synthetic_model, factor):
    """A tongue whose rows are told apart by their green (rising downwards), under the
    upper teeth and a dark band: opened past the frame, the column under the middle of the
    mouth shows the tongue in one run, its rows in the canvas's order and as many as the
    canvas has (the lower strip is carried whole with the lower lip); above it only the
    teeth, the dark band and the cavity. (Before, the gap reflected the canvas from the
    split down into the tongue and back: the tongue's top drawn mirrored above the dark
    line repeated, speaker-e's fold.)"""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src, img = _scene(model, TONGUE)
    ring, dst, mesh, o = _opened(model, src, img, factor)
    out = _render(model, img, mesh)
    x = int(round(src[g[2], 0]))

    def tongue_rows(image, y0, y1):
        ys = np.arange(int(np.ceil(y0)) + 1, int(np.floor(y1)))
        px = image[ys, x].astype(int)
        on = (px[:, 0] > 190) & (px[:, 2] < 150) & (px[:, 1] >= 95) & (px[:, 1] <= 195)
        return ys[on], px[on, 1]

    ys_c, g_c = tongue_rows(img, src[g[2], 1], src[g[6], 1])
    ys_o, g_o = tongue_rows(out, dst[g[2], 1], dst[g[6], 1])
    assert len(ys_c) >= 10
    assert np.all(np.diff(ys_o) == 1)  # one run
    assert abs(len(ys_o) - len(ys_c)) <= 1  # not stretched, not doubled
    assert np.all(np.diff(g_o) >= -3)  # top to bottom as in the canvas (no mirror)
    # the run ends where the canvas's does, moved down with the lower lip
    assert abs((ys_o[-1] - dst[g[6], 1]) - (ys_c[-1] - src[g[6], 1])) <= 1.0


def test_the_cavity_weight(synthetic_model):
    """``cavity_weight`` from its definition: ``1 - keep``, ``keep`` the smoothstep of the
    depth over ``CAVITY_DEPTH`` of the face size times one less the smoothstep of the
    stretch between the ``CAVITY_STRETCH`` bounds."""
    depth = np.array([0.5, 3.0, 6.0, 20.0, 20.0, 20.0])
    half = np.array([10.0, 3.0, 7.5, 20.0, 26.0, 40.0])
    scale = 300.0

    def ss(t):
        t = min(max(t, 0.0), 1.0)
        return t * t * (3 - 2 * t)

    lo, hi = ms.CAVITY_STRETCH
    expect = [
        1.0 - ss((d - 1.0) / (ms.CAVITY_DEPTH * scale)) * (1.0 - ss((h / d - lo) / (hi - lo)))
        for d, h in zip(depth, half)
    ]
    got = ms.MouthStrips.cavity_weight(depth, scale, half)
    assert np.allclose(got, expect, atol=1e-12)
    assert got[0] == pytest.approx(1.0)  # under a pixel of interior: all cavity
    assert got[3] == pytest.approx(1.0 - ss(19.0 / 9.0))  # 1:1, as before the stretch
    assert got[5] == pytest.approx(1.0)  # stretched 2x: all cavity
    # without the gap's height, the depth's weight alone
    alone = ms.MouthStrips.cavity_weight(depth, scale)
    assert np.allclose(alone, [1.0 - ss((d - 1.0) / 9.0) for d in depth], atol=1e-12)


def test_the_cavity_starts_along_the_lips(synthetic_model):
    """Where the reflections end (the cavity colour's edge) is the same fraction of the
    way to the gap's middle for the three pairs when they open alike: one reach from the
    pairs' mean depth (each pair's own drew the edge as a zigzag on speaker-e)."""
    model = synthetic_model
    paint = _bands(((0.0, 0.3), (240, 240, 240)), ((0.3, 0.45), (20, 15, 15)))
    src, img = _scene(model, paint)
    ring, dst, mesh, o = _opened(model, src, img, 2.5)
    st = ring.strips
    s, d, b, depth = st.vertices(src, dst, model.base.base_points, img)
    reach = np.linalg.norm(d[9:12] - d[0:3], axis=1) / np.linalg.norm(d[6:9] - d[0:3], axis=1)
    half = st.half_gap(src, dst)
    reach_px = max(ms.CAVITY_STRETCH[1] * depth.min(), ms.CAVITY_RAMP * rv.face_size(src))
    assert np.allclose(reach, np.clip(reach_px / half, 0.0, 1.0), atol=1e-9)
    assert np.allclose(reach * half, reach_px, atol=1e-9)  # the same px for the three
    assert (reach < 1.0).all()  # the middle is cavity here
    # the lower reflection ends as far from the lower strip, as a fraction of its half
    assert np.allclose(d[12:15], d[3:6] + reach[:, None] * (d[6:9] - d[3:6]), atol=1e-9)
    # both ends sample the canvas where the middle does (the reflection's deepest row)
    assert np.array_equal(s[9:12], s[6:9]) and np.array_equal(s[12:15], s[6:9])


@pytest.mark.gl
@pytest.mark.parametrize("paint", [THIN_DARK, TONGUE], ids=["thin-dark", "tongue"])
def test_the_gl_pass_draws_the_gap_as_the_oracle(synthetic_model, gl_ctx, paint):
    """The gap's new vertices (the reflections' ends) and weights are mesh data only: the
    GL pass draws the mouth opened 2x as the CPU oracle does (the texture unit's 8-bit
    filtering: at most 2 levels, half a level on average over the changed pixels)."""
    model = synthetic_model
    src, img = _scene(model, paint)
    _, dst, mesh, _ = _opened(model, src, img, 2.0)
    assert (mesh.weight[..., 2] == 1.0).any()  # a gap with its cavity colour
    assert_gl_draws_as_the_oracle(model, img, mesh, gl_ctx)


def assert_gl_draws_as_the_oracle(model, img, mesh, gl_ctx):
    """The GL pass draws ``mesh`` on ``img`` (no appearance change) as the CPU oracle does:
    at most 2 levels apart (the texture unit's 8-bit filtering), half a level on average
    over the pixels the mesh changes (of which there are more than 500)."""
    from studio.render.compositor import ComposeOptions
    from studio.render.video_gl import VideoGL

    h, w = img.shape[:2]
    k = model.n_appearance_modes
    tex = Texturer(model)
    delta, _ = rv.change_for(model, tex)(np.zeros(k), np.zeros(k), False)
    gl = VideoGL(model, (w, h), ComposeOptions(mode="video"), tex, ctx=gl_ctx)
    try:
        b = gl.draw(img, mesh, delta, None)
    finally:
        gl.close()
    a = rv.render_video(img, mesh, delta, None)
    d = np.abs(a.astype(int) - b.astype(int))
    changed = (a != img).any(axis=2)
    assert changed.sum() > 500
    assert d.max() <= 2 and d[changed].mean() <= 0.5


@pytest.mark.parametrize("paint", [THIN_DARK, TONGUE], ids=["thin-dark", "tongue"])
def test_the_gap_opens_without_jumps(synthetic_model, paint):
    """Opening the mouth from the canvas's 1x to 2.5x in steps of 0.01 moves every strip
    vertex (output and canvas side) and every cavity weight a little per step, never in a
    jump (a stimulus video would flicker): the largest change per step at most 1 px (the
    lower lip moves ~0.4 px a step) and 0.1 of weight."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src, img = _scene(model, paint)
    st = rv.RingMesh(model).strips
    o = st._opening(src, st.sign)
    base = model.base.base_points
    prev = None
    worst_px = worst_w = 0.0
    for factor in np.arange(1.0, 2.5 + 1e-9, 0.01):
        dst = src.copy()
        dst[[g[5], g[6], g[7]], 1] += (factor - 1.0) * o
        s, d, _, depth = st.vertices(src, dst, base, img)
        w = st.cavity_weight(depth, rv.face_size(src), st.half_gap(src, dst))
        if prev is not None:
            worst_px = max(worst_px, np.abs(d - prev[0]).max(), np.abs(s - prev[1]).max())
            worst_w = max(worst_w, np.abs(w - prev[2]).max())
        prev = (d, s, w)
    assert 0.0 < worst_px <= 1.0
    assert 0.0 < worst_w <= 0.1
