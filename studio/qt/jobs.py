"""Long jobs on worker threads, reported back to the GUI thread.

A job is a plain function of the pipeline's shape, ``fn(**kwargs, progress=cb, cancel=flag)``
(docs/dev/CONVENTIONS.md): it calls ``progress(done, total)`` now and then, checks
``cancel()`` and raises :class:`studio.errors.Cancelled` when asked to stop. The
:class:`JobRunner` runs it on a ``QThreadPool`` thread and turns its progress, result and
failure into signals delivered on the GUI thread::

    ctx.jobs.start("Build model", build_aam_job, images=..., on_done=self._on_built)

Worker functions must not touch widgets or the document; they return a result and the
``on_done`` callback (GUI thread) applies it through the document's methods.
"""

from __future__ import annotations

import itertools
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any, TypeVar

from PySide6.QtCore import QCoreApplication, QObject, QRunnable, Qt, QThread, QThreadPool, Signal

from studio.errors import Cancelled

T = TypeVar("T")

_PROGRESS_INTERVAL_S = 0.05  # at most ~20 progress signals a second per job


class Job:
    """Handle of a started job.

    Attributes
    ----------
    name : str
        What the user sees in the status bar ("Build model").
    is_running : bool
        True until the job finished, failed or was cancelled (as seen on the GUI thread).
    """

    def __init__(self, name: str, job_id: int):
        self.name = name
        self.id = job_id
        self._cancel = threading.Event()
        self._running = True
        self.progress: tuple[int, int] = (0, 0)
        self.result: Any = None
        self.error: BaseException | None = None
        self.cancelled = False

    def cancel(self) -> None:
        """Ask the job to stop (it stops at its next ``cancel()`` check)."""
        self._cancel.set()

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    @property
    def is_running(self) -> bool:
        return self._running

    def __repr__(self) -> str:
        state = "running" if self._running else "done"
        return f"<Job {self.name!r} {state}>"


class _Bridge(QObject):
    """Lives on the GUI thread; the worker emits, the runner's slots receive (queued)."""

    progress = Signal(int, int, int)  # job id, done, total
    done = Signal(int, object)  # job id, result
    error = Signal(int, object, str)  # job id, exception, traceback text
    cancelled = Signal(int)


class _Runnable(QRunnable):
    def __init__(self, job: Job, fn: Callable[..., Any], kwargs: dict, bridge: _Bridge):
        super().__init__()
        self.setAutoDelete(True)
        self._job, self._fn, self._kwargs, self._bridge = job, fn, kwargs, bridge
        self._last = 0.0

    def _progress(self, done: int, total: int) -> None:
        now = time.monotonic()
        if done >= total or now - self._last >= _PROGRESS_INTERVAL_S:
            self._last = now
            self._bridge.progress.emit(self._job.id, int(done), int(total))

    def run(self) -> None:  # worker thread
        job = self._job
        try:
            if job.cancel_requested:
                raise Cancelled()
            result = self._fn(**self._kwargs, progress=self._progress, cancel=job._cancel.is_set)
        except Cancelled:
            self._bridge.cancelled.emit(job.id)
        except BaseException as e:  # noqa: BLE001 - reported to the GUI thread
            self._bridge.error.emit(job.id, e, traceback.format_exc())
        else:
            self._bridge.done.emit(job.id, result)


class JobRunner(QObject):
    """Runs jobs on a thread pool; signals and callbacks arrive on the GUI thread.

    Signals
    -------
    started(name), progress(name, done, total), finished(name), failed(name, message)
        ``finished`` is emitted for a job that completed or was cancelled; ``failed`` for
        one that raised (after its ``on_error``).
    """

    started = Signal(str)
    progress = Signal(str, int, int)
    finished = Signal(str)
    failed = Signal(str, str)

    def __init__(self, parent: QObject | None = None, max_threads: int | None = None):
        super().__init__(parent)
        self._pool = QThreadPool(self)
        if max_threads is not None:
            self._pool.setMaxThreadCount(int(max_threads))
        self._bridge = _Bridge(self)
        q = Qt.ConnectionType.QueuedConnection
        self._bridge.progress.connect(self._on_progress, q)
        self._bridge.done.connect(self._on_done, q)
        self._bridge.error.connect(self._on_error, q)
        self._bridge.cancelled.connect(self._on_cancelled, q)
        self._ids = itertools.count(1)
        self._jobs: dict[int, tuple[Job, Callable | None, Callable | None]] = {}
        self._on_end: dict[int, Callable[[Job], None]] = {}

    # ------------------------------------------------------------------ API
    def start(
        self,
        name: str,
        fn: Callable[..., T],
        *,
        on_done: Callable[[T], None] | None = None,
        on_error: Callable[[BaseException], None] | None = None,
        on_end: Callable[[Job], None] | None = None,
        **kwargs: Any,
    ) -> Job:
        """Run ``fn(**kwargs, progress=cb, cancel=flag)`` on a worker thread.

        ``on_done(result)`` / ``on_error(exc)`` run on the GUI thread. A job that raises
        :class:`~studio.errors.Cancelled` calls neither; ``finished`` is emitted; so does a
        job asked to cancel that returned anyway (its ``result`` is on the Job: what a
        job stopped early kept). ``on_end(job)`` runs last whatever happened (done, failed
        or cancelled): the place to undo a busy state.
        """
        job = Job(name, next(self._ids))
        self._jobs[job.id] = (job, on_done, on_error)
        if on_end is not None:
            self._on_end[job.id] = on_end
        self.started.emit(name)
        self._pool.start(_Runnable(job, fn, kwargs, self._bridge))
        return job

    def running(self) -> list[str]:
        """Names of the jobs still running, oldest first."""
        return [j.name for j, _, _ in self._jobs.values()]

    def jobs(self) -> list[Job]:
        """Handles of the jobs still running, oldest first."""
        return [j for j, _, _ in self._jobs.values()]

    def cancel_all(self) -> None:
        for j, _, _ in list(self._jobs.values()):
            j.cancel()

    def wait_all(self, timeout_s: float = 30.0) -> bool:
        """Process events until no job is running (their callbacks have run); False on
        timeout. For tests and for shutting down."""
        deadline = time.monotonic() + float(timeout_s)
        app = QCoreApplication.instance()
        while True:
            if app is not None:
                QCoreApplication.processEvents()
            if not self._jobs:
                if app is not None:
                    QCoreApplication.processEvents()  # anything the callbacks queued
                return True
            if time.monotonic() > deadline:
                return False
            QThread.msleep(5)

    # ------------------------------------------------------------------ slots (GUI thread)
    def _on_progress(self, job_id: int, done: int, total: int) -> None:
        entry = self._jobs.get(job_id)
        if entry is None:
            return
        entry[0].progress = (done, total)
        self.progress.emit(entry[0].name, done, total)

    def _finish(self, job_id: int) -> tuple[Job, Callable | None, Callable | None] | None:
        entry = self._jobs.pop(job_id, None)
        if entry is not None:
            entry[0]._running = False
        return entry

    def _ended(self, job: Job) -> None:
        on_end = self._on_end.pop(job.id, None)
        if on_end is not None:
            on_end(job)

    def _on_done(self, job_id: int, result: object) -> None:
        entry = self._finish(job_id)
        if entry is None:
            return
        job, on_done, _ = entry
        job.result = result
        try:
            if on_done is not None and not job.cancel_requested:
                on_done(result)
        finally:
            try:
                self._ended(job)
            finally:
                self.finished.emit(job.name)

    def _on_cancelled(self, job_id: int) -> None:
        entry = self._finish(job_id)
        if entry is None:
            return
        entry[0].cancelled = True
        try:
            self._ended(entry[0])
        finally:
            self.finished.emit(entry[0].name)

    def _on_error(self, job_id: int, exc: BaseException, tb: str) -> None:
        entry = self._finish(job_id)
        if entry is None:
            return
        job, _, on_error = entry
        job.error = exc
        try:  # kept for report_error's details section
            exc.__studio_traceback__ = tb  # type: ignore[attr-defined]
        except AttributeError:
            pass
        try:
            if on_error is not None:
                on_error(exc)
        finally:
            try:
                self._ended(job)
            finally:
                self.failed.emit(job.name, str(exc) or type(exc).__name__)
