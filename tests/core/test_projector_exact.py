"""The projectors' cheaper per-frame work gives the same numbers bit for bit: the sample
positions as 1-D gathers (Projector.maps) against the per-row gathers they replace, and
Projector / FaceBoxProjector against the algorithm they implement written out here
(level_image or the aligned box, the barycentric positions, sample_points, the basis)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from studio.core.model import level_image, scale_points
from studio.core.template import face_size
from studio.core.texture import Projector
from studio.core.warp import REMAP_ROW, sample_points
from studio.pipeline.export.frame import FaceBoxProjector


def _positions(model, pts):
    """(m, 2) float32: each base-frame pixel's barycentric position, as (m, 3, 2) rows."""
    base = model.base
    P = np.asarray(pts, np.float64)[base.pixel_vertices]
    b = base.bary
    xy = b[:, 0:1] * P[:, 0] + b[:, 1:2] * P[:, 1] + b[:, 2:3] * P[:, 2]
    return xy.astype(np.float32)


def _params(model, vals):
    """The parameters in float64, and a bound on how far a float32 product of the same
    numbers may be from them: every product's and sum's rounding (unit roundoff 2^-24)
    over the n terms, and the float32 residual's."""
    app = model.appearance
    B = app.basis()
    r = vals.reshape(-1).astype(np.float64) - app.mean.reshape(-1)
    u = 2.0**-24
    n = B.shape[1]
    bound = ((n + 2) * u / (1 - (n + 2) * u)) * (np.abs(B) @ np.abs(r)) / app.sd
    bound += u * (np.abs(B) @ (np.abs(vals.reshape(-1)) + np.abs(app.mean.reshape(-1))))
    return (B @ r) / app.sd, bound


def _assert_params(got, want):
    """The float32 product within its rounding bound of the float64 one, and within
    1e-5 sd (what it is in practice: ~1e-7; the box's alignment alone moves the
    parameters ~1e-3 sd)."""
    value, bound = want
    assert got.dtype == np.float64
    assert np.all(np.abs(got - value) <= bound), np.abs(got - value) / bound
    assert np.abs(got - value).max() < 1e-5


def _expected_projector(model, image, pts):
    """Projector's algorithm: the face's box (no shrinking) scaled to 0..1, or the whole
    frame shrunk (level_image), sampled at the barycentric positions."""
    fs = face_size(pts)
    if model.face_size / fs >= 0.75:
        h, w = image.shape[:2]
        x0 = int(np.clip(np.floor(pts[:, 0].min()) - 2, 0, w))
        y0 = int(np.clip(np.floor(pts[:, 1].min()) - 2, 0, h))
        x1 = int(np.clip(np.ceil(pts[:, 0].max()) + 3, 0, w))
        y1 = int(np.clip(np.ceil(pts[:, 1].max()) + 3, 0, h))
        small = image[y0:y1, x0:x1].astype(np.float32) * np.float32(1.0 / 255.0)
        q = pts - [x0, y0]
    else:
        small, f = level_image(
            image.astype(np.float32) * np.float32(1.0 / 255.0), fs, model.face_size
        )
        q = scale_points(pts, f)
    vals = sample_points(small, _positions(model, q))
    return vals, _params(model, vals)


def _expected_box_projector(model, image, pts, search=96):
    """FaceBoxProjector's algorithm: the box whose corner x0 (up to ``search`` px out)
    puts x0 * f nearest an integer, shrunk in 0..255, sampled, scaled after."""
    f = model.face_size / face_size(pts)
    assert f < 0.75
    h, w = image.shape[:2]
    m = int(np.ceil(2.0 / f)) + 2

    def aligned(lo):
        if lo <= 0:
            return 0
        c = np.arange(max(0, lo - search), lo + 1)
        return int(c[np.argmin(np.abs(c * f - np.round(c * f)))])

    x0 = aligned(int(np.clip(np.floor(pts[:, 0].min()) - m, 0, w)))
    y0 = aligned(int(np.clip(np.floor(pts[:, 1].min()) - m, 0, h)))
    x1 = int(np.clip(np.ceil(pts[:, 0].max()) + m + 1, 0, w))
    y1 = int(np.clip(np.ceil(pts[:, 1].max()) + m + 1, 0, h))
    small = cv2.resize(
        image[y0:y1, x0:x1].astype(np.float32), None, fx=f, fy=f, interpolation=cv2.INTER_AREA
    )
    q = (pts - [x0, y0] + 0.5) * f - 0.5
    vals = sample_points(small, _positions(model, q)) * np.float32(1.0 / 255.0)
    return (x0, y0, x1, y1), vals, _params(model, vals)


def _scene(synthetic_set, scale, shift=(0.0, 0.0), pad=(0, 0)):
    images, shapes, _, _ = synthetic_set
    img = images[3]
    pts = shapes[3]
    if scale != 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        pts = (pts + 0.5) * scale - 0.5
    img = np.pad(img, ((pad[1], 9), (pad[0], 11), (0, 0)), mode="reflect")
    return np.ascontiguousarray(img), pts + [pad[0] + shift[0], pad[1] + shift[1]]


def test_maps_are_the_per_row_gathers_exactly(synthetic_model):
    proj = Projector(synthetic_model)
    rng = np.random.default_rng(3)
    m = synthetic_model.base.n_pixels
    rows = -(-m // REMAP_ROW) if m > REMAP_ROW else 1
    for _ in range(5):
        pts = synthetic_model.base.base_points * rng.uniform(0.5, 4.0) + rng.uniform(-50, 300, 2)
        pts = pts + rng.normal(0, 3.0, pts.shape)
        xy = proj.maps(pts)
        assert xy.shape == (rows, REMAP_ROW if m > REMAP_ROW else m, 2)
        assert xy.dtype == np.float32
        mx, my = xy[..., 0], xy[..., 1]
        want = _positions(synthetic_model, pts)
        np.testing.assert_array_equal(mx.reshape(-1)[:m], want[:, 0])
        np.testing.assert_array_equal(my.reshape(-1)[:m], want[:, 1])
        assert not mx.reshape(-1)[m:].any() and not my.reshape(-1)[m:].any()


@pytest.mark.parametrize("scale", [1.0, 3.3])  # the box as is, and the frame shrunk
def test_projector_is_its_algorithm_bit_for_bit(synthetic_set, synthetic_model, scale):
    image, pts = _scene(synthetic_set, scale, (0.37, -0.21), (13, 7))
    proj = Projector(synthetic_model)
    vals, want = _expected_projector(synthetic_model, image, pts)
    got = proj(image, pts)
    np.testing.assert_array_equal(proj.last_values, vals)
    _assert_params(got, want)


@pytest.mark.parametrize(("shift", "pad"), [((0.0, 0.0), (0, 0)), ((0.43, 0.71), (157, 61))])
def test_face_box_projector_is_its_algorithm_bit_for_bit(
    synthetic_set, synthetic_model, shift, pad
):
    image, pts = _scene(synthetic_set, 3.3, shift, pad)
    proj = FaceBoxProjector(synthetic_model)
    box, vals, want = _expected_box_projector(synthetic_model, image, pts)
    assert proj.box(pts, (image.shape[1], image.shape[0])) == box
    got = proj(image, pts)
    np.testing.assert_array_equal(proj.last_values, vals)
    _assert_params(got, want)
    # asked again, and for another frame size: the kept plan is only reused for the same
    # points in the same size
    np.testing.assert_array_equal(proj(image, pts), got)
    moved = pts + [5.25, 3.5]
    for img, p in ((image, moved), (np.ascontiguousarray(image[: box[3] - 20]), pts)):
        b, v, w = _expected_box_projector(synthetic_model, img, p)
        assert proj.box(p, (img.shape[1], img.shape[0])) == b
        got = proj(img, p)
        np.testing.assert_array_equal(proj.last_values, v)
        _assert_params(got, w)
