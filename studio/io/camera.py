"""A live frame source for the live mode: a camera, or a video file standing in for one.

:class:`CameraSource` captures with OpenCV (``cv2.VideoCapture``) in its own thread and hands
consumers only the newest frame (:meth:`CameraSource.latest`), never a backlog: a consumer
that is slower than the camera skips frames, and the skipped frames are counted in
``dropped``. A video file plays at its own frame rate by wall clock (``pace=True``), so tests
and demonstrations behave like a camera.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from studio.errors import VideoError

__all__ = ["CameraSource", "CapturedFrame"]


@dataclass(frozen=True, slots=True)
class CapturedFrame:
    """One captured frame.

    Attributes
    ----------
    index : int
        0-based number of the frame among all frames this source captured (consumed or not),
        so gaps between consecutive indices a consumer sees are the frames it missed.
    capture_ts : float
        ``time.perf_counter()`` when the frame was captured (for a paced file: released).
    rgb : (H, W, 3) uint8
        The image, RGB.
    """

    index: int
    capture_ts: float
    rgb: np.ndarray


class _Capture(Protocol):
    """The part of ``cv2.VideoCapture`` that :class:`CameraSource` uses."""

    def isOpened(self) -> bool: ...  # noqa: N802 (OpenCV's names)

    def read(self) -> tuple[bool, Any]: ...

    def get(self, prop_id: int) -> float: ...

    def release(self) -> None: ...


class CameraSource:
    """Capture frames from a camera or a video file in a background thread.

    Parameters
    ----------
    source : int, str or Path
        A camera index (``0`` is the first camera; a string of digits counts as an index), a
        device path or stream URL, or a video file that stands in for a camera.
    pace : bool
        For a file: release frames at the file's frame rate by wall clock, as a camera would
        deliver them. False reads the file as fast as it decodes. Ignored for cameras.
    open_timeout : float
        Seconds to wait for the source to open.
    max_failures : int
        Consecutive failed reads after which a camera counts as gone: the capture thread
        stops, :attr:`error` is set and :meth:`latest` raises it.
    open_capture : callable, optional
        Factory ``open_capture(source) -> capture`` with the ``cv2.VideoCapture`` methods
        ``isOpened``, ``read``, ``get``, ``release``; default ``cv2.VideoCapture``. Lets tests
        simulate a camera that fails.

    Attributes
    ----------
    source : int or str
    is_file : bool
    fps : float or None
        The file's frame rate, or what the camera reports (None if it reports nothing).
    width, height : int
        Frame size as the capture reports it (0 if unknown).

    Raises
    ------
    VideoError
        The source cannot be opened (missing file, not a video, no such camera).

    Examples
    --------
    >>> with CameraSource(0) as camera:                   # doctest: +SKIP
    ...     while (frame := camera.latest(timeout=1.0)) is not None:
    ...         track(frame.rgb)
    """

    def __init__(
        self,
        source: int | str | Path,
        pace: bool = True,
        *,
        open_timeout: float = 10.0,
        max_failures: int = 10,
        open_capture: Callable[[int | str], _Capture] | None = None,
    ):
        if isinstance(source, str) and source.strip().isdigit():
            source = int(source.strip())
        if isinstance(source, Path):
            source = str(source)
        self.source: int | str = source
        self.is_file = isinstance(source, str) and Path(source).is_file()
        if isinstance(source, str) and not self.is_file and _looks_like_file(source):
            if Path(source).is_dir():
                raise VideoError("is a folder, not a video file", source)
            raise VideoError("file not found", source)
        self.pace = bool(pace)
        self.max_failures = max(1, int(max_failures))
        self.fps: float | None = None
        self.width = 0
        self.height = 0
        self._open_capture = open_capture or cv2.VideoCapture

        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._pending: CapturedFrame | None = None
        self._captured = 0
        self._consumed = 0
        self._dropped = 0
        self._ended = False
        self._error: tuple[str, str | None] | None = None  # (message, path)
        self._open_error: VideoError | None = None

        self._thread = threading.Thread(
            target=self._run, name=f"CameraSource({source!r})", daemon=True
        )
        self._thread.start()
        if not self._opened.wait(open_timeout):
            self._stop.set()
            raise self._make_error(f"did not open within {open_timeout:g} s")
        if self._open_error is not None:
            self._thread.join()
            raise self._open_error

    # -- naming -------------------------------------------------------------------------------

    def _error_args(self, problem: str) -> tuple[str, str | None]:
        """VideoError arguments naming the source: a file by its path, a camera by index."""
        if isinstance(self.source, int):
            return f"camera {self.source}: {problem}", None
        return problem, self.source

    def _make_error(self, problem: str) -> VideoError:
        return VideoError(*self._error_args(problem))

    # -- the capture thread -------------------------------------------------------------------

    def _open(self) -> _Capture | None:
        try:
            cap = self._open_capture(self.source)
            ok = cap.isOpened()
        except Exception as e:  # cv2.error or anything a custom factory raises
            self._open_error = self._make_error(f"cannot be opened ({e})")
            return None
        if not ok:
            what = "is not a video OpenCV can read" if self.is_file else "cannot be opened"
            self._open_error = self._make_error(what)
            return None
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if self.is_file and not fps > 0:
            from studio.io.video import probe  # exact rate from the container

            try:
                fps = probe(self.source).fps
            except VideoError:
                fps = 25.0
        self.fps = fps if fps > 0 else None
        self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0)
        self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        return cap

    def _publish(self, frame: CapturedFrame) -> None:
        with self._cond:
            if self._pending is not None:
                self._dropped += 1
            self._pending = frame
            self._captured += 1
            self._cond.notify_all()

    def _finish(self, *, ended: bool = False, error: str | None = None) -> None:
        with self._cond:
            if error is not None:
                self._error = self._error_args(error)
            if ended:
                self._ended = True
            self._cond.notify_all()

    def _run(self) -> None:
        cap = self._open()
        self._opened.set()
        if cap is None:
            return
        try:
            self._capture_loop(cap)
        except Exception as e:  # an OpenCV error mid-capture must not vanish with the thread
            self._finish(error=f"capture failed ({e})")
        finally:
            try:
                cap.release()
            finally:
                self._finish()

    def _capture_loop(self, cap: _Capture) -> None:
        paced = self.is_file and self.pace and self.fps is not None
        period = 1.0 / self.fps if paced else 0.0
        t0: float | None = None
        n = 0
        failures = 0
        while not self._stop.is_set():
            ok, bgr = cap.read()
            if not ok or bgr is None:
                if self.is_file:
                    if paced and t0 is not None:
                        # The last frame stays current for one period, as on a camera.
                        self._stop.wait(max(0.0, t0 + n * period - time.perf_counter()))
                    self._finish(ended=True)
                    return
                failures += 1
                if failures >= self.max_failures:
                    self._finish(
                        error=f"stopped delivering frames ({failures} failed reads in a row; "
                        "was it unplugged or taken by another program?)"
                    )
                    return
                self._stop.wait(0.01)
                continue
            failures = 0
            if paced:
                if t0 is None:
                    t0 = time.perf_counter()
                if self._stop.wait(max(0.0, t0 + n * period - time.perf_counter())):
                    return
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else _grey_to_rgb(bgr)
            self._publish(CapturedFrame(n, time.perf_counter(), rgb))
            n += 1

    # -- consumer side ------------------------------------------------------------------------

    def latest(self, timeout: float | None = None) -> CapturedFrame | None:
        """The newest frame not yet returned, waiting up to ``timeout`` seconds for one.

        Older frames that were never returned are skipped (and counted in :attr:`dropped`).

        Parameters
        ----------
        timeout : float, optional
            Seconds to wait; ``None`` waits until a frame arrives or the source ends or fails.

        Returns
        -------
        frame : CapturedFrame or None
            None when the wait timed out, the file has ended (:attr:`ended`) or the source
            was stopped.

        Raises
        ------
        VideoError
            The camera stopped delivering frames (see :attr:`error`).
        """
        deadline = None if timeout is None else time.perf_counter() + max(0.0, timeout)
        with self._cond:
            while True:
                if self._pending is not None:
                    frame, self._pending = self._pending, None
                    self._consumed += 1
                    return frame
                if self._error is not None:
                    raise VideoError(*self._error)
                if self._ended or self._stop.is_set() or not self._thread.is_alive():
                    return None
                if deadline is None:
                    self._cond.wait()
                else:
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)

    def iter_frames(self, timeout: float | None = None) -> Iterator[CapturedFrame]:
        """Yield :meth:`latest` frames until the source ends, is stopped, or a wait times out."""
        while (frame := self.latest(timeout)) is not None:
            yield frame

    @property
    def captured(self) -> int:
        """Frames captured so far."""
        with self._cond:
            return self._captured

    @property
    def consumed(self) -> int:
        """Frames returned by :meth:`latest` so far."""
        with self._cond:
            return self._consumed

    @property
    def dropped(self) -> int:
        """Frames captured but never returned (replaced by a newer one, or left at stop).

        Once the source has ended and been drained, or stopped,
        ``captured == consumed + dropped``.
        """
        with self._cond:
            return self._dropped

    @property
    def ended(self) -> bool:
        """True when a file source has delivered its last frame."""
        with self._cond:
            return self._ended

    @property
    def error(self) -> VideoError | None:
        """Why the camera stopped delivering frames, or None."""
        with self._cond:
            return None if self._error is None else VideoError(*self._error)

    @property
    def running(self) -> bool:
        """Whether the capture thread is still running."""
        return self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop capturing and join the thread.

        A frame not yet consumed counts as dropped. Returns False if the thread did not end
        within ``timeout`` seconds (a camera driver stuck in a read); it is a daemon thread
        and ends with the program.
        """
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout)
        with self._cond:
            if self._pending is not None:
                self._pending = None
                self._dropped += 1
            self._cond.notify_all()
        return not self._thread.is_alive()

    def __enter__(self) -> CameraSource:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __repr__(self) -> str:
        kind = "file" if self.is_file else "camera"
        return f"CameraSource({self.source!r}, {kind}, captured={self.captured})"


def _looks_like_file(source: str) -> bool:
    """A string that names a file (not a stream URL, device or GStreamer pipeline)."""
    return "://" not in source and not source.startswith("/dev/") and "!" not in source


def _grey_to_rgb(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
