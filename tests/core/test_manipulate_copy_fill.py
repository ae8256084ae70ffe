"""A copy's output model carries the target's fill patches (studio/core/manipulate.py
``copy_model``; the patches of studio/core/fill_patches.py).

A copy renders the source's deviations on the target's identity: its mean shape and base
frame are the target's, so the target's labelled frames' patches (shape-normalised to that
base frame) are what its opened eyes show, and the nearest-patch choice compares the
copy's shape with the target's labelled shapes in the frame both are in. The scenes are
made here, as in tests/core/test_fill_patches.py: faces of the synthetic layout on linear
colour ramps, the target's and the source's eye interiors each a ramp of their own.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from studio.core import fill_patches as fpm
from studio.core import manipulate as M
from studio.core import render_cpu as rc
from studio.core import render_video as rv
from studio.core.builder import build_aam
from studio.core.synthetic import face_layout, face_template
from studio.core.texture import Texturer

H = W = 320
EYES = ("right_eye", "left_eye")
TARGET_EYES = dict(slope=(0.1, 0.0, 0.3), tilt=(1.6, -1.2, 0.9), c=(-150, 340, -80))
SOURCE_EYES = dict(slope=(-0.4, 0.5, 0.0), tilt=(0.2, 0.9, -1.1), c=(200, -60, 250))


def ramp(slope=(0.5, 0.35, 0.2), tilt=(0.0, 0.3, 0.15), c=(30, 20, 60)) -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.stack([c[k] + slope[k] * x + tilt[k] * y for k in range(3)], axis=2)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def ramp_value(xy: np.ndarray, slope, tilt, c) -> np.ndarray:
    return np.stack([c[k] + slope[k] * xy[:, 0] + tilt[k] * xy[:, 1] for k in range(3)], axis=1)


def layout(scale=200.0, centre=(160.0, 165.0), rot_deg=0.0, person=0) -> np.ndarray:
    L = face_layout()
    if person:  # another person: a wider face, the mouth lower (not a similarity)
        L = L * [1.12, 1.0]
        L[48:68, 1] += 0.04
    r = np.radians(rot_deg)
    R = np.array([[np.cos(r), -np.sin(r)], [np.sin(r), np.cos(r)]])
    return L @ R.T * scale + np.asarray(centre)


def closed(points: np.ndarray, amount: float = 0.85) -> np.ndarray:
    out = points.copy()
    for up, lo in ((37, 41), (38, 40), (43, 47), (44, 46)):
        out[up, 1] += amount * (points[lo, 1] - points[up, 1])
    return out


def with_eyes(shape: np.ndarray, template, eye_ramp) -> np.ndarray:
    """The face ramp with the eye interiors (dilated a little) showing ``eye_ramp``."""
    img = ramp()
    inner = ramp(**eye_ramp)
    for eye in EYES:
        poly = np.round(shape[template.groups[eye]] * 16).astype(np.int32)
        m = np.zeros((H, W), np.uint8)
        cv2.fillPoly(m, [poly], 1, shift=4)
        m = cv2.dilate(m, np.ones((5, 5), np.uint8)).astype(bool)
        img[m] = inner[m]
    return img


OPEN = layout(180, (158, 160))  # the target's open-eyed labelled frame: the output shape


def person_model(template, person: int, eye_ramp):
    """A model of three poses of the person's face; its patches from two labelled frames
    of the person, eyes shut and open (``OPEN``, moved to the person's proportions), whose
    eyes show ``eye_ramp``: the patches are the person's own eyes."""
    rng = np.random.default_rng(person)
    shapes = [layout(200 + 4 * i, (160 + i, 165 - i), i, person) for i in range(3)]
    shapes = [s + rng.normal(0, 0.5, s.shape) for s in shapes]
    images = [ramp(c=(30 + 10 * i, 20, 60)) for i in range(3)]
    model = build_aam(images, shapes, template, base_size=64.0, fit_sizes=(32.0,))
    L = layout(180, (158, 160), person=person)
    labels = [closed(L), L]
    fp = fpm.build_fill_patches(
        [with_eyes(s, template, eye_ramp) for s in labels], labels, model.base, template
    )
    return dataclasses.replace(model, fill_patches=fp)


@pytest.fixture(scope="module")
def template():
    return face_template()


@pytest.fixture(scope="module")
def target(template):
    return person_model(template, 0, TARGET_EYES)


@pytest.fixture(scope="module")
def source(template):
    return person_model(template, 1, SOURCE_EYES)


def test_a_copy_carries_the_targets_patches(source, target):
    assert source.fill_patches is not None and target.fill_patches is not None
    out = M.copy_model(source, target)
    assert out.fill_patches is target.fill_patches  # the target's, not the source's
    # the frame they are in is the copy's own: the target's base frame and mean shape
    assert out.base is target.base
    assert np.array_equal(out.shape.mean, target.shape.mean)
    # through prepare, as the export and live mode get it
    st = M.prepare(source, {"transfer_target": "b", "transfer_mode": "copy"}, target)
    assert st.output_model.fill_patches is target.fill_patches
    # a target without patches: none, whatever the source has
    bare = dataclasses.replace(target, fill_patches=None)
    assert M.copy_model(source, bare).fill_patches is None
    assert M.copy_model(bare, target).fill_patches is target.fill_patches


def _render(model, canvas, src, dst):
    lam = np.zeros(model.n_appearance_modes)
    ring = rv.RingMesh(model)
    fill_source = rv.FillSource(model, ring, rv.change_for(model, Texturer(model)))
    mesh = ring.frame(src, dst, canvas)
    delta, fill = fill_source(canvas, src, dst, mesh, lam, lam, True)
    return rv.render_video(canvas, mesh, delta, fill), mesh, fill


def test_a_copys_opened_eyes_are_the_targets_own(source, target, template, monkeypatch):
    """The target's video with its eyes shut, opened by a copy (the output shape: the
    copy's shape at the source's open-eyed deviation, in the target's frame): where the
    fill weight is 1 the output shows the target's labelled eye ramp, to a level or two,
    not the source's eyes nor the model's soft eye (what a copy showed before)."""
    monkeypatch.setattr(fpm, "ring_match", lambda p, f: (np.ones(3), np.zeros(3)))
    copy = M.copy_model(source, target)
    src, dst = closed(OPEN), OPEN  # the frame's (shut) and the output's (open) eyes
    canvas = with_eyes(src, template, TARGET_EYES)
    out, mesh, fill = _render(copy, canvas, src, dst)
    assert isinstance(fill, fpm.FillTexture)
    eyes = np.isin(template.triangles, np.r_[[template.groups[e] for e in EYES]]).all(1)
    inside = rc.rasterise_triangles(dst, template.triangles[eyes], (H, W)) >= 0
    inside = cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    wf = rc.rasterise_triangles(
        mesh.dst.reshape(-1, 2), np.arange(3 * len(mesh.dst)).reshape(-1, 3), (H, W)
    )
    w1 = np.zeros((H, W))
    w1[wf >= 0] = mesh.weight[wf[wf >= 0]][:, :, 1].min(axis=1)
    full = inside & (w1 >= 1.0 - 1e-9)
    assert full.sum() > 150
    ys, xs = np.nonzero(full)
    xy = np.stack([xs, ys], 1).astype(float)
    want = np.clip(ramp_value(xy, **TARGET_EYES), 0, 255)
    err = np.abs(out[full].astype(float) - want)
    assert err.max() <= 2.5 and err.mean() <= 0.8
    other = np.clip(ramp_value(xy, **SOURCE_EYES), 0, 255)
    assert np.abs(out[full].astype(float) - other).mean() > 20
    # without the patches (before): the model's fill, far from the target's eye
    old, *_ = _render(dataclasses.replace(copy, fill_patches=None), canvas, src, dst)
    assert np.abs(old[full].astype(float) - want).mean() > 20
    # and exactly what the target's own model renders for the same shapes
    own, *_ = _render(target, canvas, src, dst)
    assert np.array_equal(out, own)
