"""The compositor (studio.render.compositor): model mode against the CPU renderer it wraps,
video mode against its definition, GL against the CPU oracle."""

from __future__ import annotations

import cv2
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


# ---------------------------------------------------------------------------- video mode
def test_video_mode_is_the_default_and_gain_one_is_the_canvas(scene):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    p, q = model.shape.project(pts)
    tracked = model.shape_instance(p, q)  # a tracked shape lies in the model's space
    with Compositor(model, (W, H), renderer="cpu") as comp:
        assert comp.options.mode == "video" and comp.info().startswith("video")
        out = comp.compose(canvas, tracked, tracked.copy(), lam, lam.copy())
        assert np.array_equal(out, canvas) and out is not canvas
        moved = comp.compose(canvas, tracked, out_pts, out_lam, lam)
        assert np.abs(moved.astype(int) - canvas).max() > 20
        with pytest.raises(ValueError, match="canvas"):
            comp.compose(None, tracked, out_pts, out_lam, lam)
        with pytest.raises(ValueError, match="canvas_points"):
            comp.compose(canvas, None, out_pts, out_lam, lam)
        with pytest.raises(ValueError, match="canvas_appearance"):
            comp.compose(canvas, tracked, out_pts, out_lam)


def test_gl_falls_back_to_the_cpu_with_a_note(scene, monkeypatch):
    import studio.render.gl as gl

    def fail():
        raise gl.GLUnavailable("no EGL here")

    monkeypatch.setattr(gl, "create_context", fail)
    model = scene[0]
    for mode in RENDER_MODES:
        with Compositor(model, (W, H), options=ComposeOptions(mode=mode)) as comp:
            assert comp.name == "cpu"
            assert comp.notes == ["OpenGL unavailable (no EGL here); rendered on the CPU"]


@pytest.mark.gl
def test_video_mode_gl_matches_the_cpu_oracle(scene, gl_ctx):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    p, q = model.shape.project(pts)
    tracked = model.shape_instance(p, q)
    rng = np.random.default_rng(3)
    cpu = Compositor(model, (W, H), renderer="cpu")
    gpu = Compositor(model, (W, H), renderer="gl", ctx=gl_ctx)
    assert gpu.name == "gl"
    try:
        same = gpu.compose(canvas, tracked, tracked.copy(), lam, lam.copy())
        assert np.abs(same.astype(int) - canvas).max() <= 1
        n_diff = n_px = 0
        for g in (0.5, 1.5, 2.0, 2.5):
            pose = q + rng.normal(0, 0.01, 4) * [1, 1, 5, 5]  # pose gain: the face moves
            dst = model.shape_instance(g * p, pose)
            lam_out = g * lam + rng.normal(0, 0.3, lam.shape)
            a = cpu.compose(canvas, tracked, dst, lam_out, lam)
            b = gpu.compose(canvas, tracked, dst, lam_out, lam)
            d = np.abs(a.astype(int) - b.astype(int))
            # the GL pass filters with the texture unit (8-bit fractions and results on
            # llvmpipe): measured, half the changed pixels one level off, about one in
            # 1,000 two levels (0.6-1.2 in 1,000 over the appearance change's low-pass
            # sigma 0-0.02); a centre within a rounding error of an edge may also pick the
            # other triangle of the (continuous) warp
            assert d.max() <= 2
            changed = (a != canvas).any(axis=2)
            n_diff += int((d > 1).any(axis=2).sum())
            n_px += int(changed.sum())
            assert d[changed].mean() <= 0.5
        assert n_px > 5000 and n_diff <= 2e-3 * n_px
    finally:
        cpu.close()
        gpu.close()


@pytest.mark.parametrize("renderer", ["cpu", pytest.param("gl", marks=pytest.mark.gl)])
def test_video_mode_with_the_face_half_out_of_the_frame(scene, renderer):
    model, canvas, pts, lam, values, out_pts, out_lam = scene
    p, q = model.shape.project(pts)
    tracked = model.shape_instance(p, q)
    shift = np.array([-tracked[:, 0].mean(), H - tracked[:, 1].mean()])  # centre on a corner
    edge, moved = tracked + shift, out_pts + shift
    with Compositor(model, (W, H), renderer=renderer) as comp:
        if comp.name != renderer:
            pytest.skip(f"no EGL OpenGL context: {comp.notes}")
        same = comp.compose(canvas, edge, edge.copy(), lam, lam.copy())
        assert np.abs(same.astype(int) - canvas).max() <= (0 if renderer == "cpu" else 1)
        out = comp.compose(canvas, edge, moved, out_lam, lam)
        changed = (out != canvas).any(axis=2)
        assert changed.sum() > 200  # the visible quarter of the face is manipulated
        assert not changed[: H // 3, W // 2 :].any()  # far from the corner: untouched
        gone = comp.compose(canvas, edge - [400, 0], moved - [400, 0], out_lam, lam)
        assert np.array_equal(gone, canvas)  # a face wholly outside: the canvas


@pytest.mark.gl
def test_video_mode_gl_fills_stretched_eyes_as_the_oracle(scene, gl_ctx):
    """The GL program with the eye fill compiled in against the CPU oracle, on a face
    twice the base frame's size whose eyes open 3x wider."""
    from studio.core import render_video as rv

    model, _, _, lam, _, _, out_lam = scene
    w, h = 360, 300
    rng = np.random.default_rng(4)
    canvas = np.clip(rng.normal(128, 40, (h, w, 3)), 0, 255).astype(np.uint8)
    canvas = cv2.GaussianBlur(canvas, (0, 0), 1.0)
    tracked = model.base.base_points * 2 + [20, 20]
    dst = tracked.copy()
    groups = model.template.groups
    for eye in ("right_eye", "left_eye"):
        e = groups[eye]
        c = tracked[e].mean(0)
        dst[e, 1] = c[1] + (tracked[e, 1] - c[1]) * 3.0
    with Compositor(model, (w, h), renderer="gl", ctx=gl_ctx) as gpu:
        impl = gpu._impl
        mesh = impl.mesh.frame(tracked, dst, canvas)
        assert (mesh.weight[..., 1] > 0.9).any()
        delta, fill = impl.change(out_lam, lam, True)
        b = impl.draw(canvas, mesh, delta, fill)
    a = rv.render_video(canvas, mesh, delta, fill)
    d = np.abs(a.astype(int) - b.astype(int))
    both = np.concatenate([groups["right_eye"], groups["left_eye"]])
    eyes = np.isin(model.template.triangles, both).all(axis=1)
    filled = rc.rasterise_triangles(dst, model.template.triangles[eyes], (h, w)) >= 0
    assert filled.sum() > 100 and (a[filled] != canvas[filled]).any()
    assert d.max() <= 2 and d[filled].mean() <= 0.5
