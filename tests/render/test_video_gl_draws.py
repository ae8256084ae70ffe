"""The GL video pass's draws (studio.render.video_gl): what each frame draws with which
program, and that the cheaper draws are the same bytes as the full ones."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import render_video as rv
from studio.render.compositor import Compositor
from tests.render.scenes import synthetic_face_scene

pytestmark = pytest.mark.gl

W, H = 200, 160


@pytest.fixture(scope="module")
def scene(synthetic_set, synthetic_model):
    return synthetic_face_scene(synthetic_set, synthetic_model, (W, H))


def _opened(model, p, q, g: float, eyes: float = 1.0):
    """The shape at gain ``g`` with the eyes opened ``eyes`` times about their centres."""
    dst = model.shape_instance(g * p, q)
    for eye in ("right_eye", "left_eye"):
        e = model.template.groups[eye]
        c = dst[e].mean(0)
        dst[e, 1] = c[1] + (dst[e, 1] - c[1]) * eyes
    return dst


def _far_corner_change(impl, mesh) -> np.ndarray:
    """An appearance change that is zero wherever the pass samples it but not zero: one
    texel at the base frame's corner, farther than the bilinear taps from every base
    position of the mesh."""
    hb, wb = impl.change.shape[:2]
    assert mesh.base.min() >= 1.5  # texel (0, 0) is no tap of any sample
    delta = np.zeros((hb, wb, 3), np.float32)
    delta[0, 0] = 0.5
    return delta


def test_a_zero_appearance_change_is_drawn_without_its_term_and_the_same_bytes(scene, gl_ctx):
    """A shape gain alone (the appearance change zero everywhere): no program with the
    change's term is drawn, and the output is the bytes of the draw with the term (a change
    that is not zero, but zero everywhere it is sampled)."""
    model, canvas, tracked, p, q, lam = scene
    with Compositor(model, (W, H), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        for g, eyes in ((1.5, 1.0), (0.5, 1.0), (1.5, 2.5)):
            dst = _opened(model, p, q, g, eyes)
            mesh, delta, fill = impl.prepare(canvas, tracked, dst, lam, lam)
            assert not np.any(delta)  # the appearance parameters unchanged
            box, plain = impl.draw_box(canvas, mesh, delta, fill)
            keys = [k for k, _, _ in impl.last_draws]
            assert not any(k[0] for k in keys)
            filled = fill is not None and bool((mesh.weight[..., 1] > 0).any())
            assert filled == any(k[1] for k in keys)  # the stretched eyes' fill is drawn
            box2, full = impl.draw_box(canvas, mesh, _far_corner_change(impl, mesh), fill)
            assert (True, filled, False) in [k for k, _, _ in impl.last_draws]
            assert box2 == box
            np.testing.assert_array_equal(plain, full)
            x0, y0, x1, y1 = box
            assert (plain != canvas[y0:y1, x0:x1]).any()  # the face moved
        # an appearance change that is not zero where sampled is drawn, and changes pixels
        dst = _opened(model, p, q, 1.5)
        mesh, delta, fill = impl.prepare(canvas, tracked, dst, 1.5 * lam, lam)
        assert np.any(delta)
        box, changed = impl.draw_box(canvas, mesh, delta, fill)
        assert any(k[0] for k, _, _ in impl.last_draws)
        _, shape_only = impl.draw_box(canvas, mesh, np.zeros_like(delta), fill)
        assert (changed != shape_only).any()


def test_consecutive_runs_with_one_program_are_one_draw(scene, gl_ctx):
    """The draws cover every triangle once, in order, and no two in a row use one program
    (with no appearance change the face and the strip next to it are one draw)."""
    model, canvas, tracked, p, q, lam = scene
    with Compositor(model, (W, H), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        mesh, delta, _ = impl.prepare(canvas, tracked, _opened(model, p, q, 1.5), lam, lam)
        for change in (np.zeros_like(delta), _far_corner_change(impl, mesh)):
            impl.draw_box(canvas, mesh, change)  # no fill: the face's program is the strips'
            draws = impl.last_draws
            assert draws[0][1] == 0 and draws[-1][2] == impl.n_triangles
            assert all(a[2] == b[1] for a, b in zip(draws, draws[1:]))
            assert all(a[0] != b[0] for a, b in zip(draws, draws[1:]))
            if change.any():
                n_with_change = len(draws)
            else:
                n_plain = len(draws)
        assert len(impl.runs) > n_with_change > n_plain  # the merges happened


def test_the_first_frame_draws_every_compiled_program_and_the_same_bytes(scene, gl_ctx):
    """The first draw_box also draws each compiled program its frame does not use (on the
    first triangle, drawn again after): its output is the bytes of a later draw, within
    the oracle's tolerance."""
    model, canvas, tracked, p, q, lam = scene
    dst = _opened(model, p, q, 1.5)
    with Compositor(model, (W, H), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        assert impl._cold == set(impl.progs) and len(impl.progs) == 5
        mesh, delta, fill = impl.prepare(canvas, tracked, dst, lam, lam)
        first = impl.draw_box(canvas, mesh, delta, fill)
        assert impl._cold == set()  # every program has met the driver
        again = impl.draw_box(canvas, mesh, delta, fill)
        assert first[0] == again[0]
        np.testing.assert_array_equal(first[1], again[1])
    expect = rv.render_video_box(canvas, mesh, delta, fill)
    assert expect[0] == first[0]
    d = np.abs(expect[1].astype(int) - first[1].astype(int))
    assert d.max() <= 2  # the oracle's tolerance (tests/render/test_compositor.py)


def test_a_stretched_eye_puts_the_fill_on_the_eyes_triangles_only(scene, gl_ctx):
    """The eyes' triangles are runs of their own: with an eye stretched only they are drawn
    with the fill's program, and the output is the bytes of the face drawn as one run with
    the fill (runs cut by kind only, as before the cut)."""
    model, canvas, tracked, p, q, lam = scene
    with Compositor(model, (W, H), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        n = impl.n_triangles
        eyes = np.concatenate(impl.mesh.regions)
        assert len(eyes) > 0
        drawn_eyes = set((n - 1 - eyes).tolist())  # their places in drawing order
        kind = np.asarray(impl.mesh.kind)[::-1]
        cuts = [0, *(np.flatnonzero(np.diff(kind)) + 1).tolist(), n]
        by_kind = list(zip(cuts[:-1], cuts[1:]))
        split = list(impl.runs)
        assert len(split) > len(by_kind)
        for change in (False, True):
            dst = _opened(model, p, q, 1.0, eyes=2.5)
            mesh, delta, fill = impl.prepare(canvas, tracked, dst, lam, lam)
            if change:
                delta = _far_corner_change(impl, mesh)
            assert fill is not None and (mesh.weight[..., 1] > 0).any()
            impl.runs = split
            box, got = impl.draw_box(canvas, mesh, delta, fill)
            with_fill = set()
            for key, a, b in impl.last_draws:
                if key[1]:
                    with_fill |= set(range(a, b))
            assert with_fill and with_fill <= drawn_eyes
            impl.runs = by_kind
            box2, expect = impl.draw_box(canvas, mesh, delta, fill)
            fill_draws = [(a, b) for key, a, b in impl.last_draws if key[1]]
            assert sum(b - a for a, b in fill_draws) > len(drawn_eyes)  # the whole face
            impl.runs = split
            assert box == box2
            np.testing.assert_array_equal(got, expect)
