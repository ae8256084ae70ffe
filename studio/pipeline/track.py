"""Track a face through a video: per-frame AAM fits, lost-frame detection, re-acquisition.

:class:`Tracker` is the per-frame logic, shared by :func:`track_video` (files) and the live
session (cameras): each frame is fitted from the last good fit with a short schedule of
iterations; a fit that looks wrong is retried (a full schedule from the last fit, then from
the face detector) and, if nothing plausible comes of it, the frame is *lost*: it gets no
points (NaN, success 0) and the following frames are re-initialised from the detector
instead of drifting from a bad shape. A video with no face, or one the face leaves and
re-enters, is tracked to its end with one row per frame.

A fit is rejected (the reasons are recorded per frame) when

- its relative residual (the projected-out error over the warped image's own contrast) is
  above ``max_relative_residual`` (default 0.45). Measured on real talking-head video,
  good fits have 0.1-0.2 and fits to background 0.8-0.95; contrast-relative, so it does
  not depend on lighting;
- its residual is above ``lost_factor`` (4) times the median residual of the last good
  frames, and no retry (a full schedule from the last fit, then the detector) does better
  (a fit that jumped to a wrong local minimum; a blink, which no training frame showed,
  measured 3.5 times the median on a webcam video and is kept). This needs a history of 5
  good frames; before that only the other tests apply, and retries are triggered above
  ``recovery_factor * expected_factor`` times the training residual the fitter reports for
  its finest level (an in-sample figure; new frames of the same person have 2-4 times it,
  hence ``expected_factor`` 4);
- its shape is implausible: the Mahalanobis distance of the shape parameters beyond the
  99.99% point of a new shape's (Hotelling's prediction bound for a model estimated from
  its training shapes, see :func:`_shape_limit`; the chi-square point, used before, lost
  0.5% of a webcam video's frames that were well fitted), a face size more than 30% away
  from the previous frame's, or more than a quarter of the points outside the image.

Residuals between ``recovery_factor`` (1.6) and ``lost_factor`` times the median trigger a
retry with a full schedule from the last fit and, when the best is still above
``redetect_factor`` (2.5) times the median, from the detector (at most every
``redetect_every`` frames: it costs far more than a fit); the best plausible fit is kept.
This is what catches a fit that slid into a wrong local minimum (measured: 3 times the
median on a talking-head video, where the detector's restart recovered it).

Whole videos: :func:`track_video` returns a :class:`Track` (arrays in memory, for the
window); :func:`track_video_to_csv` (what ``studio track`` runs) writes each frame's row as
it is fitted, so memory stays flat however long the video (bench/bench_memory.py). Both
have one row per *decoded* frame: the count comes from decoding, not from the video's
header, and a header that promises more frames is a note in the metadata, not an error.

Files: :mod:`studio.pipeline.track_csv` (re-exported here): :func:`write_track_csv`,
:class:`TrackCsvWriter` and :func:`read_track_csv` for the OpenFace-style CSV, one row per
frame, and its JSON sidecar ``<name>.csv.json`` with the track's metadata.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import studio
from studio.core.detect import ModelSearch, detect_faces, initial_shape_from_box, resolve_method
from studio.core.fitter import FitResult, ProjectOutFitter
from studio.core.model import AAM
from studio.core.template import face_size
from studio.pipeline.track_csv import (
    TRACK_FORMAT,
    TRACK_VERSION,
    TrackCsvWriter,
    TrackFileError,
    _model_info,
    read_track_csv,
    write_track_csv,
)

__all__ = [
    "Track",
    "TrackCsvWriter",
    "TrackFileError",
    "TrackStep",
    "TrackSummary",
    "Tracker",
    "read_track_csv",
    "track_to_document",
    "track_video",
    "track_video_to_csv",
    "write_track_csv",
]


# ============================================================================ per frame


@dataclass
class TrackStep:
    """The tracker's result for one frame.

    points : (n_points, 2) float64, NaN when lost
    success : a plausible fit was found
    residual, relative_residual : of the accepted fit (of the best attempt when lost; NaN
        when nothing was attempted, e.g. no face detected)
    shape_params : (k,) sd; pose : (4,) similarity q; appearance_params : (m,) grey
        fit-level appearance parameters (sd); all NaN when lost
    fit_ms : time spent on this frame (fitting and detection), milliseconds
    reinitialised : the fit started from the detector (or the given initial points)
    reason : why the frame is lost ("" when not)
    """

    points: np.ndarray
    success: bool
    residual: float
    relative_residual: float
    shape_params: np.ndarray
    pose: np.ndarray
    appearance_params: np.ndarray
    fit_ms: float
    reinitialised: bool = False
    reason: str = ""

    @property
    def lost(self) -> bool:
        return not self.success


def _shape_limit(k: int, n: int, prob: float = 0.9999) -> float:
    """The squared Mahalanobis length (sum of squared shape parameters in training sd) that
    a new shape of the person exceeds with probability ``1 - prob``.

    The model's mean and covariance are estimated from ``n`` training shapes, so a new
    shape's length is Hotelling's prediction statistic, not chi-square:
    ``T^2 = k (n - 1) (n + 1) / (n (n - k)) F(k, n - k)`` (it tends to the chi-square
    quantile as ``n`` grows; for 20 frames and 7 modes the 99.99% point is 127, where
    chi-square says 30, and fits of new frames of the person measured up to 33 on a
    webcam video). ``inf`` when ``n <= k`` (nothing can be said).
    """
    from scipy.special import chdtri, fdtri  # quantiles (scipy.stats is slow to import)

    if k <= 0 or n <= k:
        return math.inf
    if n > 10_000:
        return float(chdtri(k, 1.0 - prob))
    return float(k * (n - 1) * (n + 1) / (n * (n - k)) * fdtri(k, n - k, prob))


#: The tracker's fitter choices (``Tracker(fitter=...)``, ``studio track --fitter``) and
#: the :class:`~studio.core.fitter.ProjectOutFitter` options each stands for.
FITTERS = {
    "adaptive": {"linearise": "appearance", "restart": True},
    "paper": {"linearise": "mean", "restart": False},
}


class Tracker:
    """Frame-to-frame tracking with lost-frame detection (see the module docstring).

    Parameters
    ----------
    model : AAM
    init_points : (n_points, 2) landmarks of the face in the first frame; when None the
        detector finds it
    detector : "auto" (dlib when importable, else OpenCV's Haar cascade, then a search for
        the model's own appearance when they find nothing), "haar", "dlib" or "model"
    n_iterations : iterations per fit level (coarse to fine) from the previous frame's fit
    init_iterations : iterations per level from a detection (or ``init_points``)
    tol : frame-to-frame fits stop a level when its update is below this many of its
        pixels (0.05: a tenth of an image pixel at the usual sizes; fits from a detection
        use the fitter's finer default)
    max_relative_residual, recovery_factor, redetect_factor, lost_factor, expected_factor :
        see the module docstring
    redetect_every : while lost, the detector runs on every frame at first and then at
        least every this many frames (it is the expensive part of a face-less stretch)
    min_face : smallest face width (pixels) the detector looks for; dlib's detector has to
        upsample the image (four times the work) below about 80
    fitter : "adaptive" (default: each fit level linearised about its start's appearance,
        and a second start from the training frame nearest in appearance, see
        :class:`~studio.core.fitter.ProjectOutFitter`) or "paper" (Matthews & Baker's
        project-out algorithm as published: linearised about the mean appearance, its
        Hessian inverted once per model, one start; faster, less accurate on faces far
        from the mean). :data:`FITTERS` maps each to the fitter's options.

    ``step(image)`` takes (h, w) grey uint8 or (h, w, 3) RGB uint8 frames in order.
    """

    def __init__(
        self,
        model: AAM,
        init_points: np.ndarray | None = None,
        detector: str = "auto",
        *,
        n_iterations: Sequence[int] | int = (3, 5),
        init_iterations: Sequence[int] | int = 30,
        tol: float = 0.05,
        max_relative_residual: float = 0.45,
        recovery_factor: float = 1.6,
        redetect_factor: float = 2.5,
        lost_factor: float = 4.0,
        expected_factor: float = 4.0,
        redetect_every: int = 5,
        min_face: float = 80.0,
        history: int = 60,
        fitter: str = "adaptive",
    ):
        self.model = model
        self.detector = detector if detector == "auto" else resolve_method(detector)
        if fitter not in FITTERS:
            raise ValueError(f"fitter must be one of {', '.join(FITTERS)}, got {fitter!r}")
        self.fitter_name = fitter
        self.fitter = ProjectOutFitter(
            model, n_iterations=n_iterations, pose_iterations=0, tol=tol, **FITTERS[fitter]
        )
        self.init_iterations = self.fitter._iterations(init_iterations)
        self.max_relative_residual = float(max_relative_residual)
        self.recovery_factor = float(recovery_factor)
        self.redetect_factor = float(redetect_factor)
        self.lost_factor = float(lost_factor)
        self.redetect_every = max(1, int(redetect_every))
        self.min_face = float(min_face)
        self.train_rms = self.fitter.residual_stats[-1]["train_rms"]
        self.expected_factor = float(expected_factor)
        self._chi2 = _shape_limit(model.n_shape_modes, len(model.training_shape_params))
        self._search: ModelSearch | None = None
        self._history: deque[float] = deque(maxlen=int(history))
        self._typical: float | None = None
        self._since_typical = 0
        self._frame = 0
        self._last_detect = -(10**9)
        self._init = None if init_points is None else np.asarray(init_points, np.float64)
        self.reset(self._init)

    # ------------------------------------------------------------------ state
    def reset(self, init_points: np.ndarray | None = None) -> None:
        """Forget the previous fit (the next frame starts from ``init_points`` or the
        detector). The residual history is kept: it describes the model and the video."""
        self._prev: np.ndarray | None = None
        self._pending_init = None if init_points is None else np.asarray(init_points, np.float64)
        self._lost_run = 0
        self._wait = 0

    @property
    def residual_limit(self) -> float:
        """Current residual above which a fit is rejected."""
        return self.lost_factor * self._typical_residual()

    def _typical_residual(self) -> float:
        """The median residual of the recent good frames (updated every few frames)."""
        if len(self._history) < 5:
            return self.expected_factor * self.train_rms
        if self._typical is None or self._since_typical >= 8:
            self._typical = float(np.median(self._history))
            self._since_typical = 0
        return self._typical

    # ------------------------------------------------------------------ one frame
    def step(self, image: np.ndarray) -> TrackStep:
        t0 = time.perf_counter()
        self._frame += 1
        img = np.asarray(image)
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
        best: FitResult | None = None
        reason = "no face detected"
        reinit = False
        typical = self._typical_residual()
        if self._pending_init is not None:
            start, self._pending_init = self._pending_init, None
            best, reason = self._try([start], grey, self.init_iterations, 5, typical)
            reinit = True
        elif self._prev is not None:
            r = self.fitter.fit(grey, self._prev)
            why = self._reject(r, grey.shape, self._prev, typical)
            if not why and r.residual <= self.recovery_factor * typical:
                best, reason = r, ""
            else:
                # retry with a full schedule from the last fit, then (when the fit was
                # rejected, or is still worse than usual and the detector has not been
                # asked for a while) from the detector; keep the best plausible fit
                kept = None if why else r
                cand, reason2 = self._try([self._prev], grey, self.init_iterations, 0, typical)
                cand = _better(kept, cand)
                bad = cand is None or cand.residual > self.redetect_factor * typical
                due = self._frame - self._last_detect >= self.redetect_every
                if bad and (why or due):
                    self._last_detect = self._frame
                    det, reason3 = self._try_detection(grey, typical, near=self._prev)
                    new = _better(cand, det)
                    reinit = det is not None and new is det
                    cand = new
                    reason2 = reason2 or reason3
                best = cand
                reason = "" if best is not None else (why or reason2)
        elif self._wait <= 0:
            best, reason = self._try_detection(grey, typical)
            reinit = True
        else:
            self._wait -= 1
            return self._finish(None, "lost (detector waiting)", False, t0, attempted=False)
        return self._finish(best, reason, reinit, t0)

    def _finish(
        self,
        r: FitResult | None,
        reason: str,
        reinit: bool,
        t0: float,
        attempted: bool = True,
    ) -> TrackStep:
        n, k = self.model.shape.n_points, self.model.n_shape_modes
        m = self.model.fit_levels[-1].appearance.n_modes
        if r is not None and not reason:
            self._prev = r.points
            self._history.append(r.residual)
            self._since_typical += 1
            self._lost_run = 0
            return TrackStep(
                r.points,
                True,
                r.residual,
                r.relative_residual,
                r.shape_params,
                r.pose,
                r.appearance_params,
                1e3 * (time.perf_counter() - t0),
                reinit,
            )
        self._prev = None
        if attempted:  # back off: detect on every frame at first, then every few frames
            self._lost_run += 1
            self._wait = min(self._lost_run // 3, self.redetect_every - 1)
        nan = float("nan")
        return TrackStep(
            np.full((n, 2), np.nan),
            False,
            nan if r is None else r.residual,
            nan if r is None else r.relative_residual,
            np.full(k, np.nan),
            np.full(4, np.nan),
            np.full(m, np.nan),
            1e3 * (time.perf_counter() - t0),
            reinit,
            reason or "lost",
        )

    def _reject(self, r: FitResult, shape: tuple, prev: np.ndarray | None, typical: float) -> str:
        """Why the fit is not plausible ("" when it is)."""
        if not (np.all(np.isfinite(r.points)) and math.isfinite(r.residual)):
            return "fit failed"
        if r.relative_residual > self.max_relative_residual:
            return f"no face (relative residual {r.relative_residual:.2f})"
        if len(self._history) >= 5 and r.residual > self.lost_factor * typical:
            # only against the track's own history: the training figure is a guess
            return f"residual {r.residual:.4f} above {self.lost_factor * typical:.4f}"
        if float(np.sum(r.shape_params**2)) > self._chi2:
            return "implausible shape"
        h, w = shape[:2]
        x, y = r.points[:, 0], r.points[:, 1]
        outside = (x < 0) | (y < 0) | (x > w - 1) | (y > h - 1)
        if outside.mean() > 0.25:
            return "face left the frame"
        if prev is not None:
            ratio = face_size(r.points) / max(face_size(prev), 1e-9)
            if not 1 / 1.3 <= ratio <= 1.3:
                return "scale jump"
        return ""

    def _try(
        self,
        starts: list[np.ndarray],
        grey: np.ndarray,
        iterations: tuple[int, ...],
        pose_iterations: int,
        typical: float,
        prev: np.ndarray | None = None,
    ) -> tuple[FitResult | None, str]:
        """Fit from each start; the best plausible fit (lowest residual) and, if none,
        the first reason."""
        best, first = None, ""
        for s in starts:
            r = self.fitter.fit(
                grey, s, n_iterations=iterations, pose_iterations=pose_iterations, tol=0.01
            )
            why = self._reject(r, grey.shape, prev, typical)
            if why:
                first = first or why
                continue
            best = _better(best, r)
            if best.residual <= self.recovery_factor * typical:
                break  # good enough
        return best, ("" if best is not None else first or "no face detected")

    def _try_detection(
        self, grey: np.ndarray, typical: float, near: np.ndarray | None = None
    ) -> tuple[FitResult | None, str]:
        """Fits from the detector's boxes (then from a search for the model's appearance).
        ``near``: the last fit, when the face is expected at about its size (the detectors
        then work on a smaller image and the search tries fewer sizes)."""
        method = self.detector
        lo, hi = self.min_face, None
        if near is not None:
            fs = face_size(near)
            lo, hi = max(self.min_face, 0.6 * fs), 1.7 * fs
        starts: list[np.ndarray] = []
        if method != "model":
            use = resolve_method(method)
            boxes = detect_faces(grey, use, min_size=lo)
            starts = [initial_shape_from_box(self.model, b, use) for b in boxes[:3]]
        best, why = (
            self._try(starts, grey, self.init_iterations, 5, typical) if starts else (None, "")
        )
        if best is None and (method in ("model", "auto")):
            if self._search is None:
                self._search = ModelSearch(self.model)
            hit = self._search.search(grey, min_size=lo, max_size=hi)
            if hit is not None:
                start = initial_shape_from_box(self.model, hit[0], "model")
                best, why = self._try([start], grey, self.init_iterations, 5, typical)
        return best, ("" if best is not None else why or "no face detected")


def _better(a: FitResult | None, b: FitResult | None) -> FitResult | None:
    if a is None:
        return b
    if b is None:
        return a
    return a if a.residual <= b.residual else b


# ============================================================================ whole videos


@dataclass
class Track:
    """Per-frame fits of a video. First axis: frames, in order from ``frame_index[0]``.

    Attributes
    ----------
    points : (n_frames, n_points, 2) float64, x then y, 0-based pixels; NaN where lost
    success : (n_frames,) bool
    residual : (n_frames,) float64, RMS projected-out error (grey levels in [0, 1]) of the
        frame's fit (of its best attempt when lost; NaN when nothing was attempted)
    shape_params : (n_frames, n_shape_modes) float64, sd; NaN where lost
    pose : (n_frames, 4) float64, similarity q = (a, b, tx, ty); NaN where lost
    appearance_params : (n_frames, m) float64 grey appearance parameters (sd) of the
        model's finest fit level (not the colour model's), or None
    timestamps : (n_frames,) float64, seconds
    fit_ms : (n_frames,) float64, fitting (and detection) time per frame
    frame_index : (n_frames,) int64
    meta : dict of JSON-able data: video, fps, size, truncation, cancellation, model,
        settings, timing
    """

    points: np.ndarray
    success: np.ndarray
    residual: np.ndarray
    shape_params: np.ndarray
    pose: np.ndarray
    appearance_params: np.ndarray | None
    timestamps: np.ndarray
    fit_ms: np.ndarray
    frame_index: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.points)

    @property
    def n_points(self) -> int:
        return self.points.shape[1]

    @property
    def truncated(self) -> bool:
        """The video ended early (damaged or cut off): the track is partial."""
        return bool(self.meta.get("truncated", False))

    @property
    def complete(self) -> bool:
        """Every frame of the requested range was tracked (not truncated or cancelled)."""
        return bool(self.meta.get("complete", True))


def track_video(
    video_path: str | Path,
    model: AAM,
    init_points: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    *,
    start: int = 0,
    stop: int | None = None,
    detector: str = "auto",
    appearance: bool = True,
    prefetch: int = 8,
    **tracker_options: Any,
) -> Track:
    """Track ``model``'s face through a video file.

    Parameters
    ----------
    video_path : any file :class:`studio.io.video.VideoReader` opens
    init_points : (n_points, 2) landmarks in frame ``start``; when None the detector
        finds the face
    progress : called as ``progress(frames_done, frames_total)``
    cancel : polled between frames; when it returns True the partial track is returned
        with ``meta["cancelled"] = True`` and ``complete`` False
    start, stop : frame range (``stop`` None: to the end)
    detector : see :class:`Tracker`
    appearance : keep the grey fit-level appearance parameters per frame
    prefetch : decode up to this many frames ahead in a second thread (0: decode in this
        thread); decoding and fitting then overlap on two cores
    tracker_options : passed to :class:`Tracker` (iterations, thresholds)

    Returns
    -------
    Track, one row per decoded frame (the count comes from decoding, not the video's
    header: a header that promises more frames is ``meta["video_note"]``, not an error).
    A damaged file gives the frames before the damage, ``truncated`` True and the reader's
    problem in ``meta["problem"]``.

    Raises
    ------
    studio.errors.VideoError
        The file cannot be opened as a video.

    See also
    --------
    track_video_to_csv : the same run written to a CSV as it goes, in constant memory.
    """
    n, k = model.shape.n_points, model.n_shape_modes
    m = model.fit_levels[-1].appearance.n_modes if appearance else 0
    rows = _Rows(n, k, m)
    meta = _run_tracking(
        video_path, model, init_points, progress, cancel, start, stop, detector,
        appearance, prefetch, tracker_options, rows.add, rows.reserve,
    )  # fmt: skip
    return rows.track(meta, appearance)


def track_video_to_csv(
    video_path: str | Path,
    model: AAM,
    output: str | Path,
    init_points: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    *,
    start: int = 0,
    stop: int | None = None,
    detector: str = "auto",
    appearance: bool = True,
    prefetch: int = 8,
    **tracker_options: Any,
) -> TrackSummary:
    """Track a video straight into a track CSV (and its sidecar), row by row.

    Memory does not grow with the video's length: each frame's row is written as it is
    fitted, to a temporary file beside ``output`` that replaces it when the run ends (so a
    failed or interrupted run leaves the previous file byte-identical). Arguments as
    :func:`track_video`.

    Returns
    -------
    TrackSummary : the path, the frame counts and the metadata written to the sidecar

    Raises
    ------
    studio.errors.VideoError
        The file cannot be opened as a video.
    studio.errors.FileWriteError
        The CSV cannot be written (disk full, ...); the previous file is unchanged.
    studio.errors.Cancelled
        ``cancel`` returned True; the previous file is unchanged.
    """
    from studio.errors import Cancelled

    n, k = model.shape.n_points, model.n_shape_modes
    m = model.fit_levels[-1].appearance.n_modes if appearance else 0
    with TrackCsvWriter(output, n, k, m) as writer:
        meta = _run_tracking(
            video_path, model, init_points, progress, cancel, start, stop, detector,
            appearance, prefetch, tracker_options, writer.add_step,
        )  # fmt: skip
        if meta["cancelled"]:
            raise Cancelled(f"tracking {video_path} was cancelled")
        writer.meta = meta
        writer.model = model
    return TrackSummary(
        path=writer.path, n_frames=writer.n_rows, n_success=writer.n_success, meta=writer.meta
    )


@dataclass
class TrackSummary:
    """What :func:`track_video_to_csv` wrote: the CSV's path, its row counts, and the
    metadata (the sidecar's contents)."""

    path: Path
    n_frames: int
    n_success: int
    meta: dict

    @property
    def truncated(self) -> bool:
        return bool(self.meta.get("truncated", False))

    @property
    def complete(self) -> bool:
        return bool(self.meta.get("complete", True))


TRACK_BLAS_THREADS: int | None = 1
"""BLAS threads while a video is tracked (:func:`track_video`, :func:`track_video_to_csv`;
the export, the batch engine and a live session cap them too). The fitter's products are
small: OpenBLAS's second thread only competes with the decode-ahead thread and other jobs.
bench/bench_track_blas.py (docs/benchmarks.md), two cores at load 10-13: capped, tracking
used 11-25% less CPU time and 0.72-0.99x the wall time (synthetic 360x288, speaker-f 720p,
speaker-e 1080p); a live session (capped by default) fits in 15 ms p50 against 29-34 ms
without the cap."""


TRACK_DECODE_THREADS = 1
"""Decoder threads while the frames are decoded ahead (``prefetch`` > 0): one, in the
decode-ahead thread, which overlaps the fitting on the second core; without
``prefetch`` the decoder takes FFmpeg's frame threads (decoding and fitting then take
turns, and the frame threads use the idle core)."""


def _run_tracking(*args: Any, **kwargs: Any) -> dict:
    """:func:`_track_frames` with BLAS capped at :data:`TRACK_BLAS_THREADS` threads
    (process-wide, reference-counted, restored afterwards: :mod:`studio.core.threads`;
    None: not capped, the benchmark's comparison)."""
    if TRACK_BLAS_THREADS is None:
        return _track_frames(*args, **kwargs)
    # (taking the cap loads scipy's OpenBLAS first, which the tracker's shape limit uses)
    from studio.core.threads import limit_blas_threads

    with limit_blas_threads(TRACK_BLAS_THREADS):
        return _track_frames(*args, **kwargs)


def _track_frames(
    video_path, model, init_points, progress, cancel, start, stop, detector, appearance,
    prefetch, tracker_options, on_frame, on_total=None,
) -> dict:  # fmt: skip
    """The tracking loop both entry points share: ``on_frame(index, timestamp, step)`` per
    decoded frame (in order); returns the run's metadata."""
    from studio.io.video import VideoReader

    path = Path(video_path)
    t_start = time.perf_counter()
    tracker = Tracker(model, init_points=init_points, detector=detector, **tracker_options)
    # from frame 0 the opening check's decoder goes on into the tracking (its first frames
    # decoded once: prime); decoding ahead in its own thread, the decoder takes one thread
    # (FFmpeg's frame threads cost more CPU per frame and compete with the fitting)
    threads = TRACK_DECODE_THREADS if prefetch else 0
    with VideoReader(path, prime=max(0, int(start)) == 0, threads=threads) as reader:
        start = max(0, int(start))
        end = reader.n_frames if stop is None else min(int(stop), reader.n_frames)
        total = max(0, end - start)  # from the packets; the count itself comes from decoding
        if on_total is not None:
            on_total(total)
        reasons: dict[str, int] = {}
        done, n_ok, cancelled, reinits = 0, 0, False, 0
        frames = reader.frames(start, end, grey=True, on_error="stop")
        if prefetch:
            frames = _prefetched(frames, prefetch)
        try:
            for idx, ts, grey in frames:
                if cancel is not None and cancel():
                    cancelled = True
                    break
                st = tracker.step(grey)
                if not appearance:
                    st.appearance_params = st.appearance_params[:0]
                on_frame(idx, ts, st)
                if st.success:
                    n_ok += 1
                elif len(reasons) < _MAX_REASONS or st.reason in reasons:
                    reasons[st.reason] = reasons.get(st.reason, 0) + 1
                else:
                    reasons["other"] = reasons.get("other", 0) + 1
                reinits += st.reinitialised
                done += 1
                if progress is not None and (done % 8 == 0 or done == total):
                    progress(done, max(total, done))
        finally:
            if prefetch:
                frames.close()  # stops the decoding thread (at once when cancelled)
        truncated_at, problem = reader.truncated_at, reader.problem
        info = {"fps": reader.fps, "width": reader.width, "height": reader.height}
        video_frames = reader.n_frames
        note, header_frames = reader.note, reader.header_frames
    # damage inside the requested range makes the track partial
    truncated = (
        truncated_at is not None and (stop is None or truncated_at < int(stop)) and not cancelled
    )
    elapsed = time.perf_counter() - t_start
    return {
        "format": TRACK_FORMAT,
        "version": TRACK_VERSION,
        "studio_version": studio.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "video": str(path),
        **info,
        "video_frames": video_frames,
        "header_frames": header_frames,
        "video_note": note,
        "decoded_frames": done,
        "start": start,
        "stop": end,
        "truncated": bool(truncated),
        "truncated_at": truncated_at,
        "problem": problem,
        "cancelled": cancelled,
        "complete": done == total and not truncated and not cancelled,
        "n_success": n_ok,
        "n_reinitialised": int(reinits),
        "lost_reasons": reasons,
        "seconds": round(elapsed, 3),
        "fps_end_to_end": round(done / elapsed, 1) if elapsed > 0 else None,
        "model": _model_info(model),
        "settings": {
            "detector": detector,
            "init_points": init_points is not None,
            "fitter": tracker.fitter_name,
            **{k2: _jsonable(v) for k2, v in tracker_options.items()},
        },
        "appearance": "grey fit level" if appearance else None,
    }


#: Distinct lost-frame reasons counted one by one in the metadata; more go to "other" (a
#: reason can hold a number, and the metadata must not grow with the video).
_MAX_REASONS = 64


class _Rows:
    """Growing per-frame arrays for :func:`track_video` (capacity doubles when the video
    holds more frames than its packets promised)."""

    def __init__(self, n: int, k: int, m: int):
        self.n, self.k, self.m = n, k, m
        self.size = 0
        self._alloc(0)

    def _alloc(self, cap: int) -> None:
        n, k, m = self.n, self.k, self.m
        new = {
            "points": np.full((cap, n, 2), np.nan),
            "success": np.zeros(cap, bool),
            "residual": np.full(cap, np.nan),
            "shape_params": np.full((cap, k), np.nan),
            "pose": np.full((cap, 4), np.nan),
            "appearance_params": np.full((cap, m), np.nan),
            "timestamps": np.zeros(cap),
            "fit_ms": np.zeros(cap),
            "frame_index": np.zeros(cap, np.int64),
        }
        old = getattr(self, "a", None)
        if old is not None:
            for key, arr in new.items():
                arr[: self.size] = old[key][: self.size]
        self.a = new
        self.cap = cap

    def reserve(self, total: int) -> None:
        if total > self.cap:
            self._alloc(total)

    def add(self, idx: int, ts: float, st: TrackStep) -> None:
        if self.size == self.cap:
            self._alloc(max(16, 2 * self.cap))
        i, a = self.size, self.a
        a["frame_index"][i], a["timestamps"][i], a["fit_ms"][i] = idx, ts, st.fit_ms
        a["success"][i], a["residual"][i] = st.success, st.residual
        if st.success:
            a["points"][i], a["shape_params"][i], a["pose"][i] = st.points, st.shape_params, st.pose
            if self.m:
                a["appearance_params"][i] = st.appearance_params
        self.size += 1

    def track(self, meta: dict, appearance: bool) -> Track:
        a, n = self.a, self.size
        return Track(
            points=a["points"][:n],
            success=a["success"][:n],
            residual=a["residual"][:n],
            shape_params=a["shape_params"][:n],
            pose=a["pose"][:n],
            appearance_params=a["appearance_params"][:n] if appearance else None,
            timestamps=a["timestamps"][:n],
            fit_ms=a["fit_ms"][:n],
            frame_index=a["frame_index"][:n],
            meta=meta,
        )


class _prefetched:
    """Iterate ``source`` in a background thread, up to ``depth`` items ahead.

    Exceptions from the source are re-raised in the consumer; :meth:`close` (or garbage
    collection) stops the thread and closes the source.
    """

    _END = object()

    def __init__(self, source, depth: int):
        import queue
        import threading

        self._source = source
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="track-decode", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        import queue

        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for item in self._source:
                if not self._put(item):
                    break
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._put(("error", e))
        finally:
            self._put(self._END)

    def __iter__(self):
        return self

    def __next__(self):
        item = self._queue.get()
        if item is self._END:
            self._queue.put(self._END)  # stay exhausted
            raise StopIteration
        if len(item) == 2 and item[0] == "error":
            raise item[1]
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        close = getattr(self._source, "close", None)
        if close is not None:
            close()

    def __del__(self) -> None:
        self._stop.set()


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return list(v)
    return v


def track_to_document(track: Track, model_name: str):
    """The document's :class:`studio.document.Track` (what a project stores) for a tracking
    run: the one conversion from this module's :class:`Track` to it.

    Rows are placed by ``frame_index``: row ``i`` of the document's track is frame ``i`` of
    the video, so a run that started after frame 0 (or skipped frames) gives lost rows
    before (and between) its frames. Lost frames get an infinite residual (and NaN
    parameters, as the document's Track always has them). The run's appearance parameters
    are the *grey fit-level* ones and are dropped: the document's are the colour model's,
    so its track gets none, (n_frames, 0), and consumers project the colour appearance per
    frame (or fill them in, as the GUI's tracking job does).
    """
    from studio.document import Track as DocTrack

    index = np.asarray(track.frame_index, dtype=np.int64).reshape(-1)
    n = int(index.max()) + 1 if len(index) else 0
    success = np.zeros(n, dtype=bool)
    success[index] = np.asarray(track.success, dtype=bool)
    residual = np.full(n, np.inf)
    residual[index] = track.residual
    residual[~success | ~np.isfinite(residual)] = np.inf

    def rows(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        out = np.full((n, *a.shape[1:]), np.nan)
        out[index] = a
        return out

    return DocTrack(
        points=rows(track.points),
        success=success,
        residual=residual,
        shape_params=rows(track.shape_params),
        appearance_params=np.zeros((n, 0)),
        pose=rows(track.pose),
        model=model_name,
    )
