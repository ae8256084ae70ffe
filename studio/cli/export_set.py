"""``studio export-set``: a condition matrix of stimuli from the command line.

Thin over :func:`studio.pipeline.export.export_set`; registered in :mod:`studio.cli.main`
through :func:`register`::

    studio export-set conditions.json [--workers 2] [--renderer gl|cpu]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_export_set_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``studio export-set``."""
    p.add_argument("set", type=Path, help="the export set (JSON: inputs and conditions)")
    p.add_argument("--workers", type=int, default=2, help="processes (2)")
    p.add_argument("--renderer", choices=("gl", "cpu"), help="override the set's renderer")
    p.add_argument("-q", "--quiet", action="store_true")


def run_export_set(args: argparse.Namespace) -> int:
    """Run ``studio export-set``; returns 0 when every condition was made, else 1."""
    from studio.cli.progress import ProgressLine
    from studio.pipeline.export import export_set, iter_manifest

    bar = ProgressLine("conditions")
    bar.enabled = bar.enabled and not args.quiet
    try:
        manifest = export_set(args.set, workers=args.workers, progress=bar, renderer=args.renderer)
    finally:
        bar.close()
    entries = list(iter_manifest(manifest))
    bad = [e for e in entries if e.get("status") != "ok"]
    if not args.quiet:
        print(f"{len(entries) - len(bad)} of {len(entries)} conditions made; manifest {manifest}")
    for e in bad:
        print(
            f"condition {e['index']} {e['factors']}: {e.get('error', e.get('status'))}",
            file=sys.stderr,
        )
    return 1 if bad else 0


def register(subparsers: Any) -> None:
    """Add ``export-set`` to a ``studio`` argparse subparsers object."""
    p = subparsers.add_parser(
        "export-set",
        help="export a condition matrix of stimuli",
        description=run_export_set.__doc__,
    )
    add_export_set_arguments(p)
    p.set_defaults(func=run_export_set)
