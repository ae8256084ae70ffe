"""Where live frames come from."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from studio.io.camera import CameraSource, CapturedFrame


class FrameSource(Protocol):
    """What a live session reads frames from (:class:`CameraSource` is one)."""

    fps: float | None

    def latest(self, timeout: float | None = None) -> CapturedFrame | None: ...

    @property
    def dropped(self) -> int: ...

    @property
    def captured(self) -> int: ...

    @property
    def ended(self) -> bool: ...

    def stop(self, timeout: float = 5.0) -> bool: ...


def open_source(source: Any, pace: bool = True) -> tuple[FrameSource, bool]:
    """A frame source for ``source`` (camera index, digit string, file path, or an object
    with :class:`FrameSource`'s methods) and whether the session owns (stops) it."""
    if isinstance(source, (int, str, Path)) and not isinstance(source, bool):
        return CameraSource(source, pace=pace), True
    if hasattr(source, "latest"):
        return source, False
    raise TypeError(
        f"a live source is a camera index, a video file or a frame source, not {source!r}"
    )
