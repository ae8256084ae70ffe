"""The moderngl renderer against its CPU oracle (studio.core.render_cpu).

Thresholds were set after measuring on Mesa llvmpipe over 60 random scenes: coverage
differed in 7 of 900,000 covered pixels (centres within a rounding error of an edge), the
float render by at most 2.2e-4, the 8-bit render by at most one level, and the composited
8-bit frame by at most two levels (in 4 pixels per million; 8-bit blending in the GL path).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from studio.core import render_cpu as rc
from studio.core.template import delaunay_template

pytestmark = pytest.mark.gl

W, H = 320, 240


@pytest.fixture(scope="module")
def ctx(gl_ctx):
    return gl_ctx


@pytest.fixture
def renderer(ctx):
    from studio.render.gl import GLRenderer

    r = GLRenderer(W, H, ctx=ctx)
    yield r
    r.release()


def _scene(seed):
    """A random mesh and texture; dst rotated, scaled, perturbed, sometimes out of frame."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(12, 40))
    tex_pts = rng.uniform(8, 110, (n, 2))
    tri = delaunay_template(tex_pts).triangles
    tex = rng.random((120, 120, 3)).astype(np.float32)
    if seed % 2:
        tex = cv2.GaussianBlur(tex, (0, 0), 1.5)
    mask = rc.rasterise_triangles(tex_pts, tri, (120, 120)) >= 0
    ang = rng.uniform(-np.pi, np.pi)
    s = rng.uniform(0.5, 2.5)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) * s
    if seed % 3 == 0:  # partly outside the frame
        c = rng.choice([0.0, W]), rng.uniform(0, H)  # centred on the left or right edge
    else:
        c = rng.uniform([80, 60], [W - 80, H - 60])
    dst = (tex_pts - 60) @ rot.T + c + rng.normal(0, 1.5, tex_pts.shape)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 2)
    return tex, mask, tex_pts, tri, dst, frame


def _coverage_ok(gl_cov, cpu_cov):
    """Coverage may differ only in a handful of pixels, each on the mesh outline."""
    differ = gl_cov != cpu_cov
    assert differ.sum() <= max(2, 1e-4 * cpu_cov.sum())
    outline = cv2.morphologyEx(cpu_cov.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3)))
    assert np.all(outline[differ] > 0)


SEEDS = list(range(12))


@pytest.mark.parametrize("seed", SEEDS)
def test_render_matches_cpu(renderer, seed):
    tex, mask, tex_pts, tri, dst, _ = _scene(seed)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    rgb, cov = renderer.render(dst)
    crgb, ccov = rc.render_face(tex, tex_pts, tri, dst, (H, W), tex_mask=mask)
    assert rgb.dtype == np.float32 and cov.shape == (H, W)
    _coverage_ok(cov, ccov)
    both = (cov > 0) & (ccov > 0)
    assert both.sum() > 500
    assert np.abs(rgb[both] - crgb[both]).max() < 1e-3
    assert np.all(rgb[cov == 0] == 0)
    rgb8, cov8 = renderer.render(dst, dtype=np.uint8)
    assert np.array_equal(cov8, cov)
    diff8 = np.abs(rgb8.astype(int) - np.floor(crgb * 255 + 0.5).astype(int))[both]
    assert diff8.max() <= 1


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mode", ["none", "mean", "meanstd"])
def test_render_composited_matches_cpu(renderer, seed, mode):
    tex, mask, tex_pts, tri, dst, frame = _scene(seed)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    out = renderer.render_composited(dst, frame, feather_px=5.0, colour_match=mode)
    ref = rc.render_composited(tex, tex_pts, tri, dst, frame, 5.0, mode, tex_mask=mask)
    diff = np.abs(out.astype(int) - ref)
    assert diff.max() <= 2
    assert (diff > 1).mean() < 1e-4
    assert diff.mean() < 0.05
    _, ccov = rc.render_face(tex, tex_pts, tri, dst, (H, W), tex_mask=mask)
    assert np.array_equal(out[ccov == 0], frame[ccov == 0])  # exactly the frame outside


def test_band_statistics_match_cpu(renderer):
    tex, mask, tex_pts, tri, dst, frame = _scene(4)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    got = renderer.band_statistics(dst, frame, 6.0)
    rgb, cov = rc.render_face(tex, tex_pts, tri, dst, (H, W), tex_mask=mask)
    d = rc.face_distance(dst, tri, (H, W), 7.0)
    band = (cov > 0) & (d <= 6.0)
    expect = rc.band_statistics(rgb[band], frame[band] / 255.0)
    for g, e in zip(got, expect):
        np.testing.assert_allclose(g, e, atol=2e-4)
    assert renderer.band_statistics(dst + 5000.0, frame, 6.0) is None


def test_plain_background_and_reuse(renderer):
    tex, mask, tex_pts, tri, dst, frame = _scene(5)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    # a big face first, then a small one: nothing stale may survive in the output
    renderer.render_composited(dst * 1.5 - 40, frame, 4.0)
    small = 0.5 * (dst - dst.mean(0)) + dst.mean(0)
    out = renderer.render_composited(small, None, 4.0, background=(20, 40, 60))
    ref = rc.render_composited(
        tex,
        tex_pts,
        tri,
        small,
        None,
        4.0,
        tex_mask=mask,
        background=(20, 40, 60),
        out_shape=(H, W),
    )
    assert np.abs(out.astype(int) - ref).max() <= 2
    # plain background with the frame as the colour-matching reference
    out = renderer.render_composited(small, frame, 4.0, "mean", background=(0, 0, 0))
    ref = rc.render_composited(tex, tex_pts, tri, small, frame, 4.0, "mean", mask, (0, 0, 0))
    assert np.abs(out.astype(int) - ref).max() <= 2
    rgb, cov = renderer.render(small, frame=frame)
    crgb, ccov = rc.render_face(tex, tex_pts, tri, small, (H, W), tex_mask=mask)
    assert np.abs(rgb[cov == 0] - frame[cov == 0] / 255.0).max() < 1e-6
    assert np.abs(rgb[cov > 0] - crgb[cov > 0]).max() < 1e-3
    assert renderer.render_composited(dst + 5000.0, frame).tobytes() == frame.tobytes()
    with pytest.raises(ValueError, match="needs the original frame"):
        renderer.render_composited(dst, None, colour_match="mean")
    with pytest.raises(ValueError, match="frame must be"):
        renderer.render_composited(dst, frame[:10])


def test_folded_mesh_resolves_like_cpu(renderer):
    """Where triangles overlap the lowest-numbered one wins on both renderers."""
    tex, mask, tex_pts, tri, dst, frame = _scene(7)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    folded = dst.copy()
    v = int(np.argmin(np.linalg.norm(dst - dst.mean(0), axis=1)))
    folded[v] += 0.6 * (dst.max(0) - dst.min(0))
    assert rc.folded_triangles(folded, tri, tex_pts).any()
    rgb, cov = renderer.render(folded)
    crgb, ccov = rc.render_face(tex, tex_pts, tri, folded, (H, W), tex_mask=mask)
    _coverage_ok(cov, ccov)
    both = (cov > 0) & (ccov > 0)
    assert np.abs(rgb[both] - crgb[both]).max() < 1e-3
    out = renderer.render_composited(folded, frame, 4.0, "meanstd")
    ref = rc.render_composited(tex, tex_pts, tri, folded, frame, 4.0, "meanstd", mask)
    assert np.abs(out.astype(int) - ref).max() <= 2


def test_uint8_texture_and_texture_updates(renderer):
    tex, mask, tex_pts, tri, dst, _ = _scene(8)
    tex8 = np.floor(tex * 255 + 0.5).astype(np.uint8)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex8, mask)
    rgb, cov = renderer.render(dst)
    crgb, _ = rc.render_face(tex8, tex_pts, tri, dst, (H, W), tex_mask=mask)
    both = cov > 0
    assert np.abs(rgb[both] - crgb[both]).max() < 1e-3
    renderer.set_texture(1.0 - tex, mask)  # same size: rewritten in place
    rgb2, _ = renderer.render(dst)
    crgb2, _ = rc.render_face(1.0 - tex, tex_pts, tri, dst, (H, W), tex_mask=mask)
    assert np.abs(rgb2[both] - crgb2[both]).max() < 1e-3


def test_on_screen_path_with_flip_matches_offscreen(ctx, renderer):
    """The Qt-widget path: frame quad + face into a target with image row 0 at the top."""
    import moderngl

    tex, mask, tex_pts, tri, dst, frame = _scene(10)
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    expect = renderer.render_composited(dst, frame, 4.0)
    drawer = renderer.drawer
    frame_tex = ctx.texture((W, H), 3, frame.tobytes())
    frame_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
    colour = ctx.texture((W, H), 3)
    depth = ctx.depth_renderbuffer((W, H))
    target = ctx.framebuffer([colour], depth)
    try:
        target.use()
        target.clear(depth=1.0)
        drawer.draw_frame(target, frame_tex, flip_y=True)
        drawer.set_points(dst)
        drawer.draw_face(target, (W, H), "composite", feather_px=4.0, flip_y=True)
        got = np.frombuffer(target.read(components=3, alignment=1), np.uint8).reshape(H, W, 3)
        got = got[::-1]  # window rows run bottom-up
        diff = np.abs(got.astype(int) - expect)
        assert diff.max() <= 1
        assert (diff > 0).mean() < 1e-3
    finally:
        for o in (target, colour, depth, frame_tex):
            o.release()


def test_shaders_and_bad_meshes(renderer):
    from studio.render.gl import MAX_BOUNDARY_EDGES, load_shader

    src = load_shader("face_composite.frag.glsl")
    assert "#include" not in src and "boundary_distance" in src
    assert f"MAX_BOUNDARY_EDGES {MAX_BOUNDARY_EDGES}" in load_shader("boundary.glsl")
    tex, mask, tex_pts, tri, dst, _ = _scene(1)
    with pytest.raises(ValueError, match="outside"):
        renderer.set_mesh(tex_pts, tri + len(tex_pts))
    renderer.set_mesh(tex_pts, tri)
    renderer.set_texture(tex, mask)
    with pytest.raises(ValueError, match="dst_points must be"):
        renderer.render(dst[:-1])
    with pytest.raises(ValueError, match="NaN"):
        renderer.render(dst * np.nan)


def test_two_renderers_in_one_thread_each_use_their_own_context():
    """GUI panels each own a standalone context in the GUI thread: creating, using and
    releasing one must not make another read back stale or wrong pixels."""
    from studio.core.render_cpu import render_composited
    from studio.render.gl import GLRenderer, GLUnavailable

    try:
        a = GLRenderer(W, H)
    except GLUnavailable as e:
        pytest.skip(f"no EGL OpenGL context: {e}")
    tex, mask, tex_pts, tri, dst, frame = _scene(3)
    a.set_mesh(tex_pts, tri)
    a.set_texture(tex, mask)
    b = GLRenderer(W, H)  # creating b makes b current
    b.set_mesh(tex_pts, tri)
    b.set_texture(np.ascontiguousarray(tex[::-1]), np.ascontiguousarray(mask[::-1]))
    ref_a = render_composited(tex, tex_pts, tri, dst, frame, 4.0, tex_mask=mask)
    got_a = a.render_composited(dst, frame, 4.0)  # a must draw in its own context
    assert np.abs(got_a.astype(int) - ref_a).max() <= 2
    got_b = b.render_composited(dst, frame, 4.0)
    assert np.abs(got_b.astype(int) - got_a).max() > 10  # b really drew its own texture
    b.release()
    again = a.render_composited(dst, frame, 4.0)  # after b's release
    np.testing.assert_array_equal(again, got_a)
    a.release()
