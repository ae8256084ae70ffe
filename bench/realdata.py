"""Shared pieces of the real-data rendering benchmarks (bench_quality.py, bench_segments.py).

Everything here measures; nothing here is part of the studio. Landmarks come from dlib's
68-point predictor through :mod:`studio.pipeline.autolandmark` (the studio's own
auto-labeller), the identity embedding from dlib's ResNet face recognition model shipped by
``face-recognition-models`` (located with ``importlib``, the package is never imported).
Per-video caches (decoded frames are not cached, landmarks are) live in a work folder under
/tmp.
"""

from __future__ import annotations

import functools
import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VIDEO_DIR = ROOT.parent / "shared" / "data" / "video"
WORKDIR = Path("/tmp/studio-quality")
N_TRAIN = 20

# 0-based iBUG-68 indices
INNER_LIP = (62, 66)
RIGHT_EYE = list(range(36, 42))
LEFT_EYE = list(range(42, 48))
INNER_MOUTH = list(range(60, 68))


def machine() -> str:
    """One line: the shared bench helper's machine line plus the GL renderer."""
    from _machine import gl_renderer, machine_line

    return machine_line(("gl", gl_renderer()))


def read_frames(video: Path) -> tuple[list[np.ndarray], float]:
    """All frames of a video as RGB uint8, and its frame rate."""
    from studio.io.video import VideoReader

    with VideoReader(video) as rd:
        frames = [img for _, _, img in rd.frames()]
        fps = float(rd.rate)
    return frames, fps


def dlib_landmarks(frames: list[np.ndarray], cache: Path | None = None) -> np.ndarray:
    """(n, 68, 2) dlib landmarks of the largest face of each frame (NaN where none)."""
    if cache is not None and cache.exists():
        pts = np.load(cache, allow_pickle=False)
        if len(pts) == len(frames):
            return pts
    from studio.pipeline.autolandmark import detect_landmarks

    out = []
    for img in frames:
        found = detect_landmarks(img, min_size=80)
        out.append(found[0] if found else np.full((68, 2), np.nan))
    pts = np.stack(out)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, pts)
    return pts


def video_landmarks(video: Path, frames: list[np.ndarray] | None = None) -> np.ndarray:
    """dlib landmarks of a shared video, cached in WORKDIR/<stem>/dlib.npy."""
    cache = WORKDIR / video.stem / "dlib.npy"
    if frames is None and cache.exists():
        return np.load(cache, allow_pickle=False)
    if frames is None:
        frames, _ = read_frames(video)
    return dlib_landmarks(frames, cache)


def training_frames(landmarks: np.ndarray, n: int = N_TRAIN) -> np.ndarray:
    """Indices of ``n`` training frames spread evenly over the frames dlib found a face in."""
    found = np.flatnonzero(np.isfinite(landmarks[:, 0, 0]))
    return found[np.linspace(0, len(found) - 1, n).round().astype(int)]


def face_size(points: np.ndarray) -> float:
    return float((points.max(0) - points.min(0)).mean())


def erosion_px(points: np.ndarray) -> int:
    """How far the measuring masks are eroded: 2% of the face size, at least 2 px."""
    return max(2, int(round(0.02 * face_size(points))))


def polygon_mask(points: np.ndarray, shape: tuple[int, int], erode: int, hull: bool) -> np.ndarray:
    """(h, w) bool: inside the polygon (or convex hull) of ``points``, eroded by ``erode`` px."""
    m = np.zeros(shape, np.uint8)
    p = np.asarray(points, np.float64)
    poly = cv2.convexHull(p.astype(np.float32)) if hull else p.astype(np.float32)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32).reshape(-1, 1, 2)], 1, cv2.LINE_8, 4)
    if erode > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode + 1, 2 * erode + 1))
        m = cv2.erode(m, k)
    return m.astype(bool)


def region_masks(points: np.ndarray, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """Masks of the face (convex hull of the 68 points), eyes and inner mouth, each eroded
    a little (the eyes and mouth by half as much as the face, they are small)."""
    e = erosion_px(points)
    eyes = polygon_mask(points[RIGHT_EYE], shape, 0, True) | polygon_mask(
        points[LEFT_EYE], shape, 0, True
    )
    return {
        "face": polygon_mask(points, shape, e, True),
        "eyes": eyes,
        "mouth": polygon_mask(points[INNER_MOUTH], shape, 0, False),
    }


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 255) of two uint8 RGB images over the pixels of ``mask``."""
    if not mask.any():
        return float("nan")
    d = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    mse = float(np.mean(d * d))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def mouth_opening(landmarks: np.ndarray) -> np.ndarray:
    """(n,) inner-lip distance 62-66 of each frame's landmarks, in pixels (NaN where none)."""
    p = np.asarray(landmarks)
    return np.linalg.norm(p[:, INNER_LIP[0]] - p[:, INNER_LIP[1]], axis=1)


def std_ratio(x: np.ndarray, ref: np.ndarray) -> float:
    """std of ``x`` over std of ``ref`` (means removed), over frames where both are finite."""
    ok = np.isfinite(x) & np.isfinite(ref)
    return float(np.std(x[ok] - x[ok].mean()) / np.std(ref[ok] - ref[ok].mean()))


def correlation(x: np.ndarray, ref: np.ndarray) -> float:
    ok = np.isfinite(x) & np.isfinite(ref)
    return float(np.corrcoef(x[ok], ref[ok])[0, 1])


@functools.lru_cache(maxsize=1)
def _recogniser():
    import dlib

    spec = importlib.util.find_spec("face_recognition_models")
    folder = Path(list(spec.submodule_search_locations)[0]) / "models"
    rec = dlib.face_recognition_model_v1(str(folder / "dlib_face_recognition_resnet_model_v1.dat"))
    pred = dlib.shape_predictor(str(folder / "shape_predictor_68_face_landmarks.dat"))
    return rec, pred


def embedding(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(128,) dlib face-recognition descriptor of the face with these 68 landmarks.

    dlib's descriptor aligns the face with a full_object_detection; the 68 points are given
    as one (its predictor's layout), so the same landmarks define where the face is.
    """
    import dlib

    rec, _ = _recogniser()
    p = np.asarray(points, np.float64)
    x0, y0 = p.min(0)
    x1, y1 = p.max(0)
    rect = dlib.rectangle(int(x0), int(y0), int(x1), int(y1))
    parts = dlib.points()
    for x, y in p:
        parts.append(dlib.point(int(round(x)), int(round(y))))
    det = dlib.full_object_detection(rect, parts)
    return np.asarray(rec.compute_face_descriptor(np.ascontiguousarray(image), det))


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")
