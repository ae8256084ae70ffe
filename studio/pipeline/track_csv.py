"""Track CSV files: writing (row by row, atomically) and reading.

:class:`TrackCsvWriter` writes an OpenFace-style CSV, one row per frame (``frame,
timestamp, success, residual, x_0..x_{n-1}, y_0..y_{n-1}, pose_scale, pose_rotation_deg,
pose_tx, pose_ty, p_0..p_{k-1}, a_0..a_{m-1}``; 0-based pixels; empty fields where a frame
has no fit) as the rows come, in constant memory, to a temporary file that replaces the
CSV at the end, and a JSON sidecar ``<name>.csv.json`` with the track's metadata;
:func:`write_track_csv` writes a whole :class:`~studio.pipeline.track.Track` through it;
:func:`read_track_csv` reads both back, checking every field (a damaged file is a
:class:`TrackFileError` naming the file and the line). Split from
:mod:`studio.pipeline.track` (the tracking itself), which re-exports these names.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from studio.core.model import AAM
from studio.core.shape import pose_from_similarity, similarity_from_pose
from studio.errors import FileWriteError, StudioError
from studio.io.atomic import atomic_path, write_error, write_json_atomic

if TYPE_CHECKING:
    from studio.pipeline.track import Track, TrackStep

__all__ = [
    "TRACK_FORMAT",
    "TRACK_VERSION",
    "TrackCsvWriter",
    "TrackFileError",
    "read_track_csv",
    "write_track_csv",
]

TRACK_FORMAT = "studio-track"
TRACK_VERSION = 1


class TrackFileError(StudioError):
    """A track CSV (or its sidecar) is damaged or not a track file."""


def _model_info(model: AAM) -> dict:
    return {
        "person": model.meta.get("person", ""),
        "template": model.template.name,
        "template_fingerprint": model.template.fingerprint(),
        "n_points": model.shape.n_points,
        "n_shape_modes": model.n_shape_modes,
        "n_fit_appearance_modes": model.fit_levels[-1].appearance.n_modes,
        "fit_levels": [lv.face_size for lv in model.fit_levels],
    }


_FIXED = ["frame", "timestamp", "success", "residual"]
_POSE = ["pose_scale", "pose_rotation_deg", "pose_tx", "pose_ty"]


def _csv_header(n: int, k: int, m: int) -> list[str]:
    """The track CSV's columns for n points, k shape and m appearance parameters."""
    return (
        _FIXED
        + [f"x_{i}" for i in range(n)]
        + [f"y_{i}" for i in range(n)]
        + _POSE
        + [f"p_{i}" for i in range(k)]
        + [f"a_{i}" for i in range(m)]
    )


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".json")


class TrackCsvWriter:
    """Write a track CSV row by row (the format of the module docstring), atomically.

    Rows go, a block at a time, to a temporary file beside ``path``; :meth:`close` writes
    the metadata sidecar (``<path>.json``, also atomically) and moves the CSV into place.
    An exception inside the ``with`` block (or :meth:`abort`) removes the temporary file
    and leaves the previous CSV and sidecar byte-identical. Memory stays constant however
    many rows are written.

    Parameters
    ----------
    path : the CSV to write
    n_points, n_shape_modes, n_appearance_modes : the columns (see :func:`_csv_header`)

    Attributes
    ----------
    meta : dict written to the sidecar by :meth:`close` (set it before); ``model`` (an
        :class:`AAM`, optional) adds the model's description
    n_rows, n_success : rows written so far, and of them the found frames
    """

    BLOCK = 256  # rows formatted together (vectorised)

    def __init__(self, path: str | Path, n_points: int, n_shape_modes: int,
                 n_appearance_modes: int = 0):  # fmt: skip
        self.path = Path(path)
        self.n, self.k, self.m = int(n_points), int(n_shape_modes), int(n_appearance_modes)
        self.meta: dict = {}
        self.model: AAM | None = None
        self.n_rows = 0
        self.n_success = 0
        self._last_frame: int | None = None
        self._block: list[tuple] = []
        self._closed = False
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        try:
            self._f = open(self._tmp, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
            self._f.write(",".join(_csv_header(self.n, self.k, self.m)) + "\n")
        except BaseException as e:
            self._abort(e)
            if isinstance(e, OSError) and not isinstance(e, FileWriteError):
                raise write_error(self.path, e) from None
            raise

    # -- rows ---------------------------------------------------------------------------------
    def add(
        self,
        frame: int,
        timestamp: float,
        success: bool,
        residual: float,
        points: np.ndarray,
        pose: np.ndarray,
        shape_params: np.ndarray,
        appearance_params: np.ndarray | None = None,
    ) -> None:
        """Append one frame's row. ``points`` (n_points, 2); ``pose`` (4,) similarity q;
        ``shape_params`` (k,); ``appearance_params`` (m,); NaN values are left empty."""
        if self._closed:
            raise TrackFileError("the track writer is closed", self.path)
        frame = int(frame)
        if self._last_frame is not None and frame <= self._last_frame:
            raise ValueError(f"frame {frame} does not follow frame {self._last_frame}")
        self._last_frame = frame
        a = np.zeros(0) if appearance_params is None else appearance_params
        self._block.append((frame, timestamp, bool(success), residual, points, pose,
                            shape_params, a))  # fmt: skip
        self.n_rows += 1
        self.n_success += bool(success)
        if len(self._block) >= self.BLOCK:
            self._flush_block()

    def add_step(self, frame: int, timestamp: float, step: TrackStep) -> None:
        """Append a :class:`TrackStep`'s row."""
        self.add(frame, timestamp, step.success, step.residual, step.points, step.pose,
                 step.shape_params, step.appearance_params if self.m else None)  # fmt: skip

    def _flush_block(self) -> None:
        if not self._block:
            return
        rows, self._block = self._block, []
        B = len(rows)
        n, k, m = self.n, self.k, self.m
        pts = np.array([r[4] for r in rows], dtype=np.float64).reshape(B, n, 2)
        q = np.array([r[5] for r in rows], dtype=np.float64).reshape(B, 4)
        sp = np.array([r[6] for r in rows], dtype=np.float64).reshape(B, k)
        ap = np.array([r[7] for r in rows], dtype=np.float64).reshape(B, m)
        try:
            self._f.write(_format_rows(
                [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows],
                [r[3] for r in rows], pts, q, sp, ap,
            ))  # fmt: skip
        except BaseException as e:
            self._abort(e)
            if isinstance(e, OSError) and not isinstance(e, FileWriteError):
                raise write_error(self.path, e) from None
            raise

    # -- ending -------------------------------------------------------------------------------
    def close(self) -> Path:
        """Write the remaining rows and the sidecar, and move both into place."""
        if self._closed:
            return self.path
        try:
            self._flush_block()
            self._f.close()
            meta = dict(self.meta)
            meta.update({"format": TRACK_FORMAT, "version": TRACK_VERSION, "csv": self.path.name})
            if self.model is not None:
                if self.model.shape.n_points != self.n:
                    raise TrackFileError(
                        f"the track has {self.n} points but the model has "
                        f"{self.model.shape.n_points}",
                        self.path,
                    )
                meta["model"] = _model_info(self.model)
            self.meta = meta
            write_json_atomic(_sidecar(self.path), _json_clean(meta))
        except BaseException as e:
            self._abort(e)
            if isinstance(e, OSError) and not isinstance(e, FileWriteError):
                raise write_error(self.path, e) from None
            raise
        self._closed = True
        self._atomic.__exit__(None, None, None)  # fsync and replace the CSV
        return self.path

    def abort(self) -> None:
        """Stop without saving: the temporary file goes, the previous CSV stays."""
        if not self._closed:
            self._abort(TrackFileError("writing was aborted", self.path))

    def _abort(self, exc: BaseException) -> None:
        self._closed = True
        with contextlib.suppress(Exception):
            self._f.close()
        # atomic_path removes the temporary file; a write error it re-raises as a
        # FileWriteError is the caller's to raise (it already is)
        with contextlib.suppress(Exception):
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)

    def __enter__(self) -> TrackCsvWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _format_rows(frames, timestamps, success, residual, points, pose, shape_params,
                 appearance) -> str:  # fmt: skip
    """CSV text of a block of rows (one format definition for every writer).

    points : (B, n, 2); pose : (B, 4) similarity q; shape_params : (B, k); appearance :
    (B, m). Non-finite values become empty fields.
    """
    B, n = points.shape[:2]
    k, m = shape_params.shape[1], appearance.shape[1]
    dec = np.full((B, 4), np.nan)
    for i in np.flatnonzero(np.all(np.isfinite(pose), axis=1)):
        d = pose_from_similarity(pose[i])
        dec[i] = d["scale"], d["rotation_deg"], d["tx"], d["ty"]
    fmts = ["%.4f"] * (2 * n) + ["%.7f", "%.5f", "%.4f", "%.4f"] + ["%.5f"] * k + ["%.5f"] * m
    body = np.concatenate([points[:, :, 0], points[:, :, 1], dec, shape_params, appearance], 1)
    cols = [np.char.mod(f, c) for f, c in zip(fmts, body.T)]
    for c, v in zip(cols, body.T):
        c[~np.isfinite(v)] = ""
    lines = []
    for j in range(B):
        res = float(residual[j])
        fixed = f"{int(frames[j])},{float(timestamps[j]):.6f},{int(bool(success[j]))}," + (
            "" if not math.isfinite(res) else f"{res:.6f}"
        )
        lines.append(fixed + "," + ",".join(c[j] for c in cols) if cols else fixed)
    return "\n".join(lines) + "\n"


def write_track_csv(path: str | Path, track: Track, model: AAM | None = None) -> Path:
    """Write ``track`` as an OpenFace-style CSV (see the module docstring), atomically,
    with its metadata in ``<path>.json``. ``model`` (optional) checks the point count and
    adds its description to the metadata. Returns the path."""
    path = Path(path)
    n, k = track.n_points, track.shape_params.shape[1]
    if model is not None and model.shape.n_points != n:
        raise TrackFileError(
            f"the track has {n} points but the model has {model.shape.n_points}", path
        )
    A = track.appearance_params
    m = 0 if A is None else A.shape[1]
    with TrackCsvWriter(path, n, k, m) as w:
        for j in range(track.n_frames):
            w.add(track.frame_index[j], track.timestamps[j], track.success[j],
                  track.residual[j], track.points[j], track.pose[j], track.shape_params[j],
                  None if A is None else A[j])  # fmt: skip
        w.meta = dict(track.meta)
        w.model = model
    return path


def _json_clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _read_rows(reader, path: Path) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The checked rows of a track CSV as ``(N, columns)`` float64 (NaN for empty fields),
    read as a stream (blocks of rows, not a list of every line), and ``(n, k, m)``."""
    first = next(reader, None)
    if first is None or [c.strip() for c in first[:4]] != _FIXED:
        raise TrackFileError(
            "not a track CSV (the first line must start with frame,timestamp,success,residual)",
            path,
            1,
        )
    header = [c.strip() for c in first]
    n = sum(1 for c in header if c.startswith("x_"))
    k = sum(1 for c in header if c.startswith("p_"))
    m = sum(1 for c in header if c.startswith("a_"))
    want = _csv_header(n, k, m)
    if header != want:
        bad = next(
            (i for i, (a, b) in enumerate(zip(header, want)) if a != b),
            min(len(header), len(want)),
        )
        got = header[bad] if bad < len(header) else "(end of line)"
        exp = want[bad] if bad < len(want) else "(end of line)"
        raise TrackFileError(
            f"unexpected column {bad + 1} in the header: {got!r} where {exp!r} belongs",
            path,
            1,
        )
    width = len(want)
    blocks: list[np.ndarray] = []
    block = np.full((_READ_BLOCK, width), np.nan)
    j = 0
    prev_frame = None
    for r in reader:
        line = reader.line_num
        if not r or not any(c.strip() for c in r):
            continue
        if len(r) != width:
            raise TrackFileError(f"has {len(r)} fields, the header has {width}", path, line)
        row = block[j]
        for c, tok in enumerate(r):
            tok = tok.strip()
            if not tok:
                if c < 3:
                    raise TrackFileError(f"empty {want[c]!r}", path, line)
                continue
            try:
                v = float(tok)
            except ValueError:
                raise TrackFileError(
                    f"{want[c]!r} is not a number: {tok[:20]!r}", path, line
                ) from None
            if not math.isfinite(v):  # a missing value is an empty field, never NaN/inf
                raise TrackFileError(f"{want[c]!r} is not finite: {tok[:20]!r}", path, line)
            row[c] = v
        if row[2] not in (0.0, 1.0):
            raise TrackFileError(f"success must be 0 or 1, not {r[2].strip()!r}", path, line)
        if row[0] != int(row[0]) or row[0] < 0:
            raise TrackFileError(f"frame must be a whole number >= 0: {r[0]!r}", path, line)
        if prev_frame is not None and row[0] <= prev_frame:
            raise TrackFileError(
                f"frame {int(row[0])} does not follow frame {int(prev_frame)}", path, line
            )
        prev_frame = row[0]
        j += 1
        if j == _READ_BLOCK:
            blocks.append(block)
            block = np.full((_READ_BLOCK, width), np.nan)
            j = 0
    blocks.append(block[:j])
    data = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
    return data, (n, k, m)


_READ_BLOCK = 4096  # rows parsed into one array before the next is started


def read_track_csv(path: str | Path) -> Track:
    """Read a track CSV written by :func:`write_track_csv` (and its sidecar, when present).

    Raises
    ------
    TrackFileError
        Missing file, not a track CSV, or a damaged row (naming the line and the problem).
    """
    path = Path(path)
    try:
        f = open(path, encoding="utf-8-sig", newline="")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise TrackFileError("no such track file", path) from None
    except OSError as e:
        raise TrackFileError(f"cannot read the track file ({e})", path) from None
    try:
        with f:
            data, (n, k, m) = _read_rows(csv.reader(f), path)
    except UnicodeDecodeError as e:
        raise TrackFileError(f"cannot read the track file ({e})", path) from None
    except OSError as e:
        raise TrackFileError(f"cannot read the track file ({e.strerror or e})", path) from None
    except csv.Error as e:
        raise TrackFileError(f"not a track CSV ({e})", path) from None
    N = len(data)
    o = 4
    xs, ys = data[:, o : o + n], data[:, o + n : o + 2 * n]
    o += 2 * n
    pose_cols = data[:, o : o + 4]
    o += 4
    sp = data[:, o : o + k]
    a = data[:, o + k : o + k + m] if m else None
    pose = np.full((N, 4), np.nan)
    for j in np.flatnonzero(np.all(np.isfinite(pose_cols), axis=1)):
        pose[j] = similarity_from_pose(*pose_cols[j])
    meta: dict = {}
    side = _sidecar(path)
    if side.exists():
        try:
            meta = json.loads(side.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise TrackFileError(f"damaged track metadata ({e})", side) from None
        if not isinstance(meta, dict) or meta.get("format") != TRACK_FORMAT:
            raise TrackFileError("not a track metadata file", side)
    from studio.pipeline.track import Track

    return Track(
        points=np.stack([xs, ys], axis=2),
        success=data[:, 2].astype(bool),
        residual=data[:, 3],
        shape_params=sp,
        pose=pose,
        appearance_params=a,
        timestamps=data[:, 1],
        fit_ms=np.full(N, np.nan),
        frame_index=data[:, 0].astype(np.int64),
        meta=meta,
    )
