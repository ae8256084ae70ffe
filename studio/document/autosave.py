"""Autosave and crash recovery.

An :class:`Autosaver` keeps ``<directory>/<session-id>.autosave.json`` (+ ``.npz``) up to
date with a document that has unsaved changes, and holds ``<session-id>.lock`` (the
process id) while the session runs. The snapshot is taken on the caller's thread — call
:meth:`Autosaver.tick` from the GUI thread, e.g. from a ``QTimer`` every second; it does
nothing until ``interval_s`` has passed and the document changed — and written on a
worker thread, so the GUI never waits for the disk.

On a clean close (:meth:`Autosaver.close`) the autosave and the lock are removed. After a
crash they stay; on the next start :func:`find_recoverable` lists autosaves whose lock
names a process that is no longer running, and :func:`recover` opens one as a document
(dirty, with the project path of the crashed session) for the user to save.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from studio.document.document import Document, ModelLoader
from studio.document.project import (
    BACKUP_SUFFIX,
    ProjectSnapshot,
    project_paths,
    read_project,
    snapshot,
    write_snapshot,
)
from studio.errors import FileWriteError, ProjectFileError
from studio.io.atomic import write_error, write_json_atomic

AUTOSAVE_SUFFIX = ".autosave.json"
LOCK_SUFFIX = ".lock"
LOCK_FORMAT = "studio-autosave-lock"

__all__ = [
    "Autosaver",
    "Recoverable",
    "default_autosave_dir",
    "find_recoverable",
    "recover",
    "discard_recoverable",
]


def default_autosave_dir() -> Path:
    """Where autosaves go by default: a per-user state directory."""
    if sys.platform == "win32":
        root = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
        return root / "StimulusStudio" / "autosave"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Application Support" / "StimulusStudio" / "autosave"
    root = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
    return root / "stimulus-studio" / "autosave"


# ====================================================================== process liveness
def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _process_start(pid: int) -> str | None:
    """The start time of ``pid`` (Linux clock ticks since boot), to tell a reused pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat[stat.rindex(")") + 2 :].split()[19]
    except (OSError, ValueError, IndexError):
        return None


def _pid_running(pid: int) -> bool:
    if pid <= 0:
        return False
    if sys.platform == "win32":  # os.kill would terminate the process on Windows
        import ctypes

        kernel32 = ctypes.windll.kernel32  # type: ignore[attr-defined]
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return False
        code = ctypes.c_ulong()
        ok = kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
        kernel32.CloseHandle(handle)
        return bool(ok) and code.value == 259  # STILL_ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: alive
    except OSError:
        return False
    return True


def _lock_info() -> dict[str, Any]:
    pid = os.getpid()
    return {
        "format": LOCK_FORMAT,
        "version": 1,
        "pid": pid,
        "host": socket.gethostname(),
        "boot_id": _boot_id(),
        "process_start": _process_start(pid),
        "created": time.time(),
    }


def _lock_alive(lock_path: Path) -> bool:
    """True while the process that wrote ``lock_path`` may still be running.

    A missing or unreadable lock counts as dead. A lock from another host counts as alive
    (we cannot check; that machine will offer the recovery).
    """
    try:
        info = json.loads(lock_path.read_text(encoding="utf-8"))
        pid = int(info["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    host = info.get("host")
    if host and host != socket.gethostname():
        return True
    boot = info.get("boot_id")
    if boot and _boot_id() and boot != _boot_id():
        return False  # written before a reboot
    if not _pid_running(pid):
        return False
    start = info.get("process_start")
    now_start = _process_start(pid)
    if start and now_start and start != now_start:
        return False  # the pid was reused by another process
    return True


# ====================================================================== the autosaver
class Autosaver:
    """Autosave one document in the background.

    Parameters
    ----------
    document : Document
    directory : path
        Where the autosave and lock files go (created if needed).
    interval_s : float
        Minimum seconds between two autosaves.
    session_id : str, optional
        Names the files; a new unique one by default.
    clock : callable
        Monotonic seconds (injectable for tests).
    on_error : callable, optional
        ``on_error(exc)`` when a background write fails. Called on the worker thread:
        a Qt caller must hand it to the GUI thread (a queued signal).

    Attributes
    ----------
    last_error : Exception or None
        The last write failure (cleared by the next successful write).
    n_saved : int
        Autosaves written so far.
    """

    def __init__(
        self,
        document: Document,
        directory: str | os.PathLike,
        interval_s: float = 60.0,
        *,
        session_id: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_error: Callable[[BaseException], None] | None = None,
    ):
        self.document = document
        self.directory = Path(directory)
        self.interval_s = float(interval_s)
        self.session_id = session_id or (
            time.strftime("%Y%m%d-%H%M%S") + "-" + uuid.uuid4().hex[:8]
        )
        self._clock = clock
        self.on_error = on_error
        self.last_error: BaseException | None = None
        self.n_saved = 0
        self.json_path = self.directory / f"{self.session_id}{AUTOSAVE_SUFFIX}"
        self.npz_path = project_paths(self.json_path)[1]
        self.lock_path = self.directory / f"{self.session_id}{LOCK_SUFFIX}"
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.lock_path, _lock_info())
        except OSError as e:
            # an autosave folder that cannot be written (a full disk, no permission) must
            # not stop the session: the failure is reported, and each tick tries again
            self.last_error = e if isinstance(e, FileWriteError) else write_error(self.directory, e)
            if on_error is not None:
                with contextlib.suppress(Exception):
                    on_error(self.last_error)
        # a recovered document is dirty already: autosave it at the first tick
        self._saved_revision: int | None = None if document.dirty else document.revision
        self._last_tick = -float("inf") if document.dirty else clock()
        self._cond = threading.Condition()
        self._job: tuple[str, Any] | None = None
        self._busy = False
        self._stop = False
        self._closed = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ GUI-thread side
    def tick(self) -> bool:
        """Autosave if ``interval_s`` has passed since the last one and the document
        changed since. Call often from the document's thread; returns True if a write (or
        the removal of an autosave made stale by a save) was queued."""
        now = self._clock()
        if now - self._last_tick < self.interval_s:
            return False
        queued = self.save_now()
        if queued:
            self._last_tick = now
        return queued

    def save_now(self) -> bool:
        """Snapshot now (if the document changed since the last autosave) and queue the
        write, ignoring the interval. Returns True if something was queued."""
        if self._closed:
            raise RuntimeError("this Autosaver is closed")
        doc = self.document
        rev = doc.revision
        if rev == self._saved_revision:
            return False
        self._saved_revision = rev
        if doc.dirty:
            snap = snapshot(doc)
            self._queue(("write", (snap, rev)))
        else:  # the session equals its project file: nothing to recover
            self._queue(("remove", rev))
        return True

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until queued writes are done; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._job is None and not self._busy, timeout)

    def close(self, keep: bool = False) -> None:
        """Stop the worker; remove the autosave and the lock (a clean close). With
        ``keep=True`` the files stay (the lock too), as after a crash."""
        if self._closed:
            return
        self._closed = True
        with self._cond:
            self._stop = True
            if not keep:
                self._job = None  # drop pending work: the user saved or discarded
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
        if not keep:
            _remove_files(self.json_path)
            with contextlib.suppress(FileNotFoundError):
                self.lock_path.unlink()

    def __enter__(self) -> Autosaver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ worker side
    def _queue(self, job: tuple[str, Any]) -> None:
        with self._cond:
            self._job = job  # a newer snapshot replaces one not yet written
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name=f"autosave-{self.session_id}", daemon=True
                )
                self._thread.start()
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._job is not None or self._stop)
                job, self._job = self._job, None
                if job is None:  # stopping and nothing left
                    self._cond.notify_all()
                    return
                self._busy = True
            try:
                kind, arg = job
                if kind == "write":
                    snap, _rev = arg
                    self._write(snap)
                    self.n_saved += 1
                else:
                    _remove_files(self.json_path)
                self.last_error = None
            except Exception as e:  # keep running: the next tick tries again
                self.last_error = e
                with self._cond:
                    self._saved_revision = None
                if self.on_error is not None:
                    with contextlib.suppress(Exception):
                        self.on_error(e)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _write(self, snap: ProjectSnapshot) -> None:
        if not self.lock_path.exists():  # (its first write failed)
            try:
                self.directory.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise write_error(self.directory, e) from None
            write_json_atomic(self.lock_path, _lock_info())
        recovery = {
            "session_id": self.session_id,
            "project_path": None if snap.project_path is None else str(snap.project_path),
            "saved_at": time.time(),
            "pid": os.getpid(),
        }
        write_snapshot(snap, self.json_path, relative_paths=False, extra={"recovery": recovery})


def _remove_files(json_path: Path) -> None:
    j, npz = project_paths(json_path)
    for p in (j, npz, npz.with_name(npz.name + BACKUP_SUFFIX)):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


# ====================================================================== recovery
@dataclass(frozen=True)
class Recoverable:
    """An autosave left by a session that did not close cleanly.

    Attributes
    ----------
    path : Path
        The autosave JSON (pass it to :func:`recover` or :func:`discard_recoverable`).
    session_id : str
    project_path : Path or None
        The project the crashed session was editing (None if it was untitled).
    saved_at : float
        When the autosave was written (seconds since the epoch).
    """

    path: Path
    session_id: str
    project_path: Path | None
    saved_at: float


def find_recoverable(directory: str | os.PathLike) -> list[Recoverable]:
    """Autosaves in ``directory`` whose session is not running any more, newest first.

    A session counts as running while its lock names a live process on this machine
    (same pid, same process start time). Sessions of this very process are running.
    """
    d = Path(directory)
    if not d.is_dir():
        return []
    found = []
    for j in d.glob(f"*{AUTOSAVE_SUFFIX}"):
        session = j.name[: -len(AUTOSAVE_SUFFIX)]
        if _lock_alive(d / f"{session}{LOCK_SUFFIX}"):
            continue
        project_path = None
        saved_at = j.stat().st_mtime
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            rec = json.loads(j.read_text(encoding="utf-8")).get("recovery", {})
            if rec.get("project_path"):
                project_path = Path(rec["project_path"])
            saved_at = float(rec.get("saved_at", saved_at))
        found.append(Recoverable(j, session, project_path, saved_at))
    found.sort(key=lambda r: r.saved_at, reverse=True)
    return found


def recover(
    path: str | os.PathLike | Recoverable, *, model_loader: ModelLoader | None = None
) -> Document:
    """Open an autosave as a document: dirty (it is not saved anywhere yet), with the path
    of the project the crashed session was editing. The autosave files are left alone;
    remove them with :func:`discard_recoverable` once the user has saved or declined."""
    p = path.path if isinstance(path, Recoverable) else Path(path)
    doc, meta = read_project(p, model_loader=model_loader)
    rec = meta.get("recovery")
    project_path = None
    if isinstance(rec, dict) and isinstance(rec.get("project_path"), str):
        project_path = Path(rec["project_path"])
    doc._set_path(project_path)
    doc.undo_stack.set_unclean()
    return doc


def discard_recoverable(path: str | os.PathLike | Recoverable) -> None:
    """Delete an autosave (JSON, arrays) and its lock. Refused while its session runs."""
    p = path.path if isinstance(path, Recoverable) else Path(path)
    if not p.name.endswith(AUTOSAVE_SUFFIX):
        raise ProjectFileError(f"not an autosave (expected a name ending {AUTOSAVE_SUFFIX})", p)
    lock = p.with_name(p.name[: -len(AUTOSAVE_SUFFIX)] + LOCK_SUFFIX)
    if _lock_alive(lock):
        raise ProjectFileError("this autosave belongs to a session that is still running", p)
    _remove_files(p)
    with contextlib.suppress(FileNotFoundError):
        lock.unlink()
