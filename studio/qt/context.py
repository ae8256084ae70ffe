"""What every panel is given: the document, the job runner, and shared services.

``StudioContext`` follows docs/dev/QT_SPEC.md. Panels keep no state of their own: they read
``ctx.document``, subscribe to its events, and change it only through its methods.

When the main window opens another session (File > New / Open, crash recovery) it calls
:meth:`StudioContext.set_document`, which emits ``document_replaced``; the main window then
rebuilds the panels on the new document, so a panel may keep ``self.doc = ctx.document``
for its whole life.
"""

from __future__ import annotations

import logging
import traceback
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QObject, Signal
from PySide6.QtWidgets import QApplication, QMessageBox, QWidget

from studio.document import Document
from studio.errors import StudioError
from studio.io.model_file import load_model
from studio.io.video import VideoReader

log = logging.getLogger(__name__)


class CpuRenderer:
    """The CPU renderer behind :class:`studio.render.gl.GLRenderer`'s API
    (``set_mesh``, ``set_texture``, ``render``, ``render_composited``, ``release``), used
    when no OpenGL context can be made. Same conventions, same results (it is the oracle)."""

    gl_renderer = "CPU (studio.core.render_cpu)"

    def __init__(self, width: int, height: int, background=(0, 0, 0)):
        if width <= 0 or height <= 0:
            raise ValueError(f"frame size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.background = tuple(int(c) for c in background)
        self._tex_points: np.ndarray | None = None
        self._triangles: np.ndarray | None = None
        self._texture: np.ndarray | None = None

    def set_mesh(self, tex_points: np.ndarray, triangles: np.ndarray) -> None:
        self._tex_points = np.asarray(tex_points, np.float64)
        self._triangles = np.asarray(triangles, np.int32)

    def set_texture(self, texture: np.ndarray, tex_mask: np.ndarray | None = None) -> None:
        from studio.core.render_cpu import prepare_texture

        self._texture = prepare_texture(texture, tex_mask)

    def _check(self) -> None:
        if self._tex_points is None or self._texture is None:
            raise RuntimeError("set_mesh and set_texture before rendering")

    def render(self, dst_points, frame=None, dtype=np.float32):
        from studio.core.render_cpu import render_face

        self._check()
        rgb, cov = render_face(
            self._texture, self._tex_points, self._triangles, dst_points, (self.height, self.width)
        )
        if frame is not None:
            base = np.asarray(frame).astype(np.float32) / 255.0
            inside = cov > 0.5
            base[inside] = rgb[inside]
            rgb = base
        if np.dtype(dtype) == np.uint8:
            rgb = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return rgb, cov

    def render_composited(
        self,
        dst_points,
        frame,
        feather_px: float = 4.0,
        colour_match: str = "none",
        band_px: float | None = None,
        background=None,
    ) -> np.ndarray:
        from studio.core.render_cpu import render_composited

        self._check()
        if frame is None and background is None:
            background = self.background
        return render_composited(
            self._texture,
            self._tex_points,
            self._triangles,
            dst_points,
            frame,
            feather_px=feather_px,
            colour_match=colour_match,  # type: ignore[arg-type]
            background=background,
            out_shape=(self.height, self.width, 3),
            band_px=band_px,
        )

    def release(self) -> None:
        self._texture = None

    def __enter__(self) -> CpuRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def error_text(exc: BaseException) -> tuple[str, str]:
    """``(message, details)`` for showing ``exc`` to a user: a StudioError's own message
    and no details; anything else a short sentence and the traceback as details."""
    if isinstance(exc, StudioError):
        return str(exc), ""
    tb = getattr(exc, "__studio_traceback__", None) or "".join(
        traceback.format_exception(type(exc), exc, exc.__traceback__)
    )
    short = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if len(short) > 200:
        short = short[:200] + "..."
    msg = f"Something went wrong ({type(exc).__name__}{': ' + short if short else ''})."
    msg += "\nYour session is unaffected; the details below help to report the problem."
    return msg, tb


class StudioContext(QObject):
    """The document, the job runner and shared services (docs/dev/QT_SPEC.md).

    Parameters
    ----------
    document : Document, optional
        A new empty one (iBUG-68 template) by default.
    show_dialogs : bool
        Show error message boxes (False in tests: errors are only signalled and logged).

    Signals
    -------
    status_message(text, timeout_ms)
        Shown in the main window's status bar.
    error_reported(title, message, details)
        Every :meth:`report_error`, whether or not a dialog is shown.
    document_replaced(document)
        :meth:`set_document` installed another session.
    """

    status_message = Signal(str, int)
    error_reported = Signal(str, str, str)
    document_replaced = Signal(object)

    def __init__(
        self,
        document: Document | None = None,
        *,
        show_dialogs: bool = True,
        parent: QObject | None = None,
    ):
        super().__init__(parent)
        from studio.qt.jobs import JobRunner

        self.jobs = JobRunner(self)
        self.show_dialogs = show_dialogs
        self.dialog_parent: QWidget | None = None
        self._videos: dict[str, tuple[Path, VideoReader]] = {}
        self._gl_ok: bool | None = None
        self.document: Document = self._prepare(document or Document())

    # ------------------------------------------------------------------ the document
    def _prepare(self, doc: Document) -> Document:
        # models load lazily, and must be built on the session's template
        doc.set_model_loader(lambda path, d=doc: load_model(path, template=d.template))
        doc.connect("clips_changed", self._on_clips_changed)
        return doc

    def set_document(self, document: Document) -> None:
        """Install another session (cancels running jobs, closes cached videos)."""
        old = self.document
        self.jobs.cancel_all()
        self.jobs.wait_all(10.0)
        old.disconnect("clips_changed", self._on_clips_changed)
        self.close_videos()
        self.document = self._prepare(document)
        self.document_replaced.emit(self.document)

    def _on_clips_changed(self, event) -> None:
        if event.action in ("removed", "changed"):
            entry = self._videos.get(event.clip_id)
            if entry is not None and (
                event.action == "removed" or self.document.clip(event.clip_id).path != entry[0]
            ):
                self._videos.pop(event.clip_id)[1].close()

    # ------------------------------------------------------------------ services
    def video(self, clip_id: str) -> VideoReader:
        """The clip's video, opened on first use and kept open (GUI thread only: a worker
        thread opens its own ``VideoReader(clip.path)``). Raises VideoError."""
        clip = self.document.clip(clip_id)
        entry = self._videos.get(clip_id)
        if entry is not None and entry[0] == clip.path:
            return entry[1]
        if entry is not None:
            entry[1].close()
        reader = VideoReader(clip.path)
        self._videos[clip_id] = (clip.path, reader)
        return reader

    def close_videos(self) -> None:
        for _, r in self._videos.values():
            r.close()
        self._videos.clear()

    def model(self, name: str | None = None) -> Any:
        """The loaded model ``name`` (default: the current model), or None when there is no
        current model. Raises the loader's errors (ModelFileError) for a bad file."""
        name = name or self.document.current_model
        if name is None or name not in self.document.models:
            return None
        return self.document.load_model(name)

    def renderer(self, width: int, height: int) -> Any:
        """A face renderer of frame size ``width x height``: the moderngl
        :class:`~studio.render.gl.GLRenderer` on a standalone EGL context when one can be
        made, else a :class:`CpuRenderer` with the same API. The caller releases it.
        GL contexts belong to the thread that made them: call this on the thread that
        renders."""
        if self._gl_ok is not False:
            try:
                from studio.render.gl import GLRenderer

                r = GLRenderer(width, height)
                self._gl_ok = True
                return r
            except Exception as e:  # noqa: BLE001 - no EGL, no driver, no moderngl
                if self._gl_ok is None:
                    log.info("OpenGL rendering unavailable (%s); using the CPU renderer", e)
                self._gl_ok = False
        return CpuRenderer(width, height)

    def status(self, text: str, timeout_ms: int = 5000) -> None:
        self.status_message.emit(text, int(timeout_ms))

    def report_error(self, title: str, exc: BaseException) -> None:
        """Tell the user: a StudioError by its message; anything else by a short message
        with the traceback in an expandable details section (never a bare traceback)."""
        message, details = error_text(exc)
        if details:
            log.error("%s: %s\n%s", title, message, details)
        else:
            log.warning("%s: %s", title, message)
        self.error_reported.emit(title, message, details)
        if not self.show_dialogs or QApplication.instance() is None:
            return
        box = QMessageBox(self.dialog_parent or QApplication.activeWindow())
        box.setIcon(QMessageBox.Icon.Critical if details else QMessageBox.Icon.Warning)
        box.setWindowTitle(title)
        box.setText(title)
        box.setInformativeText(message)
        if details:
            box.setDetailedText(details)
        box.exec()
