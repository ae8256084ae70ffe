"""Parameters: the manipulation settings of the document, as sliders and boxes.

Every control is a view of one field of ``document.manipulation``: moving it calls the
document's (undoable) setter, and a change of the document, from any source (undo, a loaded
session, another panel), moves the control. A slider sweep, from press to release, is one
undo step (``document.begin_stroke`` / ``end_stroke``); wheel and keyboard steps of one
control merge by time in the document's undo stack.

Layout, top to bottom: the global gains (shape alpha, appearance beta, pose) and the limit;
the transfer (target model, copy or map); the temporal settings (one-euro smoothing, delay,
gain ramp); and per-mode rows for shape and appearance modes, each with a gain (multiplies
the global gain for that mode) and an offset slider in standard deviations (+-3 sd, added
after the gains). Per-mode rows are those of the model whose parameters the gains act on:
the tracked person's model, or the target's for a map.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QButtonGroup,
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFormLayout,
    QFrame,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QRadioButton,
    QScrollArea,
    QSizePolicy,
    QSlider,
    QSpinBox,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from studio.document import Ramp, Smoothing
from studio.errors import StudioError

OFFSET_RANGE_SD = 3.0
SLIDER_STEPS_PER_UNIT = 100  # slider integer steps per gain unit / per sd


class ValueSlider(QSlider):
    """A horizontal slider over floats ``lo..hi`` (``value_f``); double-click resets it
    to ``default`` (emitted as ``reset_requested``)."""

    reset_requested = Signal()

    def __init__(self, lo: float, hi: float, default: float, parent: QWidget | None = None):
        super().__init__(Qt.Orientation.Horizontal, parent)
        self.lo, self.hi, self.default = float(lo), float(hi), float(default)
        self.setRange(self.to_int(lo), self.to_int(hi))
        self.setSingleStep(5)
        self.setPageStep(25)
        if hi - lo > 1.0:
            self.setTickPosition(QSlider.TickPosition.TicksBelow)
            self.setTickInterval(SLIDER_STEPS_PER_UNIT)
        self.setMinimumWidth(90)

    @staticmethod
    def to_int(v: float) -> int:
        return int(round(float(v) * SLIDER_STEPS_PER_UNIT))

    @staticmethod
    def to_float(i: int) -> float:
        return round(i / SLIDER_STEPS_PER_UNIT, 6)

    def value_f(self) -> float:
        return self.to_float(self.value())

    def set_value_f(self, v: float) -> None:
        """Show ``v`` without emitting (clamped to the slider's range)."""
        self.blockSignals(True)
        self.setValue(max(self.minimum(), min(self.maximum(), self.to_int(v))))
        self.blockSignals(False)

    def mouseDoubleClickEvent(self, event) -> None:  # noqa: N802 - Qt override
        self.reset_requested.emit()
        event.accept()


def _spin(lo: float, hi: float, step: float, decimals: int = 2, suffix: str = "") -> QDoubleSpinBox:
    s = QDoubleSpinBox()
    s.setRange(lo, hi)
    s.setSingleStep(step)
    s.setDecimals(decimals)
    s.setKeyboardTracking(False)
    if suffix:
        s.setSuffix(suffix)
    s.setAlignment(Qt.AlignmentFlag.AlignRight)
    return s


def _set_quiet(widget: Any, value: Any) -> None:
    widget.blockSignals(True)
    if isinstance(widget, QCheckBox | QRadioButton):
        widget.setChecked(bool(value))
    else:
        widget.setValue(value)
    widget.blockSignals(False)


class GainControl:
    """A slider and a spin box showing one float field of the manipulation."""

    def __init__(
        self,
        panel: ParametersPanel,
        field: str,
        label: str,
        lo: float,
        hi: float,
        default: float,
        spin_lo: float,
        spin_hi: float,
        tip: str,
    ):
        self.panel, self.field = panel, field
        self.label = QLabel(label)
        self.label.setToolTip(tip)
        self.slider = ValueSlider(lo, hi, default)
        self.slider.setToolTip(tip + "\nDouble-click to reset.")
        self.spin = _spin(spin_lo, spin_hi, 0.05, 2, "×")
        self.spin.setToolTip(tip)
        self.slider.valueChanged.connect(lambda i: self._set(ValueSlider.to_float(i)))
        self.slider.sliderPressed.connect(lambda: panel.begin_sweep(label))
        self.slider.sliderReleased.connect(panel.end_sweep)
        self.slider.reset_requested.connect(lambda: self._set(default))
        self.spin.valueChanged.connect(self._set)

    def _set(self, v: float) -> None:
        self.panel.doc.set_manipulation(**{self.field: float(v)})

    def show(self, v: float) -> None:
        self.slider.set_value_f(v)
        _set_quiet(self.spin, v)


class ModeRow:
    """One mode: its name, a gain spin box and an offset slider (sd) with its value."""

    def __init__(self, panel: ParametersPanel, kind: str, mode: int, name: str, tip: str):
        self.panel, self.kind, self.mode = panel, kind, mode
        self.label = QLabel(name)
        self.label.setToolTip(tip)
        self.gain = _spin(-3.0, 5.0, 0.1, 2, "×")
        self.gain.setValue(1.0)
        self.gain.setToolTip(f"Gain of {kind} mode {mode + 1}, on top of the global gain")
        self.offset = ValueSlider(-OFFSET_RANGE_SD, OFFSET_RANGE_SD, 0.0)
        self.offset.setToolTip(
            f"Offset of {kind} mode {mode + 1} in standard deviations (added after the "
            f"gains). Double-click to reset."
        )
        self.value = QLabel("+0.00 sd")
        self.value.setMinimumWidth(58)
        self.value.setAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
        doc = panel.doc
        self.gain.valueChanged.connect(lambda v: doc.set_mode_gain(kind, mode, float(v)))
        self.offset.valueChanged.connect(
            lambda i: doc.set_mode_offset(kind, mode, ValueSlider.to_float(i))
        )
        self.offset.sliderPressed.connect(
            lambda: panel.begin_sweep(f"{kind} mode {mode + 1} offset")
        )
        self.offset.sliderReleased.connect(panel.end_sweep)
        self.offset.reset_requested.connect(lambda: doc.set_mode_offset(kind, mode, 0.0))

    def show(self, gain: float, offset: float) -> None:
        _set_quiet(self.gain, gain)
        self.offset.set_value_f(offset)
        self.value.setText(f"{offset:+.2f} sd")
        neutral = gain == 1.0 and offset == 0.0
        font = self.label.font()
        font.setBold(not neutral)
        self.label.setFont(font)


def mode_names(model: Any, kind: str) -> list[tuple[str, str]]:
    """``(label, tooltip)`` per mode of ``kind``: the number, the share of the training
    variance it explains, and for a multi-segment appearance model its segment."""
    out: list[tuple[str, str]] = []
    if kind == "shape":
        pca = model.shape.pca
        tot = pca.total_variance or 1.0
        for i, v in enumerate(pca.variances):
            out.append((f"{i + 1}  ({100 * v / tot:.0f}%)", f"Shape mode {i + 1}"))
        return out
    segs = model.appearance.segments
    k = 0
    for s in segs:
        tot = s.pca.total_variance or 1.0
        for j, v in enumerate(s.pca.variances):
            k += 1
            name = f"{s.name} {j + 1}" if len(segs) > 1 else f"{k}"
            out.append(
                (f"{name}  ({100 * v / tot:.0f}%)", f"Appearance mode {k} (segment {s.name})")
            )
    return out


class ParametersPanel(QWidget):
    """The manipulation settings of the document (gains, transfer, temporal, per-mode).

    Widgets for tests: ``shape_gain``, ``appearance_gain``, ``pose_gain`` (:class:`GainControl`
    with ``.slider`` and ``.spin``), ``limit_spin``, ``limit_mode_combo`` (data "gain" /
    "training"), ``target_combo``, ``copy_radio``, ``map_radio``, ``smooth_check``,
    ``min_cutoff_spin``, ``beta_spin``, ``delay_spin``, ``ramp_check``, ``ramp_from``,
    ``ramp_to``, ``ramp_duration``, ``reset_button`` and
    ``mode_rows["shape" | "appearance"]`` (lists of :class:`ModeRow`).
    """

    title = "Parameters"
    dock_area = "right"
    shortcut = "Ctrl+4"

    def __init__(self, ctx: Any, parent: QWidget | None = None):
        super().__init__(parent)
        self.ctx = ctx
        self.doc = ctx.document
        self.mode_rows: dict[str, list[ModeRow]] = {"shape": [], "appearance": []}
        self._mode_model_key: tuple | None = None
        self._sweeping = False
        self._build()
        for name in (
            "manipulation_changed",
            "models_changed",
            "model_loaded",
            "tracks_changed",
            "current_clip_changed",
            "current_model_changed",
        ):
            self.doc.connect(name, getattr(self, f"_on_{name}"))
        self._refresh_models()
        self.show_all()

    # ------------------------------------------------------------------ layout
    def _build(self) -> None:
        outer = QVBoxLayout(self)
        outer.setContentsMargins(4, 4, 4, 4)
        head = QHBoxLayout()
        self.source_label = QLabel()
        self.source_label.setWordWrap(True)
        self.reset_button = QPushButton("Reset all")
        self.reset_button.setToolTip("Every setting back to its default (one undo step)")
        self.reset_button.clicked.connect(self.doc.reset_manipulation)
        head.addWidget(self.source_label, 1)
        head.addWidget(self.reset_button)
        outer.addLayout(head)

        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QFrame.Shape.NoFrame)
        body = QWidget()
        self._body = QVBoxLayout(body)
        self._body.setContentsMargins(0, 0, 0, 0)
        scroll.setWidget(body)
        outer.addWidget(scroll, 1)

        # --- gains
        box = QGroupBox("Gains")
        grid = QGridLayout(box)
        self.shape_gain = GainControl(
            self,
            "shape_gain",
            "Shape α",
            0.0,
            3.0,
            1.0,
            -2.0,
            5.0,
            "Shape gain alpha: 0 gives the neutral face (the mean with the lips closed; "
            "the mean shape where the gain reference is the mean), 1 the face as tracked, "
            "2 doubles every expression movement",
        )
        self.appearance_gain = GainControl(
            self,
            "appearance_gain",
            "Appearance β",
            0.0,
            3.0,
            1.0,
            -2.0,
            5.0,
            "Appearance gain beta: 0 gives the mean appearance, 1 as tracked, 2 doubles "
            "every change of skin, wrinkles, teeth ...",
        )
        self.pose_gain = GainControl(
            self,
            "pose_gain",
            "Head pose",
            0.0,
            2.0,
            1.0,
            -1.0,
            3.0,
            "Pose gain: 0 holds the head still at its typical pose, 1 as tracked, "
            "2 doubles the head movement",
        )
        for r, c in enumerate((self.shape_gain, self.appearance_gain, self.pose_gain)):
            grid.addWidget(c.label, r, 0)
            grid.addWidget(c.slider, r, 1)
            grid.addWidget(c.spin, r, 2)
        self.limit_spin = _spin(0.5, 10.0, 0.5, 1, " sd")
        self.limit_spin.setPrefix("± ")
        self.limit_spin.setToolTip(
            "The limit in standard deviations of the training data; what it bounds is the "
            "limit policy's (beside it)"
        )
        self.limit_spin.valueChanged.connect(lambda v: self.doc.set_manipulation(limit_sd=float(v)))
        self.limit_mode_combo = QComboBox()
        self.limit_mode_combo.addItem("gain honoured", "gain")
        self.limit_mode_combo.addItem("training range", "training")
        self.limit_mode_combo.setToolTip(
            "Limit policy. Offsets: the gain is honoured (gain 3 triples a movement) and "
            "the limit bounds only the per-mode offsets; a tracked face is never pulled "
            "back. Training range: every mode stays within the limit of the training data, "
            "before and after the gains (the paper's clamp: a large gain is flattened)"
        )
        self.limit_mode_combo.currentIndexChanged.connect(self._on_limit_mode_chosen)
        grid.addWidget(QLabel("Limit"), 3, 0)
        grid.addWidget(self.limit_mode_combo, 3, 1)
        grid.addWidget(self.limit_spin, 3, 2)
        grid.setColumnStretch(1, 1)
        self._body.addWidget(box)

        # --- transfer
        box = QGroupBox("Transfer onto another person")
        form = QFormLayout(box)
        self.target_combo = QComboBox()
        self.target_combo.setToolTip("Carry the tracked expression onto another person's model")
        self.target_combo.currentIndexChanged.connect(self._on_target_chosen)
        form.addRow("Target", self.target_combo)
        self.copy_radio = QRadioButton("Copy")
        self.copy_radio.setToolTip(
            "Copy (mean substitution): the tracked deviations from the source's mean, "
            "added to the target's mean shape and appearance (paper eq. 6)"
        )
        self.map_radio = QRadioButton("Map")
        self.map_radio.setToolTip(
            "Map: the source's parameters carried into the target's modes through the "
            "inner products of the two bases (paper eq. 7); gains act on the target's modes"
        )
        self._mode_group = QButtonGroup(self)
        self._mode_group.addButton(self.copy_radio)
        self._mode_group.addButton(self.map_radio)
        self.copy_radio.toggled.connect(
            lambda on: on and self.doc.set_manipulation(transfer_mode="copy")
        )
        self.map_radio.toggled.connect(
            lambda on: on and self.doc.set_manipulation(transfer_mode="map")
        )
        row = QHBoxLayout()
        row.addWidget(self.copy_radio)
        row.addWidget(self.map_radio)
        row.addStretch(1)
        form.addRow("Method", row)
        self._body.addWidget(box)

        # --- temporal
        box = QGroupBox("Over time")
        grid = QGridLayout(box)
        self.smooth_check = QCheckBox("One-euro smoothing")
        self.smooth_check.setToolTip(
            "Low-pass filter the tracked parameters (Casiez et al. 2012): slow jitter is "
            "smoothed hard, fast movement follows with little lag"
        )
        self.smooth_check.toggled.connect(self._on_smoothing_edited)
        self.min_cutoff_spin = _spin(0.01, 30.0, 0.1, 2, " Hz")
        self.min_cutoff_spin.setValue(1.0)
        self.min_cutoff_spin.setToolTip("Minimum cutoff: lower smooths more (and lags more)")
        self.beta_spin = _spin(0.0, 10.0, 0.05, 3)
        self.beta_spin.setToolTip("Speed coefficient: higher follows fast movement better")
        self.min_cutoff_spin.valueChanged.connect(self._on_smoothing_edited)
        self.beta_spin.valueChanged.connect(self._on_smoothing_edited)
        grid.addWidget(self.smooth_check, 0, 0, 1, 4)
        grid.addWidget(QLabel("min cutoff"), 1, 1)
        grid.addWidget(self.min_cutoff_spin, 1, 2)
        grid.addWidget(QLabel("beta"), 2, 1)
        grid.addWidget(self.beta_spin, 2, 2)
        self.delay_spin = QSpinBox()
        self.delay_spin.setRange(0, 500)
        self.delay_spin.setSuffix(" frames")
        self.delay_spin.setKeyboardTracking(False)
        self.delay_spin.setToolTip(
            "Delay the manipulated face (not the head pose) by this many frames"
        )
        self.delay_spin.valueChanged.connect(
            lambda v: self.doc.set_manipulation(delay_frames=int(v))
        )
        self.delay_ms = QLabel()
        grid.addWidget(QLabel("Delay"), 3, 0)
        grid.addWidget(self.delay_spin, 3, 1, 1, 2)
        grid.addWidget(self.delay_ms, 3, 3)
        self.ramp_check = QCheckBox("Ramp the gains")
        self.ramp_check.setToolTip(
            "Multiply the shape and appearance gains by a value that changes smoothly "
            "from 'from' to 'to' over the duration, from the start of the clip"
        )
        self.ramp_check.toggled.connect(self._on_ramp_edited)
        self.ramp_from = _spin(-2.0, 5.0, 0.1, 2, "×")
        self.ramp_to = _spin(-2.0, 5.0, 0.1, 2, "×")
        self.ramp_duration = _spin(0.0, 600.0, 0.5, 2, " s")
        self.ramp_from.setValue(0.0)
        self.ramp_to.setValue(1.0)
        self.ramp_duration.setValue(2.0)
        for w in (self.ramp_from, self.ramp_to, self.ramp_duration):
            w.valueChanged.connect(self._on_ramp_edited)
        grid.addWidget(self.ramp_check, 4, 0, 1, 4)
        ramp_row = QHBoxLayout()
        ramp_row.addWidget(QLabel("from"))
        ramp_row.addWidget(self.ramp_from)
        ramp_row.addWidget(QLabel("to"))
        ramp_row.addWidget(self.ramp_to)
        ramp_row.addWidget(QLabel("over"))
        ramp_row.addWidget(self.ramp_duration)
        grid.addLayout(ramp_row, 5, 1, 1, 3)
        grid.setColumnMinimumWidth(0, 18)
        grid.setColumnStretch(3, 1)
        self._body.addWidget(box)

        # --- per-mode
        self.modes_box = QGroupBox("Modes")
        vl = QVBoxLayout(self.modes_box)
        self.modes_hint = QLabel(
            "Gain multiplies a mode on top of the global gain; the slider adds an offset "
            "in standard deviations. Double-click a slider to reset it."
        )
        self.modes_hint.setWordWrap(True)
        small = self.modes_hint.font()
        small.setPointSizeF(small.pointSizeF() * 0.9)
        self.modes_hint.setFont(small)
        vl.addWidget(self.modes_hint)
        self.mode_tabs = QTabWidget()
        self._mode_pages: dict[str, QGridLayout] = {}
        for kind in ("shape", "appearance"):
            page = QWidget()
            g = QGridLayout(page)
            g.setContentsMargins(2, 2, 2, 2)
            g.setVerticalSpacing(2)
            self._mode_pages[kind] = g
            self.mode_tabs.addTab(page, kind.capitalize())
        self.mode_tabs.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Maximum)
        vl.addWidget(self.mode_tabs)
        self._body.addWidget(self.modes_box)
        self._body.addStretch(1)

    # ------------------------------------------------------------------ sweeps (undo)
    def begin_sweep(self, what: str) -> None:
        """A slider was pressed: everything until its release is one undo step."""
        if not self._sweeping:
            self._sweeping = True
            self.doc.begin_stroke(f"Change {what}")

    def end_sweep(self) -> None:
        if self._sweeping:
            self._sweeping = False
            self.doc.end_stroke()

    # ------------------------------------------------------------------ models
    def source_model_name(self) -> str | None:
        """The model whose parameters the settings act on: the current clip's track's
        model, else the current model."""
        cid = self.doc.current_clip_id
        track = None if cid is None else self.doc.tracks.get(cid)
        if track is not None and track.model in self.doc.models:
            return track.model
        return self.doc.current_model

    def mode_model_name(self) -> str | None:
        """The model whose modes the per-mode rows are: the target's for a map."""
        m = self.doc.manipulation
        if (
            m.transfer_target is not None
            and m.transfer_mode == "map"
            and m.transfer_target in self.doc.models
        ):
            return m.transfer_target
        return self.source_model_name()

    def _refresh_models(self) -> None:
        src = self.source_model_name()
        m = self.doc.manipulation
        self.target_combo.blockSignals(True)
        self.target_combo.clear()
        self.target_combo.addItem("None: keep the tracked person", None)
        for name, ref in self.doc.models.items():
            if name == src:
                continue
            label = f"{name}  ({ref.person})" if ref.person and ref.person != name else name
            self.target_combo.addItem(label, name)
        if m.transfer_target is not None and self.target_combo.findData(m.transfer_target) < 0:
            self.target_combo.addItem(f"{m.transfer_target} (missing)", m.transfer_target)
        self.target_combo.setCurrentIndex(max(0, self.target_combo.findData(m.transfer_target)))
        self.target_combo.blockSignals(False)
        if src is None:
            self.source_label.setText("<i>No model yet: build one in the Model panel.</i>")
        else:
            self.source_label.setText(f"Manipulating the face tracked with <b>{src}</b>")
        self._rebuild_mode_rows()

    def _rebuild_mode_rows(self) -> None:
        name = self.mode_model_name()
        model = None
        if name is not None:
            try:
                model = self.ctx.model(name)
            except (StudioError, OSError) as e:
                self.ctx.status(f"Cannot load model {name}: {e}")
        key = (name, id(model))
        if key == self._mode_model_key:
            return
        self._mode_model_key = key
        for kind, grid in self._mode_pages.items():
            while grid.count():
                item = grid.takeAt(0)
                w = item.widget()
                if w is not None:
                    w.hide()
                    w.setParent(None)
                    w.deleteLater()
            self.mode_rows[kind] = []
            if model is None:
                grid.addWidget(QLabel("No model"), 0, 0)
                continue
            for c, text in enumerate(("mode", "gain", "offset (−3 … +3 sd)", "")):
                h = QLabel(text)
                h.setStyleSheet("color: #666;")
                grid.addWidget(h, 0, c)
            for i, (label, tip) in enumerate(mode_names(model, kind)):
                row = ModeRow(self, kind, i, label, tip)
                grid.addWidget(row.label, i + 1, 0)
                grid.addWidget(row.gain, i + 1, 1)
                grid.addWidget(row.offset, i + 1, 2)
                grid.addWidget(row.value, i + 1, 3)
                self.mode_rows[kind].append(row)
            grid.setColumnStretch(2, 1)
            grid.setRowStretch(len(self.mode_rows[kind]) + 1, 1)
        n_s, n_a = len(self.mode_rows["shape"]), len(self.mode_rows["appearance"])
        self.mode_tabs.setTabText(0, f"Shape ({n_s})")
        self.mode_tabs.setTabText(1, f"Appearance ({n_a})")
        self.modes_box.setTitle("Modes" if name is None else f"Modes of {name}")
        self._show_modes()

    # ------------------------------------------------------------------ document -> widgets
    def show_all(self) -> None:
        m = self.doc.manipulation
        self.shape_gain.show(m.shape_gain)
        self.appearance_gain.show(m.appearance_gain)
        self.pose_gain.show(m.pose_gain)
        _set_quiet(self.limit_spin, m.limit_sd)
        self._show_limit_mode()
        self._show_transfer()
        self._show_temporal()
        self._show_modes()

    def _show_limit_mode(self) -> None:
        self.limit_mode_combo.blockSignals(True)
        self.limit_mode_combo.setCurrentIndex(
            max(0, self.limit_mode_combo.findData(self.doc.manipulation.limit_mode))
        )
        self.limit_mode_combo.blockSignals(False)

    def _show_transfer(self) -> None:
        m = self.doc.manipulation
        self.target_combo.blockSignals(True)
        idx = self.target_combo.findData(m.transfer_target)
        if idx < 0 and m.transfer_target is not None:
            self.target_combo.addItem(f"{m.transfer_target} (missing)", m.transfer_target)
            idx = self.target_combo.count() - 1
        self.target_combo.setCurrentIndex(max(0, idx))
        self.target_combo.blockSignals(False)
        _set_quiet(self.copy_radio, m.transfer_mode == "copy")
        _set_quiet(self.map_radio, m.transfer_mode == "map")
        on = m.transfer_target is not None
        self.copy_radio.setEnabled(on)
        self.map_radio.setEnabled(on)

    def _show_temporal(self) -> None:
        m = self.doc.manipulation
        sm = m.smoothing
        _set_quiet(self.smooth_check, sm is not None)
        if sm is not None:
            _set_quiet(self.min_cutoff_spin, sm.min_cutoff)
            _set_quiet(self.beta_spin, sm.beta)
        self.min_cutoff_spin.setEnabled(sm is not None)
        self.beta_spin.setEnabled(sm is not None)
        _set_quiet(self.delay_spin, m.delay_frames)
        self.delay_spin.setSuffix(" frame" if m.delay_frames == 1 else " frames")
        clip = self.doc.current_clip
        fps = clip.fps if clip is not None else 25.0
        self.delay_ms.setText(f"= {1000.0 * m.delay_frames / fps:.0f} ms")
        rp = m.ramp
        _set_quiet(self.ramp_check, rp is not None)
        if rp is not None:
            _set_quiet(self.ramp_from, rp.from_gain)
            _set_quiet(self.ramp_to, rp.to_gain)
            _set_quiet(self.ramp_duration, rp.duration_s)
        for w in (self.ramp_from, self.ramp_to, self.ramp_duration):
            w.setEnabled(rp is not None)

    def _show_modes(self) -> None:
        m = self.doc.manipulation
        for kind, rows in self.mode_rows.items():
            if not rows:
                continue
            g = m.mode_gains(kind, len(rows))
            o = m.mode_offsets(kind, len(rows))
            for row, gi, oi in zip(rows, g, o):
                row.show(float(gi), float(oi))

    def _on_manipulation_changed(self, event) -> None:
        f = event.field
        m = self.doc.manipulation
        if f in ("shape_gain", "appearance_gain", "pose_gain"):
            getattr(self, f).show(getattr(m, f))
        elif f == "limit_sd":
            _set_quiet(self.limit_spin, m.limit_sd)
        elif f == "limit_mode":
            self._show_limit_mode()
        elif f in ("transfer_target", "transfer_mode"):
            self._show_transfer()
            self._rebuild_mode_rows()
        elif f in ("smoothing", "delay_frames", "ramp"):
            self._show_temporal()
        elif f.endswith(("_mode_gains", "_mode_offsets")):
            self._show_modes()
        else:
            self.show_all()

    def _on_models_changed(self, event) -> None:
        self._refresh_models()

    def _on_model_loaded(self, event) -> None:
        self._mode_model_key = None
        self._rebuild_mode_rows()

    def _on_tracks_changed(self, event) -> None:
        if event.clip_id == self.doc.current_clip_id:
            self._refresh_models()

    def _on_current_clip_changed(self, event) -> None:
        self._refresh_models()
        self._show_temporal()

    def _on_current_model_changed(self, event) -> None:
        self._refresh_models()

    # ------------------------------------------------------------------ widgets -> document
    def _on_limit_mode_chosen(self, index: int) -> None:
        mode = self.limit_mode_combo.itemData(index)
        if mode is not None and mode != self.doc.manipulation.limit_mode:
            self.doc.set_manipulation(limit_mode=mode)

    def _on_target_chosen(self, index: int) -> None:
        name = self.target_combo.itemData(index)
        self.doc.set_manipulation(transfer_target=name)

    def _on_smoothing_edited(self, *_: Any) -> None:
        if self.smooth_check.isChecked():
            value = Smoothing(min_cutoff=self.min_cutoff_spin.value(), beta=self.beta_spin.value())
        else:
            value = None
        self.doc.set_manipulation(smoothing=value)

    def _on_ramp_edited(self, *_: Any) -> None:
        if self.ramp_check.isChecked():
            old = self.doc.manipulation.ramp  # its start_s has no control here: keep it
            value = Ramp(
                self.ramp_from.value(),
                self.ramp_to.value(),
                self.ramp_duration.value(),
                0.0 if old is None else old.start_s,
            )
        else:
            value = None
        self.doc.set_manipulation(ramp=value)

    def non_default_summary(self) -> str:
        """A one-line summary of the settings that differ from the defaults."""
        return manipulation_summary(self.doc.manipulation)


def manipulation_summary(m: Any, html: bool = False) -> str:
    """The settings of a (document) Manipulation that differ from the defaults, in words:
    ``"shape α 1.5 · appearance β 1 · map onto B · delay 3 frames"``."""
    parts = [f"shape α {m.shape_gain:g}", f"appearance β {m.appearance_gain:g}"]
    if m.pose_gain != 1.0:
        parts.append(f"pose {m.pose_gain:g}")
    if m.limit_sd != 3.0:
        parts.append(f"limit ±{m.limit_sd:g} sd")
    if getattr(m, "limit_mode", "gain") != "gain":
        parts.append("limit to the training range")
    if getattr(m, "gain_reference", "neutral") != "neutral":
        parts.append("shape gain about the mean")
    for kind in ("shape", "appearance"):
        g = np.asarray(getattr(m, f"{kind}_mode_gains"))
        o = np.asarray(getattr(m, f"{kind}_mode_offsets"))
        items = [f"mode {i + 1} ×{v:g}" for i, v in enumerate(g) if v != 1.0]
        items += [f"mode {i + 1} {v:+g} sd" for i, v in enumerate(o) if v != 0.0]
        if items:
            parts.append(f"{kind} " + ", ".join(items))
    if m.transfer_target is not None:
        parts.append(f"{m.transfer_mode} onto {m.transfer_target}")
    if m.smoothing is not None:
        parts.append(
            f"one-euro smoothing ({m.smoothing.min_cutoff:g} Hz, beta {m.smoothing.beta:g})"
        )
    if m.delay_frames:
        parts.append(f"delay {m.delay_frames} frame{'s' if m.delay_frames != 1 else ''}")
    if m.ramp is not None:
        r = m.ramp
        start = f" from {r.start_s:g} s" if r.start_s else ""
        parts.append(f"ramp ×{r.from_gain:g} → ×{r.to_gain:g} over {r.duration_s:g} s{start}")
    return " · ".join(parts)
