"""The video-pixel renderer's CPU oracle (studio.core.render_video) against independent
computations on synthetic canvases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from studio.core import mouth_strips as ms
from studio.core import render_video as rv
from studio.core.render_cpu import rasterise_triangles
from studio.core.texture import Texturer

W, H = 360, 300
OFFSET = np.array([110.0, 80.0])  # the face in the canvas: the base frame moved by this


def _keys(x: np.ndarray, a: float) -> np.ndarray:
    """Keys' cubic convolution kernel, from its piecewise definition."""
    x = np.abs(x)
    return np.where(
        x <= 1,
        (a + 2) * x**3 - (a + 3) * x**2 + 1,
        np.where(x < 2, a * x**3 - 5 * a * x**2 + 8 * a * x - 4 * a, 0.0),
    )


def _bicubic_shift(img: np.ndarray, tx: float, ty: float, a: float = -0.5) -> np.ndarray:
    """img sampled at (x - tx, y - ty) by separable Keys convolution (edges repeated)."""
    out = img.astype(np.float64)
    for axis, t in ((1, tx), (0, ty)):
        i0 = int(np.floor(-t))
        f = -t - i0
        pad = [(0, 0)] * out.ndim
        pad[axis] = (4, 4)
        p = np.pad(out, pad, mode="edge")
        n = out.shape[axis]
        acc = np.zeros_like(out)
        for k in (-1, 0, 1, 2):
            sl = [slice(None)] * out.ndim
            sl[axis] = slice(4 + i0 + k, 4 + i0 + k + n)
            acc += _keys(k - f, a) * p[tuple(sl)]
        out = acc
    return out


def _linear_shift(img: np.ndarray, tx: float, ty: float) -> np.ndarray:
    """img (float64) sampled at (x - tx, y - ty) by separable linear interpolation."""
    out = img.astype(np.float64)
    for axis, t in ((1, tx), (0, ty)):
        i0 = int(np.floor(-t))
        f = -t - i0
        pad = [(0, 0)] * out.ndim
        pad[axis] = (4, 4)
        p = np.pad(out, pad, mode="edge")
        n = out.shape[axis]
        sl0 = [slice(None)] * out.ndim
        sl1 = [slice(None)] * out.ndim
        sl0[axis] = slice(4 + i0, 4 + i0 + n)
        sl1[axis] = slice(5 + i0, 5 + i0 + n)
        out = (1 - f) * p[tuple(sl0)] + f * p[tuple(sl1)]
    return out


def _shifted(img: np.ndarray, tx: float, ty: float) -> np.ndarray:
    """img (H, W, 3) uint8 sampled at (x - tx, y - ty) the way the video pass defines it:
    linear interpolation plus the fraction-weighted detail layer."""
    grey = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(np.float64)
    blur = cv2.GaussianBlur(grey.astype(np.uint8), (0, 0), rv.SHARPEN_SIGMA)
    detail = np.clip(np.round(grey - blur + 128), 0, 255) - 128
    fx, fy = (-tx) % 1.0, (-ty) % 1.0
    gain = rv.SHARPEN_GAIN * (fx * (1 - fx) + fy * (1 - fy))
    return _linear_shift(img, tx, ty) + gain * _linear_shift(detail[..., None], tx, ty)


def _dog_energy(grey: np.ndarray, mask: np.ndarray) -> float:
    g = grey.astype(np.float64)
    d = cv2.GaussianBlur(g, (0, 0), 1.0) - cv2.GaussianBlur(g, (0, 0), 2.0)
    return float((d[mask] ** 2).mean())


@pytest.fixture(scope="module")
def canvas():
    """Camera-like fine texture: noise blurred at 1 px on a gradient."""
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (H, W, 3)).astype(np.float32), (0, 0), 1.0)
    ramp = np.linspace(0.3, 0.7, W, dtype=np.float32)[None, :, None]
    img = np.clip(ramp + 0.12 * noise / noise.std(), 0, 1)
    return np.round(img * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def setup(synthetic_model):
    model = synthetic_model
    src = model.base.base_points + OFFSET
    return model, src, rv.RingMesh(model), Texturer(model)


def _render(setup, canvas, dst, lam_out=None, lam_c=None, fill=True):
    model, src, ring, tex = setup
    k = model.n_appearance_modes
    lam_out = np.zeros(k) if lam_out is None else lam_out
    lam_c = np.zeros(k) if lam_c is None else lam_c
    mesh = ring.frame(src, dst, canvas)
    change = rv.change_for(model, tex)
    use_fill = fill and bool((mesh.weight[..., 1] > 0).any())
    delta, fill_tex = change(lam_out, lam_c, use_fill)
    return rv.render_video(canvas, mesh, delta, fill_tex), mesh


def _inside(points: np.ndarray, triangles: np.ndarray, erode: int = 0) -> np.ndarray:
    m = (rasterise_triangles(points, triangles, (H, W)) >= 0).astype(np.uint8)
    if erode:
        m = cv2.erode(m, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8))
    return m.astype(bool)


def test_the_detail_layer(canvas):
    rgba = rv.sharp_rgba(canvas)
    assert rgba.dtype == np.uint8 and rgba.shape == (H, W, 4)
    assert np.array_equal(rgba[..., :3], canvas)
    grey = cv2.cvtColor(canvas, cv2.COLOR_RGB2GRAY).astype(np.float64)
    blur = cv2.GaussianBlur(grey.astype(np.uint8), (0, 0), rv.SHARPEN_SIGMA)
    expect = np.clip(grey - blur + 128, 0, 255)
    assert np.abs(rgba[..., 3] - expect).max() <= 0.5 + 1e-9  # rounding


def test_sharp_sampling_is_bilinear_plus_the_lost_detail(canvas):
    rgba = rv.sharp_rgba(canvas)
    yy, xx = np.mgrid[10 : H - 10, 10 : W - 10]
    for tx, ty in ((0.5, 0.0), (0.25, -0.75), (-1.3, 2.6), (0.0, 0.0), (2.0, -1.0)):
        got = rv.sample_sharp(rgba, xx.ravel() - tx, yy.ravel() - ty)
        expect = _shifted(canvas, tx, ty)[10 : H - 10, 10 : W - 10].reshape(-1, 3)
        assert np.abs(got - expect).max() < 1e-2
        if tx == int(tx) and ty == int(ty):  # on pixel centres: the frame itself
            rolled = np.roll(canvas, (int(ty), int(tx)), (0, 1))[10:-10, 10:-10]
            assert np.array_equal(got, rolled.reshape(-1, 3))


def test_gain_one_is_the_canvas_exactly(setup, canvas):
    model, src, _, _ = setup
    lam = np.linspace(-1, 1, model.n_appearance_modes)
    out, _ = _render(setup, canvas, src.copy(), lam, lam.copy())
    assert np.array_equal(out, canvas)


def test_translation_inside_is_the_shifted_frame_and_outside_untouched(setup, canvas):
    model, src, _, _ = setup
    t = np.array([0.5, 0.25])
    out, mesh = _render(setup, canvas, src + t)
    # deep inside the face every triangle moves rigidly: out(x) = canvas(x - t)
    inner = _inside(src, model.template.triangles, erode=4)
    expect = np.clip(np.floor(np.clip(_shifted(canvas, *t), 0, 255) + 0.5), 0, 255)
    assert np.abs(out[inner].astype(int) - expect[inner]).max() <= 1
    assert (out[inner] == expect[inner]).mean() > 0.99
    # outside the ring the canvas, untouched
    ring_mask = _inside(mesh.dst.reshape(-1, 2), np.arange(mesh.dst.size // 2).reshape(-1, 3))
    assert np.array_equal(out[~ring_mask], canvas[~ring_mask])
    assert (~ring_mask).sum() > 0.3 * W * H


def _mouth(model):
    g = model.template.groups["mouth_inner"]
    return np.nonzero(np.isin(model.template.triangles, g).all(axis=1))[0]


def test_a_fractional_shift_keeps_the_fine_detail(setup, canvas):
    model, src, _, _ = setup
    out, _ = _render(setup, canvas, src + [0.5, 0.5])
    inner = _inside(src, model.template.triangles, erode=6)
    grey = lambda a: a.astype(np.float64) @ [0.299, 0.587, 0.114]  # noqa: E731
    ratio = _dog_energy(grey(out), inner) / _dog_energy(grey(canvas), inner)
    assert 0.99 <= ratio <= 1.03
    # what bilinear sampling would have kept (why the kernel is bicubic)
    bil = cv2.warpAffine(
        canvas, np.float64([[1, 0, 0.5], [0, 1, 0.5]]), (W, H), flags=cv2.INTER_LINEAR
    )
    assert _dog_energy(grey(bil), inner) / _dog_energy(grey(canvas), inner) < 0.92


def test_no_seam_when_the_face_moves_against_the_head(setup, canvas):
    """Pose-gain-like motion (the face shifted by 4% and scaled by 5%): the displacement
    and the appearance change fall to zero continuously; no step in value or detail."""
    model, src, ring, _ = setup
    c = src.mean(0)
    dst = c + (src - c) * 1.05 + 0.04 * rv.face_size(src) * np.array([1.0, 0.5])
    k = model.n_appearance_modes
    out, mesh = _render(setup, canvas, dst, np.full(k, 0.8), np.zeros(k))
    cover = _inside(mesh.dst.reshape(-1, 2), np.arange(mesh.dst.size // 2).reshape(-1, 3))
    assert np.array_equal(out[~cover], canvas[~cover])
    # distance to the warped region's border, inside and outside
    d_in = cv2.distanceTransform(cover.astype(np.uint8), cv2.DIST_L2, 5)
    d_out = cv2.distanceTransform((~cover).astype(np.uint8), cv2.DIST_L2, 5)
    band_in = (d_in > 1) & (d_in <= 6)
    band_out = (d_out > 1) & (d_out <= 6)
    # no step in value: on a smooth canvas (so that noise does not drown it) the output's
    # mean colour changes across the border as the canvas's does
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    smooth = 100 + 0.3 * xx + 0.2 * yy + 20 * np.sin(xx / 13.0) * np.cos(yy / 17.0)
    smooth = np.round(np.repeat(smooth[..., None], 3, axis=2) * [1.0, 0.8, 0.6]).astype(np.uint8)
    sout, _ = _render(setup, smooth, dst, np.full(k, 0.8), np.zeros(k))
    step_out = sout[band_in].mean(0) - sout[band_out].mean(0)
    step_canvas = smooth[band_in].mean(0) - smooth[band_out].mean(0)
    assert np.abs(step_out - step_canvas).max() < 0.5  # levels
    # nor at the face's outline, inside the warp, where the appearance change ends: it
    # has faded to zero there (against the same warp without the change)
    plain, _ = _render(setup, smooth, dst, np.zeros(k), np.zeros(k))
    change = np.abs(sout.astype(float) - plain).max(axis=2)
    face = _inside(dst, model.template.triangles)
    d_face = cv2.distanceTransform(face.astype(np.uint8), cv2.DIST_L2, 5)
    assert change[face & (d_face <= 3)].mean() < 0.5  # 3.2 without the fade
    assert change[face].max() > 10  # the change is there, inside
    grey = lambda a: a.astype(np.float64) @ [0.299, 0.587, 0.114]  # noqa: E731
    e_in = _dog_energy(grey(out), band_in)
    e_out = _dog_energy(grey(out), band_out)
    e_ref = _dog_energy(grey(canvas), band_in)
    assert 0.95 <= e_in / e_ref <= 1.05
    assert 0.9 <= e_in / e_out <= 1.1
    # the manipulation is large inside (the test has teeth)
    inner = _inside(src, model.template.triangles, erode=3)
    assert np.abs(out.astype(float) - canvas)[inner].mean() > 5


def test_an_unchanged_appearance_is_not_synthesised_and_draws_the_same(setup, canvas, monkeypatch):
    """A shape gain alone leaves the appearance parameters as tracked: the change is zero
    without the modes' product (einsum not called; ~0.4 ms per 1080p frame), and the frame
    drawn with it is the one drawn with the product of the zero difference."""
    model, src, ring, tex = setup
    k = model.n_appearance_modes
    lam = np.linspace(-1.0, 1.0, k)
    change = rv.change_for(model, tex)
    calls = []
    real = np.einsum

    def counting(*a, **kw):
        calls.append(a[0])
        return real(*a, **kw)

    monkeypatch.setattr(np, "einsum", counting)
    delta, _ = change(lam, lam.copy(), False)
    assert calls == []
    assert delta.dtype == np.float32 and not delta.any() and not np.signbit(delta).any()
    moved, _ = change(1.5 * lam, lam, False)
    assert calls and moved.any()  # (a changed appearance still is)
    monkeypatch.undo()
    product = np.einsum("k,kn->n", np.zeros(k, np.float32), change.modes).reshape(change.shape)
    product = np.ascontiguousarray(np.repeat(product, 3 // product.shape[-1], axis=-1))
    assert product.shape == delta.shape
    dst = src.copy()
    dst[:, 1] += 0.6 * (dst[:, 1] - dst[:, 1].mean()) / 10.0  # a shape change
    mesh = ring.frame(src, dst, canvas)
    np.testing.assert_array_equal(
        rv.render_video(canvas, mesh, delta), rv.render_video(canvas, mesh, product)
    )


def test_the_appearance_change_is_added_in_the_base_frame(setup, canvas):
    model, src, _, _ = setup
    k = model.n_appearance_modes
    lo = np.linspace(-1.0, 1.0, k)
    lc = np.linspace(0.5, -0.2, k)
    out, _ = _render(setup, canvas, src.copy(), lo, lc)
    # expected: the canvas plus the model's change, where the edge fade is 1 (farther
    # than the band from the base mesh's border), outside the mouth's strips
    raw = model.appearance.image(lo) - model.appearance.image(lc)  # (hb, wb, c)
    delta = _lowpass_in_mask(raw, model.base.mask, rv.CHANGE_SIGMA * 128.0)
    band = rv.EDGE_FADE * rv.face_size(model.base.base_points)
    dist = cv2.distanceTransform(model.base.mask.astype(np.uint8), cv2.DIST_L2, 5)
    deep = dist > band + 2
    mouth = rasterise_triangles(
        model.base.base_points, model.template.triangles[_mouth(model)], model.base.shape
    )
    deep &= cv2.dilate((mouth >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    rows, cols = np.nonzero(deep)
    ox, oy = OFFSET.astype(int)
    got = out[rows + oy, cols + ox].astype(float)
    base = canvas[rows + oy, cols + ox] / 255.0
    expect = np.clip(np.floor(np.clip(base + delta[rows, cols], 0, 1) * 255 + 0.5), 0, 255)
    assert len(rows) > 1000
    assert np.abs(got - expect).max() <= 1
    assert np.abs(delta[rows, cols]).max() > 10 / 255  # the change is visible


def _lowpass_in_mask(img: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """scipy's Gaussian (truncated at 4 sigma) of the masked image over that of the mask."""
    from scipy.ndimage import gaussian_filter

    m = mask.astype(np.float64)
    norm = gaussian_filter(m, sigma, mode="constant")
    out = np.stack(
        [gaussian_filter(img[..., j] * m, sigma, mode="constant") for j in range(img.shape[-1])],
        axis=-1,
    )
    return np.where(mask[..., None], out / np.maximum(norm, 1e-9)[..., None], 0.0)


class _FakeTexturer:
    """A Texturer's synthesis attributes with chosen modes."""

    def __init__(self, mean: np.ndarray, modes: np.ndarray):
        self.mean = np.asarray(mean, np.float32)
        self.shape = self.mean.shape
        self.modes = np.asarray(modes, np.float32).reshape(len(modes), -1)


def test_the_appearance_change_keeps_its_smooth_part_and_drops_its_fine_texture(setup, canvas):
    """A change that is a colour shift plus the model's fine texture (a checkerboard of
    texels, as pores at the base frame's resolution): the renderers add the shift and drop
    the texture, so the frame's own fine detail is what it was, at any gain."""
    model, src, ring, _ = setup
    hb, wb = model.base.shape
    yy, xx = np.mgrid[:hb, :wb]
    checker = np.where((yy + xx) % 2 == 0, 1.0, -1.0)[..., None]
    shift = np.array([0.12, -0.05, 0.03])
    mode = shift[None, None, :] + 0.15 * checker  # (hb, wb, 3)
    fake = _FakeTexturer(np.full((hb, wb, 3), 0.5), mode[None])
    fs = rv.face_size(model.base.base_points)
    assert fs == pytest.approx(128.0)
    change = rv.change_for(model, fake)
    delta, _ = change(np.array([1.0]), np.array([0.0]), False)
    # deep inside the mask (beyond the fade and the blur's reach), the change is the shift
    dist = cv2.distanceTransform(model.base.mask.astype(np.uint8), cv2.DIST_L2, 5)
    deep = dist > rv.EDGE_FADE * fs + 4 * rv.CHANGE_SIGMA * fs + 2
    assert deep.sum() > 1000
    assert np.abs(delta[deep] - shift).max() < 1e-3
    # and it has a low-pass's value everywhere inside (the independent computation)
    expect = _lowpass_in_mask(mode, model.base.mask, rv.CHANGE_SIGMA * fs)
    expect *= change.fade[..., None]
    assert np.abs(delta - expect).max() < 2e-3
    # rendered over a still face: the fine band of the frame survives, the shift is added
    mesh = ring.frame(src, src.copy(), canvas)
    out = rv.render_video(canvas, mesh, delta, None)
    ox, oy = OFFSET.astype(int)
    rows, cols = np.nonzero(deep)
    got = out[rows + oy, cols + ox].astype(np.float64)
    base = canvas[rows + oy, cols + ox].astype(np.float64)
    assert np.abs((got - base).mean(0) - 255 * shift).max() < 1.0
    region = np.zeros((H, W), bool)
    region[rows + oy, cols + ox] = True

    def grey(img):
        return img.astype(np.float32) @ np.float32([0.299, 0.587, 0.114])

    ratio = _dog_energy(grey(out), region) / _dog_energy(grey(canvas), region)
    assert ratio == pytest.approx(1.0, abs=0.03)


def _mouth_scene(setup, canvas, open_px):
    """A canvas whose inner mouth holds a unique stripe pattern, and a manipulated shape
    with the lower inner lip moved down by ``open_px``."""
    model, src, _, _ = setup
    g = model.template.groups["mouth_inner"]
    img = canvas.copy()
    poly = src[[g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7]]]
    m = np.zeros((H, W), np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    yy, xx = np.mgrid[0:H, 0:W]
    stripes = np.where((yy // 2) % 2 == 0, 250, 30).astype(np.uint8)  # teeth-like rows
    img[m.astype(bool)] = stripes[m.astype(bool), None]
    dst = src.copy()
    lower = [g[5], g[6], g[7]]
    dst[lower, 1] += open_px
    # the outer lower lip and the chin follow
    dst[[55, 56, 57, 58, 59], 1] += open_px
    dst[[5, 6, 7, 8, 9, 10, 11], 1] += 0.5 * open_px
    return img, dst, m.astype(bool)


def test_the_mouth_opened_past_the_frame_does_not_stretch_its_teeth(setup, canvas):
    model, src, ring, _ = setup
    g = model.template.groups["mouth_inner"]
    o_c = float(np.mean(src[[g[7], g[6], g[5]], 1] - src[[g[1], g[2], g[3]], 1]))
    assert o_c > 3  # the synthetic mean face's mouth is a little open
    img, dst, _ = _mouth_scene(setup, canvas, 2.0 * o_c)
    out, mesh = _render(setup, img, dst)
    # the strip below the upper lip is the canvas's, not stretched: under the middle of
    # the upper lip, the rows of stripes just below it are the canvas's rows
    x = int(round(src[g[2], 0]))
    y_u = src[g[2], 1]
    f = ring.strips.split(img, src)[1]  # where the strips meet, a fraction of the opening
    assert ms.SPLIT_RANGE[0] <= f <= ms.SPLIT_RANGE[1]
    rows = np.arange(int(np.ceil(y_u)) + 1, int(np.floor(y_u + f * o_c)))
    assert len(rows) >= 2
    # (a stretched stripe would be ~200 levels off; the sharp sampling overshoots a few)
    assert (np.abs(out[rows, x].astype(int) - img[rows, x]) <= 8).mean() >= 0.9
    # the cavity colour is the darkest quarter of the interior
    assert np.allclose(np.round(mesh.cavity * 255), [30, 30, 30], atol=0.5)
    # no output pixel around the gap's middle holds a bright stripe (the gap reflects the
    # interior below the split only until it turns white)
    mid = ring.strips.vertices(src, dst, model.base.base_points, img)[1][7]
    gap = np.abs(np.arange(H)[:, None] - mid[1]) < o_c / 3
    gap = gap & (np.abs(np.arange(W)[None, :] - mid[0]) < 0.3 * abs(src[g[4], 0] - src[g[0], 0]))
    assert out[gap].max() < 120


def _tongue_scene(setup, canvas, open_px, tongue: bool):
    """A canvas mouth with upper teeth (white) down to a dark line at 30% of the opening,
    then a pink, textured tongue (or, ``tongue=False``, the lower teeth at once) and the
    lower teeth from 75% on; the manipulated shape opens it by ``open_px``."""
    model, src, _, _ = setup
    g = model.template.groups["mouth_inner"]
    img, dst, m = _mouth_scene(setup, canvas, open_px)
    up, low = src[[g[1], g[2], g[3]]], src[[g[7], g[6], g[5]]]
    yy = np.mgrid[0:H, 0:W][0].astype(np.float64)
    # the fraction of the way down at each pixel (the lips are near horizontal)
    y_u = np.interp(np.arange(W), up[:, 0], up[:, 1])[None, :]
    y_l = np.interp(np.arange(W), low[:, 0], low[:, 1])[None, :]
    t = (yy - y_u) / np.maximum(y_l - y_u, 1e-6)
    rng = np.random.default_rng(3)
    pink = np.array([205.0, 110.0, 115.0]) + rng.normal(0, 14, (H, W, 1))
    white = np.full((H, W, 3), 240.0)
    col = np.where((t < 0.27)[..., None], white, pink if tongue else white)
    col = np.where((np.abs(t - 0.3) < 0.04)[..., None], 25.0, col)
    col = np.where((t > 0.75)[..., None], white, col)
    img[m] = np.clip(np.round(col[m]), 0, 255).astype(np.uint8)
    return img, dst, m


def _gap_middle(setup, img, src, dst, out):
    """The output pixels around the gap's middle (a quarter of the output's gap high, the
    middle 40% of the mouth wide)."""
    model, _, ring, _ = setup
    g = model.template.groups["mouth_inner"]
    s, d, _, _ = ring.strips.vertices(src, dst, model.base.base_points, img)
    mid = d[7]
    gap_h = float(np.linalg.norm(d[4] - d[1]))
    yy, xx = np.mgrid[0:H, 0:W]
    width = abs(src[g[4], 0] - src[g[0], 0])
    return (np.abs(yy - mid[1]) <= gap_h / 8) & (np.abs(xx - mid[0]) <= 0.2 * width)


def test_the_gap_is_the_dark_between_the_rows_not_the_tongue_mirrored(setup, canvas):
    """Opened past the frame, the gap's middle is the cavity (the dark between the rows: its
    reflection ends where the canvas below the split brightens, ``CAVITY_LEVEL``, and the
    rest is the cavity colour), never the tongue reflected (which drew speaker-e's tongue
    twice, with a fold between) nor the lower teeth; the tongue is below the gap, the
    canvas's own, moved down with the lower lip."""
    model, src, _, _ = setup
    g = model.template.groups["mouth_inner"]
    o_c = float(np.mean(src[[g[7], g[6], g[5]], 1] - src[[g[1], g[2], g[3]], 1]))
    img, dst, m = _tongue_scene(setup, canvas, 2.5 * o_c, tongue=True)
    out, mesh = _render(setup, img, dst)
    mid = _gap_middle(setup, img, src, dst, out)
    assert mid.sum() >= 12
    px = out[mid].astype(np.float64)
    assert np.abs(np.median(px, axis=0) - mesh.cavity * 255).max() < 3
    assert px.min(axis=1).max() < 200  # no white (teeth) in it
    # the tongue (pink, R - G ~95) right above the lower strip's teeth, where the lower lip
    # took it: under the middle pair, from the output's lower inner lip up
    x = int(round(src[g[2], 0]))
    y_lo = float(dst[g[6], 1])
    rows = np.arange(int(np.ceil(y_lo - 0.7 * o_c)), int(np.floor(y_lo - 0.25 * o_c)))
    col = out[rows, x].astype(np.float64)
    assert len(rows) >= 4 and (col[:, 0] - col[:, 1] > 60).all()


def test_the_gap_is_the_cavity_colour_where_the_frame_shows_no_interior(setup, canvas):
    """Teeth meeting at a dark line (nothing of the interior below the split before the
    lower teeth): the gap's middle is the cavity colour, and has no teeth in it."""
    model, src, _, _ = setup
    g = model.template.groups["mouth_inner"]
    o_c = float(np.mean(src[[g[7], g[6], g[5]], 1] - src[[g[1], g[2], g[3]], 1]))
    img, dst, m = _tongue_scene(setup, canvas, 2.5 * o_c, tongue=False)
    out, mesh = _render(setup, img, dst)
    mid = _gap_middle(setup, img, src, dst, out)
    assert mid.sum() >= 12
    assert mesh.weight[..., 2].max() == pytest.approx(1.0)  # the middle is all cavity
    px = out[mid].astype(np.float64)
    assert px.min(axis=1).max() < 200
    assert np.abs(np.median(px, axis=0) - mesh.cavity * 255).max() < 30


def test_cavity_colour_is_the_darkest_quarter(setup, canvas):
    model, src, ring, _ = setup
    img, _, m = _mouth_scene(setup, canvas, 0.0)
    ys, xs = np.nonzero(m)
    img[ys, xs] = (200, 180, 160)
    dark = np.arange(len(ys)) % 5 == 0  # a fifth of the interior: the darkest quarter
    img[ys[dark], xs[dark]] = (40, 10, 20)  # is all of it and some of the rest
    col = ms.cavity_colour(img, src, ring.strips, np.zeros(3))
    n = len(ys) // 4
    expect = dark.sum() * np.array([40, 10, 20]) + (n - dark.sum()) * np.array([200, 180, 160])
    assert np.allclose(col * 255, expect / n, atol=0.5 + 200 * 0.02)
    # a closed mouth: the fallback
    shut = src.copy()
    g = model.template.groups["mouth_inner"]
    shut[g, 1] = src[g, 1].mean()
    assert np.array_equal(ms.cavity_colour(img, shut, ring.strips, np.ones(3)), np.ones(3))


def test_stretched_eyes_blend_in_the_model(setup, canvas):
    model, src, ring, tex = setup
    dst = src.copy()
    for eye in ("right_eye", "left_eye"):
        e = model.template.groups[eye]
        c = src[e].mean(0)
        dst[e, 1] = c[1] + (src[e, 1] - c[1]) * 2.5  # eyes opened 2.5x wider
    mesh = ring.frame(src, dst, canvas)
    w = mesh.weight[..., 1]
    assert w.max() == pytest.approx(1.0)
    eye_tris = np.isin(model.template.triangles, model.template.groups["right_eye"]).all(axis=1)
    assert eye_tris.sum() > 0
    # only eye triangles carry the fill
    kept = ring.template_index
    is_eye = np.isin(
        model.template.triangles[kept],
        np.concatenate([model.template.groups["right_eye"], model.template.groups["left_eye"]]),
    ).all(axis=1)
    assert (w[: len(kept)][~is_eye] == 0).all()
    assert (w[len(kept) :] == 0).all()
    # equal shapes: no fill
    assert (ring.frame(src, src, canvas).weight[..., 1] == 0).all()


def test_boundary_loop_walks_the_outline(synthetic_model):
    t = synthetic_model.template
    loop = rv.boundary_loop(t.triangles, synthetic_model.base.base_points)
    assert sorted(loop.tolist()) == sorted(t.outline.tolist())
    # consecutive vertices share a boundary edge
    edges = {tuple(sorted(e)) for e in rv.boundary_edges(t.triangles).tolist()}
    assert all(tuple(sorted((a, b))) in edges for a, b in zip(loop, np.roll(loop, -1)))


def test_the_strips_meet_at_the_darkest_line_across_the_mouth(synthetic_model):
    """Teeth (bright) meeting at a dark line 35% of the way down, with dark gaps between
    the teeth that must not count: the split lands on the line."""
    model = synthetic_model
    ring = rv.RingMesh(model)
    g = model.template.groups["mouth_inner"]
    src = model.base.base_points * 4 + [40, 30]  # a big mouth, 4x the base frame
    h, w = int(src[:, 1].max()) + 40, int(src[:, 0].max()) + 40
    img = np.full((h, w, 3), 235, np.uint8)
    up, low = src[[g[1], g[2], g[3]]], src[[g[7], g[6], g[5]]]
    line = up + 0.35 * (low - up)
    for a, b in zip(line[:-1], line[1:]):
        cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), (20,) * 3, 3)
    x0, x1 = int(src[g[0], 0]), int(src[g[4], 0])
    for x in range(x0, x1, 9):  # vertical gaps between teeth
        img[:, x : x + 2] = 25
    f = ring.strips.split(img, src)
    assert np.allclose(f, 0.35, atol=0.04)
    assert np.array_equal(ring.strips.split(None, src), np.full(3, 0.5))


def test_crossed_lips_are_drawn_touching(setup, canvas):
    model, src, ring, _ = setup
    g = model.template.groups["mouth_inner"]
    crossed = src.copy()
    up, low = [g[1], g[2], g[3]], [g[7], g[6], g[5]]
    mid = 0.5 * (src[up, 1] + src[low, 1])
    crossed[up, 1] = mid + 2.0  # the upper inner lip below the lower
    crossed[low, 1] = mid - 2.0
    fixed = ring.strips.uncross(crossed)
    assert np.allclose(fixed[up], fixed[low])
    assert np.allclose(fixed[up, 1], mid)
    assert (ring.strips._opening(fixed, ring.strips.sign) >= 0).all()
    assert ring.strips.uncross(src) is src  # nothing crossed: untouched
    # a crossed canvas shape at gain 1 is still the canvas, exactly
    _, _, rm, tex = setup
    out = rv.render_video(
        canvas, rm.frame(crossed, crossed.copy(), canvas), np.zeros((*tex.shape[:2], 3), np.float32)
    )
    assert np.array_equal(out, canvas)


@pytest.mark.realdata
def test_a_real_1080p_face_keeps_its_fine_detail_on_fractional_shifts(shared_video):
    """The figures SHARPEN_GAIN was chosen by: speaker-e's frame 60, the centre of the
    frame (the face), shifted by fractions of a pixel: 0.99-1.03 of the fine detail, within
    50 dB of a bicubic resampling (Keys, a = -0.6, which keeps 0.999); bilinear below 0.9."""
    from studio.io.video import VideoReader

    img = None
    with VideoReader(shared_video("speaker-e.mp4")) as rd:
        for i, _, frame in rd.frames():
            if i == 60:
                img = frame
                break
    assert img is not None
    h, w = img.shape[:2]
    crop = np.ascontiguousarray(img[h // 2 - 250 : h // 2 + 250, w // 2 - 200 : w // 2 + 200])
    ch, cw = crop.shape[:2]
    yy, xx = np.mgrid[0:ch, 0:cw].astype(np.float64)
    inner = np.zeros((ch, cw), bool)
    inner[12:-12, 12:-12] = True
    grey = lambda a: a.astype(np.float64) @ [0.299, 0.587, 0.114]  # noqa: E731
    ref = _dog_energy(grey(crop), inner)
    rgba = rv.sharp_rgba(crop)
    for tx, ty in ((0.5, 0.5), (0.25, 0.0), (0.5, 0.0), (0.1, 0.3), (0.37, 0.81)):
        got = rv.sample_sharp(rgba, xx.ravel() - tx, yy.ravel() - ty).reshape(ch, cw, 3)
        got = np.clip(np.round(got), 0, 255)
        assert 0.99 <= _dog_energy(grey(got), inner) / ref <= 1.03
        cubic = _bicubic_shift(crop, tx, ty, a=-0.6)
        err = (got - np.clip(cubic, 0, 255))[inner]
        assert 10 * np.log10(255**2 / np.mean(err**2)) > 50
    bil = cv2.warpAffine(crop, np.float64([[1, 0, 0.5], [0, 1, 0.5]]), (cw, ch))
    assert _dog_energy(grey(bil), inner) / ref < 0.9


def test_the_fill_texture_is_the_texturers(setup):
    model, _, _, tex = setup
    change = rv.AppearanceChange(tex, model.base.mask, 5.0)
    lam = np.linspace(-2.5, 2.5, model.n_appearance_modes)  # clipped somewhere
    delta, fill = change(lam, np.zeros_like(lam), True)
    assert np.allclose(fill, tex(lam), atol=1e-5)
    assert np.allclose(delta, (tex._unclipped(lam) - tex.mean) * change.fade[..., None], atol=1e-5)
    assert change(lam, lam, False)[1] is None


def test_a_template_without_mouth_and_eye_groups_gets_the_ring_only(canvas):
    """A Delaunay mesh of scattered points (no groups): no strips, no fill, the warp and
    the ring as usual; gain 1 is the canvas."""
    from types import SimpleNamespace

    from studio.core.template import delaunay_template

    rng = np.random.default_rng(2)
    pts = rng.uniform(60, 200, (30, 2))
    tpl = delaunay_template(pts)
    model = SimpleNamespace(template=tpl, base=SimpleNamespace(base_points=pts - 50))
    ring = rv.RingMesh(model)
    assert ring.strips is None and ring.regions == []
    mesh = ring.frame(pts, pts.copy(), canvas)
    assert (mesh.weight[..., 1:] == 0).all()
    zero = np.zeros((160, 160, 3), np.float32)
    assert np.array_equal(rv.render_video(canvas, mesh, zero), canvas)
    moved = rv.render_video(canvas, ring.frame(pts, pts + [1.5, -0.5], canvas), zero)
    assert (moved != canvas).any()


def _teeth_scene(synthetic_model, *bands):
    """A big mouth (4x the base frame, opening ~40 px of a 512 px face) on skin: the
    interior a reddish cavity with ``bands`` ``((t0, t1), grey)`` painted over it in turn
    (fractions of the way from the upper inner lip to the lower, along each pair)."""
    model = synthetic_model
    g = model.template.groups["mouth_inner"]
    src = model.base.base_points * 4 + [40, 30]
    h, w = int(src[:, 1].max()) + 40, int(src[:, 0].max()) + 40
    img = np.full((h, w, 3), (200, 140, 120), np.uint8)
    up, low = src[[g[0], g[1], g[2], g[3], g[4]]], src[[g[0], g[7], g[6], g[5], g[4]]]
    for (t0, t1), colour in (((0.0, 1.0), (150, 80, 80)), *[(t, (v,) * 3) for t, v in bands]):
        poly = np.concatenate([up + t0 * (low - up), (up + t1 * (low - up))[::-1]])
        cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], colour, shift=4)
    return model, src, img


def _opened(model, src, img, factor):
    """The output (gain-like: the lower inner lip, the outer lower lip and the chin moved
    down so the opening is ``factor`` times the canvas's), the column under the middle of
    the upper lip in the canvas and the output (least channel), from the upper inner lip
    down, and the canvas's opening there (px)."""
    g = model.template.groups["mouth_inner"]
    ring = rv.RingMesh(model)
    o = ring.strips._opening(src, ring.strips.sign)
    dst = src.copy()
    dst[[g[5], g[6], g[7]], 1] += (factor - 1.0) * o
    dst[[55, 56, 57, 58, 59], 1] += (factor - 1.0) * o.mean()
    dst[[5, 6, 7, 8, 9, 10, 11], 1] += 0.5 * (factor - 1.0) * o.mean()
    mesh = ring.frame(src, dst, img)
    k = model.n_appearance_modes
    delta, _ = rv.change_for(model, Texturer(model))(np.zeros(k), np.zeros(k), False)
    out = rv.render_video(img, mesh, delta, None)
    x, y_u = int(round(src[g[2], 0])), float(src[g[2], 1])
    y = np.arange(int(np.ceil(y_u)), int(y_u + factor * o[1]) + 1)
    return out[y, x].min(1).astype(int), img[y, x].min(1).astype(int), y - y_u, float(o[1])


def test_upper_teeth_under_a_thin_line_stay_with_the_upper_lip(synthetic_model):
    """Only the upper teeth show, below the thin dark shadow of the upper lip (the darkest
    line across the mouth) and above a reddish cavity: the strips meet below the teeth,
    not at the shadow, and opened 1.5x the teeth sit right under the upper lip as in the
    canvas (the split at the darkest line cut them, sending their lower part down with
    the lower lip: rows 218-234 then 66-74 where the canvas is 240, teeth below)."""
    model, src, img = _teeth_scene(synthetic_model, ((0.14, 0.24), 5), ((0.24, 0.6), 240))
    ring = rv.RingMesh(model)
    prof = ring.strips._profile(img, src)
    t = np.linspace(0, 1, ms.SPLIT_SAMPLES)
    assert 0.14 <= t[np.argmin(prof)] <= 0.26  # the shadow is the darkest line
    f = ring.strips.split(img, src)
    assert np.all(f >= 0.6) and np.ptp(f) == 0
    out, canvas, dy, o = _opened(model, src, img, 1.5)
    teeth = (dy >= 0.24 * o + 1) & (dy <= 0.6 * o - 1)
    assert teeth.sum() >= 12 and (canvas[teeth] == 240).all()
    assert np.abs(out[teeth] - 240).max() <= 8  # the teeth, whole, where they were
    above = dy <= 0.24 * o - 1  # the shadow and the cavity above it, unmoved
    assert np.abs(out[above] - canvas[above]).max() <= 8
    below = dy >= 0.6 * o + 1  # below them no teeth (the gap and the lower strip)
    assert below.sum() >= 20 and out[below].max() < 130


def test_two_rows_meeting_at_a_faint_line_split_there(synthetic_model):
    """The upper teeth's edge under the upper lip touching the lower teeth at a faint line
    (speaker-e's frames 33, 54, 102): one bright run from the upper lip to the lower, so
    the split is the darkest line (the faint one), not the run's lower end (which
    pinned speaker-e's lower teeth to the upper lip in 11 of 55 frames)."""
    model, src, img = _teeth_scene(
        synthetic_model, ((0.0, 1.0), 240), ((0.26, 0.32), 190), ((0.9, 1.0), 120)
    )
    f = rv.RingMesh(model).strips.split(img, src)
    assert np.allclose(f, 0.29, atol=0.04)


def test_lower_teeth_seen_through_an_open_mouth_go_with_the_jaw(synthetic_model):
    """Teeth far below the upper lip (a dark band of 0.55 of a 40 px opening, 0.043 of the
    face size, above them; speaker-e's frame 11, whose teeth move with the lower lip in
    frame 120): they are the lower teeth, the split is in the band above them."""
    model, src, img = _teeth_scene(synthetic_model, ((0.0, 0.55), 5), ((0.55, 1.0), 240))
    f = rv.RingMesh(model).strips.split(img, src)
    assert np.all(f <= 0.55)
    out, canvas, dy, o = _opened(model, src, img, 1.5)
    # the teeth's rows follow the lower lip: 0.5 of the opening further down
    low = (dy >= 1.05 * o + 1) & (dy <= 1.45 * o)
    assert low.sum() >= 12 and np.abs(out[low] - 240).max() <= 8
    assert (out[(dy >= 1) & (dy <= 0.5 * o)] < 130).all()


def test_the_upper_teeth_stay_under_a_raised_thinner_upper_lip(synthetic_model):
    """What a gain of 1.5 about the neutral face draws on speaker-b's widest mouths: the
    upper inner lip raised and the upper lip thinned (its outer edge raised less), the
    lower lip dropped. Right under the *drawn* upper lip its shadow on the teeth (moved up
    with it), then the teeth, whole and not stretched, down to where the skull holds their
    lower edge (the nose does not move here: the canvas's place; the lip uncovered more of
    their crown, tests/core/test_mouth_crown.py); the lip above the drawn inner lip stays
    lip, and below the teeth the dark gap opens: a render that draws the shape."""
    model, src, img = _teeth_scene(synthetic_model, ((0.14, 0.24), 5), ((0.24, 0.6), 240))
    g = model.template.groups["mouth_inner"]
    ring = rv.RingMesh(model)
    o = ring.strips._opening(src, ring.strips.sign)
    rise = 0.2 * float(o.mean())  # px the upper inner lip goes up
    dst = src.copy()
    dst[[g[1], g[2], g[3]], 1] -= rise
    dst[[50, 51, 52], 1] -= 0.5 * rise  # the outer edge less: the lip thins
    dst[[g[5], g[6], g[7]], 1] += 0.5 * o - rise  # opened 1.5x in all
    dst[[55, 56, 57, 58, 59], 1] += 0.5 * float(o.mean()) - rise
    # (the opening is taken along the corners' normal, a little off the vertical)
    assert np.allclose(ring.strips._opening(dst, ring.strips.sign), 1.5 * o, rtol=1e-3)
    mesh = ring.frame(src, dst, img)
    k = model.n_appearance_modes
    delta, _ = rv.change_for(model, Texturer(model))(np.zeros(k), np.zeros(k), False)
    out = rv.render_video(img, mesh, delta, None)
    x = int(round(src[g[2], 0]))
    y_u = float(dst[g[2], 1])  # the drawn upper inner lip, under which the teeth hang
    oc = float(o[1])
    y = np.arange(int(np.floor(y_u - 0.5 * rise)), int(y_u + 1.5 * oc) + 1)
    col = out[y, x].min(1).astype(int)
    dy = y - y_u
    teeth = (dy >= 0.24 * oc + 1) & (dy <= 0.6 * oc + rise - 1)
    assert teeth.sum() >= 18 and np.abs(col[teeth] - 240).max() <= 8  # whole, not stretched
    shadow = (dy >= 0.14 * oc + 1) & (dy <= 0.24 * oc - 1)
    assert shadow.sum() >= 2 and col[shadow].max() < 60  # the lip's shadow, moved up with it
    lip = dy <= -1  # above the drawn inner lip: the (thinner) lip, not teeth
    assert lip.sum() >= 3 and col[lip].max() < 200
    gap = (dy >= 0.6 * oc + rise + 1) & (dy <= 1.0 * oc + rise)  # below the teeth: the gap
    assert gap.sum() >= 8 and col[gap].max() < 130
