"""``studio track``: track a face through a video into a CSV.

    studio track VIDEO -m MODEL [--init PTS] -o TRACK.csv [--detector auto|haar|dlib|model]

The first frame starts from ``--init`` (landmarks of the face in the first frame) or the
face detector; lost frames are re-detected. Writes an OpenFace-style CSV, one row per frame
(see :mod:`studio.pipeline.track`), and its metadata beside it (``TRACK.csv.json``).
The frames tracked are the frames that decode: a video whose header promises more frames
than it holds is tracked to its last frame, with a note (also in the metadata,
``video_note``). Exit status 1 (after writing the partial track) when the video is damaged
(a frame cannot be decoded, or the file is cut off); 2 for bad input; 1 when the CSV cannot
be written, and then the previous CSV is unchanged.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "track", help="track a face through a video", description=__doc__.split("\n\n", 1)[0]
    )
    p.add_argument("video", type=Path, metavar="VIDEO")
    p.add_argument("-m", "--model", type=Path, required=True, help="the model file")
    p.add_argument(
        "--init", type=Path, metavar="PTS", help="landmarks of the face in the first frame"
    )
    p.add_argument("-o", "--output", type=Path, required=True, metavar="TRACK.csv")
    p.add_argument(
        "--detector",
        default="auto",
        choices=("auto", "haar", "dlib", "model"),
        help="face detector for the first and lost frames (default auto)",
    )
    p.add_argument(
        "--fitter",
        default="adaptive",
        choices=("adaptive", "paper"),
        help="adaptive (default): each fit level linearised about the appearance of its "
        "start, and a second start from the training frame nearest in appearance (every "
        "labelled frame of the shared clips within 1.5%% of the eye distance); paper: "
        "Matthews & Baker's project-out fitter as published (about the mean appearance, "
        "one start; 2-3 times faster)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    from studio.cli.progress import ProgressLine
    from studio.io.landmarks import read_landmarks
    from studio.io.model_file import load_model
    from studio.pipeline.track import track_video_to_csv

    model = load_model(args.model)
    init = None if args.init is None else read_landmarks(args.init, model.template)
    bar = ProgressLine("tracking", "frames")
    try:
        # rows go to a temporary file as they are fitted (constant memory), which replaces
        # the output at the end: a failed or interrupted run leaves the previous file
        run = track_video_to_csv(
            args.video,
            model,
            args.output,
            init_points=init,
            progress=bar,
            detector=args.detector,
            fitter=args.fitter,
        )
    finally:
        bar.close()
    n, ok = run.n_frames, run.n_success
    fps = run.meta.get("fps_end_to_end")
    print(f"tracked {n} frames ({ok} found, {n - ok} lost) at {fps} frames/s -> {args.output}")
    note = run.meta.get("video_note")
    if note:
        print(f"studio: note: {args.video}: {note}", file=sys.stderr)
    if run.truncated:
        print(
            f"studio: warning: {args.video}: {run.meta.get('problem')}; the track is partial",
            file=sys.stderr,
        )
        return 1
    return 0
