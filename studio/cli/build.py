"""``studio build``: build a person-specific model from a folder of labelled images.

    studio build TRAIN_DIR -o MODEL [--template NAME|PATH] [--shape-variance 0.98]
        [--appearance-variance 0.95] [--base-size 128] [--segments] [--person NAME]
        [--no-fill-patches]

Every image (.png, .jpg, .jpeg, .bmp) in TRAIN_DIR with a landmark file ``<stem>.pts``
beside it is a training frame. The template: ``--template`` (a shipped name or a template
JSON file); otherwise iBUG-68 for 68 points, or for any other point count a Delaunay mesh of
the Procrustes mean inside its convex hull. The model is written to exactly MODEL.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from studio.core.defaults import DEFAULT_SHAPE_VARIANCE


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "build",
        help="build a model from labelled images",
        description=__doc__.split("\n\n", 1)[0],
    )
    p.add_argument("train_dir", type=Path, metavar="TRAIN_DIR", help="images with <stem>.pts")
    p.add_argument(
        "-o", "--output", type=Path, required=True, metavar="MODEL", help="the model file to write"
    )
    p.add_argument(
        "--template",
        metavar="NAME|PATH",
        help="landmark template (default: ibug68 for 68 points, else Delaunay)",
    )
    p.add_argument(
        "--shape-variance",
        type=_fraction,
        default=DEFAULT_SHAPE_VARIANCE,
        help=f"fraction of shape variance kept (default {DEFAULT_SHAPE_VARIANCE})",
    )
    p.add_argument(
        "--appearance-variance",
        type=_fraction,
        default=0.95,
        help="fraction of appearance variance kept (default 0.95)",
    )
    p.add_argument(
        "--base-size",
        type=float,
        default=128.0,
        help="face size of the model's render frame in pixels (default 128)",
    )
    p.add_argument(
        "--segments",
        action="store_true",
        help="one appearance model per template segment (skin, eyes, nose, mouth)",
    )
    p.add_argument("--person", default="", help="the person's name, stored in the model")
    p.add_argument(
        "--no-fill-patches",
        dest="fill_patches",
        action="store_false",
        help="leave out the labelled frames' own eye and inner-mouth pixels (the fill "
        "patches). Lost: where the video render opens an eye wider than the frame's (a "
        "blink at a shape gain below 1, a copy onto this person) it shows the model's "
        "soft, blurred eye instead of a labelled frame's. The model file is smaller: "
        "the patches are 0.4-1.9 MB of the shared clips' ~5 MB models, the more the "
        "larger the labelled faces",
    )
    return p


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 < v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1], got {v}")
    return v


def choose_template(name_or_path: str | None, shapes: list[np.ndarray]):
    """The template for a build (see the module docstring)."""
    from studio.core.template import delaunay_template, load_template
    from studio.errors import TemplateError

    if name_or_path:
        return load_template(name_or_path)
    n = len(shapes[0])
    if n == 68:
        try:
            return load_template("ibug68")
        except TemplateError:  # not shipped in this installation
            from studio.core.synthetic import face_template

            return face_template()
    import cv2

    from studio.core.shape import procrustes_align

    _, mean = procrustes_align(np.stack(shapes))
    hull = cv2.convexHull(mean.astype(np.float32), returnPoints=False).reshape(-1)
    return delaunay_template(mean, name=f"delaunay{n}", outline=hull)


def read_image(path: Path) -> np.ndarray:
    """An image file as (h, w, 3) uint8 RGB."""
    import cv2

    from studio.core.builder import BuildError

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise BuildError("cannot read this image", path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def labelled_images(folder: Path, template=None) -> tuple[list[str], list[Path], list[np.ndarray]]:
    """Stems, image paths and landmarks of the labelled images in ``folder``."""
    from studio.io.landmarks import IMAGE_EXTENSIONS, read_landmark_folder

    marks = read_landmark_folder(folder, template, formats=(".pts",))
    images = {}
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and p.stem in marks:
            images.setdefault(p.stem, p)
    stems = [s for s in marks if s in images]
    return stems, [images[s] for s in stems], [marks[s] for s in stems]


def check_training_frame(image_path: Path, image: np.ndarray, points: np.ndarray) -> None:
    """A training frame's landmarks must span an area and lie (mostly) inside its image;
    else a :class:`~studio.core.builder.BuildError` naming the landmark file."""
    from studio.core.builder import BuildError

    pts_path = image_path.with_suffix(".pts")
    span = points.max(0) - points.min(0)
    if not np.all(span > 1.0):
        raise BuildError(
            f"its points span {span[0]:.3g} x {span[1]:.3g} pixels: they are all at one place "
            "or on one line",
            pts_path,
        )
    h, w = image.shape[:2]
    x, y = points[:, 0], points[:, 1]
    outside = (x < -0.5) | (y < -0.5) | (x > w - 0.5) | (y > h - 0.5)
    if outside.mean() > 0.25:
        raise BuildError(
            f"{int(outside.sum())} of its {len(points)} points lie outside the image "
            f"{image_path.name} ({w}x{h}); are they for another image, or 0-based?",
            pts_path,
        )


def run(args: argparse.Namespace) -> int:
    from studio.cli.progress import ProgressLine
    from studio.core.builder import BuildError, build_aam
    from studio.io.model_file import save_model

    folder = args.train_dir
    if not folder.is_dir():
        raise BuildError("no such folder", folder)
    stems, paths, shapes = labelled_images(folder)
    if not stems:
        raise BuildError("no labelled images (an image needs <stem>.pts beside it)", folder)
    if len(stems) < 2:
        raise BuildError(
            f"only one labelled image ({paths[0].name}); a model needs at least 2", folder
        )
    counts = {len(s) for s in shapes}
    if len(counts) > 1:  # (read_landmark_folder names the odd file first)
        raise BuildError(f"the landmark files have different point counts {sorted(counts)}", folder)
    template = choose_template(args.template, shapes)
    t0 = time.perf_counter()
    images = [read_image(p) for p in paths]
    for path, image, pts in zip(paths, images, shapes):
        check_training_frame(path, image, pts)
    bar = ProgressLine("building")
    try:
        with warnings.catch_warnings():
            # numerical warnings of degenerate data end in the BuildError below; a user sees
            # one line either way
            warnings.simplefilter("ignore", RuntimeWarning)
            model = build_aam(
                images,
                shapes,
                template,
                shape_variance=args.shape_variance,
                appearance_variance=args.appearance_variance,
                segmented=args.segments,
                base_size=args.base_size,
                person=args.person,
                names=[p.name for p in paths],
                fill_patches=args.fill_patches,
                progress=bar,
            )
    except (np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError) as e:
        raise BuildError(
            f"no model can be built from these landmarks ({type(e).__name__}: {e}); are "
            "the landmark files right?",
            folder,
        ) from None
    finally:
        bar.close()
    save_model(args.output, model)
    print(model.summary())
    print(f"built from {len(images)} images in {time.perf_counter() - t0:.2f} s -> {args.output}")
    sys.stdout.flush()
    return 0
