"""studio.core.texture: the projector, the texturer and the linear border fill, against the
model's own (slower) methods and studio.core.render_cpu.prepare_texture."""

from __future__ import annotations

import numpy as np

from studio.core.render_cpu import TEXTURE_PAD_PX, prepare_texture
from studio.core.texture import Projector, Texturer, fill_linear


def test_projector_matches_project_appearance(synthetic_set, synthetic_model):
    images, shapes, _, _ = synthetic_set
    model = synthetic_model
    proj = Projector(model)
    for i in (0, 7):
        expect = model.project_appearance(images[i], shapes[i])
        # the projector samples a crop, so its float32 positions round differently
        assert np.allclose(proj(images[i], shapes[i]), expect, atol=1e-4)
        assert proj.last_values.shape == (model.base.n_pixels, model.appearance.channels)
    # a face big enough that the frame is shrunk first (the model's level_image path)
    big = np.kron(images[0], np.ones((3, 3, 1), np.uint8))
    pts = (shapes[0] + 0.5) * 3 - 0.5
    assert np.allclose(proj(big, pts), model.project_appearance(big, pts), atol=1e-4)


def test_texturer_is_the_prepared_appearance_image(synthetic_model):
    model = synthetic_model
    tex = Texturer(model)
    lam = np.linspace(-0.4, 0.4, model.n_appearance_modes)
    raw = model.appearance.instance(lam)
    assert raw.min() >= 0 and raw.max() <= 1  # no clipping: the fill and clip commute
    expect = prepare_texture(model.appearance_image(lam), model.base.mask)
    assert np.allclose(tex(lam), expect, atol=1e-5)
    # detail is added before the clip; the residual of the model's own synthesis is zero
    values = raw.reshape(model.base.n_pixels, -1)
    assert np.abs(tex.residual(values, lam)).max() < 1e-5
    detail = np.full(tex.shape, 0.02, np.float32)
    assert np.allclose(tex(lam, detail), np.clip(tex(lam) + 0.02, 0, 1), atol=1e-5)


def test_fill_linear_is_linear_and_keeps_the_mask():
    rng = np.random.default_rng(0)
    mask = np.zeros((20, 24), bool)
    mask[5:15, 6:18] = True
    mask[9:11, 10:12] = False  # a hole
    a = rng.random((2, 20, 24, 3)).astype(np.float32)
    b = rng.random((2, 20, 24, 3)).astype(np.float32)
    fa, fb = fill_linear(a, mask, TEXTURE_PAD_PX), fill_linear(b, mask, TEXTURE_PAD_PX)
    assert np.allclose(fill_linear(a + b, mask, TEXTURE_PAD_PX), fa + fb, atol=1e-5)
    assert np.array_equal(fa[:, mask], a[:, mask])
    # each image filled as prepare_texture fills it (values in [0, 1]: no clip)
    for k in range(2):
        assert np.allclose(fa[k], prepare_texture(a[k], mask), atol=1e-6)
