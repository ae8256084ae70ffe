"""The settings record (``OUT.json``) and the parameters CSV (``OUT.params.csv``): their
rows, reading a record back and :func:`reproduce`."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

import studio
from studio.core.manipulate import settings_of_old_file
from studio.io.atomic import atomic_path

from .inputs import _model_record, _sha256, machine_info
from .settings import (
    EXPORT_FORMAT,
    EXPORT_VERSION,
    RENDERERS,
    Cancel,
    ExportError,
    ExportResult,
    ExportSettings,
    Progress,
)


def record_path_of(out_path: Path) -> Path:
    """``OUT.json`` beside ``OUT.mp4``."""
    return Path(out_path).with_suffix(".json")


def params_path_of(out_path: Path) -> Path:
    """``OUT.params.csv`` beside ``OUT.mp4``."""
    out_path = Path(out_path)
    return out_path.with_name(out_path.stem + ".params.csv")


def _model_entry(model: Any, path: Path | None, sha256: str | None = None) -> dict | None:
    """The record of a model and its file (hashed here unless ``sha256`` is given)."""
    if sha256 is None or path is None:
        return _model_record(model, path)
    rec = _model_record(model, None)
    if rec is not None:
        rec.update(path=str(Path(path).resolve()), sha256=sha256)
    return rec


def params_header(n_shape: int, n_app: int) -> list[str]:
    """The columns of ``OUT.params.csv``: frame, tracked (1/0), the manipulated pose
    (a, b, tx, ty), shape and appearance parameters (sd) of the output model; a frame
    without a track has empty values."""
    return (
        ["frame", "tracked", "pose_a", "pose_b", "pose_tx", "pose_ty"]
        + [f"shape_{i}" for i in range(n_shape)]
        + [f"appearance_{i}" for i in range(n_app)]
    )


_params_header = params_header  # the old name


def _fmt(v: float) -> str:
    return repr(float(v))


def write_params_csv(path: Path, output_model: Any, rows: list[list[str]]) -> None:
    """Write ``OUT.params.csv`` atomically (rows from :meth:`RenderedFrame.row`)."""
    header = params_header(output_model.n_shape_modes, output_model.n_appearance_modes)
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def settings_record(
    result: ExportResult,
    *,
    settings: ExportSettings,
    face: str,
    rate: Any,
    size: tuple[int, int],
    audio: bool,
    x264_asm: str | None,
    video: Path,
    n_source: int,
    track: Any,
    background: Any,
    model: tuple[Any, ...],
    target_model: tuple[Any, ...],
    renderer_requested: str,
    renderer_info: str,
    colour: Any = None,
    sha256s: dict[Path, str] | None = None,
) -> dict[str, Any]:
    """The settings record ``OUT.json`` of an export (see docs/file-formats.md).

    ``model`` and ``target_model`` are ``(AAM or None, file or None[, sha256])``: the
    file's SHA-256 is computed unless given. ``sha256s``: hashes already computed (the
    source and background videos, hashed beside the export), by path; any other file is
    hashed here.

    ``colour`` is the source's :class:`studio.io.video.VideoColour` when its 4:2:0 planes
    went to the encoder (the yuv passthrough: every byte outside the face is the decoded
    source's), None when each frame went through RGB whole (written as BT.601)."""
    s = settings
    out_path = result.path
    bg = background
    known = {} if sha256s is None else sha256s

    def sha256_of(path: Path | None) -> str | None:
        if path is not None and Path(path) in known:
            return known[Path(path)]
        return _sha256(path)

    return {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "studio_version": studio.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "output": {
            "path": str(out_path.resolve()),
            "sha256": sha256_of(out_path),
            "codec": "h264",
            "n_frames": result.n_frames,
            "fps": float(rate),
            "rate": f"{rate.numerator}/{rate.denominator}",
            "size": list(size),
            "audio": bool(audio),
            "crf": s.crf,
            "preset": s.preset,
            "x264_asm": x264_asm,
            "pixels": "yuv passthrough" if colour is not None else "rgb",
            "matrix": "bt601" if colour is None else colour.matrix,
        },
        "source": {
            "path": str(Path(video).resolve()),
            "sha256": sha256_of(Path(video)),
            "n_frames": n_source,
        },
        "track": {
            "path": None if track.path is None else str(track.path.resolve()),
            "sha256": sha256_of(track.path),
            "n_tracked": int(np.asarray(track.ok).sum()),
        },
        "background_video": None
        if bg is None
        else {
            "path": str(bg.path.resolve()),
            "sha256": sha256_of(bg.path),
            "track": None if bg.track_path is None else str(bg.track_path.resolve()),
            "track_sha256": sha256_of(bg.track_path),
            "frame": bg.frame,
        },
        "model": _model_entry(*model),
        "target_model": _model_entry(*target_model),
        "render": s.render,
        "face": face,
        "renderer": result.renderer,
        "renderer_requested": renderer_requested,
        "renderer_info": renderer_info,
        "settings": s.to_dict(),
        "frame_count": result.n_frames,
        "failed_frames": result.failed_frames,
        "params_csv": result.params_path.name,
        "seconds": round(result.seconds, 3),
        "machine": machine_info(),
        "notes": result.notes,
    }


def _read_json(path: Path, name: str, kind: str, fmt: str) -> dict:
    """A JSON file of the given ``format``; errors name the file and the problem."""
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ExportError(f"no such {name}", path) from None
    except json.JSONDecodeError as e:
        raise ExportError(f"not valid JSON: {e.msg}", path, e.lineno) from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        got = d.get("format") if isinstance(d, dict) else None
        raise ExportError(f"not {kind} (format {got!r})", path)
    return d


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_record(rec: dict, path: Path) -> None:
    """Raise :class:`ExportError` naming ``path`` unless ``rec`` has the keys and types
    :func:`reproduce` and the readers of a record rely on."""

    def bad(what: str) -> ExportError:
        return ExportError(f"the settings record's {what}", path)

    def section(key: str, optional: bool = False) -> dict | None:
        if key not in rec:
            if optional:
                return None
            raise bad(f"{key!r} is missing")
        v = rec[key]
        if v is None and optional:
            return None
        if not isinstance(v, dict):
            raise bad(f"{key!r} must be an object, not {type(v).__name__}")
        return v

    def text(d: dict, where: str, key: str, required: bool = True) -> None:
        if key not in d:
            if required:
                raise bad(f"{where}.{key} is missing")
            return
        v = d[key]
        if v is not None and not isinstance(v, str):
            raise bad(f"{where}.{key} must be a string, not {type(v).__name__}")

    if not _is_int(rec.get("version")):
        raise bad(f"'version' must be an integer, not {rec.get('version')!r}")
    out = section("output")
    text(out, "output", "path")
    if out.get("path") is None:
        raise bad("output.path is missing")
    for key in ("source", "track", "model"):
        d = section(key)
        text(d, key, "path")
        text(d, key, "sha256", required=False)
    tm = section("target_model", optional=True)
    if tm is not None:
        text(tm, "target_model", "path")
        text(tm, "target_model", "sha256", required=False)
    bg = section("background_video", optional=True)
    if bg is not None:
        for key in ("path", "sha256", "track", "track_sha256"):
            text(bg, "background_video", key, required=key == "path")
    settings = section("settings")
    for key in ("renderer", "render", "face"):
        if key in rec and not isinstance(rec[key], str):
            raise bad(f"{key!r} must be a string, not {type(rec[key]).__name__}")
    if "renderer" in rec and rec["renderer"] not in RENDERERS:
        raise bad(f"'renderer' must be 'gl' or 'cpu', not {rec['renderer']!r}")
    for key in ("frame_count",):
        if key in rec and not _is_int(rec[key]):
            raise bad(f"{key!r} must be an integer, not {rec[key]!r}")
    ff = rec.get("failed_frames", [])
    if not isinstance(ff, list) or not all(_is_int(v) for v in ff):
        raise bad("'failed_frames' must be a list of frame indices")
    try:
        ExportSettings.from_dict(settings)
    except (TypeError, ValueError, AttributeError) as e:
        raise bad(f"settings are not valid: {e}") from None


def _old_manipulation(settings: dict) -> None:
    """A version <= 2 record's manipulation, in place, with what it was made with
    (:func:`~studio.core.manipulate.settings_of_old_file`): nested under "manipulation"
    as :meth:`ExportSettings.to_dict` writes it, or flat."""
    m = settings.get("manipulation")
    if isinstance(m, dict):
        settings["manipulation"] = settings_of_old_file(m)
    elif m is None:
        settings.update(settings_of_old_file(settings))


def read_record(path: str | Path) -> dict:
    """A settings record written by :func:`export_video`, checked (keys and types;
    :class:`ExportError` naming the file otherwise). A record of version 1 (before the
    ``render`` setting) was rendered model-only: its settings read as ``render="model"``.
    A record of version <= 2 without ``gain_reference`` was made about the mean with the
    training-range clamp: its manipulation reads as ``gain_reference="mean"``,
    ``limit_mode="training"`` (with ``gain_reference`` but no ``limit_mode``: "gain").
    """
    path = Path(path)
    rec = _read_json(path, "settings record", "an export settings record", EXPORT_FORMAT)
    v = rec.get("version")
    if _is_int(v) and v > EXPORT_VERSION:
        raise ExportError(f"record version {v} is newer than this studio", path)
    if _is_int(v) and v < 2 and isinstance(rec.get("settings"), dict):
        rec["settings"].setdefault("render", "model")
        rec.setdefault("render", "model")
        rec.setdefault("face", "model-only")
    if _is_int(v) and v < 3 and isinstance(rec.get("settings"), dict):
        _old_manipulation(rec["settings"])
    _check_record(rec, path)
    return rec


def reproduce(
    settings_json: str | Path,
    out_path: str | Path | None = None,
    *,
    check_inputs: bool = True,
    renderer: str | None = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> ExportResult:
    """Re-run the export a settings record describes.

    ``out_path`` defaults to ``OUT.reproduced.mp4`` beside the original. With
    ``check_inputs`` the source video, track and model files must still have the sha256s
    the record holds (else :class:`ExportError` naming the file).
    """
    from .video import export_video  # the export imports this module

    rec_path = Path(settings_json)
    rec = read_record(rec_path)
    inputs = {"source video": rec["source"], "track": rec["track"], "model": rec["model"]}
    if rec.get("target_model"):
        inputs["target model"] = rec["target_model"]
    bgr = rec.get("background_video")
    if bgr:
        inputs["background video"] = {"path": bgr["path"], "sha256": bgr.get("sha256")}
        if bgr.get("track"):
            inputs["background track"] = {"path": bgr["track"], "sha256": bgr.get("track_sha256")}
    for what, r in inputs.items():
        if not r.get("path"):
            raise ExportError(
                f"the {what} was given as an object, not a file, so the export cannot be "
                f"reproduced from the record",
                rec_path,
            )
        p = Path(r["path"])
        if not p.exists():
            raise ExportError(f"the {what} {p} no longer exists", rec_path)
        if check_inputs and r.get("sha256") and _sha256(p) != r["sha256"]:
            raise ExportError(f"the {what} {p} has changed since the export", rec_path)
    if out_path is None:
        orig = Path(rec["output"]["path"])
        out_path = orig.with_name(orig.stem + ".reproduced" + orig.suffix)
    return export_video(
        rec["source"]["path"],
        rec["model"]["path"],
        rec["track"]["path"],
        out_path,
        ExportSettings.from_dict(rec["settings"]),
        target_model=(rec.get("target_model") or {}).get("path"),
        renderer=renderer or rec.get("renderer", "cpu"),
        progress=progress,
        cancel=cancel,
    )
