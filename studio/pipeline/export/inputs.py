"""The export's inputs: model files, tracks as per-frame points, the background video
(:class:`BackgroundVideo`), file hashes and the machine description for records."""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from studio.core.manipulate import model_fingerprint
from studio.core.model import AAM

from .settings import ExportError


def _load_model(model: AAM | str | Path | None) -> tuple[AAM | None, Path | None]:
    if model is None or isinstance(model, AAM):
        return model, None
    from studio.io.model_file import load_model

    p = Path(model)
    return load_model(p), p


@dataclass
class _TrackPoints:
    """A track as (n_frames, n_points, 2) points and a validity mask."""

    points: np.ndarray
    ok: np.ndarray
    path: Path | None = None


def _track_points(track: Any, n_frames: int, n_points: int) -> _TrackPoints:
    """Accept a ``studio.pipeline.track.Track``, a track CSV path, or an array
    (n_frames, n_points, 2) with NaN rows where tracking failed (or an ``.npy`` of one)."""
    path = None
    if isinstance(track, (str, Path)):
        path = Path(track)
        if path.suffix.lower() == ".npy":
            try:
                track = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise ExportError(f"cannot read the track points ({e})", path) from None
        else:
            from studio.pipeline.track import read_track_csv

            track = read_track_csv(path)
    if isinstance(track, np.ndarray):
        pts = np.asarray(track, dtype=np.float64)
        ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
    else:
        pts, ok = _points_of_track(track)
    if pts.ndim != 3 or pts.shape[1:] != (n_points, 2):
        raise ExportError(
            f"the track has points of shape {pts.shape[1:]} but the model has {n_points} points",
            path,
        )
    if len(pts) < n_frames:  # frames beyond the track's end count as failed
        pad = np.full((n_frames - len(pts), n_points, 2), np.nan)
        pts = np.concatenate([pts, pad])
        ok = np.concatenate([ok, np.zeros(n_frames - len(ok), dtype=bool)])
    return _TrackPoints(pts[:n_frames], ok[:n_frames].copy(), path)


def _points_of_track(track: Any) -> tuple[np.ndarray, np.ndarray]:
    """A ``studio.pipeline.track.Track`` as points indexed by video frame (its rows start at
    ``frame_index[0]``, which need not be 0) and where it has a fit."""
    pts = np.asarray(track.points, dtype=np.float64)
    ok = np.all(np.isfinite(pts.reshape(len(pts), -1)), axis=1)
    success = getattr(track, "success", None)
    if success is not None:
        ok &= np.asarray(success, dtype=bool).reshape(-1)[: len(pts)]
    index = getattr(track, "frame_index", None)
    if index is None:
        return pts, ok
    index = np.asarray(index, dtype=np.int64).reshape(-1)
    n = int(index.max()) + 1 if len(index) else 0
    full = np.full((n, *pts.shape[1:]), np.nan)
    full_ok = np.zeros(n, dtype=bool)
    full[index] = pts
    full_ok[index] = ok
    return full, full_ok


BACKGROUND_DECODE_THREADS = 1
"""Decoder threads of the background video (read in the render thread, frame by frame):
one, as the source's (:data:`studio.pipeline.export.video.DECODE_THREADS`)."""


BACKGROUND_CACHE_FRAMES = 32
"""Decoded frames the background video's reader keeps (its ``cache_size``, as before): a
canvas this short is decoded once, then looped from the cache."""


class BackgroundVideo:
    """The canvas of ``background="video"``: frames of another video, typically the target
    person's own for a map or copy (the source's behaviour on the target's face, in a video
    of the target), and where the face sits in them.

    The face's pose in output frame ``i`` is ``A_i o Ref^-1 o Q_i`` (similarities, model
    frame to image): ``Q_i`` the manipulated pose of the source's face, ``Ref`` the source's
    reference pose (the median pose of its track, which the pose gain scales about), both
    in the output model's frame, and ``A_i`` the pose of the canvas person's own face,
    fitted to the canvas track with the output model's shape model. So the source's head
    movement *relative to its reference* is carried onto the canvas face, in model-frame
    units (it scales with the face). With ``pose_gain`` 0 the face sits exactly where the
    canvas face is.

    The canvas frame itself is moved rigidly with the face (:meth:`moved_canvas`: the
    image similarity taking ``A_i`` to the output pose), so the canvas person's head, hair
    and shoulders follow the face and the face's border meets its own head, not a double
    contour. The canvas's edges are repeated where the move uncovers them.

    Still (``frame`` given): every output frame is drawn from that one canvas frame (pick
    one with the mouth closed and a typical pose, e.g. the target's neutral frame).
    Sequence (``frame`` None): output frame ``i`` is canvas frame ``i`` (looping when the
    canvas is shorter) and ``A_i`` its tracked pose (the nearest tracked frame's where the
    canvas track has none); use ``pose_gain`` 0 there, so the face and head move as in the
    canvas video instead of adding the source's movement to it.

    Parameters
    ----------
    video, track : the canvas video and its track (CSV, ``.npy`` or points array)
    model : the output model (the target's for a map, the copy model for a copy)
    frame : the still frame's index, or None for the sequence
    """

    def __init__(self, video: str | Path, track: Any, model: AAM, frame: int | None = None):
        from studio.io.video import VideoReader

        self.path = Path(video)
        # a sequence is read once from its start: the opening check's decoder goes on into
        # it (prime: its first frames decoded once), in the render thread (one decoder
        # thread, as the source's); a still frame is read once (nothing kept)
        self.reader = VideoReader(
            self.path,
            prime=frame is None,
            threads=BACKGROUND_DECODE_THREADS,
            cache_size=BACKGROUND_CACHE_FRAMES,
        )
        self._looped = False  # the sequence has reached its last frame once
        self._seq: Any = None  # the sequence's frames() iterator
        self._seq_next = 0  # the canvas frame it yields next
        self._last: tuple[int, np.ndarray] | None = None  # the canvas read last
        try:
            n = self.reader.n_frames
            self.size = (self.reader.width, self.reader.height)
            tp = _track_points(track, n, model.template.n_points)
            self.track_path = tp.path
            self.frame = frame
            if frame is not None:
                if not 0 <= frame < n:
                    raise ExportError(
                        f"background frame {frame} is outside the video's 0..{n - 1}", self.path
                    )
                if not tp.ok[frame]:
                    raise ExportError(
                        f"the background track has no face in frame {frame}", tp.path or self.path
                    )
                self._still = self.reader.read(frame)
            elif not tp.ok.any():
                raise ExportError("the background track has no face in any frame", tp.path)
            # each canvas frame's nearest tracked frame (itself where tracked)
            ok = np.flatnonzero(tp.ok)
            at = np.arange(n)
            pos = np.searchsorted(ok, at)
            before = ok[np.clip(pos - 1, 0, len(ok) - 1)]
            after = ok[np.clip(pos, 0, len(ok) - 1)]
            self._nearest = np.where(np.abs(at - before) <= np.abs(after - at), before, after)
            self._points = tp.points
            self._shape = model.shape
            self._anchor: dict[int, np.ndarray] = {}
            self.n_frames = n
            self._short = n <= BACKGROUND_CACHE_FRAMES
        except BaseException:
            self.reader.close()
            raise

    def index(self, i: int) -> int:
        """The canvas frame of output frame ``i``."""
        return self.frame if self.frame is not None else int(i) % self.n_frames

    def canvas(self, i: int) -> np.ndarray:
        """(h, w, 3) uint8 canvas for output frame ``i`` (do not modify it).

        A sequence is decoded in order (:meth:`VideoReader.frames`, from frame 0 again
        when it loops; from the frame asked for when the frames are asked out of order),
        the last canvas kept for the frame's further calls."""
        if self.frame is not None:
            return self._still
        j = self.index(i)
        if self._last is not None and self._last[0] == j:
            return self._last[1]
        # a canvas the reader's cache holds whole is decoded by index after its first
        # loop (from the cache, once it has them all)
        img = None if self._looped and self._short else self._next_in_sequence(j)
        if img is None:  # out of order, or the file ended early: decode it by index
            self._end_sequence()
            img = self.reader.read(j)
        self._looped |= j == self.n_frames - 1
        self._last = (j, img)
        return img

    def _next_in_sequence(self, j: int) -> np.ndarray | None:
        if self._seq is None or j != self._seq_next:
            self._end_sequence()
            self._seq, self._seq_next = self.reader.frames(j, on_error="stop"), j
        item = next(self._seq, None)
        if item is None or item[0] != j:
            return None
        self._seq_next = j + 1
        return item[2]

    def _end_sequence(self) -> None:
        if self._seq is not None:
            self._seq.close()  # its decoder's container closes
            self._seq = None

    def anchor(self, i: int) -> np.ndarray:
        """(4,) pose ``A_i`` of the canvas face for output frame ``i``."""
        j = int(self._nearest[self.index(i)])
        if j not in self._anchor:
            self._anchor[j] = self._shape.project(self._points[j])[1]
        return self._anchor[j]

    def pose(self, i: int, pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """``A_i o reference^-1 o pose``: the output pose of frame ``i`` on the canvas."""
        from studio.core.shape import compose_similarity, invert_similarity

        rel = compose_similarity(invert_similarity(reference), pose)
        return compose_similarity(self.anchor(i), rel)

    def moved_canvas(self, i: int, face_pose: np.ndarray) -> np.ndarray:
        """The canvas of frame ``i`` moved rigidly with the face: warped by the image
        similarity ``face_pose o A_i^-1`` (the canvas face's pose onto the output pose), so
        the canvas person's head, hair and neck follow the face and its border meets the
        canvas without a double contour. Exactly the canvas when the face sits at ``A_i``
        (pose gain 0). Pixels moved in from outside repeat the canvas's edge."""
        import cv2

        from studio.core.shape import compose_similarity, invert_similarity, similarity_matrix

        img = self.canvas(i)
        move = similarity_matrix(compose_similarity(face_pose, invert_similarity(self.anchor(i))))
        if np.allclose(move, np.eye(3), rtol=0.0, atol=1e-9):
            return img
        return cv2.warpAffine(
            img,
            move[:2].astype(np.float64),
            self.size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def points(self, i: int) -> np.ndarray:
        """(n_points, 2) the canvas face's tracked shape for output frame ``i`` (the
        nearest tracked canvas frame's where the canvas frame itself has none)."""
        return self._points[int(self._nearest[self.index(i)])]

    def moved_points(self, i: int, face_pose: np.ndarray) -> np.ndarray:
        """:meth:`points` moved by the same similarity as :meth:`moved_canvas`: where the
        canvas face sits in the moved canvas."""
        from studio.core.shape import compose_similarity, invert_similarity, similarity_matrix

        pts = self.points(i)
        move = similarity_matrix(compose_similarity(face_pose, invert_similarity(self.anchor(i))))
        if np.allclose(move, np.eye(3), rtol=0.0, atol=1e-9):
            return pts
        return pts @ move[:2, :2].T + move[:2, 2]

    def close(self) -> None:
        self._end_sequence()
        self._last = None
        self.reader.close()


def _sha256(path: Path | None) -> str | None:
    if path is None:
        return None
    from studio.io.video import file_sha256

    return file_sha256(path)


def _model_record(model: AAM | None, path: Path | None) -> dict | None:
    if model is None:
        return None
    return {
        "path": None if path is None else str(path.resolve()),
        "sha256": _sha256(path),
        "fingerprint": model_fingerprint(model),
        "person": model.meta.get("person", ""),
        "template": model.template.name,
        "n_shape_modes": model.n_shape_modes,
        "n_appearance_modes": model.n_appearance_modes,
    }


def machine_info() -> dict[str, Any]:
    """CPU, core count and Python/numpy versions, for records and benchmarks."""
    import av

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pyav": av.__version__,
    }
