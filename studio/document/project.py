"""Project files: a session saved as ``NAME.studio.json`` + ``NAME.studio.npz``.

The JSON holds everything small (format, version, template, clips, models, manipulation,
view state) and the SHA-256 of the ``.npz``, which holds the landmark and track arrays
(plain arrays, read with ``allow_pickle=False``). Paths to videos and models are stored
relative to the project file, so a project folder can be moved or shared as a whole.
The format is described in ``docs/file-formats.md`` ("Project files").

Saving is atomic per file (temporary file, fsync, ``os.replace``) and safe for the pair: the
arrays go first, then the JSON. While a save is in progress the previous arrays are kept as
``NAME.studio.npz.bak``, so whatever moment a crash happens, the JSON on disk matches
either the ``.npz`` or the ``.bak`` and the project opens as of one complete save; the
``.bak`` is removed when the save completes.

Opening never modifies or deletes anything. A damaged pair (bad JSON, missing keys, missing
or mismatched arrays) or a file from a newer version raises
:class:`~studio.errors.ProjectFileError` naming the file and the problem.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from studio import __version__
from studio.core.manipulate import settings_of_old_file
from studio.core.template import Template
from studio.document.document import (
    Clip,
    Document,
    Manipulation,
    ModelLoader,
    ModelRef,
    Track,
)
from studio.errors import ProjectFileError, StudioError
from studio.io.atomic import write_bytes_atomic, write_text_atomic
from studio.io.files import file_sha256, read_npz

PROJECT_FORMAT = "studio-project"
PROJECT_VERSION = 3
"""Written by this version; versions 1 to PROJECT_VERSION are read. Version 2: the
manipulation's ``ramp`` has ``start_s`` (a version-1 ramp starts at 0, as it always did)
and ``joint_limit`` may be a radius; a lost track frame's parameters are stored as NaN
(version-1 files may hold numbers there; they are read as NaN). Version 3: the
manipulation's ``limit_mode`` (and ``gain_reference``, which some version-2 files hold); a
version 1 or 2 file without them was made about the mean with the training-range clamp
and reads as ``gain_reference="mean"``, ``limit_mode="training"``
(:func:`studio.core.manipulate.settings_of_old_file`)."""
PROJECT_SUFFIX = ".studio.json"
ARRAYS_SUFFIX = ".studio.npz"
BACKUP_SUFFIX = ".bak"

__all__ = [
    "PROJECT_FORMAT",
    "PROJECT_VERSION",
    "PROJECT_SUFFIX",
    "ProjectSnapshot",
    "project_paths",
    "snapshot",
    "write_snapshot",
    "save_project",
    "load_project",
    "read_project",
]


def project_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(json_path, npz_path)`` of a project.

    ``path`` may name the JSON (``x.studio.json``), the arrays (``x.studio.npz``), the
    stem (``x.studio``) or just ``x``; any other ``.json`` name (e.g. an autosave,
    ``s.autosave.json``) gets its arrays beside it with ``.npz`` for ``.json``.
    """
    p = Path(path)
    name = p.name
    if name.endswith(".json"):
        j = p
    elif name.endswith(".npz"):
        j = p.with_name(name[: -len(".npz")] + ".json")
    elif name.endswith(".studio"):
        j = p.with_name(name + ".json")
    else:
        j = p.with_name(name + PROJECT_SUFFIX)
    return j, j.with_name(j.name[: -len(".json")] + ".npz")


# ====================================================================== snapshot
@dataclass
class ProjectSnapshot:
    """Everything a save writes, taken from a document in one go (on its own thread).

    ``meta`` is JSON-ready except the ``path`` of each clip and model (absolute
    :class:`~pathlib.Path`, made relative when written). ``arrays`` share the document's
    read-only arrays; nothing here refers back to the document.
    """

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    project_path: Path | None = None


def snapshot(doc: Document) -> ProjectSnapshot:
    """Take a :class:`ProjectSnapshot` of ``doc`` (cheap: arrays are shared, not copied,
    except the labelled frames, which are stacked per clip)."""
    arrays: dict[str, np.ndarray] = {}
    clips = []
    n_points = doc.n_points
    for k, clip in enumerate(doc.clips):
        frames = doc.labelled_frames(clip.id)
        lm = doc.landmarks[clip.id]
        arrays[f"clip{k}.frames"] = np.asarray(frames, dtype=np.int64)
        arrays[f"clip{k}.points"] = (
            np.stack([lm[f] for f in frames]) if frames else np.zeros((0, n_points, 2))
        )
        clips.append(
            {
                "id": clip.id,
                "path": clip.path,
                "person": clip.person,
                "fps": clip.fps,
                "n_frames": clip.n_frames,
                "n_labelled": len(frames),
            }
        )
    tracks = []
    for j, (clip_id, track) in enumerate(doc.tracks.items()):
        for name in Track.ARRAYS:
            arrays[f"track{j}.{name}"] = getattr(track, name)
        tracks.append({"clip_id": clip_id, "model": track.model, "n_frames": track.n_frames})
    models = [{"name": m.name, "path": m.path, "person": m.person} for m in doc.models.values()]
    meta = {
        "format": PROJECT_FORMAT,
        "version": PROJECT_VERSION,
        "written_by": f"Stimulus Studio {__version__}",
        "template": doc.template.to_dict(),
        "clips": clips,
        "models": models,
        "tracks": tracks,
        "manipulation": doc.manipulation.to_dict(),
        "view": {
            "current_clip": doc.current_clip_id,
            "current_frame": doc.current_frame,
            "current_model": doc.current_model,
            "selection": list(doc.selection),
            "suggested": {
                c.id: list(doc.suggested_frames(c.id))
                for c in doc.clips
                if doc.suggested_frames(c.id)
            },
            "panels": doc.panel_states(),
        },
    }
    return ProjectSnapshot(meta, arrays, doc.path)


# ====================================================================== writing
def _store_path(p: Path, base: Path | None) -> str:
    """A path as written: relative to ``base`` (POSIX separators) where possible."""
    if base is not None:
        try:
            return Path(os.path.relpath(p, base)).as_posix()
        except ValueError:  # another drive on Windows
            pass
    return Path(p).as_posix()


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An .npz in memory, byte-for-byte reproducible (fixed member dates), so saving an
    unchanged session leaves the arrays file alone."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, value in arrays.items():
            arr = np.ascontiguousarray(value)
            if arr.dtype == object:
                raise TypeError(f"array {key!r} has dtype object; refusing to write pickled data")
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, arr, allow_pickle=False)
    return buf.getvalue()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha256(path: Path) -> str | None:
    """The file's SHA-256, or None when it cannot be read (a missing arrays file)."""
    try:
        return file_sha256(path)
    except StudioError:
        return None


def _recorded_sha256(json_path: Path) -> str | None:
    """The arrays hash the JSON on disk records, or None if it cannot be read."""
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
        return str(meta["arrays"]["sha256"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_snapshot(
    snap: ProjectSnapshot,
    path: str | os.PathLike,
    *,
    relative_paths: bool = True,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``snap`` as a project pair at ``path``; returns the JSON path.

    Safe to call from a worker thread (it touches only the snapshot and the files).
    ``relative_paths=False`` stores absolute paths (autosaves, which live elsewhere).
    ``extra`` adds top-level JSON keys (the autosave's ``"recovery"`` block).
    """
    json_path, npz_path = project_paths(path)
    json_path = Path(os.path.abspath(json_path))
    npz_path = Path(os.path.abspath(npz_path))
    base = json_path.parent if relative_paths else None

    data = _npz_bytes(snap.arrays)
    digest = _sha256(data)
    meta = dict(snap.meta)
    meta["arrays"] = {"file": npz_path.name, "sha256": digest, "size": len(data)}
    meta["clips"] = [dict(c, path=_store_path(c["path"], base)) for c in snap.meta["clips"]]
    meta["models"] = [dict(m, path=_store_path(m["path"], base)) for m in snap.meta["models"]]
    if extra:
        meta.update(extra)
    order = ["format", "version", "written_by", "arrays"]
    meta = {k: meta[k] for k in order} | {k: v for k, v in meta.items() if k not in order}
    text = _dumps(meta) + "\n"
    _commit_pair(json_path, npz_path, data, digest, text)
    return json_path


def _dumps(obj: Any, indent: str = "") -> str:
    """JSON with one key per line but lists of numbers (triangles, gains) on one line."""
    inner = indent + "  "
    if isinstance(obj, dict) and obj:
        items = [f"{inner}{json.dumps(str(k))}: {_dumps(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(obj, list) and any(isinstance(v, dict) for v in obj):
        return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in obj) + "\n" + indent + "]"
    return json.dumps(obj, allow_nan=False)


def _commit_pair(json_path: Path, npz_path: Path, data: bytes, digest: str, text: str) -> None:
    """Replace the pair so that a crash at any moment leaves a loadable pair on disk."""
    json_path.parent.mkdir(parents=True, exist_ok=True)
    bak = npz_path.with_name(npz_path.name + BACKUP_SUFFIX)
    if _file_sha256(npz_path) == digest:  # arrays unchanged: only the JSON changes
        _write_json(json_path, text)
        with contextlib.suppress(FileNotFoundError):
            bak.unlink()  # left by an interrupted save, obsolete now
        return
    current = _recorded_sha256(json_path) if json_path.exists() else None
    moved = False
    if current is not None and _file_sha256(npz_path) == current:
        os.replace(npz_path, bak)  # the JSON on disk keeps its arrays, under .bak
        moved = True
    elif current is None or _file_sha256(bak) != current:
        with contextlib.suppress(FileNotFoundError):
            bak.unlink()  # a stale backup that matches nothing
    # (else: .npz is debris of an interrupted save and .bak already matches the JSON)
    try:
        write_bytes_atomic(npz_path, data)
        _write_json(json_path, text)
    except BaseException:
        if moved or (current is not None and _file_sha256(bak) == current):
            with contextlib.suppress(OSError):
                os.replace(bak, npz_path)  # roll back: the old pair is whole again
        raise
    with contextlib.suppress(FileNotFoundError):
        bak.unlink()


def _write_json(json_path: Path, text: str) -> None:
    write_text_atomic(json_path, text)


def save_project(doc: Document, path: str | os.PathLike | None = None) -> Path:
    """Save ``doc`` (to ``path``, default its own :attr:`~Document.path`); returns the JSON
    path. The document remembers the path and becomes clean."""
    if path is None:
        if doc.path is None:
            raise ValueError("the document has no project path yet; give one")
        path = doc.path
    json_path = write_snapshot(snapshot(doc), path)
    with doc.batch():
        doc._set_path(json_path)
        doc.undo_stack.set_clean()
    return json_path


# ====================================================================== reading
def load_project(path: str | os.PathLike, *, model_loader: ModelLoader | None = None) -> Document:
    """Open a project; the document is clean, its undo history empty, its path set."""
    doc, _ = read_project(path, model_loader=model_loader)
    return doc


def read_project(
    path: str | os.PathLike, *, model_loader: ModelLoader | None = None
) -> tuple[Document, dict[str, Any]]:
    """Like :func:`load_project`, also returning the parsed JSON (for extra blocks)."""
    json_path, npz_path = project_paths(path)
    json_path = Path(os.path.abspath(json_path))
    npz_path = Path(os.path.abspath(npz_path))
    meta = _read_meta(json_path)
    arrays = _read_arrays(meta, json_path, npz_path)
    try:
        doc = _build(meta, arrays, json_path, npz_path, model_loader)
    except ProjectFileError:
        raise
    except StudioError as e:  # a TemplateError inside, reported against this file
        raise ProjectFileError(e.problem, json_path) from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, ArithmeticError) as e:
        # a value of the wrong kind somewhere the checks above did not foresee
        raise ProjectFileError(f"malformed project ({type(e).__name__}: {e})", json_path) from None
    return doc, meta


def _read_meta(json_path: Path) -> dict[str, Any]:
    try:
        text = json_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProjectFileError("no such project file", json_path) from None
    except UnicodeDecodeError:
        raise ProjectFileError("not a text file (is it a project JSON?)", json_path) from None
    except OSError as e:
        raise ProjectFileError(f"cannot read: {e.strerror or e}", json_path) from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise ProjectFileError(f"not valid JSON: {e.msg}", json_path, e.lineno) from None
    if not isinstance(meta, dict) or meta.get("format") != PROJECT_FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ProjectFileError(
            f"not a Stimulus Studio project (format={fmt!r}, expected {PROJECT_FORMAT!r})",
            json_path,
        )
    version = meta.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ProjectFileError(f"the project version {version!r} is not a number", json_path)
    if version > PROJECT_VERSION:
        raise ProjectFileError(
            f"the project is version {version}, newer than this Stimulus Studio "
            f"({__version__}) can read (version {PROJECT_VERSION}); update Stimulus Studio",
            json_path,
        )
    if version < 1:
        raise ProjectFileError(f"unknown project version {version}", json_path)
    return meta


def _read_arrays(meta: dict, json_path: Path, npz_path: Path) -> dict[str, np.ndarray]:
    rec = _get(meta, "arrays", json_path, dict)
    want = _get(rec, "sha256", json_path, str, where="arrays")
    bak = npz_path.with_name(npz_path.name + BACKUP_SUFFIX)
    data = None
    found = []
    for candidate in (npz_path, bak):
        try:
            blob = candidate.read_bytes()
        except FileNotFoundError:
            continue
        except OSError as e:
            raise ProjectFileError(f"cannot read: {e.strerror or e}", candidate) from None
        found.append(candidate)
        if _sha256(blob) == want:
            data = blob  # from .bak: a save was interrupted; the JSON's arrays are there
            break
    if data is None:
        if found:
            raise ProjectFileError(
                f"does not match {json_path.name} (SHA-256 differs): the two files are from "
                "different saves, or one is damaged",
                found[0],
            )
        raise ProjectFileError(
            f"its arrays file {npz_path.name} is missing (it must be beside the project file)",
            json_path,
        )
    # every member's CRC checked; a zlib or zip error names the file (read_npz)
    return read_npz(data, ProjectFileError, npz_path)


_MISSING = object()


def _get(
    d: Any,
    key: str,
    source: Path,
    kind: type | tuple[type, ...] | None = None,
    where: str = "",
    default: Any = _MISSING,
) -> Any:
    """``d[key]``, with a ProjectFileError naming the key (and where) when it is missing
    or of the wrong kind."""
    at = f" in {where}" if where else ""
    if not isinstance(d, dict):
        raise ProjectFileError(f"{where or 'the file'} must be an object", source)
    if key not in d:
        if default is not _MISSING:
            return default
        raise ProjectFileError(f"missing the key {key!r}{at}", source)
    v = d[key]
    if kind is not None and not isinstance(v, kind):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ProjectFileError(f"{key!r}{at} must be {names}, got {type(v).__name__}", source)
    return v


def _array(
    arrays: Mapping[str, np.ndarray], key: str, npz_path: Path, shape: tuple, dtype: Any
) -> np.ndarray:
    """``arrays[key]`` checked against ``shape`` (None = any length) and cast to ``dtype``."""
    if key not in arrays:
        raise ProjectFileError(f"the array {key!r} is missing", npz_path)
    a = arrays[key]
    ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
    if not ok:
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ProjectFileError(f"the array {key!r} has shape {a.shape}, expected {want}", npz_path)
    if np.dtype(dtype) == np.bool_ and a.dtype != np.bool_:
        raise ProjectFileError(f"the array {key!r} must be bool, got {a.dtype}", npz_path)
    if np.dtype(dtype) != np.bool_ and a.dtype.kind not in "biuf":
        raise ProjectFileError(f"the array {key!r} must be numeric, got {a.dtype}", npz_path)
    if np.dtype(dtype).kind in "iu" and a.dtype.kind not in "biu":
        raise ProjectFileError(f"the array {key!r} must be whole numbers, got {a.dtype}", npz_path)
    return a.astype(dtype, copy=False)


def _load_path(s: str, base: Path) -> Path:
    p = Path(s)
    return Path(os.path.normpath(p if p.is_absolute() else base / p))


def _build(
    meta: dict,
    arrays: dict[str, np.ndarray],
    json_path: Path,
    npz_path: Path,
    model_loader: ModelLoader | None,
) -> Document:
    src = json_path
    base = json_path.parent
    template = Template.from_dict(_get(meta, "template", src, dict), src)
    n_points = template.n_points
    doc = Document(template, model_loader=model_loader)

    clips = _get(meta, "clips", src, list)
    models = _get(meta, "models", src, list)
    tracks = _get(meta, "tracks", src, list)
    manip = _get(meta, "manipulation", src, dict)
    if meta.get("version", PROJECT_VERSION) < 3:
        manip = settings_of_old_file(manip)
    view = _get(meta, "view", src, dict, default={})

    with doc.blocked():  # nobody listens yet; skip building thousands of events
        for k, c in enumerate(clips):
            where = f"clips[{k}]"
            try:
                clip = Clip(
                    id=_get(c, "id", src, str, where),
                    path=_load_path(_get(c, "path", src, str, where), base),
                    person=_get(c, "person", src, str, where, default=""),
                    fps=_get(c, "fps", src, (int, float), where),
                    n_frames=_get(c, "n_frames", src, int, where),
                )
            except ValueError as e:
                raise ProjectFileError(f"{where}: {e}", src) from None
            if clip.id in doc.clip_ids:
                raise ProjectFileError(f"{where}: the clip id {clip.id!r} appears twice", src)
            frames = _array(arrays, f"clip{k}.frames", npz_path, (None,), np.int64)
            points = _array(
                arrays, f"clip{k}.points", npz_path, (len(frames), n_points, 2), np.float64
            )
            if len(np.unique(frames)) != len(frames):
                raise ProjectFileError(f"clip{k}.frames lists a frame twice", npz_path)
            if len(frames) and (
                frames.min() < 0 or (clip.n_frames > 0 and frames.max() >= clip.n_frames)
            ):
                raise ProjectFileError(
                    f"clip{k}.frames has frames outside 0..{clip.n_frames - 1}", npz_path
                )
            if np.any(np.isinf(points)):
                raise ProjectFileError(f"clip{k}.points contains inf", npz_path)
            n_lab = c.get("n_labelled")
            if n_lab is not None and n_lab != len(frames):
                raise ProjectFileError(
                    f"{where} says {n_lab} labelled frames but the arrays hold {len(frames)}",
                    src,
                )
            doc._insert_clip(clip, None, {int(f): p for f, p in zip(frames, points)})

        for k, m in enumerate(models):
            where = f"models[{k}]"
            try:
                ref = ModelRef(
                    name=_get(m, "name", src, str, where),
                    path=_load_path(_get(m, "path", src, str, where), base),
                    person=_get(m, "person", src, str, where, default=""),
                )
            except ValueError as e:
                raise ProjectFileError(f"{where}: {e}", src) from None
            if ref.name in doc.models:
                raise ProjectFileError(f"{where}: the model {ref.name!r} appears twice", src)
            doc._insert_model(ref)

        for j, t in enumerate(tracks):
            where = f"tracks[{j}]"
            clip_id = _get(t, "clip_id", src, str, where)
            if clip_id not in doc.clip_ids:
                raise ProjectFileError(f"{where}: no clip {clip_id!r}", src)
            if clip_id in doc.tracks:
                raise ProjectFileError(f"{where}: clip {clip_id!r} has two tracks", src)
            n = _get(t, "n_frames", src, int, where)
            ta = {
                "points": _array(arrays, f"track{j}.points", npz_path, (n, n_points, 2), float),
                "success": _array(arrays, f"track{j}.success", npz_path, (n,), np.bool_),
                "residual": _array(arrays, f"track{j}.residual", npz_path, (n,), float),
            }
            for name in ("shape_params", "appearance_params", "pose"):
                ta[name] = _array(arrays, f"track{j}.{name}", npz_path, (n, None), float)
            model = _get(t, "model", src, str, where, default="")
            doc._put_track(clip_id, Track(**ta, model=model))

        try:
            doc._put_manipulation(Manipulation.from_dict(manip))
        except (ValueError, TypeError) as e:
            raise ProjectFileError(f"manipulation: {e}", src) from None

        _restore_view(doc, view, src)

    doc._set_path(json_path)
    doc.undo_stack.clear()
    return doc


def _restore_view(doc: Document, view: dict, src: Path) -> None:
    """View state is a convenience: entries that no longer fit are dropped, not errors."""
    clip_id = view.get("current_clip")
    if isinstance(clip_id, str) and clip_id in doc.clip_ids:
        doc.set_current_clip(clip_id)
        frame = view.get("current_frame", 0)
        if isinstance(frame, int) and not isinstance(frame, bool):
            doc.set_current_frame(frame)
    model = view.get("current_model")
    if isinstance(model, str) and model in doc.models:
        doc.set_current_model(model)
    sel = view.get("selection", [])
    if isinstance(sel, list):
        ok = [i for i in sel if isinstance(i, int) and 0 <= i < doc.n_points]
        doc.set_selection(ok)
    panels = view.get("panels", {})
    if isinstance(panels, dict):  # (how the panels were left: a zoom, the last export)
        for name, state in panels.items():
            if isinstance(name, str) and isinstance(state, dict):
                doc.set_panel_state(name, **{k: v for k, v in state.items() if isinstance(k, str)})
    suggested = view.get("suggested", {})
    if isinstance(suggested, dict):
        for cid, frames in suggested.items():
            if cid not in doc.clip_ids or not isinstance(frames, list):
                continue
            n = doc.clip(cid).n_frames
            doc.set_suggested_frames(
                cid,
                [
                    f
                    for f in frames
                    if isinstance(f, int)
                    and not isinstance(f, bool)
                    and f >= 0
                    and (not n or f < n)
                ],
            )
