"""The model file, checked entry by entry on a tiny hand-written model (issue 12, mutation
survivors of studio/io/model_file.py).

The file is written here by hand (plain ``np.savez`` of arrays and a JSON header typed out
below), not by the studio's writer, so the reader is checked against the documented
layout; the writer is checked against the same layout. Each damage a user can meet (a file
from a colleague, a truncated copy, an edited header) must give the one message the loader
documents, naming the file and the damaged array or header field.

The model: a 4-point template (a square split into two triangles, segments "upper" and
"lower"), a 4x4 render base frame (16 pixels, every pixel centre inside the square), two
grey fit levels (2x2 and 4x4), three training frames. Loading it takes milliseconds.
"""

from __future__ import annotations

import copy
import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

import studio.io.model_file as model_file
from studio.core.model import AAM, AppearanceModel, FitLevel, SegmentAppearance
from studio.core.pca import PCA
from studio.core.shape import ShapeModel
from studio.core.template import Template
from studio.core.warp import BaseFrame
from studio.errors import ModelFileError
from studio.io.model_file import (
    MODEL_VERSION,
    load_model,
    model_sha256,
    read_header,
    save_model,
)

TEMPLATE = Template(
    name="tiny4",
    point_names=("tl", "tr", "br", "bl"),
    triangles=np.array([[0, 1, 2], [0, 2, 3]]),
    segments={"upper": np.array([0]), "lower": np.array([1])},
)
# corners of a square around the pixel centres 0..side-1: every pixel is inside the mesh
SQUARE4 = [[-0.5, -0.5], [3.5, -0.5], [3.5, 3.5], [-0.5, 3.5]]
SQUARE2 = [[-0.5, -0.5], [1.5, -0.5], [1.5, 1.5], [-0.5, 1.5]]


def _values(seed: int, *shape: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=shape)


def _pca(prefix: str, seed: int, k: int, d: int, total: float) -> tuple[dict, dict]:
    arrays = {
        f"{prefix}.mean": _values(seed, d),
        f"{prefix}.components": _values(seed + 1, k, d),
        f"{prefix}.variances": np.linspace(2.0, 1.0, k),
    }
    return arrays, {"total_variance": total, "n_modes": k}


def _appearance(prefix, seed, channels, side, points, segs):
    """segs: list of (name, pixel_index, n_modes, total_variance)."""
    arrays = {f"{prefix}.base_points": np.array(points, dtype=np.float64)}
    info = []
    for i, (name, idx, k, total) in enumerate(segs):
        arrays[f"{prefix}.seg{i}.pixel_index"] = np.array(idx, dtype=np.int64)
        a, h = _pca(f"{prefix}.seg{i}", seed + 10 * i, k, len(idx) * channels, total)
        arrays.update(a)
        info.append({"name": name, **h})
    return arrays, {"channels": channels, "base_shape": [side, side], "segments": info}


def tiny_file() -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and the header of the tiny model file, as the format documents them."""
    arrays = {"shape.mean": np.array(SQUARE4) - 1.5}
    a, shape_info = _pca("shape.pca", 1, 2, 8, 5.5)
    arrays.update(a)
    a, app = _appearance(
        "appearance",
        20,
        3,
        4,
        SQUARE4,
        [("upper", range(10), 2, 7.25), ("lower", range(10, 16), 1, 3.0)],
    )
    arrays.update(a)
    a, lv0 = _appearance(
        "level0", 40, 1, 2, SQUARE2, [("upper", [3, 0], 1, 1.5), ("lower", [1, 2], 1, 0.5)]
    )
    arrays.update(a)
    a, lv1 = _appearance(
        "level1",
        60,
        1,
        4,
        SQUARE4,
        [("upper", range(10), 1, 2.0), ("lower", range(10, 16), 2, 1.0)],
    )
    arrays.update(a)
    arrays["training.shape_params"] = _values(80, 3, 2)
    arrays["training.appearance_params"] = _values(81, 3, 3)
    arrays["training.poses"] = _values(82, 3, 4)
    header = {
        "format": "studio-aam",
        "version": 1,
        "template": TEMPLATE.to_dict(),
        "template_fingerprint": TEMPLATE.fingerprint(),
        "shape": shape_info,
        "appearance": app,
        "fit_levels": [{"face_size": 2.0, **lv0}, {"face_size": 4.0, **lv1}],
        "meta": {"person": "tiny", "take": [1, 2]},
        "arrays": sorted(arrays),
    }
    return arrays, header


ARRAYS, HEADER = tiny_file()


def write(path: Path, arrays: dict | None = None, header: object = None) -> Path:
    """The tiny file (or the given arrays/header) written as a plain npz at ``path``."""
    arrays = dict(ARRAYS if arrays is None else arrays)
    header = HEADER if header is None else header
    arrays["meta.json"] = np.array(json.dumps(header))
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _pca_of(prefix: str, info: dict) -> PCA:
    return PCA(
        ARRAYS[f"{prefix}.mean"],
        ARRAYS[f"{prefix}.components"],
        ARRAYS[f"{prefix}.variances"],
        info["total_variance"],
    )


def _app_of(prefix: str, info: dict) -> AppearanceModel:
    shape = tuple(info["base_shape"])
    base = BaseFrame.build(ARRAYS[f"{prefix}.base_points"], TEMPLATE.triangles, shape)
    segs = [
        SegmentAppearance(
            s["name"], ARRAYS[f"{prefix}.seg{i}.pixel_index"], _pca_of(f"{prefix}.seg{i}", s)
        )
        for i, s in enumerate(info["segments"])
    ]
    return AppearanceModel(base=base, channels=info["channels"], segments=segs)


def tiny_model() -> AAM:
    """The tiny model as an object, made from the same hand-written values."""
    return AAM(
        template=TEMPLATE,
        shape=ShapeModel(ARRAYS["shape.mean"], _pca_of("shape.pca", HEADER["shape"])),
        appearance=_app_of("appearance", HEADER["appearance"]),
        fit_levels=[
            FitLevel(lv["face_size"], _app_of(f"level{i}", lv))
            for i, lv in enumerate(HEADER["fit_levels"])
        ],
        training_shape_params=ARRAYS["training.shape_params"],
        training_appearance_params=ARRAYS["training.appearance_params"],
        training_poses=ARRAYS["training.poses"],
        meta={"person": "tiny", "take": [1, 2]},
    )


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and np.array_equal(a, b)


def assert_loaded_is_tiny(m: AAM, arrays: dict = ARRAYS, header: dict = HEADER) -> None:
    """Every field of a loaded model against the hand-written file."""
    assert m.template.fingerprint() == TEMPLATE.fingerprint() and m.template.name == "tiny4"
    _same(m.shape.mean, arrays["shape.mean"])
    for got, prefix, info in [(m.shape.pca, "shape.pca", header["shape"])]:
        _same(got.mean, arrays[f"{prefix}.mean"])
        _same(got.components, arrays[f"{prefix}.components"])
        _same(got.variances, arrays[f"{prefix}.variances"])
        assert got.total_variance == info["total_variance"]
        assert type(got.total_variance) is float
    apps = [("appearance", m.appearance, header["appearance"])]
    apps += [
        (f"level{i}", lv.appearance, header["fit_levels"][i]) for i, lv in enumerate(m.fit_levels)
    ]
    assert [lv.face_size for lv in m.fit_levels] == [h["face_size"] for h in header["fit_levels"]]
    assert all(type(lv.face_size) is float for lv in m.fit_levels)
    for prefix, app, info in apps:
        assert app.channels == info["channels"]
        assert app.base.shape == tuple(info["base_shape"])
        n_pixels = sum(
            len(arrays[f"{prefix}.seg{i}.pixel_index"]) for i in range(len(app.segments))
        )
        assert app.base.n_pixels == n_pixels
        _same(app.base.base_points, arrays[f"{prefix}.base_points"])
        _same(app.base.triangles, [[0, 1, 2], [0, 2, 3]])
        assert [s.name for s in app.segments] == [s["name"] for s in info["segments"]]
        for i, (seg, sinfo) in enumerate(zip(app.segments, info["segments"])):
            _same(seg.pixel_index, arrays[f"{prefix}.seg{i}.pixel_index"])
            assert seg.pixel_index.dtype == np.int64
            _same(seg.pca.mean, arrays[f"{prefix}.seg{i}.mean"])
            _same(seg.pca.components, arrays[f"{prefix}.seg{i}.components"])
            _same(seg.pca.variances, arrays[f"{prefix}.seg{i}.variances"])
            assert seg.pca.total_variance == sinfo["total_variance"]
            for a in (seg.pca.mean, seg.pca.components, seg.pca.variances):
                assert a.dtype == np.float64
    for key in ("shape_params", "appearance_params", "poses"):
        got = getattr(m, f"training_{key}")
        _same(got, arrays[f"training.{key}"])
        assert got.dtype == np.float64
    assert m.meta == header.get("meta", {})


# ------------------------------------------------------------------ writing and reading
def test_the_hand_written_file_loads_with_every_value(tmp_path):
    m = load_model(write(tmp_path / "tiny.npz"))
    assert_loaded_is_tiny(m)
    assert read_header(tmp_path / "tiny.npz") == HEADER
    m = load_model(str(tmp_path / "tiny.npz"), template=TEMPLATE)  # str path, same template
    assert_loaded_is_tiny(m)


def test_the_writer_writes_the_documented_layout(tmp_path):
    path = tmp_path / "written.model"
    got = save_model(path, tiny_model())
    assert got == path and isinstance(got, Path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["written.model"]
    with np.load(path, allow_pickle=False) as z:
        raw = {k: z[k] for k in z.files}
    header = json.loads(str(raw.pop("meta.json")))
    assert header["version"] == MODEL_VERSION
    assert header == {**HEADER, "version": MODEL_VERSION}
    assert sorted(raw) == sorted(ARRAYS)
    for k, v in ARRAYS.items():
        _same(raw[k], v)
    # and a str path is written at exactly that path too
    assert save_model(str(tmp_path / "s.npz"), tiny_model()) == tmp_path / "s.npz"


def test_float32_and_unsigned_arrays_load_as_float64_and_int64(tmp_path):
    arrays = {
        k: (v.astype(np.float32) if v.dtype.kind == "f" else v.astype(np.uint16))
        for k, v in ARRAYS.items()
    }
    m = load_model(write(tmp_path / "f32.npz", arrays))
    assert_loaded_is_tiny(m, {k: v.astype(np.float64) for k, v in arrays.items()})


def test_a_header_without_arrays_list_or_meta_loads(tmp_path):
    h = copy.deepcopy(HEADER)
    del h["arrays"], h["meta"]
    m = load_model(write(tmp_path / "old.npz", header=h))
    assert m.meta == {}
    assert_loaded_is_tiny(m, header={**HEADER, "meta": {}})


def test_a_header_listing_its_own_entry_loads(tmp_path):
    h = copy.deepcopy(HEADER)
    h["arrays"] = sorted([*HEADER["arrays"], "meta.json"])
    assert_loaded_is_tiny(load_model(write(tmp_path / "self.npz", header=h)))


def test_model_sha256_is_the_sha256_of_the_bytes(tmp_path):
    path = write(tmp_path / "h.npz")
    assert model_sha256(path) == hashlib.sha256(path.read_bytes()).hexdigest()
    assert model_sha256(str(path)) == hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------ bounds that load
def _edit(header_change=None, array_change=None):
    arrays = {k: v.copy() for k, v in ARRAYS.items()}
    header = copy.deepcopy(HEADER)
    if header_change:
        header_change(header)
    if array_change:
        array_change(arrays)
    return arrays, header


def _no_shape_modes(h, a):
    h["shape"]["n_modes"] = 0
    a["shape.pca.components"] = np.zeros((0, 8))
    a["shape.pca.variances"] = np.zeros(0)
    a["training.shape_params"] = np.zeros((3, 0))


def _row_frame(side):
    """Level 0 in a 1 x side frame: pixel centres (0, 0..3) inside, 4 pixels."""

    def change(h, a):
        lv = h["fit_levels"][0]
        lv["base_shape"] = [1, side]
        a["level0.base_points"] = np.array([[-0.5, -0.5], [3.5, -0.5], [3.5, 0.5], [-0.5, 0.5]])
        a["level0.seg0.pixel_index"] = np.array([0, 1])
        a["level0.seg1.pixel_index"] = np.array([2, 3])

    return change


def _empty_segment(h, a):
    lv = h["fit_levels"][0]
    lv["segments"].append({"name": "nothing", "total_variance": 0.0, "n_modes": 1})
    a["level0.seg2.pixel_index"] = np.zeros(0, np.int64)
    a["level0.seg2.mean"] = np.zeros(0)
    a["level0.seg2.components"] = np.zeros((1, 0))
    a["level0.seg2.variances"] = np.zeros(1)


LOADS = {
    "zero shape modes": _no_shape_modes,
    "zero total variance and a zero variance": lambda h, a: (
        h["shape"].update(total_variance=0),
        a.update({"shape.pca.variances": np.array([1.0, 0.0])}),
    ),
    "integer total variance": lambda h, a: h["shape"].update(total_variance=5),
    "a tiny positive face size": lambda h, a: h["fit_levels"][0].update(face_size=1e-9),
    "a 1 x 16384 base frame": _row_frame(16384),
    "a segment without pixels": _empty_segment,
    "pixel indices as int32": lambda h, a: a.update(
        {"appearance.seg0.pixel_index": np.arange(10, dtype=np.int32)}
    ),
}


@pytest.mark.parametrize("case", sorted(LOADS))
def test_values_at_the_bounds_load(tmp_path, case):
    arrays, header = _edit()
    LOADS[case](header, arrays)
    m = load_model(write(tmp_path / "edge.npz", arrays, header))
    assert_loaded_is_tiny(m, arrays, header)
    if case == "a 1 x 16384 base frame":
        assert m.fit_levels[0].base.shape == (1, 16384) and m.fit_levels[0].base.n_pixels == 4


# ------------------------------------------------------------------ damage: exact messages
def _set(path, value):
    """A change setting header[path...] = value (KeyError: remove the key)."""

    def change(h, a):
        *where, last = path
        for w in where:
            h = h[w]
        if value is KeyError:
            del h[last]
        else:
            h[last] = value

    return change


def _arr(key, value):
    def change(h, a):
        if value is None:
            del a[key]
        else:
            a[key] = value

    return change


def _both(*changes):
    def change(h, a):
        for c in changes:
            c(h, a)

    return change


def _drop_from_file_and_list(*keys):
    def change(h, a):
        for k in keys:
            del a[k]
        h["arrays"] = [k for k in h["arrays"] if k not in keys]

    return change


def _nan_at(key, value):
    def change(h, a):
        v = a[key].copy()
        v.reshape(-1)[3] = value
        a[key] = v

    return change


def _lower_misses_one(h, a):
    a["appearance.seg1.pixel_index"] = np.arange(10, 15)
    a["appearance.seg1.mean"] = np.zeros(15)
    a["appearance.seg1.components"] = np.zeros((1, 15))


DAMAGE = {
    # header entries (the message after "<path>: ")
    "shape not an object": (
        _set(["shape"], [1]),
        "damaged model file: header 'shape' is not an object",
    ),
    "shape missing": (
        _set(["shape"], KeyError),
        "damaged model file: header 'shape' is not an object",
    ),
    "n_modes a bool": (
        _set(["shape", "n_modes"], True),
        "damaged model file: header shape.n_modes is True, not a count",
    ),
    "n_modes negative": (
        _set(["shape", "n_modes"], -1),
        "damaged model file: header shape.n_modes is -1, not a count",
    ),
    "n_modes a float": (
        _set(["shape", "n_modes"], 2.0),
        "damaged model file: header shape.n_modes is 2.0, not a count",
    ),
    "n_modes missing": (
        _set(["shape", "n_modes"], KeyError),
        "damaged model file: header shape.n_modes is None, not a count",
    ),
    "total variance a bool": (
        _set(["shape", "total_variance"], False),
        "damaged model file: header shape.total_variance is False, not a number",
    ),
    "total variance text": (
        _set(["shape", "total_variance"], "5.5"),
        "damaged model file: header shape.total_variance is '5.5', not a number",
    ),
    "total variance NaN": (
        _set(["shape", "total_variance"], float("nan")),
        "damaged model file: header shape.total_variance is nan, not a number",
    ),
    "total variance infinite": (
        _set(["shape", "total_variance"], float("inf")),
        "damaged model file: header shape.total_variance is inf, not a number",
    ),
    "total variance negative": (
        _set(["shape", "total_variance"], -0.5),
        "damaged model file: header shape.total_variance is -0.5",
    ),
    "segment total variance missing": (
        _set(["appearance", "segments", 1, "total_variance"], KeyError),
        "damaged model file: header appearance.segments[1].total_variance is None, not a number",
    ),
    "appearance not an object": (
        _set(["appearance"], []),
        "damaged model file: header appearance is not an object",
    ),
    "channels 2": (
        _set(["appearance", "channels"], 2),
        "damaged model file: header appearance.channels is 2, not 1 or 3",
    ),
    "channels 0": (
        _set(["fit_levels", 1, "channels"], 0),
        "damaged model file: header fit_levels[1].channels is 0, not 1 or 3",
    ),
    "channels 4": (
        _set(["appearance", "channels"], 4),
        "damaged model file: header appearance.channels is 4, not 1 or 3",
    ),
    "channels missing": (
        _set(["appearance", "channels"], KeyError),
        "damaged model file: header appearance.channels is None, not a count",
    ),
    "base shape text": (
        _set(["appearance", "base_shape"], "4x4"),
        "damaged model file: header appearance.base_shape is '4x4', not (height, width)",
    ),
    "base shape of 3": (
        _set(["appearance", "base_shape"], [4, 4, 3]),
        "damaged model file: header appearance.base_shape is [4, 4, 3], not (height, width)",
    ),
    "base shape of 1": (
        _set(["appearance", "base_shape"], [4]),
        "damaged model file: header appearance.base_shape is [4], not (height, width)",
    ),
    "base shape floats": (
        _set(["appearance", "base_shape"], [4, 4.0]),
        "damaged model file: header appearance.base_shape is [4, 4.0], not (height, width)",
    ),
    "base shape bools": (
        _set(["appearance", "base_shape"], [True, 4]),
        "damaged model file: header appearance.base_shape is [True, 4], not (height, width)",
    ),
    "base shape 0": (
        _set(["appearance", "base_shape"], [4, 0]),
        "damaged model file: header appearance.base_shape is [4, 0], not (height, width)",
    ),
    "base shape too large": (
        _set(["fit_levels", 0, "base_shape"], [16385, 2]),
        "damaged model file: header fit_levels[0].base_shape is [16385, 2], not (height, width)",
    ),
    "base shape missing": (
        _set(["appearance", "base_shape"], KeyError),
        "damaged model file: header appearance.base_shape is None, not (height, width)",
    ),
    "segments empty": (
        _set(["appearance", "segments"], []),
        "damaged model file: header appearance.segments lists no segment",
    ),
    "segments not a list": (
        _set(["fit_levels", 0, "segments"], {"name": "upper"}),
        "damaged model file: header fit_levels[0].segments lists no segment",
    ),
    "segment without a name": (
        _set(["appearance", "segments", 1, "name"], KeyError),
        "damaged model file: header appearance.segments[1] has no name",
    ),
    "segment name a number": (
        _set(["fit_levels", 1, "segments", 0, "name"], 7),
        "damaged model file: header fit_levels[1].segments[0] has no name",
    ),
    "segment not an object": (
        _set(["appearance", "segments", 0], "upper"),
        "damaged model file: header appearance.segments[0] has no name",
    ),
    "fit levels empty": (
        _set(["fit_levels"], []),
        "damaged model file: header 'fit_levels' lists no fit level",
    ),
    "fit levels an object": (
        _set(["fit_levels"], {"face_size": 2.0}),
        "damaged model file: header 'fit_levels' lists no fit level",
    ),
    "face size 0": (
        _set(["fit_levels", 0, "face_size"], 0),
        "damaged model file: header fit_levels[0].face_size is 0",
    ),
    "face size negative": (
        _set(["fit_levels", 1, "face_size"], -4.0),
        "damaged model file: header fit_levels[1].face_size is -4.0",
    ),
    "face size text": (
        _set(["fit_levels", 1, "face_size"], "big"),
        "damaged model file: header fit_levels[1].face_size is 'big', not a number",
    ),
    "level not an object": (
        _set(["fit_levels", 1], 4.0),
        "damaged model file: header fit_levels[1].face_size is None, not a number",
    ),
    "meta a list": (_set(["meta"], ["tiny"]), "damaged model file: header 'meta' is not an object"),
    "settings not an object": (
        _set(["meta", "settings"], 5),
        "damaged model file (AttributeError: 'int' object has no attribute 'get')",
    ),
    "arrays not a list": (
        _set(["arrays"], "shape.mean"),
        "damaged model header ('arrays' is not a list)",
    ),
    # arrays
    "listed arrays missing": (
        _arr("shape.mean", None),
        "damaged model file: missing arrays ['shape.mean']",
    ),
    "six listed arrays missing (five named)": (
        _both(*(_arr(k, None) for k in sorted(ARRAYS)[-6:])),
        f"damaged model file: missing arrays {sorted(ARRAYS)[-6:-1]}",
    ),
    "an unlisted array missing": (
        _drop_from_file_and_list("training.poses"),
        "damaged model file: missing array 'training.poses'",
    ),
    "mean one point short": (
        _arr("shape.mean", ARRAYS["shape.mean"][:3]),
        "damaged model file: array 'shape.mean' has shape (3, 2), "
        "the header and template say (4, 2)",
    ),
    "mean flattened": (
        _arr("shape.mean", ARRAYS["shape.mean"].reshape(-1)),
        "damaged model file: array 'shape.mean' has shape (8,), the header and template say (4, 2)",
    ),
    "components of another mode count": (
        _arr("shape.pca.components", ARRAYS["shape.pca.components"][:1]),
        "damaged model file: array 'shape.pca.components' has shape (1, 8), "
        "the header and template say (2, 8)",
    ),
    "variances of another mode count": (
        _arr("shape.pca.variances", np.ones(3)),
        "damaged model file: array 'shape.pca.variances' has shape (3,), "
        "the header and template say (2)",
    ),
    "a segment's mean for grey pixels in a colour model": (
        _arr("appearance.seg1.mean", np.zeros(6)),
        "damaged model file: array 'appearance.seg1.mean' has shape (6,), "
        "the header and template say (18)",
    ),
    "base points of another template": (
        _arr("level1.base_points", np.zeros((5, 2))),
        "damaged model file: array 'level1.base_points' has shape (5, 2), "
        "the header and template say (4, 2)",
    ),
    "pixel index two-dimensional": (
        _arr("appearance.seg0.pixel_index", np.arange(10).reshape(2, 5)),
        "damaged model file: array 'appearance.seg0.pixel_index' has shape (2, 5), "
        "the header and template say (any)",
    ),
    "training shape params of another mode count": (
        _arr("training.shape_params", np.zeros((3, 3))),
        "damaged model file: array 'training.shape_params' has shape (3, 3), "
        "the header and template say (any, 2)",
    ),
    "training appearance params of another frame count": (
        _arr("training.appearance_params", np.zeros((2, 3))),
        "damaged model file: array 'training.appearance_params' has shape (2, 3), "
        "the header and template say (3, 3)",
    ),
    "training poses of another frame count": (
        _arr("training.poses", np.zeros((4, 4))),
        "damaged model file: array 'training.poses' has shape (4, 4), "
        "the header and template say (3, 4)",
    ),
    "integer mean": (
        _arr("level0.seg0.mean", np.array([1, 2])),
        "damaged model file: array 'level0.seg0.mean' has dtype int64, expected floating point",
    ),
    "complex mean": (
        _arr("shape.mean", ARRAYS["shape.mean"].astype(np.complex128)),
        "damaged model file: array 'shape.mean' has dtype complex128, expected floating point",
    ),
    "a NaN": (
        _nan_at("level1.seg1.components", np.nan),
        "damaged model file: array 'level1.seg1.components' holds NaN or infinite values",
    ),
    "an infinity": (
        _nan_at("training.poses", -np.inf),
        "damaged model file: array 'training.poses' holds NaN or infinite values",
    ),
    "float pixel index": (
        _arr("level0.seg1.pixel_index", np.array([1.0, 2.0])),
        "damaged model file: array 'level0.seg1.pixel_index' has dtype float64, expected integers",
    ),
    "bool pixel index": (
        _arr("level0.seg1.pixel_index", np.array([True, False])),
        "damaged model file: array 'level0.seg1.pixel_index' has dtype bool, expected integers",
    ),
    "negative variances": (
        _arr("appearance.seg0.variances", np.array([1.0, -1e-12])),
        "damaged model file: array 'appearance.seg0.variances' has negative variances",
    ),
    "pixel index below 0": (
        _arr("appearance.seg0.pixel_index", np.r_[-1, 1:10]),
        "damaged model file: array appearance.seg0.pixel_index points outside the mesh's 16 pixels",
    ),
    "pixel index at the pixel count": (
        _arr("appearance.seg1.pixel_index", np.r_[10:15, 16]),
        "damaged model file: array appearance.seg1.pixel_index points outside the mesh's 16 pixels",
    ),
    "pixel index past a 2x2 level": (
        _arr("level0.seg0.pixel_index", np.array([3, 4])),
        "damaged model file: array level0.seg0.pixel_index points outside the mesh's 4 pixels",
    ),
    "a pixel twice in one segment": (
        _arr("appearance.seg0.pixel_index", np.r_[0:9, 8]),
        "damaged model file: array appearance.seg0.pixel_index repeats pixels",
    ),
    "a pixel in two segments": (
        _arr("level0.seg1.pixel_index", np.array([1, 3])),
        "damaged model file: array level0.seg1.pixel_index repeats pixels",
    ),
    "a pixel in no segment": (
        _lower_misses_one,
        "damaged model file: the segments of appearance cover 15 of the mesh's 16 pixels "
        "(appearance arrays do not match the mesh)",
    ),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_each_damage_has_its_message_naming_file_and_entry(tmp_path, case):
    change, problem = DAMAGE[case]
    arrays, header = _edit()
    change(header, arrays)
    path = write(tmp_path / "bad.npz", arrays, header)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    assert str(e.value) == f"{path}: {problem}"
    assert e.value.path == path


# ------------------------------------------------------------------ header and template
def test_a_template_the_studio_refuses_is_named(tmp_path):
    h = copy.deepcopy(HEADER)
    h["template"]["format"] = "studio-tmpl"
    path = write(tmp_path / "t.npz", header=h)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    assert str(e.value) == (
        f"{path}: bad template inside the model: not a studio template (format='studio-tmpl')"
    )


@pytest.mark.parametrize(
    "template, problem",
    [
        (KeyError, "(KeyError: 'template')"),
        (5, "(AttributeError: 'int' object has no attribute 'get')"),
        (
            {"format": "studio-template", "version": "one"},
            "(ValueError: invalid literal for int() with base 10: 'one')",
        ),
        (
            {"format": "studio-template", "version": [1]},
            "(TypeError: int() argument must be a string, a bytes-like object or a real "
            "number, not 'list')",
        ),
    ],
)
def test_a_template_that_cannot_be_read_is_named(tmp_path, template, problem):
    h = copy.deepcopy(HEADER)
    if template is KeyError:
        del h["template"]
    else:
        h["template"] = template
    path = write(tmp_path / "t.npz", header=h)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    assert str(e.value) == f"{path}: bad template inside the model {problem}"


def test_another_template_is_named_with_both(tmp_path):
    other = Template(name="tri3", point_names=("a", "b", "c"), triangles=np.array([[0, 1, 2]]))
    path = write(tmp_path / "t.npz")
    with pytest.raises(ModelFileError) as e:
        load_model(path, template=other)
    assert str(e.value) == (
        f"{path}: model was built on template 'tiny4' (4 points), which is not the session's"
        " template 'tri3' (3 points)"
    )


@pytest.mark.parametrize("read", [read_header, load_model])
def test_header_problems_have_their_messages(tmp_path, read):
    cases = [
        ({**HEADER, "format": "studio-track"}, "not a studio model file (format 'studio-track')"),
        (
            {k: v for k, v in HEADER.items() if k != "format"},
            "not a studio model file (format None)",
        ),
        ({**HEADER, "version": 0}, "damaged model header (version 0)"),
        ({**HEADER, "version": -3}, "damaged model header (version -3)"),
        ({**HEADER, "version": "1"}, "damaged model header (version '1')"),
        (
            {**HEADER, "version": MODEL_VERSION + 1},
            f"model file version {MODEL_VERSION + 1} is newer than this studio reads "
            f"(version {MODEL_VERSION}); update the studio",
        ),
        (["studio-aam"], "damaged model header (not a JSON object)"),
        ("studio-aam", "damaged model header (not a JSON object)"),
    ]
    for i, (header, problem) in enumerate(cases):
        path = write(tmp_path / f"h{i}.npz", header=header)
        with pytest.raises(ModelFileError) as e:
            read(path)
        assert str(e.value) == f"{path}: {problem}", i
    for v in range(1, MODEL_VERSION + 1):  # every version up to this studio's reads
        assert (
            read_header(write(tmp_path / "v.npz", header={**HEADER, "version": v}))["version"] == v
        )


def _with_entry(path: Path, entry: np.ndarray | None) -> Path:
    arrays = dict(ARRAYS)
    if entry is not None:
        arrays["meta.json"] = entry
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


@pytest.mark.parametrize("read", [read_header, load_model])
def test_header_entry_problems_have_their_messages(tmp_path, read):
    text = json.dumps(HEADER)
    cases = [
        (None, "not a studio model file (no header)"),
        (np.array(text.encode()), "damaged model header (not a text entry)"),
        (np.array([text]), "damaged model header (not a text entry)"),
        (
            np.array("{'format': 'studio-aam'}"),
            "damaged model header: Expecting property name enclosed in double quotes",
        ),
        (np.array(""), "damaged model header: Expecting value"),
    ]
    for i, (entry, problem) in enumerate(cases):
        path = _with_entry(tmp_path / f"e{i}.npz", entry)
        with pytest.raises(ModelFileError) as e:
            read(path)
        assert str(e.value) == f"{path}: {problem}", i


# ------------------------------------------------------------------ the archive itself
@pytest.mark.parametrize("read", [read_header, load_model])
def test_archive_problems_have_their_messages(tmp_path, read):
    good = write(tmp_path / "good.npz").read_bytes()
    (tmp_path / "folder.npz").mkdir()
    (tmp_path / "truncated.npz").write_bytes(good[: len(good) // 2])
    (tmp_path / "text.npz").write_text("hello")
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "pk.npz").write_bytes(b"PK\x03")  # shorter than a zip's signature
    cases = {
        "missing.npz": "no such model file",
        "folder.npz": "is a folder, not a model file",
        "truncated.npz": "damaged model file: the archive is truncated (its directory, at "
        "the end of the file, is missing)",
        "text.npz": "not a readable model file (not an .npz archive)",
        "empty.npz": "not a readable model file (not an .npz archive)",
        "pk.npz": "not a readable model file (not an .npz archive)",
    }
    for name, problem in cases.items():
        with pytest.raises(ModelFileError) as e:
            read(tmp_path / name)
        assert str(e.value) == f"{tmp_path / name}: {problem}", name


def _corrupt_member(src: Path, dst: Path, member: str) -> Path:
    """A copy of ``src`` with one byte of ``member``'s stored data flipped (CRC error)."""
    data = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as z:
        info = z.getinfo(member)
    # local header: 30 bytes + name + extra, then the (stored, uncompressed) data
    n_name = int.from_bytes(data[info.header_offset + 26 : info.header_offset + 28], "little")
    n_extra = int.from_bytes(data[info.header_offset + 28 : info.header_offset + 30], "little")
    at = info.header_offset + 30 + n_name + n_extra + info.file_size - 2
    data[at] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def test_a_damaged_header_member_is_named(tmp_path):
    path = _corrupt_member(write(tmp_path / "good.npz"), tmp_path / "crc.npz", "meta.json.npy")
    with pytest.raises(ModelFileError) as e:
        read_header(path)
    assert str(e.value) == (
        f"{path}: damaged model file (not a valid zip archive "
        "(Bad CRC-32 for file 'meta.json.npy'))"
    )
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    assert str(e.value).startswith(f"{path}: damaged archive (member 'meta.json.npy')")


@pytest.mark.parametrize(
    "error, shown",
    [
        (PermissionError(13, "Permission denied"), "Permission denied"),
        (OSError("the disk went away"), "the disk went away"),
    ],
)
@pytest.mark.parametrize("read", [read_header, load_model])
def test_a_file_that_cannot_be_read_is_named(tmp_path, monkeypatch, read, error, shown):
    path = write(tmp_path / "locked.npz")

    def refuse(*args, **kwargs):
        raise error

    monkeypatch.setattr(model_file, "open", refuse, raising=False)
    with pytest.raises(ModelFileError) as e:
        read(path)
    assert str(e.value) == f"{path}: cannot be read ({shown})"


# ------------------------------------------------------------------ fit-level templates
def _with_templates(h, a, k=3):
    """Level 1 (3 modes) keeps ``k`` training frames' appearance parameters."""
    h["fit_levels"][1]["n_templates"] = k
    a["level1.templates"] = _values(90, k, 3)
    h["arrays"] = sorted(a)


def test_fit_level_templates_load_when_the_header_counts_them(tmp_path):
    arrays, header = _edit()
    _with_templates(header, arrays)
    m = load_model(write(tmp_path / "tpl.npz", arrays, header))
    assert m.fit_levels[0].templates is None  # a level without them
    got = m.fit_levels[1].templates
    _same(got, arrays["level1.templates"])
    assert got.dtype == np.float64
    assert_loaded_is_tiny(m, arrays, header)
    arrays, header = _edit()
    _with_templates(header, arrays, k=0)  # none kept: an empty (0, 3) array
    assert load_model(write(tmp_path / "tpl0.npz", arrays, header)).fit_levels[
        1
    ].templates.shape == (0, 3)


def test_the_writer_writes_fit_level_templates(tmp_path):
    m = tiny_model()
    m.fit_levels[1].templates = _values(90, 3, 3)
    path = save_model(tmp_path / "tpl.npz", m)
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["meta.json"]))
        _same(z["level1.templates"], m.fit_levels[1].templates)
        assert "level0.templates" not in z.files
    assert header["fit_levels"][1]["n_templates"] == 3
    assert "n_templates" not in header["fit_levels"][0]
    assert "level1.templates" in header["arrays"]
    _same(load_model(path).fit_levels[1].templates, m.fit_levels[1].templates)


@pytest.mark.parametrize(
    "change, problem",
    [
        (
            lambda h, a: a.update({"level1.templates": np.zeros((3, 2))}),
            "array 'level1.templates' has shape (3, 2), the header and template say (3, 3)",
        ),
        (
            lambda h, a: a.update({"level1.templates": np.zeros((2, 3))}),
            "array 'level1.templates' has shape (2, 3), the header and template say (3, 3)",
        ),
        (
            lambda h, a: a.update({"level1.templates": np.full((3, 3), np.nan)}),
            "array 'level1.templates' holds NaN or infinite values",
        ),
        (
            lambda h, a: h["fit_levels"][1].update(n_templates=True),
            "header fit_levels[1].n_templates is True, not a count",
        ),
        (
            lambda h, a: h["fit_levels"][1].update(n_templates=-1),
            "header fit_levels[1].n_templates is -1, not a count",
        ),
        (
            lambda h, a: (a.pop("level1.templates"), h.update(arrays=sorted(a))),
            "missing array 'level1.templates'",
        ),
    ],
)
def test_damaged_fit_level_templates_are_named(tmp_path, change, problem):
    arrays, header = _edit()
    _with_templates(header, arrays)
    change(header, arrays)
    path = write(tmp_path / "bad.npz", arrays, header)
    with pytest.raises(ModelFileError) as e:
        load_model(path)
    assert str(e.value) == f"{path}: damaged model file: {problem}"
