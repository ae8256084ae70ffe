"""``studio track-set``: track many videos at once, on all cores or a cluster (Dask).

    studio track-set VIDEO_OR_FOLDER... -m MODEL -o OUT_DIR [--workers N]
    studio track-set --manifest FILE.csv -o OUT_DIR [--scheduler ADDRESS | --cluster slurm]

Writes ``OUT_DIR/<video stem>.csv`` per video, exactly as ``studio track VIDEO -m MODEL
-o OUT_DIR/<stem>.csv`` would (with its ``.csv.json`` sidecar), and
``OUT_DIR/track-set.manifest.json`` (every video: status, time, worker, the CSV's SHA-256).
``--manifest`` takes a CSV with the columns ``video,model[,init]`` (one person's model per
video; ``init``: landmarks of the face in the first frame) instead of ``-m``. A second run
skips the videos whose CSV is current (same video, model and starting landmarks) and
redoes only the missing or changed ones; a video that fails (damaged, no such file) is
reported and does not stop the others. Exit status 1 when any video failed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from studio.cli._batch import add_engine_arguments, engine_from_args, print_job_script, report


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "track-set",
        help="track many videos (all cores, a Dask cluster or Slurm)",
        description=__doc__.split("\n\n", 1)[0],
        epilog=__doc__.split("\n\n", 2)[2],
    )
    p.add_argument(
        "videos", type=Path, nargs="*", metavar="VIDEO_OR_FOLDER", help="videos or folders"
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("-m", "--model", type=Path, help="the model file, for every video")
    src.add_argument(
        "--manifest", type=Path, metavar="FILE.csv", help="CSV with columns video,model[,init]"
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="OUT_DIR")
    p.add_argument(
        "--detector",
        default="auto",
        choices=("auto", "haar", "dlib", "model"),
        help="face detector for the first and lost frames (default auto)",
    )
    add_engine_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from studio.cli.progress import ProgressLine
    from studio.pipeline.batch.track_set import track_set

    engine = engine_from_args(args)
    if args.print_job_script:
        return print_job_script(engine)
    bar = ProgressLine("videos tracked")
    bar.enabled = bar.enabled and not args.quiet
    try:
        result = track_set(
            args.output,
            args.videos,
            args.model,
            manifest_csv=args.manifest,
            detector=args.detector,
            engine=engine,
            progress=bar,
            force=args.force,
            quick=args.quick,
        )
    finally:
        bar.close()
    return report(result.entries, "videos", result.manifest_path, args.quiet)
