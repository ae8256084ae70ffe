"""The model panel: build a person's AAM from the labelled frames, and look at it.

* **Models** -- the session's models (the current one is what tracking and the parameter
  panels use); open a model file, remove one.
* **Look** -- the mean face, or one mode swept over +-3 standard deviations, rendered with
  the model's own appearance on a plain background; the variance each mode explains (bars)
  and the running total (line), per component and segment.
* **Build** -- from the completely labelled frames of one person: the variance kept by the
  shape and appearance models, the render base size, one appearance model per face segment
  with its own variance. The build runs on a worker thread (progress, cancel); the model is
  saved as ``models/NAME.model.npz`` next to the project and added to the session (undoable).
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt, QTimer
from PySide6.QtGui import QImage, QPixmap
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QSpinBox,
    QStyle,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

from studio.core.defaults import DEFAULT_SHAPE_VARIANCE
from studio.errors import Cancelled, StudioError
from studio.qt.panels.labelling import training_frames
from studio.qt.panels.style import HINT_FONT, hint_colour, readable
from studio.qt.widgets import ResultLine

VIEW_SIZE = 240
SWEEP_STEPS = 48  # frames per +-3 sd cycle
SWEEP_MS = 50
SWEEP_SD = 3.0
MAX_BASE_SIZE = 512  # a 512 px face texture is ~0.8 M pixels, already past any video face
BACKGROUND = (118, 118, 124)


# ====================================================================== Qt-free helpers
def writable_dir(d: Path) -> bool:
    """Whether new files may go in folder ``d`` (or, before it exists, in its nearest
    existing parent). False also for a folder with every write bit off: root could write
    there, but its owner marked it read-only (a shared data folder)."""
    p = Path(d)
    while not p.exists():
        if p.parent == p:
            return False
        p = p.parent
    try:
        mode = p.stat().st_mode
    except OSError:
        return False
    return p.is_dir() and os.access(p, os.W_OK) and bool(mode & 0o222)


def default_output_dir(doc, name: str) -> Path:
    """Where new files of a kind go (``name``: "models", "stimuli"): ``name/`` beside the
    project file; for an untitled session ``name/`` beside the first clip's video when that
    folder is writable, else the per-user data folder."""
    if doc.path is not None:
        return doc.path.parent / name
    for clip in doc.clips:
        d = clip.path.parent / name
        if writable_dir(d):
            return d
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "stimulus-studio" / name


def default_models_dir(doc) -> Path:
    """Where a new model file goes (:func:`default_output_dir` of "models")."""
    return default_output_dir(doc, "models")


def unique_model_name(doc, base: str) -> str:
    base = base.strip() or "model"
    name, k = base, 2
    while name in doc.models:
        name, k = f"{base} {k}", k + 1
    return name


def model_file_path(directory: Path, name: str) -> Path:
    """``directory/NAME.model.npz`` with NAME made file-safe; never an existing file."""
    stem = re.sub(r"[^A-Za-z0-9_.\-]+", "_", name).strip("_.") or "model"
    p, k = directory / f"{stem}.model.npz", 2
    while p.exists():
        p, k = directory / f"{stem}-{k}.model.npz", k + 1
    return p


def build_model_job(
    items: list[tuple],
    template,
    settings: dict[str, Any],
    path: Path,
    person: str = "",
    progress=None,
    cancel=None,
):
    """Read the training frames, build the AAM, save it to ``path``: ``(model, path)``.

    ``items`` as :func:`studio.qt.panels.labelling.training_frames` returns them;
    ``settings`` are keyword arguments of :func:`studio.core.builder.build_aam`.
    """
    from studio.core.builder import build_aam
    from studio.io.model_file import save_model
    from studio.io.video import VideoReader

    n = len(items)
    total = 1000
    images, shapes, names = [], [], []
    readers: dict[Path, VideoReader] = {}
    try:
        for k, (cid, f, vpath, pts) in enumerate(items):
            if cancel is not None and cancel():
                raise Cancelled()
            r = readers.get(vpath)
            if r is None:
                r = readers[vpath] = VideoReader(vpath)
            images.append(r.read(f))
            shapes.append(np.asarray(pts))
            names.append(f"{cid}#{f}")
            if progress is not None:
                progress(int(250 * (k + 1) / max(n, 1)), total)
    finally:
        for r in readers.values():
            r.close()

    def build_progress(done: int, steps: int) -> None:
        if progress is not None:
            progress(250 + int(700 * done / max(steps, 1)), total)

    model = build_aam(
        images,
        shapes,
        template,
        person=person,
        names=names,
        progress=build_progress,
        cancel=cancel,
        **settings,
    )
    if cancel is not None and cancel():
        raise Cancelled()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(path, model)
    if progress is not None:
        progress(total, total)
    return model, path


def render_instance(model, shape_params=None, appearance_params=None, size: int = VIEW_SIZE):
    """The model's face for the given parameters (sd), centred in a ``size`` square on a
    plain background: (size, size, 3) uint8."""
    from studio.core.shape import similarity_from_pose

    mean = model.shape.mean
    extent = float((mean.max(0) - mean.min(0)).max())
    q = similarity_from_pose(0.78 * size / max(extent, 1e-6), 0.0, size / 2, size / 2)
    centre = (mean.max(0) + mean.min(0)) / 2
    q[2:] -= np.array([[1 + q[0], -q[1]], [q[1], 1 + q[0]]]) @ centre
    bg = np.empty((size, size, 3), np.uint8)
    bg[:] = BACKGROUND
    return model.synthesize(shape_params, appearance_params, pose=q, background=bg)


def mode_list(model) -> list[tuple[str, str, int, float]]:
    """``(label, kind, index, explained fraction)`` of every mode: shape modes, then the
    appearance modes (per segment)."""
    out = []
    pca = model.shape.pca
    for i in range(model.n_shape_modes):
        out.append((f"Shape mode {i + 1}", "shape", i, pca.variances[i] / pca.total_variance))
    app = model.appearance
    multi = len(app.segments) > 1
    for seg, sl in zip(app.segments, app.mode_slices.values()):
        for j in range(seg.pca.n_modes):
            frac = seg.pca.variances[j] / seg.pca.total_variance
            label = f"Appearance {seg.name} mode {j + 1}" if multi else f"Appearance mode {j + 1}"
            out.append((label, "appearance", sl.start + j, frac))
    return out


def _qimage(rgb: np.ndarray) -> QImage:
    rgb = np.ascontiguousarray(rgb)
    h, w = rgb.shape[:2]
    return QImage(rgb.data, w, h, 3 * w, QImage.Format.Format_RGB888).copy()


# ====================================================================== the panel
class ModelPanel(QWidget):
    """Build and inspect person-specific models (see the module docstring)."""

    title = "Model"
    dock_area = "right"
    shortcut = "Ctrl+2"

    def __init__(self, ctx, parent: QWidget | None = None):
        super().__init__(parent)
        self.ctx = ctx
        self.doc = ctx.document
        self._job = None
        self._frames: dict[tuple, QPixmap] = {}
        self._step = 0
        self._timer = QTimer(self)
        self._timer.setInterval(SWEEP_MS)
        self._timer.timeout.connect(self._tick)
        self._build_ui()
        for name in (
            "template_changed",
            "clips_changed",
            "landmarks_changed",
            "labelled_frames_changed",
            "models_changed",
            "model_loaded",
            "current_model_changed",
            "current_clip_changed",
        ):
            self.doc.connect(name, getattr(self, f"_on_{name}"))
        self._reload_models()
        self._reload_people()
        self._reload_segments()
        self._update_training()
        self._show_model()

    # ------------------------------------------------------------------ UI
    def _build_ui(self) -> None:
        outer = QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QScrollArea.Shape.NoFrame)
        outer.addWidget(scroll)
        body = QWidget()
        scroll.setWidget(body)
        v = QVBoxLayout(body)
        v.setContentsMargins(6, 6, 6, 6)

        # models
        row = QHBoxLayout()
        row.addWidget(QLabel("Model:"))
        self.model_box = QComboBox()
        self.model_box.setMinimumContentsLength(12)
        self.model_box.setToolTip("The current model: tracking and the parameters use it")
        self.model_box.currentIndexChanged.connect(self._model_box_changed)
        row.addWidget(self.model_box, 1)
        self.open_btn = QToolButton(text="Open\u2026")
        self.open_btn.setToolTip("Add a model file (.model.npz) to the session")
        self.open_btn.clicked.connect(self.open_model_dialog)
        row.addWidget(self.open_btn)
        self.remove_btn = QToolButton(text="Remove")
        self.remove_btn.setToolTip("Remove the model from the session (the file stays)")
        self.remove_btn.clicked.connect(self.remove_current)
        row.addWidget(self.remove_btn)
        v.addLayout(row)
        self.summary = QLabel("")
        self.summary.setWordWrap(True)
        self.summary.setTextFormat(Qt.TextFormat.RichText)
        v.addWidget(self.summary)

        # the look
        self.look_box = look = QGroupBox("Mean face and modes")
        lv = QVBoxLayout(look)
        self.view = QLabel()
        self.view.setFixedSize(VIEW_SIZE, VIEW_SIZE)
        self.view.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self.view.setStyleSheet("background: #2a2a2e; color: #b0b0b0;")
        self.view.setWordWrap(True)
        hv = QHBoxLayout()
        hv.addStretch(1)
        hv.addWidget(self.view)
        hv.addStretch(1)
        lv.addLayout(hv)
        row = QHBoxLayout()
        self.mode_box = QComboBox()
        self.mode_box.setToolTip("Show the mean face, or sweep one mode over \u00b13 sd")
        self.mode_box.currentIndexChanged.connect(self._mode_changed)
        row.addWidget(self.mode_box, 1)
        self.play = QToolButton()
        self.play.setIcon(self.style().standardIcon(QStyle.StandardPixmap.SP_MediaPause))
        self.play.setCheckable(True)
        self.play.setChecked(True)
        self.play.setToolTip("Play / pause the sweep")
        self.play.toggled.connect(self._play_toggled)
        row.addWidget(self.play)
        lv.addLayout(row)
        self.sd_label = QLabel("")
        self.sd_label.setAlignment(Qt.AlignmentFlag.AlignCenter)
        lv.addWidget(self.sd_label)
        look_at = v.count()
        v.addWidget(look)

        self.var_box = var = QGroupBox("Variance explained")
        gv = QVBoxLayout(var)
        row = QHBoxLayout()
        row.addWidget(QLabel("Component:"))
        self.comp_box = QComboBox()
        self.comp_box.currentIndexChanged.connect(self._plot_variance)
        row.addWidget(self.comp_box, 1)
        gv.addLayout(row)
        self.plot = pg.PlotWidget(background=(30, 30, 34))
        self.plot.setMinimumHeight(150)
        self.plot.setMaximumHeight(200)
        self.plot.setLabel("left", "% of variance")
        self.plot.setLabel("bottom", "mode")
        self.plot.setMouseEnabled(x=False, y=False)
        self.plot.hideButtons()
        self.plot.setMenuEnabled(False)
        self.plot.showGrid(y=True, alpha=0.2)
        gv.addWidget(self.plot)
        cap = QLabel("Bars: the variance each mode explains. Line: the running total.")
        cap.setStyleSheet(f"color: {hint_colour()}; {HINT_FONT}")
        gv.addWidget(cap)
        self.table = QLabel("")
        self.table.setTextFormat(Qt.TextFormat.RichText)
        self.table.setWordWrap(True)
        gv.addWidget(self.table)
        v.addWidget(var)

        # build
        build = QGroupBox("Build a model from the labelled frames")
        form = QFormLayout(build)
        self.person_box = QComboBox()
        self.person_box.setToolTip("Train on the completely labelled frames of this person's clips")
        self.person_box.currentIndexChanged.connect(self._update_training)
        form.addRow("Person:", self.person_box)
        self.training_label = QLabel("")
        self.training_label.setWordWrap(True)
        form.addRow(self.training_label)
        self.name_edit = QLineEdit()
        self.name_edit.setPlaceholderText("model name (default: the person)")
        form.addRow("Name:", self.name_edit)
        self.shape_var = _percent(
            round(100 * DEFAULT_SHAPE_VARIANCE), "Shape variance kept by the shape modes"
        )
        form.addRow("Shape variance:", self.shape_var)
        self.app_var = _percent(95, "Appearance variance kept by the appearance modes")
        form.addRow("Appearance variance:", self.app_var)
        self.base_size = QSpinBox()
        self.base_size.setRange(48, MAX_BASE_SIZE)
        self.base_size.setSingleStep(16)
        self.base_size.setValue(128)
        self.base_size.setSuffix(" px")
        self.base_size.setToolTip(
            "Face size of the model's texture: larger renders sharper faces, builds slower"
        )
        form.addRow("Base size:", self.base_size)
        self.segmented = QCheckBox("One appearance model per face segment")
        self.segmented.setToolTip(
            "Separate appearance models for skin, eyes, nose and mouth (Theobald et al. "
            "2009, sec. 3.1.2), each with its own variance"
        )
        self.segmented.toggled.connect(self._segmented_toggled)
        form.addRow(self.segmented)
        self.seg_box = QWidget()
        self.seg_grid = QGridLayout(self.seg_box)
        self.seg_grid.setContentsMargins(16, 0, 0, 0)
        self.seg_spins: dict[str, QDoubleSpinBox] = {}
        form.addRow(self.seg_box)
        row = QHBoxLayout()
        self.build_btn = QPushButton("Build model")
        self.build_btn.setDefault(True)
        self.build_btn.clicked.connect(self.build)
        row.addWidget(self.build_btn)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1000)
        self.progress.setTextVisible(False)
        self.progress.setVisible(False)
        row.addWidget(self.progress, 1)
        self.cancel_btn = QToolButton(text="Cancel")
        self.cancel_btn.setVisible(False)
        self.cancel_btn.clicked.connect(self.cancel_build)
        row.addWidget(self.cancel_btn)
        form.addRow(row)
        self.result_line = ResultLine()  # the last build's result, with its file
        form.addRow(self.result_line)
        v.insertWidget(look_at, build)  # building first: it is what a new user needs
        v.addStretch(1)
        self._segmented_toggled(False)

    # ------------------------------------------------------------------ document -> widget
    def _reload_models(self) -> None:
        self.model_box.blockSignals(True)
        self.model_box.clear()
        if self.doc.current_model is None:
            self.model_box.addItem(
                "(no model yet)" if not self.doc.models else "(choose one)", None
            )
        for name, ref in self.doc.models.items():
            self.model_box.addItem(name + (f"  ({ref.person})" if ref.person else ""), name)
        self.model_box.setCurrentIndex(max(self.model_box.findData(self.doc.current_model), 0))
        self.model_box.blockSignals(False)
        self.remove_btn.setEnabled(self.doc.current_model is not None)

    def _reload_people(self) -> None:
        keep = self.person_box.currentData()
        self.person_box.blockSignals(True)
        self.person_box.clear()
        people = [p for p in self.doc.people if any(c.person == p for c in self.doc.clips)]
        for p in people:
            self.person_box.addItem(p, p)
        if any(not c.person for c in self.doc.clips):
            self.person_box.addItem("(clips without a person)", "")
        if not self.doc.clips:
            self.person_box.addItem("(no clips yet)", None)
        self.person_box.setEnabled(bool(self.doc.clips))
        clip = self.doc.current_clip
        want = keep if keep is not None else (clip.person if clip is not None else None)
        i = self.person_box.findData(want)
        self.person_box.setCurrentIndex(max(i, 0))
        self.person_box.blockSignals(False)

    def _reload_segments(self) -> None:
        while self.seg_grid.count():
            w = self.seg_grid.takeAt(0).widget()
            if w is not None:
                w.deleteLater()
        self.seg_spins = {}
        for k, name in enumerate(self.doc.template.segment_names):
            spin = _percent(95, f"Appearance variance kept for the {name} segment")
            self.seg_grid.addWidget(QLabel(name), k // 2, 2 * (k % 2))
            self.seg_grid.addWidget(spin, k // 2, 2 * (k % 2) + 1)
            self.seg_spins[name] = spin
        self._segmented_toggled(self.segmented.isChecked())

    def training_items(self) -> list[tuple]:
        person = self.person_box.currentData()
        if person is None:
            return []
        return [it for it in training_frames(self.doc) if self.doc.clip(it[0]).person == person]

    def _update_training(self, *_: Any) -> None:
        items = self.training_items()
        clips = {it[0] for it in items}
        n = len(items)
        if n >= 3:
            text = f"{n} completely labelled frames in {len(clips)} clip{'s' * (len(clips) > 1)}."
        else:
            text = (
                f"{n} completely labelled frame{'s' * (n != 1)}: label at least 3 (15-30 "
                "covering the expressions is typical) in the Labelling panel."
            )
        self.training_label.setText(text)
        self.build_btn.setEnabled(n >= 3 and self._job is None)
        person = self.person_box.currentData() or ""
        self.name_edit.setPlaceholderText(
            f"model name (default: {unique_model_name(self.doc, person or 'model')})"
        )

    def _on_template_changed(self, _ev) -> None:
        self._reload_segments()
        self._update_training()

    def _on_clips_changed(self, _ev) -> None:
        self._reload_people()
        self._update_training()

    def _on_landmarks_changed(self, _ev) -> None:
        self._update_training()

    def _on_labelled_frames_changed(self, _ev) -> None:
        self._update_training()

    def _on_current_clip_changed(self, _ev) -> None:
        clip = self.doc.current_clip
        if clip is not None:
            i = self.person_box.findData(clip.person)
            if i >= 0:
                self.person_box.setCurrentIndex(i)

    def _on_models_changed(self, _ev) -> None:
        self._reload_models()
        self._update_training()
        self._show_model()

    def _on_model_loaded(self, ev) -> None:
        if ev.name == self.doc.current_model:
            self._show_model()

    def _on_current_model_changed(self, _ev) -> None:
        self._reload_models()
        self._show_model()

    # ------------------------------------------------------------------ widget -> document
    def _model_box_changed(self, index: int) -> None:
        name = self.model_box.itemData(index)
        if name is not None and name != self.doc.current_model:
            self.doc.set_current_model(name)

    def remove_current(self) -> None:
        name = self.doc.current_model
        if name is not None:
            self.doc.remove_model(name)
            self.ctx.status(f"Removed model {name} from the session (Edit > Undo brings it back)")

    def open_model_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self, "Add a model file", "", "Studio models (*.model.npz *.npz);;All files (*)"
        )
        if path:
            self.add_model_file(Path(path))

    def add_model_file(self, path: Path) -> str | None:
        from studio.io.model_file import load_model

        try:
            model = load_model(path, template=self.doc.template)
        except StudioError as e:
            self.ctx.report_error("Cannot open the model", e)
            return None
        person = str(model.meta.get("person", ""))
        base = person or path.name.split(".")[0]
        name = unique_model_name(self.doc, base)
        self.doc.add_model(name, path, person=person, loaded=model)
        self.doc.set_current_model(name)
        return name

    # ------------------------------------------------------------------ build
    def settings(self) -> dict[str, Any]:
        """The build_aam keyword arguments the controls say."""
        s: dict[str, Any] = {
            "shape_variance": self.shape_var.value() / 100.0,
            "appearance_variance": self.app_var.value() / 100.0,
            "base_size": float(self.base_size.value()),
            "segmented": self.segmented.isChecked(),
        }
        if s["segmented"]:
            s["segment_variance"] = {k: sp.value() / 100.0 for k, sp in self.seg_spins.items()}
        return s

    def build(self):
        """Start building; returns the Job (None when there is too little training data)."""
        items = self.training_items()
        if len(items) < 3 or self._job is not None:
            return None
        person = self.person_box.currentData() or ""
        name = unique_model_name(self.doc, self.name_edit.text().strip() or person or "model")
        path = model_file_path(default_models_dir(self.doc), name)
        started = time.monotonic()

        def done(result):
            model, saved = result
            self._end_build()
            self.doc.add_model(name, saved, person=person, loaded=model)
            self.doc.set_current_model(name)
            self.name_edit.clear()
            took = time.monotonic() - started
            self.ctx.status(
                f"Built model {name} from {len(items)} frames in {took:.1f} s; saved to "
                f"{saved}. Next: Track clip in the Tracking panel.",
                15000,
            )
            self.result_line.show_result(
                f"Built {name} from {len(items)} frames in {took:.1f} s. Next: Track clip "
                "(Tracking panel). Saved as",
                saved,
            )

        def failed(exc):
            self._end_build()
            self.result_line.show_result(f"The build failed: {exc}", ok=False)
            self.ctx.report_error("Building the model failed", exc)

        self.build_btn.setEnabled(False)
        self.progress.setValue(0)
        self.progress.setVisible(True)
        self.cancel_btn.setVisible(True)
        self._job = self.ctx.jobs.start(
            "Build model",
            build_model_job,
            items=items,
            template=self.doc.template,
            settings=self.settings(),
            path=path,
            person=person,
            on_done=done,
            on_error=failed,
        )
        self.ctx.jobs.progress.connect(self._on_job_progress)
        self.ctx.jobs.finished.connect(self._on_job_finished)
        return self._job

    def cancel_build(self) -> None:
        if self._job is not None:
            self._job.cancel()
            self.ctx.status("Cancelling the build\u2026")

    def _on_job_progress(self, name: str, done: int, total: int) -> None:
        if self._job is not None and name == self._job.name:
            self.progress.setRange(0, max(total, 1))
            self.progress.setValue(done)

    def _on_job_finished(self, name: str) -> None:
        if self._job is not None and not self._job.is_running:
            if self._job.cancelled:
                self.ctx.status("Model build cancelled")
                self.result_line.show_result("Build cancelled: no model was added", ok=False)
            self._end_build()

    def _end_build(self) -> None:
        if self._job is None:
            return
        self._job = None
        for sig, slot in (
            (self.ctx.jobs.progress, self._on_job_progress),
            (self.ctx.jobs.finished, self._on_job_finished),
        ):
            try:
                sig.disconnect(slot)
            except (RuntimeError, TypeError):
                pass
        self.progress.setVisible(False)
        self.cancel_btn.setVisible(False)
        self._update_training()

    def _segmented_toggled(self, on: bool) -> None:
        self.seg_box.setVisible(on)
        self.app_var.setEnabled(not on)

    # ------------------------------------------------------------------ the look
    def current_model(self):
        """The current model, loaded (None when there is none or it cannot be loaded)."""
        try:
            return self.ctx.model()
        except (StudioError, OSError, RuntimeError) as e:
            self._load_error = str(e)
            return None

    def _show_model(self) -> None:
        self._load_error = ""
        model = self.current_model()
        self._frames.clear()
        self._step = 0
        keep = self.mode_box.currentText()
        self.mode_box.blockSignals(True)
        self.mode_box.clear()
        self.comp_box.blockSignals(True)
        self.comp_box.clear()
        if model is None:
            self.summary.setText(
                f"<span style='color:{hint_colour()}'>No model yet. Label 3 or more frames, then "
                "build one below.</span>"
                if not self._load_error
                else f"<span style='color:{readable((255, 107, 107))}'>Cannot load the model: "
                f"{self._load_error}</span>"
            )
            self.view.setText("No model")
            self.look_box.setVisible(False)
            self.var_box.setVisible(False)
            self.sd_label.setText("")
            self.table.setText("")
            self.plot.clear()
            self.mode_box.blockSignals(False)
            self.comp_box.blockSignals(False)
            self._timer.stop()
            return
        self.look_box.setVisible(True)
        self.var_box.setVisible(True)
        self._modes = mode_list(model)
        self.mode_box.addItem("Mean face", None)
        for k, (label, _kind, _idx, frac) in enumerate(self._modes):
            self.mode_box.addItem(f"{label} ({100 * frac:.1f}%)", k)
        i = self.mode_box.findText(keep)
        self.mode_box.setCurrentIndex(i if i >= 0 else min(1, self.mode_box.count() - 1))
        self.mode_box.blockSignals(False)
        self.comp_box.addItem("Shape", ("shape", None))
        for seg in model.appearance.segments:
            label = "Appearance" + (f": {seg.name}" if len(model.appearance.segments) > 1 else "")
            self.comp_box.addItem(label, ("appearance", seg.name))
        self.comp_box.blockSignals(False)
        meta = model.meta
        sp = model.shape.pca
        app = model.appearance
        self.summary.setText(
            f"<b>{self.doc.current_model}</b>: {meta.get('n_training', '?')} training frames, "
            f"{model.n_shape_modes} shape modes ({_pct(sp.retained, 0)} of the shape "
            f"variance), {app.n_modes} appearance modes; base size "
            f"{meta.get('settings', {}).get('base_size', model.face_size):.0f} px"
        )
        rows = [
            f"<tr><td>shape</td><td align=right>{sp.n_modes}</td>"
            f"<td align=right>{_pct(sp.retained)}</td></tr>"
        ]
        for seg in app.segments:
            rows.append(
                f"<tr><td>appearance{' ' + seg.name if len(app.segments) > 1 else ''}</td>"
                f"<td align=right>{seg.pca.n_modes}</td>"
                f"<td align=right>{_pct(seg.pca.retained)}</td></tr>"
            )
        self.table.setText(
            "<table cellspacing=0 cellpadding=3><tr><th align=left>component</th>"
            "<th align=right>&nbsp;&nbsp;modes</th><th align=right>&nbsp;&nbsp;variance "
            "retained</th></tr>" + "".join(rows) + "</table>"
        )
        self._plot_variance()
        self._mode_changed()

    def _plot_variance(self, *_: Any) -> None:
        self.plot.clear()
        model = self.current_model()
        data = self.comp_box.currentData()
        if model is None or data is None:
            return
        kind, seg = data
        if kind == "shape":
            pca = model.shape.pca
            colour = (90, 170, 255)
        else:
            pca = next(s.pca for s in model.appearance.segments if s.name == seg)
            colour = (255, 159, 10)
        if pca.n_modes == 0:
            return
        frac = 100 * pca.variances / pca.total_variance
        x = np.arange(1, len(frac) + 1)
        self.plot.addItem(pg.BarGraphItem(x=x, height=frac, width=0.7, brush=pg.mkBrush(*colour)))
        self.plot.plot(
            x,
            np.cumsum(frac),
            pen=pg.mkPen((230, 230, 230), width=2),
            symbol="o",
            symbolSize=5,
            symbolBrush=(230, 230, 230),
        )
        self.plot.setYRange(0, 100, padding=0.02)
        self.plot.setXRange(0.3, len(frac) + 0.7, padding=0)
        step = max(1, int(np.ceil(len(frac) / 12)))
        ticks = [(int(i), str(int(i))) for i in x[::step]]
        self.plot.getAxis("bottom").setTicks([ticks])

    def _mode_changed(self, *_: Any) -> None:
        self._step = 0
        self._render_step()
        self._update_timer()

    def _play_toggled(self, on: bool) -> None:
        icon = QStyle.StandardPixmap.SP_MediaPause if on else QStyle.StandardPixmap.SP_MediaPlay
        self.play.setIcon(self.style().standardIcon(icon))
        self._update_timer()

    def _update_timer(self) -> None:
        sweeping = self.mode_box.currentData() is not None
        if sweeping and self.play.isChecked() and self.isVisible():
            self._timer.start()
        else:
            self._timer.stop()

    def showEvent(self, ev) -> None:  # noqa: N802
        super().showEvent(ev)
        self._update_timer()

    def hideEvent(self, ev) -> None:  # noqa: N802
        super().hideEvent(ev)
        self._timer.stop()

    def _tick(self) -> None:
        self._step = (self._step + 1) % SWEEP_STEPS
        self._render_step()

    def sweep_value(self, step: int | None = None) -> float:
        """The sd the sweep shows at ``step``: ``SWEEP_SD * sin(2 pi step / SWEEP_STEPS)``."""
        s = self._step if step is None else step
        return SWEEP_SD * float(np.sin(2 * np.pi * s / SWEEP_STEPS))

    def _render_step(self) -> None:
        model = self.current_model()
        if model is None:
            return
        k = self.mode_box.currentData()
        key = (self.doc.current_model, k, 0 if k is None else self._step)
        pix = self._frames.get(key)
        if pix is None:
            sp = np.zeros(model.n_shape_modes)
            ap = np.zeros(model.n_appearance_modes)
            if k is not None:
                _, kind, idx, _ = self._modes[k]
                (sp if kind == "shape" else ap)[idx] = self.sweep_value()
            try:
                rgb = render_instance(model, sp, ap)
            except Exception as e:  # noqa: BLE001 - a broken model must not break the panel
                self._timer.stop()
                self.view.setText(f"Cannot render the model: {e}")
                return
            pix = QPixmap.fromImage(_qimage(rgb))
            self._frames[key] = pix
        self.view.setPixmap(pix)
        if k is None:
            self.sd_label.setText("the mean face")
        else:
            self.sd_label.setText(f"{self._modes[k][0]}: {self.sweep_value():+.1f} sd")


def _pct(fraction: float, decimals: int = 1) -> str:
    # (a fraction computed as sum of kept variances / total can exceed 1 by rounding)
    return f"{100 * min(float(fraction), 1.0):.{decimals}f}%"


def _percent(value: float, tip: str) -> QDoubleSpinBox:
    s = QDoubleSpinBox()
    s.setRange(50.0, 100.0)
    s.setDecimals(1)
    s.setSingleStep(1.0)
    s.setSuffix(" %")
    s.setValue(value)
    s.setToolTip(tip)
    return s


__all__ = [
    "ModelPanel",
    "build_model_job",
    "default_models_dir",
    "default_output_dir",
    "writable_dir",
    "mode_list",
    "model_file_path",
    "render_instance",
    "unique_model_name",
]
