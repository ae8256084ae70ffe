"""Where live frames come from, and when the source starts.

A video file standing in for a camera is not started when the session is made: it is
opened (its size and rate read) and played only when the session begins, after the
warm-up (:meth:`studio.pipeline.live.LiveSession.begin`), so its first frames are not
dropped while the renderer compiles. A camera is opened when the session is made (so a
missing camera is reported there, with its frame size); the frames it captures before the
session begins are its *pre-roll*, discarded and not counted as dropped.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import cv2

from studio.errors import VideoError
from studio.io.camera import CameraSource, CapturedFrame


class FrameSource(Protocol):
    """What a live session reads frames from (:class:`CameraSource` is one).

    Optional: ``width``, ``height`` (the frame size, 0 when unknown, for the warm-up),
    ``is_file``, and ``start()`` (called once when the session begins, after the warm-up).
    """

    fps: float | None

    def latest(self, timeout: float | None = None) -> CapturedFrame | None: ...

    @property
    def dropped(self) -> int: ...

    @property
    def captured(self) -> int: ...

    @property
    def ended(self) -> bool: ...

    def stop(self, timeout: float = 5.0) -> bool: ...


class FileSource:
    """A video file played as a camera (:class:`CameraSource`), started by :meth:`start`.

    Until then it reports the file's size and rate and has captured nothing.

    Raises
    ------
    VideoError
        The file is missing, a folder, or not a video OpenCV can read.
    """

    is_file = True

    def __init__(self, path: str | Path, pace: bool = True):
        self.source = str(path)
        self.pace = bool(pace)
        p = Path(path)
        if p.is_dir():
            raise VideoError("is a folder, not a video file", self.source)
        if not p.is_file():
            raise VideoError("file not found", self.source)
        cap = cv2.VideoCapture(self.source)
        try:
            if not cap.isOpened():
                raise VideoError("is not a video OpenCV can read", self.source)
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0)
            self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        finally:
            cap.release()
        self.fps: float | None = fps if fps > 0 else None
        self._cam: CameraSource | None = None
        self._stopped = False

    def start(self) -> None:
        """Open the file and start playing it (once; a no-op after :meth:`stop`)."""
        if self._cam is None and not self._stopped:
            self._cam = CameraSource(self.source, pace=self.pace)
            self.fps = self._cam.fps or self.fps
            self.width = self._cam.width or self.width
            self.height = self._cam.height or self.height

    @property
    def started(self) -> bool:
        return self._cam is not None

    def latest(self, timeout: float | None = None) -> CapturedFrame | None:
        if self._cam is None:
            self.start()
        if self._cam is None:  # stopped before it started
            return None
        return self._cam.latest(timeout)

    @property
    def captured(self) -> int:
        return 0 if self._cam is None else self._cam.captured

    @property
    def consumed(self) -> int:
        return 0 if self._cam is None else self._cam.consumed

    @property
    def dropped(self) -> int:
        return 0 if self._cam is None else self._cam.dropped

    @property
    def ended(self) -> bool:
        return self._stopped if self._cam is None else self._cam.ended

    @property
    def error(self) -> VideoError | None:
        return None if self._cam is None else self._cam.error

    @property
    def running(self) -> bool:
        if self._cam is None:
            return not self._stopped
        return self._cam.running

    def stop(self, timeout: float = 5.0) -> bool:
        self._stopped = True
        return True if self._cam is None else self._cam.stop(timeout)

    def __repr__(self) -> str:
        return f"FileSource({self.source!r}, started={self.started})"


def open_source(source: Any, pace: bool = True) -> tuple[FrameSource, bool]:
    """A frame source for ``source`` (camera index, digit string, file path, or an object
    with :class:`FrameSource`'s methods) and whether the session owns (stops) it. A file
    becomes a :class:`FileSource` (not started); a camera is opened now."""
    if isinstance(source, (int, str, Path)) and not isinstance(source, bool):
        digits = isinstance(source, str) and source.strip().isdigit()
        if isinstance(source, (str, Path)) and not digits and Path(source).is_file():
            return FileSource(source, pace=pace), True
        return CameraSource(source, pace=pace), True
    if hasattr(source, "latest"):
        return source, False
    raise TypeError(
        f"a live source is a camera index, a video file or a frame source, not {source!r}"
    )
