"""``studio export-set``: a condition matrix of stimuli, on all cores or a cluster (Dask).

    studio export-set SET.json [--workers N | --scheduler ADDRESS | --cluster slurm]
        [--renderer gl|cpu] [--force]

Thin over :func:`studio.pipeline.export.export_set`; registered in :mod:`studio.cli.main`
through :func:`register`. Every condition is one job on the batch engine
(:mod:`studio.pipeline.batch`); the manifest ``<output_dir>/<set>.manifest.json`` lists
each with its status, time, worker and the stimulus's SHA-256. A second run skips the
stimuli that are current and makes only the missing or changed ones; a condition that
fails is reported and does not stop the others. Exit status 1 when any condition failed.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from studio.cli._batch import add_engine_arguments, engine_from_args, print_job_script, report


def add_export_set_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``studio export-set``."""
    p.add_argument("set", type=Path, help="the export set (JSON: inputs and conditions)")
    p.add_argument("--renderer", choices=("gl", "cpu"), help="override the set's renderer")
    add_engine_arguments(p)


def run_export_set(args: argparse.Namespace) -> int:
    """Run ``studio export-set``; returns 0 when every condition was made (or current),
    else 1."""
    from studio.cli.progress import ProgressLine
    from studio.pipeline.export import export_set, iter_manifest

    engine = engine_from_args(args)
    if args.print_job_script:
        return print_job_script(engine)
    bar = ProgressLine("conditions")
    bar.enabled = bar.enabled and not args.quiet
    try:
        manifest = export_set(
            args.set,
            progress=bar,
            renderer=args.renderer,
            engine=engine,
            force=args.force,
            quick=args.quick,
        )
    finally:
        bar.close()
    entries = list(iter_manifest(manifest))
    return report(entries, "conditions", manifest, args.quiet)


def register(subparsers: Any) -> None:
    """Add ``export-set`` to a ``studio`` argparse subparsers object."""
    p = subparsers.add_parser(
        "export-set",
        help="export a condition matrix of stimuli (all cores, a Dask cluster or Slurm)",
        description=__doc__.split("\n\n", 1)[0],
        epilog=__doc__.split("\n\n", 2)[2],
    )
    add_export_set_arguments(p)
    p.set_defaults(func=run_export_set)
