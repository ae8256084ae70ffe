"""The export's threads and queues, built so that no stage can wait forever.

Decoding, rendering and encoding run as three stages connected by bounded queues
(back-pressure: a fast decoder waits for the renderer, not the memory). :class:`Stages`
holds what they share: one stop event and the first error. A stage that fails calls
:meth:`Stages.fail`, which records its error (only the first one counts) and sets the
stop event; every ``put`` and ``get`` (:meth:`Stages.put`, :meth:`Stages.get`) waits in
short slices and raises :class:`Stopped` as soon as the event is set, so the other stages
leave their loops instead of waiting on a queue whose other end is gone. The caller then
joins the threads (with a timeout) and raises the first error.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from studio.errors import Cancelled

from .settings import ExportError, ExportSettings

END = object()
"""The marker a stage puts after its last item."""

_END = END  # the old name

POLL_S = 0.05
"""How often a waiting ``put``/``get`` checks the stop event, seconds."""


class Stopped(Exception):
    """Raised inside a stage when the export is stopping (another stage failed, or it was
    cancelled); the stage only has to leave."""


class StuckStage(ExportError):
    """A stage did not end after the export stopped (blocked inside a call that cannot be
    interrupted, e.g. a write to a hung network disk); the export gives up waiting.
    ``stages`` names the threads still running."""

    stages: list[str] = []


class Stages:
    """The stop event, the first error and the threads of one export."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self.threads: list[threading.Thread] = []

    def fail(self, error: BaseException) -> None:
        """Record ``error`` (if it is the first) and stop every stage."""
        with self._lock:
            if self.error is None and not isinstance(error, Stopped):
                self.error = error
        self.stop.set()

    def start(self, fn: Callable[[], None], name: str) -> threading.Thread:
        """Run ``fn`` in a daemon thread; an exception it raises stops every stage."""

        def run() -> None:
            try:
                fn()
            except Stopped:
                pass
            except BaseException as e:  # noqa: BLE001 - handed to the caller by fail()
                self.fail(e)

        t = threading.Thread(target=run, name=name, daemon=True)
        self.threads.append(t)
        t.start()
        return t

    def put(self, q: queue.Queue, item: Any, cancel: Callable[[], bool] | None = None) -> None:
        """``q.put(item)``, raising :class:`Stopped` as soon as the export stops (and
        :class:`~studio.errors.Cancelled` as soon as ``cancel()`` is true, so a caller
        waiting on a stage that is slow or stuck can still cancel)."""
        while True:
            self._check(cancel)
            try:
                q.put(item, timeout=POLL_S)
                return
            except queue.Full:
                continue

    def get(self, q: queue.Queue, cancel: Callable[[], bool] | None = None) -> Any:
        """``q.get()``, raising :class:`Stopped` as soon as the export stops (and
        :class:`~studio.errors.Cancelled` when ``cancel()`` is true)."""
        while True:
            self._check(cancel)
            try:
                return q.get(timeout=POLL_S)
            except queue.Empty:
                continue

    def _check(self, cancel: Callable[[], bool] | None) -> None:
        if self.stop.is_set():
            raise Stopped()
        if cancel is not None and cancel():
            raise Cancelled()

    def check(self) -> None:
        """Raise :class:`Stopped` if the export is stopping."""
        self._check(None)

    def wait(self, thread: threading.Thread, cancel: Callable[[], bool] | None = None) -> None:
        """Wait for ``thread`` to end, raising :class:`Stopped` if the export stops first
        (:class:`~studio.errors.Cancelled` when ``cancel()`` is true)."""
        while thread.is_alive():
            thread.join(POLL_S)
            if thread.is_alive():
                self._check(cancel)

    def join(self, timeout: float = 10.0) -> list[threading.Thread]:
        """Join every thread (sharing ``timeout`` seconds); returns those still alive."""
        import time

        end = time.monotonic() + timeout
        for t in self.threads:
            t.join(max(0.0, end - time.monotonic()))
        return [t for t in self.threads if t.is_alive()]


class Beside:
    """``fn()`` run in a daemon thread beside the caller's own work (e.g. the video opened
    while the model loads; PyAV's decoding and zlib's inflating release the GIL).

    :meth:`result` waits for it and returns its value or raises its error;
    :meth:`discard` waits for it and passes a value nobody will use to ``dispose`` (a
    reader to close), when the caller's own work failed first.
    """

    def __init__(self, fn: Callable[[], Any], name: str) -> None:
        self._value: Any = None
        self._error: BaseException | None = None

        def run() -> None:
            try:
                self._value = fn()
            except BaseException as e:  # noqa: BLE001 - handed to the caller by result()
                self._error = e

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def result(self) -> Any:
        self._thread.join()
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        return self._value

    def discard(self, dispose: Callable[[Any], None]) -> None:
        self._thread.join()
        if self._error is None and self._value is not None:
            dispose(self._value)
        self._value = self._error = None


HASH_BLOCK = 1 << 20
"""Bytes :class:`HashBeside` reads at a time (its stop flag is checked between blocks)."""


class HashBeside:
    """The SHA-256 of a file, computed in a daemon thread beside the export (hashlib
    releases the GIL over each block), so a long source's hash costs no wall time at the
    end; :meth:`stop` ends it within a block when the export fails or is cancelled.

    :meth:`result` waits for it and returns the hash (as
    :func:`studio.io.files.file_sha256` gives it), or raises that function's
    :class:`~studio.errors.StudioError` naming the file when it cannot be read.
    """

    def __init__(self, path: str | Path, name: str = "export-hash") -> None:
        self.path = Path(path)
        self._stop = threading.Event()
        self._beside = Beside(self._hash, name)

    def _hash(self) -> str | None:
        from studio.io.files import file_sha256

        return file_sha256(self.path, HASH_BLOCK, stop=self._stop.is_set)

    def result(self) -> str:
        value = self._beside.result()
        assert value is not None, "the hash was stopped"
        return value

    def stop(self) -> None:
        """Stop hashing (within one block) and wait for the thread to leave."""
        self._stop.set()
        self._beside.discard(lambda _: None)


def _open_writer(
    path: Path,
    rate,
    size,
    s: ExportSettings,
    audio_from,
    notes: list[str],
    rotation: int = 0,
    colour=None,
):
    """A :class:`VideoWriter` with x264's CPU flags pinned (``reproducible``), so the same
    inputs give the same file. ``rotation``: the canvas video's display rotation (a phone
    video's tag), carried over so the stimulus plays upright as its source does.
    ``colour``: the source's :class:`~studio.io.video.VideoColour` when its yuv planes pass
    through (the file is tagged as the source is); None: BT.601, as the RGB path wrote."""
    from studio.io.video import VideoWriter

    w = VideoWriter(
        path,
        rate,
        size[0],
        size[1],
        crf=s.crf,
        audio_from=audio_from,
        preset=s.preset,
        rotation=rotation,
        colour=colour,
    )
    if w.x264_asm is None:
        notes.append("the encoder's CPU flags could not be pinned: re-exports may differ slightly")
    return w, w.x264_asm


__all__ = ["END", "POLL_S", "Beside", "HashBeside", "Stages", "Stopped", "StuckStage"]
