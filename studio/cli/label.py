"""``studio label``: a training folder from a video, without the window.

    studio label VIDEO -o TRAIN_DIR [--frames 20] [--no-landmarks]

Picks ``--frames`` diverse frames of the video (the window's *Suggest frames*: k-means over
the look of the face region) and places the 68 iBUG points on each with the automatic
landmarker (the window's *Auto-landmark*), writing ``TRAIN_DIR/<stem>_<frame>.png`` and
``<stem>_<frame>.pts`` beside it, plus ``label.json`` (which frames, which had no face).
Build a model from the folder directly (``studio build TRAIN_DIR -o MODEL``) or review and
correct the points in the window first (recommended: the landmarker is a start, not ground
truth): import the video, then the folder with Import Landmarks. A frame where no face
was found is written without ``.pts``.

Licence: the 68-point predictor (dlib, trained on the iBUG 300-W data set) is licensed for
NON-COMMERCIAL research use only; landmarks made with it, and models and stimuli made from
them, inherit that restriction. ``--no-landmarks`` writes the frames alone, for labelling
by hand. Needs ``pip install 'stimulus-studio[autolandmark]'``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "label",
        help="diverse frames of a video, auto-landmarked, into a training folder "
        "(predictor: non-commercial use only)",
        description=__doc__.split("\n\n", 1)[0],
        epilog=__doc__.split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("video", type=Path, metavar="VIDEO")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="TRAIN_DIR")
    p.add_argument(
        "--frames", type=int, default=20, metavar="N", help="frames to pick (default 20)"
    )
    p.add_argument(
        "--method",
        choices=("kmeans", "farthest"),
        default="kmeans",
        help="kmeans: representative frames (default); farthest: the extremes first",
    )
    p.add_argument(
        "--whole-frame",
        action="store_true",
        help="compare whole frames, not only the face region, when picking",
    )
    p.add_argument(
        "--no-landmarks",
        action="store_true",
        help="write the picked frames only (no predictor; label them in the window)",
    )
    p.add_argument("-q", "--quiet", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    import sys

    from studio.cli.progress import ProgressLine
    from studio.pipeline.autolandmark import LICENCE_NOTE
    from studio.pipeline.batch.label import label_video

    bar = ProgressLine("labelling")
    bar.enabled = bar.enabled and not args.quiet
    try:
        res = label_video(
            args.video,
            args.output,
            args.frames,
            landmarks=not args.no_landmarks,
            method=args.method,
            find_face=not args.whole_frame,
            progress=bar,
        )
    finally:
        bar.close()
    if not args.quiet:
        what = f"{len(res.labelled)} with landmarks" if not args.no_landmarks else "no landmarks"
        print(f"{len(res.frames)} frames ({what}) -> {res.out_dir}")
        if not args.no_landmarks:
            print(f"note: {LICENCE_NOTE} Review the points before building (studio window).")
    if res.no_face:
        print(
            f"studio: warning: no face found in frames {res.no_face}; their images are "
            f"written without landmarks",
            file=sys.stderr,
        )
    return 0
