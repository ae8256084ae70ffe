"""The appearance change at the inner lips when the mouth is drawn as strips and opens past
the frame's (studio.core.render_video.change_for, FillSource.mouth_opening): the strips are
drawn without the change, so the change must fall to 0 at their edge. (Before, the lips'
texels next to the strips carried the full change, the interior's too through the
low-pass: speaker-a's frame 94 at appearance gain 2 showed the inner-lip polygon as a white
outline.)"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt, gaussian_filter

from studio.core import render_video as rv
from studio.core.render_cpu import rasterise_triangles

SHIFT = np.array([0.3, 0.25, 0.2])
"""The change the fake model's one mode makes, the same on every texel (a brightening)."""

CANVAS = (120, 100, 90)


class _FakeTexturer:
    """A Texturer's synthesis attributes with one chosen mode."""

    def __init__(self, shape: tuple[int, int]):
        hb, wb = shape
        self.mean = np.full((hb, wb, 3), 0.5, np.float32)
        self.shape = self.mean.shape
        self.modes = np.broadcast_to(SHIFT, (hb, wb, 3)).astype(np.float32).reshape(1, -1)


def _mouth_polygon(model) -> np.ndarray:
    """The base frame's inner-lip polygon (iBUG order: corner, upper lip, corner, lower)."""
    g = model.template.groups["mouth_inner"]
    return model.base.base_points[list(g)]


def _polygon_distance(poly: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """OpenCV's signed distance of each pixel centre from ``poly``, 0 inside."""
    c = poly.astype(np.float32).reshape(-1, 1, 2)
    h, w = shape
    d = np.array(
        [[cv2.pointPolygonTest(c, (float(x), float(y)), True) for x in range(w)] for y in range(h)]
    )
    return np.maximum(-d, 0.0)


@pytest.fixture(scope="module")
def scene(synthetic_model):
    """A flat canvas (it has no edge of its own) with the face at 4x the base frame and the
    mouth opened 1.5x (the lower inner lip, the outer lower lip and the chin moved down);
    the CPU video renderer over a model whose appearance change is the flat ``SHIFT``."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src = model.base.base_points * 4 + [40, 30]
    h, w = int(src[:, 1].max()) + 60, int(src[:, 0].max()) + 40
    canvas = np.empty((h, w, 3), np.uint8)
    canvas[:] = CANVAS
    renderer = rv.VideoRenderer(
        model, (w, h), SimpleNamespace(fill=True), _FakeTexturer(model.base.shape)
    )
    o = renderer.mesh.strips._opening(src, renderer.mesh.strips.sign)
    dst = src.copy()
    dst[[g[5], g[6], g[7]], 1] += 0.5 * o
    dst[[55, 56, 57, 58, 59], 1] += 0.5 * o.mean()
    dst[[5, 6, 7, 8, 9, 10, 11], 1] += 0.25 * o.mean()
    assert renderer.fill_source.mouth_opening(src, dst) == 1.0
    out = renderer(canvas, src, dst, np.array([1.0]), np.array([0.0]))
    return model, renderer, canvas, src, dst, out


def _strip_pixels(renderer, src, dst, shape) -> np.ndarray:
    """(h, w) bool: the output pixels the mouth's strips and gap cover."""
    mesh = renderer.mesh.frame(src, dst)
    kind = renderer.mesh.kind
    n = len(mesh.dst)
    lab = rasterise_triangles(
        mesh.dst.reshape(-1, 2), np.arange(3 * n, dtype=np.int32).reshape(n, 3), shape
    )
    return (lab >= 0) & np.isin(kind[np.maximum(lab, 0)], (1, 2))


def test_the_change_falls_to_zero_at_the_strips_edge(scene):
    """On a flat canvas the output is the canvas plus the change: the strips are the canvas
    exactly, and nowhere (the lip pixels touching them included) does the output step
    between neighbouring pixels by more than the fade's steepest slope (smoothstep: 1.5 /
    its width, ``MOUTH_FADE`` of the face size, 4 px a texel here) allows. Before, the
    lips got the full change (76 / 64 / 51 levels) up to the strips: the inner-lip polygon
    drawn as a bright outline."""
    model, renderer, canvas, src, dst, out = scene
    strips = _strip_pixels(renderer, src, dst, canvas.shape[:2])
    assert strips.sum() > 2000
    diff = out.astype(np.int64) - canvas
    assert np.array_equal(out[strips], canvas[strips])
    near = cv2.dilate(strips.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    near &= ~strips
    assert near.sum() > 300
    full = np.floor(np.clip(np.array(CANVAS) / 255.0 + SHIFT, 0, 1) * 255 + 0.5) - CANVAS
    assert np.all(full >= 50)  # what the step was
    width_px = rv.MOUTH_FADE * rv.face_size(model.base.base_points) * 4.0
    slope = int(np.ceil(1.5 * full.max() / width_px)) + 1  # (+1: rounding)
    assert slope < 0.4 * full.min()  # (17 levels a pixel: a ramp, not the step)
    assert np.abs(diff[near]).max() <= slope
    assert np.abs(np.diff(diff, axis=0)).max() <= slope
    assert np.abs(np.diff(diff, axis=1)).max() <= slope
    # the face far from the mouth and from the face's border: the full change
    far = cv2.distanceTransform((~strips).astype(np.uint8), cv2.DIST_L2, 5) > 2 * width_px
    face = rasterise_triangles(src, np.asarray(model.template.triangles), canvas.shape[:2])
    inside = cv2.distanceTransform((face >= 0).astype(np.uint8), cv2.DIST_L2, 5)
    deep = inside > rv.EDGE_FADE * rv.face_size(model.base.base_points) * 4.0 + 8
    assert (far & deep).sum() > 1000
    assert np.abs(diff[far & deep] - full).max() <= 1


def test_the_change_rises_from_the_strips_edge_as_the_fade(scene):
    """The renderer's change for a mouth opened past the frame is the independent
    computation: the shift low-passed inside the mask (scipy's Gaussian, normalised by the
    mask's), times the border's fade and a smoothstep of the distance from the inner-lip
    polygon (OpenCV's) over ``MOUTH_FADE`` of the face size."""
    model, renderer, *_ = scene
    delta, _ = renderer.fill_source.change(np.array([1.0]), np.array([0.0]), False, 1.0)
    mask = np.asarray(model.base.mask, bool)
    d_in = _polygon_distance(_mouth_polygon(model), mask.shape)
    inner = d_in == 0
    assert inner.sum() > 20
    fs = rv.face_size(model.base.base_points)
    m = mask.astype(np.float64)
    sigma = rv.CHANGE_SIGMA * fs
    norm = gaussian_filter(m, sigma, mode="constant")
    low = np.stack(
        [gaussian_filter(SHIFT[j] * m, sigma, mode="constant") for j in range(3)], axis=-1
    )
    low = np.where((m > 0)[..., None], low / np.maximum(norm, 1e-9)[..., None], 0.0)
    d_edge = distance_transform_edt(mask)
    ss = rv.smoothstep
    fade = ss((d_edge - 0.5) / (rv.EDGE_FADE * fs)) * ss(d_in / (rv.MOUTH_FADE * fs))
    expect = low * fade[..., None]
    # (cv2's border distance, 5x5 precise, differs from the exact one by < 0.1 px)
    assert np.abs(delta - expect).max() < 5e-3
    assert np.all(delta[inner] == 0)
    ring = (d_in > 0) & (d_in < 0.4 * rv.MOUTH_FADE * fs) & (d_edge > rv.EDGE_FADE * fs + 2)
    assert ring.sum() > 20
    assert (delta[ring] < 0.5 * SHIFT).all()  # faded next to the mouth


def test_without_the_strips_the_change_is_the_renderers_own(synthetic_model):
    """The plain warp (no fill: the inner mouth is the face's triangles, drawn with the
    change) keeps the change as it was, the mouth's texels included, whichever change the
    renderer is given (the GL pass passes ``change_for``'s default, made for the strips)."""
    model = synthetic_model
    tex = _FakeTexturer(model.base.shape)
    inner = _polygon_distance(_mouth_polygon(model), model.base.shape) == 0
    assert inner.sum() > 20
    lam = (np.array([1.0]), np.array([0.0]), False, 1.0)
    renderer = rv.VideoRenderer(model, (400, 400), SimpleNamespace(fill=False), tex)
    assert renderer.mesh.strips is None
    for change in (renderer.change, rv.change_for(model, tex)):
        source = rv.FillSource(model, renderer.mesh, change)
        assert source.change.inner is None
        delta, _ = source.change(*lam)
        assert (np.abs(delta[inner] - SHIFT) < 1e-3).all()
    # with the strips, the renderer's change is change_for's, made once
    filled = rv.VideoRenderer(model, (400, 400), SimpleNamespace(fill=True), tex)
    assert filled.fill_source.change is filled.change
    # to float32 rounding, not bit for bit: two changes built apart may round the last bit
    # apart (numpy's SIMD loops depend on the arrays' alignment; seen in CI: 6e-8)
    np.testing.assert_allclose(
        filled.change(*lam)[0], rv.change_for(model, tex)(*lam)[0], rtol=0, atol=1e-6
    )
    assert np.all(filled.change(*lam)[0][inner] == 0)


def test_the_fade_follows_the_gap_and_a_closing_mouth_keeps_the_change(scene):
    """The fade is on in full once the gap's half height reaches ``MOUTH_OPEN_RAMP`` of the
    face size, rises smoothly from none (no gap), and a mouth closed past the frame's (gain
    0.5: the change at the lips' edge covers the teeth) keeps the change as it was."""
    model, renderer, canvas, src, dst, _ = scene
    fs_src = renderer.fill_source
    g = model.template.groups["mouth_inner"]
    lower = [g[5], g[6], g[7]]
    ramp = rv.MOUTH_OPEN_RAMP * rv.face_size(src)
    n = renderer.mesh.strips._normal(src, renderer.mesh.strips.sign)  # across the mouth
    values = []
    for half in np.linspace(0.0, 1.2 * ramp, 13):
        d = src.copy()
        d[lower] += 2 * half * n
        values.append(fs_src.mouth_opening(src, d))
    values = np.array(values)
    t = np.linspace(0.0, 1.2, 13)
    np.testing.assert_allclose(values, rv.smoothstep(t), atol=1e-6)
    assert values[0] == 0.0 and values[-1] == 1.0
    shut = src.copy()
    shut[lower, 1] -= 0.5 * renderer.mesh.strips._opening(src, renderer.mesh.strips.sign)
    assert fs_src.mouth_opening(src, shut) == 0.0
    lam = (np.array([1.0]), np.array([0.0]))
    mesh = renderer.mesh.frame(src, shut, canvas)
    delta, _ = fs_src(canvas, src, shut, mesh, *lam)
    plain, _ = rv.change_for(model, _FakeTexturer(model.base.shape), fill=False)(*lam, False)
    np.testing.assert_allclose(delta, plain, rtol=0, atol=1e-6)  # float32 rounding (above)
