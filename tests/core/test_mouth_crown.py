"""The upper teeth held to the skull when a gain raises the upper lip past the frame's
(studio.core.render_video.MouthStrips): the lip uncovers more of their crown (a row of the
frame's teeth continued upwards, never stretched) and their lower edge stays under the
nose, as real teeth do; what bench/lip_edges.py found dlib reading on speaker-b's widest
mouths (the teeth carried up with the lip read as a narrower mouth)."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import render_video as rv
from tests.core.test_mouth_gap import _render, _scene, assert_gl_draws_as_the_oracle

TEETH_END = 0.45
MARK = (0.36, 0.40)


def _teeth_paint(teeth=200, cavity=25, spot=None, shadow=40):
    """Upper teeth from the lip's shadow (0-0.06, grey ``shadow``) down to ``TEETH_END`` of
    the opening, grey ``teeth`` with a dark line every 6 px (the gaps between teeth) and a
    grey mark across them at ``MARK``; below them a dark cavity ``cavity`` to the lower
    lip. ``spot``: (x0, x1, t0, t1) a catch-light (255) on a tooth."""

    def paint(t):
        h, w = t.shape
        xx = np.broadcast_to(np.arange(w)[None, :], (h, w))
        col = np.empty(t.shape + (3,))
        col[:] = cavity
        tooth = (t >= 0.06) & (t < TEETH_END)
        col[tooth] = teeth
        col[tooth & (xx % 6 == 0)] = 0.4 * teeth
        col[(t >= MARK[0]) & (t < MARK[1])] = 0.6 * teeth
        col[(t >= 0.0) & (t < 0.06)] = shadow  # the lip's shadow on the teeth
        if spot is not None:
            x0, x1, t0, t1 = spot
            col[(t >= t0) & (t < t1) & (xx >= x0) & (xx < x1)] = 255
        return col

    return paint


def _raised(model, src, img, rise_frac=0.2, shift=(0.0, 0.0)):
    """What a gain of 1.5 draws on speaker-b's widest mouths: the upper inner lip raised
    by ``rise_frac`` of the opening (the outer upper lip half as much), the lower lip and
    the chin dropped so the mouth opens 1.5x; with ``shift``, the whole face moved too
    (a pose change: the skull with it)."""
    g = model.template.groups["mouth_inner"]
    ring = rv.RingMesh(model)
    o = ring.strips._opening(src, ring.strips.sign)
    rise = rise_frac * float(o.mean())
    dst = src.copy()
    dst[[g[1], g[2], g[3]], 1] -= rise
    dst[[50, 51, 52], 1] -= 0.5 * rise
    dst[[g[5], g[6], g[7]], 1] += 0.5 * o - rise
    dst[[55, 56, 57, 58, 59], 1] += 0.5 * float(o.mean()) - rise
    dst[[5, 6, 7, 8, 9, 10, 11], 1] += 0.25 * float(o.mean())
    dst = dst + np.asarray(shift)
    return ring, dst, ring.frame(src, dst, img), o, rise


def _column(img, x, y0, y1):
    return img[np.arange(y0, y1), x].min(axis=1).astype(int)


def _teeth_edge(col, y0, level):
    """The row (absolute y) below the teeth's lower edge: scanning up from the column's
    end (in the cavity), the first row brighter than ``level``, plus one."""
    bright = np.flatnonzero(col > level)
    return y0 + int(bright[-1]) + 1


@pytest.mark.parametrize("teeth,cavity", [(200, 25), (85, 25)], ids=["bright", "dim"])
def test_the_teeth_keep_their_place_under_the_nose_when_the_lip_rises(
    synthetic_model, teeth, cavity
):
    """The teeth's lower edge stays where the frame has it (the nose does not move), not
    ``rise`` px higher with the lip, also for speaker-b's dim teeth (85 over a cavity at
    25, under the split's absolute teeth test); the mark across them stays at its place
    and keeps its height (the frame's teeth below the continued row are drawn 1:1)."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src, img = _scene(model, _teeth_paint(teeth, cavity))
    ring, dst, mesh, o, rise = _raised(model, src, img)
    assert rise > 6
    out = _render(model, img, mesh)
    x = int(round(src[g[2], 0])) + 1  # beside a dark line (every 6 px from x = 0)
    x += 1 if x % 6 == 0 else 0
    y0 = int(np.floor(dst[g[2], 1])) - 2
    y1 = int(np.ceil(src[g[2], 1] + o[1]))
    level = 0.5 * (teeth + cavity)
    e_src = _teeth_edge(_column(img, x, y0, y1), y0, level)
    e_out = _teeth_edge(_column(out, x, y0, y1), y0, level)
    assert abs(e_out - e_src) <= 1, (e_src, e_out)  # held, not carried up rise px
    # the mark: at the frame's rows, as high as there
    mark_lvl = 0.8 * teeth
    c_src, c_out = _column(img, x, y0, y1), _column(out, x, y0, y1)
    m_src = np.flatnonzero((c_src < mark_lvl) & (c_src > 0.45 * teeth))
    m_out = np.flatnonzero((c_out < mark_lvl) & (c_out > 0.45 * teeth))
    m_src = m_src[m_src + y0 > src[g[2], 1] + 0.25 * o[1]]  # below the lip's shadow
    m_out = m_out[m_out + y0 > src[g[2], 1] + 0.25 * o[1]]
    assert len(m_src) >= 1 and len(m_out) >= 1
    assert abs(int(m_out.mean()) - int(m_src.mean())) <= 1
    assert abs(len(m_out) - len(m_src)) <= 1
    # right under the drawn lip, the lip's shadow (it moved up with the lip)
    y_lip = float(dst[g[2], 1])
    under = _column(out, x, int(np.ceil(y_lip)) + 1, int(np.ceil(y_lip)) + 2)
    assert under.max() <= 60


def test_the_crown_uncovered_continues_a_row_of_the_teeth(synthetic_model):
    """Between the lip's shadow and the frame's teeth, each output row is the frame's
    teeth row the crown continues: the dark lines between the teeth go on at the same x,
    at the frame's brightness (no stretch, no blur)."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src, img = _scene(model, _teeth_paint())
    ring, dst, mesh, o, rise = _raised(model, src, img)
    out = _render(model, img, mesh)
    s, d, _, _ = ring.strips.vertices(src, dst, model.base.base_points, img)
    k_d, e_d = d[15:18], d[18:21]
    assert np.all(e_d[:, 1] - k_d[:, 1] > 0.6 * rise)  # a band of crown uncovered
    # the middle pair's band, rows strictly inside it
    y_a, y_b = k_d[1, 1] + 1.5, e_d[1, 1] - 1.5
    rows = np.arange(int(np.ceil(y_a)), int(np.floor(y_b)) + 1)
    assert len(rows) >= 3
    xs = np.arange(int(src[g[1], 0]) + 4, int(src[g[3], 0]) - 4)
    y_row = int(round(s[16, 1]))  # the frame's row continued (the middle pair's)
    ref = img[y_row, xs].min(axis=1).astype(int)
    assert (ref < 100).sum() >= 5 and (ref > 180).sum() >= 10  # teeth with dark lines
    for y in rows:
        got = out[y, xs].min(axis=1).astype(int)
        assert np.abs(got - ref).mean() <= 12, y


def test_a_catch_light_on_a_tooth_is_not_continued(synthetic_model):
    """The row the crown continues is one without the catch-light near the top of a tooth
    (continued upwards it would be a bright streak)."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src, _ = _scene(model, _teeth_paint())
    x_mid = int(round(src[g[2], 0]))
    spot = (x_mid + 2, x_mid + 5, 0.08, 0.22)
    src, img = _scene(model, _teeth_paint(spot=spot))
    ring, dst, mesh, o, rise = _raised(model, src, img)
    out = _render(model, img, mesh)
    s, d, _, _ = ring.strips.vertices(src, dst, model.base.base_points, img)
    k_d, e_d = d[15:18], d[18:21]
    rows = np.arange(int(np.ceil(k_d[1, 1] + 1.5)), int(np.floor(e_d[1, 1] - 1.5)) + 1)
    assert len(rows) >= 3
    band = out[rows][:, spot[0] : spot[1]].min(axis=2)
    assert band.max() <= 215  # the teeth's 200 (and the sharp sampling's overshoot)
    assert (img[..., 0] == 255).sum() >= 10  # the catch-light is in the frame


def test_no_crown_when_the_lip_does_not_rise(synthetic_model):
    """The jaw alone opening the mouth, or the mouth closing: the teeth go with the lip as
    before, nothing uncovered (the crown's band has no height)."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src, img = _scene(model, _teeth_paint())
    ring = rv.RingMesh(model)
    o = ring.strips._opening(src, ring.strips.sign)
    base = model.base.base_points
    for factor in (0.5, 1.5):
        dst = src.copy()
        dst[[g[5], g[6], g[7]], 1] += (factor - 1.0) * o
        _, d, _, _ = ring.strips.vertices(src, dst, base, img)
        assert np.allclose(d[15:18], d[18:21], atol=1e-9), factor
        # and the teeth's strip keeps the frame's height under the lip
        st = ring.strips
        h = np.minimum(o, np.maximum(st._opening(dst, st.sign), 0.0))
        n = st._normal(dst, st.sign)
        assert np.allclose((d[0:3] - dst[st.upper]) @ n, st.split(img, src) * h, atol=1e-6)


def test_the_teeth_move_with_the_head(synthetic_model):
    """A pose change moves the skull: the teeth's lower edge moves with it (by the face's
    shift), wherever the lip goes."""
    model = synthetic_model
    src, img = _scene(model, _teeth_paint())
    shift = np.array([3.0, 5.0])
    ring, dst0, _, _, _ = _raised(model, src, img)
    _, dst1, _, _, _ = _raised(model, src, img, shift=shift)
    base = model.base.base_points
    _, d0, _, _ = ring.strips.vertices(src, dst0, base, img)
    _, d1, _, _ = ring.strips.vertices(src, dst1, base, img)
    assert np.allclose(d1[0:3], d0[0:3] + shift, atol=1e-6)
    assert np.allclose(d1[15:21], d0[15:21] + shift, atol=1e-6)


def test_the_gl_pass_draws_the_crown_as_the_oracle(synthetic_model, gl_ctx):
    """The crown's vertices are mesh data only: the GL pass draws the raised lip's mouth
    as the CPU oracle does (the texture unit's 8-bit filtering: at most 2 levels)."""
    model = synthetic_model
    src, img = _scene(model, _teeth_paint())
    _, _, mesh, _, _ = _raised(model, src, img)
    assert_gl_draws_as_the_oracle(model, img, mesh, gl_ctx)


def test_the_teeth_do_not_jump_between_frames(synthetic_model):
    """Frame to frame the crown moves smoothly: raising the lip in small steps, or the
    teeth brightening out of the dark step by step (through the contrast at which they
    start to count as teeth), no strip vertex moves more than a quarter of the crown's
    full height in one step (a switch would move the teeth's edge by all of it)."""
    model = synthetic_model
    base = model.base.base_points
    src, img = _scene(model, _teeth_paint())
    ring, dst_full, _, o, rise = _raised(model, src, img)
    full = ring.strips.vertices(src, dst_full, base, img)[1]
    crown = float(np.max(full[18:21, 1] - full[15:18, 1]))
    assert crown > 0.6 * rise
    prev = None
    for f in np.linspace(0.0, 0.2, 41):  # the lip rising
        _, dst, _, _, _ = _raised(model, src, img, rise_frac=f)
        d = ring.strips.vertices(src, dst, base, img)[1]
        if prev is not None:
            assert np.abs(d - prev).max() <= 0.25 * crown, f
        prev = d
    prev, moved = None, 0.0
    for grey in range(26, 201, 2):  # the teeth brightening (under a shadow as dark)
        src, img = _scene(model, _teeth_paint(teeth=grey, shadow=25))
        d = ring.strips.vertices(src, dst_full, base, img)[1]
        if prev is not None:
            step = float(np.abs(d - prev).max())
            assert step <= 0.25 * crown, grey
            moved = max(moved, step)
        prev = d
    assert moved > 0  # (the sweep did cross where the teeth start to count)
