"""Export sets: a condition matrix (e.g. gains x targets x videos) expanded from a set file,
run on the batch engine (:mod:`studio.pipeline.batch`: local processes, a Dask scheduler or
Slurm), and the manifest of its outputs.

Each condition is one batch job: :func:`studio.pipeline.export.export_video` writing the
stimulus, its settings record ``OUT.json`` and ``OUT.params.csv`` exactly where a single
``studio export`` would. The record gets the batch stamp (the SHA-256 of the source video,
model, track, target model and background files, the settings, and of the output), so a
second run of the same set skips the stimuli that are current and redoes only the missing
or changed ones. Models are loaded once per worker process (cached by path and SHA-256);
the record still names the model files and their hashes, so ``studio export --reproduce``
works on a batch's stimuli as on any other.

One stimulus set uses one render mode (the ``render`` setting, "video" or "model") for all
its conditions: stimuli of one experiment must differ only in the factors.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .inputs import _sha256
from .record import _read_json
from .settings import (
    MANIFEST_FORMAT,
    SET_FORMAT,
    Cancel,
    ExportError,
    ExportSettings,
    Progress,
)
from .video import export_video

__all__ = [
    "Condition",
    "export_set",
    "iter_manifest",
    "plan_export_jobs",
    "read_export_set",
    "run_export_job",
]

#: Settings that name files: relative paths are relative to the set file, and the files'
#: hashes are part of a condition's batch fingerprint.
_FILE_SETTINGS = ("background_video", "background_track")


@dataclass
class Condition:
    """One cell of an export set: its factor values, inputs and where its output goes."""

    index: int
    factors: dict[str, Any]
    settings: dict[str, Any]
    target: str | None
    out_path: Path
    video: str | None = None
    model: str | None = None
    track: str | None = None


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


def _inputs_of(d: dict, path: Path) -> list[dict[str, str]]:
    """The (video, model, track) triples of a set: ``"inputs"`` (a list of objects, each
    naming its ``video``, ``model`` and ``track``; a missing model or track falls back to
    the top-level one) or the top-level ``video``, ``model``, ``track``."""
    base = path.parent
    if "inputs" in d:
        rows = d["inputs"]
        if not isinstance(rows, list) or not rows:
            raise ExportError("'inputs' must be a non-empty list of objects", path)
        out = []
        for i, r in enumerate(rows):
            if not isinstance(r, Mapping):
                raise ExportError(f"input {i} is not an object", path)
            row = {}
            for key in ("video", "model", "track"):
                v = r.get(key, d.get(key))
                if v is None:
                    raise ExportError(f"input {i} names no {key!r}", path)
                row[key] = _resolve(base, v)
            out.append(row)
        return out
    for key in ("video", "model", "track"):
        if key not in d:
            raise ExportError(f"the export set names no {key!r}", path)
    return [{k: _resolve(base, d[k]) for k in ("video", "model", "track")}]


def read_export_set(set_json: str | Path) -> tuple[dict, list[Condition]]:
    """Read an export set file and expand its condition matrix.

    Format (paths relative to the file)::

        {"format": "studio-export-set", "version": 1,
         "video": "clip.mp4", "model": "A.npz", "track": "clip.track.csv",
         "output_dir": "stimuli", "renderer": "cpu",
         "settings": {"render": "video", "background": "composite", ...},
         "conditions": {"shape_gain": [0.25, 0.5, 1, 1.5], "target": ["A.npz", "B.npz"]},
         "name": "{video}_{target}_sg{shape_gain}"}

    ``conditions`` is a dict of factor -> values (all combinations) or a list of dicts (the
    cells themselves). A factor is any export or manipulation setting, or ``target`` (a
    model file; ``null`` for none; the source model itself is allowed). ``name`` formats
    the output stem from the factor values (and ``video``); by default factor=value pairs.

    Many videos: ``"inputs": [{"video": "a.mp4", "model": "A.npz", "track": "a.csv"},
    ...]`` instead of the top-level ``video``/``model``/``track``; the matrix is made for
    each input in turn (the default name starts with the video's stem; a given ``name``
    should use ``{video}``). ``background_video`` and ``background_track`` settings are
    relative to the set file too.

    Raises
    ------
    ExportError
        Not an export set, a missing input, a malformed condition, an unknown factor in
        ``name``, or conditions with different ``render`` modes.
    """
    path = Path(set_json)
    d = _read_json(path, "export set file", "an export set", SET_FORMAT)
    base = path.parent
    inputs = _inputs_of(d, path)
    conds = d.get("conditions", {})
    if isinstance(conds, Mapping):
        names = list(conds)
        values = [v if isinstance(v, list) else [v] for v in conds.values()]
        cells = [dict(zip(names, combo)) for combo in itertools.product(*values)]
    elif isinstance(conds, list):
        if not all(isinstance(c, Mapping) for c in conds):
            raise ExportError("'conditions' must be a dict of lists or a list of dicts", path)
        cells = [dict(c) for c in conds]
    else:
        raise ExportError("'conditions' must be a dict of lists or a list of dicts", path)
    if not cells:
        cells = [{}]
    out_dir = Path(_resolve(base, d.get("output_dir", ".")))
    template = d.get("name")
    ext = d.get("extension", ".mp4")
    out: list[Condition] = []
    seen: set[str] = set()
    base_settings = dict(d.get("settings", {}))
    renders: dict[str, int] = {}
    i = 0
    for inp in inputs:
        video = inp["video"]
        for cell in cells:
            st = dict(base_settings)
            target = _resolve(base, st.pop("target", None))
            for k, v in cell.items():
                if k == "target":
                    target = _resolve(base, v)
                else:
                    st[k] = v
            for k in _FILE_SETTINGS:
                if st.get(k) is not None:
                    st[k] = _resolve(base, st[k])
            st["transfer_target"] = None if target is None else Path(target).stem
            try:
                s = ExportSettings.from_dict(st)
            except (TypeError, ValueError) as e:
                raise ExportError(f"condition {i} ({cell}): {e}", path) from None
            renders.setdefault(str(getattr(s, "render", "")), i)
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
            out.append(
                Condition(
                    i,
                    dict(cell),
                    st,
                    target,
                    out_dir / f"{stem}{ext}",
                    video=video,
                    model=inp["model"],
                    track=inp["track"],
                )
            )
            i += 1
    if len(renders) > 1:
        which = ", ".join(f"{r!r} (condition {k})" for r, k in renders.items())
        raise ExportError(
            f"a stimulus set uses one render mode for all its conditions; this one mixes "
            f"{which}: make one set per render mode",
            path,
        )
    return d, out


# ---------------------------------------------------------------------------- jobs


def plan_export_jobs(set_json: str | Path, renderer: str | None = None):
    """The batch jobs of an export set: ``(set dict, conditions, jobs)``, one
    :class:`studio.pipeline.batch.Job` per condition."""
    from studio.pipeline.batch import Job

    set_path = Path(set_json)
    d, conds = read_export_set(set_path)
    rend = renderer or d.get("renderer", "gl")
    jobs = []
    for c in conds:
        inputs = {"video": c.video, "model": c.model, "track": c.track, "target": c.target}
        for k in _FILE_SETTINGS:
            inputs[k] = c.settings.get(k)
        out = Path(c.out_path)
        jobs.append(
            Job(
                key=out.stem,
                kind="export",
                runner="studio.pipeline.export.sets:run_export_job",
                output=str(out),
                record=str(out.with_suffix(".json")),  # export_video's OUT.json
                inputs=inputs,
                params={"settings": c.settings, "renderer": rend},
            )
        )
    return d, conds, jobs


def run_export_job(job, hashes: dict[str, str | None], cancel: Cancel | None = None) -> dict:
    """One condition (in a worker): export it with the worker's cached models; the record
    names the model files and their SHA-256 (the hashes the models are cached by) as a
    single export's record does, written so by the export itself (``model_file``)."""
    from studio.pipeline.batch import cached_model

    src_path = job.inputs["model"]
    src = cached_model(src_path, hashes.get("model"))
    tgt_path = job.inputs.get("target")
    tgt = None if tgt_path is None else cached_model(tgt_path, hashes.get("target"))
    res = export_video(
        job.inputs["video"],
        src,
        job.inputs["track"],
        job.output,
        ExportSettings.from_dict(job.params["settings"]),
        target_model=tgt,
        renderer=job.params.get("renderer", "gl"),
        cancel=cancel,
        model_file=(src_path, hashes.get("model")),
        target_model_file=None if tgt_path is None else (tgt_path, hashes.get("target")),
    )
    return {
        "path": str(res.path),
        "params": str(res.params_path),
        "n_frames": res.n_frames,
        "failed_frames": len(res.failed_frames),
        "renderer": res.renderer,
        "export_seconds": round(res.seconds, 3),
        "sha256": _sha256(res.path),
    }


def export_set(
    set_json: str | Path,
    workers: int | None = 2,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    renderer: str | None = None,
    *,
    engine: Any = None,
    force: bool = False,
    quick: bool = False,
    client: Any = None,
    on_job: Any = None,
) -> Path:
    """Run every condition of an export set on the batch engine and write the manifest
    ``<output_dir>/<set name>.manifest.json``; returns its path.

    Parameters
    ----------
    set_json : the set file (:func:`read_export_set`)
    workers : local worker processes when no ``engine`` is given (0: serially in this
        process; None: the cores)
    progress : ``progress(conditions finished, total)`` (skipped ones included)
    cancel : polled a few times a second; True stops the running conditions (their
        partial outputs are removed), drops the queued ones and raises
        :class:`studio.errors.Cancelled` after writing the manifest of what was done
    renderer : "gl" or "cpu", overriding the set's
    engine : a :class:`studio.pipeline.batch.EngineOptions` (a scheduler, Slurm ...)
    force : redo conditions whose stimulus is current
    quick : trust inputs and stimuli whose size and modification time are the stamped ones
        instead of hashing them again
    client : an existing ``distributed.Client``
    on_job : called with each condition's manifest entry as it finishes

    A condition that fails is recorded in the manifest (``status`` "failed", ``error``);
    the others go on. Entries: ``index``, ``factors``, ``target``, ``video``, ``output``,
    ``path``, ``record``, ``sha256``, ``status``, ``seconds``, ``worker`` ...
    """
    from studio.pipeline.batch import EngineOptions, run_jobs

    set_path = Path(set_json)
    d, conds, jobs = plan_export_jobs(set_path, renderer)
    engine = engine if engine is not None else EngineOptions(workers=workers)
    out_dir = conds[0].out_path.parent if conds else set_path.parent
    manifest_path = out_dir / f"{set_path.stem}.manifest.json"
    extra = [
        {
            "index": c.index,
            "factors": c.factors,
            "target": c.target,
            "video": c.video,
            "path": str(c.out_path),
        }
        for c in conds
    ]
    header = {
        "set": str(set_path.resolve()),
        "set_sha256": _sha256(set_path),
        "renderer": jobs[0].params["renderer"] if jobs else None,
    }
    run_jobs(
        jobs,
        engine,
        manifest_path,
        progress,
        cancel,
        force=force,
        quick=quick,
        header=header,
        extra=extra,
        manifest_format=MANIFEST_FORMAT,
        entries_key="conditions",
        on_job=on_job,
        client=client,
    )
    return manifest_path


def iter_manifest(manifest_path: str | Path) -> Iterator[dict]:
    """The condition entries of a manifest written by :func:`export_set`."""
    p = Path(manifest_path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ExportError("no such export manifest", p) from None
    except json.JSONDecodeError as e:
        raise ExportError(f"not valid JSON: {e.msg}", p, e.lineno) from None
    if not isinstance(d, dict) or d.get("format") != MANIFEST_FORMAT:
        raise ExportError("not an export manifest", p)
    yield from d["conditions"]
