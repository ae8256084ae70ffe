"""Suggest which frames of a clip to label: a few frames spread over its appearance.

A person-specific AAM is only as good as the variety of its training frames: a dozen frames
that cover the mouth shapes, blinks, smiles and head turns of the clip beat fifty
neighbouring ones. The suggestion works on the look of the frames, not their time:

1. :func:`frame_features` -- candidate frames (at most ``max_frames``, evenly spread; the
   already labelled frames always included) as small grey images, optionally cropped to the
   face region, each normalised to zero mean and unit variance (lighting-invariant);
2. :func:`suggest_frames` -- PCA of those vectors, then either

   * ``"kmeans"`` (default): k-means in which the labelled frames are fixed centres and
     ``n`` free centres settle where the labelled frames leave appearance uncovered; the
     frame nearest each free centre is suggested (representative frames), or
   * ``"farthest"``: farthest-point sampling from the labelled frames (or the most typical
     frame), which favours the extremes.

:func:`suggest_clip_frames` does both for a video file. Qt-free, deterministic for a seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from studio.errors import Cancelled

__all__ = [
    "face_region",
    "frame_features",
    "reduce_features",
    "suggest_frames",
    "suggest_clip_frames",
]

Progress = Callable[[int, int], None]


def _normalise(grey: np.ndarray, size: int, region: Sequence[float] | None) -> np.ndarray:
    img = grey
    if region is not None:
        h, w = img.shape[:2]
        x0, y0, x1, y1 = region
        x0, x1 = max(0, int(math.floor(x0))), min(w, int(math.ceil(x1)))
        y0, y1 = max(0, int(math.floor(y0))), min(h, int(math.ceil(y1)))
        if x1 - x0 >= 4 and y1 - y0 >= 4:
            img = img[y0:y1, x0:x1]
    small = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
    v = small.reshape(-1)
    v -= v.mean()
    sd = float(v.std())
    return v / sd if sd > 1e-6 else v


def frame_features(
    path: str | Path,
    *,
    max_frames: int = 400,
    size: int = 32,
    region: Sequence[float] | None = None,
    include: Iterable[int] = (),
    progress: Progress | None = None,
    cancel: Callable[[], bool] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Appearance vectors of candidate frames of a video.

    Parameters
    ----------
    path : the video file
    max_frames : at most this many evenly spaced candidates (plus ``include``)
    size : each frame (or its ``region``) is shrunk to ``size x size`` grey pixels
    region : (x0, y0, x1, y1) image pixels to look at (e.g. the face), or the whole frame
    include : frame indices that are candidates whatever the spacing (labelled frames)

    Returns
    -------
    indices : (m,) int64, increasing frame indices
    features : (m, size * size) float32, each row zero-mean, unit-variance
    """
    from studio.io.video import VideoReader

    with VideoReader(path) as video:
        n = video.n_frames
        step = max(1, math.ceil(n / max(1, int(max_frames))))
        wanted = set(range(0, n, step)) | {int(i) for i in include if 0 <= int(i) < n}
        last = max(wanted) if wanted else -1
        idx, rows = [], []
        for i, _t, grey in video.frames(stop=last + 1, grey=True, on_error="stop"):
            if cancel is not None and cancel():
                raise Cancelled()
            if i in wanted:
                idx.append(i)
                rows.append(_normalise(grey, size, region))
            if progress is not None and (i % 10 == 0 or i == last):
                progress(i + 1, last + 1)
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, size * size), np.float32)
    return np.asarray(idx, np.int64), np.stack(rows)


def reduce_features(features: np.ndarray, variance: float = 0.9, max_dims: int = 20) -> np.ndarray:
    """PCA scores of ``features`` (m, d): the fewest components (at most ``max_dims``)
    explaining ``variance`` of the total. Returns (m, k) float64."""
    X = np.asarray(features, np.float64)
    if len(X) < 2:
        return np.zeros((len(X), 0))
    X = X - X.mean(0)
    u, s, _ = np.linalg.svd(X, full_matrices=False)
    var = s**2
    if var.sum() <= 0:
        return np.zeros((len(X), 0))
    k = int(np.searchsorted(np.cumsum(var) / var.sum(), variance) + 1)
    k = max(1, min(k, max_dims, len(s)))
    return u[:, :k] * s[:k]


def _sq_dist(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.maximum(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1), 0.0)


def suggest_frames(
    features: np.ndarray,
    n: int,
    labelled: Iterable[int] = (),
    *,
    method: str = "kmeans",
    seed: int = 0,
    n_iter: int = 50,
    reduce: bool = True,
) -> np.ndarray:
    """Rows of ``features`` to label next: ``n`` rows (fewer if there are not that many
    unlabelled rows) spread over the appearance the ``labelled`` rows do not cover yet.

    Parameters
    ----------
    features : (m, d) appearance vectors (:func:`frame_features`)
    n : number of suggestions
    labelled : rows already labelled (fixed centres; never suggested)
    method : "kmeans" (representative frames) or "farthest" (extremes first)
    seed : random seed of the k-means++ initialisation
    reduce : project on the leading principal components first (:func:`reduce_features`)

    Returns
    -------
    (k,) int64 rows, increasing, k = min(n, m - len(labelled))
    """
    if method not in ("kmeans", "farthest"):
        raise ValueError(f"method must be 'kmeans' or 'farthest', got {method!r}")
    X = np.asarray(features, np.float64)
    m = len(X)
    fixed = sorted({int(r) for r in labelled if 0 <= int(r) < m})
    free = np.setdiff1d(np.arange(m), fixed)
    n = min(int(n), len(free))
    if n <= 0:
        return np.zeros(0, np.int64)
    Z = reduce_features(X) if reduce else X
    if Z.shape[1] == 0:  # all frames alike: spread in time
        pick = free[np.round(np.linspace(0, len(free) - 1, n)).astype(int)]
        return np.unique(pick).astype(np.int64)

    # farthest-point sampling; also the k-means++-like start of k-means
    def farthest(start: list[int], k: int, rng: np.random.Generator | None) -> list[int]:
        chosen: list[int] = []
        if start:
            d = _sq_dist(Z, Z[start]).min(1)
        else:
            first = int(np.argmin(((Z - Z.mean(0)) ** 2).sum(1)))  # the most typical frame
            chosen.append(first)
            d = ((Z - Z[first]) ** 2).sum(1)
        d[fixed] = 0.0
        while len(chosen) < k:
            d[chosen] = 0.0
            if rng is None:
                j = int(np.argmax(d))
            else:  # k-means++: proportional to the squared distance
                total = d.sum()
                j = int(rng.choice(m, p=d / total)) if total > 0 else int(np.argmax(d))
            if d[j] <= 0:
                rest = [r for r in free if r not in chosen]
                if not rest:
                    break
                j = int(rest[0])
            chosen.append(j)
            d = np.minimum(d, ((Z - Z[j]) ** 2).sum(1))
        return chosen

    if method == "farthest":
        return np.sort(np.asarray(farthest(fixed, n, None), np.int64))

    rng = np.random.default_rng(seed)
    C_fixed = Z[fixed]
    C = Z[farthest(fixed, n, rng)].copy()
    for _ in range(int(n_iter)):
        allc = np.vstack([C_fixed, C]) if len(fixed) else C
        label = _sq_dist(Z, allc).argmin(1) - len(fixed)
        new = C.copy()
        for c in range(n):
            members = np.flatnonzero(label == c)
            if len(members):
                new[c] = Z[members].mean(0)
            else:  # empty cluster: move it to the worst-covered frame
                d = _sq_dist(Z, np.vstack([C_fixed, new]) if len(fixed) else new).min(1)
                d[fixed] = -1
                new[c] = Z[int(np.argmax(d))]
        if np.allclose(new, C):
            break
        C = new
    allc = np.vstack([C_fixed, C]) if len(fixed) else C
    label = _sq_dist(Z, allc).argmin(1) - len(fixed)
    picks: list[int] = []
    taken = set(fixed)
    for c in range(n):
        members = [r for r in np.flatnonzero(label == c) if r not in taken]
        if not members:
            members = [r for r in free if r not in taken]
        if not members:
            break
        d = ((Z[members] - C[c]) ** 2).sum(1)
        r = int(members[int(np.argmin(d))])
        picks.append(r)
        taken.add(r)
    return np.sort(np.asarray(picks, np.int64))


def suggest_clip_frames(
    path: str | Path,
    n: int,
    labelled_frames: Iterable[int] = (),
    *,
    region: Sequence[float] | None = None,
    method: str = "kmeans",
    max_frames: int = 400,
    seed: int = 0,
    progress: Progress | None = None,
    cancel: Callable[[], bool] | None = None,
) -> list[int]:
    """Frame indices of a video to label next (see the module docstring).

    ``labelled_frames`` are the frames already labelled; ``region`` (x0, y0, x1, y1)
    restricts the comparison to part of the frame (the face).
    """
    labelled_frames = sorted({int(f) for f in labelled_frames})
    idx, X = frame_features(
        path,
        max_frames=max_frames,
        region=region,
        include=labelled_frames,
        progress=progress,
        cancel=cancel,
    )
    pos = {int(f): r for r, f in enumerate(idx)}
    rows = suggest_frames(
        X, n, [pos[f] for f in labelled_frames if f in pos], method=method, seed=seed
    )
    return [int(idx[r]) for r in rows]


def face_region(
    video: str | Path, n_samples: int = 5, margin: float = 0.25
) -> tuple[float, float, float, float] | None:
    """(x0, y0, x1, y1) the face occupies in a video (the detector's largest face on
    ``n_samples`` frames spread over it, their union widened by ``margin`` of its size),
    or None when no face is found."""
    from studio.core.detect import detect_faces
    from studio.io.video import VideoReader

    boxes = []
    with VideoReader(video) as reader:
        n = max(1, reader.n_frames)
        for f in np.linspace(0, n - 1, n_samples).round().astype(int):
            found = detect_faces(reader.read(int(f)))
            if len(found):
                boxes.append(found[0])
    if not boxes:
        return None
    b = np.asarray(boxes)
    lo = b[:, :2].min(0)
    hi = (b[:, :2] + b[:, 2:]).max(0)
    m = margin * float((hi - lo).max())
    return (float(lo[0] - m), float(lo[1] - m), float(hi[0] + m), float(hi[1] + m))
