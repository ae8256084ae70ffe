"""The compositor (studio.render.compositor): model mode against the CPU renderer it wraps,
video mode against its definition, GL against the CPU oracle."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core import render_cpu as rc
from studio.core.texture import Projector, Texturer
from studio.render.compositor import RENDER_MODES, ComposeOptions, Compositor

W, H = 200, 160


@pytest.fixture(scope="module")
def scene(synthetic_set, synthetic_model):
    """A frame of the synthetic set, its shape moved into a (W, H) canvas, the model's
    parameters of it, and a manipulated shape and appearance."""
    images, shapes, _, _ = synthetic_set
    model = synthetic_model
    img = images[3]
    pts = shapes[3]
    canvas = np.zeros((H, W, 3), np.uint8)
    h, w = min(H, img.shape[0]), min(W, img.shape[1])
    canvas[:h, :w] = img[:h, :w]
    proj = Projector(model)
    lam = proj(canvas, pts)
    values = proj.last_values.copy()
    p, q = model.shape.project(pts)
    out_pts = model.shape_instance(1.5 * p, q)
    out_lam = 1.5 * lam
    return model, canvas, pts, lam, values, out_pts, out_lam


def test_options_are_checked():
    assert RENDER_MODES == ("video", "model")
    assert ComposeOptions().mode == "video"
    with pytest.raises(ValueError, match="render mode"):
        ComposeOptions(mode="paper")
    with pytest.raises(ValueError, match="colour_match"):
        ComposeOptions(colour_match="hist")
    with pytest.raises(ValueError, match="background"):
        ComposeOptions(background=(0, 300, 0))


@pytest.mark.parametrize(
    "opts",
    [
        ComposeOptions(mode="model"),
        ComposeOptions(mode="model", feather_px=7.0, colour_match="meanstd"),
        ComposeOptions(mode="model", background=(10, 200, 30)),
        ComposeOptions(mode="model", detail=1.0, colour_match="mean"),
    ],
)
def test_model_mode_is_render_composited_bit_for_bit(scene, opts):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    tex = Texturer(model)
    detail = tex.residual(values, lam, opts.detail) if opts.detail > 0 else None
    expect = rc.render_composited(
        tex(out_lam, detail),
        model.base.base_points,
        model.template.triangles,
        out_pts,
        canvas,
        feather_px=opts.feather_px,
        colour_match=opts.colour_match,
        background=opts.background,
    )
    with Compositor(model, (W, H), renderer="cpu", options=opts) as comp:
        assert comp.name == "cpu" and comp.info().startswith("model")
        out = comp.compose(canvas, pts, out_pts, out_lam, lam, values)
    assert out.dtype == np.uint8 and out.shape == (H, W, 3)
    assert np.array_equal(out, expect)
    assert out is not canvas and not np.shares_memory(out, canvas)


def test_model_mode_without_canvas_draws_on_the_background(scene):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    opts = ComposeOptions(mode="model", background=(0, 0, 255))
    with Compositor(model, (W, H), renderer="cpu", options=opts) as comp:
        out = comp.compose(None, None, out_pts, out_lam)
        with_canvas = comp.compose(canvas, pts, out_pts, out_lam)
    assert np.array_equal(out, with_canvas)  # a plain background ignores the canvas
    assert tuple(out[0, 0]) == (0, 0, 255)


def test_compose_checks_its_inputs(scene):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    with Compositor(model, (W, H), renderer="cpu", options=ComposeOptions(mode="model")) as c:
        with pytest.raises(ValueError, match="canvas must be"):
            c.compose(canvas[:10], pts, out_pts, out_lam)
        with pytest.raises(ValueError, match="out_points"):
            c.compose(canvas, pts, out_pts[:5], out_lam)
        with pytest.raises(ValueError, match="out_appearance"):
            c.compose(canvas, pts, out_pts, out_lam[:1])
    with pytest.raises(ValueError, match="renderer"):
        Compositor(model, (W, H), renderer="vulkan")


@pytest.mark.gl
def test_model_mode_gl_matches_cpu(scene):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    opts = ComposeOptions(mode="model", feather_px=5.0)
    with Compositor(model, (W, H), renderer="gl", options=opts) as g:
        if g.name != "gl":
            pytest.skip(f"no EGL OpenGL context: {g.notes}")
        out_gl = g.compose(canvas, pts, out_pts, out_lam)
    with Compositor(model, (W, H), renderer="cpu", options=opts) as c:
        out_cpu = c.compose(canvas, pts, out_pts, out_lam)
    diff = np.abs(out_gl.astype(int) - out_cpu.astype(int))
    assert diff.max() <= 2  # tests/render/test_gl.py's bound for the 8-bit composite
