"""Tracking preview: track a clip, play it back with the fitted mesh, and see the face
re-rendered (gain 1) and manipulated (the document's current settings) side by side.

The panel keeps no state of its own: the clip, the frame, the track and the manipulation
are the document's. It redraws in ``_on_<thing>_changed`` and coalesces every redraw into
one per event-loop iteration (a zero-interval single-shot timer), so a slider drag in the
Parameters panel costs one render per value however many events it emits.

The preview shows exactly the exported pixels: each view renders through the export's own
per-frame renderer (:class:`studio.pipeline.export.frame.FrameRenderer`, the one compositor
in :mod:`studio.render.compositor`) with the settings the Export panel would export with
(:func:`studio.qt.panels.export.export_settings_of`: the manipulation, the render mode --
"video pixels" or "model only", one choice shared with the Export panel --, the background
and the renderer), from the track's points as the export reads them from the track file.
A gain change costs one new manipulation pipeline (the copy/map transfer of a model pair
is prepared once) and one render; smoothing and a delay are stepped over the frames before
the shown one, as the export steps them.

Playback keeps the clip's rate: each tick shows the frame the clip's clock says is due, so
a render slower than the frame time drops frames (the rate reached and the frames dropped
are shown) instead of playing the clip in slow motion.
"""

from __future__ import annotations

import html
import logging
import re
import time
from collections import OrderedDict, deque
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QPointF, Qt, QTimer
from PySide6.QtGui import QFontMetricsF
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QHBoxLayout,
    QLabel,
    QProgressBar,
    QPushButton,
    QSizePolicy,
    QSlider,
    QSpinBox,
    QSplitter,
    QStyle,
    QVBoxLayout,
    QWidget,
)

from studio.document import Track as DocTrack
from studio.errors import StudioError
from studio.qt.panels.export import FORM_PANEL, export_settings_of, form_options
from studio.qt.widgets import ResultLine

log = logging.getLogger(__name__)

LOST_BRUSH = (220, 50, 50, 110)
MESH_PEN_OK = (80, 230, 120, 200)
MESH_PEN_LOST = (240, 70, 70, 220)


# ============================================================================ the tracking job


def colour_appearance(
    video_path: str,
    model: Any,
    points: np.ndarray,
    success: np.ndarray,
    progress: Any = None,
    cancel: Any = None,
) -> np.ndarray:
    """(n_frames, n_appearance_modes) colour appearance parameters (sd) of every frame under
    its tracked points, projected by the export's own projector
    (:class:`studio.pipeline.export.frame.FaceBoxProjector`, the same class, so the
    preview's smoothing and delay step the values the export steps); zeros where the fit
    failed. Raises :class:`studio.errors.Cancelled` when ``cancel()``."""
    from studio.errors import Cancelled
    from studio.io.video import VideoReader
    from studio.pipeline.export.frame import FaceBoxProjector

    project = FaceBoxProjector(model)
    n = len(points)
    out = np.zeros((n, model.n_appearance_modes))
    ok = np.asarray(success, bool) & np.all(np.isfinite(points.reshape(n, -1)), axis=1)
    with VideoReader(video_path) as video:
        for i, _, frame in video.frames(0, n):
            if cancel is not None and cancel():
                raise Cancelled()
            if ok[i]:
                out[i] = project(frame, points[i])
            if progress is not None:
                progress(i + 1, n)
    return out


def track_clip_job(
    video_path: str,
    model: Any,
    model_name: str,
    init_points: np.ndarray | None = None,
    progress: Any = None,
    cancel: Any = None,
) -> DocTrack:
    """Worker-thread job: track ``video_path`` with ``model`` and return the document's
    :class:`~studio.document.Track` (converted by
    :func:`studio.pipeline.track.track_to_document`), with the colour appearance
    parameters of every frame filled in, so the preview's smoothing and delay act on the
    appearance exactly as the export's do. Progress runs over both passes (2 x frames).

    ``init_points`` (n_points, 2): the face in frame 0 (e.g. its labelled landmarks); the
    face detector finds it when None."""
    from studio.errors import Cancelled
    from studio.pipeline.track import track_to_document, track_video

    n_total = [0]

    def first(done: int, total: int) -> None:
        n_total[0] = total
        if progress is not None:
            progress(done, 2 * total)

    result = track_video(video_path, model, init_points=init_points, progress=first, cancel=cancel)
    if result.meta.get("cancelled"):
        raise Cancelled()
    track = track_to_document(result, model_name)
    n = track.n_frames

    def second(done: int, total: int) -> None:
        if progress is not None:
            progress(n + done, 2 * n)

    # at the points as the export reads them from the track's file (track_points)
    pts, _ = track_points(track)
    lam = colour_appearance(video_path, model, pts, track.success, second, cancel)
    return DocTrack(
        points=track.points,
        success=track.success,
        residual=track.residual,
        shape_params=track.shape_params,
        appearance_params=lam,
        pose=track.pose,
        model=model_name,
    )


# ============================================================================ the preview engine


def track_points(track: DocTrack) -> tuple[np.ndarray, np.ndarray]:
    """``(points, ok)`` of a document track as the export reads them: the points the track
    file written for a window export holds (4 decimals of a pixel,
    :func:`studio.pipeline.track.write_track_csv`), NaN-free rows where ``ok``."""
    pts = np.round(np.asarray(track.points, dtype=np.float64), 4)
    n = len(pts)
    ok = np.asarray(track.success, dtype=bool) & np.all(np.isfinite(pts.reshape(n, -1)), axis=1)
    return pts, ok


class _Stream:
    """One :class:`~studio.pipeline.export.frame.FrameRenderer` and where its manipulation
    stream is: frames stepped so far (smoothing and the delay make frame ``i`` depend on
    the frames before it; the export steps every tracked frame from 0)."""

    def __init__(self, fr: Any, key: tuple):
        self.fr = fr
        self.key = key
        self.manip: Any = None  # the document's Manipulation the pipeline was made for
        self.last = -1  # last frame index stepped


class PreviewEngine:
    """The exported pixels of a frame, for the preview; no widgets.

    Each view renders through the export's own per-frame renderer,
    :class:`studio.pipeline.export.frame.FrameRenderer`, built with the settings the export
    would use (:func:`studio.qt.panels.export.export_settings_of`: the manipulation and the
    export form's render mode, background and renderer), from the track's points as the
    export reads them (:func:`track_points`). So the manipulated view is the exported frame
    (up to the video coding), in either render mode.

    Caches: one FrameRenderer per view and (model, target, render options, frame size);
    its manipulation pipeline is remade when the document's manipulation changes (a copy
    or map's transfer is prepared once per model pair and passed in, ``_transfers``); the
    track's reference pose per track. With smoothing or a delay the stream is stepped from
    the last frame it saw (or from frame 0 after a jump back), as the export steps it.
    ``renders`` counts rendered frames.
    """

    def __init__(self, ctx: Any):
        self.ctx = ctx
        self._streams: dict[str, _Stream] = {}
        self._transfers: OrderedDict[tuple, Any] = OrderedDict()
        self._refs: tuple[Any, Any, Any] | None = None  # (track, model, reference)
        self._lam: dict[tuple, np.ndarray] = {}
        self.renders = 0
        self.notes: list[str] = []

    # ------------------------------------------------------------------ caches
    def reference(self, track: DocTrack, model: Any) -> np.ndarray | None:
        """The pose gain's reference pose of ``track`` (the export's
        :func:`~studio.pipeline.export.frame.track_reference`)."""
        from studio.pipeline.export.frame import track_reference

        if self._refs is None or self._refs[0] is not track or self._refs[1] is not model:
            pts, ok = track_points(track)
            self._refs = (track, model, track_reference(model, pts, ok))
        return self._refs[2]

    def _transfer(self, model: Any, manip: Any, target: Any) -> Any:
        if manip.transfer_target is None or target is None:
            return None
        key = (id(model), id(target), manip.transfer_mode)
        hit = self._transfers.get(key)
        if hit is not None and hit[0] is model and hit[1] is target:
            self._transfers.move_to_end(key)
            return hit[2]
        return None

    def _keep_transfer(self, model: Any, manip: Any, target: Any, transfer: Any) -> None:
        if manip.transfer_target is None or target is None or transfer is None:
            return
        self._transfers[(id(model), id(target), manip.transfer_mode)] = (model, target, transfer)
        while len(self._transfers) > 6:
            self._transfers.popitem(last=False)

    def stream(
        self,
        view: str,
        model: Any,
        settings: dict,
        manip: Any,
        target: Any,
        size: tuple[int, int],
        fps: float,
        reference: np.ndarray | None,
        renderer: str,
    ) -> _Stream:
        """The FrameRenderer of ``view`` for these inputs, its pipeline on ``manip``."""
        from studio.core.manipulate import ManipulationPipeline
        from studio.pipeline.export.frame import FrameRenderer
        from studio.pipeline.export.settings import ExportSettings

        s = ExportSettings.coerce(settings)
        transfer = manip.transfer_target is not None
        key = (
            id(model),
            id(target) if transfer else None,
            (manip.transfer_target, manip.transfer_mode) if transfer else None,
            s.render,
            s.background,
            tuple(s.background_colour),
            s.feather_px,
            s.colour_match,
            s.detail,
            tuple(size),
            float(fps),
            None if reference is None else tuple(np.round(reference, 12)),
            renderer,
        )
        st = self._streams.get(view)
        if st is not None and st.key == key:
            if st.manip is not manip:  # a gain, an offset ...: a new pipeline, same drawing
                st.fr.settings = s
                st.fr.pipe = ManipulationPipeline(
                    model,
                    s.manipulation,
                    target if transfer else None,
                    fps=fps,
                    reference=reference,
                    transfer=self._transfer(model, manip, target),
                )
                self._keep_transfer(model, manip, target, st.fr.pipe.state.transfer)
                st.manip, st.last = manip, -1
            return st
        if st is not None:
            st.fr.close()
        kw = dict(target_model=target if transfer else None, size=size, fps=fps)
        try:
            fr = FrameRenderer(model, s, renderer=renderer, reference=reference, **kw)
        except (StudioError, ValueError):
            raise
        except Exception as e:  # noqa: BLE001 - a GL driver's failure (a shader, a context)
            if renderer != "gl":
                raise
            log.warning("preview: OpenGL failed (%s); drawing with the CPU", e)
            note = f"OpenGL failed ({e}): the preview draws with the CPU"
            if note not in self.notes:
                self.notes.append(note)
            fr = FrameRenderer(model, s, renderer="cpu", reference=reference, **kw)
        cached = self._transfer(model, manip, target)
        if cached is not None:  # (the same transfer, remade: use the first one)
            fr.pipe = ManipulationPipeline(
                model, s.manipulation, target, fps=fps, reference=reference, transfer=cached
            )
        self._keep_transfer(model, manip, target, fr.pipe.state.transfer)
        for n in fr.notes:
            if n not in self.notes:
                self.notes.append(n)
        st = _Stream(fr, key)
        st.manip = manip
        self._streams[view] = st
        return st

    def release(self) -> None:
        for st in self._streams.values():
            try:
                st.fr.close()
            except Exception:  # noqa: BLE001 - shutting down
                pass
        self._streams.clear()

    # ------------------------------------------------------------------ rendering
    def _appearance(self, fr: Any, track: DocTrack, j: int, pts: np.ndarray) -> np.ndarray:
        """Frame ``j``'s appearance parameters: the track's own (the tracking job projects
        every frame with the export's projector, :func:`colour_appearance`), else projected from
        the decoded frame (cached per track and frame)."""
        A = np.asarray(track.appearance_params, dtype=np.float64)
        n = fr.model.n_appearance_modes
        if A.ndim == 2 and A.shape[1] == n and j < len(A) and np.all(np.isfinite(A[j])):
            return A[j]
        key = (id(track), id(fr.model), int(j))
        lam = self._lam.get(key)
        if lam is None:
            clip = self.ctx.document.current_clip
            frame = self.ctx.video(clip.id).read(int(j))
            lam = fr.project(frame, pts)
            if len(self._lam) > 2048:
                self._lam.clear()
            self._lam[key] = lam
        return lam

    def _catch_up(self, st: _Stream, track: DocTrack, i: int, pts, ok) -> None:
        """Step the stream's manipulation over the tracked frames before ``i`` it has not
        seen (what the export did before frame ``i``), without drawing them."""
        s = st.fr.settings.manipulation
        if s.smoothing is None and not s.delay_frames:
            return  # every frame depends only on itself
        if i <= st.last:
            st.fr.reset()
            st.last = -1
        fr = st.fr
        for j in range(st.last + 1, i):
            if ok[j]:
                p, q = fr.model.shape.project(pts[j])
                fr.pipe.step(j, p, self._appearance(fr, track, j, pts[j]), q)
        st.last = i - 1

    def render(
        self,
        view: str,
        model: Any,
        track: DocTrack,
        i: int,
        frame: np.ndarray,
        settings: dict,
        manip: Any,
        target: Any,
        fps: float,
        renderer: str = "gl",
    ) -> Any:
        """Frame ``i`` as the export renders it with ``settings``: a
        :class:`~studio.pipeline.export.frame.RenderedFrame`."""
        pts, ok = track_points(track)
        h, w = frame.shape[:2]
        ref = self.reference(track, model)
        st = self.stream(view, model, settings, manip, target, (w, h), fps, ref, renderer)
        if i < len(ok) and ok[i]:
            self._catch_up(st, track, i, pts, ok)
            out = st.fr.render(int(i), frame, pts[i])
            st.last = max(st.last, int(i))
        else:
            out = st.fr.render(int(i), frame, None)
        self.renders += 1
        return out

    def rerendered(
        self,
        model: Any,
        track: DocTrack,
        i: int,
        frame: np.ndarray,
        settings: dict,
        renderer: str = "gl",
        fps: float = 25.0,
    ) -> np.ndarray | None:
        """Frame ``i`` re-rendered at gain 1 in the settings' render mode (None for a
        lost frame)."""
        from studio.core.manipulate import Manipulation

        pts, ok = track_points(track)
        if i >= len(ok) or not ok[i]:
            return None
        manip = Manipulation(limit_sd=settings["manipulation"].get("limit_sd", 3.0))
        s = dict(settings, manipulation=manip.to_dict())
        out = self.render("rerendered", model, track, i, frame, s, manip, None, fps, renderer)
        return out.image

    def manipulated_params(
        self,
        model: Any,
        track: DocTrack,
        i: int,
        frame: np.ndarray,
        manip: Any,
        target: Any,
        fps: float,
        settings: dict | None = None,
        renderer: str = "gl",
    ) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray] | None:
        """``(output_model, shape_params, appearance_params, pose)`` of frame ``i`` (what
        the export writes to ``OUT.params.csv``), or None for a lost frame."""
        s = settings if settings is not None else {"manipulation": manip.to_dict()}
        out = self.render("manipulated", model, track, i, frame, s, manip, target, fps, renderer)
        if not out.tracked:
            return None
        st = self._streams["manipulated"]
        return st.fr.output_model, out.shape_params, out.appearance_params, out.pose

    def manipulated(
        self,
        model: Any,
        track: DocTrack,
        i: int,
        frame: np.ndarray,
        manip: Any,
        target: Any,
        fps: float,
        settings: dict | None = None,
        renderer: str = "gl",
    ) -> np.ndarray | None:
        """Frame ``i`` as exported with ``settings`` (None when lost)."""
        s = settings if settings is not None else {"manipulation": manip.to_dict()}
        out = self.render("manipulated", model, track, i, frame, s, manip, target, fps, renderer)
        return out.image if out.tracked else None


# ============================================================================ widgets


class FittedLabel(pg.LabelItem):
    """A view's title that wraps onto more lines (after a ", " or "; ", before a " (")
    where it is wider than ``width_of()`` pixels, instead of running off the view's edges.
    ``text`` stays the whole one-line text (also the tooltip)."""

    def __init__(self, text: str, width_of, **args):
        self._width_of = width_of
        super().__init__(text, **args)

    def setText(self, text: str, **args) -> None:  # noqa: N802 - pyqtgraph's name
        self.opts.update(args)
        super().setText(self._fitted(text))
        self.text = text
        self.setToolTip(text)

    def refit(self) -> None:
        self.setText(self.text)

    def _fitted(self, text: str) -> str:
        width = self._width_of() - 8
        font = self.item.font()
        size = str(self.opts.get("size", ""))
        if size.endswith("pt"):
            font.setPointSizeF(float(size[:-2]))
        metrics = QFontMetricsF(font)
        lines: list[str] = []
        line = ""
        for piece in re.split(r"(?<=[,;] )|(?= \()", text):
            if line and metrics.horizontalAdvance(line + piece) > width:
                lines.append(line.rstrip())
                line = piece.lstrip()
            else:
                line += piece
        lines.append(line)
        return "<br>".join(html.escape(x) for x in lines)


class ImageView(pg.GraphicsLayoutWidget):
    """A titled, aspect-locked image (pyqtgraph ImageItem, row-major RGB) with an overlay
    text for messages ("Lost frame", "Track the clip ...")."""

    def __init__(self, title: str, parent: QWidget | None = None):
        super().__init__(parent)
        self.setBackground((30, 30, 30))
        self.ci.layout.setContentsMargins(2, 2, 2, 2)
        self.title = FittedLabel(title, self.width, color=(230, 230, 230), size="11pt")
        self.ci.addItem(self.title, row=0, col=0)
        self.view: pg.ViewBox = self.addViewBox(row=1, col=0, lockAspect=True, invertY=True)
        self.view.setMenuEnabled(False)
        self.image_item = pg.ImageItem(axisOrder="row-major")
        self.view.addItem(self.image_item)
        self.message = pg.TextItem(
            "", color=(255, 220, 140), anchor=(0.5, 0.0), fill=pg.mkBrush(0, 0, 0, 170)
        )
        self.message.setZValue(10)
        self.view.addItem(self.message)
        self._size: tuple[int, int] | None = None
        self.auto_range = True  # False for views linked to another one (it frames them)
        self.setMinimumSize(200, 180)

    def resizeEvent(self, ev) -> None:  # noqa: N802
        super().resizeEvent(ev)
        title = getattr(self, "title", None)  # (None while pyqtgraph builds the widget)
        if title is not None:
            title.refit()

    @property
    def image(self) -> np.ndarray | None:
        return self.image_item.image

    def set_image(self, image: np.ndarray | None, message: str = "") -> bool:
        """Show ``image`` (H, W, 3) uint8 (None: nothing) and ``message`` over it; True when
        the image size changed (the view was reset to the whole image)."""
        resized = False
        if image is None:
            self.image_item.clear()
        else:
            # uint8 RGB shown as it is (levels None): pyqtgraph's rescale of a 1080p frame
            # to levels (0, 255) cost ~20-50 ms a view
            self.image_item.setImage(image, autoLevels=False)
            self.image_item.setLevels(None)
            size = (image.shape[1], image.shape[0])
            if size != self._size:
                self._size = size
                resized = True
                if self.auto_range:
                    self.view.setRange(xRange=(0, size[0]), yRange=(0, size[1]), padding=0.02)
        self.set_message(message)
        return resized

    def set_message(self, message: str) -> None:
        self.message.setText(message)
        if message:
            if self._size is None:
                self.view.setRange(xRange=(0, 1), yRange=(0, 1), padding=0)
                self.message.setPos(0.5, 0.3)
            else:  # top centre of what is visible (the view may be zoomed)
                (x0, x1), (y0, y1) = self.view.viewRange()
                self.message.setPos((x0 + x1) / 2, y0 + 0.03 * (y1 - y0))
        self.message.setVisible(bool(message))


def face_box(points: np.ndarray, size: tuple[int, int], margin: float = 0.35) -> tuple | None:
    """(x0, x1, y0, y1): the box around every finite point of a track (n_frames, n_points,
    2), grown by ``margin`` of its size and kept inside the frame ``size`` (w, h)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return None
    (x0, y0), (x1, y1) = pts.min(0), pts.max(0)
    m = margin * max(x1 - x0, y1 - y0)
    w, h = size
    return max(0.0, x0 - m), min(float(w), x1 + m), max(0.0, y0 - m), min(float(h), y1 + m)


class TrackingPanel(QWidget):
    """Track the current clip, play it back with the fitted mesh, compare the original,
    the re-rendered (gain 1) and the manipulated face, and see the per-frame residual.

    Attributes for tests and the main window: ``track_button``, ``cancel_button``,
    ``play_button``, ``frame_slider``, ``original_view``, ``rerendered_view``,
    ``manipulated_view`` (each an :class:`ImageView` with ``.image``), ``residual_plot``,
    ``lost_bars``, ``fps_label``, ``engine`` (the :class:`PreviewEngine`).
    """

    title = "Tracking"
    dock_area = "centre"
    shortcut = "Ctrl+3"

    def __init__(self, ctx: Any, parent: QWidget | None = None):
        super().__init__(parent)
        self.ctx = ctx
        self.doc = ctx.document
        self.engine = PreviewEngine(ctx)
        self._job = None
        self._started = 0.0  # when the tracking job started
        self.clock = time.perf_counter  # the playback clock (replaceable in tests)
        self._play_start: tuple[float, int] = (0.0, 0)
        self._dropped = 0  # frames skipped by the playback to keep the clip's rate
        self._play_pos = 0  # frames since the start of playback (not wrapped)
        self._dirty: set[str] = set()
        self._frame: np.ndarray | None = None
        self._frame_key: tuple | None = None
        self._shown_times: deque[float] = deque(maxlen=25)
        self._last_error = ""

        self._render_timer = QTimer(self)
        self._render_timer.setSingleShot(True)
        self._render_timer.setInterval(0)
        self._render_timer.timeout.connect(self.render_now)
        self._play_timer = QTimer(self)
        self._play_timer.setTimerType(Qt.TimerType.PreciseTimer)
        self._play_timer.timeout.connect(self._on_play_tick)

        self._build()
        for name in (
            "current_clip_changed",
            "current_frame_changed",
            "tracks_changed",
            "manipulation_changed",
            "clips_changed",
            "models_changed",
            "model_loaded",
            "current_model_changed",
            "template_changed",
            "panel_state_changed",
        ):
            self.doc.connect(name, getattr(self, f"_on_{name}"))
        self._show_render_mode()
        ctx.jobs.finished.connect(self._on_job_ended)
        ctx.jobs.failed.connect(self._on_job_ended)
        self.destroyed.connect(self.engine.release)
        self._schedule("frame", "plot", "controls")

    # ------------------------------------------------------------------ layout
    def _build(self) -> None:
        style = self.style()
        top = QHBoxLayout()
        self.track_button = QPushButton("Track clip")
        self.track_button.setToolTip(
            "Fit the current model to every frame of the current clip (runs in the "
            "background; the result replaces the clip's track, undoable)"
        )
        self.track_button.clicked.connect(self.start_tracking)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self.cancel_tracking)
        self.progress = QProgressBar()
        self.progress.setMaximumWidth(240)
        self.progress.setTextVisible(True)
        self.progress.setFormat("tracking %p%")
        self.progress.setVisible(False)
        self.info_label = QLabel()
        self.info_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.mesh_check = QCheckBox("Mesh")
        self.mesh_check.setChecked(True)
        self.mesh_check.setToolTip("Draw the fitted mesh on the original frame")
        self.mesh_check.toggled.connect(lambda _: self._schedule("overlay"))
        self.zoom_check = QCheckBox("Zoom to face")
        self.zoom_check.setChecked(True)
        self.zoom_check.setToolTip(
            "Show the part of the frame the tracked face moves in (the mouse wheel zooms "
            "all three views together)"
        )
        self.zoom_check.toggled.connect(lambda _: self.apply_zoom())
        self.render_combo = QComboBox()
        self.render_combo.addItem("Video pixels", "video")
        self.render_combo.addItem("Model only", "model")
        self.render_combo.setToolTip(
            "What the face is drawn from, as in the export (the Export panel's “Face from”: "
            "the same choice): the frame's own pixels warped to the manipulated shape, or "
            "the model's appearance alone"
        )
        self.render_combo.currentIndexChanged.connect(self._on_render_chosen)
        top.addWidget(self.track_button)
        top.addWidget(self.cancel_button)
        top.addWidget(self.progress)
        top.addSpacing(12)
        top.addWidget(self.info_label, 1)
        top.addWidget(QLabel("Face from"))
        top.addWidget(self.render_combo)
        top.addWidget(self.zoom_check)
        top.addWidget(self.mesh_check)

        self.original_view = ImageView("Original")
        self.rerendered_view = ImageView("Re-rendered (gain 1)")
        self.manipulated_view = ImageView("Manipulated")
        self.rerendered_view.auto_range = self.manipulated_view.auto_range = False
        self.rerendered_view.view.setXLink(self.original_view.view)
        self.rerendered_view.view.setYLink(self.original_view.view)
        self.manipulated_view.view.setXLink(self.original_view.view)
        self.manipulated_view.view.setYLink(self.original_view.view)
        # a framing set while the dock was small is kept in its aspect: frame again on resize
        self.original_view.view.sigResized.connect(lambda *_: self.apply_zoom())
        self.mesh_item = pg.PlotCurveItem(pen=pg.mkPen(MESH_PEN_OK, width=1))
        self.mesh_item.setZValue(5)
        self.original_view.view.addItem(self.mesh_item)
        views = QWidget()
        vl = QHBoxLayout(views)
        vl.setContentsMargins(0, 0, 0, 0)
        vl.setSpacing(4)
        for v in (self.original_view, self.rerendered_view, self.manipulated_view):
            vl.addWidget(v, 1)

        play = QHBoxLayout()
        self._icon_play = style.standardIcon(QStyle.StandardPixmap.SP_MediaPlay)
        self._icon_pause = style.standardIcon(QStyle.StandardPixmap.SP_MediaPause)
        self.play_button = QPushButton(self._icon_play, "Play")
        self.play_button.setCheckable(True)
        self.play_button.setToolTip("Play the clip at its frame rate (Space)")
        self.play_button.setShortcut(Qt.Key.Key_Space)
        self.play_button.toggled.connect(self._on_play_toggled)
        self.frame_slider = QSlider(Qt.Orientation.Horizontal)
        self.frame_slider.setMinimum(0)
        self.frame_slider.valueChanged.connect(self._on_slider_moved)
        self.frame_spin = QSpinBox()
        self.frame_spin.setMinimum(0)
        self.frame_spin.setToolTip("Frame number (0-based)")
        self.frame_spin.valueChanged.connect(self._on_slider_moved)
        self.frame_total = QLabel("/ 0")
        self.fps_label = QLabel()
        self.fps_label.setMinimumWidth(190)
        self.fps_label.setToolTip(
            "Frames actually shown per second while playing, and the clip's frame rate"
        )
        play.addWidget(self.play_button)
        play.addWidget(self.frame_slider, 1)
        play.addWidget(self.frame_spin)
        play.addWidget(self.frame_total)
        play.addSpacing(8)
        play.addWidget(self.fps_label)

        self.residual_plot = pg.PlotWidget()
        self.residual_plot.setBackground((30, 30, 30))
        self.residual_plot.setMenuEnabled(False)
        self.residual_plot.setMouseEnabled(x=True, y=False)
        self.residual_plot.setLabel("left", "residual")
        self.residual_plot.getAxis("left").enableAutoSIPrefix(False)
        self.residual_plot.setLabel("bottom", "frame")
        self.residual_plot.showGrid(x=True, y=True, alpha=0.15)
        self.residual_plot.setToolTip(
            "Fitting error per frame; red bars are lost frames (the fit failed). "
            "Click to go to a frame."
        )
        self.lost_bars = pg.BarGraphItem(
            x=[], height=[], width=1.0, brush=pg.mkBrush(LOST_BRUSH), pen=pg.mkPen(None)
        )
        self.residual_plot.addItem(self.lost_bars)
        self.residual_curve = self.residual_plot.plot(
            [], [], pen=pg.mkPen((120, 180, 255), width=1.5)
        )
        self.frame_line = pg.InfiniteLine(angle=90, pen=pg.mkPen((255, 220, 0), width=1))
        self.residual_plot.addItem(self.frame_line)
        self.residual_plot.scene().sigMouseClicked.connect(self._on_plot_clicked)
        self.residual_plot.setMinimumHeight(110)

        upper = QWidget()
        ul = QVBoxLayout(upper)
        ul.setContentsMargins(0, 0, 0, 0)
        ul.addWidget(views, 1)
        ul.addLayout(play)
        splitter = QSplitter(Qt.Orientation.Vertical)
        splitter.addWidget(upper)
        splitter.addWidget(self.residual_plot)
        splitter.setStretchFactor(0, 4)
        splitter.setStretchFactor(1, 1)
        splitter.setSizes([520, 160])

        lay = QVBoxLayout(self)
        lay.addLayout(top)
        self.result_line = ResultLine()  # the last tracking run's result
        lay.addWidget(self.result_line)
        lay.addWidget(splitter, 1)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)

    # ------------------------------------------------------------------ document -> view
    def _schedule(self, *what: str) -> None:
        self._dirty.update(what)
        if not self._render_timer.isActive():
            self._render_timer.start()

    def _on_current_clip_changed(self, event) -> None:
        self.set_playing(False)
        self._schedule("frame", "plot", "controls")

    def _on_current_frame_changed(self, event) -> None:
        self._schedule("frame")

    def _on_tracks_changed(self, event) -> None:
        if event.clip_id == self.doc.current_clip_id:
            self._schedule("frame", "plot", "controls")

    def _on_manipulation_changed(self, event) -> None:
        self._schedule("manip", "title")

    def _on_render_chosen(self, _index: int) -> None:
        self.doc.set_panel_state(FORM_PANEL, render=self.render_combo.currentData())

    def _show_render_mode(self) -> None:
        i = self.render_combo.findData(form_options(self.doc)["render"])
        if i >= 0 and i != self.render_combo.currentIndex():
            self.render_combo.blockSignals(True)
            self.render_combo.setCurrentIndex(i)
            self.render_combo.blockSignals(False)

    def _on_panel_state_changed(self, event) -> None:
        if event.panel == FORM_PANEL:  # the export form's render mode, background ...
            self._show_render_mode()
            self._schedule("render", "title")

    def _on_clips_changed(self, event) -> None:
        self._schedule("frame", "plot", "controls")

    def _on_models_changed(self, event) -> None:
        self._schedule("frame", "controls")

    def _on_model_loaded(self, event) -> None:
        self._schedule("frame")

    def _on_current_model_changed(self, event) -> None:
        self._schedule("controls")

    def _on_template_changed(self, event) -> None:
        self._schedule("frame", "plot", "controls")

    # ------------------------------------------------------------------ helpers
    def current_track(self) -> DocTrack | None:
        cid = self.doc.current_clip_id
        return None if cid is None else self.doc.tracks.get(cid)

    def _track_model(self, track: DocTrack | None) -> Any:
        """The model that made ``track`` (its name in the document), else the current one."""
        if track is None:
            return None
        name = track.model if track.model in self.doc.models else self.doc.current_model
        return self.ctx.model(name) if name else None

    def _read_frame(self) -> np.ndarray | None:
        clip = self.doc.current_clip
        if clip is None:
            return None
        key = (clip.id, clip.path, self.doc.current_frame)
        if key != self._frame_key:
            self._frame = self.ctx.video(clip.id).read(self.doc.current_frame)
            self._frame_key = key
        return self._frame

    # ------------------------------------------------------------------ rendering
    def render_now(self) -> None:
        """Redraw whatever changed since the last call (the zero-timer's slot)."""
        self._render_timer.stop()
        dirty, self._dirty = self._dirty, set()
        if "controls" in dirty:
            self._update_controls()
        if "plot" in dirty:
            self._update_plot()
            self.apply_zoom()
        if dirty & {"title", "controls"}:
            self._update_title()
        if dirty & {"frame", "manip", "overlay", "render"}:
            try:
                self._update_views(dirty)
                self._last_error = ""
            except Exception as e:  # noqa: BLE001 - the preview says so; no dialog per frame
                if not isinstance(e, StudioError | ValueError | KeyError):
                    log.exception("preview failed")
                msg = str(e)
                for v in (self.rerendered_view, self.manipulated_view):
                    v.set_message("")
                self.manipulated_view.set_image(None, _wrap_text(msg))
                if msg != self._last_error:
                    self._last_error = msg
                    self.ctx.status(f"Preview: {msg}")
        if "frame" in dirty:
            self.frame_line.setValue(self.doc.current_frame)
            self._sync_frame_widgets()

    def _sync_frame_widgets(self) -> None:
        for w in (self.frame_slider, self.frame_spin):
            if w.value() != self.doc.current_frame:
                w.blockSignals(True)
                w.setValue(self.doc.current_frame)
                w.blockSignals(False)

    def _update_views(self, dirty: set[str]) -> None:
        clip = self.doc.current_clip
        if clip is None:
            self._frame_key = None
            self.original_view.set_image(None, "No clip.\nAdd a video in the Labelling panel.")
            self.rerendered_view.set_image(None)
            self.manipulated_view.set_image(None)
            self.mesh_item.setData([], [])
            return
        i = self.doc.current_frame
        frame = self._read_frame()
        track = self.current_track()
        if "frame" in dirty:
            if self.original_view.set_image(frame):
                self.apply_zoom()
            if self._play_timer.isActive():
                self._shown_times.append(time.perf_counter())
                self._update_fps_label()
        if dirty & {"frame", "overlay"}:
            self._update_mesh(track, i)
        if track is None or i >= track.n_frames:
            if track is None and self.tracking_clip() == clip.id:
                msg = "Tracking …\n(the views fill in when it is done)"
            elif track is None:
                msg = "Not tracked yet.\nPress “Track clip”."
            else:
                msg = "Beyond the track"
            self.rerendered_view.set_image(frame, msg)
            self.manipulated_view.set_image(frame, msg)
            return
        model = self._track_model(track)
        if model is None:
            msg = f"The model “{track.model}”\nis not in the session."
            self.rerendered_view.set_image(frame, msg)
            self.manipulated_view.set_image(frame, msg)
            return
        lost = not bool(track.success[i])
        m = self.doc.manipulation
        settings = export_settings_of(self.doc)  # what the Export panel exports with
        renderer = form_options(self.doc)["renderer"]
        playing = self._play_timer.isActive()
        if dirty & {"frame", "render"} and not playing:
            img = self.engine.rerendered(model, track, i, frame, settings, renderer, clip.fps)
            self.rerendered_view.set_image(
                frame if img is None else img, "Lost frame\n(shown unmodified)" if lost else ""
            )
        elif playing and "frame" in dirty:
            # while playing only the manipulated view renders (half the work: the clip keeps
            # its rate with fewer frames dropped); the gain-1 view shows the frame itself
            self.rerendered_view.set_image(frame, "Re-rendered when paused")
        target = None
        if m.transfer_target is not None:
            if m.transfer_target not in self.doc.models:
                raise KeyError(f"the transfer target “{m.transfer_target}” is not in the session")
            target = self.ctx.model(m.transfer_target)
        img = self.engine.manipulated(
            model, track, i, frame, m, target, clip.fps, settings, renderer
        )
        self.manipulated_view.set_image(
            frame if img is None else img, "Lost frame\n(shown unmodified)" if lost else ""
        )

    def apply_zoom(self) -> None:
        """Frame the three (linked) views on the tracked face, or on the whole frame."""
        size = self.original_view._size
        if size is None:
            return
        track = self.current_track()
        box = (
            face_box(track.points, size)
            if track is not None and self.zoom_check.isChecked()
            else None
        )
        x0, x1, y0, y1 = box if box is not None else (0, size[0], 0, size[1])
        self.original_view.view.setRange(xRange=(x0, x1), yRange=(y0, y1), padding=0.02)
        for v in (self.original_view, self.rerendered_view, self.manipulated_view):
            v.set_message(v.message.toPlainText())

    def _update_mesh(self, track: DocTrack | None, i: int) -> None:
        if track is None or not self.mesh_check.isChecked() or i >= track.n_frames:
            self.mesh_item.setData([], [])
            return
        pts = track.points[i]
        if not np.all(np.isfinite(pts)):
            self.mesh_item.setData([], [])
            return
        edges = self.doc.template.edges()
        xy = pts[edges.reshape(-1)]
        connect = np.zeros(len(xy), dtype=bool)
        connect[0::2] = True
        colour = MESH_PEN_OK if track.success[i] else MESH_PEN_LOST
        self.mesh_item.setPen(pg.mkPen(colour, width=1))
        self.mesh_item.setData(xy[:, 0], xy[:, 1], connect=connect)

    def _plot_title(self, n_lost: int | None) -> None:
        if n_lost is None:
            text = "Fitting residual per frame: track the clip to see it"
        else:
            lost = (
                "no lost frames"
                if n_lost == 0
                else (
                    f"<span style='color:#e05050'>red: {n_lost} lost frame"
                    f"{'s' if n_lost != 1 else ''}</span>"
                )
            )
            text = f"Fitting residual per frame · {lost} · click to go to a frame"
        self.residual_plot.setTitle(text, size="9pt", color="#cccccc")

    def _update_plot(self) -> None:
        track = self.current_track()
        if track is None:
            self.residual_curve.setData([], [])
            self.lost_bars.setOpts(x=[], height=[])
            self._plot_title(None)
            clip = self.doc.current_clip
            n = clip.n_frames if clip is not None and clip.n_frames else 1
            self.residual_plot.setXRange(-0.5, max(1, n) - 0.5, padding=0.01)
            return
        r = np.asarray(track.residual, dtype=np.float64)
        x = np.arange(len(r))
        finite = np.isfinite(r) & np.asarray(track.success, bool)
        shown = np.where(finite, r, np.nan)
        self.residual_curve.setData(x, shown, connect="finite")
        top = float(np.nanmax(shown)) * 1.1 if finite.any() else 1.0
        top = top if top > 0 else 1.0
        lost = np.flatnonzero(~np.asarray(track.success, bool))
        self.lost_bars.setOpts(x=lost, height=np.full(len(lost), top), width=1.0)
        self._plot_title(len(lost))
        self.residual_plot.setYRange(0, top, padding=0)
        self.residual_plot.setXRange(-0.5, max(1, len(r)) - 0.5, padding=0.01)

    def _update_controls(self) -> None:
        clip = self.doc.current_clip
        n = 0 if clip is None else clip.n_frames
        if clip is not None and n == 0:
            try:
                n = len(self.ctx.video(clip.id))
            except StudioError:
                n = 0
        for w in (self.frame_slider, self.frame_spin):
            w.blockSignals(True)
            w.setMaximum(max(0, n - 1))
            w.setValue(self.doc.current_frame)
            w.blockSignals(False)
        self.frame_total.setText(f"of {n}")  # frames 0 to n-1, as the status bar says
        self.frame_slider.setEnabled(n > 0)
        self.play_button.setEnabled(n > 1)
        track = self.current_track()
        parts = []
        if clip is None:
            parts.append("No clip")
        else:
            parts.append(f"Clip <b>{clip.id}</b>")
            if track is not None:
                n_lost = int((~np.asarray(track.success, bool)).sum())
                parts.append(
                    f"tracked with <b>{track.model or '?'}</b>: {track.n_frames} frames, "
                    f"{n_lost} lost"
                )
            else:
                parts.append("not tracked")
        model = self.doc.current_model
        parts.append(f"model for tracking: <b>{model}</b>" if model else "no model chosen")
        self.info_label.setText(" · ".join(parts))
        running = self._job is not None and self._job.is_running
        self.track_button.setEnabled(clip is not None and model is not None and not running)
        self.track_button.setToolTip(
            "Choose a clip and a model first"
            if clip is None or model is None
            else "Fit the current model to every frame of the current clip (runs in the "
            "background; the result replaces the clip's track; undoable)"
        )
        self._update_fps_label()

    def _update_title(self) -> None:
        m = self.doc.manipulation
        parts = [f"α {m.shape_gain:g}", f"β {m.appearance_gain:g}"]
        if m.pose_gain != 1.0:
            parts.append(f"pose {m.pose_gain:g}")
        if m.transfer_target is not None:
            parts.append(f"{m.transfer_mode} onto {m.transfer_target}")
        if any(len(getattr(m, f)) for f in type(m).ARRAY_FIELDS):
            parts.append("per-mode")
        if m.smoothing is not None or m.delay_frames or m.ramp is not None:
            parts.append("over time")
        o = form_options(self.doc)
        # (as FrameRenderer decides: a copy or map without a background video, or a plain
        # background, is drawn model-only)
        video = o["render"] == "video" and o["background"] != "plain" and m.transfer_target is None
        face = "video pixels" if video else "model only"
        self.manipulated_view.title.setText(
            f"Manipulated ({', '.join(parts)}; {face})", color=(230, 230, 230), size="11pt"
        )

    def _update_fps_label(self) -> None:
        clip = self.doc.current_clip
        fps = "" if clip is None else f"clip {clip.fps:g} fps"
        t = self._shown_times
        if self._play_timer.isActive() and len(t) >= 3 and t[-1] > t[0]:
            shown = (len(t) - 1) / (t[-1] - t[0])
            drop = ""
            if clip is not None and shown < 0.95 * clip.fps:
                drop = f", {self._dropped} dropped to keep time"
            self.fps_label.setText(f"showing {shown:.1f} fps{drop} · {fps}")
        else:
            self.fps_label.setText(fps)

    # ------------------------------------------------------------------ view -> document
    def _on_slider_moved(self, value: int) -> None:
        if self.doc.current_clip_id is not None:
            self.doc.set_current_frame(int(value))
        self._sync_frame_widgets()

    def _on_plot_clicked(self, event) -> None:
        vb = self.residual_plot.getPlotItem().vb
        pos = event.scenePos()
        if not vb.sceneBoundingRect().contains(pos):
            return
        x = vb.mapSceneToView(pos).x()
        self.jump_to(int(round(x)))

    def jump_to(self, frame_index: int) -> None:
        if self.doc.current_clip_id is not None:
            self.doc.set_current_frame(max(0, frame_index))

    def plot_point_to_widget(self, frame_index: float, value: float = 0.0) -> QPointF:
        """Where frame ``frame_index`` (at residual ``value``) is in the plot widget's
        viewport coordinates (for tests that click it)."""
        vb = self.residual_plot.getPlotItem().vb
        scene = vb.mapViewToScene(QPointF(frame_index, value))
        return self.residual_plot.mapFromScene(scene)

    # ------------------------------------------------------------------ playback
    def set_playing(self, playing: bool) -> None:
        if self.play_button.isChecked() != playing:
            self.play_button.setChecked(playing)  # -> _on_play_toggled

    def _on_play_toggled(self, playing: bool) -> None:
        clip = self.doc.current_clip
        if playing and clip is not None:
            self._shown_times.clear()
            # the clip's clock: frame = start + elapsed * fps; a tick that comes late (a
            # slow render) skips the frames it missed instead of slowing the clip down
            self._play_start = (self.clock(), self.doc.current_frame)
            self._play_pos = self.doc.current_frame
            self._dropped = 0
            self._play_timer.setInterval(max(1, int(round(1000.0 / clip.fps))))
            self._play_timer.start()
            self.play_button.setIcon(self._icon_pause)
            self.play_button.setText("Pause")
        else:
            was = self._play_timer.isActive()
            self._play_timer.stop()
            if was:
                self._schedule("frame")  # the gain-1 view again
            self.play_button.setIcon(self._icon_play)
            self.play_button.setText("Play")
            if playing:
                self.play_button.blockSignals(True)
                self.play_button.setChecked(False)
                self.play_button.blockSignals(False)
        self._update_fps_label()

    def _on_play_tick(self) -> None:
        """Show the frame the clip's clock says is due: ``start + elapsed * fps`` (looping).
        When rendering a frame takes longer than the clip's frame time the frames it
        missed are skipped (counted in ``_dropped``): the clip plays at its own rate."""
        clip = self.doc.current_clip
        if clip is None:
            self.set_playing(False)
            return
        n = max(1, self.frame_slider.maximum() + 1)
        t0, f0 = self._play_start
        pos = f0 + int((self.clock() - t0) * clip.fps + 1e-6)
        if pos <= self._play_pos:
            return  # an early tick: the frame shown is still the due one
        self._dropped += pos - self._play_pos - 1
        self._play_pos = pos
        self.doc.set_current_frame(pos % n)

    # ------------------------------------------------------------------ tracking job
    def start_tracking(self) -> None:
        clip = self.doc.current_clip
        name = self.doc.current_model
        if clip is None or name is None:
            self.ctx.status("Choose a clip and a model to track it with")
            return
        if self._job is not None and self._job.is_running:
            return
        try:
            model = self.ctx.model(name)
        except StudioError as e:
            self.ctx.report_error("Cannot load the model", e)
            return
        clip_id = clip.id
        init = self.doc.get_landmarks(clip_id, 0) if self.doc.is_complete(clip_id, 0) else None
        self.set_playing(False)
        self._started = time.monotonic()
        self.progress.setRange(0, max(1, clip.n_frames))
        self.progress.setValue(0)
        self.progress.setVisible(True)
        self._job = self.ctx.jobs.start(
            f"Track {clip_id}",
            track_clip_job,
            video_path=str(clip.path),
            model=model,
            model_name=name,
            init_points=None if init is None else np.array(init),
            on_done=lambda track: self._on_tracked(clip_id, track),
            on_error=lambda e: self.ctx.report_error(f"Tracking {clip_id} failed", e),
        )
        self._job_clip = clip_id
        self.ctx.jobs.progress.connect(self._on_job_progress)
        self.cancel_button.setEnabled(True)
        self.track_button.setEnabled(False)
        self._schedule("frame")  # ("Tracking …" over the views, not "Press Track clip")
        self.ctx.status(f"Tracking {clip_id} with {name} ...", 3000)

    def tracking_clip(self) -> str | None:
        """The id of the clip the panel's Track clip job is tracking (None: no job)."""
        if self._job is not None and self._job.is_running:
            return getattr(self, "_job_clip", None)
        return None

    def cancel_tracking(self) -> None:
        if self._job is not None:
            self._job.cancel()
            self.cancel_button.setEnabled(False)
            self.ctx.status("Cancelling tracking ...", 3000)

    def _on_tracked(self, clip_id: str, track: DocTrack) -> None:
        if clip_id not in self.doc.clip_ids:
            return
        self.doc.set_track(clip_id, track)
        n_lost = int((~track.success).sum())
        hint = (
            " (red in the plot: label a few of them, rebuild the model, track again)"
            if n_lost
            else ""
        )
        self.ctx.status(
            f"Tracked {clip_id}: {track.n_frames} frames, {n_lost} lost{hint}. Next: set "
            "the gains in the Parameters panel, then Export stimulus.",
            15000,
        )
        secs = time.monotonic() - self._started if self._started else 0.0
        self.result_line.show_result(
            f"Tracked {clip_id} with {track.model}: {track.n_frames} frames in {secs:.1f} s, "
            f"{n_lost} lost{hint}. Next: the gains (Parameters), then Export."
        )

    def _on_job_progress(self, name: str, done: int, total: int) -> None:
        if self._job is not None and name == self._job.name and self._job.is_running:
            self.progress.setRange(0, max(1, total))
            self.progress.setValue(done)

    def _on_job_ended(self, name: str, *args: Any) -> None:
        if self._job is None or self._job.is_running:
            return
        if self._job.cancelled:
            self.ctx.status("Tracking cancelled; the clip's track is unchanged")
            self.result_line.show_result(
                "Tracking cancelled; the clip's track is unchanged", ok=False
            )
        elif self._job.error is not None:
            self.result_line.show_result(f"Tracking failed: {self._job.error}", ok=False)
        self._job = None
        try:
            self.ctx.jobs.progress.disconnect(self._on_job_progress)
        except (RuntimeError, TypeError):
            pass
        self.progress.setVisible(False)
        self.cancel_button.setEnabled(False)
        self._schedule("controls", "frame")

    @property
    def job(self) -> Any:
        """The running tracking job's handle, or None."""
        return self._job


def _wrap_text(text: str, width: int = 38) -> str:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    if cur:
        lines.append(cur)
    return "\n".join(lines)
