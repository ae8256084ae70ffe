"""Live mode windows: the experimenter's control window and the participant's output window.

The live session (:class:`studio.pipeline.live.LiveSession`) runs in its own thread; it hands
its frames to :class:`FrameRelay` objects, which carry them to the GUI thread on a Qt signal
(at most one frame in flight: when the GUI is slower than the camera, the newest frame is
shown and the stale ones are skipped; nothing queues up).

:class:`ParticipantWindow` shows only the rendered face: frameless, full screen on the
chosen screen, no text, no overlay, no cursor. It accepts only
:class:`~studio.pipeline.live.ParticipantFrame` objects, which only the session's render
path can make, so it cannot be handed the camera image.

:class:`ControlWindow` shows the camera with the tracking overlay next to what the
participant sees, the latency and fps, condition buttons (hotkeys 1-9), gain sliders, the
target, and a status line.

:func:`open_live_windows` opens both. The main window's *Live > Start Live Session...*
asks for the source, the model and the participant's screen in a :class:`LiveStartDialog`
and calls it.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from PySide6.QtCore import QObject, QPointF, QRectF, Qt, Signal, Slot
from PySide6.QtGui import (
    QColor,
    QCursor,
    QGuiApplication,
    QImage,
    QKeySequence,
    QPainter,
    QPen,
    QShortcut,
)
from PySide6.QtWidgets import (
    QApplication,
    QCheckBox,
    QComboBox,
    QDialog,
    QDialogButtonBox,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QRadioButton,
    QSlider,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from studio.pipeline.live import (
    GAIN_KEYS,
    LiveSession,
    LiveSummary,
    LiveValues,
    MonitorFrame,
    ParticipantFrame,
    percentiles,
)

__all__ = [
    "ControlWindow",
    "FrameRelay",
    "ImageView",
    "LiveStartDialog",
    "LiveWindows",
    "ParticipantWindow",
    "open_live_windows",
    "qimage_from_rgb",
]

SLIDER_STEPS = 100  # slider units per gain unit
GAIN_RANGE = (0.0, 3.0)
GAIN_LABELS = {
    "shape_gain": "Shape gain",
    "appearance_gain": "Appearance gain",
    "pose_gain": "Pose gain",
}


def qimage_from_rgb(rgb: np.ndarray) -> QImage:
    """A QImage (RGB888) over a contiguous copy of ``rgb`` (H, W, 3) uint8; the array is
    kept alive on the image (``_array``) for as long as the image lives."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = a.shape[:2]
    img = QImage(a.data, w, h, 3 * w, QImage.Format.Format_RGB888)
    img._array = a  # type: ignore[attr-defined]
    return img


class FrameRelay(QObject):
    """Carries frames from the session thread to the GUI thread, newest first.

    :meth:`push` may be called from any thread; :attr:`frame` is emitted on the thread the
    relay lives in (the GUI thread). With one frame in flight, later pushes replace each
    other until the GUI has taken it, so the display never lags behind by a queue.
    """

    frame = Signal(object)
    _deliver = Signal(object)

    def __init__(self, parent: QObject | None = None):
        super().__init__(parent)
        self._lock = threading.Lock()
        self._inflight = False
        self._pending: Any = None
        self.skipped = 0
        self._deliver.connect(self._on_deliver, Qt.ConnectionType.QueuedConnection)

    def push(self, item: Any) -> None:
        with self._lock:
            if self._inflight:
                if self._pending is not None:
                    self.skipped += 1
                self._pending = item
                return
            self._inflight = True
        self._deliver.emit(item)

    __call__ = push

    @Slot(object)
    def _on_deliver(self, item: Any) -> None:
        self.frame.emit(item)
        with self._lock:
            nxt, self._pending = self._pending, None
            if nxt is None:
                self._inflight = False
                return
        self._deliver.emit(nxt)


class ImageView(QWidget):
    """Draws one RGB image scaled to fit (aspect kept) on black; optional overlay points."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        self._image: QImage | None = None
        self._points: np.ndarray | None = None
        self._edges: np.ndarray | None = None
        self._overlay_colour = QColor(60, 230, 90)
        self.setAttribute(Qt.WidgetAttribute.WA_OpaquePaintEvent)
        self.setMinimumSize(160, 120)

    def set_image(self, rgb: np.ndarray, points: np.ndarray | None = None) -> None:
        self._image = qimage_from_rgb(rgb)
        self._points = None if points is None else np.asarray(points, dtype=np.float64)
        self.update()

    def set_overlay(self, edges: np.ndarray | None, colour: QColor | None = None) -> None:
        """Mesh edges (k, 2) point indices to draw between the overlay points."""
        self._edges = None if edges is None else np.asarray(edges, dtype=np.int64)
        if colour is not None:
            self._overlay_colour = colour

    def image_rect(self) -> QRectF:
        if self._image is None:
            return QRectF()
        iw, ih = self._image.width(), self._image.height()
        s = min(self.width() / iw, self.height() / ih)
        w, h = iw * s, ih * s
        return QRectF((self.width() - w) / 2, (self.height() - h) / 2, w, h)

    def paintEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        p = QPainter(self)
        p.fillRect(self.rect(), Qt.GlobalColor.black)
        if self._image is not None:
            r = self.image_rect()
            p.setRenderHint(QPainter.RenderHint.SmoothPixmapTransform, True)
            p.drawImage(r, self._image)
            if self._points is not None and len(self._points):
                s = r.width() / self._image.width()
                pts = [
                    QPointF(r.x() + (x + 0.5) * s, r.y() + (y + 0.5) * s) for x, y in self._points
                ]
                p.setRenderHint(QPainter.RenderHint.Antialiasing, True)
                pen = QPen(self._overlay_colour)
                pen.setWidthF(1.0)
                p.setPen(pen)
                if self._edges is not None:
                    for a, b in self._edges:
                        p.drawLine(pts[a], pts[b])
                p.setBrush(self._overlay_colour)
                rad = max(1.2, 1.5 * s)
                for q in pts:
                    p.drawEllipse(q, rad, rad)
        p.end()


class ParticipantWindow(QWidget):
    """The participant's display: the rendered face only.

    Frameless, black, no cursor, no text; :meth:`show_on_screen` makes it full screen on a
    screen of :func:`QGuiApplication.screens`. :meth:`show_frame` takes only
    :class:`ParticipantFrame` objects.
    """

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent, Qt.WindowType.Window | Qt.WindowType.FramelessWindowHint)
        self.setWindowTitle(" ")
        self.setCursor(QCursor(Qt.CursorShape.BlankCursor))
        self.setAutoFillBackground(True)
        pal = self.palette()
        pal.setColor(self.backgroundRole(), Qt.GlobalColor.black)
        self.setPalette(pal)
        self.view = ImageView(self)
        self.view.setCursor(QCursor(Qt.CursorShape.BlankCursor))
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.view)
        self.frames_shown = 0
        self.last_frame: ParticipantFrame | None = None

    @Slot(object)
    def show_frame(self, frame: ParticipantFrame) -> None:
        if not isinstance(frame, ParticipantFrame):
            raise TypeError(
                f"the participant window shows only rendered frames, not {type(frame).__name__}"
            )
        self.last_frame = frame
        self.view.set_image(frame.image)
        self.frames_shown += 1

    def show_on_screen(self, index: int | None = None, fullscreen: bool = True) -> None:
        """Show on screen ``index`` (default: the last screen, usually the second monitor)."""
        screens = QGuiApplication.screens()
        if not screens:
            self.show()
            return
        i = len(screens) - 1 if index is None else int(index)
        if not 0 <= i < len(screens):
            raise ValueError(f"there is no screen {i} (screens 0-{len(screens) - 1})")
        screen = screens[i]
        self.setScreen(screen)
        g = screen.geometry()
        if fullscreen:
            self.setGeometry(g)
            self.showFullScreen()
        else:  # a window on that screen (a rehearsal on one monitor): leave room for others
            w, h = int(g.width() * 0.45), int(g.height() * 0.45)
            self.setGeometry(g.x() + g.width() - w - 20, g.y() + g.height() - h - 60, w, h)
            self.show()


RENDER_ITEMS = ("model", "video")
RENDER_LABELS = {"model": "model-only face", "video": "video pixels (own face only)"}
RENDER_SHORT = {"model": "model-only", "video": "VIDEO PIXELS"}


def _mesh_edges(triangles: np.ndarray) -> np.ndarray:
    t = np.asarray(triangles, dtype=np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e.sort(1)
    return np.unique(e, axis=0)


class ControlWindow(QWidget):
    """The experimenter's window: preview with the tracking overlay, the participant's
    output, latency and fps, condition buttons (hotkeys 1-9), gain sliders, target, status.

    Closing it emits :attr:`closed` (the live windows then stop the session and close the
    participant's window too)."""

    closed = Signal()

    def __init__(self, session: LiveSession, parent: QWidget | None = None):
        super().__init__(parent, Qt.WindowType.Window)
        self.session = session
        self.setWindowTitle("Stimulus Studio: live")
        self.camera_view = ImageView(self)
        self.camera_view.set_overlay(_mesh_edges(session.model.template.triangles))
        self.output_view = ImageView(self)
        views = QHBoxLayout()
        views.addWidget(self._titled("Camera (tracking)", self.camera_view), 1)
        views.addWidget(self._titled("Participant sees", self.output_view), 1)

        self.readout = QLabel("waiting for the camera ...", self)
        self.readout.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.status_line = QLabel("", self)
        self.status_line.setWordWrap(True)

        # conditions
        cond = QHBoxLayout()
        self.condition_buttons: list[QPushButton] = []
        self._shortcuts: list[QShortcut] = []
        for i, name in enumerate(list(session.conditions)[:9], start=1):
            b = QPushButton(f"{i}  {name}", self)
            b.setCheckable(True)
            b.setToolTip(f"Hotkey {i}")
            b.clicked.connect(lambda _=False, n=name: self.apply_condition(n))
            cond.addWidget(b)
            self.condition_buttons.append(b)
            sc = QShortcut(QKeySequence(str(i)), self)
            sc.setContext(Qt.ShortcutContext.WindowShortcut)
            sc.activated.connect(lambda n=name: self.apply_condition(n))
            self._shortcuts.append(sc)
        cond.addStretch(1)

        # gains
        grid = QGridLayout()
        self.sliders: dict[str, QSlider] = {}
        self.slider_labels: dict[str, QLabel] = {}
        values = session.settings.values
        for row, key in enumerate(GAIN_KEYS):
            s = QSlider(Qt.Orientation.Horizontal, self)
            s.setRange(int(GAIN_RANGE[0] * SLIDER_STEPS), int(GAIN_RANGE[1] * SLIDER_STEPS))
            s.setValue(round(getattr(values, key) * SLIDER_STEPS))
            s.valueChanged.connect(lambda v, k=key: self._on_slider(k, v))
            lab = QLabel(f"{getattr(values, key):.2f}", self)
            lab.setMinimumWidth(40)
            grid.addWidget(QLabel(GAIN_LABELS[key], self), row, 0)
            grid.addWidget(s, row, 1)
            grid.addWidget(lab, row, 2)
            self.sliders[key] = s
            self.slider_labels[key] = lab
        self.target_box = QComboBox(self)
        self._target_items: list[tuple[str | None, str]] = [(None, "copy")]
        self.target_box.addItem("own face")
        for name in session.targets:
            for mode in ("copy", "map"):
                self._target_items.append((name, mode))
                self.target_box.addItem(f"{name} ({mode})")
        self.target_box.setCurrentIndex(self._target_index(values))
        self.target_box.currentIndexChanged.connect(self._on_target)
        grid.addWidget(QLabel("Face", self), len(GAIN_KEYS), 0)
        grid.addWidget(self.target_box, len(GAIN_KEYS), 1)
        # how the participant image is drawn: the model-only face (the default), or the
        # camera's own pixels warped to the manipulated shape (own face only)
        self.render_box = QComboBox(self)
        for mode in RENDER_ITEMS:
            self.render_box.addItem(RENDER_LABELS[mode])
        self.render_box.setToolTip(
            "Model-only: the model's face on the plain background, never a camera pixel. "
            "Video pixels: the camera frame itself, its face warped to the manipulated shape "
            "(the participant sees the camera's picture); own face only, never with a copy "
            "or map."
        )
        self.render_box.setCurrentIndex(RENDER_ITEMS.index(values.render))
        self.render_box.setEnabled(values.target is None)
        self.render_box.currentIndexChanged.connect(self._on_render)
        grid.addWidget(QLabel("Render", self), len(GAIN_KEYS) + 1, 0)
        grid.addWidget(self.render_box, len(GAIN_KEYS) + 1, 1)

        # participant screen
        bottom = QHBoxLayout()
        self.screen_box = QComboBox(self)
        for i, sc in enumerate(QGuiApplication.screens()):
            g = sc.geometry()
            self.screen_box.addItem(f"screen {i}: {sc.name()} {g.width()}x{g.height()}")
        bottom.addWidget(QLabel("Participant screen", self))
        bottom.addWidget(self.screen_box)
        self.recentre_button = QPushButton("Recentre pose", self)
        self.recentre_button.setToolTip("Take the current head pose as the pose gain's reference")
        self.recentre_button.clicked.connect(session.reset_reference_pose)
        bottom.addWidget(self.recentre_button)
        self.stop_button = QPushButton("Stop", self)
        bottom.addWidget(self.stop_button)
        bottom.addStretch(1)

        lay = QVBoxLayout(self)
        lay.addLayout(views, 1)
        lay.addWidget(self.readout)
        lay.addLayout(cond)
        lay.addLayout(grid)
        lay.addLayout(bottom)
        lay.addWidget(self.status_line)
        self._latencies: deque[float] = deque(maxlen=100)
        self._last_event: tuple | None = None
        self._updating = False
        self.frames_shown = 0
        self.last_frame: MonitorFrame | None = None
        self._mark_condition(values.condition)
        self.resize(1000, 640)

    @staticmethod
    def _titled(title: str, w: QWidget) -> QWidget:
        box = QWidget()
        v = QVBoxLayout(box)
        v.setContentsMargins(0, 0, 0, 0)
        v.addWidget(QLabel(title))
        v.addWidget(w, 1)
        return box

    def _target_index(self, values: LiveValues) -> int:
        key = (values.target, values.transfer if values.target else "copy")
        for i, item in enumerate(self._target_items):
            if item == key:
                return i
        return 0

    # ---------------------------------------------------------------- user actions
    def apply_condition(self, name: str | int) -> None:
        try:
            self.session.apply_condition(name)
        except (ValueError, TypeError) as e:
            self.set_status(str(e))
            return
        label = name if isinstance(name, str) else list(self.session.conditions)[name - 1]
        self._mark_condition(label)
        self.set_status(f"condition: {label}")

    def _mark_condition(self, name: str) -> None:
        names = list(self.session.conditions)
        for b, n in zip(self.condition_buttons, names):
            b.setChecked(n == name)

    def _on_slider(self, key: str, v: int) -> None:
        g = v / SLIDER_STEPS
        self.slider_labels[key].setText(f"{g:.2f}")
        if not self._updating:
            self.session.settings.set(**{key: g})
            self._mark_condition("")

    def _on_target(self, i: int) -> None:
        if self._updating:
            return
        target, mode = self._target_items[i]
        try:
            self.session.apply_condition(
                {"set": {"target": target, "transfer": mode}, "transition_s": 0.5}
            )
        except (ValueError, TypeError) as e:
            self.set_status(str(e))

    def _on_render(self, i: int) -> None:
        if self._updating:
            return
        try:
            self.session.settings.set(render=RENDER_ITEMS[i])
        except ValueError as e:
            self.set_status(str(e))
            self._sync_controls(self.session.settings.values)

    def set_status(self, text: str) -> None:
        self.status_line.setText(text)

    # ---------------------------------------------------------------- frames
    @Slot(object)
    def show_frame(self, mon: MonitorFrame) -> None:
        self.camera_view.set_image(mon.camera, mon.points)
        self.output_view.set_image(mon.output.image)
        self._latencies.append(mon.latency_ms)
        p = percentiles(self._latencies)
        v = mon.settings.values
        state = "LOST (holding)" if mon.lost else "tracking"
        self.readout.setText(
            f"frame {mon.frame_index}   {mon.fps:5.1f} fps   latency {mon.latency_ms:5.1f} ms "
            f"(p95 {p.get('p95', 0.0):.1f})   fit {mon.fit_ms:.1f} ms   "
            f"render {mon.render_ms:.1f} ms   "
            f"dropped {mon.dropped}   {state}   {RENDER_SHORT[mon.output.render]}   "
            f"shape {v.shape_gain:.2f} app {v.appearance_gain:.2f} pose {v.pose_gain:.2f}"
            + (f"   {v.target} ({v.transfer})" if v.target else "")
            + (f"   [{v.condition}]" if v.condition else "")
        )
        events = list(self.session.recent_events)[-3:]
        if events and events[-1] != self._last_event:
            self._last_event = events[-1]
            self.set_status(" | ".join(f"frame {i}: {text}" for i, _, text in events))
        self._sync_controls(v)
        self.frames_shown += 1
        self.last_frame = mon

    def _sync_controls(self, v: LiveValues) -> None:
        """Follow changes made by the schedule or hotkeys (without echoing them back)."""
        dest = self.session.settings.values
        self._updating = True
        try:
            for key in GAIN_KEYS:
                s = self.sliders[key]
                if not s.isSliderDown():
                    val = round(getattr(dest, key) * SLIDER_STEPS)
                    if s.value() != val:
                        s.setValue(val)
            i = self._target_index(dest)
            if self.target_box.currentIndex() != i:
                self.target_box.setCurrentIndex(i)
            r = RENDER_ITEMS.index(dest.render)
            if self.render_box.currentIndex() != r:
                self.render_box.setCurrentIndex(r)
            self.render_box.setEnabled(dest.target is None)
        finally:
            self._updating = False
        if dest.condition and dest.condition != "manual":
            self._mark_condition(dest.condition)

    def closeEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        super().closeEvent(event)
        self.closed.emit()

    @Slot(object)
    def session_finished(self, summary: LiveSummary) -> None:
        self.set_status("session ended. " + summary.format().replace("\n", "; "))
        self.stop_button.setEnabled(False)


class LiveWindows(QObject):
    """The two live windows, their relays and the session; :meth:`close` ends it all."""

    finished = Signal(object)
    closed = Signal()

    def __init__(
        self,
        session: LiveSession,
        participant_screen: int | None = None,
        fullscreen: bool = True,
        parent: QObject | None = None,
    ):
        super().__init__(parent)
        self.session = session
        self.participant = ParticipantWindow()
        self.control = ControlWindow(session)
        self.participant_relay = FrameRelay(self)
        self.monitor_relay = FrameRelay(self)
        self.participant_relay.frame.connect(self.participant.show_frame)
        self.monitor_relay.frame.connect(self.control.show_frame)
        session.participant_sinks.append(self.participant_relay.push)
        session.monitor_sinks.append(self.monitor_relay.push)
        self.finished.connect(self.control.session_finished)
        self.control.stop_button.clicked.connect(self.stop)
        self.control.closed.connect(self.close)
        self.control.screen_box.currentIndexChanged.connect(
            lambda i: self.participant.show_on_screen(i, self._fullscreen)
        )
        self._fullscreen = fullscreen
        self._screen = participant_screen
        self.summary: LiveSummary | None = None
        self._closed = False

    def show(self) -> None:
        self.control.show()
        screens = QGuiApplication.screens()
        idx = len(screens) - 1 if self._screen is None else self._screen
        if screens:
            self.control.screen_box.blockSignals(True)
            self.control.screen_box.setCurrentIndex(max(0, min(idx, len(screens) - 1)))
            self.control.screen_box.blockSignals(False)
        self.participant.show_on_screen(self._screen, self._fullscreen)
        self.control.raise_()
        self.control.activateWindow()

    def start(self, max_frames: int | None = None) -> None:
        """Run the session in its own thread; :attr:`finished` carries the summary."""
        self.session.start(max_frames, on_finished=self._on_finished)

    def _on_finished(self, summary: LiveSummary) -> None:  # the session's thread
        self.summary = summary
        self.finished.emit(summary)

    def stop(self, timeout: float = 5.0) -> None:
        self.session.stop()
        self.session.join(timeout)

    def close(self) -> None:
        """Stop the session and close both windows (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        if not self.session.started:
            self.session.close()  # never started: close it here (a started one closes itself)
        self.participant.close()
        self.control.close()
        self.closed.emit()


def open_live_windows(
    ctx: Any = None,
    source: Any = None,
    model: Any = None,
    *,
    session: LiveSession | None = None,
    participant_screen: int | None = None,
    fullscreen: bool = True,
    start: bool = True,
    max_frames: int | None = None,
    **session_kwargs: Any,
) -> LiveWindows | None:
    """Open the live control and participant windows, and (``start``) run the session.

    Parameters
    ----------
    ctx : StudioContext, optional
        Supplies the current model (``ctx.model()``) when ``model`` is not given, and
        reports errors (``ctx.report_error``).
    source : camera index or video file (default camera 0)
    model : AAM or model file; default the document's current model
    session : an existing LiveSession to show (then ``source``/``model`` are not used)
    participant_screen : index into ``QGuiApplication.screens()`` (default the last)
    session_kwargs : passed to :class:`LiveSession` (target_model, transfer, schedule, ...)

    Returns the :class:`LiveWindows` (keep a reference), or None when the session could
    not be made (the error went to ``ctx.report_error``).
    """
    if QApplication.instance() is None:
        raise RuntimeError("open_live_windows needs a QApplication")
    try:
        if session is None:
            if model is None and ctx is not None:
                model = ctx.model()
            if model is None:
                raise ValueError("there is no model to track with: build or load one first")
            session = LiveSession(0 if source is None else source, model, **session_kwargs)
        windows = LiveWindows(session, participant_screen, fullscreen)
    except Exception as e:
        if ctx is not None and hasattr(ctx, "report_error"):
            ctx.report_error("Cannot start the live session", e)
            return None
        raise
    windows.show()
    if start:
        windows.start(max_frames)
    return windows


def screen_names() -> Sequence[str]:
    """The screens a participant window can go to, by index."""
    return [f"{i}: {s.name()}" for i, s in enumerate(QGuiApplication.screens())]


class LiveStartDialog(QDialog):
    """What a live session starts with: the source (a camera or a video file played as a
    camera would deliver it), the model of the tracked person, the participant's screen,
    and whether to start from the Parameters panel's gains and target.

    :meth:`options` gives the choices as a dict for :meth:`MainWindow.start_live`:
    ``source`` (int camera index or file path str), ``model`` (name), ``participant_screen``
    (int), ``fullscreen`` (bool), ``use_parameters`` (bool), ``render`` ("model", the
    default, or "video": the camera's own pixels, never with a copy or map), ``log_path``
    (str or None).
    """

    def __init__(self, doc: Any, parent: QWidget | None = None, last_file: str = ""):
        super().__init__(parent)
        self.setWindowTitle("Start a live session")
        self.doc = doc
        form = QFormLayout(self)
        intro = QLabel(
            "Tracks the person live, manipulates the face and shows only the re-rendered "
            "face on the participant's screen. The control window shows the camera, the "
            "tracking and the gains."
        )
        intro.setWordWrap(True)
        form.addRow(intro)

        self.camera_radio = QRadioButton("Camera")
        self.camera_index = QSpinBox()
        self.camera_index.setRange(0, 15)
        self.camera_index.setPrefix("index ")
        self.camera_index.setToolTip("0 is the first camera (/dev/video0), 1 the next")
        row = QHBoxLayout()
        row.addWidget(self.camera_radio)
        row.addWidget(self.camera_index)
        row.addStretch(1)
        form.addRow("Source:", row)
        self.file_radio = QRadioButton("Video file")
        self.file_edit = QLineEdit(last_file)
        self.file_edit.setPlaceholderText("a video, played at its frame rate (a rehearsal)")
        browse = QPushButton("Browse\u2026")
        browse.clicked.connect(self._browse)
        row = QHBoxLayout()
        row.addWidget(self.file_radio)
        row.addWidget(self.file_edit, 1)
        row.addWidget(browse)
        form.addRow("", row)
        self.camera_radio.setChecked(True)
        self.file_edit.textEdited.connect(lambda _t: self.file_radio.setChecked(True))

        self.model_box = QComboBox()
        for name, ref in doc.models.items():
            self.model_box.addItem(f"{name}" + (f"  ({ref.person})" if ref.person else ""), name)
        i = self.model_box.findData(doc.current_model)
        self.model_box.setCurrentIndex(max(i, 0))
        form.addRow("Model:", self.model_box)

        self.screen_box = QComboBox()
        screens = QGuiApplication.screens()
        for k, sc in enumerate(screens):
            g = sc.geometry()
            self.screen_box.addItem(f"screen {k}: {sc.name()} {g.width()}x{g.height()}", k)
        self.screen_box.setCurrentIndex(max(0, len(screens) - 1))
        self.screen_box.setToolTip("Usually the second monitor, the one the participant sees")
        form.addRow("Participant screen:", self.screen_box)
        self.fullscreen = QCheckBox("Full screen")
        # one screen: a full-screen participant window (no cursor) would hide everything
        # else, the control window included; a window is the safe default for a rehearsal
        self.fullscreen.setChecked(len(screens) > 1)
        self.fullscreen.setToolTip(
            "The participant's screen shows only the rendered face; Esc does not close it: "
            "close the control window (or Live > Stop) to end the session"
        )
        form.addRow("", self.fullscreen)

        m = doc.manipulation
        target = f", face of {m.transfer_target}" if m.transfer_target else ""
        self.use_parameters = QCheckBox(
            f"Start with the Parameters panel's settings (shape {m.shape_gain:g}, "
            f"appearance {m.appearance_gain:g}, pose {m.pose_gain:g}{target})"
        )
        self.use_parameters.setChecked(True)
        form.addRow("", self.use_parameters)

        # what the participant sees of the face: the model's render (the default: never a
        # camera pixel) or the camera frame with its face warped (own face only)
        self.render_box = QComboBox()
        for mode in RENDER_ITEMS:
            self.render_box.addItem(RENDER_LABELS[mode], mode)
        self.render_box.setToolTip(
            "Model-only (default): the model's face on the plain background, never a camera "
            "pixel. Video pixels: the camera frame itself with its face warped to the "
            "manipulated shape; the participant sees the camera's picture. Own face only: a "
            "copy or map onto another face is always model-only. It can be switched in the "
            "control window, and the log names it for every frame."
        )
        self._target = m.transfer_target if m.transfer_target in doc.models else None
        form.addRow("Face shown:", self.render_box)
        self.use_parameters.toggled.connect(lambda *_: self._check())

        self.log_edit = QLineEdit()
        self.log_edit.setPlaceholderText("optional: a CSV log of every frame and setting")
        log_browse = QPushButton("Browse\u2026")
        log_browse.clicked.connect(self._browse_log)
        row = QHBoxLayout()
        row.addWidget(self.log_edit, 1)
        row.addWidget(log_browse)
        form.addRow("Session log:", row)

        self.problem = QLabel("")
        self.problem.setStyleSheet("color: #d04040;")
        self.problem.setWordWrap(True)
        form.addRow(self.problem)
        self.buttons = QDialogButtonBox(
            QDialogButtonBox.StandardButton.Ok | QDialogButtonBox.StandardButton.Cancel
        )
        self.start_button = self.buttons.button(QDialogButtonBox.StandardButton.Ok)
        self.start_button.setText("Start")
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        form.addRow(self.buttons)
        for sig in (
            self.camera_radio.toggled,
            self.file_edit.textChanged,
            self.model_box.currentIndexChanged,
        ):
            sig.connect(lambda *_: self._check())
        self._check()

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self,
            "A video to play as the camera",
            self.file_edit.text(),
            "Videos (*.mp4 *.mov *.m4v *.mkv *.avi *.webm);;All files (*)",
        )
        if path:
            self.file_edit.setText(path)
            self.file_radio.setChecked(True)

    def _browse_log(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self, "Session log", self.log_edit.text() or "live-session.csv", "CSV (*.csv)"
        )
        if path:
            self.log_edit.setText(path)

    def _copies_onto_another_face(self) -> bool:
        """Whether the session starts with a copy or map onto another face (the Parameters
        panel's target, taken over), which only the model-only render may show."""
        return (
            self.use_parameters.isChecked()
            and self._target is not None
            and self._target != self.model_box.currentData()
        )

    def problem_text(self) -> str:
        """Why the session cannot start with these choices ("" when it can)."""
        from pathlib import Path

        if self.model_box.count() == 0:
            return "There is no model yet: build one (Model panel) or open a model file."
        if self.file_radio.isChecked():
            f = self.file_edit.text().strip()
            if not f:
                return "Choose the video file to play, or use a camera."
            if not Path(f).is_file():
                return f"There is no file {f}."
        return ""

    def _check(self) -> None:
        if self._copies_onto_another_face():
            self.render_box.setCurrentIndex(RENDER_ITEMS.index("model"))
            self.render_box.setEnabled(False)
            self.render_box.setToolTip(
                f"Model-only: the session starts with the face of {self._target}, and a copy "
                "or map never shows a pixel of the camera"
            )
        else:
            self.render_box.setEnabled(True)
        text = self.problem_text()
        self.problem.setText(text)
        self.problem.setVisible(bool(text))
        self.start_button.setEnabled(not text)

    def options(self) -> dict[str, Any]:
        log = self.log_edit.text().strip()
        return {
            "source": (
                self.file_edit.text().strip()
                if self.file_radio.isChecked()
                else int(self.camera_index.value())
            ),
            "model": self.model_box.currentData(),
            "participant_screen": self.screen_box.currentData(),
            "fullscreen": self.fullscreen.isChecked(),
            "use_parameters": self.use_parameters.isChecked(),
            "render": self.render_box.currentData(),
            "log_path": log or None,
        }
