"""Batch jobs: what one task of a batch is, how a worker runs it, and when it can be skipped.

A :class:`Job` is plain data (paths, JSON-able parameters and the dotted name of the
function that does the work), so the same job runs in this process, in a local Dask
worker process or on a cluster node, and is listed as-is in the manifest.

:func:`execute` is the task every engine runs (module level, so a Dask worker imports it):

1. hash the job's input files where they lie (the videos are read by the worker, never
   sent; a per-process cache keyed by path, size and modification time hashes a model
   that many jobs share only once per worker);
2. the job's *fingerprint* is the SHA-256 of its kind, parameters, input hashes and
   output name. When the record beside the output carries a ``"batch"`` stamp with that
   fingerprint and the output's SHA-256 still matches the stamp, the job is *skipped*
   (resume after a crash or a kill redoes only what is missing or changed);
3. otherwise the job's runner writes the output and its record atomically, exactly where a
   serial ``studio track`` / ``studio export`` would put them, and the stamp is added to
   the record last (also atomically): an output without a stamp is redone.

Models are loaded once per worker process and cached by path and SHA-256
(:func:`cached_model`), so a batch of 400 stimuli of one person reads that person's model
once per worker, not 400 times.

Errors of one job (a damaged video, a missing model) are caught here and returned as the
job's entry with the message; they never stop the other jobs.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from studio.errors import Cancelled, StudioError

__all__ = [
    "STAMP_KEY",
    "BatchError",
    "Job",
    "cached_model",
    "execute",
    "file_hash",
    "job_fingerprint",
    "read_stamp",
    "worker_name",
]

#: The key of the batch stamp inside an output's record (JSON).
STAMP_KEY = "batch"

Runner = Callable[["Job", dict[str, str], Callable[[], bool] | None], dict]


class BatchError(StudioError):
    """A batch cannot be planned or run: a bad manifest, duplicate outputs, no cluster."""


@dataclass(frozen=True)
class Job:
    """One task of a batch.

    Attributes
    ----------
    key : unique name of the job in its batch (e.g. the video's stem, the condition's)
    kind : "track", "export", ...
    runner : ``"module:function"`` called as ``function(job, hashes, cancel) -> dict``;
        writes ``output`` and ``record``; returns extra JSON-able fields for the manifest
    output : the main output file
    record : the JSON record written beside it (the stamp goes there)
    inputs : role -> file path; each file's SHA-256 is part of the fingerprint
    params : JSON-able settings of the job; part of the fingerprint
    """

    key: str
    kind: str
    runner: str
    output: str
    record: str
    inputs: dict[str, str | None] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Job:
        return cls(**dict(d))


# ---------------------------------------------------------------------------- hashing

_HASHES: dict[tuple[str, int, int], str] = {}
_HASH_LOCK = threading.Lock()


def file_hash(path: str | Path) -> str:
    """SHA-256 of a file, cached in this process by (resolved path, size, mtime).

    Raises :class:`StudioError` naming the file when it cannot be read."""
    from studio.io.files import file_sha256

    p = Path(path)
    try:
        st = p.stat()
        key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    except OSError:
        return file_sha256(p)  # raises the studio's message for a missing/unreadable file
    with _HASH_LOCK:
        hit = _HASHES.get(key)
    if hit is None:
        hit = file_sha256(p)
        with _HASH_LOCK:
            _HASHES[key] = hit
    return hit


def job_fingerprint(job: Job, hashes: Mapping[str, str | None]) -> str:
    """SHA-256 (hex) of what determines a job's output: kind, parameters, the input
    files' hashes and the output's file name (not its folder: a moved folder resumes)."""
    blob = json.dumps(
        {
            "kind": job.kind,
            "params": job.params,
            "inputs": dict(sorted(hashes.items())),
            "output": Path(job.output).name,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


def read_stamp(record: str | Path) -> dict | None:
    """The batch stamp of a record file, or None (no record, no stamp, unreadable)."""
    try:
        d = json.loads(Path(record).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    s = d.get(STAMP_KEY) if isinstance(d, dict) else None
    return s if isinstance(s, dict) else None


def _write_stamp(record: Path, stamp: dict) -> None:
    from studio.io.atomic import write_json_atomic

    d = json.loads(record.read_text(encoding="utf-8"))
    d[STAMP_KEY] = stamp
    write_json_atomic(record, d)


# ---------------------------------------------------------------------------- worker side

_MODELS: dict[tuple[str, str], Any] = {}
_MODEL_LOCK = threading.Lock()
_MODEL_LOADS = 0


def cached_model(path: str | Path, sha256: str | None = None):
    """The model file at ``path``, loaded once per process and cached by (path, sha256):
    a changed file is loaded again. ``sha256`` defaults to :func:`file_hash`."""
    global _MODEL_LOADS
    from studio.io.model_file import load_model

    p = str(Path(path).resolve())
    key = (p, sha256 or file_hash(p))
    with _MODEL_LOCK:
        model = _MODELS.get(key)
        if model is None:
            model = load_model(p)
            _MODEL_LOADS += 1
            # keep one version per path: a re-built model replaces the old one
            for k in [k for k in _MODELS if k[0] == p]:
                del _MODELS[k]
            _MODELS[key] = model
    return model


def model_loads() -> int:
    """How many model files this process has loaded (the cache's misses)."""
    return _MODEL_LOADS


def worker_name() -> str:
    """``host/worker`` of the Dask worker running this code, or ``host/pid`` outside one."""
    host = socket.gethostname()
    try:
        from distributed import get_worker

        w = get_worker()
        return f"{host}/{w.name}"
    except (ImportError, ValueError):
        return f"{host}/pid{os.getpid()}"


def _event_poller(event_name: str | None) -> Callable[[], bool] | None:
    """A cancel callback that checks a Dask ``Event`` at most twice a second."""
    if not event_name:
        return None
    try:
        from distributed import Event, get_worker

        get_worker()
    except (ImportError, ValueError):
        return None
    ev = Event(event_name)
    state = {"t": 0.0, "set": False}

    def cancel() -> bool:
        now = time.monotonic()
        if not state["set"] and now - state["t"] >= 0.5:
            state["t"] = now
            try:
                state["set"] = bool(ev.is_set())
            except Exception:  # noqa: BLE001 - scheduler gone: the batch is over anyway
                state["set"] = True
        return state["set"]

    return cancel


def _runner(name: str) -> Runner:
    mod, _, fn = name.partition(":")
    return getattr(importlib.import_module(mod), fn)


def _stat(path: str | Path) -> dict[str, int] | None:
    try:
        st = Path(path).stat()
    except OSError:
        return None
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _quick_hashes(job: Job, stamp: Mapping[str, Any]) -> dict[str, str | None]:
    """The inputs' hashes, taken from ``stamp`` for every file whose size and modification
    time are still the stamped ones (no reading), hashed for the others."""
    old = stamp.get("inputs") or {}
    stats = stamp.get("stats") or {}
    out: dict[str, str | None] = {}
    for role, p in job.inputs.items():
        if p is None:
            out[role] = None
        elif stats.get(role) is not None and stats[role] == _stat(p) and old.get(role):
            out[role] = old[role]
        else:
            out[role] = file_hash(p)
    return out


def execute(
    job: Job | Mapping[str, Any],
    force: bool = False,
    cancel_event: str | None = None,
    cancel: Callable[[], bool] | None = None,
    quick: bool = False,
) -> dict:
    """Run one job (or skip it when its stamped output is current); never raises for the
    job's own errors. Returns the job's manifest entry: ``status`` ("ok", "skipped",
    "failed", "cancelled"), ``error``, ``seconds`` (wall time), ``cpu_seconds`` (the
    process's CPU time meanwhile), ``worker``, ``output_sha256``, ``job_sha256`` (the
    fingerprint) and the runner's extra fields.

    ``cancel_event`` names a Dask ``Event`` that cancels the job when set (polled by the
    runner through the pipeline's own cancel callback); ``cancel`` is a plain callback
    (serial runs). ``quick`` trusts an input or output file whose size and modification
    time are those the stamp recorded instead of hashing it again (a resume without
    re-reading the videos; a file changed with both kept is missed).
    """
    job = job if isinstance(job, Job) else Job.from_dict(job)
    t0 = time.perf_counter()
    c0 = time.process_time()
    entry: dict[str, Any] = {
        "worker": worker_name(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    cancel = cancel or _event_poller(cancel_event)
    try:
        out, rec = Path(job.output), Path(job.record)
        stamp = None if force else read_stamp(rec)
        if quick and stamp is not None:
            hashes = _quick_hashes(job, stamp)
        else:
            hashes = {r: (None if p is None else file_hash(p)) for r, p in job.inputs.items()}
        fp = job_fingerprint(job, hashes)
        entry["job_sha256"] = fp
        if stamp is not None and stamp.get("job") == fp and out.is_file():
            same = quick and stamp.get("output_stat") == _stat(out)
            if same or file_hash(out) == stamp.get("output_sha256"):
                entry.update(status="skipped", output_sha256=stamp["output_sha256"])
                return _finish(entry, t0, c0)
        if cancel is not None and cancel():
            raise Cancelled()
        extra = dict(_runner(job.runner)(job, hashes, cancel) or {})
        sha = file_hash(out)
        if extra.get("status", "ok") != "ok":  # e.g. a partial track: written, not stamped
            entry.update(extra, output_sha256=sha)
            return _finish(entry, t0, c0)
        _write_stamp(
            rec,
            {
                "job": fp,
                "kind": job.kind,
                "inputs": hashes,
                "stats": {r: (None if p is None else _stat(p)) for r, p in job.inputs.items()},
                "output_sha256": sha,
                "output_stat": _stat(out),
                "worker": entry["worker"],
            },
        )
        entry.update(extra)
        entry.setdefault("status", "ok")
        entry["output_sha256"] = sha
    except Cancelled:
        entry.update(status="cancelled")
    except StudioError as e:
        entry.update(status="failed", error=str(e))
    except Exception as e:  # noqa: BLE001 - one job's failure must not stop the batch
        entry.update(status="failed", error=f"{type(e).__name__}: {e}")
    return _finish(entry, t0, c0)


def _finish(entry: dict, t0: float, c0: float) -> dict:
    entry["seconds"] = round(time.perf_counter() - t0, 3)
    # CPU time of the whole process while the job ran (its threads, and in a Dask worker
    # the worker's own few): the cost of a job whatever else loads the machine
    entry["cpu_seconds"] = round(time.process_time() - c0, 3)
    entry["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return entry
