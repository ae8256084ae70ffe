"""Automatic 68-point landmarks with dlib's shape predictor, as a start to correct by hand.

The predictor (``shape_predictor_68_face_landmarks.dat``, Kazemi & Sullivan 2014, shipped by
the ``face-recognition-models`` package) places the 68 iBUG points in the iBUG order the
studio's ``ibug68`` template uses. It is optional: install ``stimulus-studio[autolandmark]``.

.. note:: LICENCE_NOTE -- the predictor was trained on the iBUG 300-W data set, whose
   licence permits non-commercial research use only. Any stimuli labelled with its help
   inherit that restriction; the UI says so where it offers the predictor.

The model file is located without importing ``face_recognition_models`` (its ``__init__``
needs ``pkg_resources``): ``importlib.util.find_spec`` gives the package folder and the file
is under ``models/``.

References
----------
V. Kazemi and J. Sullivan (2014). One millisecond face alignment with an ensemble of
regression trees. CVPR. C. Sagonas et al. (2016). 300 Faces In-The-Wild Challenge:
database and results. Image and Vision Computing 47.
"""

from __future__ import annotations

import functools
import importlib.util
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "LICENCE_NOTE",
    "N_POINTS",
    "available",
    "detect_landmarks",
    "landmark_frames",
    "predictor_path",
    "suits_template",
]

N_POINTS = 68
PREDICTOR_FILE = "shape_predictor_68_face_landmarks.dat"
LICENCE_NOTE = (
    "The 68-point predictor was trained on the iBUG 300-W data set, which is licensed for "
    "non-commercial research use only."
)


def predictor_path() -> Path | None:
    """The predictor file of the installed ``face-recognition-models``, or None."""
    try:
        spec = importlib.util.find_spec("face_recognition_models")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    p = Path(list(spec.submodule_search_locations)[0]) / "models" / PREDICTOR_FILE
    return p if p.is_file() else None


@functools.lru_cache(maxsize=1)
def _dlib_ok() -> bool:
    return importlib.util.find_spec("dlib") is not None


def available() -> bool:
    """True when dlib and the predictor file are installed."""
    return _dlib_ok() and predictor_path() is not None


def suits_template(template) -> bool:
    """Whether the predictor's points are the template's: 68 points of the iBUG order."""
    return template.n_points == N_POINTS and template.name.lower().startswith("ibug")


@functools.lru_cache(maxsize=1)
def _predictor():
    import dlib

    path = predictor_path()
    if path is None:
        raise RuntimeError(
            "the 68-point predictor is not installed (pip install stimulus-studio[autolandmark])"
        )
    return dlib.shape_predictor(str(path))


def detect_landmarks(
    rgb: np.ndarray, boxes: Sequence[Sequence[float]] | None = None, min_size: float = 40.0
) -> list[np.ndarray]:
    """68 landmarks of each face in an image.

    Parameters
    ----------
    rgb : (h, w, 3) uint8 RGB (or (h, w) grey uint8)
    boxes : (x, y, width, height) face boxes to use instead of detecting faces
    min_size : smallest face width (pixels) the detector looks for

    Returns
    -------
    list of (68, 2) float64, x then y, 0-based pixels; largest face first (empty when no
    face is found)
    """
    import dlib

    img = np.ascontiguousarray(rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"detect_landmarks needs a uint8 image, got {img.dtype}")
    if boxes is None:
        from studio.core.detect import detect_faces

        boxes = detect_faces(img, method="dlib", min_size=min_size)
    predictor = _predictor()
    out = []
    for x, y, w, h in np.asarray(boxes, np.float64).reshape(-1, 4):
        rect = dlib.rectangle(int(round(x)), int(round(y)), int(round(x + w)), int(round(y + h)))
        shape = predictor(img, rect)
        pts = np.array([[shape.part(i).x, shape.part(i).y] for i in range(shape.num_parts)], float)
        out.append(pts)
    return out


def landmark_frames(
    reader, frames: Iterable[int]
) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """Read each of ``frames`` from ``reader`` and place the 68 points on its largest face.

    The one loop both the Labelling panel's batch and ``studio label`` run; the caller
    checks its cancel flag and reports progress between the items.

    Parameters
    ----------
    reader : a :class:`studio.io.video.VideoReader` (anything with ``read(frame) -> rgb``)
    frames : frame indices, in the order to read them

    Yields
    ------
    (frame, rgb, points) : the frame index (int), its (h, w, 3) uint8 RGB image and the
    (68, 2) float64 points of its largest face, or None when no face was found
    """
    for f in frames:
        rgb = reader.read(int(f))
        faces = detect_landmarks(rgb)
        yield int(f), rgb, (faces[0] if faces else None)
