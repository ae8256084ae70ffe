"""The manifest of a batch: every job with its status, time, worker and output hash.

One JSON file (atomic rewrites while the batch runs)::

    {"format": "studio-batch-manifest", "version": 1, "studio_version": "...",
     "created": "...", "engine": "dask local", "workers": 2, "seconds": 12.3,
     "finished": true, "counts": {"ok": 38, "skipped": 1, "failed": 1},
     "jobs": [{"key": "actor01", "kind": "track", "output": ".../actor01.csv",
               "record": ".../actor01.csv.json", "inputs": {"video": "...", "model": "..."},
               "status": "ok", "error": null, "seconds": 3.2,
               "worker": "node17/SLURMCluster-3-1", "started": "...", "finished": "...",
               "output_sha256": "...", "job_sha256": "...", ...}, ...]}

``status`` is "ok" (made by this run), "skipped" (already current: output and its record
match the inputs' hashes), "failed" (``error`` says why, naming the file), "cancelled",
"pending" (a run still going, or one that was killed) or "not run". Export sets write the
same entries under ``"conditions"`` with ``"format": "studio-export-manifest"``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from studio.io.atomic import write_json_atomic

from .jobs import BatchError

__all__ = ["BATCH_MANIFEST_FORMAT", "MANIFEST_VERSION", "read_manifest", "write_manifest"]

BATCH_MANIFEST_FORMAT = "studio-batch-manifest"
MANIFEST_VERSION = 1


def write_manifest(
    path: str | Path,
    fmt: str,
    header: Mapping[str, Any],
    entries_key: str,
    entries: Sequence[Mapping[str, Any]],
) -> Path:
    """Write a manifest atomically; returns its path."""
    d = {"format": fmt, "version": MANIFEST_VERSION, **dict(header)}
    d[entries_key] = [dict(e) for e in entries]
    write_json_atomic(path, d)
    return Path(path)


def read_manifest(path: str | Path, entries_key: str = "jobs") -> tuple[dict, list[dict]]:
    """A manifest's header and its entries.

    Raises
    ------
    BatchError
        No such file, not JSON, not a manifest, or no entry list.
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BatchError("no such manifest", p) from None
    except (OSError, UnicodeDecodeError) as e:
        raise BatchError(f"cannot read the manifest ({e})", p) from None
    except json.JSONDecodeError as e:
        raise BatchError(f"not valid JSON: {e.msg}", p, e.lineno) from None
    if not isinstance(d, dict) or not str(d.get("format", "")).endswith("-manifest"):
        raise BatchError("not a batch manifest", p)
    entries = d.get(entries_key)
    if not isinstance(entries, list):
        raise BatchError(f"the manifest has no {entries_key!r} list", p)
    head = {k: v for k, v in d.items() if k != entries_key}
    return head, entries


def iter_entries(path: str | Path, entries_key: str = "jobs") -> Iterator[dict]:
    """The entries of a manifest (see :func:`read_manifest`)."""
    yield from read_manifest(path, entries_key)[1]
