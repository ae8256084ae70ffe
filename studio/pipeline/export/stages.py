"""The export's threads and queues: a stage thread that records its error, the queue
end marker, a bounded ``put`` that gives up when the export stops, and the writer."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .settings import ExportSettings


def _open_writer(path: Path, rate, size, s: ExportSettings, audio_from, notes: list[str]):
    """A :class:`VideoWriter` with x264's CPU flags pinned (``reproducible``), so the same
    inputs give the same file."""
    from studio.io.video import VideoWriter

    w = VideoWriter(path, rate, size[0], size[1], crf=s.crf, audio_from=audio_from, preset=s.preset)
    if w.x264_asm is None:
        notes.append("the encoder's CPU flags could not be pinned: re-exports may differ slightly")
    return w, w.x264_asm


class _Stage(threading.Thread):
    """A worker thread that records its exception for the main thread to re-raise."""

    def __init__(self, target: Callable[[], None], name: str):
        super().__init__(name=name, daemon=True)
        self._fn = target
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._fn()
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            self.error = e


_END = object()


def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False
