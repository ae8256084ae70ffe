"""Landmark files: read and write one image's landmarks, or a folder of labelled images.

Formats are chosen by file extension through a small registry, so a new format is one
reader and one writer passed to :func:`register_format`. Shipped formats:

``.pts``
    iBUG / 300-W points files (``version: 1``, ``n_points: N``, ``{``, one ``x y`` per line,
    ``}``). Coordinates in the file are **1-based** (the 300-W and menpo convention: the
    centre of the top-left pixel is (1, 1)); the reader subtracts 1 and the writer adds 1.
``.ljson``
    menpo's landmark JSON. Points are stored as ``[y, x]`` (menpo's image axis order),
    0-based, ``null`` for a missing point. Versions 1, 2 and 3 are read; version 2 is
    written (``{"version": 2, "labels": [...], "landmarks": {"points": ..., "connectivity":
    ...}}``), which menpo reads.
``.csv``
    A header line ``name,x,y`` then one row per point in template order, 0-based pixels.
    The names are for people reading the file; the reader ignores them.

Every reader returns ``(n_points, 2) float64``, x then y, 0-based pixels (docs/dev/
CONVENTIONS.md). Problems in a file raise :class:`~studio.errors.LandmarkFileError` naming
the file, the line and the problem. Writes are atomic (:mod:`studio.io.atomic`).
"""

from __future__ import annotations

import csv
import json
import math
import re
from bisect import bisect_right
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from studio.core.template import Template
from studio.errors import LandmarkFileError
from studio.io.atomic import atomic_path

Reader = Callable[[Path, "Template | None"], np.ndarray]
"""``reader(path, template) -> (n_points, 2) float64`` (x, y, 0-based)."""
Writer = Callable[[Path, np.ndarray, "Template | None"], None]
"""``writer(path, points, template)`` writes the file at ``path`` (a temporary file that
:func:`write_landmarks` then moves into place, so a writer need not be atomic itself)."""

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
FOLDER_FORMATS = (".pts", ".ljson")


@dataclass(frozen=True)
class LandmarkFormat:
    ext: str
    reader: Reader
    writer: Writer
    description: str = ""


_FORMATS: dict[str, LandmarkFormat] = {}


def _norm_ext(ext: str) -> str:
    ext = ext.strip().lower()
    return ext if ext.startswith(".") else "." + ext


def register_format(
    ext: str, reader: Reader, writer: Writer, description: str = "", replace: bool = False
) -> None:
    """Register a landmark file format for the extension ``ext`` (e.g. ``".pts"``).

    ``reader(path, template)`` returns ``(n_points, 2) float64`` points, x then y, 0-based;
    ``writer(path, points, template)`` writes them to ``path``. ``template`` may be None.
    """
    key = _norm_ext(ext)
    if key in _FORMATS and not replace:
        raise ValueError(f"a landmark format is already registered for {key!r}")
    _FORMATS[key] = LandmarkFormat(key, reader, writer, description)


def landmark_formats() -> dict[str, str]:
    """Registered extensions and their descriptions."""
    return {k: f.description for k, f in _FORMATS.items()}


def _format_for(path: Path) -> LandmarkFormat:
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        known = ", ".join(sorted(_FORMATS))
        raise LandmarkFileError(
            f"unknown landmark file type {path.suffix or '(none)'!r} (known: {known})", path
        )
    return fmt


def read_landmarks(path: str | Path, template: Template | None = None) -> np.ndarray:
    """Read one landmark file.

    Parameters
    ----------
    path : the file; its extension picks the format
    template : optional; when given, the file must have ``template.n_points`` points

    Returns
    -------
    points : (n_points, 2) float64, x then y, 0-based pixels
    """
    path = Path(path)
    fmt = _format_for(path)
    if not path.is_file():
        raise LandmarkFileError("no such file", path)
    pts = np.asarray(fmt.reader(path, template), dtype=np.float64)
    # the shipped readers report these with a line; this catches registered ones that don't
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise LandmarkFileError(f"reader returned shape {pts.shape}, not (n, 2)", path)
    if template is not None and len(pts) != template.n_points:
        raise LandmarkFileError(
            f"has {len(pts)} points but template {template.name!r} has {template.n_points}", path
        )
    if not np.all(np.isfinite(pts)):
        bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[:5].tolist()
        raise LandmarkFileError(f"points {bad} are not finite", path)
    return pts


def write_landmarks(path: str | Path, points: np.ndarray, template: Template | None = None) -> None:
    """Write one landmark file atomically; the extension picks the format.

    points : (n_points, 2) float64, x then y, 0-based pixels
    """
    path = Path(path)
    fmt = _format_for(path)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise LandmarkFileError(f"refusing to write points of shape {pts.shape}", path)
    if template is not None and len(pts) != template.n_points:
        raise LandmarkFileError(
            f"refusing to write {len(pts)} points for template {template.name!r} "
            f"({template.n_points} points)",
            path,
        )
    if not np.all(np.isfinite(pts)):
        bad = np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[:5].tolist()
        raise LandmarkFileError(f"refusing to write non-finite points {bad}", path)
    with atomic_path(path) as tmp:
        fmt.writer(tmp, pts, template)


# ---------------------------------------------------------------- folders
def _natural_key(s: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def read_landmark_folder(
    folder: str | Path,
    template: Template | None = None,
    formats: Iterable[str] = FOLDER_FORMATS,
) -> dict[str, np.ndarray]:
    """The labelled images of a folder: image stem to its landmarks.

    Each image (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``) is paired with ``<stem>.pts`` or
    ``<stem>.ljson`` beside it; images without a landmark file are left out (not labelled
    yet). Stems come in natural order (``frame2`` before ``frame10``).

    Returns
    -------
    dict of str to (n_points, 2) float64
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise LandmarkFileError("not a folder", folder)
    exts = tuple(_norm_ext(e) for e in formats)
    files: dict[tuple[str, str], Path] = {}
    for p in folder.iterdir():
        if p.is_file():
            files[(p.stem, p.suffix.lower())] = p
    stems = sorted({s for (s, e) in files if e in IMAGE_EXTENSIONS}, key=_natural_key)
    out: dict[str, np.ndarray] = {}
    sources: dict[str, Path] = {}
    for stem in stems:
        found = [files[(stem, e)] for e in exts if (stem, e) in files]
        if len(found) > 1:
            names = " and ".join(p.name for p in found)
            raise LandmarkFileError(f"{names} both label image {stem!r}; keep one", folder)
        if found:
            out[stem] = read_landmarks(found[0], template)
            sources[stem] = found[0]
    if template is None and out:
        _check_same_count(out, sources, folder)
    return out


def _check_same_count(
    marks: Mapping[str, np.ndarray], sources: Mapping[str, Path], folder: Path
) -> None:
    """The landmark files of a folder must agree on the point count: name the files that
    differ from the most common count (ties: the first file's)."""
    counts: dict[int, list[str]] = {}
    for stem, pts in marks.items():
        counts.setdefault(len(pts), []).append(stem)
    if len(counts) <= 1:
        return
    first = len(next(iter(marks.values())))
    usual = max(counts, key=lambda n: (len(counts[n]), n == first))
    odd = [s for n, stems in counts.items() if n != usual for s in stems]
    bad = sources[odd[0]]
    more = ""
    if len(odd) > 1:
        names = ", ".join(sources[s].name for s in odd[1:4]) + (", ..." if len(odd) > 4 else "")
        more = f"; {len(odd) - 1} more files differ too: {names}"
    raise LandmarkFileError(
        f"has {len(marks[odd[0]])} points, but {len(counts[usual])} other landmark files in "
        f"this folder have {usual}{more}",
        bad,
    )


def write_landmark_folder(
    folder: str | Path,
    landmarks: Mapping[str, np.ndarray],
    template: Template | None = None,
    ext: str = ".pts",
) -> list[Path]:
    """Write ``<stem><ext>`` for each entry of ``landmarks`` (stem to (n, 2) points).

    Returns the paths written, in the mapping's order.
    """
    folder = Path(folder)
    ext = _norm_ext(ext)
    written = []
    for stem, pts in landmarks.items():
        if not stem or Path(stem).name != stem or stem in (".", ".."):
            raise LandmarkFileError(f"{stem!r} is not a plain file name", folder)
        path = folder / f"{stem}{ext}"
        write_landmarks(path, pts, template)
        written.append(path)
    return written


# ---------------------------------------------------------------- helpers
def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise LandmarkFileError("no such file", path) from None
    except OSError as e:
        raise LandmarkFileError(f"cannot be read ({e.strerror or e})", path) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise LandmarkFileError("is not a UTF-8 text file", path, line) from None
    if not text.strip():
        raise LandmarkFileError("file is empty", path, 1)
    return text


def _number(tok: str, path: Path, line: int) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise LandmarkFileError(f"coordinate {tok!r} is not a number", path, line) from None
    if not math.isfinite(v):
        raise LandmarkFileError(f"coordinate {tok!r} is not finite", path, line)
    return v


def _check_template_count(n: int, template: Template | None, path: Path, line: int) -> None:
    if template is not None and n != template.n_points:
        raise LandmarkFileError(
            f"has {n} points but template {template.name!r} has {template.n_points}", path, line
        )


def _fmt(v: float) -> str:
    """Shortest text that reads back as exactly ``v``."""
    return repr(float(v))


# ---------------------------------------------------------------- .pts (iBUG / 300-W)
def _is_xy(raw: str) -> bool:
    """Does the line look like a point, two numbers?"""
    toks = raw.split()
    try:
        [float(t) for t in toks]
    except ValueError:
        return False
    return len(toks) == 2


#: The ``version:`` values .pts writers use: ``1`` (300-W, menpo), ``1.0`` (300-VW), ``1.00``.
_PTS_VERSION = re.compile(r"1(\.0*)?")


def read_pts(path: Path, template: Template | None = None) -> np.ndarray:
    """iBUG ``.pts``: 1-based in the file, returned 0-based.

    Accepts what the field's tools write: ``version: 1`` or ``1.0`` (300-VW), CRLF or LF
    line ends, a UTF-8 byte-order mark, blank lines and trailing blanks anywhere.
    """
    lines = _read_text(path).splitlines()
    n_points = None
    n_line = 1
    i = 0
    # header, up to the line with "{"
    while True:
        if i == len(lines):
            raise LandmarkFileError("no '{' line before the points", path, len(lines))
        raw = lines[i].strip()
        i += 1
        if not raw:
            continue
        if raw.startswith("{"):
            if raw != "{":
                raise LandmarkFileError(f"expected '{{' alone on its line, got {raw!r}", path, i)
            brace_line = i
            break
        if ":" in raw:
            key, value = (s.strip() for s in raw.split(":", 1))
            key = key.lower()
            if key == "version" and not _PTS_VERSION.fullmatch(value):
                raise LandmarkFileError(
                    f"unsupported .pts version {value!r} (known: 1, also written 1.0)", path, i
                )
            if key == "n_points":
                try:
                    n_points = int(value)
                except ValueError:
                    raise LandmarkFileError(
                        f"n_points {value!r} is not a whole number", path, i
                    ) from None
                if n_points < 1:
                    raise LandmarkFileError(f"n_points is {n_points}", path, i)
                n_line = i
            continue
        if _is_xy(raw):
            raise LandmarkFileError(
                f"points start before the '{{' line (missing '{{'?): {raw!r}", path, i
            )
        raise LandmarkFileError(f"unexpected header line {raw!r}", path, i)
    if n_points is None:
        raise LandmarkFileError("missing header 'n_points: N' before '{'", path, brace_line)
    # points, up to the line with "}"
    pts: list[tuple[float, float]] = []
    while True:
        if i == len(lines):
            raise LandmarkFileError(
                f"file ends without a closing '}}' ({len(pts)} points read)", path, len(lines)
            )
        raw = lines[i].strip()
        i += 1
        if not raw:
            continue
        if raw.startswith("}"):
            end_line = i
            break
        toks = raw.split()
        if len(toks) != 2:
            raise LandmarkFileError(
                f"expected two coordinates 'x y', got {len(toks)} values: {raw!r}", path, i
            )
        pts.append((_number(toks[0], path, i), _number(toks[1], path, i)))
    if raw != "}":
        raise LandmarkFileError(f"expected '}}' alone on its line, got {raw!r}", path, end_line)
    for k, rest in enumerate(lines[i:], start=i + 1):
        if rest.strip():
            raise LandmarkFileError("unexpected text after the closing '}'", path, k)
    if len(pts) != n_points:
        raise LandmarkFileError(
            f"header says n_points: {n_points} (line {n_line}) but {len(pts)} points are listed",
            path,
            end_line,
        )
    _check_template_count(len(pts), template, path, n_line)
    return np.asarray(pts, dtype=np.float64) - 1.0


def write_pts(path: Path, points: np.ndarray, template: Template | None = None) -> None:
    """iBUG ``.pts``: writes ``points + 1`` (1-based)."""
    body = "\n".join(f"{_fmt(x + 1.0)} {_fmt(y + 1.0)}" for x, y in points)
    text = f"version: 1\nn_points: {len(points)}\n{{\n{body}\n}}\n"
    path.write_text(text, encoding="utf-8", newline="\n")


# ---------------------------------------------------------------- .ljson (menpo)
def _json_value_lines(text: str) -> dict[tuple, int]:
    """Line (1-based) where each value of a valid JSON document starts, by its path of
    keys and indices: ``("landmarks", "points", 3)`` -> line of the 4th point."""
    newlines = [k for k, c in enumerate(text) if c == "\n"]
    out: dict[tuple, int] = {}
    n = len(text)

    def ws(i: int) -> int:
        while i < n and text[i] in " \t\r\n":
            i += 1
        return i

    def value(i: int, path: tuple) -> int:
        i = ws(i)
        out[path] = bisect_right(newlines, i - 1) + 1
        c = text[i]
        if c in "{[":
            close = "}" if c == "{" else "]"
            i = ws(i + 1)
            k = 0
            while text[i] != close:
                if c == "{":
                    key, i = json.decoder.scanstring(text, i + 1)
                    i = ws(i) + 1  # the ":"
                    i = value(i, (*path, key))
                else:
                    i = value(i, (*path, k))
                    k += 1
                i = ws(i)
                if text[i] == ",":
                    i = ws(i + 1)
            return i + 1
        if c == '"':
            return json.decoder.scanstring(text, i + 1)[1]
        while i < n and text[i] not in ",]} \t\r\n":
            i += 1
        return i

    value(0, ())
    return out


def read_ljson(path: Path, template: Template | None = None) -> np.ndarray:
    """menpo LJSON (v1, v2, v3): ``[y, x]`` 0-based in the file, returned as x, y."""
    text = _read_text(path)
    try:
        d = json.loads(text)  # NaN / Infinity literals load as floats; refused below
    except json.JSONDecodeError as e:
        raise LandmarkFileError(
            f"not valid JSON: {e.msg} (column {e.colno})", path, e.lineno
        ) from None
    lines = _json_value_lines(text)

    def need(obj: object, key: str, where: tuple, kind: type) -> object:
        line = lines.get(where, 1)
        if not isinstance(obj, dict) or key not in obj:
            owner = "the top level" if not where else "'" + "/".join(map(str, where)) + "'"
            raise LandmarkFileError(f"missing key {key!r} in {owner}", path, line)
        v = obj[key]
        if not isinstance(v, kind):
            raise LandmarkFileError(
                f"{key!r} should be a {kind.__name__}, got {type(v).__name__}",
                path,
                lines.get((*where, key), line),
            )
        return v

    if not isinstance(d, dict):
        raise LandmarkFileError("expected a JSON object {...}", path, lines[()])
    version = d.get("version")
    if version not in (1, 2, 3) or isinstance(version, bool):
        if "version" not in d:
            raise LandmarkFileError("missing key 'version' in the top level", path, lines[()])
        raise LandmarkFileError(
            f"unsupported LJSON version {version!r} (known: 1, 2, 3)", path, lines[("version",)]
        )
    entries: list[tuple[object, tuple]] = []  # (point value, its path)
    if version == 1:
        groups = need(d, "groups", (), list)
        for g, group in enumerate(groups):
            lms = need(group, "landmarks", ("groups", g), list)
            for k, lm in enumerate(lms):
                entries.append((need(lm, "point", ("groups", g, "landmarks", k), list),
                                ("groups", g, "landmarks", k, "point")))  # fmt: skip
    else:
        where: tuple = ()
        obj = d
        if version == 3:
            groups = need(d, "groups", (), dict)
            if not groups:
                raise LandmarkFileError("'groups' is empty", path, lines[("groups",)])
            name = next(iter(groups))
            if template is not None:  # prefer a group that fits the template
                for k, g in groups.items():
                    pts_k = g.get("landmarks", {}).get("points") if isinstance(g, dict) else None
                    if isinstance(pts_k, list) and len(pts_k) == template.n_points:
                        name = k
                        break
            where = ("groups", name)
            obj = groups[name]
        lm = need(obj, "landmarks", where, dict)
        pts_list = need(lm, "points", (*where, "landmarks"), list)
        base = (*where, "landmarks", "points")
        entries = [(p, (*base, k)) for k, p in enumerate(pts_list)]
    if not entries:
        raise LandmarkFileError("has no points", path, lines.get(base, 1) if version > 1 else 1)
    pts = np.empty((len(entries), 2))
    for k, (p, where_k) in enumerate(entries):
        line = lines.get(where_k, 1)
        if not isinstance(p, list) or len(p) != 2:
            raise LandmarkFileError(f"point {k} should be [y, x], got {json.dumps(p)}", path, line)
        if any(v is None for v in p):
            raise LandmarkFileError(f"point {k} is missing (null)", path, line)
        for v in p:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise LandmarkFileError(
                    f"point {k}: coordinate {json.dumps(v)} is not a number", path, line
                )
            if not math.isfinite(v):
                raise LandmarkFileError(f"point {k}: coordinate {v} is not finite", path, line)
        pts[k] = float(p[1]), float(p[0])
    first = entries[0][1][:-1] if version > 1 else ()
    _check_template_count(len(pts), template, path, lines.get(first, 1))
    return pts


def write_ljson(path: Path, points: np.ndarray, template: Template | None = None) -> None:
    """menpo LJSON version 2. ``labels`` are the template's point groups when they cover
    every point (menpo requires that), else one label ``"all"``; ``connectivity`` is the
    template's mesh edges (omitted without a template)."""
    n = len(points)
    labels = [("all", list(range(n)))]
    if template is not None and template.groups:
        covered = np.zeros(n, bool)
        for idx in template.groups.values():
            covered[idx] = True
        if covered.all():
            labels = [(k, v.tolist()) for k, v in template.groups.items()]
    rows = ["{", '  "version": 2,', '  "labels": [']
    rows.append(",\n".join(
        f'    {{"label": {json.dumps(k)}, "mask": {json.dumps(v)}}}' for k, v in labels
    ))  # fmt: skip
    rows += ["  ],", '  "landmarks": {', '    "points": [']
    rows.append(",\n".join(f"      [{_fmt(y)}, {_fmt(x)}]" for x, y in points))
    if template is None:
        rows.append("    ]")
    else:
        rows.append("    ],")
        edges = template.edges().tolist()
        rows.append(f'    "connectivity": {json.dumps(edges)}')
    rows += ["  }", "}"]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8", newline="\n")


# ---------------------------------------------------------------- .csv
CSV_HEADER = ("name", "x", "y")


def read_csv(path: Path, template: Template | None = None) -> np.ndarray:
    """CSV with a ``name,x,y`` header and one row per point (0-based); names ignored."""
    lines = _read_text(path).splitlines()
    header = next(csv.reader([lines[0]]))
    if tuple(h.strip().lower() for h in header) != CSV_HEADER:
        raise LandmarkFileError(
            f"first line must be the header 'name,x,y', got {lines[0].strip()!r}", path, 1
        )
    pts = []
    for i, raw in enumerate(lines[1:], start=2):
        if not raw.strip():
            continue
        row = next(csv.reader([raw]))
        if len(row) != 3:
            raise LandmarkFileError(
                f"expected 3 values 'name,x,y', got {len(row)}: {raw.strip()!r}", path, i
            )
        pts.append((_number(row[1].strip(), path, i), _number(row[2].strip(), path, i)))
    if not pts:
        raise LandmarkFileError("has a header but no points", path, 1)
    _check_template_count(len(pts), template, path, 1)
    return np.asarray(pts, dtype=np.float64)


def write_csv(path: Path, points: np.ndarray, template: Template | None = None) -> None:
    names = template.point_names if template is not None else [f"p{i}" for i in range(len(points))]
    with open(path, "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(CSV_HEADER)
        for name, (x, y) in zip(names, points):
            w.writerow([name, _fmt(x), _fmt(y)])


register_format(".pts", read_pts, write_pts, "iBUG/300-W points file, 1-based")
register_format(".ljson", read_ljson, write_ljson, "menpo landmark JSON ([y, x], 0-based)")
register_format(".csv", read_csv, write_csv, "CSV: name,x,y per point, 0-based")
