"""``studio fit``: fit a model to images, each from a starting shape.

    studio fit -m MODEL IN_DIR -o OUT_DIR

Every image in IN_DIR with ``<stem>.pts`` beside it is fitted from those points; the fitted
landmarks go to ``OUT_DIR/<stem>.pts`` and a summary to ``OUT_DIR/fits.csv`` (``stem,
iterations, converged, residual, ms``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "fit",
        help="fit a model to images from starting shapes",
        description=__doc__.split("\n\n", 1)[0],
    )
    p.add_argument("-m", "--model", type=Path, required=True, help="the model file")
    p.add_argument("in_dir", type=Path, metavar="IN_DIR", help="images with <stem>.pts")
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        metavar="OUT_DIR",
        help="folder for the fitted <stem>.pts and fits.csv",
    )
    p.add_argument("--iterations", type=_positive, default=30, help="iterations per level (30)")
    return p


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {v}")
    return v


def run(args: argparse.Namespace) -> int:
    from studio.cli.build import labelled_images, read_image
    from studio.cli.progress import ProgressLine
    from studio.core.fitter import ProjectOutFitter
    from studio.errors import LandmarkFileError
    from studio.io.atomic import write_text_atomic
    from studio.io.landmarks import write_landmarks
    from studio.io.model_file import load_model

    model = load_model(args.model)
    if not args.in_dir.is_dir():
        raise LandmarkFileError("no such folder", args.in_dir)
    stems, paths, starts = labelled_images(args.in_dir, model.template)
    if not stems:
        raise LandmarkFileError("no images with a <stem>.pts starting shape", args.in_dir)
    fitter = ProjectOutFitter(model, n_iterations=args.iterations)
    out = args.output
    if out.exists() and not out.is_dir():
        raise LandmarkFileError("is a file, not a folder for the fitted landmarks", out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        from studio.io.atomic import write_error

        raise write_error(out, e) from None
    rows = ["stem,iterations,converged,residual,ms"]
    bar = ProgressLine("fitting", "images")
    n_conv = 0
    try:
        for i, (stem, path, start) in enumerate(zip(stems, paths, starts)):
            image = read_image(path)
            t0 = time.perf_counter()
            r = fitter.fit(image, start)
            ms = 1e3 * (time.perf_counter() - t0)
            write_landmarks(out / f"{stem}.pts", r.points, model.template)
            rows.append(f"{stem},{r.iterations},{int(r.converged)},{r.residual:.6f},{ms:.2f}")
            n_conv += r.converged
            bar(i + 1, len(stems))
    finally:
        bar.close()
    write_text_atomic(out / "fits.csv", "\n".join(rows) + "\n")
    print(f"fitted {len(stems)} images ({n_conv} converged) -> {out}")
    return 0
