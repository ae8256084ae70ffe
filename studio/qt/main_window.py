"""The main window: the panels as docks, the menus, the status bar, autosave and recovery.

Layout: the centre panels (Labelling, Tracking) tabbed in the big area on the left, the
others (Model, Parameters, Export) tabbed on the right. While the session has no clips a
first-run page takes the big area instead and says what to do (import a video, or open the
demo session).

The window owns no session state: it shows ``ctx.document``'s name, dirty flag, history
and current clip and frame, and replaces the document (File > New / Open, crash recovery)
through :meth:`StudioContext.set_document`, after which it rebuilds the panels on the new
document. Every question it asks goes through :meth:`MainWindow.ask`, which tests replace.
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path

from PySide6.QtCore import QByteArray, QEvent, QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QFrame,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QMainWindow,
    QMessageBox,
    QProgressBar,
    QProgressDialog,
    QPushButton,
    QTabWidget,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

import studio
from studio.document import (
    Autosaver,
    Document,
    default_autosave_dir,
    discard_recoverable,
    find_recoverable,
    load_project,
    recover,
    save_project,
)
from studio.document.project import PROJECT_SUFFIX
from studio.errors import StudioError
from studio.qt.context import StudioContext
from studio.qt.panels.style import hint_colour
from studio.qt.widgets import install_wheel_guard

log = logging.getLogger(__name__)

APP_NAME = "Stimulus Studio"
MAX_RECENT = 8
Button = QMessageBox.StandardButton

QUICK_START = """
<h3>Quick start</h3>
<ol>
<li><b>Import a video</b> of one person (File &gt; Import Video&hellip;), or open the demo
session to look around first.</li>
<li><b>Label 15&ndash;30 frames</b> in the Labelling panel. <i>Suggest frames&hellip;</i>
picks frames that cover the clip's expressions and, with the 68-point predictor installed,
auto-landmarks them all. Review each one (N goes to the next frame to label, Z zooms to
the face) and drag the points that are off into place. Without the predictor, click the
points in the order the template guide shows (Enter accepts the predicted ring), or use
<i>Fit from nearest labelled frame</i> (G) once 3 frames are labelled. A drag is one undo
step (Ctrl+Z).</li>
<li><b>Build the model</b> in the Model panel; watch its mean face and modes to check it.</li>
<li><b>Track</b> the video with the model (Tracking panel) and correct bad frames.</li>
<li><b>Manipulate</b> (Parameters panel: exaggerate, attenuate, copy or map an expression
onto another identity) and <b>export</b> the stimulus video (Export panel).</li>
<li><b>Live</b> (Live &gt; Start Live Session&hellip;): track a camera with the model and
show the manipulated face on the participant's screen.</li>
</ol>
<p>Keys on the canvas: click to place, drag to move, Shift-drag to select, Delete to
un-place, wheel to zoom, Z / F face / whole frame, A auto-landmark, N next frame to label,
R review the labelled frames worst first, Left/Right for frames, PageUp/PageDown for
labelled and suggested frames. Ctrl-click frames in the strip (Ctrl+Shift+A: every labelled
one) and a dragged point moves on all of them. The session is autosaved; File &gt; Save
writes a project you can move or share.</p>
"""

ABOUT = f"""
<h3>{APP_NAME} {studio.__version__}</h3>
<p>Make face stimuli from video: person-specific Active Appearance Models, tracking,
exaggeration, attenuation and transfer of expressions, and photo-realistic
re-rendering.</p>
<p>After B.-J. Theobald, I. Matthews, M. Mangini, J. R. Spies, T. R. Brick, J. F. Cohn and
S. M. Boker (2009), <i>Mapping and manipulating facial expression</i>, Language and Speech
52(2&ndash;3), 369&ndash;386.</p>
<p>The optional 68-point auto-landmarker uses dlib's predictor, trained on the iBUG 300-W
data set, which is licensed for non-commercial research use only.</p>
"""


def project_display_name(path: Path | None) -> str:
    if path is None:
        return "Untitled"
    name = path.name
    return name[: -len(PROJECT_SUFFIX)] if name.endswith(PROJECT_SUFFIX) else path.stem


def _demo_job(directory, progress=None, cancel=None):
    from studio.pipeline import demo

    make = getattr(demo, "make_demo", None)
    if make is None:
        raise StudioError("this version of the studio has no demo session yet")
    return Path(make(directory, progress=progress))


# ====================================================================== first-run page
class WelcomePage(QWidget):
    """What a new session shows: what the studio does and what to do first."""

    def __init__(self, window: MainWindow):
        super().__init__()
        self.window_ = window
        outer = QVBoxLayout(self)
        outer.addStretch(1)
        box = QFrame()
        box.setMaximumWidth(640)
        v = QVBoxLayout(box)
        title = QLabel(f"<h1>{APP_NAME}</h1>")
        v.addWidget(title)
        intro = QLabel(
            "Make face stimuli from video. Label 15\u201330 frames of a person, build their "
            "Active Appearance Model, track the video, then exaggerate, attenuate or transfer "
            "the expressions and export stimulus videos."
        )
        intro.setWordWrap(True)
        v.addWidget(intro)
        v.addSpacing(12)
        v.addWidget(QLabel("<b>Start here:</b>"))
        row = QHBoxLayout()
        self.import_btn = QPushButton("Import a video\u2026")
        self.import_btn.setMinimumHeight(40)
        self.import_btn.clicked.connect(window.import_video_dialog)
        row.addWidget(self.import_btn)
        self.demo_btn = QPushButton("Open the demo session")
        self.demo_btn.setMinimumHeight(40)
        self.demo_btn.setToolTip("A talking face, labelled, modelled and tracked: look around")
        self.demo_btn.clicked.connect(lambda: window.open_demo())
        row.addWidget(self.demo_btn)
        self.open_btn = QPushButton("Open a project\u2026")
        self.open_btn.setMinimumHeight(40)
        self.open_btn.clicked.connect(window.open_dialog)
        row.addWidget(self.open_btn)
        v.addLayout(row)
        v.addSpacing(8)
        self.recent_label = QLabel("<b>Recent projects:</b>")
        v.addWidget(self.recent_label)
        self.recent = QListWidget()
        self.recent.itemActivated.connect(
            lambda it: window.open_project(Path(it.data(Qt.ItemDataRole.UserRole)))
        )
        v.addWidget(self.recent)
        v.addSpacing(8)
        steps = QLabel(
            "<b>The steps:</b> 1 import a video \u2192 2 label frames (Labelling) \u2192 "
            "3 build the model (Model) \u2192 4 track (Tracking) \u2192 5 manipulate "
            "(Parameters) \u2192 6 export (Export). Help \u203a Quick Start explains each."
        )
        steps.setWordWrap(True)
        steps.setStyleSheet(f"color: {hint_colour()};")
        v.addWidget(steps)
        h = QHBoxLayout()
        h.addStretch(1)
        h.addWidget(box, 3)
        h.addStretch(1)
        outer.addLayout(h)
        outer.addStretch(2)

    def set_recent(self, paths: list[str]) -> None:
        self.recent.clear()
        for p in paths:
            it = QListWidgetItem(f"{project_display_name(Path(p))}   \u2014   {p}")
            it.setData(Qt.ItemDataRole.UserRole, p)
            self.recent.addItem(it)
        rows = min(len(paths), 5)
        self.recent.setFixedHeight(rows * self.recent.sizeHintForRow(0) + 8 if rows else 0)
        self.recent.setVisible(bool(paths))
        self.recent_label.setVisible(bool(paths))


# ====================================================================== status bar job widget
class JobStatus(QWidget):
    """The running job's name, a progress bar and a cancel button (shown while busy)."""

    def __init__(self, ctx: StudioContext):
        super().__init__()
        self.ctx = ctx
        h = QHBoxLayout(self)
        h.setContentsMargins(0, 0, 0, 0)
        self.label = QLabel("")
        h.addWidget(self.label)
        self.bar = QProgressBar()
        self.bar.setMaximumWidth(180)
        self.bar.setMaximumHeight(14)
        self.bar.setTextVisible(False)
        h.addWidget(self.bar)
        self.cancel = QToolButton(text="Cancel")
        self.cancel.setToolTip("Cancel the running job")
        self.cancel.clicked.connect(self._cancel)
        h.addWidget(self.cancel)
        self._show_timer = QTimer(self)
        self._show_timer.setSingleShot(True)
        self._show_timer.setInterval(250)  # short jobs never flash the bar
        self._show_timer.timeout.connect(self._refresh)
        jobs = ctx.jobs
        jobs.started.connect(lambda _n: self._show_timer.start())
        jobs.progress.connect(self._progress)
        jobs.finished.connect(lambda _n: self._refresh())
        jobs.failed.connect(lambda _n, _m: self._refresh())
        self.setVisible(False)

    def _progress(self, name: str, done: int, total: int) -> None:
        jobs = self.ctx.jobs.jobs()
        if jobs and jobs[-1].name == name:
            self.bar.setRange(0, max(total, 1))
            self.bar.setValue(done)
            self._set_label(jobs, done, total)

    def _set_label(self, jobs, done: int, total: int) -> None:
        """``Name… 7 / 20 (+1)``: the count beside the bar (the bar alone did not say how
        far a 20-frame auto-landmark batch or a 282-frame track had got)."""
        more = f" (+{len(jobs) - 1})" if len(jobs) > 1 else ""
        count = f" {done} / {total}" if total else ""
        self.label.setText(f"{jobs[-1].name}\u2026{count}{more}")

    def _refresh(self) -> None:
        jobs = self.ctx.jobs.jobs()
        if not jobs:
            self.setVisible(False)
            return
        job = jobs[-1]
        done, total = job.progress
        self._set_label(jobs, done, total)
        if total:
            self.bar.setRange(0, total)
            self.bar.setValue(done)
        else:
            self.bar.setRange(0, 0)  # busy indicator
        self.setVisible(True)

    def _cancel(self) -> None:
        jobs = self.ctx.jobs.jobs()
        if jobs:
            jobs[-1].cancel()
            self.ctx.status(f"Cancelling {jobs[-1].name}\u2026")


# ====================================================================== the window
class MainWindow(QMainWindow):
    """The studio's main window over ``ctx.document``.

    Parameters
    ----------
    ctx : StudioContext
    autosave_dir : path, optional
        Where autosaves and their locks go (default: the per-user state folder).
    settings : QSettings, optional
        Recent projects and the window layout (default: the user's studio settings).
    autosave_interval_s : float
        Seconds between two autosaves of a changed session.
    """

    autosave_failed = Signal(str)

    def __init__(
        self,
        ctx: StudioContext,
        *,
        autosave_dir: str | Path | None = None,
        settings: QSettings | None = None,
        autosave_interval_s: float = 30.0,
    ):
        super().__init__()
        install_wheel_guard()  # before the panels: their value widgets get StrongFocus
        self.ctx = ctx
        ctx.dialog_parent = self
        self.settings = settings or QSettings("StimulusStudio", "studio")
        self.autosave_dir = Path(autosave_dir) if autosave_dir else default_autosave_dir()
        self.autosave_interval_s = float(autosave_interval_s)
        self.autosaver: Autosaver | None = None
        self._pending_recovery: list = []  # recovered autosaves to discard once saved
        self.panels: dict[str, QWidget] = {}
        self.docks: dict[str, QDockWidget] = {}
        #: the left dock's share of the two side-by-side docks' width: what a window resize
        #: keeps; measured while the window keeps its width
        self._dock_share: float | None = None
        self._share_window_width = -1
        self.live = None  # the LiveWindows of the running live session
        self.setObjectName("StudioMainWindow")
        self.setDockOptions(
            QMainWindow.DockOption.AnimatedDocks
            | QMainWindow.DockOption.AllowTabbedDocks
            | QMainWindow.DockOption.AllowNestedDocks
        )
        self.setTabPosition(Qt.DockWidgetArea.AllDockWidgetAreas, QTabWidget.TabPosition.North)
        self.resize(1600, 1000)
        self.setMinimumSize(1000, 650)

        self.welcome = WelcomePage(self)
        self.setCentralWidget(self.welcome)
        self._build_actions()
        self._build_status_bar()
        self._build_panels()
        self._build_menus()
        self._default_state = self.saveState()
        geom = self.settings.value("window/geometry")
        if isinstance(geom, QByteArray) and not geom.isEmpty():
            self.restoreGeometry(geom)
        state = self.settings.value("window/state")
        if isinstance(state, QByteArray) and not state.isEmpty():
            self.restoreState(state)

        ctx.status_message.connect(self._show_status)
        ctx.document_replaced.connect(self._on_document_replaced)
        self.autosave_failed.connect(self._on_autosave_failed)
        self._autosave_timer = QTimer(self)
        self._autosave_timer.setInterval(1000)
        self._autosave_timer.timeout.connect(self._autosave_tick)
        self._autosave_timer.start()
        self._attach_document()

    # ------------------------------------------------------------------ building
    def _build_actions(self) -> None:
        def act(text, slot, shortcut=None, tip=None) -> QAction:
            a = QAction(text, self)
            if shortcut is not None:
                a.setShortcut(QKeySequence(shortcut))
            if tip:
                a.setStatusTip(tip)
            a.triggered.connect(lambda _checked=False: slot())
            return a

        K = QKeySequence.StandardKey
        self.act_new = act("&New", self.new_session, K.New, "Start a new, empty session")
        self.act_open = act("&Open\u2026", self.open_dialog, K.Open, "Open a project")
        self.act_save = act("&Save", self.save, K.Save, "Save the session")
        self.act_save_as = act("Save &As\u2026", self.save_as_dialog, K.SaveAs)
        self.act_import_video = act(
            "&Import Video\u2026", self.import_video_dialog, "Ctrl+I", "Add a video clip"
        )
        self.act_import_lm = act(
            "Import &Landmarks\u2026",
            lambda: self._labelling("import_landmarks_dialog"),
            tip="Import a folder of .pts / .ljson files into the current clip",
        )
        self.act_export_lm = act(
            "&Export Landmarks\u2026",
            lambda: self._labelling("export_landmarks_dialog"),
            tip="Write the current clip's labelled frames as .pts / .ljson files",
        )
        self.act_demo = act("Open the &Demo Session", lambda: self.open_demo())
        self.act_quit = act("&Quit", self.close, K.Quit)
        self.act_undo = act("&Undo", lambda: self.ctx.document.undo(), K.Undo)
        self.act_redo = act("&Redo", lambda: self.ctx.document.redo(), K.Redo)
        self.act_live = act(
            "&Start Live Session\u2026",
            self.start_live_dialog,
            "Ctrl+L",
            "Track a camera (or a video file) live and show the manipulated face on the "
            "participant's screen",
        )
        self.act_stop_live = act("S&top Live Session", self.stop_live)
        self.act_quick = act("&Quick Start", self.show_quick_start, K.HelpContents)
        self.act_about = act("&About " + APP_NAME, self.show_about)
        self.act_reset_layout = act("&Reset Layout", self.reset_layout)

    def _build_menus(self) -> None:
        mb = self.menuBar()
        m = mb.addMenu("&File")
        for a in (self.act_new, self.act_open):
            m.addAction(a)
        self.recent_menu = m.addMenu("Open &Recent")
        m.addAction(self.act_demo)
        m.addSeparator()
        m.addAction(self.act_save)
        m.addAction(self.act_save_as)
        m.addSeparator()
        m.addAction(self.act_import_video)
        m.addAction(self.act_import_lm)
        m.addAction(self.act_export_lm)
        m.addSeparator()
        m.addAction(self.act_quit)
        e = mb.addMenu("&Edit")
        e.addAction(self.act_undo)
        e.addAction(self.act_redo)
        self.view_menu = mb.addMenu("&View")
        self._fill_view_menu()
        self.live_menu = mb.addMenu("&Live")
        self.live_menu.addAction(self.act_live)
        self.live_menu.addAction(self.act_stop_live)
        h = mb.addMenu("&Help")
        h.addAction(self.act_quick)
        h.addAction(self.act_about)
        self._update_recent_menu()

    def _fill_view_menu(self) -> None:
        self.view_menu.clear()
        for title, dock in self.docks.items():
            a = dock.toggleViewAction()
            a.setText(title)
            sc = getattr(type(self.panels[title]), "shortcut", None)
            if sc:
                a.setShortcut(QKeySequence(sc))
            self.view_menu.addAction(a)
        self.view_menu.addSeparator()
        self.view_menu.addAction(self.act_reset_layout)

    def _build_status_bar(self) -> None:
        sb = self.statusBar()
        self.where_label = QLabel("")
        self.job_status = JobStatus(self.ctx)
        sb.addPermanentWidget(self.job_status)
        sb.addPermanentWidget(self.where_label)

    def _build_panels(self) -> None:
        from studio.qt.panels import PANELS

        first: dict[str, QDockWidget] = {}
        areas = {
            "centre": Qt.DockWidgetArea.LeftDockWidgetArea,
            "left": Qt.DockWidgetArea.LeftDockWidgetArea,
            "right": Qt.DockWidgetArea.RightDockWidgetArea,
            "bottom": Qt.DockWidgetArea.BottomDockWidgetArea,
        }
        for cls in PANELS:
            title = getattr(cls, "title", cls.__name__)
            try:
                panel = cls(self.ctx)
            except Exception as e:  # noqa: BLE001 - one broken panel must not stop the studio
                log.exception("panel %s failed to start", title)
                self.ctx.report_error(f"The {title} panel could not start", e)
                continue
            dock = QDockWidget(title, self)
            dock.setObjectName(f"dock-{cls.__name__}")
            dock.setWidget(panel)
            dock.setFeatures(
                QDockWidget.DockWidgetFeature.DockWidgetMovable
                | QDockWidget.DockWidgetFeature.DockWidgetFloatable
                | QDockWidget.DockWidgetFeature.DockWidgetClosable
            )
            where = getattr(cls, "dock_area", "right")
            where = where if where in areas else "right"
            key = "centre" if where in ("centre", "left") else where
            self.addDockWidget(areas[where], dock)
            if key in first:
                self.tabifyDockWidget(first[key], dock)
            else:
                first[key] = dock
            self.panels[title] = panel
            self.docks[title] = dock
        for dock in first.values():
            dock.raise_()
        self._first_docks = first
        self._size_docks()
        for dock in self.docks.values():
            dock.installEventFilter(self)
        QTimer.singleShot(0, self._note_dock_share)  # (the first layout's share)

    def _size_docks(self) -> None:
        first = self._first_docks
        if "centre" in first and "right" in first:
            w = max(self.width(), 1000)
            self.resizeDocks(
                [first["centre"], first["right"]],
                [int(w * 0.70), int(w * 0.30)],
                Qt.Orientation.Horizontal,
            )

    def _rebuild_panels(self) -> None:
        state = self.saveState()
        for dock in self.docks.values():
            self.removeDockWidget(dock)
            dock.setObjectName("")  # so restoreState finds only the new docks
            dock.setParent(None)
            dock.widget().deleteLater()
            dock.deleteLater()
        self.panels.clear()
        self.docks.clear()
        self._build_panels()
        self.restoreState(state)
        self._fill_view_menu()

    # ------------------------------------------------------------------ the document
    @property
    def document(self) -> Document:
        return self.ctx.document

    def _attach_document(self) -> None:
        doc = self.ctx.document
        for name in ("dirty_changed", "path_changed", "history_changed"):
            doc.connect(name, self._on_session_changed)
        for name in ("clips_changed", "current_clip_changed", "current_frame_changed"):
            doc.connect(name, self._on_where_changed)
        doc.connect("landmarks_changed", self._on_landmarks_changed)
        self._start_autosaver()
        self._on_session_changed(None)
        self._on_where_changed(None)
        self._update_live_actions()

    def _on_document_replaced(self, _doc) -> None:
        self._rebuild_panels()
        self._attach_document()

    def _start_autosaver(self) -> None:
        if self.autosaver is not None:
            self.autosaver.close()
        try:
            self.autosaver = Autosaver(
                self.ctx.document,
                self.autosave_dir,
                interval_s=self.autosave_interval_s,
                on_error=lambda e: self.autosave_failed.emit(str(e)),
            )
        except OSError as e:
            self.autosaver = None
            self._show_status(f"Autosave is off: {e}", 10000)

    def _autosave_tick(self) -> None:
        if self.autosaver is not None:
            try:
                self.autosaver.tick()
            except Exception as e:  # noqa: BLE001 - never let autosave break the GUI
                self._on_autosave_failed(str(e))

    def _on_autosave_failed(self, message: str) -> None:
        self._show_status(f"Autosave failed: {message}", 10000)

    def _on_session_changed(self, _ev) -> None:
        doc = self.ctx.document
        name = project_display_name(doc.path)
        self.setWindowTitle(f"{name}{'*' if doc.dirty else ''} \u2014 {APP_NAME}")
        st = doc.undo_stack
        self.act_undo.setEnabled(st.can_undo)
        self.act_redo.setEnabled(st.can_redo)
        self.act_undo.setText(f"&Undo {st.undo_text}" if st.can_undo else "&Undo")
        self.act_redo.setText(f"&Redo {st.redo_text}" if st.can_redo else "&Redo")

    def _on_where_changed(self, _ev) -> None:
        doc = self.ctx.document
        has_clips = bool(doc.clips)
        self._show_first_run(not has_clips)
        clip = doc.current_clip
        self.act_import_lm.setEnabled(clip is not None)
        self.act_export_lm.setEnabled(clip is not None)
        if clip is None:
            self.where_label.setText("no clip" if has_clips else "")
            return
        n = f" of {clip.n_frames}" if clip.n_frames else ""
        pts = doc.get_landmarks(clip.id, doc.current_frame)
        state = ""
        if pts is not None:
            import numpy as np

            k = int(np.all(np.isfinite(pts), 1).sum())
            state = f" \u00b7 labelled {k}/{doc.n_points}"
        self.where_label.setText(f"{clip.id} \u00b7 frame {doc.current_frame}{n}{state}")

    def _on_landmarks_changed(self, ev) -> None:
        doc = self.ctx.document
        if ev.clip_id == doc.current_clip_id and ev.frame_index == doc.current_frame:
            self._on_where_changed(None)

    def _show_first_run(self, on: bool) -> None:
        """The first-run page takes the big area while there are no clips."""
        if on == self.welcome.isVisible() and hasattr(self, "_first_run_shown"):
            return
        self._first_run_shown = on
        self.welcome.set_recent(self.recent_projects())
        self.welcome.setVisible(on)
        for title, dock in self.docks.items():
            if getattr(type(self.panels[title]), "dock_area", "right") in ("centre", "left"):
                dock.setVisible(not on)
        if not on:
            if "centre" in self._first_docks:
                self._first_docks["centre"].raise_()
            QTimer.singleShot(0, self._size_docks)

    def _show_status(self, text: str, timeout_ms: int = 5000) -> None:
        self.statusBar().showMessage(text, int(timeout_ms))

    # ------------------------------------------------------------------ questions (tests replace)
    def ask(self, title: str, text: str, buttons, default=None, informative: str = ""):
        """Ask the user; returns the QMessageBox.StandardButton pressed."""
        box = QMessageBox(self)
        box.setIcon(QMessageBox.Icon.Question)
        box.setWindowTitle(title)
        box.setText(text)
        if informative:
            box.setInformativeText(informative)
        box.setStandardButtons(buttons)
        if default is not None:
            box.setDefaultButton(default)
        return Button(box.exec())

    def maybe_save(self) -> bool:
        """If the session has unsaved changes, ask to save them; False means "cancel"."""
        doc = self.ctx.document
        if not doc.dirty:
            return True
        answer = self.ask(
            APP_NAME,
            f"Save the changes to {project_display_name(doc.path)}?",
            Button.Save | Button.Discard | Button.Cancel,
            Button.Save,
            "Your changes are lost if you don't save them.",
        )
        if answer == Button.Save:
            return self.save()
        return answer == Button.Discard

    # ------------------------------------------------------------------ file actions
    def new_session(self) -> None:
        if self.maybe_save():
            self._replace(Document(self.ctx.document.template))
            self._show_status("New session")

    def _replace(self, doc: Document) -> None:
        if self.autosaver is not None:
            self.autosaver.close()  # the old session was saved or discarded
            self.autosaver = None
        self.ctx.set_document(doc)

    def open_dialog(self) -> None:
        if not self.maybe_save():
            return
        path, _ = QFileDialog.getOpenFileName(
            self, "Open a project", str(self._last_dir()), f"Studio projects (*{PROJECT_SUFFIX})"
        )
        if path:
            self.open_project(Path(path), ask_save=False)

    def open_project(self, path: Path, ask_save: bool = True) -> bool:
        """Open the project at ``path`` (replacing the session); False on failure."""
        if ask_save and not self.maybe_save():
            return False
        try:
            doc = load_project(path)
        except (StudioError, OSError) as e:
            self.ctx.report_error("Cannot open the project", e)
            return False
        self._replace(doc)
        self._add_recent(doc.path or Path(path))
        missing = doc.missing_files()
        if missing:
            names = ", ".join(p.name for p in missing[:3])
            self._show_status(f"Missing files: {names}{'...' if len(missing) > 3 else ''}", 15000)
        else:
            self._show_status(f"Opened {project_display_name(doc.path)}")
        return True

    def save(self) -> bool:
        doc = self.ctx.document
        if doc.path is None:
            return self.save_as_dialog()
        return self.save_to(doc.path)

    def save_dialog_start(self) -> Path:
        """Where *Save As* proposes to save: the project's own file; for an untitled
        session the folder the session's ``models/`` and ``stimuli/`` go to (beside the
        first video when it is writable), named after the first clip, so the project, its
        models and its stimuli stay together."""
        from studio.qt.panels.model import default_output_dir

        doc = self.ctx.document
        if doc.path is not None:
            return doc.path
        if not doc.clips:
            return self._last_dir() / f"untitled{PROJECT_SUFFIX}"
        folder = default_output_dir(doc, "models").parent
        stem = re.sub(r"[^A-Za-z0-9_.\-]+", "_", doc.clips[0].id).strip("_.") or "untitled"
        return folder / f"{stem}{PROJECT_SUFFIX}"

    def save_as_dialog(self) -> bool:
        start = str(self.save_dialog_start())
        path, _ = QFileDialog.getSaveFileName(
            self, "Save the project", start, f"Studio projects (*{PROJECT_SUFFIX})"
        )
        if not path:
            return False
        if not path.endswith(PROJECT_SUFFIX):
            path = path[: -len(".json")] if path.endswith(".json") else path
            path += PROJECT_SUFFIX
        return self.save_to(Path(path))

    def save_to(self, path: Path) -> bool:
        """Save the session as ``path`` (a ``.studio.json``); False on failure."""
        try:
            saved = save_project(self.ctx.document, path)
        except (StudioError, OSError, ValueError) as e:
            self.ctx.report_error("Cannot save the project", e)
            return False
        self._add_recent(saved)
        for rec in self._pending_recovery:
            try:
                discard_recoverable(rec)
            except (StudioError, OSError) as e:
                log.warning("could not remove the recovered autosave %s: %s", rec, e)
        self._pending_recovery = []
        if self.autosaver is not None:
            self.autosaver.save_now()  # the session equals its file: drop the autosave
        self._show_status(f"Saved {saved}")
        return True

    def import_video_dialog(self) -> None:
        paths, _ = QFileDialog.getOpenFileNames(
            self,
            "Import videos",
            str(self._last_dir()),
            "Videos (*.mp4 *.mov *.m4v *.mkv *.avi *.webm);;All files (*)",
        )
        for p in paths:
            self.import_video(Path(p))

    def import_video(self, path: Path, person: str | None = None) -> str | None:
        """Add a clip for the video at ``path`` and show it; returns the clip id."""
        from studio.io.video import probe

        try:
            info = probe(path)
        except StudioError as e:
            self.ctx.report_error("Cannot import the video", e)
            return None
        doc = self.ctx.document
        clip = doc.add_clip(
            path,
            person=person if person is not None else Path(path).stem,
            fps=info.fps,
            n_frames=info.n_frames,
        )
        doc.set_current(clip.id, 0)
        self._show_status(
            f"Imported {Path(path).name}: {info.n_frames} frames, {info.width}x{info.height}, "
            f"{info.fps:.2f} fps. Next: label frames (Suggest frames\u2026 picks them).",
            15000,
        )
        return clip.id

    def _labelling(self, method: str) -> None:
        panel = self.panels.get("Labelling")
        if panel is not None:
            getattr(panel, method)()

    # ------------------------------------------------------------------ demo
    def open_demo(self, wait: bool = False, directory: Path | None = None) -> bool:
        """Generate (first time) and open the demo session. With ``wait`` the call returns
        when it is open (a progress dialog shows meanwhile); False on failure."""
        from studio.pipeline.demo import default_demo_dir

        if not self.maybe_save():
            return False
        d = Path(directory) if directory is not None else default_demo_dir()
        dlg = QProgressDialog("Preparing the demo session\u2026", None, 0, 100, self)
        dlg.setWindowTitle(APP_NAME)
        dlg.setMinimumDuration(300)
        dlg.setWindowModality(Qt.WindowModality.WindowModal)
        dlg.setValue(0)
        result: dict[str, object] = {}

        def progress(name, done, total):
            if name == "Demo session" and total:
                dlg.setValue(int(100 * done / total))

        def done(path):
            result["path"] = path

        def failed(exc):
            result["error"] = exc

        self.ctx.jobs.progress.connect(progress)
        job = self.ctx.jobs.start(
            "Demo session", _demo_job, directory=d, on_done=done, on_error=failed
        )
        if wait:
            self.ctx.jobs.wait_all(600.0)
        else:
            # finish asynchronously
            def finish(name):
                if name == "Demo session" and not job.is_running:
                    self.ctx.jobs.finished.disconnect(finish)
                    self.ctx.jobs.failed.disconnect(finish_failed)
                    self._finish_demo(dlg, result, progress)

            def finish_failed(name, _msg):
                finish(name)

            self.ctx.jobs.finished.connect(finish)
            self.ctx.jobs.failed.connect(finish_failed)
            return True
        return self._finish_demo(dlg, result, progress)

    def _finish_demo(self, dlg, result, progress) -> bool:
        try:
            self.ctx.jobs.progress.disconnect(progress)
        except (RuntimeError, TypeError):
            pass
        dlg.reset()
        dlg.deleteLater()
        if "error" in result:
            self.ctx.report_error("The demo session could not be made", result["error"])
            return False
        if "path" not in result:
            return False
        return self.open_project(Path(result["path"]), ask_save=False)

    # ------------------------------------------------------------------ live mode
    def make_live_dialog(self):
        """The Live > Start dialog over the session (not shown; tests fill it in)."""
        from studio.qt.live import LiveStartDialog

        last = self.settings.value("live/file", "")
        return LiveStartDialog(self.ctx.document, self, last_file=str(last or ""))

    def start_live_dialog(self) -> None:
        if self.live is not None:
            self.live.control.raise_()
            self.live.control.activateWindow()
            self._show_status("A live session is running: its control window is in front")
            return
        dlg = self.make_live_dialog()
        if dlg.exec() == dlg.DialogCode.Accepted:
            self.start_live(dlg.options())

    def start_live(self, options: dict, **session_kwargs):
        """Open the live windows and start a session with the dialog's ``options`` (see
        :class:`studio.qt.live.LiveStartDialog`); ``session_kwargs`` go to the
        :class:`~studio.pipeline.live.LiveSession`. Returns the LiveWindows, or None (the
        reason went to the status bar or an error message)."""
        from studio.qt.live import open_live_windows

        if self.live is not None:
            self._show_status("A live session is running already: stop it first")
            return None
        doc = self.ctx.document
        name = options.get("model") or doc.current_model
        if name is None or name not in doc.models:
            self._show_status("Build or open a model first: live mode tracks with it", 10000)
            return None
        try:
            model = self.ctx.model(name)
        except (StudioError, OSError) as e:
            self.ctx.report_error("Cannot load the model for the live session", e)
            return None
        kw = dict(session_kwargs)
        targets = {}
        for other in doc.models:  # the faces the control window can switch to
            if other != name:
                try:
                    targets[other] = self.ctx.model(other)
                except (StudioError, OSError) as e:
                    log.warning("live: target model %s not loaded: %s", other, e)
        if targets:
            kw.setdefault("target_model", targets)
        if options.get("use_parameters", True):
            m = doc.manipulation
            values = {
                "shape_gain": m.shape_gain,
                "appearance_gain": m.appearance_gain,
                "pose_gain": m.pose_gain,
            }
            if m.transfer_target in targets:
                values.update(target=m.transfer_target, transfer=m.transfer_mode)
            kw.setdefault("settings", values)
        render = options.get("render", "model")
        if render != "model" and isinstance(kw.get("settings"), (dict, type(None))):
            values = dict(kw.get("settings") or {})
            if values.get("target") is not None:
                self._show_status(
                    "Video pixels are for the own face only: a copy or map onto "
                    f"{values['target']} is model-only",
                    10000,
                )
                return None
            values["render"] = render
            kw["settings"] = values
        if options.get("log_path"):
            kw.setdefault("log_path", options["log_path"])
        source = options.get("source", 0)
        if isinstance(source, str):
            self.settings.setValue("live/file", source)
        self._show_status("Starting the live session\u2026", 3000)
        wins = open_live_windows(
            self.ctx,
            source=source,
            model=model,
            participant_screen=options.get("participant_screen"),
            fullscreen=bool(options.get("fullscreen", True)),
            **kw,
        )
        if wins is None:
            return None
        self.live = wins
        wins.closed.connect(self._on_live_closed)
        self._update_live_actions()
        what = f"camera {source}" if isinstance(source, int) else Path(source).name
        self._show_status(f"Live session on {what} with {name}; close its window to end it")
        return wins

    def stop_live(self) -> None:
        """End the live session and close its windows."""
        if self.live is not None:
            self.live.close()

    def _on_live_closed(self) -> None:
        wins, self.live = self.live, None
        summary = getattr(wins, "summary", None)
        if summary is not None:
            n = summary.frames
            self._show_status(
                f"Live session ended: {n} frame{'s' if n != 1 else ''} shown, {summary.lost} lost",
                15000,
            )
        else:
            self._show_status("Live session ended", 5000)
        self._update_live_actions()

    def _update_live_actions(self) -> None:
        running = self.live is not None
        self.act_stop_live.setEnabled(running)
        self.act_live.setText("Show the Live Session" if running else "&Start Live Session\u2026")

    # ------------------------------------------------------------------ recovery
    def offer_recovery(self) -> bool:
        """Offer the autosaves that crashed sessions left (newest first); True if one was
        recovered and is now the session."""
        mine = self.autosaver.session_id if self.autosaver is not None else None
        try:
            found = [r for r in find_recoverable(self.autosave_dir) if r.session_id != mine]
        except OSError:
            return False
        for rec in found:
            what = (
                f"the project {project_display_name(rec.project_path)}"
                if rec.project_path
                else "an untitled session"
            )
            when = time.strftime("%d %b %Y %H:%M", time.localtime(rec.saved_at))
            answer = self.ask(
                "Recover unsaved work?",
                f"{APP_NAME} did not close properly. Unsaved changes to {what} were "
                f"autosaved at {when}.",
                Button.Yes | Button.Discard | Button.Cancel,
                Button.Yes,
                "Yes recovers them (save the session afterwards); Discard deletes the "
                "autosave; Cancel asks again next time.",
            )
            if answer == Button.Yes:
                try:
                    doc = recover(rec)
                except (StudioError, OSError) as e:
                    self.ctx.report_error("The autosave cannot be recovered", e)
                    continue
                self._replace(doc)
                if self.autosaver is not None:  # the recovered session is autosaved anew
                    self.autosaver.save_now()
                    self.autosaver.flush(5.0)
                try:
                    discard_recoverable(rec)
                except (StudioError, OSError):
                    self._pending_recovery.append(rec)
                self._show_status("Recovered the autosaved session: save it to keep it", 15000)
                return True
            if answer == Button.Discard:
                try:
                    discard_recoverable(rec)
                except (StudioError, OSError) as e:
                    self.ctx.report_error("The autosave cannot be deleted", e)
        return False

    # ------------------------------------------------------------------ recent projects
    def recent_projects(self) -> list[str]:
        v = self.settings.value("recent", [])
        if isinstance(v, str):
            v = [v]
        return [p for p in (v or []) if Path(p).exists()]

    def _add_recent(self, path: Path) -> None:
        p = str(Path(path).resolve())
        rec = [p] + [r for r in self.recent_projects() if r != p]
        self.settings.setValue("recent", rec[:MAX_RECENT])
        self._update_recent_menu()

    def _update_recent_menu(self) -> None:
        if not hasattr(self, "recent_menu"):
            return
        self.recent_menu.clear()
        recent = self.recent_projects()
        for p in recent:
            a = self.recent_menu.addAction(f"{project_display_name(Path(p))}  \u2014  {p}")
            a.triggered.connect(lambda _c=False, p=p: self.open_project(Path(p)))
        self.recent_menu.setEnabled(bool(recent))
        self.welcome.set_recent(recent)

    def _last_dir(self) -> Path:
        doc = self.ctx.document
        if doc.path is not None:
            return doc.path.parent
        rec = self.recent_projects()
        return Path(rec[0]).parent if rec else Path.home()

    # ------------------------------------------------------------------ help
    def show_quick_start(self) -> None:
        QMessageBox.information(self, "Quick start", QUICK_START)

    def show_about(self) -> None:
        QMessageBox.about(self, f"About {APP_NAME}", ABOUT)

    def reset_layout(self) -> None:
        self.restoreState(self._default_state)
        self._show_first_run(not self.ctx.document.clips)
        self._size_docks()

    # ------------------------------------------------------------------ closing
    def _side_by_side_docks(self) -> tuple[QDockWidget, QDockWidget] | None:
        """A visible docked panel of the centre (left) area and one of the right area."""
        found = {}
        for dock in self.docks.values():
            # (a dock behind another's tab reports visible, but resizing it does nothing)
            if dock.isFloating() or not dock.isVisible() or dock.visibleRegion().isEmpty():
                continue
            area = self.dockWidgetArea(dock)
            found.setdefault(area, dock)
        left = found.get(Qt.DockWidgetArea.LeftDockWidgetArea)
        right = found.get(Qt.DockWidgetArea.RightDockWidgetArea)
        return None if left is None or right is None else (left, right)

    def eventFilter(self, obj, ev) -> bool:  # noqa: N802
        # a dock resized while the window keeps its width (a dragged splitter, a dock
        # shown): the share the next window resize keeps
        if ev.type() == QEvent.Type.Resize and self.width() == self._share_window_width:
            self._note_dock_share()
        return super().eventFilter(obj, ev)

    def _note_dock_share(self) -> None:
        pair = self._side_by_side_docks()
        if pair is None:
            return
        left, right = pair
        both = left.width() + right.width()
        if both > 0:
            self._dock_share = left.width() / both
        self._share_window_width = self.width()

    def resizeEvent(self, ev) -> None:  # noqa: N802
        """A wider (or narrower) window shares the change between the video panels and
        the right docks as they shared the window: Qt gave all of it to the right docks
        (maximised at 1920 px the video views kept their 1600-px width and the settings
        grew to 800 px). Applied once the window's layout has settled."""
        super().resizeEvent(ev)
        if ev.oldSize().width() > 0 and ev.size().width() != ev.oldSize().width():
            QTimer.singleShot(30, self._keep_dock_share)

    def _keep_dock_share(self) -> None:
        pair = self._side_by_side_docks()
        if pair is not None and self._dock_share is not None:
            left, right = pair
            both = left.width() + right.width()
            left_w = round(both * self._dock_share)
            self.resizeDocks(list(pair), [left_w, both - left_w], Qt.Orientation.Horizontal)
        self._share_window_width = self.width()

    def closeEvent(self, ev) -> None:  # noqa: N802
        if not self.maybe_save():
            ev.ignore()
            return
        self.shutdown()
        ev.accept()

    def shutdown(self, keep_autosave: bool = False) -> None:
        """Stop jobs and timers, remove the autosave (unless ``keep_autosave``), save the
        layout. Idempotent."""
        self._autosave_timer.stop()
        self.stop_live()
        self.ctx.jobs.cancel_all()
        self.ctx.jobs.wait_all(10.0)
        if self.autosaver is not None:
            self.autosaver.close(keep=keep_autosave)
            self.autosaver = None
        self.ctx.close_videos()
        self.settings.setValue("window/geometry", self.saveGeometry())
        self.settings.setValue("window/state", self.saveState())


__all__ = ["MainWindow", "WelcomePage", "project_display_name"]
