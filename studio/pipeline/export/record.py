"""The settings record (``OUT.json``) and the parameters CSV (``OUT.params.csv``): their
rows, reading a record back and :func:`reproduce`."""

from __future__ import annotations

import json
from pathlib import Path

from .inputs import _sha256
from .settings import (
    EXPORT_FORMAT,
    EXPORT_VERSION,
    Cancel,
    ExportError,
    ExportResult,
    ExportSettings,
    Progress,
)


def _params_header(n_shape: int, n_app: int) -> list[str]:
    return (
        ["frame", "tracked", "pose_a", "pose_b", "pose_tx", "pose_ty"]
        + [f"shape_{i}" for i in range(n_shape)]
        + [f"appearance_{i}" for i in range(n_app)]
    )


def _fmt(v: float) -> str:
    return repr(float(v))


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


def read_record(path: str | Path) -> dict:
    """A settings record written by :func:`export_video`."""
    path = Path(path)
    rec = _read_json(path, "settings record", "an export settings record", EXPORT_FORMAT)
    if int(rec.get("version", -1)) > EXPORT_VERSION:
        raise ExportError(f"record version {rec.get('version')} is newer than this studio", path)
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
