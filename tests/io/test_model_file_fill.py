"""Model file version 2: the labelled frames' fill patches (studio/core/fill_patches.py)
saved and loaded exactly, checked when damaged; a version-1 file (written here by hand:
no patches) still loads and renders as before them, from the model's own appearance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from studio.core import render_video as rv
from studio.core.builder import build_aam
from studio.core.synthetic import face_template
from studio.core.texture import Texturer
from studio.errors import ModelFileError
from studio.io.model_file import MODEL_VERSION, load_model, read_header, save_model
from tests.core.test_fill_patches import EYES, closed, layout, ramp

H = W = 320


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    rng = np.random.default_rng(0)
    shapes = [layout(200 + 4 * i, (160 + i, 165 - i), i) for i in range(3)]
    shapes = [s + rng.normal(0, 0.8, s.shape) for s in shapes]
    images = [ramp(c=(30 + 10 * i, 20, 60)) for i in range(3)]
    model = build_aam(images, shapes, face_template(), base_size=64.0, fit_sizes=(32.0,))
    path = save_model(tmp_path_factory.mktemp("fill") / "m.npz", model)
    with np.load(path, allow_pickle=False) as z:
        raw = {k: z[k] for k in z.files}
    header = json.loads(str(raw.pop("meta.json")))
    return model, path, raw, header


def _write(path, arrays, header):
    out = dict(arrays)
    out["meta.json"] = np.array(json.dumps(header))
    with open(path, "wb") as f:
        np.savez(f, **out)
    return path


def test_the_patches_are_saved_and_loaded_exactly(saved):
    model, path, raw, header = saved
    assert header["version"] == MODEL_VERSION == 2
    fp = model.fill_patches
    assert header["fill_patches"] == {
        "scale": fp.scale,
        "n_train": 3,
        "regions": [{"name": n, "box": [int(v) for v in b]} for n, b in zip(fp.names, fp.boxes)],
    }
    assert raw["fill.right_eye.patches"].dtype == np.uint8
    got = load_model(path).fill_patches
    assert got.names == fp.names and got.scale == fp.scale
    np.testing.assert_array_equal(got.boxes, fp.boxes)
    np.testing.assert_array_equal(got.shapes, fp.shapes)
    for a, b in zip(got.patches, fp.patches):
        assert a.dtype == np.uint8
        np.testing.assert_array_equal(a, b)


def _version1(saved, tmp_path):
    """The same model as a version-1 file: no fill arrays, no fill_patches entry."""
    _, _, raw, header = saved
    arrays = {k: v for k, v in raw.items() if not k.startswith("fill.")}
    h = {k: v for k, v in header.items() if k != "fill_patches"}
    h["version"] = 1
    h["arrays"] = sorted(arrays)
    return _write(tmp_path / "old.npz", arrays, h)


def test_a_version_1_file_loads_and_renders_as_before(saved, tmp_path):
    model, path, _, _ = saved
    old_path = _version1(saved, tmp_path)
    assert read_header(old_path)["version"] == 1
    old = load_model(old_path)
    assert old.fill_patches is None
    np.testing.assert_array_equal(old.appearance.instance(None), model.appearance.instance(None))
    # a shut-eyed canvas opened to the label: the eyes stretch, the fill is on
    L = layout(180, (158, 160))
    src = closed(L)
    canvas = ramp(c=(50, 40, 70))
    lam = np.zeros(old.n_appearance_modes)
    lam_out = lam.copy()
    lam_out[0] = 1.0
    r_old = rv.VideoRenderer(old, (W, H), type("O", (), {"fill": True})(), Texturer(old))
    out_old = r_old(canvas, src, L, lam_out, lam)
    # as before the patches: the model's own appearance, at the base frame, blended in
    ring = rv.RingMesh(old)
    mesh = ring.frame(src, L, canvas)
    delta, model_fill = rv.change_for(old, Texturer(old))(lam_out, lam, True)
    assert model_fill is not None and (mesh.weight[..., 1] > 0.99).any()
    np.testing.assert_array_equal(out_old, rv.render_video(canvas, mesh, delta, model_fill))
    # and the version-2 file renders its eyes from the patches instead
    new = load_model(path)
    r_new = rv.VideoRenderer(new, (W, H), type("O", (), {"fill": True})(), Texturer(new))
    out_new = r_new(canvas, src, L, lam_out, lam)
    eyes = np.r_[[new.template.groups[e] for e in EYES]].ravel()
    x0, y0 = np.floor(L[eyes].min(0)).astype(int)
    x1, y1 = np.ceil(L[eyes].max(0)).astype(int)
    box = (slice(y0, y1), slice(x0, x1))
    assert np.abs(out_new[box].astype(int) - out_old[box]).max() > 10
    outside = np.ones((H, W), bool)
    outside[box] = False
    np.testing.assert_array_equal(out_new[outside], out_old[outside])


def _damaged(saved, tmp_path, arrays=None, fill=None):
    _, _, raw, header = saved
    a = dict(raw)
    a.update(arrays or {})
    h = dict(header)
    if fill is not None:
        h["fill_patches"] = fill
    return _write(tmp_path / "bad.npz", a, h)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda raw, fill: ({"fill.left_eye.patches": raw["fill.left_eye.patches"] * 1.0}, fill),
            "array 'fill.left_eye.patches' has dtype float64, expected uint8",
        ),
        (
            lambda raw, fill: (
                {"fill.left_eye.patches": raw["fill.left_eye.patches"][:, 1:]},
                fill,
            ),
            "array 'fill.left_eye.patches' has shape",
        ),
        (
            lambda raw, fill: ({}, {**fill, "scale": 0}),
            "header fill_patches.scale is 0, not 1 to 64",
        ),
        (
            lambda raw, fill: ({}, {**fill, "n_train": 4}),
            "array 'fill.shapes' has shape (3, 68, 2), the header and template say (4, 68, 2)",
        ),
        (
            lambda raw, fill: (
                {},
                {**fill, "regions": [{"name": "nose", "box": [0, 0, 2, 2]}]},
            ),
            "header fill_patches.regions[0] names no point group of the template",
        ),
        (
            lambda raw, fill: (
                {},
                {**fill, "regions": [{"name": "left_eye", "box": [5, 5, 5, 9]}]},
            ),
            "header fill_patches.regions[0].box is [5, 5, 5, 9], not a box in the base frame",
        ),
        (lambda raw, fill: ({}, "x"), "header fill_patches is not an object"),
    ],
)
def test_damaged_fill_entries_name_the_file_and_the_problem(saved, tmp_path, change, message):
    _, _, raw, header = saved
    arrays, fill = change(raw, header["fill_patches"])
    path = _damaged(saved, tmp_path, arrays, fill)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    msg = str(e.value)
    assert "bad.npz" in msg and "damaged model file" in msg and message in msg


def test_a_missing_patch_array_is_named(saved, tmp_path):
    _, _, raw, header = saved
    arrays = {k: v for k, v in raw.items() if k != "fill.mouth_inner.patches"}
    h = dict(header)
    h["arrays"] = sorted(arrays)  # the list agrees: the fill entry is what is checked
    path = _write(tmp_path / "gone.npz", arrays, h)
    with pytest.raises(ModelFileError, match=r"gone.npz.*missing array 'fill.mouth_inner.patches'"):
        load_model(path)
