"""The desktop studio walked through on HD footage (speaker-f, 720p; session five): one
test per fault found. Each failed before its fix."""

from __future__ import annotations

import pytest

from studio.qt.panels.export import ExportPanel


@pytest.fixture
def export_panel(qtbot, panel_ctx, tmp_path):
    panel_ctx.document._set_path(tmp_path / "proj" / "p.studio.json")  # stimuli/ beside it
    p = ExportPanel(panel_ctx)
    qtbot.addWidget(p)
    p.show()
    p.renderer_combo.setCurrentIndex(p.renderer_combo.findData("cpu"))
    return p


def test_after_an_export_the_suggested_name_still_follows_the_gains(
    qtbot, export_panel, panel_ctx, tmp_path
):
    doc, panel = panel_ctx.document, export_panel
    doc.set_manipulation(shape_gain=1.5)
    first = tmp_path / "proj" / "stimuli" / f"{doc.current_clip_id}_shape1.5.mp4"
    assert panel.out_edit.text() == str(first)
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert panel_ctx.errors == [] and first.is_file()
    assert panel.out_edit.text() == str(first)  # (what was written stays shown)
    doc.set_manipulation(shape_gain=2.0)  # the next stimulus: a new name, not a replace
    assert panel.out_edit.text() == str(first.with_name(f"{doc.current_clip_id}_shape2.mp4"))


def test_a_name_the_user_chose_stays_after_an_export(qtbot, export_panel, panel_ctx, tmp_path):
    doc, panel = panel_ctx.document, export_panel
    mine = tmp_path / "mine.mp4"
    panel.out_edit.setText(str(mine))
    panel.out_edit.textEdited.emit(str(mine))
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert panel_ctx.errors == [] and mine.is_file()
    doc.set_manipulation(shape_gain=2.0)
    assert panel.out_edit.text() == str(mine)


def test_an_export_onto_the_clips_own_video_is_refused(export_panel, panel_ctx):
    doc, panel = panel_ctx.document, export_panel
    video = doc.current_clip.path
    before = video.read_bytes()
    panel.set_output_path(video)
    panel.export_button.click()
    assert panel.job is None
    assert len(panel_ctx.errors) == 1
    title, message = panel_ctx.errors[0]
    assert title == "Cannot export" and str(video) in message and "own video" in message
    assert video.read_bytes() == before


def test_a_long_manipulated_title_wraps_inside_its_view(qtbot, panel_ctx):
    from PySide6.QtWidgets import QApplication

    from studio.qt.panels.tracking import TrackingPanel

    panel = TrackingPanel(panel_ctx)
    qtbot.addWidget(panel)
    panel.resize(1000, 650)  # (each view ~330 px wide, as at 1080p beside the docks)
    panel.show()
    qtbot.waitExposed(panel)
    doc = panel_ctx.document
    doc.set_manipulation(
        shape_gain=1.5, pose_gain=0.5, transfer_target="B", transfer_mode="map", delay_frames=2
    )
    panel.render_now()
    QApplication.processEvents()
    view = panel.manipulated_view
    full = "Manipulated (α 1.5, β 1, pose 0.5, map onto B, over time; model only)"
    assert view.title.text == full and view.title.toolTip() == full
    shown = view.title.item.toPlainText()
    assert "\n" in shown or "\u2028" in shown  # wrapped onto lines ...
    assert " ".join(shown.split()) == full  # ... with every word kept
    assert view.title.item.boundingRect().width() <= view.width()  # and inside the view
    panel.resize(2400, 650)  # room enough: one line again
    QApplication.processEvents()
    assert view.title.item.toPlainText() == full
