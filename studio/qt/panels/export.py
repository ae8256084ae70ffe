"""Export: write the stimulus (the current clip re-rendered with the document's
manipulation) or a stimulus set (a condition matrix of gains x targets), in the background.

Both run through ``ctx.jobs`` (a worker thread; an export set further fans out to worker
processes), with a progress bar and a Cancel button; the window stays usable. After an
export the settings record (``OUT.json``) is shown read-only, with a button that opens the
folder.

The panel keeps no session state: the clip, the track, the models and the manipulation are
the document's, read when the export starts. The output path, renderer and background are
the form's (export options, not part of the session).
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import Qt, QUrl
from PySide6.QtGui import QColor, QDesktopServices, QFontDatabase
from PySide6.QtWidgets import (
    QApplication,
    QColorDialog,
    QComboBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QListWidget,
    QListWidgetItem,
    QMessageBox,
    QPlainTextEdit,
    QProgressBar,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from studio.errors import StudioError
from studio.io.files import same_file
from studio.qt.panels.parameters import manipulation_summary
from studio.qt.widgets import ResultLine

SET_FORMAT = "studio-export-set"
#: manifest statuses of a stimulus that exists and is current (studio.pipeline.batch)
MADE_STATUSES = ("ok", "skipped")
GAIN_FACTORS = {
    "shape and appearance": ("shape_gain", "appearance_gain"),
    "shape only": ("shape_gain",),
    "appearance only": ("appearance_gain",),
}


FORM_PANEL = "Export"
"""The panel state (``Document.panel_state``) holding the export form's choices the
preview shares: ``render``, ``renderer``, ``background``, ``background_colour``."""

FORM_DEFAULTS: dict[str, Any] = {
    "render": "video",
    "renderer": "gl",
    "background": "composite",
    "background_colour": [128, 128, 128],
}
_FORM_CHOICES = {
    "render": ("video", "model"),
    "renderer": ("gl", "cpu"),
    "background": ("composite", "plain"),
}


def form_options(doc: Any) -> dict[str, Any]:
    """The export form's choices of the session (its defaults where unset or invalid):
    what the export panel exports with and the Tracking panel's preview shows."""
    st = doc.panel_state(FORM_PANEL)
    out = dict(FORM_DEFAULTS)
    for k, allowed in _FORM_CHOICES.items():
        if st.get(k) in allowed:
            out[k] = st[k]
    c = st.get("background_colour")
    if isinstance(c, list) and len(c) == 3 and all(isinstance(v, int) and 0 <= v <= 255 for v in c):
        out["background_colour"] = list(c)
    return out


def export_settings_of(doc: Any) -> dict:
    """The export settings of the session: its manipulation and the export form's choices,
    as the dict :class:`studio.pipeline.export.ExportSettings` reads. The export and the
    preview both take their settings from here."""
    o = form_options(doc)
    return {
        "manipulation": doc.manipulation.to_dict(),
        "render": o["render"],
        "background": o["background"],
        "background_colour": list(o["background_colour"]),
    }


# ============================================================================ jobs (worker side)


def export_stimulus_job(
    video: str,
    model: Any,
    track_points: Any,
    out_path: str,
    settings: dict,
    target_model: Any,
    renderer: str,
    progress: Any = None,
    cancel: Any = None,
) -> Any:
    """Worker-thread job: :func:`studio.pipeline.export.export_video`; returns its result.
    ``track_points``: the track CSV the record names (or points, for tests of old calls)."""
    from studio.pipeline.export import ExportSettings, export_video

    return export_video(
        video,
        model,
        track_points,
        out_path,
        ExportSettings.from_dict(settings),
        target_model=target_model,
        renderer=renderer,
        progress=progress,
        cancel=cancel,
    )


def export_set_job(
    set_path: str, workers: int, renderer: str | None, progress: Any = None, cancel: Any = None
) -> Path:
    """Worker-thread job: :func:`studio.pipeline.export.export_set`; returns the manifest."""
    from studio.pipeline.export import export_set

    return export_set(
        set_path, workers=workers, progress=progress, cancel=cancel, renderer=renderer
    )


def track_points_for_export(track: Any) -> np.ndarray:
    """(n_frames, n_points, 2) points with NaN rows where the track's fit failed (the form
    :func:`studio.pipeline.export.export_video` reads lost frames from)."""
    pts = np.array(track.points, dtype=np.float64)
    pts[~np.asarray(track.success, bool)] = np.nan
    return pts


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _show(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list) and len(v) > 6:
        return f"[{len(v)} values]"
    return json.dumps(v) if not isinstance(v, str) else v


def settings_differences(settings: dict) -> list[tuple[str, Any, Any]]:
    """``(name, value, default)`` of every export setting (manipulation fields by their
    own names) that differs from :class:`~studio.pipeline.export.ExportSettings`'s
    default; the same fields the record's ``settings`` holds."""
    from studio.pipeline.export import ExportSettings

    now = _flat(ExportSettings.coerce(settings).to_dict())
    default = _flat(ExportSettings().to_dict())
    out = []
    for k, v in now.items():
        d = default.get(k)
        if json.dumps(v, sort_keys=True) != json.dumps(d, sort_keys=True):
            out.append((k.removeprefix("manipulation."), v, d))
    return out


def parse_gains(text: str) -> list[float]:
    """``"0.5, 1, 1.5"`` (commas, semicolons or spaces) -> [0.5, 1.0, 1.5]; ValueError
    naming the bad item."""
    items = [t for t in text.replace(";", ",").replace(" ", ",").split(",") if t.strip()]
    out = []
    for t in items:
        try:
            out.append(float(t))
        except ValueError:
            raise ValueError(f"“{t.strip()}” is not a number") from None
    return out


# ============================================================================ the panel


class ExportPanel(QWidget):
    """Export the stimulus or a stimulus set.

    Widgets for tests: ``out_edit``, ``renderer_combo`` (data "gl"/"cpu"),
    ``background_combo`` (data "composite"/"plain"), ``summary_label``, ``export_button``,
    ``cancel_button``, ``progress``; ``set_path_edit``, ``gains_edit``, ``gain_factor_combo``,
    ``targets_list``, ``set_dir_edit``, ``name_edit``, ``set_export_button``,
    ``set_cancel_button``, ``set_progress``; ``record_view`` (the OUT.json text),
    ``open_folder_button``. ``last_result`` is the last :class:`ExportResult` (or manifest
    path for a set).
    """

    title = "Export"
    dock_area = "right"
    shortcut = "Ctrl+5"

    def __init__(self, ctx: Any, parent: QWidget | None = None):
        super().__init__(parent)
        self.ctx = ctx
        self.doc = ctx.document
        self._job = None
        self._set_job = None
        self._folder: Path | None = None
        self._out_auto = True
        self._track_file: Path | None = None  # written for the running export
        self.last_result: Any = None
        self.open_url = QDesktopServices.openUrl  # replaceable in tests
        self._build()
        for name in (
            "manipulation_changed",
            "current_clip_changed",
            "tracks_changed",
            "models_changed",
            "current_model_changed",
            "clips_changed",
            "path_changed",
            "panel_state_changed",
        ):
            self.doc.connect(name, getattr(self, f"_on_{name}"))
        ctx.jobs.progress.connect(self._on_job_progress)
        ctx.jobs.finished.connect(self._on_job_ended)
        ctx.jobs.failed.connect(self._on_job_ended)
        self._refresh()
        self._restore_last_record()

    def _restore_last_record(self) -> None:
        """Show the record of the session's last export (a reopened project's)."""
        rec = self.doc.panel_state(self.title).get("record")
        if not isinstance(rec, str):
            return
        path = Path(rec)
        if not path.is_file():
            self.record_label.setText(f"The last export's record {path.name} is gone.")
            return
        self._show_record(path)
        self.record_label.setText(f"<b>{path.name}</b>: the record of the last export")

    # ------------------------------------------------------------------ layout
    def _build(self) -> None:
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)

        # --- one stimulus
        box = QGroupBox("Stimulus")
        form = QFormLayout(box)
        self.source_label = QLabel()
        self.source_label.setWordWrap(True)
        form.addRow(self.source_label)
        row = QHBoxLayout()
        self.out_edit = QLineEdit()
        self.out_edit.setPlaceholderText("output video (.mp4, .mov, .mkv)")
        self.out_edit.textEdited.connect(self._on_out_edited)
        self.out_edit.textChanged.connect(self.out_edit.setToolTip)
        browse = QPushButton("Browse…")
        browse.clicked.connect(self._browse_out)
        row.addWidget(self.out_edit, 1)
        row.addWidget(browse)
        form.addRow("Save as", row)
        self.render_combo = QComboBox()
        self.render_combo.addItem("Video pixels (sharp, as recorded)", "video")
        self.render_combo.addItem("Model only (the paper's render)", "model")
        self.render_combo.setToolTip(
            "Video pixels: the frame's own face warped to the manipulated shape plus the "
            "appearance change the model predicts (gain 1 gives the source back). Model "
            "only: the face drawn from the model's appearance. The preview (Tracking "
            "panel) shows the same."
        )
        self.render_combo.currentIndexChanged.connect(self._on_form_edited)
        form.addRow("Face from", self.render_combo)
        self.renderer_combo = QComboBox()
        self.renderer_combo.addItem("OpenGL (fast; CPU if unavailable)", "gl")
        self.renderer_combo.addItem("CPU (reference)", "cpu")
        self.renderer_combo.currentIndexChanged.connect(self._on_form_edited)
        form.addRow("Renderer", self.renderer_combo)
        row = QHBoxLayout()
        self.background_combo = QComboBox()
        self.background_combo.addItem("The video (face composited in)", "composite")
        self.background_combo.addItem("Plain colour (face only)", "plain")
        self.background_combo.currentIndexChanged.connect(self._on_background_changed)
        self.background_combo.currentIndexChanged.connect(self._on_form_edited)
        self.colour_button = QPushButton()
        self.colour_button.setToolTip("The plain background colour")
        self.colour_button.setFixedWidth(36)
        self.colour_button.clicked.connect(self._choose_colour)
        row.addWidget(self.background_combo, 1)
        row.addWidget(self.colour_button)
        form.addRow("Background", row)
        self.summary_label = QLabel()
        self.summary_label.setWordWrap(True)
        self.summary_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.summary_label.setToolTip("The current manipulation (set in the Parameters panel)")
        form.addRow("Manipulation", self.summary_label)
        self.differences_label = QLabel()
        self.differences_label.setWordWrap(True)
        self.differences_label.setTextFormat(Qt.TextFormat.RichText)
        self.differences_label.setToolTip(
            "The settings of this export that are not the defaults (the record names every setting)"
        )
        form.addRow("Not default", self.differences_label)
        row = QHBoxLayout()
        self.export_button = QPushButton("Export stimulus")
        self.export_button.clicked.connect(self.start_export)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self.cancel_export)
        self.progress = QProgressBar()
        self.progress.setFormat("%v / %m frames")
        self.progress.setVisible(False)
        row.addWidget(self.export_button)
        row.addWidget(self.cancel_button)
        row.addWidget(self.progress, 1)
        form.addRow(row)
        self.result_line = ResultLine()
        form.addRow(self.result_line)
        lay.addWidget(box)

        # --- a stimulus set
        box = QGroupBox("Stimulus set (conditions: gains × targets)")
        form = QFormLayout(box)
        row = QHBoxLayout()
        self.set_path_edit = QLineEdit()
        self.set_path_edit.setPlaceholderText("SET.json (written when you export the set)")
        open_b = QPushButton("Open…")
        open_b.setToolTip("Load the gains, targets and names of an existing SET.json")
        open_b.clicked.connect(self._browse_set)
        save_b = QPushButton("Save")
        save_b.setToolTip("Write the set file without exporting")
        save_b.clicked.connect(self._save_set_clicked)
        row.addWidget(self.set_path_edit, 1)
        row.addWidget(open_b)
        row.addWidget(save_b)
        form.addRow("Set file", row)
        self.gains_edit = QLineEdit("0.5, 1, 1.5, 2")
        self.gains_edit.setToolTip("One stimulus per gain (and per target), e.g. 0, 0.5, 1, 1.5")
        self.gains_edit.textChanged.connect(self._update_set_count)
        self.gain_factor_combo = QComboBox()
        for label in GAIN_FACTORS:
            self.gain_factor_combo.addItem(label)
        self.gain_factor_combo.currentTextChanged.connect(self._on_gain_factor_changed)
        row = QHBoxLayout()
        row.addWidget(self.gains_edit, 1)
        row.addWidget(QLabel("on"))
        row.addWidget(self.gain_factor_combo)
        form.addRow("Gains", row)
        self.targets_list = QListWidget()
        self.targets_list.setToolTip("Tick the identities to render each gain onto")
        self.targets_list.setMaximumHeight(70)
        self.targets_list.itemChanged.connect(self._update_set_count)
        form.addRow("Targets", self.targets_list)
        row = QHBoxLayout()
        self.set_dir_edit = QLineEdit()
        self.set_dir_edit.setPlaceholderText("folder for the stimuli")
        browse = QPushButton("Browse…")
        browse.clicked.connect(self._browse_set_dir)
        row.addWidget(self.set_dir_edit, 1)
        row.addWidget(browse)
        form.addRow("Folder", row)
        self.name_edit = QLineEdit("{video}_{target}_g{shape_gain}")
        self.name_edit.setToolTip(
            "File name of each stimulus: {video}, {target}, {index} and the factors "
            "{shape_gain} / {appearance_gain}"
        )
        form.addRow("Names", self.name_edit)
        self.workers_spin = QSpinBox()
        self.workers_spin.setRange(1, 16)
        self.workers_spin.setValue(2)
        self.workers_spin.setToolTip("Stimuli exported at the same time (worker processes)")
        form.addRow("In parallel", self.workers_spin)
        note = QLabel("Every other setting is the current one (Parameters panel and above).")
        note.setWordWrap(True)
        small = note.font()
        small.setPointSizeF(small.pointSizeF() * 0.9)
        note.setFont(small)
        form.addRow(note)
        row = QHBoxLayout()
        self.set_export_button = QPushButton("Export set")
        self.set_export_button.clicked.connect(self.start_set_export)
        self.set_cancel_button = QPushButton("Cancel")
        self.set_cancel_button.setEnabled(False)
        self.set_cancel_button.clicked.connect(self.cancel_set_export)
        self.set_progress = QProgressBar()
        self.set_progress.setFormat("%v / %m stimuli")
        self.set_progress.setVisible(False)
        self.set_count_label = QLabel()
        row.addWidget(self.set_export_button)
        row.addWidget(self.set_cancel_button)
        row.addWidget(self.set_progress, 1)
        row.addWidget(self.set_count_label)
        form.addRow(row)
        self.set_result_line = ResultLine()  # the last set export's result
        form.addRow(self.set_result_line)
        lay.addWidget(box)

        # --- the last record
        box = QGroupBox("Settings record of the last export")
        vl = QVBoxLayout(box)
        self.record_label = QLabel("Nothing exported yet.")
        self.record_label.setWordWrap(True)
        self.record_view = QPlainTextEdit()
        self.record_view.setReadOnly(True)
        self.record_view.setFont(QFontDatabase.systemFont(QFontDatabase.SystemFont.FixedFont))
        self.record_view.setLineWrapMode(QPlainTextEdit.LineWrapMode.NoWrap)
        self.record_view.setPlaceholderText(
            "After an export, its OUT.json (every setting, file hashes, versions) appears here."
        )
        self.open_folder_button = QPushButton("Open folder")
        self.open_folder_button.setEnabled(False)
        self.open_folder_button.clicked.connect(self.open_folder)
        vl.addWidget(self.record_label)
        vl.addWidget(self.record_view, 1)
        row = QHBoxLayout()
        row.addStretch(1)
        row.addWidget(self.open_folder_button)
        vl.addLayout(row)
        lay.addWidget(box, 1)
        self._show_form()
        self._on_background_changed()

    # ------------------------------------------------------------------ document -> view
    def _on_manipulation_changed(self, event) -> None:
        self._show_summary()
        clip = self.doc.current_clip
        if self._out_auto and clip is not None:
            self.out_edit.setText(str(self._default_out(clip)))  # the name follows the gains

    def _on_current_clip_changed(self, event) -> None:
        self._refresh()

    def _on_tracks_changed(self, event) -> None:
        self._refresh()

    def _on_models_changed(self, event) -> None:
        self._refresh()

    def _on_current_model_changed(self, event) -> None:
        self._refresh()

    def _on_clips_changed(self, event) -> None:
        self._refresh()

    def _on_path_changed(self, event) -> None:
        self._refresh()

    def _source(self) -> tuple[Any, Any, str | None]:
        """(clip, track, model name) of what would be exported."""
        clip = self.doc.current_clip
        track = None if clip is None else self.doc.tracks.get(clip.id)
        name = None
        if track is not None:
            name = track.model if track.model in self.doc.models else self.doc.current_model
        return clip, track, name

    def _refresh(self) -> None:
        clip, track, name = self._source()
        if clip is None:
            text = "<i>No clip: add one in the Labelling panel.</i>"
        elif track is None:
            text = f"Clip <b>{clip.id}</b> is not tracked yet (Tracking panel)."
        else:
            n_lost = int((~np.asarray(track.success, bool)).sum())
            text = (
                f"Clip <b>{clip.id}</b>: {track.n_frames} frames at {clip.fps:g} fps, tracked "
                f"with <b>{name}</b>"
                + (
                    f"; {n_lost} lost frame{'s are' if n_lost != 1 else ' is'} written unmodified"
                    if n_lost
                    else ""
                )
            )
        self.source_label.setText(text)
        if self._out_auto:
            self.out_edit.setText("" if clip is None else str(self._default_out(clip)))
        ready = clip is not None and track is not None and name is not None
        running = self._job is not None and self._job.is_running
        self.export_button.setEnabled(ready and not running)
        set_running = self._set_job is not None and self._set_job.is_running
        self.set_export_button.setEnabled(ready and not set_running)
        self._refresh_targets(name)
        if not self.set_dir_edit.text() and clip is not None:
            self.set_dir_edit.setText(str(self._stimuli_dir(clip)))
        self._show_summary()

    def _stimuli_dir(self, clip: Any) -> Path:
        from studio.qt.panels.model import default_output_dir

        return default_output_dir(self.doc, "stimuli")

    def _default_out(self, clip: Any) -> Path:
        """``stimuli/<clip>_<what changed>.mp4``, e.g. ``speaker_shape1.5.mp4``: a new
        setting suggests a new file instead of replacing the last stimulus."""
        m = self.doc.manipulation
        parts = [
            f"{label}{value:g}"
            for label, value in (
                ("shape", m.shape_gain),
                ("app", m.appearance_gain),
                ("pose", m.pose_gain),
            )
            if value != 1.0
        ]
        if m.transfer_target:
            parts.append(f"{m.transfer_mode}-{m.transfer_target}")
        # per-mode settings, the time filters and the form make other stimuli too: named,
        # two conditions differing only there would otherwise propose one file
        modes = [
            f"{tag}{i + 1}{v:+g}"
            for field, tag in (("shape_mode_offsets", "s"), ("appearance_mode_offsets", "a"))
            for i, v in enumerate(getattr(m, field))
            if v
        ] + [
            f"{tag}{i + 1}x{v:g}"
            for field, tag in (("shape_mode_gains", "s"), ("appearance_mode_gains", "a"))
            for i, v in enumerate(getattr(m, field))
            if v != 1.0
        ]
        if len(modes) > 4:  # (a long list: a short digest of it)
            modes = ["modes-" + hashlib.sha1("_".join(modes).encode()).hexdigest()[:6]]
        parts += modes
        if m.smoothing is not None:
            parts.append("smooth")
        if m.delay_frames:
            parts.append(f"delay{m.delay_frames}")
        if m.ramp is not None:
            parts.append("ramp")
        o = form_options(self.doc)
        if o["render"] == "model":
            parts.append("model")
        if o["background"] == "plain":
            parts.append("plain")
        stem = re.sub(r"[^A-Za-z0-9_.+\-]+", "_", "_".join([clip.id, *parts]))
        return self._stimuli_dir(clip) / f"{stem if parts else clip.id + '_rerendered'}.mp4"

    def _refresh_targets(self, source: str | None) -> None:
        checked = {
            self.targets_list.item(i).data(Qt.ItemDataRole.UserRole)
            for i in range(self.targets_list.count())
            if self.targets_list.item(i).checkState() == Qt.CheckState.Checked
        }
        first = self.targets_list.count() == 0
        self.targets_list.blockSignals(True)
        self.targets_list.clear()
        names = [None] + [n for n in self.doc.models if n != source]
        for n in names:
            if n is None:  # (no "?" for a person not known yet)
                label = (
                    f"none: the tracked person ({source})" if source else "none: the tracked person"
                )
            else:
                label = n
            item = QListWidgetItem(label)
            item.setData(Qt.ItemDataRole.UserRole, n)
            item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
            on = (n is None) if first else (n in checked)
            item.setCheckState(Qt.CheckState.Checked if on else Qt.CheckState.Unchecked)
            self.targets_list.addItem(item)
        self.targets_list.blockSignals(False)
        self._update_set_count()

    def _show_summary(self) -> None:
        m = self.doc.manipulation
        text = manipulation_summary(m)
        self.summary_label.setText(text)
        self._show_differences()

    @property
    def _colour(self) -> tuple[int, int, int]:
        r, g, b = form_options(self.doc)["background_colour"]
        return (r, g, b)

    def _on_form_edited(self, *_: Any) -> None:
        """A combo of the form changed: the session's form state follows (the preview
        reads it too)."""
        self.doc.set_panel_state(
            FORM_PANEL,
            render=self.render_combo.currentData(),
            renderer=self.renderer_combo.currentData(),
            background=self.background_combo.currentData(),
        )
        self._show_differences()

    def _on_panel_state_changed(self, event) -> None:
        if event.panel == FORM_PANEL:
            self._show_form()
            clip = self.doc.current_clip
            if self._out_auto and clip is not None:
                self.out_edit.setText(str(self._default_out(clip)))  # (model / plain)

    def _show_form(self) -> None:
        """Show the session's form state in the combos (without echoing it back)."""
        o = form_options(self.doc)
        for combo, key in (
            (self.render_combo, "render"),
            (self.renderer_combo, "renderer"),
            (self.background_combo, "background"),
        ):
            i = combo.findData(o[key])
            if i >= 0 and i != combo.currentIndex():
                combo.blockSignals(True)
                combo.setCurrentIndex(i)
                combo.blockSignals(False)
        self._on_background_changed()
        self._show_colour()

    def _show_differences(self) -> None:
        """Say, before the export runs, which settings are not the defaults."""
        try:
            diff = settings_differences(self.export_settings())
        except (ValueError, TypeError) as e:
            self.differences_label.setText(f"<span style='color:#c0392b'>{e}</span>")
            return
        if not diff:
            self.differences_label.setText("<i>none: every setting is the default</i>")
            return
        items = [f"<b>{k}</b> {_show(v)} (default {_show(d)})" for k, v, d in diff]
        self.differences_label.setText("; ".join(items))

    def differences(self) -> list[str]:
        """The names of the settings that differ from the defaults (what the label says)."""
        return [k for k, _v, _d in settings_differences(self.export_settings())]

    def _update_set_count(self, *_: Any) -> None:
        try:
            n = len(parse_gains(self.gains_edit.text())) * max(1, len(self.checked_targets()))
            self.set_count_label.setText(f"= {n} stimuli")
            self.set_count_label.setStyleSheet("")
        except ValueError as e:
            self.set_count_label.setText(str(e))
            self.set_count_label.setStyleSheet("color: #b00;")

    def checked_targets(self) -> list[str | None]:
        """The ticked targets, None standing for the tracked person."""
        return [
            self.targets_list.item(i).data(Qt.ItemDataRole.UserRole)
            for i in range(self.targets_list.count())
            if self.targets_list.item(i).checkState() == Qt.CheckState.Checked
        ]

    def set_target_checked(self, name: str | None, on: bool = True) -> None:
        for i in range(self.targets_list.count()):
            item = self.targets_list.item(i)
            if item.data(Qt.ItemDataRole.UserRole) == name:
                item.setCheckState(Qt.CheckState.Checked if on else Qt.CheckState.Unchecked)

    # ------------------------------------------------------------------ form
    def _on_out_edited(self, text: str) -> None:
        self._out_auto = not text.strip()

    def set_output_path(self, path: str | Path) -> None:
        self.out_edit.setText(str(path))
        self._out_auto = False

    def _browse_out(self) -> None:
        path, _ = QFileDialog.getSaveFileName(
            self, "Save the stimulus as", self.out_edit.text(), "Videos (*.mp4 *.mov *.mkv)"
        )
        if path:
            self.set_output_path(path)

    def _browse_set(self) -> None:
        path, _ = QFileDialog.getOpenFileName(
            self, "Open a stimulus set", self.set_path_edit.text(), "Stimulus sets (*.json)"
        )
        if path:
            self.load_set(path)

    def _browse_set_dir(self) -> None:
        path = QFileDialog.getExistingDirectory(
            self, "Folder for the stimuli", self.set_dir_edit.text()
        )
        if path:
            self.set_dir_edit.setText(path)

    def _on_gain_factor_changed(self, label: str) -> None:
        # keep the default names valid: they name the factor the gains set
        defaults = {f"{{video}}_{{target}}_g{{{fs[0]}}}" for fs in GAIN_FACTORS.values()}
        if self.name_edit.text().strip() in defaults:
            self.name_edit.setText(f"{{video}}_{{target}}_g{{{GAIN_FACTORS[label][0]}}}")

    def _on_background_changed(self, *_: Any) -> None:
        self.colour_button.setEnabled(self.background_combo.currentData() == "plain")

    def _choose_colour(self) -> None:
        c = QColorDialog.getColor(QColor(*self._colour), self, "Background colour")
        if c.isValid():
            self.set_colour((c.red(), c.green(), c.blue()))

    def set_colour(self, rgb: tuple[int, int, int]) -> None:
        """The plain background's colour (kept in the session's form state)."""
        self.doc.set_panel_state(FORM_PANEL, background_colour=[int(v) for v in rgb])

    def _show_colour(self) -> None:
        r, g, b = self._colour
        self.colour_button.setStyleSheet(f"background-color: rgb({r}, {g}, {b});")
        if hasattr(self, "differences_label"):
            self._show_differences()

    def export_settings(self) -> dict:
        """The export settings of the form and the document's manipulation, as the dict
        :class:`studio.pipeline.export.ExportSettings` reads."""
        return export_settings_of(self.doc)

    # ------------------------------------------------------------------ one stimulus
    def _model_arg(self, name: str) -> Any:
        """A model file for the record (with its sha256) when it exists, else the loaded
        model."""
        ref = self.doc.models[name]
        return str(ref.path) if ref.path.exists() else self.ctx.model(name)

    def start_export(self) -> None:
        clip, track, name = self._source()
        if clip is None or track is None or name is None:
            self.ctx.status("Track a clip first (Tracking panel)")
            return
        if self._job is not None and self._job.is_running:
            return
        out = Path(self.out_edit.text().strip() or self._default_out(clip)).expanduser()
        if out.suffix.lower() not in (".mp4", ".m4v", ".mov", ".mkv"):
            out = out.with_suffix(".mp4")
        m = self.doc.manipulation
        try:
            target = None
            if m.transfer_target is not None:
                if m.transfer_target not in self.doc.models:
                    raise StudioError(
                        f"the transfer target “{m.transfer_target}” is not in the session"
                    )
                target = self._model_arg(m.transfer_target)
            model = self._model_arg(name)
        except (StudioError, OSError) as e:
            self.ctx.report_error("Cannot export", e)
            return
        if same_file(out, clip.path):
            self.ctx.report_error(
                "Cannot export",
                StudioError(
                    f"{out}: this is the clip's own video; the export would overwrite the "
                    "video it reads. Choose another file name."
                ),
            )
            return
        if out.exists() and self.ctx.show_dialogs:
            answer = QMessageBox.question(
                self, "Replace the stimulus?", f"{out} exists. Replace it?"
            )
            if answer != QMessageBox.StandardButton.Yes:
                return
        out.parent.mkdir(parents=True, exist_ok=True)
        # shown as written, but a suggested name stays a suggestion: it follows the next
        # gains and the next clip (pinning it named the next clip's export after this one,
        # e.g. the stimulus itself once it was imported as a clip)
        auto = self._out_auto
        self.out_edit.setText(str(out))
        self._out_auto = auto
        try:  # the record names the track by path and sha256: it must be a file
            track_file = write_track_file(track, track_path_for(out), clip.fps)
        except (StudioError, OSError) as e:
            self.ctx.report_error("Cannot write the track beside the stimulus", e)
            return
        self._track_file = track_file
        self.progress.setRange(0, max(1, track.n_frames))
        self.progress.setValue(0)
        self.progress.setVisible(True)
        self._job = self.ctx.jobs.start(
            f"Export {out.name}",
            export_stimulus_job,
            video=str(clip.path),
            model=model,
            track_points=str(track_file),
            out_path=str(out),
            settings=self.export_settings(),
            target_model=target,
            renderer=self.renderer_combo.currentData(),
            on_done=self._on_exported,
            on_error=lambda e: self.ctx.report_error("Export failed", e),
        )
        # the focus goes to Cancel, not to the next widget of the chain (the file name,
        # where the next key pressed would edit it) when the button it is on is disabled
        had_focus = self.export_button.hasFocus()
        self.cancel_button.setEnabled(True)
        if had_focus:
            self.cancel_button.setFocus(Qt.FocusReason.OtherFocusReason)
        self.export_button.setEnabled(False)
        self.ctx.status(f"Exporting {out.name} ...", 3000)

    def _remove_track_file(self) -> None:
        f, self._track_file = self._track_file, None
        if f is None:
            return
        for p in (Path(f), Path(f"{f}.json")):  # (the CSV and its metadata sidecar)
            try:
                p.unlink(missing_ok=True)
            except OSError:
                pass

    def cancel_export(self) -> None:
        if self._job is not None:
            self._job.cancel()
            self.cancel_button.setEnabled(False)

    def _on_exported(self, result: Any) -> None:
        self.last_result = result
        notes = "".join(f"<br>Note: {n}" for n in getattr(result, "notes", []))
        lost = len(result.failed_frames)
        self.record_label.setText(
            f"<b>{result.path.name}</b>: {result.n_frames} frames, renderer {result.renderer}, "
            f"{result.seconds:.1f} s ({result.speed:.1f}× real time)"
            + (f"; {lost} lost frame{'s' if lost != 1 else ''} written unmodified" if lost else "")
            + notes
        )
        self._show_record(result.record_path)
        self.doc.set_panel_state(self.title, record=str(Path(result.record_path).resolve()))
        self.result_line.show_result(
            f"Exported {result.n_frames} frames in {result.seconds:.1f} s "
            f"({result.speed:.1f}\u00d7 real time"
            + (f", {lost} lost frames unmodified" if lost else "")
            + "):",
            result.path,
        )
        self.ctx.status(f"Exported {result.path}")

    def _show_record(self, path: Path) -> None:
        try:
            text = Path(path).read_text(encoding="utf-8")
            text = compact_json(json.loads(text))
        except (OSError, ValueError) as e:
            text = f"(cannot read {path}: {e})"
        self.record_view.setPlainText(text)
        self._folder = Path(path).parent
        self.open_folder_button.setEnabled(True)
        self.open_folder_button.setToolTip(str(self._folder))

    def open_folder(self) -> None:
        if self._folder is not None:
            self.open_url(QUrl.fromLocalFile(str(self._folder)))

    # ------------------------------------------------------------------ a stimulus set
    def set_dict(self) -> dict:
        """The SET.json the form describes (paths absolute), for
        :func:`studio.pipeline.export.export_set`. Raises StudioError when something is
        missing."""
        clip, track, name = self._source()
        if clip is None or track is None or name is None:
            raise StudioError("track a clip first (Tracking panel)")
        gains = parse_gains(self.gains_edit.text())
        if not gains:
            raise StudioError("give at least one gain")
        targets = self.checked_targets() or [None]
        model_file = self.doc.models[name].path
        if not model_file.exists():
            raise StudioError("save the model to a file first (Model panel)", model_file)
        factors = GAIN_FACTORS[self.gain_factor_combo.currentText()]
        cells = []
        for t in targets:
            tpath = None
            if t is not None:
                tpath = self.doc.models[t].path
                if not tpath.exists():
                    raise StudioError("the target model has no file yet", tpath)
            for g in gains:
                cell: dict[str, Any] = {f: g for f in factors}
                cell["target"] = None if tpath is None else str(tpath)
                cells.append(cell)
        settings = self.export_settings()
        manip = dict(settings.pop("manipulation"))
        manip.pop("transfer_target", None)
        for f in factors:
            manip.pop(f, None)
        return {
            "format": SET_FORMAT,
            "version": 1,
            "video": str(clip.path),
            "model": str(model_file),
            "track": None,  # filled in by save_set (a track file beside the set)
            "output_dir": self.set_dir_edit.text().strip() or str(self._stimuli_dir(clip)),
            "renderer": self.renderer_combo.currentData(),
            "settings": {**settings, **manip},
            "conditions": cells,
            "name": self.name_edit.text().strip() or None,
        }

    def save_set(self, path: str | Path | None = None) -> Path:
        """Write the set file (and the clip's track beside it, as the set refers to
        files); returns its path."""
        from studio.io.atomic import write_json_atomic

        d = self.set_dict()
        clip, track, _ = self._source()
        if path is None:
            text = self.set_path_edit.text().strip()
            path = Path(text) if text else Path(d["output_dir"]) / f"{clip.id}_set.json"
        path = Path(path).expanduser()
        if path.suffix.lower() != ".json":
            path = path.with_suffix(".json")
        path.parent.mkdir(parents=True, exist_ok=True)
        d["track"] = str(
            write_track_file(track, path.with_name(f"{path.stem}.track.csv"), clip.fps)
        )
        write_json_atomic(path, d)
        self.set_path_edit.setText(str(path))
        return path

    def _save_set_clicked(self) -> None:
        try:
            path = self.save_set()
        except (StudioError, ValueError, OSError) as e:
            self.ctx.report_error("Cannot save the stimulus set", e)
            return
        self.ctx.status(f"Saved {path}")

    def load_set(self, path: str | Path) -> None:
        """Fill the form from a SET.json (gains, targets, folder, names, renderer)."""
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            self.ctx.report_error("Cannot open the stimulus set", StudioError(str(e), path))
            return
        if d.get("format") != SET_FORMAT:
            self.ctx.report_error(
                "Cannot open the stimulus set", StudioError("not a stimulus set file", path)
            )
            return
        conds = d.get("conditions", {})
        cells = (
            [dict(zip(conds, c)) for c in _product(conds)]
            if isinstance(conds, dict)
            else [dict(c) for c in conds]
        )
        gains: list[float] = []
        targets: list[str | None] = []
        factor = "shape and appearance"
        for c in cells:
            g = c.get("shape_gain", c.get("appearance_gain"))
            if g is not None and float(g) not in gains:
                gains.append(float(g))
            t = c.get("target")
            stem = None if t is None else Path(t).stem
            if stem not in targets:
                targets.append(stem)
            if "shape_gain" in c and "appearance_gain" not in c:
                factor = "shape only"
            elif "appearance_gain" in c and "shape_gain" not in c:
                factor = "appearance only"
        self.gains_edit.setText(", ".join(f"{g:g}" for g in gains))
        self.gain_factor_combo.setCurrentText(factor)
        by_stem = {ref.path.stem: n for n, ref in self.doc.models.items()}
        for i in range(self.targets_list.count()):
            item = self.targets_list.item(i)
            n = item.data(Qt.ItemDataRole.UserRole)
            stem = None if n is None else self.doc.models[n].path.stem
            on = stem in targets or (n is not None and n in targets)
            item.setCheckState(Qt.CheckState.Checked if on else Qt.CheckState.Unchecked)
        missing = [t for t in targets if t is not None and t not in by_stem]
        if d.get("output_dir"):
            out = Path(d["output_dir"])
            self.set_dir_edit.setText(str(out if out.is_absolute() else path.parent / out))
        if d.get("name"):
            self.name_edit.setText(d["name"])
        r = self.renderer_combo.findData(d.get("renderer", "gl"))
        if r >= 0:
            self.renderer_combo.setCurrentIndex(r)
        self.set_path_edit.setText(str(path))
        if missing:
            self.ctx.status(f"Targets not in the session: {', '.join(missing)}")

    def start_set_export(self) -> None:
        if self._set_job is not None and self._set_job.is_running:
            return
        try:
            path = self.save_set()
        except (StudioError, ValueError, OSError) as e:
            self.ctx.report_error("Cannot export the stimulus set", e)
            return
        n = len(json.loads(path.read_text(encoding="utf-8"))["conditions"])
        self.set_progress.setRange(0, max(1, n))
        self.set_progress.setValue(0)
        self.set_progress.setVisible(True)
        self._set_job = self.ctx.jobs.start(
            f"Export set {path.name}",
            export_set_job,
            set_path=str(path),
            workers=self.workers_spin.value(),
            renderer=self.renderer_combo.currentData(),
            on_done=self._on_set_exported,
            on_error=lambda e: self.ctx.report_error("Export of the set failed", e),
        )
        self.set_export_button.setEnabled(False)
        self.set_cancel_button.setEnabled(True)
        self.ctx.status(f"Exporting the set {path.name} ({n} stimuli) ...", 3000)

    def cancel_set_export(self) -> None:
        if self._set_job is not None:
            self._set_job.cancel()
            self.set_cancel_button.setEnabled(False)
            self.ctx.status("Cancelling: stimuli already started will finish", 5000)

    def _on_set_exported(self, manifest: Path) -> None:
        self.last_result = manifest
        try:
            d = json.loads(Path(manifest).read_text(encoding="utf-8"))
            conds = d.get("conditions", [])
        except (OSError, ValueError):
            conds = []
        # the batch engine's statuses: "ok" made now, "skipped" already current (made by an
        # earlier run), anything else ("failed", "cancelled", "not run") is missing
        ok = sum(1 for c in conds if c.get("status") in MADE_STATUSES)
        bad = [c for c in conds if c.get("status") not in MADE_STATUSES]
        text = f"<b>{Path(manifest).name}</b>: {ok} of {len(conds)} stimuli written"
        if bad:
            text += "<br>Failed: " + "; ".join(
                f"{Path(c.get('output', c.get('path', '?'))).name}: "
                f"{c.get('error', c.get('status', ''))}"
                for c in bad[:3]
            )
        self.record_label.setText(text)
        first = next((c for c in conds if c.get("status") in MADE_STATUSES), None)
        if first is not None and first.get("record"):
            self._show_record(Path(first["record"]))
            self.record_label.setText(
                text + f"<br>Showing the record of {Path(first['path']).name}"
            )
        self._folder = Path(manifest).parent
        self.open_folder_button.setEnabled(True)
        self.ctx.status(f"Exported the set: {ok} of {len(conds)} stimuli")
        self.set_result_line.show_result(
            f"Exported the set: {ok} of {len(conds)} stimuli"
            + (f", {len(bad)} failed" if bad else "")
            + "; manifest",
            manifest,
            ok=not bad,
        )

    # ------------------------------------------------------------------ job signals
    def _on_job_progress(self, name: str, done: int, total: int) -> None:
        for job, bar in ((self._job, self.progress), (self._set_job, self.set_progress)):
            if job is not None and job.is_running and name == job.name:
                bar.setRange(0, max(1, total))
                bar.setValue(done)

    def _on_job_ended(self, name: str, *args: Any) -> None:
        if self._job is not None and not self._job.is_running:
            if self._job.cancelled:
                self.ctx.status("Export cancelled; no file was written")
                self.result_line.show_result("Export cancelled; no file was written", ok=False)
            elif self._job.error is not None:
                self.result_line.show_result(f"Export failed: {self._job.error}", ok=False)
            if self._job.cancelled or self._job.error is not None:
                self._remove_track_file()  # no stimulus: nothing refers to it
            focus_back = self.cancel_button.hasFocus() or QApplication.focusWidget() in (
                None,
                self.out_edit,
            )
            self._job = None
            self.progress.setVisible(False)
            self.cancel_button.setEnabled(False)
            self._refresh()
            if focus_back and self.isVisible():
                self.export_button.setFocus(Qt.FocusReason.OtherFocusReason)
        if self._set_job is not None and not self._set_job.is_running:
            if self._set_job.cancelled:
                self.ctx.status("Export of the set cancelled (the manifest lists what was done)")
            self._set_job = None
            self.set_progress.setVisible(False)
            self.set_cancel_button.setEnabled(False)
        self._refresh()

    @property
    def job(self) -> Any:
        return self._job

    @property
    def set_job(self) -> Any:
        return self._set_job


def compact_json(obj: Any, indent: int = 2) -> str:
    """JSON text with objects indented but short lists of numbers on one line
    (``"size": [384, 384]``), for reading a settings record."""
    text = json.dumps(obj, indent=indent, ensure_ascii=False)
    return re.sub(
        r"\[\s*((?:-?[\d.eE+-]+|null|true|false)(?:,\s*(?:-?[\d.eE+-]+|null|true|false))*)\s*\]",
        lambda m: "[" + re.sub(r",\s*", ", ", m.group(1)) + "]",
        text,
    )


def _product(conds: dict) -> list[tuple]:
    import itertools

    values = [v if isinstance(v, list) else [v] for v in conds.values()]
    return list(itertools.product(*values))


def track_path_for(out: Path) -> Path:
    """Where a window export writes the track it renders from: ``OUT.track.csv`` beside
    the stimulus (and its record, which names it with its sha256)."""
    out = Path(out)
    return out.with_name(f"{out.stem}.track.csv")


def write_track_file(track: Any, path: Path, fps: float) -> Path:
    """Write the document's track as the tracker's CSV (what an export set refers to).

    The document's Track holds no timestamps or frame numbers and colour (not grey
    fit-level) appearance parameters, so this builds the pipeline's Track from it: frame
    ``i`` at ``i / fps``, lost frames as NaN rows, no appearance columns."""
    from studio.pipeline import track as pipeline_track

    n = track.n_frames
    ok = np.asarray(track.success, bool)
    nan_rows = np.where(ok[:, None], 1.0, np.nan)
    t = pipeline_track.Track(
        points=track_points_for_export(track),
        success=ok.copy(),
        residual=np.where(ok, track.residual, np.nan),
        shape_params=np.asarray(track.shape_params) * nan_rows,
        pose=np.asarray(track.pose) * nan_rows,
        appearance_params=None,
        timestamps=np.arange(n) / float(fps),
        fit_ms=np.zeros(n),
        frame_index=np.arange(n, dtype=np.int64),
        meta={"model": track.model, "source": "studio session"},
    )
    return pipeline_track.write_track_csv(path, t)
