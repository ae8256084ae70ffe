"""Face detection for initialising a fit: OpenCV's Haar cascade, dlib's HOG detector, or a
search for the model's own mean appearance.

A detector returns boxes ``(x, y, width, height)`` in image pixels. A box says roughly where
and how big a face is; :func:`initial_shape_from_box` turns it into a starting shape by
placing the model's mean shape in it. Where a detector's box sits on the face differs
between detectors (dlib's box is tight round the eyes, brows and mouth; the Haar box is
larger and starts at the forehead), so the placement is calibrated per detector:

``BOX_CALIBRATION[method] = (centre_dx, centre_dy, size)``: the centroid of the iBUG-68
landmarks lies at ``box centre + (centre_dx, centre_dy) * box width`` and the shape's face
size (mean of its bounding-box width and height) is ``size * box width``.

The constants were measured with ``bench/calibrate_detector.py``: 68 landmarks from dlib's
iBUG-300W predictor against both detectors' boxes on every 5th frame of four talking-head
videos (268 boxes per detector; the interquartile ranges are given next to each constant;
the measured horizontal offsets, under 0.01 box widths, are set to 0 by symmetry). A model on
another template (not 68 iBUG points) has no calibration; its mean shape's bounding box is
centred in the box and scaled to ``DEFAULT_SIZE`` times the box width, a reasonable
placement for a box that frames the face.

The ``"model"`` method needs no calibration: it searches the image, at a range of face
sizes, for the model's mean grey appearance at its coarsest fit level (normalised
cross-correlation under the face mask) and returns the bounding box of the mean shape where
it matches best. It is person-specific, works on synthetic faces the generic detectors
ignore, and is the fallback when they find nothing.
"""

from __future__ import annotations

import functools
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from studio.core.model import AAM, to_grey
from studio.core.shape import apply_similarity, similarity_from_pose
from studio.core.template import face_size

__all__ = [
    "BOX_CALIBRATION",
    "DEFAULT_SIZE",
    "ModelSearch",
    "available_methods",
    "detect_faces",
    "initial_shape_from_box",
    "resolve_method",
    "warm_up",
]

Method = Literal["auto", "haar", "dlib", "model"]

#: (centre_dx, centre_dy, size) per detector for iBUG-68 shapes, in box widths.
#: Measured by bench/calibrate_detector.py (medians; see the module docstring).
BOX_CALIBRATION: dict[str, tuple[float, float, float]] = {
    "haar": (0.0, 0.124, 0.793),  # IQR 0.010, 0.018, 0.027
    "dlib": (0.0, 0.040, 0.894),  # IQR 0.032, 0.035, 0.054
    "model": (0.0, 0.0, 0.0),  # boxes are the mean shape's bounding box: placed exactly
}
#: Face size as a fraction of the box width for templates without a calibration.
DEFAULT_SIZE = 0.8

_MAX_SIDE = 640  # generic detectors run on images shrunk to at most this many pixels


def warm_up(method: str = "auto") -> None:
    """Load the detector now (dlib's takes about half a second to construct), e.g. when a
    live session starts, instead of on the first frame that needs it."""
    method = resolve_method(method)
    if method == "dlib":
        _dlib_detector()
    elif method == "haar":
        _haar()


def available_methods() -> tuple[str, ...]:
    """The detection methods usable here (``"dlib"`` only when dlib imports)."""
    return ("dlib", "haar", "model") if _dlib_detector() is not None else ("haar", "model")


@functools.lru_cache(maxsize=1)
def _haar() -> cv2.CascadeClassifier:
    path = cv2.data.haarcascades + "haarcascade_frontalface_default.xml"
    casc = cv2.CascadeClassifier(path)
    if casc.empty():  # pragma: no cover - broken OpenCV install
        raise RuntimeError(f"cannot load OpenCV's Haar cascade {path}")
    return casc


@functools.lru_cache(maxsize=1)
def _dlib_detector():
    try:
        import dlib
    except ImportError:
        return None
    return _cached_dlib_detector(dlib, _dlib_cache_path(dlib))


def _dlib_cache_path(dlib) -> Path:
    """Where dlib's frontal face detector is kept between processes (the user cache)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    version = getattr(dlib, "__version__", "unknown")
    return Path(base) / "stimulus-studio" / f"dlib-{version}-frontal-face.svm"


def _cached_dlib_detector(dlib, path: Path):
    """dlib's frontal face detector, read from ``path`` when a process has written it there.

    ``dlib.get_frontal_face_detector()`` decodes the detector dlib carries inside itself:
    1.06 s of CPU time, paid by every process that detects a face (each ``studio track``,
    each batch worker, each live session), where reading the same detector back from its
    own file (155 kB) takes 3 ms. The file holds the same detector (dlib's own
    serialisation, keyed by dlib's version); one that cannot be read is written again, and
    where nothing can be written the detector is simply decoded each time.
    """
    if path.is_file():
        try:
            return dlib.fhog_object_detector(str(path))
        except RuntimeError:
            pass  # damaged or foreign: replaced below
    det = dlib.get_frontal_face_detector()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            det.save(tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except (OSError, RuntimeError):
        pass
    return det


def _grey_u8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.dtype == np.uint8 else to_grey(img)
    if img.dtype != np.uint8:
        img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img


def detect_faces(
    image: np.ndarray,
    method: Method = "auto",
    min_size: float = 40.0,
    model: AAM | None = None,
) -> np.ndarray:
    """Detect faces.

    Parameters
    ----------
    image : (h, w) grey or (h, w, 3) RGB, uint8 (or float in [0, 1])
    method : "haar" (OpenCV), "dlib" (HOG, more accurate, needs dlib), "model" (search for
        ``model``'s mean appearance, needs ``model``) or "auto" (dlib when importable, else
        Haar)
    min_size : smallest face width (pixels) to look for; a larger value is faster (the
        image is shrunk accordingly)

    Returns
    -------
    boxes : (k, 4) float64, x, y, width, height, largest first (k may be 0)
    """
    method = resolve_method(method)
    if method == "model":
        if model is None:
            raise ValueError("detect_faces(method='model') needs the model")
        hit = ModelSearch(model).search(image, min_size=min_size)
        return np.zeros((0, 4)) if hit is None else hit[0][None]
    grey = _grey_u8(image)
    h, w = grey.shape
    # shrink to at most 640 px, and further while the smallest face sought stays well
    # above the detector's own smallest (dlib's HOG window is 80 px, Haar's 24 px): the
    # detectors' cost grows with the pixel count
    floor = 100.0 if method == "dlib" else 48.0
    f = min(1.0, _MAX_SIDE / max(h, w), floor / max(min_size, 1.0))
    small = (
        grey
        if f == 1.0
        else cv2.resize(grey, (round(w * f), round(h * f)), interpolation=cv2.INTER_AREA)
    )
    if method == "dlib":
        det = _dlib_detector()
        up = 1 if min_size * f < 64 else 0  # HOG finds faces down to about 70 px
        rects = det(small, up)
        boxes = np.array(
            [[r.left(), r.top(), r.width(), r.height()] for r in rects], dtype=np.float64
        ).reshape(-1, 4)
    else:
        ms = max(20, int(min_size * f))
        found = _haar().detectMultiScale(small, scaleFactor=1.1, minNeighbors=5, minSize=(ms, ms))
        boxes = np.asarray(found, dtype=np.float64).reshape(-1, 4)
    boxes /= f
    order = np.argsort(-boxes[:, 2] * boxes[:, 3], kind="stable")
    return boxes[order]


def resolve_method(method: str) -> str:
    if method == "auto":
        return "dlib" if _dlib_detector() is not None else "haar"
    if method == "dlib" and _dlib_detector() is None:
        raise ValueError("the dlib detector needs dlib (pip install dlib-bin)")
    if method not in ("haar", "dlib", "model"):
        raise ValueError(f"unknown detection method {method!r}")
    return method


def initial_shape_from_box(
    model: AAM, box: Sequence[float], method: str = "auto", rotation_deg: float = 0.0
) -> np.ndarray:
    """The model's mean shape placed in a detector box: (n_points, 2) float64.

    box : (x, y, width, height) from :func:`detect_faces` with the same ``method``
    """
    x, y, w, h = (float(v) for v in box)
    method = resolve_method(method) if method != "model" else method
    mean = model.shape.mean - model.shape.mean.mean(0)
    fs_mean = face_size(mean)
    centre = np.array([x + w / 2, y + h / 2])
    if method == "model" or not _is_ibug68(model):
        # the mean shape's bounding box centred in (model: equal to) the box
        lo, hi = mean.min(0), mean.max(0)
        size = (w + h) / 2 if method == "model" else DEFAULT_SIZE * w
        scale = size / fs_mean
        offset = -(lo + hi) / 2 * scale
        q = similarity_from_pose(scale, rotation_deg, *(centre + offset))
        return apply_similarity(q, mean)
    dx, dy, size = BOX_CALIBRATION[method]
    c = centre + np.array([dx, dy]) * w
    q = similarity_from_pose(size * w / fs_mean, rotation_deg, *c)
    return apply_similarity(q, mean)


def _is_ibug68(model: AAM) -> bool:
    return model.template.n_points == 68 and model.template.name.startswith("ibug68")


class ModelSearch:
    """Find the model's face by normalised cross-correlation with its mean appearance.

    The coarsest fit level's mean grey appearance (and its mask) is matched against the
    image shrunk (INTER_AREA) so that a face of each candidate size appears at the level's
    face size. Candidate sizes are a geometric series (ratio ``step``) from ``min_size``
    to the image's shorter side.
    """

    def __init__(self, model: AAM, level: int = 0):
        lv = model.fit_levels[level]
        base = lv.base
        self.face_size = float(lv.face_size)
        img = base.to_image(lv.appearance.mean.reshape(-1).astype(np.float32))
        self.templ = img
        self.mask = base.mask.astype(np.float32)
        # mean shape in the level's base frame -> its bounding box there
        pts = base.base_points
        self.box_lo = pts.min(0)
        self.box_hi = pts.max(0)

    def search(
        self,
        image: np.ndarray,
        min_size: float = 40.0,
        max_size: float | None = None,
        step: float = 1.15,
    ) -> tuple[np.ndarray, float] | None:
        """Best match: (box (4,) x, y, w, h of the mean shape's bounding box, score in
        [-1, 1]), or None when no candidate size fits the image."""
        img = np.asarray(image)
        grey = to_grey(img) if img.dtype == np.uint8 or img.ndim == 3 else img.astype(np.float32)
        h, w = grey.shape
        th, tw = self.templ.shape
        max_size = max_size or 0.95 * min(h, w)
        best: tuple[float, np.ndarray] | None = None
        size = max(min_size, 8.0)
        while size <= max_size:
            f = self.face_size / size
            nw, nh = round(w * f), round(h * f)
            if nw >= tw and nh >= th:
                small = cv2.resize(grey, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
                r = cv2.matchTemplate(small, self.templ, cv2.TM_CCOEFF_NORMED, mask=self.mask)
                r = np.nan_to_num(r, nan=-1.0, posinf=-1.0, neginf=-1.0)
                _, score, _, loc = cv2.minMaxLoc(r)
                if best is None or score > best[0]:
                    # template pixel (u, v) sits at small pixel (loc + (u, v))
                    lo = (np.asarray(loc) + self.box_lo + 0.5) / f - 0.5
                    hi = (np.asarray(loc) + self.box_hi + 0.5) / f - 0.5
                    best = (float(score), np.array([lo[0], lo[1], *(hi - lo)]))
            size *= step
        if best is None:
            return None
        return best[1], best[0]
