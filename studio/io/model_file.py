"""AAM model files: one ``.npz`` of plain arrays plus a JSON header stored inside it.

The header (key ``meta.json``, a 0-d unicode array) carries ``format``, ``version``, the
template, the model's settings and the list of arrays. Arrays are plain numeric; the file is
read with ``allow_pickle=False``, so a model from a colleague cannot run code. The file is
written atomically at exactly the path given.

Version 2 (this studio) adds the optional ``fill_patches`` header entry with its arrays
``fill.shapes`` and ``fill.<region>.patches`` (uint8): the labelled frames' own eye and
inner-mouth pixels (:mod:`studio.core.fill_patches`). Version 1 files have none and load
with ``fill_patches`` None (the video render then fills from the model's appearance, as
it did).
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np

from studio.core.fill_patches import FillPatches
from studio.core.model import AAM, AppearanceModel, FitLevel, SegmentAppearance
from studio.core.pca import PCA
from studio.core.shape import ShapeModel
from studio.core.template import Template
from studio.core.warp import BaseFrame
from studio.errors import ModelFileError, TemplateError
from studio.io.atomic import write_npz_atomic
from studio.io.files import _ARCHIVE_ERRORS, _describe, file_sha256, read_npz

MODEL_FORMAT = "studio-aam"
MODEL_VERSION = 2


def _pca_arrays(prefix: str, pca: PCA, out: dict) -> dict:
    out[f"{prefix}.mean"] = pca.mean
    out[f"{prefix}.components"] = pca.components
    out[f"{prefix}.variances"] = pca.variances
    return {"total_variance": pca.total_variance, "n_modes": pca.n_modes}


def _appearance_arrays(prefix: str, app: AppearanceModel, out: dict) -> dict:
    out[f"{prefix}.base_points"] = app.base.base_points
    segs = []
    for i, s in enumerate(app.segments):
        out[f"{prefix}.seg{i}.pixel_index"] = s.pixel_index
        info = _pca_arrays(f"{prefix}.seg{i}", s.pca, out)
        segs.append({"name": s.name, **info})
    return {"channels": app.channels, "base_shape": list(app.base.shape), "segments": segs}


def _fill_arrays(fp: FillPatches | None, out: dict) -> dict | None:
    if fp is None:
        return None
    out["fill.shapes"] = np.asarray(fp.shapes, np.float64)
    regions = []
    for name, box, patches in zip(fp.names, fp.boxes, fp.patches):
        out[f"fill.{name}.patches"] = np.asarray(patches, np.uint8)
        regions.append({"name": name, "box": [int(v) for v in box]})
    return {"scale": int(fp.scale), "n_train": int(fp.n_train), "regions": regions}


def save_model(path: str | Path, model: AAM) -> Path:
    """Write ``model`` to ``path`` (exactly that path) atomically; returns the path."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    arrays["shape.mean"] = model.shape.mean
    shape_info = _pca_arrays("shape.pca", model.shape.pca, arrays)
    app_info = _appearance_arrays("appearance", model.appearance, arrays)
    levels = []
    for i, lv in enumerate(model.fit_levels):
        levels.append(
            {"face_size": lv.face_size, **_appearance_arrays(f"level{i}", lv.appearance, arrays)}
        )
        if lv.templates is not None:  # optional: files without it load with None
            arrays[f"level{i}.templates"] = lv.templates
            levels[-1]["n_templates"] = len(lv.templates)
    arrays["training.shape_params"] = model.training_shape_params
    arrays["training.appearance_params"] = model.training_appearance_params
    arrays["training.poses"] = model.training_poses
    fill_info = _fill_arrays(model.fill_patches, arrays)
    header = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "template": model.template.to_dict(),
        "template_fingerprint": model.template.fingerprint(),
        "shape": shape_info,
        "appearance": app_info,
        "fit_levels": levels,
        "meta": model.meta,
        "arrays": sorted(arrays),
    }
    if fill_info is not None:  # absent when the model has none (as in version 1)
        header["fill_patches"] = fill_info
    arrays["meta.json"] = np.array(json.dumps(header))
    write_npz_atomic(path, arrays)
    return path


def _check_header(header: object, path: Path) -> dict:
    if not isinstance(header, dict):
        raise ModelFileError("damaged model header (not a JSON object)", path)
    if header.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"not a studio model file (format {header.get('format')!r})", path)
    v = header.get("version")
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ModelFileError(f"damaged model header (version {v!r})", path)
    if v > MODEL_VERSION:
        raise ModelFileError(
            f"model file version {v} is newer than this studio reads (version {MODEL_VERSION});"
            " update the studio",
            path,
        )
    return header


def _check_archive(path: Path) -> None:
    """The file exists and is a zip archive (else a ModelFileError saying what it is)."""
    if not path.exists():
        raise ModelFileError("no such model file", path)
    if path.is_dir():
        raise ModelFileError("is a folder, not a model file", path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
        is_zip = zipfile.is_zipfile(path)
    except OSError as e:
        raise ModelFileError(f"cannot be read ({e.strerror or e})", path) from None
    if not is_zip:
        if head == b"PK\x03\x04":
            raise ModelFileError(
                "damaged model file: the archive is truncated (its directory, at the end of "
                "the file, is missing)",
                path,
            )
        raise ModelFileError("not a readable model file (not an .npz archive)", path)


def _header_text(value: np.ndarray, path: Path) -> dict:
    if value.dtype.kind != "U" or value.ndim != 0:
        raise ModelFileError("damaged model header (not a text entry)", path)
    try:
        header = json.loads(str(value))
    except json.JSONDecodeError as e:
        raise ModelFileError(f"damaged model header: {e.msg}", path) from None
    return _check_header(header, path)


def read_header(path: str | Path) -> dict:
    """The JSON header of a model file, without loading the arrays."""
    path = Path(path)
    _check_archive(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta.json" not in z.files:
                raise ModelFileError("not a studio model file (no header)", path)
            value = z["meta.json"]
    except ModelFileError:
        raise
    except _ARCHIVE_ERRORS as e:
        raise ModelFileError(f"damaged model file ({_describe(e)})", path) from None
    return _header_text(value, path)


# Upper bound of a base frame's side: a damaged header must not make the loader allocate
# gigabytes before the arrays are compared with it.
_MAX_BASE_SIDE = 16384


class _Checker:
    """Every array checked against the header and the template, with messages naming the
    file, the array and what was expected."""

    def __init__(self, arrays: dict[str, np.ndarray], path: Path):
        self.A = arrays
        self.path = path

    def fail(self, problem: str):
        raise ModelFileError(f"damaged model file: {problem}", self.path)

    def array(self, key: str, shape: tuple, kind: str = "f") -> np.ndarray:
        """``A[key]`` of ``shape`` (None: any length) and kind "f" (float, finite) or "i"
        (integer); returned as float64 / int64."""
        a = self.A.get(key)
        if a is None:
            self.fail(f"missing array {key!r}")
        ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
        if not ok:
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            self.fail(f"array {key!r} has shape {a.shape}, the header and template say {want}")
        if kind == "f":
            if a.dtype.kind != "f":
                self.fail(f"array {key!r} has dtype {a.dtype}, expected floating point")
            if not np.all(np.isfinite(a)):
                self.fail(f"array {key!r} holds NaN or infinite values")
            return a.astype(np.float64, copy=False)
        if a.dtype.kind not in "iu":
            self.fail(f"array {key!r} has dtype {a.dtype}, expected integers")
        return a.astype(np.int64, copy=False)

    def count(self, info: dict, key: str, where: str) -> int:
        v = info.get(key) if isinstance(info, dict) else None
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            self.fail(f"header {where}.{key} is {v!r}, not a count")
        return v

    def number(self, info: dict, key: str, where: str, positive: bool = False) -> float:
        v = info.get(key) if isinstance(info, dict) else None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            self.fail(f"header {where}.{key} is {v!r}, not a number")
        if v < 0 or (positive and v == 0):
            self.fail(f"header {where}.{key} is {v!r}")
        return float(v)

    def pca(self, prefix: str, info: dict, dim: int, where: str) -> PCA:
        k = self.count(info, "n_modes", where)
        mean = self.array(f"{prefix}.mean", (dim,))
        comp = self.array(f"{prefix}.components", (k, dim))
        var = self.array(f"{prefix}.variances", (k,))
        if np.any(var < 0):
            self.fail(f"array {prefix + '.variances'!r} has negative variances")
        return PCA(mean, comp, var, self.number(info, "total_variance", where))

    def appearance(self, prefix: str, info: dict, tmpl: Template, where: str) -> AppearanceModel:
        if not isinstance(info, dict):
            self.fail(f"header {where} is not an object")
        channels = self.count(info, "channels", where)
        if channels not in (1, 3):
            self.fail(f"header {where}.channels is {channels}, not 1 or 3")
        shape = info.get("base_shape")
        if (
            not isinstance(shape, list)
            or len(shape) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in shape)
            or not all(1 <= s <= _MAX_BASE_SIDE for s in shape)
        ):
            self.fail(f"header {where}.base_shape is {shape!r}, not (height, width)")
        pts = self.array(f"{prefix}.base_points", (tmpl.n_points, 2))
        base = BaseFrame.build(pts, tmpl.triangles, tuple(shape))
        segs_info = info.get("segments")
        if not isinstance(segs_info, list) or not segs_info:
            self.fail(f"header {where}.segments lists no segment")
        segs = []
        covered = np.zeros(base.n_pixels, bool)
        for i, s in enumerate(segs_info):
            w = f"{where}.segments[{i}]"
            name = s.get("name") if isinstance(s, dict) else None
            if not isinstance(name, str):
                self.fail(f"header {w} has no name")
            idx = self.array(f"{prefix}.seg{i}.pixel_index", (None,), "i")
            if len(idx) and (idx.min() < 0 or idx.max() >= base.n_pixels):
                self.fail(
                    f"array {prefix}.seg{i}.pixel_index points outside the mesh's "
                    f"{base.n_pixels} pixels"
                )
            if np.any(covered[idx]) or len(np.unique(idx)) != len(idx):
                self.fail(f"array {prefix}.seg{i}.pixel_index repeats pixels")
            covered[idx] = True
            pca = self.pca(f"{prefix}.seg{i}", s, len(idx) * channels, w)
            segs.append(SegmentAppearance(name, idx, pca))
        if not covered.all():
            self.fail(
                f"the segments of {where} cover {int(covered.sum())} of the mesh's "
                f"{base.n_pixels} pixels (appearance arrays do not match the mesh)"
            )
        return AppearanceModel(base=base, channels=channels, segments=segs)

    def fill_patches(self, info: object, tmpl: Template, base: BaseFrame) -> FillPatches:
        """The ``fill_patches`` header entry and its arrays (version 2), checked."""
        w = "fill_patches"
        if not isinstance(info, dict):
            self.fail(f"header {w} is not an object")
        scale = self.count(info, "scale", w)
        if not 1 <= scale <= 64:
            self.fail(f"header {w}.scale is {scale}, not 1 to 64")
        n = self.count(info, "n_train", w)
        regions = info.get("regions")
        if not isinstance(regions, list) or not regions:
            self.fail(f"header {w}.regions lists no region")
        shapes = self.array("fill.shapes", (n, tmpl.n_points, 2))
        names, boxes, patches = [], [], []
        hb, wb = base.shape
        for i, r in enumerate(regions):
            name = r.get("name") if isinstance(r, dict) else None
            if not isinstance(name, str) or name not in tmpl.groups or name in names:
                self.fail(f"header {w}.regions[{i}] names no point group of the template")
            box = r.get("box")
            ok = (
                isinstance(box, list)
                and len(box) == 4
                and all(isinstance(v, int) and not isinstance(v, bool) for v in box)
            )
            if not ok or not (0 <= box[0] < box[2] <= wb and 0 <= box[1] < box[3] <= hb):
                self.fail(f"header {w}.regions[{i}].box is {box!r}, not a box in the base frame")
            key = f"fill.{name}.patches"
            a = self.A.get(key)
            want = (n, (box[3] - box[1]) * scale, (box[2] - box[0]) * scale, 3)
            if a is None:
                self.fail(f"missing array {key!r}")
            if a.shape != want:
                self.fail(f"array {key!r} has shape {a.shape}, the header says {want}")
            if a.dtype != np.uint8:
                self.fail(f"array {key!r} has dtype {a.dtype}, expected uint8")
            names.append(name)
            boxes.append(box)
            patches.append(a)
        return FillPatches(
            scale=scale,
            names=tuple(names),
            boxes=np.asarray(boxes, np.int64),
            patches=tuple(patches),
            shapes=shapes,
        )


def load_model(path: str | Path, template: Template | None = None) -> AAM:
    """Load a model file. With ``template`` given, a model built on another template is an
    error (``ModelFileError`` naming both).

    Every array is checked against the header and the template before the model is made:
    shapes (points, modes, pixels, channels), dtypes (floating point, integer indices),
    finite values, pixel indices inside the mesh and covering it once; archive damage (not a
    zip, truncated, CRC or zlib errors) is a ``ModelFileError`` naming the file. So an
    inconsistent file is refused here, not by a numpy error in a later export.
    """
    path = Path(path)
    _check_archive(path)
    A = read_npz(path, ModelFileError)
    if "meta.json" not in A:
        raise ModelFileError("not a studio model file (no header)", path)
    header = _header_text(A.pop("meta.json"), path)
    listed = header.get("arrays", [])
    if not isinstance(listed, list):
        raise ModelFileError("damaged model header ('arrays' is not a list)", path)
    missing = [k for k in listed if k != "meta.json" and k not in A]
    if missing:
        raise ModelFileError(f"damaged model file: missing arrays {missing[:5]}", path)
    try:
        tmpl = Template.from_dict(header["template"], path)
    except TemplateError as e:
        raise ModelFileError(f"bad template inside the model: {e.problem}", path) from None
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ModelFileError(
            f"bad template inside the model ({type(e).__name__}: {e})", path
        ) from None
    if template is not None and template.fingerprint() != tmpl.fingerprint():
        raise ModelFileError(
            f"model was built on template {tmpl.name!r} ({tmpl.n_points} points), which is "
            f"not the session's template {template.name!r} ({template.n_points} points)",
            path,
        )
    c = _Checker(A, path)
    n = tmpl.n_points
    try:
        info = header.get("shape")
        if not isinstance(info, dict):
            c.fail("header 'shape' is not an object")
        shape = ShapeModel(
            mean=c.array("shape.mean", (n, 2)), pca=c.pca("shape.pca", info, 2 * n, "shape")
        )
        app = c.appearance("appearance", header.get("appearance"), tmpl, "appearance")
        levels_info = header.get("fit_levels")
        if not isinstance(levels_info, list) or not levels_info:
            c.fail("header 'fit_levels' lists no fit level")
        levels = [
            FitLevel(
                face_size=c.number(lv, "face_size", f"fit_levels[{i}]", positive=True),
                appearance=c.appearance(f"level{i}", lv, tmpl, f"fit_levels[{i}]"),
            )
            for i, lv in enumerate(levels_info)
        ]
        for i, (lv, level) in enumerate(zip(levels_info, levels)):
            if "n_templates" in lv:
                k = c.count(lv, "n_templates", f"fit_levels[{i}]")
                shape_ = (k, level.appearance.n_modes)
                level.templates = c.array(f"level{i}.templates", shape_)
        train = c.array("training.shape_params", (None, shape.n_modes))
        n_train = len(train)
        meta = header.get("meta", {})
        if not isinstance(meta, dict):
            c.fail("header 'meta' is not an object")
        fill = None
        if "fill_patches" in header:
            fill = c.fill_patches(header["fill_patches"], tmpl, app.base)
        model = AAM(
            template=tmpl,
            shape=shape,
            appearance=app,
            fit_levels=levels,
            training_shape_params=train,
            training_appearance_params=c.array(
                "training.appearance_params", (n_train, app.n_modes)
            ),
            training_poses=c.array("training.poses", (n_train, 4)),
            meta=dict(meta),
            fill_patches=fill,
        )
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, MemoryError) as e:
        raise ModelFileError(f"damaged model file ({type(e).__name__}: {e})", path) from None
    return model


def model_sha256(path: str | Path) -> str:
    """SHA-256 of a model file (:func:`studio.io.files.file_sha256`)."""
    return file_sha256(path)
