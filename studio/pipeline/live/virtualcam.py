"""A participant sink that feeds a virtual camera."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from studio.errors import StudioError
from studio.pipeline.live.frames import ParticipantFrame


class VirtualCameraUnavailable(StudioError):
    """pyvirtualcam is not installed, or no v4l2loopback device can be opened."""


class VirtualCameraSink:
    """A participant sink that feeds a virtual camera (pyvirtualcam on v4l2loopback), so a
    videoconference program can carry the manipulated face.

    Raises :class:`VirtualCameraUnavailable` with what to do when pyvirtualcam or the
    device is missing. The camera opens at the first frame (its size).
    """

    def __init__(self, fps: float = 25.0, device: str | None = None):
        try:
            import pyvirtualcam  # noqa: F401
        except ImportError:
            raise VirtualCameraUnavailable(
                "the virtual camera needs pyvirtualcam (pip install 'stimulus-studio[virtualcam]') "
                "and a v4l2loopback device (sudo modprobe v4l2loopback exclusive_caps=1); "
                "see docs/live.md"
            ) from None
        self.fps = float(fps)
        self.device = device
        self._cam = None
        self.failed = False
        if device is not None and not Path(device).exists():
            raise VirtualCameraUnavailable(f"no virtual camera device {device} (load v4l2loopback)")

    def open(self, width: int, height: int) -> None:
        """Open the virtual camera for frames of this size (done at the first frame
        otherwise). Raises VirtualCameraUnavailable."""
        import pyvirtualcam

        try:
            self._cam = pyvirtualcam.Camera(
                width, height, self.fps, device=self.device, fmt=pyvirtualcam.PixelFormat.RGB
            )
        except Exception as e:  # noqa: BLE001 - pyvirtualcam raises RuntimeError and others
            self.failed = True
            raise VirtualCameraUnavailable(
                f"cannot open a virtual camera ({e}); is v4l2loopback loaded? see docs/live.md"
            ) from None

    def __call__(self, frame: ParticipantFrame) -> None:
        if not isinstance(frame, ParticipantFrame):
            raise TypeError("the virtual camera takes only ParticipantFrames")
        if self.failed:
            return
        h, w = frame.image.shape[:2]
        if self._cam is None:
            self.open(w, h)
        self._cam.send(np.ascontiguousarray(frame.image))

    @property
    def device_name(self) -> str:
        return "" if self._cam is None else str(self._cam.device)

    def close(self) -> None:
        if self._cam is not None:
            self._cam.close()
            self._cam = None
