"""The labelled frames' eye patches (studio/core/fill_patches.py) and the video render's fill
from them (issue 8, point 2): built exactly where the labels put them, the nearest open eye
chosen, colour-matched over the ring, and the CPU oracle and the GL pass agree.

Every scene is made here: a face of the synthetic layout (iBUG-68) on linear colour ramps,
whose piecewise-affine warps are exact under bilinear sampling, so the expected pixels are
the ramps' values at positions computed independently (a similarity, or the label itself).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from studio.core import fill_patches as fpm
from studio.core import render_cpu as rc
from studio.core import render_video as rv
from studio.core.builder import build_aam
from studio.core.shape import apply_similarity, fit_similarity
from studio.core.synthetic import face_layout, face_template
from studio.core.template import face_size
from studio.core.texture import Texturer
from studio.core.warp import make_base_frame

H = W = 320
EYES = ("right_eye", "left_eye")


def ramp(h: int = H, w: int = W, slope=(0.5, 0.35, 0.2), tilt=(0.0, 0.3, 0.15), c=(30, 20, 60)):
    """(h, w, 3) uint8: channel k = c[k] + slope[k] x + tilt[k] y (rounded)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.stack([c[k] + slope[k] * x + tilt[k] * y for k in range(3)], axis=2)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def ramp_value(xy: np.ndarray, slope=(0.5, 0.35, 0.2), tilt=(0.0, 0.3, 0.15), c=(30, 20, 60)):
    return np.stack([c[k] + slope[k] * xy[:, 0] + tilt[k] * xy[:, 1] for k in range(3)], axis=1)


def layout(scale: float = 200.0, centre=(160.0, 165.0), rot_deg: float = 0.0) -> np.ndarray:
    L = face_layout()
    r = np.radians(rot_deg)
    R = np.array([[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]])
    return L @ R.T * scale + np.asarray(centre)


def closed(points: np.ndarray, amount: float = 0.85) -> np.ndarray:
    """The eyes' upper lids moved ``amount`` of the way down onto the lower lids."""
    out = points.copy()
    for up, lo in ((37, 41), (38, 40), (43, 47), (44, 46)):
        out[up, 1] += amount * (points[lo, 1] - points[up, 1])
    return out


@pytest.fixture(scope="module")
def template():
    return face_template()


@pytest.fixture(scope="module")
def model(template):
    """A small model (base face 64 texels) of three frames of the face on a ramp."""
    rng = np.random.default_rng(0)
    shapes = [layout(200 + 4 * i, (160 + i, 165 - i), i) for i in range(3)]
    shapes = [s + rng.normal(0, 0.8, s.shape) for s in shapes]
    images = [ramp(c=(30 + 10 * i, 20, 60)) for i in range(3)]
    return build_aam(images, shapes, template, base_size=64.0, fit_sizes=(32.0,))


# ---------------------------------------------------------------------------- building
def test_patches_hold_the_labelled_pixels_where_the_labels_put_them(template):
    """A label that is a similarity of the base shape: the patch texel (i, j) of a box at
    (x0, y0), scale k, is the image at the similarity of the base position
    ``x0 + (i + 0.5) / k - 0.5`` (the ramp's value, computed here)."""
    base = make_base_frame(face_layout() * 64.0, template.triangles)
    label = apply_similarity(np.array([2.0, 0.3, 40.0, 25.0]), base.base_points)
    q = fit_similarity(base.base_points, label)
    label = apply_similarity(q, base.base_points)
    img = ramp()
    fp = fpm.build_fill_patches([img], [label], base, template)
    assert fp.names == ("right_eye", "left_eye", "mouth_inner")
    k = fp.scale
    assert k == round(face_size(label) / face_size(base.base_points)) == 3
    for r, name in enumerate(fp.names):
        x0, y0, x1, y1 = fp.boxes[r]
        pts = base.base_points[template.groups[name]]
        assert x0 <= pts[:, 0].min() and pts[:, 0].max() < x1  # the region inside its box
        assert y0 <= pts[:, 1].min() and pts[:, 1].max() < y1
        patch = fp.patches[r][0]
        assert patch.shape == ((y1 - y0) * k, (x1 - x0) * k, 3) and patch.dtype == np.uint8
        jj, ii = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
        b = np.stack([x0 + (ii + 0.5) / k - 0.5, y0 + (jj + 0.5) / k - 0.5], -1).reshape(-1, 2)
        want = ramp_value(apply_similarity(q, b))
        inside = fpm.patch_frame(base, fp.boxes[r], k).mask.reshape(-1)
        assert inside.mean() > 0.9
        got = patch.reshape(-1, 3)[inside].astype(np.float64)
        # the image is the ramp rounded (0.5), the patch too (0.5)
        assert np.abs(got - want[inside]).max() <= 1.0
    np.testing.assert_array_equal(fp.shapes[0], label)


def test_the_builder_keeps_the_patches_and_says_so(model, template):
    fp = model.fill_patches
    assert fp is not None and fp.n_train == 3 and fp.names[:2] == EYES
    assert model.meta["settings"]["fill_patches"] is True
    assert model.meta["settings"]["fill_scale"] == fp.scale == 3
    # the builder's patches are build_fill_patches' on the same frames and the model's base
    rng = np.random.default_rng(0)
    shapes = [layout(200 + 4 * i, (160 + i, 165 - i), i) for i in range(3)]
    shapes = [s + rng.normal(0, 0.8, s.shape) for s in shapes]
    images = [ramp(c=(30 + 10 * i, 20, 60)) for i in range(3)]
    again = fpm.build_fill_patches(images, shapes, model.base, template)
    for a, b in zip(fp.patches, again.patches):
        np.testing.assert_array_equal(a, b)
    off = build_aam(images, shapes, template, base_size=64.0, fit_sizes=(32.0,), fill_patches=False)
    assert off.fill_patches is None and off.meta["settings"]["fill_scale"] is None


def test_a_template_without_eye_or_mouth_groups_gets_no_patches(template):
    bare = dataclasses.replace(template, groups={})
    base = make_base_frame(face_layout() * 64.0, template.triangles)
    assert fpm.build_fill_patches([ramp()], [layout()], base, bare) is None


# ---------------------------------------------------------------------------- choosing
def _eye_open(points: np.ndarray, factor: float) -> np.ndarray:
    out = points.copy()
    for eye in EYES:
        e = face_template().groups[eye]
        c = points[e].mean(0)
        out[e, 1] = c[1] + (points[e, 1] - c[1]) * factor
    return out


def test_the_nearest_open_eye_is_chosen_never_a_closed_one():
    idx = face_template().groups["right_eye"]
    L = face_layout() * 64.0
    cands = np.stack([_eye_open(L, f) for f in (0.2, 0.6, 1.0, 1.4)])
    # an eye opened as wide as the third: that one (the next, 0.4 wider, a little)
    got = fpm.nearest_patches(_eye_open(L, 1.0), cands, idx)
    assert got[0][0] == 2 and got[0][1] > 0.9 and [j for j, _ in got[1:]] in ([], [3])
    # half open (0.55): the candidates open at least 0.9 of that are 0.6, 1.0, 1.4; nearest 0.6
    got = fpm.nearest_patches(_eye_open(L, 0.55), cands, idx)
    assert got[0][0] == 1 and got[0][1] > 0.9
    # wider than any: the widest open ones only, nearest first
    got = fpm.nearest_patches(_eye_open(L, 2.0), cands, idx)
    assert got[0][0] == 3 and all(j in (1, 2, 3) for j, _ in got)
    # between two candidates: both, weights summing to 1, the nearer heavier
    got = dict(fpm.nearest_patches(_eye_open(L, 1.05), cands, idx))
    assert set(got) <= {2, 3} and got[2] > got.get(3, 0.0)
    assert sum(got.values()) == pytest.approx(1.0)


def test_near_ties_go_to_the_sharpest_labelled_eye(template):
    """Two labelled eyes of the same shape, one blurred: the sharp one fills (the prior is
    each patch's fine-detail energy over the sharpest's, times SHARPNESS_PRIOR)."""
    base = make_base_frame(face_layout() * 64.0, template.triangles)
    rng = np.random.default_rng(2)
    sharp = np.clip(rng.normal(128, 40, (H, W, 3)), 0, 255).astype(np.uint8)
    soft = cv2.GaussianBlur(sharp, (0, 0), 3.0)
    shape = layout()
    fp = fpm.build_fill_patches([soft, sharp], [shape, shape], base, template)
    r = fp.index("right_eye")
    idx = template.groups["right_eye"]
    e = fpm.patch_sharpness(fp.patches[r], fpm.patch_frame(base, fp.boxes[r], fp.scale), idx)
    assert e[1] > 10 * e[0]
    prior = fpm.SHARPNESS_PRIOR * e / e.max()
    cands = np.stack([fpm.aligned(shape, base.base_points, fpm.stable_points(template))] * 2)
    got = fpm.nearest_patches(cands[0], cands, idx, prior)
    w = np.exp(prior - prior.max())
    assert got[0][0] == 1 and got[0][1] == pytest.approx(w[1] / w.sum())
    assert fpm.nearest_patches(cands[0], cands, idx) == [(0, 0.5), (1, 0.5)]  # no prior: a tie


def test_the_choice_fades_as_the_eye_opens_it_does_not_pop():
    """Opening the target eye from nearly shut to wider than any labelled frame: the
    weights (over all frames) change continuously (halving the step halves the largest
    change; a frame dropped at a hard threshold, as a first version did, jumps by its whole
    weight at any step)."""
    idx = face_template().groups["left_eye"]
    L = face_layout() * 64.0
    cands = np.stack([_eye_open(L, f) for f in (0.3, 0.7, 1.0, 1.3)])

    def sweep(step):
        prev, jump, seen = None, 0.0, set()
        for f in np.arange(0.2, 1.8, step):
            dense = np.zeros(len(cands))
            for j, v in fpm.nearest_patches(_eye_open(L, f), cands, idx):
                dense[j] = v
            assert dense.sum() == pytest.approx(1.0)
            seen.add(int(np.argmax(dense)))
            if prev is not None:
                jump = max(jump, float(np.abs(dense - prev).max()))
            prev = dense
        return jump, seen

    coarse, seen = sweep(0.002)  # largest change 0.26 here; 0.13 at half the step
    fine, _ = sweep(0.001)
    assert seen == {0, 1, 2, 3}  # each frame leads somewhere on the way
    assert coarse < 0.5 and fine < 0.6 * coarse


def test_the_ring_match_is_the_gain_and_offset_between_the_rings():
    rng = np.random.default_rng(1)
    patch = rng.uniform(0.2, 0.8, (200, 3))
    frame = 1.1 * patch + np.array([0.05, -0.02, 0.0])
    g, o = fpm.ring_match(patch, frame)
    np.testing.assert_allclose(g, 1.1, atol=1e-12)
    np.testing.assert_allclose(o, [0.05, -0.02, 0.0], atol=1e-12)
    g, _ = fpm.ring_match(patch, 3.0 * patch)  # kept in range
    np.testing.assert_allclose(g, fpm.GAIN_RANGE[1])
    g, o = fpm.ring_match(np.full((50, 3), 0.4), np.full((50, 3), 0.5))  # flat: an offset
    np.testing.assert_allclose(g, 1.0)
    np.testing.assert_allclose(o, 0.1)


# ---------------------------------------------------------------------------- rendering
@pytest.fixture(scope="module")
def scene(model, template):
    """A canvas whose eyes are shut (lids 85% closed); output: the labelled open shape L.
    The model's patches come from two labelled frames: the same face with the eyes shut
    (label closed(L)) and open (label L), whose eye interiors show a vertical ramp."""
    L = layout(180, (158, 160))
    base = model.base
    eye_ramp = dict(slope=(0.1, 0.0, 0.3), tilt=(1.6, -1.2, 0.9), c=(-150, 340, -80))
    images = []
    for shape in (closed(L), L):
        img = ramp()
        inner = ramp(**eye_ramp)
        for eye in EYES:
            poly = np.round(shape[template.groups[eye]] * 16).astype(np.int32)
            m = np.zeros((H, W), np.uint8)
            cv2.fillPoly(m, [poly], 1, shift=4)
            m = cv2.dilate(m, np.ones((5, 5), np.uint8)).astype(bool)
            img[m] = inner[m]
        images.append(img)
    fp = fpm.build_fill_patches(images, [closed(L), L], base, template)
    with_patches = dataclasses.replace(model, fill_patches=fp)
    src = closed(L)
    canvas = ramp(c=(50, 40, 70))
    lam = np.zeros(model.n_appearance_modes)
    # the pixels of the output's eyes (their triangles), 1 px in from their edge
    eyes = np.isin(template.triangles, np.r_[[template.groups[e] for e in EYES]]).all(1)
    filled = rc.rasterise_triangles(L, template.triangles[eyes], (H, W)) >= 0
    filled = cv2.erode(filled.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return with_patches, canvas, src, L, lam, filled, eye_ramp


def _render(model, canvas, src, dst, lam):
    ring = rv.RingMesh(model)
    source = rv.FillSource(model, ring, rv.change_for(model, Texturer(model)))
    mesh = ring.frame(src, dst, canvas)
    delta, fill = source(canvas, src, dst, mesh, lam, lam, True)
    return rv.render_video(canvas, mesh, delta, fill), mesh, delta, fill


def test_an_opened_eye_is_the_nearest_open_labelled_frames_own_eye(scene, monkeypatch):
    """Where the fill weight is 1 the output is the open-eyed labelled frame's eye at the
    same place (the output shape is its label): the vertical ramp, to a level or two; not
    the shut frame's, not the model's, not the canvas stretched."""
    model, canvas, src, dst, lam, filled, eye_ramp = scene
    monkeypatch.setattr(fpm, "ring_match", lambda p, f: (np.ones(3), np.zeros(3)))
    out, mesh, _, fill = _render(model, canvas, src, dst, lam)
    assert isinstance(fill, fpm.FillTexture) and fill.scale == model.fill_patches.scale
    full = np.zeros((H, W), bool)
    wf = rc.rasterise_triangles(
        mesh.dst.reshape(-1, 2), np.arange(3 * len(mesh.dst)).reshape(-1, 3), (H, W)
    )
    on = wf >= 0
    w1 = np.zeros((H, W))
    w1[on] = mesh.weight[wf[on]][:, :, 1].min(axis=1)  # a triangle whose corners are all 1
    full = filled & (w1 >= 1.0 - 1e-9)
    assert full.sum() > 150
    ys, xs = np.nonzero(full)
    want = np.clip(ramp_value(np.stack([xs, ys], 1).astype(float), **eye_ramp), 0, 255)
    err = np.abs(out[full].astype(float) - want)
    assert err.max() <= 2.5 and err.mean() <= 0.8
    # the model's own eye (no patches) is far from it
    old, *_ = _render(dataclasses.replace(model, fill_patches=None), canvas, src, dst, lam)
    assert np.abs(old[full].astype(float) - want).mean() > 20


def test_the_fill_is_colour_matched_to_the_frame(scene):
    """The canvas 20 levels brighter: the filled eye 20 levels brighter too (the ring's
    mean moved by 20, its spread unchanged: the offset only)."""
    model, canvas, src, dst, lam, filled, _ = scene
    a, mesh, *_ = _render(model, canvas, src, dst, lam)
    b, *_ = _render(model, canvas + np.uint8(20), src, dst, lam)
    d = b[filled].astype(int) - a[filled].astype(int)
    assert np.abs(d - 20).max() <= 1
    # and the fill did change those pixels (the canvas's stretched shut eye is the ramp)
    assert np.abs(a[filled].astype(int) - canvas[filled]).mean() > 20


def test_no_fill_where_the_eye_does_not_open_wider(scene):
    model, canvas, src, dst, lam, *_ = scene
    out, mesh, _, fill = _render(model, canvas, src, src.copy(), lam)
    assert fill is None and np.array_equal(out, canvas)


@pytest.mark.gl
def test_the_gl_pass_fills_from_the_patches_as_the_oracle(scene):
    from studio.render.gl import GLUnavailable, create_context
    from studio.render.video_gl import VideoGL

    model, canvas, src, dst, lam, filled, _ = scene
    try:
        ctx = create_context()
    except GLUnavailable as e:
        pytest.skip(f"no EGL OpenGL context: {e}")
    a, mesh, delta, fill = _render(model, canvas, src, dst, lam)
    opts = type("O", (), {"fill": True})()
    gl = VideoGL(model, (W, H), opts, Texturer(model), ctx=ctx)
    try:
        assert gl.fill_tex.size == (fill.image.shape[1], fill.image.shape[0])
        b = gl.draw(canvas, mesh, delta, fill)
        c = gl(canvas, src, dst, lam, lam)  # the renderer's own call, the same
    finally:
        gl.close()
        ctx.release()
    d = np.abs(a.astype(int) - b.astype(int))
    assert (a[filled] != canvas[filled]).any()
    assert d.max() <= 2 and d[filled].mean() <= 0.5
    assert np.array_equal(b, c)
