"""Command-line options shared by the batch subcommands (``track-set``, ``export-set``):
where the jobs run (``--workers``, ``--scheduler``, ``--cluster slurm`` and its options),
``--force``, and the summary printed at the end. Not a subcommand itself."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def _count(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {s!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more: {v}")
    return v


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers``, ``--scheduler``, ``--cluster`` and the ``--slurm-*`` options."""
    g = p.add_argument_group(
        "where the jobs run (Dask; see docs/batch.md)",
        "Every worker must see the inputs and the output folder at the same paths.",
    )
    g.add_argument(
        "--workers",
        type=_count,
        metavar="N",
        help="local worker processes (default: the cores; 0: one after another in this "
        "process, without Dask)",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="use a running Dask cluster, e.g. tcp://10.0.0.5:8786",
    )
    g.add_argument(
        "--cluster",
        choices=("local", "slurm"),
        help="local (the default) or slurm: submit Slurm jobs that run Dask workers "
        "(dask-jobqueue)",
    )
    s = p.add_argument_group("Slurm (with --cluster slurm)")
    s.add_argument("--slurm-jobs", type=_count, default=1, metavar="N", help="Slurm jobs (1)")
    s.add_argument(
        "--slurm-cores", type=_count, default=8, metavar="C", help="cores per Slurm job (8)"
    )
    s.add_argument(
        "--slurm-processes",
        type=_count,
        metavar="P",
        help="worker processes per Slurm job (default: one per core)",
    )
    s.add_argument("--slurm-memory", default="16GB", metavar="MEM", help="per job (16GB)")
    s.add_argument(
        "--slurm-walltime", default="04:00:00", metavar="HH:MM:SS", help="per job (04:00:00)"
    )
    s.add_argument("--slurm-queue", metavar="PARTITION", help="partition (-p)")
    s.add_argument("--slurm-account", metavar="ACCOUNT", help="account to charge (-A)")
    s.add_argument(
        "--slurm-extra",
        action="append",
        default=[],
        metavar="OPTION",
        help="an extra #SBATCH option, e.g. --slurm-extra=--constraint=avx2 (repeatable)",
    )
    s.add_argument(
        "--slurm-prologue",
        action="append",
        default=[],
        metavar="LINE",
        help="a shell line run before each worker starts, e.g. 'module load ffmpeg' (repeatable)",
    )
    s.add_argument("--slurm-python", metavar="PATH", help="the workers' Python (default: this)")
    s.add_argument("--slurm-local-dir", metavar="DIR", help="node-local scratch for Dask")
    s.add_argument("--slurm-log-dir", metavar="DIR", help="where Slurm writes job output")
    s.add_argument("--slurm-interface", metavar="IF", help="network interface, e.g. ib0")
    s.add_argument(
        "--print-job-script",
        action="store_true",
        help="print the Slurm job script --cluster slurm would submit, and exit",
    )
    p.add_argument(
        "--force", action="store_true", help="redo jobs whose outputs are already current"
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="resume without re-reading: trust files whose size and modification time are "
        "unchanged since they were used (a file changed with both kept is missed)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")


def engine_from_args(args: argparse.Namespace):
    """The :class:`studio.pipeline.batch.EngineOptions` of the parsed options."""
    from studio.pipeline.batch import EngineOptions, SlurmOptions

    slurm = SlurmOptions(
        jobs=max(1, args.slurm_jobs),
        cores=max(1, args.slurm_cores),
        processes=args.slurm_processes or None,
        memory=args.slurm_memory,
        walltime=args.slurm_walltime,
        queue=args.slurm_queue,
        account=args.slurm_account,
        job_extra=tuple(args.slurm_extra),
        prologue=tuple(args.slurm_prologue),
        python=args.slurm_python,
        local_directory=args.slurm_local_dir,
        log_directory=args.slurm_log_dir,
        interface=args.slurm_interface,
    )
    cluster = None if args.cluster == "local" else args.cluster
    return EngineOptions(
        workers=args.workers, scheduler=args.scheduler, cluster=cluster, slurm=slurm
    )


def print_job_script(engine) -> int:
    """``--print-job-script``: the Slurm script, without submitting it."""
    from studio.pipeline.batch import make_slurm_cluster

    cluster = make_slurm_cluster(engine.slurm, scale=False)
    try:
        print(cluster.job_script())
    finally:
        cluster.close()
    return 0


def report(entries: list[dict], what: str, manifest: Any, quiet: bool) -> int:
    """Print the summary (and one line per failed job to stderr); 0 when no job failed."""
    counts: dict[str, int] = {}
    for e in entries:
        counts[e.get("status", "?")] = counts.get(e.get("status", "?"), 0) + 1
    bad = [e for e in entries if e.get("status") not in ("ok", "skipped")]
    if not quiet:
        parts = [f"{counts.get('ok', 0)} made"]
        if counts.get("skipped"):
            parts.append(f"{counts['skipped']} already current (skipped)")
        if bad:
            parts.append(f"{len(bad)} failed")
        print(f"{len(entries)} {what}: {', '.join(parts)}; manifest {manifest}")
    for e in bad:
        msg = e.get("error") or e.get("status")
        print(f"studio: error: {e.get('key')}: {msg}", file=sys.stderr)
    return 1 if bad else 0
