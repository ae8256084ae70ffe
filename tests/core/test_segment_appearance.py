"""Multi-segment appearance: greedy mode allocation and the segment-border blend."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core.builder import BuildError, allocate_modes, build_aam
from studio.core.manipulate import copy_model
from studio.core.model import segment_blend_weights
from studio.core.pca import fit_pca
from studio.core.synthetic import make_training_set
from studio.io.model_file import load_model, save_model


@pytest.fixture(scope="module")
def training():
    images, shapes, _, face = make_training_set(12, seed=4)
    return images, shapes, face


@pytest.fixture(scope="module")
def blended(training):
    images, shapes, face = training
    return build_aam(
        images, shapes, face.template, segmented=True, fit_sizes=(32.0,), segment_blend_px=3.0
    )


# ---------------------------------------------------------------------------- allocation
def test_allocate_modes_takes_the_largest_variances_overall():
    v = {"a": np.array([10.0, 4.0, 1.0]), "b": np.array([6.0, 5.0, 0.5])}
    px = {"a": 100, "b": 10}
    assert allocate_modes(v, px, n_modes=4) == {"a": 2, "b": 2}  # 10, 6, 5, 4
    # per pixel: b's modes score 0.6, 0.5, 0.05 against a's 0.1, 0.04, 0.01
    assert allocate_modes(v, px, n_modes=4, weight="area") == {"a": 1, "b": 3}
    # sqrt: a 1.0, 0.4, 0.1; b 1.897, 1.581, 0.158
    assert allocate_modes(v, px, n_modes=3, weight="sqrt-area") == {"a": 1, "b": 2}
    # 80% of 26.5 = 21.2: 10 + 6 + 5 = 21 is short, + 4 reaches 25
    assert allocate_modes(v, px, variance=0.8) == {"a": 2, "b": 2}
    # a fixed count is kept and counts toward the total
    assert allocate_modes(v, px, n_modes=3, fixed={"a": 1}) == {"a": 1, "b": 2}
    # more modes than there are: all of them
    assert allocate_modes(v, px, n_modes=99) == {"a": 3, "b": 3}


def test_greedy_build_keeps_the_budget_and_truncates_each_segment(training):
    images, shapes, face = training
    m = build_aam(
        images,
        shapes,
        face.template,
        segmented=True,
        appearance_variance=None,
        appearance_modes=9,
        segment_allocation="greedy",
        fit_sizes=(32.0,),
    )
    assert m.n_appearance_modes == 9
    assert m.meta["settings"]["segment_allocation"] == "greedy"
    full = build_aam(
        images, shapes, face.template, segmented=True, appearance_variance=None, fit_sizes=(32.0,)
    )
    var = {s.name: s.pca.variances for s in full.appearance.segments}
    px = {s.name: len(s.pixel_index) for s in full.appearance.segments}
    counts = allocate_modes(var, px, n_modes=9)
    for s, f in zip(m.appearance.segments, full.appearance.segments):
        assert s.pca.n_modes == counts[s.name]
        np.testing.assert_array_equal(s.pca.components, f.pca.components[: counts[s.name]])
        assert s.pca.total_variance == f.pca.total_variance
    with pytest.raises(BuildError, match="segment_allocation"):
        build_aam(images, shapes, face.template, segmented=True, segment_allocation="best")


# ---------------------------------------------------------------------------- blend
def test_blend_weights_are_a_partition_shared_only_along_borders(blended):
    app = blended.appearance
    sets = [s.pixel_index for s in app.segments]
    W = segment_blend_weights(app.base, sets, 3.0)
    np.testing.assert_allclose(W.sum(0), 1.0, atol=1e-12)
    assert W.min() >= 0
    largest = int(np.argmax([len(s) for s in sets]))
    # two segments meet half and half: some pixels of each are shared, the rest are own
    for k, idx in enumerate(sets):
        assert (W[k, idx] < 1).any() and (W[k, idx] == 1).any()
        assert np.all(W[k, idx] >= W[:, idx].max(0) - 1e-12)  # its own weighs most
    # with no blend, each segment is its own
    W0 = segment_blend_weights(app.base, sets, 0.0)
    for k, idx in enumerate(sets):
        np.testing.assert_array_equal(W0[k, idx], 1.0)
    skin = sets[largest]
    # the skin fades into the features only near them: some skin pixels are shared...
    assert (W[largest, skin] < 1).any()
    # ...and the skin far from every feature is its own
    own = np.zeros(app.base.n_pixels, bool)
    own[skin] = True
    assert (W[largest, skin] == 1).sum() > 0.5 * len(skin)


def test_blended_synthesis_is_the_model_inside_segments_and_smooth_across(blended):
    app = blended.appearance
    assert app.blended
    rng = np.random.default_rng(0)
    p = rng.normal(size=app.n_modes)
    app.blend_px = 0.0
    hard = app.instance(p)
    np.testing.assert_array_equal(app.synthesis_basis(), app.basis())
    app.blend_px = 3.0
    soft = app.instance(p)
    # linear: mean plus the synthesis modes
    S = app.synthesis_basis()
    np.testing.assert_allclose(
        soft.reshape(-1), app.mean.reshape(-1) + (p * app.sd) @ S, atol=1e-12
    )
    sets = [s.pixel_index for s in app.segments]
    W = segment_blend_weights(app.base, sets, 3.0)
    for k, idx in enumerate(sets):  # where a segment is wholly its own, nothing changes
        keep = idx[W[k, idx] == 1.0]
        assert len(keep)
        np.testing.assert_allclose(soft[keep], hard[keep], atol=1e-12)
    # the step between neighbouring pixels of different segments shrinks
    img_h = app.base.to_image((hard - app.mean).astype(np.float64))
    img_s = app.base.to_image((soft - app.mean).astype(np.float64))
    seg = np.full(app.base.shape, -1)
    for k, idx in enumerate(sets):
        seg[app.base.pixels[idx, 0], app.base.pixels[idx, 1]] = k
    a, b = seg[:, :-1], seg[:, 1:]
    border = (a >= 0) & (b >= 0) & (a != b)
    step_h = np.abs(img_h[:, 1:] - img_h[:, :-1])[border].mean()
    step_s = np.abs(img_s[:, 1:] - img_s[:, :-1])[border].mean()
    assert step_s < 0.6 * step_h


def test_blend_survives_the_model_file_and_the_copy(blended, tmp_path, training):
    assert blended.meta["settings"]["segment_blend_px"] == 3.0
    save_model(tmp_path / "m.npz", blended)
    back = load_model(tmp_path / "m.npz")
    assert back.appearance.blend_px == 3.0
    p = np.linspace(-1, 1, blended.n_appearance_modes)
    np.testing.assert_array_equal(back.appearance.instance(p), blended.appearance.instance(p))
    images, shapes, face = training
    single = build_aam(images, shapes, face.template, fit_sizes=(32.0,))
    assert single.appearance.blend_px == 0.0 and not single.appearance.blended
    assert copy_model(blended, single).appearance.blend_px == 3.0


def test_single_model_basis_unchanged(training):
    images, shapes, face = training
    m = build_aam(images, shapes, face.template, fit_sizes=(32.0,))
    np.testing.assert_array_equal(m.appearance.synthesis_basis(), m.appearance.basis())
    pca = fit_pca(np.zeros((3, 4)))
    assert pca.n_modes == 0
