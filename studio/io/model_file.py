"""AAM model files: one ``.npz`` of plain arrays plus a JSON header stored inside it.

The header (key ``meta.json``, a 0-d unicode array) carries ``format``, ``version``, the
template, the model's settings and the list of arrays. Arrays are plain numeric; the file is
read with ``allow_pickle=False``, so a model from a colleague cannot run code. The file is
written atomically at exactly the path given.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from studio.core.model import AAM, AppearanceModel, FitLevel, SegmentAppearance
from studio.core.pca import PCA
from studio.core.shape import ShapeModel
from studio.core.template import Template
from studio.core.warp import BaseFrame
from studio.errors import ModelFileError, TemplateError
from studio.io.atomic import write_npz_atomic
from studio.io.files import file_sha256

MODEL_FORMAT = "studio-aam"
MODEL_VERSION = 1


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
    arrays["training.shape_params"] = model.training_shape_params
    arrays["training.appearance_params"] = model.training_appearance_params
    arrays["training.poses"] = model.training_poses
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
    arrays["meta.json"] = np.array(json.dumps(header))
    write_npz_atomic(path, arrays)
    return path


def read_header(path: str | Path) -> dict:
    """The JSON header of a model file, without loading the arrays."""
    path = Path(path)
    if path.exists() and not zipfile.is_zipfile(path):
        raise ModelFileError("not a readable model file (not an .npz archive)", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta.json" not in z.files:
                raise ModelFileError("not a studio model file (no header)", path)
            header = json.loads(str(z["meta.json"]))
    except FileNotFoundError:
        raise ModelFileError("no such model file", path) from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise ModelFileError(f"not a readable model file ({e})", path) from None
    except ValueError as e:
        raise ModelFileError(f"damaged model file ({e})", path) from None
    except json.JSONDecodeError as e:
        raise ModelFileError(f"damaged model header: {e.msg}", path) from None
    if header.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"not a studio model file (format {header.get('format')!r})", path)
    v = header.get("version")
    if not isinstance(v, int) or v > MODEL_VERSION:
        raise ModelFileError(
            f"model file version {v} is newer than this studio reads (version {MODEL_VERSION});"
            " update the studio",
            path,
        )
    return header


def load_model(path: str | Path, template: Template | None = None) -> AAM:
    """Load a model file. With ``template`` given, a model built on another template is an
    error (``ModelFileError`` naming both)."""
    path = Path(path)
    header = read_header(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            A = {k: z[k] for k in z.files if k != "meta.json"}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise ModelFileError(f"damaged model file ({e})", path) from None
    missing = [k for k in header.get("arrays", []) if k != "meta.json" and k not in A]
    if missing:
        raise ModelFileError(f"damaged model file: missing arrays {missing[:5]}", path)
    try:
        tmpl = Template.from_dict(header["template"], path)
    except TemplateError as e:
        raise ModelFileError(f"bad template inside the model: {e.problem}", path) from None
    if template is not None and template.fingerprint() != tmpl.fingerprint():
        raise ModelFileError(
            f"model was built on template {tmpl.name!r} ({tmpl.n_points} points), which is "
            f"not the session's template {template.name!r} ({template.n_points} points)",
            path,
        )
    try:

        def pca(prefix: str, info: dict) -> PCA:
            return PCA(
                A[f"{prefix}.mean"],
                A[f"{prefix}.components"],
                A[f"{prefix}.variances"],
                float(info["total_variance"]),
            )

        def appearance(prefix: str, info: dict) -> AppearanceModel:
            base = BaseFrame.build(
                A[f"{prefix}.base_points"], tmpl.triangles, tuple(info["base_shape"])
            )
            segs = [
                SegmentAppearance(
                    s["name"], A[f"{prefix}.seg{i}.pixel_index"], pca(f"{prefix}.seg{i}", s)
                )
                for i, s in enumerate(info["segments"])
            ]
            return AppearanceModel(base=base, channels=int(info["channels"]), segments=segs)

        shape = ShapeModel(mean=A["shape.mean"], pca=pca("shape.pca", header["shape"]))
        app = appearance("appearance", header["appearance"])
        levels = [
            FitLevel(face_size=float(lv["face_size"]), appearance=appearance(f"level{i}", lv))
            for i, lv in enumerate(header["fit_levels"])
        ]
        model = AAM(
            template=tmpl,
            shape=shape,
            appearance=app,
            fit_levels=levels,
            training_shape_params=A["training.shape_params"],
            training_appearance_params=A["training.appearance_params"],
            training_poses=A["training.poses"],
            meta=dict(header.get("meta", {})),
        )
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ModelFileError(f"damaged model file ({type(e).__name__}: {e})", path) from None
    if app.base.n_pixels * app.channels != sum(
        len(s.pixel_index) for s in app.segments
    ) * app.channels or any(
        s.pca.components.shape[1:] != (len(s.pixel_index) * app.channels,)
        for s in app.segments
        if s.pca.n_modes
    ):
        raise ModelFileError("damaged model file: appearance arrays do not match the mesh", path)
    return model


def model_sha256(path: str | Path) -> str:
    """SHA-256 of a model file (:func:`studio.io.files.file_sha256`)."""
    return file_sha256(path)
