"""Export sets: a condition matrix (e.g. gains x targets) expanded from a set file, run
across processes, and the manifest of its outputs."""

from __future__ import annotations

import concurrent.futures as cf
import itertools
import json
import multiprocessing
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import studio
from studio.errors import Cancelled, StudioError
from studio.io.atomic import write_json_atomic

from .inputs import _sha256
from .record import _read_json
from .settings import (
    EXPORT_VERSION,
    MANIFEST_FORMAT,
    SET_FORMAT,
    Cancel,
    ExportError,
    ExportSettings,
    Progress,
)
from .video import export_video


@dataclass
class Condition:
    """One cell of an export set: its factor values and where its output goes."""

    index: int
    factors: dict[str, Any]
    settings: dict[str, Any]
    target: str | None
    out_path: Path


def _resolve(base: Path, p: Any) -> str | None:
    if p is None:
        return None
    q = Path(p)
    return str(q if q.is_absolute() else (base / q).resolve())


def _label(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (str, Path)):
        return Path(str(v)).stem
    return str(v)


def read_export_set(set_json: str | Path) -> tuple[dict, list[Condition]]:
    """Read an export set file and expand its condition matrix.

    Format (paths relative to the file)::

        {"format": "studio-export-set", "version": 1,
         "video": "clip.mp4", "model": "A.npz", "track": "clip.track.csv",
         "output_dir": "stimuli", "renderer": "cpu",
         "settings": {"background": "composite", "transfer_mode": "map", ...},
         "conditions": {"shape_gain": [0.25, 0.5, 1, 1.5], "target": ["A.npz", "B.npz"]},
         "name": "{video}_{target}_sg{shape_gain}"}

    ``conditions`` is a dict of factor -> values (all combinations) or a list of dicts (the
    cells themselves). A factor is any export or manipulation setting, or ``target`` (a
    model file; ``null`` for none; the source model itself is allowed). ``name`` formats
    the output stem from the factor values (and ``video``); by default factor=value pairs.
    """
    path = Path(set_json)
    d = _read_json(path, "export set file", "an export set", SET_FORMAT)
    for key in ("video", "model", "track"):
        if key not in d:
            raise ExportError(f"the export set names no {key!r}", path)
    base = path.parent
    conds = d.get("conditions", {})
    if isinstance(conds, Mapping):
        names = list(conds)
        values = [v if isinstance(v, list) else [v] for v in conds.values()]
        cells = [dict(zip(names, combo)) for combo in itertools.product(*values)]
    elif isinstance(conds, list):
        cells = [dict(c) for c in conds]
    else:
        raise ExportError("'conditions' must be a dict of lists or a list of dicts", path)
    if not cells:
        cells = [{}]
    out_dir = Path(_resolve(base, d.get("output_dir", ".")))
    video = _resolve(base, d["video"])
    template = d.get("name")
    ext = d.get("extension", ".mp4")
    out: list[Condition] = []
    seen: set[str] = set()
    base_settings = dict(d.get("settings", {}))
    for i, cell in enumerate(cells):
        st = dict(base_settings)
        target = _resolve(base, st.pop("target", None))
        for k, v in cell.items():
            if k == "target":
                target = _resolve(base, v)
            else:
                st[k] = v
        if target is not None:
            st["transfer_target"] = Path(target).stem
        else:
            st["transfer_target"] = None
        try:
            ExportSettings.from_dict(st)
        except (TypeError, ValueError) as e:
            raise ExportError(f"condition {i} ({cell}): {e}", path) from None
        labels = {k: _label(v) for k, v in cell.items()}
        if template:
            try:
                stem = template.format(video=Path(video).stem, index=i, **labels)
            except (KeyError, IndexError) as e:
                raise ExportError(f"'name' uses an unknown factor {e}", path) from None
        else:
            stem = "_".join([Path(video).stem] + [f"{k}{v}" for k, v in labels.items()])
        if stem in seen:
            stem = f"{stem}_{i}"
        seen.add(stem)
        out.append(Condition(i, dict(cell), st, target, out_dir / f"{stem}{ext}"))
    return d, out


def _run_condition(args: dict) -> dict:
    """One condition in a worker process (module-level, so spawn can import it)."""
    try:
        res = export_video(
            args["video"],
            args["model"],
            args["track"],
            args["out_path"],
            ExportSettings.from_dict(args["settings"]),
            target_model=args["target"],
            renderer=args["renderer"],
        )
        return {
            "status": "ok",
            "path": str(res.path),
            "record": str(res.record_path),
            "params": str(res.params_path),
            "n_frames": res.n_frames,
            "failed_frames": len(res.failed_frames),
            "renderer": res.renderer,
            "seconds": round(res.seconds, 3),
            "sha256": _sha256(res.path),
        }
    except (StudioError, ValueError, OSError) as e:
        return {"status": "error", "error": f"{type(e).__name__}: {e}"}


def export_set(
    set_json: str | Path,
    workers: int = 2,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    renderer: str | None = None,
) -> Path:
    """Run every condition of an export set across ``workers`` processes (spawned) and
    write the manifest ``<output_dir>/<set name>.manifest.json``; returns its path.

    ``progress`` gets (conditions done, total). ``cancel`` is polled while waiting: True
    cancels the conditions not yet started (running ones finish) and raises
    :class:`Cancelled` after writing the manifest of what was done.
    A condition that fails is recorded in the manifest with its error; the others go on.
    """
    set_path = Path(set_json)
    d, conds = read_export_set(set_path)
    base = set_path.parent
    common = {
        "video": _resolve(base, d["video"]),
        "model": _resolve(base, d["model"]),
        "track": _resolve(base, d["track"]),
        "renderer": renderer or d.get("renderer", "gl"),
    }
    jobs = [
        {**common, "out_path": str(c.out_path), "settings": c.settings, "target": c.target}
        for c in conds
    ]
    results: list[dict | None] = [None] * len(jobs)
    t0 = time.perf_counter()
    cancelled = False
    total = len(jobs)
    if progress is not None:
        progress(0, total)
    workers = max(1, int(workers))
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=min(workers, total), mp_context=ctx) as pool:
        futs = {pool.submit(_run_condition, j): k for k, j in enumerate(jobs)}
        pending = set(futs)
        done_n = 0
        while pending:
            done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            for f in done:
                k = futs[f]
                if f.cancelled():
                    results[k] = {"status": "cancelled"}
                else:
                    try:
                        results[k] = f.result()
                    except Exception as e:  # noqa: BLE001 - a crashed worker
                        results[k] = {"status": "error", "error": f"{type(e).__name__}: {e}"}
                done_n += 1
                if progress is not None:
                    progress(done_n, total)
            if not cancelled and cancel is not None and cancel():
                cancelled = True
                for f in pending:
                    f.cancel()
    out_dir = conds[0].out_path.parent if conds else base
    manifest_path = out_dir / f"{set_path.stem}.manifest.json"
    manifest = {
        "format": MANIFEST_FORMAT,
        "version": EXPORT_VERSION,
        "studio_version": studio.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "set": str(set_path.resolve()),
        "set_sha256": _sha256(set_path),
        "workers": workers,
        "seconds": round(time.perf_counter() - t0, 3),
        "inputs": common,
        "conditions": [
            {
                "index": c.index,
                "factors": c.factors,
                "target": c.target,
                "output": str(c.out_path),
                **(results[c.index] or {"status": "cancelled"}),
            }
            for c in conds
        ],
    }
    write_json_atomic(manifest_path, manifest)
    if cancelled:
        raise Cancelled()
    return manifest_path


def iter_manifest(manifest_path: str | Path) -> Iterator[dict]:
    """The condition entries of a manifest written by :func:`export_set`."""
    d = json.loads(Path(manifest_path).read_text(encoding="utf-8"))
    if d.get("format") != MANIFEST_FORMAT:
        raise ExportError("not an export manifest", manifest_path)
    yield from d["conditions"]
