"""The compositor's box output (Compositor.compose_box, what the export's yuv passthrough
calls) and the GL video pass's painter's order (no depth buffer)."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import render_video as rv
from studio.render.compositor import ComposeOptions, Compositor
from tests.render.scenes import synthetic_face_scene

W, H = 200, 160


@pytest.fixture(scope="module")
def scene(synthetic_set, synthetic_model):
    return synthetic_face_scene(synthetic_set, synthetic_model, (W, H))


def _compositor(model, renderer, gl_ctx_or_none):
    comp = Compositor(model, (W, H), renderer=renderer, ctx=gl_ctx_or_none)
    assert comp.name == renderer
    return comp


@pytest.mark.parametrize("renderer", ["cpu", pytest.param("gl", marks=pytest.mark.gl)])
def test_compose_box_is_compose_inside_its_box_and_the_canvas_outside(scene, renderer, request):
    model, canvas, tracked, p, q, lam = scene
    ctx = request.getfixturevalue("gl_ctx") if renderer == "gl" else None
    comp = _compositor(model, renderer, ctx)
    rng = np.random.default_rng(5)
    try:
        for g in (1.0, 0.5, 1.5, 2.5):
            pose = q + (0 if g == 1 else 1) * rng.normal(0, 0.01, 4) * [1, 1, 5, 5]
            dst = model.shape_instance(g * p, pose)
            lam_out = g * lam
            full = comp.compose(canvas, tracked, dst, lam_out, lam)
            box, pixels = comp.compose_box(canvas, tracked, dst, lam_out, lam)
            x0, y0, x1, y1 = box
            assert pixels.shape == (y1 - y0, x1 - x0, 3) and pixels.dtype == np.uint8
            assert not np.shares_memory(pixels, canvas)
            np.testing.assert_array_equal(full[y0:y1, x0:x1], pixels)
            outside = np.ones((H, W), bool)
            outside[y0:y1, x0:x1] = False
            np.testing.assert_array_equal(full[outside], canvas[outside])
            r = comp.region(tracked, dst)  # the box lies in the region the callers convert
            assert r[0] <= x0 and r[1] <= y0 and x1 <= r[2] and y1 <= r[3]
            if g != 1.0:
                assert (pixels != canvas[y0:y1, x0:x1]).any()
        # a face wholly outside the frame: nothing to draw
        assert comp.compose_box(canvas, tracked - [400, 0], dst - [400, 0], lam, lam) == (
            None,
            None,
        )
    finally:
        comp.close()


def test_compose_box_is_for_video_mode_and_checks_its_inputs(scene):
    model, canvas, tracked, p, q, lam = scene
    with Compositor(model, (W, H), renderer="cpu", options=ComposeOptions(mode="model")) as c:
        with pytest.raises(ValueError, match="video mode"):
            c.compose_box(canvas, tracked, tracked, lam, lam)
    with Compositor(model, (W, H), renderer="cpu") as c:
        with pytest.raises(ValueError, match="canvas must be"):
            c.compose_box(canvas[:, :-1], tracked, tracked, lam, lam)
        with pytest.raises(ValueError, match="canvas_appearance"):
            c.compose_box(canvas, tracked, tracked, lam, lam[:-1])
        with pytest.raises(ValueError, match="out_points"):
            c.compose_box(canvas, tracked, tracked[:-1], lam, lam)


def _two_triangles(first_src_x: float, second_src_x: float, hb: int, wb: int):
    """Two triangles covering the same output pixels, sampling the canvas at different
    places (a fold, as gains and fits give): the first one must win."""
    dst = np.array([[40.0, 30.0], [120.0, 34.0], [70.0, 110.0]])
    tri = np.stack([dst, dst + [3.0, 2.0]])  # overlapping almost everywhere
    src = np.stack([dst * 0.3 + [first_src_x, 20.0], dst * 0.3 + [second_src_x, 20.0]])
    base = np.stack([dst * 0.1, dst * 0.1])
    base[..., 0] = np.clip(base[..., 0], 0, wb - 1)
    base[..., 1] = np.clip(base[..., 1], 0, hb - 1)
    return rv.VideoMesh(dst=tri, src=src, base=base, weight=np.zeros((2, 3, 3)), cavity=np.zeros(3))


@pytest.mark.gl
def test_gl_draws_in_painters_order_the_lowest_numbered_triangle_wins(scene, gl_ctx):
    """Without a depth buffer the GL pass draws the triangles last to first: where two
    overlap, the output is the first one's, as in the CPU oracle."""
    model = scene[0]
    canvas = np.zeros((H, W, 3), np.uint8)
    canvas[:, : W // 2] = (200, 30, 40)  # the first triangle samples this half
    canvas[:, W // 2 :] = (20, 60, 210)  # the second this one
    with Compositor(model, (W, H), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        hb, wb = impl.change.shape[:2]
        delta = np.zeros((hb, wb, 3), np.float32)
        for first, second, colour in ((10.0, 120.0, (200, 30, 40)), (120.0, 10.0, (20, 60, 210))):
            mesh = _two_triangles(first, second, hb, wb)
            out = impl.draw(canvas, mesh, delta)
            expect = rv.render_video(canvas, mesh, delta)
            np.testing.assert_array_equal(out, expect)
            labels = rv.rasterise_triangles(
                mesh.dst.reshape(-1, 2), np.arange(6).reshape(2, 3), (H, W)
            )
            both = (rv.rasterise_triangles(mesh.dst[1], np.array([[0, 1, 2]]), (H, W)) >= 0) & (
                labels == 0
            )
            assert both.sum() > 1000  # the overlap is large and is the first triangle's
            assert (out[both] == colour).all()


@pytest.mark.gl
def test_gl_runs_drawn_with_only_their_terms_are_the_all_terms_draw(scene, gl_ctx):
    """Each run of triangles (face, mouth strips, gap, ring) is drawn with the program
    holding only the terms its weights use: the same bytes as one draw with every term,
    with the eyes stretched (the fill) and the mouth opened (the cavity)."""
    model, canvas, tracked, p, q, lam = scene
    groups = model.template.groups
    with Compositor(model, (W, H), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        split = list(impl.runs)
        assert len(split) >= 3  # face, the mouth's strips and gap, the ring
        for g in (0.5, 1.5, 2.5):
            dst = model.shape_instance(g * p, q)
            for eye in ("right_eye", "left_eye"):
                e = groups[eye]
                c = dst[e].mean(0)
                dst[e, 1] = c[1] + (dst[e, 1] - c[1]) * 2.5
            mesh, delta, fill = impl.prepare(canvas, tracked, dst, g * lam, lam)
            impl.runs = split
            a = impl.draw_box(canvas, mesh, delta, fill)
            impl.runs = [(0, impl.n_triangles)]
            b = impl.draw_box(canvas, mesh, delta, fill)
            assert a[0] == b[0]
            np.testing.assert_array_equal(a[1], b[1])
            assert (a[1] != canvas[a[0][1] : a[0][3], a[0][0] : a[0][2]]).any()
        impl.runs = split
        assert fill is not None and len(impl.progs) >= 3  # compiled at the start: no late compile
        assert set(impl.progs) >= {
            (True, False, False),
            (True, True, False),
            (False, False, True),
            (False, False, False),
        }
