"""The model file's fill-patch entries, checked to the byte and to the message: the tests
that kill tools/mutation.py's survivors of ``_fill_arrays`` and ``_Checker.fill_patches``
(docs/dev/mutation.md). Each damaged file is written by hand with ``np.savez``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from studio.errors import ModelFileError
from studio.io.model_file import load_model, save_model
from tests.io.test_model_file_fill import _write, saved  # noqa: F401  (saved: the fixture)


def _raw(path):
    with np.load(path, allow_pickle=False) as z:
        raw = {k: z[k] for k in z.files}
    return raw, json.loads(str(raw.pop("meta.json")))


def _with_region(saved, tmp_path, box, scale=None, region=0):  # noqa: F811
    """The saved file with region ``region``'s box (and the scale) changed, its patch
    array resized to match (zeros)."""
    _, _, raw, header = saved
    h = json.loads(json.dumps(header))
    fp = h["fill_patches"]
    if scale is not None:
        fp["scale"] = scale
    s = fp["scale"]
    r = fp["regions"][region]
    r["box"] = box
    arrays = dict(raw)
    for q in fp["regions"]:
        key = f"fill.{q['name']}.patches"
        b = q["box"]
        if all(isinstance(v, int) and not isinstance(v, bool) for v in b) and len(b) == 4:
            hh, ww = max(0, (b[3] - b[1]) * s), max(0, (b[2] - b[0]) * s)
            arrays[key] = np.zeros((fp["n_train"], hh, ww, 3), np.uint8)
    return _write(tmp_path / "m.npz", arrays, h), h


def _refused(path, message):
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    assert str(e.value) == f"{path}: damaged model file: {message}"


def _base(saved):  # noqa: F811
    model = saved[0]
    hb, wb = model.appearance.base.shape
    return hb, wb


# ------------------------------------------------------------------ written as documented
def test_the_arrays_are_written_float64_and_uint8_whatever_the_model_holds(saved, tmp_path):  # noqa: F811
    model = saved[0]
    fp = model.fill_patches
    odd = dataclasses.replace(
        fp,
        shapes=fp.shapes.astype(np.float32),
        patches=tuple(p.astype(np.int64) for p in fp.patches),
    )
    path = save_model(tmp_path / "odd.npz", dataclasses.replace(model, fill_patches=odd))
    raw, _ = _raw(path)
    assert raw["fill.shapes"].dtype == np.float64
    for name in fp.names:
        assert raw[f"fill.{name}.patches"].dtype == np.uint8
    got = load_model(path).fill_patches
    for a, b in zip(got.patches, fp.patches):
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------ the scale
def test_a_scale_of_64_loads(saved, tmp_path):  # noqa: F811
    path, _ = _with_region(saved, tmp_path, [0, 0, 1, 1], scale=64)
    fp = load_model(path).fill_patches
    assert fp.scale == 64 and fp.patches[0].shape[1:3] == (64, 64)


@pytest.mark.parametrize("scale", [0, 65])
def test_a_scale_outside_1_to_64_is_refused(saved, tmp_path, scale):  # noqa: F811
    path, _ = _with_region(saved, tmp_path, [0, 0, 1, 1], scale=scale)
    _refused(path, f"header fill_patches.scale is {scale}, not 1 to 64")


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("scale", "2", "header fill_patches.scale is '2', not a count"),
        ("n_train", -1, "header fill_patches.n_train is -1, not a count"),
        ("regions", [], "header fill_patches.regions lists no region"),
        ("regions", {"name": "right_eye"}, "header fill_patches.regions lists no region"),
        (
            "regions",
            ["right_eye"],
            "header fill_patches.regions[0] names no point group of the template",
        ),
    ],
)
def test_damaged_header_entries_are_named(saved, tmp_path, key, value, message):  # noqa: F811
    _, _, raw, header = saved
    h = json.loads(json.dumps(header))
    h["fill_patches"][key] = value
    _refused(_write(tmp_path / "m.npz", raw, h), message)


# ------------------------------------------------------------------ the boxes
def test_a_box_of_the_whole_base_frame_loads(saved, tmp_path):  # noqa: F811
    hb, wb = _base(saved)
    path, _ = _with_region(saved, tmp_path, [0, 0, wb, hb])
    fp = load_model(path).fill_patches
    np.testing.assert_array_equal(fp.boxes[0], [0, 0, wb, hb])
    assert fp.boxes.dtype == np.int64


@pytest.mark.parametrize(
    "box",
    [
        [10, 0, 5, 20],  # x1 before x0 (y ordered)
        [0, 5, 10, 5],  # empty in y
        [3, 3, 3, 9],  # empty in x
        [0.0, 0, 10, 10],  # a float
        [False, 0, 10, 10],  # a bool
        [0, 0, 10],  # three numbers
        "0 0 10 10",  # not a list
        [-1, 0, 10, 10],
        [0, -1, 10, 10],
    ],
)
def test_a_box_that_is_not_one_is_refused(saved, tmp_path, box):  # noqa: F811
    path, _ = _with_region(saved, tmp_path, box)
    _refused(path, f"header fill_patches.regions[0].box is {box!r}, not a box in the base frame")


@pytest.mark.parametrize("dx, dy", [(1, 0), (0, 1)])
def test_a_box_past_the_base_frame_is_refused(saved, tmp_path, dx, dy):  # noqa: F811
    hb, wb = _base(saved)
    box = [0, 0, wb + dx, hb + dy]
    path, _ = _with_region(saved, tmp_path, box)
    _refused(path, f"header fill_patches.regions[0].box is {box!r}, not a box in the base frame")


def test_a_patch_array_of_the_wrong_size_names_both_shapes(saved, tmp_path):  # noqa: F811
    path, h = _with_region(saved, tmp_path, [0, 0, 4, 2])
    raw, _ = _raw(path)
    name = h["fill_patches"]["regions"][0]["name"]
    n, s = h["fill_patches"]["n_train"], h["fill_patches"]["scale"]
    raw[f"fill.{name}.patches"] = np.zeros((n, 2 * s, 4 * s + 1, 3), np.uint8)
    _write(path, raw, h)
    want = (n, 2 * s, 4 * s, 3)
    got = (n, 2 * s, 4 * s + 1, 3)
    _refused(path, f"array 'fill.{name}.patches' has shape {got}, the header says {want}")
