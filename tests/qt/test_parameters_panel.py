"""Parameters panel: every control bound both ways to document.manipulation, a slider sweep
is one undo step, and the tracking preview follows a drag live."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import Qt

from studio.document import Ramp, Smoothing
from studio.qt.panels.parameters import ParametersPanel, manipulation_summary
from studio.qt.panels.tracking import TrackingPanel


@pytest.fixture
def panel(qtbot, panel_ctx):
    p = ParametersPanel(panel_ctx)
    qtbot.addWidget(p)
    p.resize(420, 900)
    p.show()
    return p


def sweep(slider, values):
    """What Qt does when the user drags a slider: press, move (tracking), release."""
    slider.setSliderDown(True)  # sliderPressed
    for v in values:
        slider.setSliderPosition(v)  # valueChanged while tracking
    slider.setSliderDown(False)  # sliderReleased


def test_controls_follow_the_document(panel, panel_ctx):
    doc = panel_ctx.document
    doc.set_manipulation(shape_gain=1.5, appearance_gain=0.25, pose_gain=0.0)
    assert panel.shape_gain.slider.value() == 150 and panel.shape_gain.spin.value() == 1.5
    assert panel.appearance_gain.slider.value() == 25
    assert panel.pose_gain.spin.value() == 0.0
    doc.set_mode_offset("shape", 1, 0.7)
    doc.set_mode_gain("appearance", 2, 2.0)
    assert panel.mode_rows["shape"][1].offset.value() == 70
    assert panel.mode_rows["shape"][1].value.text() == "+0.70 sd"
    assert panel.mode_rows["appearance"][2].gain.value() == 2.0
    doc.set_manipulation(
        smoothing=Smoothing(min_cutoff=0.5, beta=0.2), delay_frames=3, ramp=Ramp(0, 2, 1.5)
    )
    assert panel.smooth_check.isChecked() and panel.min_cutoff_spin.value() == 0.5
    assert panel.beta_spin.value() == 0.2
    assert panel.delay_spin.value() == 3 and panel.delay_ms.text() == "= 120 ms"
    assert panel.ramp_check.isChecked() and panel.ramp_to.value() == 2.0
    doc.set_manipulation(transfer_target="B", transfer_mode="map", limit_sd=2.0)
    assert panel.target_combo.currentData() == "B" and panel.map_radio.isChecked()
    assert panel.limit_spin.value() == 2.0
    # undo everything: the controls return to the defaults
    while doc.undo_stack.can_undo:
        doc.undo()
    assert panel.shape_gain.slider.value() == 100 and not panel.smooth_check.isChecked()
    assert panel.target_combo.currentData() is None and not panel.map_radio.isEnabled()
    assert all(r.offset.value() == 0 for r in panel.mode_rows["shape"])


def test_moving_a_control_changes_the_document(panel, panel_ctx):
    doc = panel_ctx.document
    panel.shape_gain.spin.setValue(0.5)
    assert doc.manipulation.shape_gain == 0.5
    panel.appearance_gain.slider.setValue(220)
    assert doc.manipulation.appearance_gain == 2.2
    panel.pose_gain.spin.setValue(1.25)
    assert doc.manipulation.pose_gain == 1.25
    panel.mode_rows["shape"][0].gain.setValue(2.0)
    panel.mode_rows["appearance"][1].offset.setValue(-150)
    np.testing.assert_array_equal(doc.manipulation.shape_mode_gains, [2.0])
    np.testing.assert_array_equal(doc.manipulation.appearance_mode_offsets, [0.0, -1.5])
    panel.smooth_check.setChecked(True)
    assert doc.manipulation.smoothing == Smoothing(1.0, 0.0)
    panel.min_cutoff_spin.setValue(3.0)
    assert doc.manipulation.smoothing.min_cutoff == 3.0
    panel.delay_spin.setValue(4)
    assert doc.manipulation.delay_frames == 4
    panel.ramp_check.setChecked(True)
    assert doc.manipulation.ramp == Ramp(0.0, 1.0, 2.0)
    panel.limit_spin.setValue(2.5)
    assert doc.manipulation.limit_sd == 2.5


def test_transfer_target_and_method(panel, panel_ctx, preview_data):
    doc = panel_ctx.document
    names = [panel.target_combo.itemData(i) for i in range(panel.target_combo.count())]
    assert names == [None, "B"]  # the tracked person's own model is not a target
    n_shape_a = preview_data.model.n_shape_modes
    assert len(panel.mode_rows["shape"]) == n_shape_a
    panel.target_combo.setCurrentIndex(1)
    assert doc.manipulation.transfer_target == "B"
    assert panel.copy_radio.isEnabled() and panel.copy_radio.isChecked()
    panel.map_radio.setChecked(True)
    assert doc.manipulation.transfer_mode == "map"
    # a map's gains act on the target's modes: the rows are B's
    assert len(panel.mode_rows["shape"]) == preview_data.target.n_shape_modes
    assert len(panel.mode_rows["appearance"]) == preview_data.target.n_appearance_modes
    assert panel.modes_box.title() == "Modes of B"
    panel.copy_radio.setChecked(True)
    assert doc.manipulation.transfer_mode == "copy"
    assert panel.modes_box.title() == "Modes of A"
    panel.target_combo.setCurrentIndex(0)
    assert doc.manipulation.transfer_target is None


def test_a_slider_sweep_is_one_undo_step(panel, panel_ctx):
    doc = panel_ctx.document
    sweep(panel.shape_gain.slider, range(110, 260, 10))
    assert doc.manipulation.shape_gain == 2.5
    assert len(doc.undo_stack) == 1
    sweep(panel.mode_rows["shape"][1].offset, [20, 60, 120, -80])
    assert doc.manipulation.mode_offsets("shape", 2)[1] == -0.8
    assert len(doc.undo_stack) == 2
    doc.undo()
    assert doc.manipulation.mode_offsets("shape", 2)[1] == 0.0
    assert panel.mode_rows["shape"][1].offset.value() == 0
    doc.undo()
    assert doc.manipulation.shape_gain == 1.0
    assert panel.shape_gain.slider.value() == 100 and panel.shape_gain.spin.value() == 1.0
    doc.redo()
    assert panel.shape_gain.spin.value() == 2.5


def test_reset_is_one_undo_step_and_double_click_resets_a_slider(panel, panel_ctx, qtbot):
    doc = panel_ctx.document
    doc.set_manipulation(shape_gain=2.0, delay_frames=2)
    doc.set_mode_offset("shape", 0, 1.0)
    n = len(doc.undo_stack)
    panel.reset_button.click()
    assert doc.manipulation == type(doc.manipulation)()
    assert len(doc.undo_stack) == n + 1
    doc.undo()
    assert doc.manipulation.shape_gain == 2.0
    qtbot.mouseDClick(panel.mode_rows["shape"][0].offset, Qt.MouseButton.LeftButton)
    assert doc.manipulation.mode_offsets("shape", 1)[0] == 0.0


def test_the_appearance_gain_control_drives_the_document(qtbot, panel, panel_ctx):
    """beta: its spin box and a sweep of its slider set document.manipulation's
    appearance_gain (and nothing else), one undo step per sweep."""
    doc = panel_ctx.document
    panel.appearance_gain.spin.setValue(0.4)
    assert doc.manipulation.appearance_gain == 0.4 and doc.manipulation.shape_gain == 1.0
    assert panel.appearance_gain.slider.value() == 40
    n = len(doc.undo_stack)
    seen = []
    slider = panel.appearance_gain.slider
    slider.setSliderDown(True)
    for v in (60, 85, 130, 175):
        slider.setSliderPosition(v)
        seen.append(doc.manipulation.appearance_gain)
    slider.setSliderDown(False)
    assert seen == [0.6, 0.85, 1.3, 1.75]
    assert panel.appearance_gain.spin.value() == 1.75
    assert doc.manipulation.shape_gain == 1.0 and doc.manipulation.pose_gain == 1.0
    assert len(doc.undo_stack) == n + 1
    doc.undo()
    assert doc.manipulation.appearance_gain == 0.4 and slider.value() == 40
    # and the other way: the document's beta shows on the control
    doc.set_manipulation(appearance_gain=2.35)
    assert slider.value() == 235 and panel.appearance_gain.spin.value() == 2.35


def test_preview_updates_live_while_dragging(qtbot, panel, panel_ctx):
    preview = TrackingPanel(panel_ctx)
    qtbot.addWidget(preview)
    preview.show()
    panel_ctx.document.set_current_frame(2)
    preview.render_now()
    images = [preview.manipulated_view.image.copy()]
    slider = panel.shape_gain.slider
    slider.setSliderDown(True)
    shape_params = []
    for v in (120, 140, 160):  # (gains past ~1.9 reach the 3 sd limit on this face)
        slider.setSliderPosition(v)
        qtbot.waitUntil(lambda: not preview._render_timer.isActive())  # one event-loop pass
        images.append(preview.manipulated_view.image.copy())
        doc = panel_ctx.document
        assert doc.manipulation.shape_gain == v / 100
        out = preview.engine.manipulated_params(
            panel_ctx.model("A"),
            doc.tracks["clip"],
            2,
            preview.original_view.image,
            doc.manipulation,
            None,
            25.0,
        )
        assert out is not None
        shape_params.append(out[1])
    slider.setSliderDown(False)
    # the shown parameters follow the dragged gain: linear in it (equal steps of the gain,
    # equal steps of the parameters) and moving
    a, b, c = shape_params
    assert np.abs(b - a).max() > 1e-3
    np.testing.assert_allclose(c - b, b - a, atol=1e-9)
    for a, b in zip(images, images[1:]):
        assert np.abs(a.astype(int) - b).sum() > 100  # each step of the drag was shown
    assert len(panel_ctx.document.undo_stack) == 1


def test_summary_names_what_differs_from_the_defaults(panel_ctx):
    doc = panel_ctx.document
    assert manipulation_summary(doc.manipulation) == "shape α 1 · appearance β 1"
    doc.set_manipulation(shape_gain=1.5, transfer_target="B", transfer_mode="map", delay_frames=2)
    doc.set_mode_offset("shape", 1, -0.5)
    s = manipulation_summary(doc.manipulation)
    assert "shape α 1.5" in s and "map onto B" in s and "delay 2 frames" in s
    assert "shape mode 2 -0.5 sd" in s


def test_editing_the_ramp_keeps_its_start(panel, panel_ctx):
    doc = panel_ctx.document
    doc.set_manipulation(ramp=Ramp(0.0, 2.0, 1.5, start_s=3.0))  # e.g. from a project file
    panel.ramp_to.setValue(1.5)
    assert doc.manipulation.ramp == Ramp(0.0, 1.5, 1.5, start_s=3.0)
    assert "ramp ×0 → ×1.5 over 1.5 s from 3 s" in manipulation_summary(doc.manipulation)


def test_the_limit_policy_control_drives_the_document_and_undoes(panel, panel_ctx):
    """Beside the limit: "gain" (the default) or "training"; choosing one is one undo step,
    and the control follows the document (undo, a loaded project)."""
    doc = panel_ctx.document
    combo = panel.limit_mode_combo
    assert [combo.itemData(i) for i in range(combo.count())] == ["gain", "training"]
    assert combo.currentData() == "gain" and doc.manipulation.limit_mode == "gain"
    n = len(doc.undo_stack)
    combo.setCurrentIndex(combo.findData("training"))
    assert doc.manipulation.limit_mode == "training" and len(doc.undo_stack) == n + 1
    assert "limit to the training range" in manipulation_summary(doc.manipulation)
    doc.undo()
    assert doc.manipulation.limit_mode == "gain" and combo.currentData() == "gain"
    doc.redo()
    assert combo.currentData() == "training"
    doc.set_manipulation(limit_mode="gain")
    assert combo.currentData() == "gain"
    doc.set_manipulation(limit_mode="training", limit_sd=2.0)
    assert combo.currentData() == "training" and panel.limit_spin.value() == 2.0
    doc.reset_manipulation()
    assert combo.currentData() == "gain"
    assert "limit to the training range" not in manipulation_summary(doc.manipulation)


def test_the_export_panels_not_default_line_names_the_limit_policy():
    from studio.pipeline.export import ExportSettings
    from studio.qt.panels.export import settings_differences

    s = ExportSettings(manipulation={"limit_mode": "training", "gain_reference": "mean"})
    diffs = {name: (v, d) for name, v, d in settings_differences(s.to_dict())}
    assert diffs == {"gain_reference": ("mean", "neutral"), "limit_mode": ("training", "gain")}
    assert settings_differences(ExportSettings().to_dict()) == []
