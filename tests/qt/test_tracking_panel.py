"""Tracking preview panel: bound both ways to the document, live manipulated preview,
residual plot (click to jump, lost frames marked), playback, the Track clip job."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt

from studio.io.video import VideoReader
from studio.qt.panels.tracking import TrackingPanel, face_box
from tests.qt.preview_data import LOST_FRAME, N_FRAMES


@pytest.fixture
def panel(qtbot, panel_ctx):
    p = TrackingPanel(panel_ctx)
    qtbot.addWidget(p)
    p.resize(1100, 650)
    p.show()
    qtbot.waitExposed(p)
    p.render_now()
    return p


def test_views_follow_the_document_and_the_slider_moves_it(panel, panel_ctx, preview_data):
    doc = panel_ctx.document
    assert panel.frame_slider.maximum() == N_FRAMES - 1
    doc.set_current_frame(4)
    panel.render_now()
    assert panel.frame_slider.value() == 4 and panel.frame_spin.value() == 4
    with VideoReader(preview_data.clip_path) as video:
        expected = video.read(4)
    np.testing.assert_array_equal(panel.original_view.image, expected)

    panel.frame_slider.setValue(9)  # the user drags the frame slider
    assert doc.current_frame == 9
    panel.frame_spin.setValue(2)
    assert doc.current_frame == 2
    panel.render_now()
    assert panel.frame_slider.value() == 2


def test_mesh_overlay_is_the_tracked_points(panel, panel_ctx):
    doc = panel_ctx.document
    doc.set_current_frame(3)
    panel.render_now()
    x, y = panel.mesh_item.getData()
    edges = doc.template.edges()
    pts = doc.tracks["clip"].points[3]
    np.testing.assert_allclose(x, pts[edges.reshape(-1), 0])
    np.testing.assert_allclose(y, pts[edges.reshape(-1), 1])
    panel.mesh_check.setChecked(False)
    panel.render_now()
    x, _ = panel.mesh_item.getData()
    assert x is None or len(x) == 0


def test_manipulated_preview_follows_the_gain(panel, panel_ctx):
    doc = panel_ctx.document
    doc.set_current_frame(2)
    panel.render_now()
    rerendered = panel.rerendered_view.image.copy()
    original = panel.original_view.image.copy()
    # gain 1, no transfer: the manipulated view is exactly the re-rendered one
    np.testing.assert_array_equal(panel.manipulated_view.image, rerendered)
    # from the video's pixels (the default), gain 1 gives back the frame ...
    assert np.abs(rerendered.astype(int) - original).max() <= 1
    assert "video pixels" in panel.manipulated_view.title.text
    # ... and the model-only face is a re-rendering (the Export panel's choice too)
    doc.set_panel_state("Export", render="model")
    panel.render_now()
    assert panel.render_combo.currentData() == "model"
    model_only = panel.rerendered_view.image.copy()
    assert np.abs(model_only.astype(int) - original).max() > 20
    np.testing.assert_array_equal(panel.manipulated_view.image, model_only)
    panel.render_combo.setCurrentIndex(panel.render_combo.findData("video"))
    assert doc.panel_state("Export")["render"] == "video"
    panel.render_now()
    np.testing.assert_array_equal(panel.rerendered_view.image, rerendered)

    doc.set_manipulation(shape_gain=2.5)
    panel.render_now()
    changed = panel.manipulated_view.image.copy()
    assert np.abs(changed.astype(int) - rerendered).sum() > 1000
    np.testing.assert_array_equal(panel.rerendered_view.image, rerendered)  # gain 1 stays

    doc.undo()
    panel.render_now()
    np.testing.assert_array_equal(panel.manipulated_view.image, rerendered)


def test_transfer_to_another_identity_changes_the_preview(panel, panel_ctx):
    doc = panel_ctx.document
    panel.render_now()
    own = panel.manipulated_view.image.copy()
    doc.set_manipulation(transfer_target="B", transfer_mode="map")
    panel.render_now()
    mapped = panel.manipulated_view.image.copy()
    assert np.abs(mapped.astype(int) - own).sum() > 1000
    doc.set_manipulation(transfer_mode="copy")
    panel.render_now()
    assert np.abs(panel.manipulated_view.image.astype(int) - own).sum() > 1000
    # the map's transfer is prepared once per model pair and reused
    transfers = dict(panel.engine._transfers)
    assert transfers  # the map's and the copy's
    doc.set_manipulation(transfer_mode="map")
    doc.set_manipulation(shape_gain=1.5)
    panel.render_now()
    assert {k: v[2] for k, v in panel.engine._transfers.items()}.items() >= {
        k: v[2] for k, v in transfers.items()
    }.items()


def test_changes_are_coalesced_into_one_render_per_event_loop_pass(panel, panel_ctx, qtbot):
    doc = panel_ctx.document
    panel.render_now()
    before = panel.engine.renders
    for g in np.linspace(1.1, 2.0, 10):  # ten changes before the event loop runs
        doc.set_manipulation(shape_gain=float(g))
    qtbot.waitUntil(lambda: not panel._render_timer.isActive())
    assert panel.engine.renders == before + 1  # only the manipulated view re-rendered


def test_lost_frame_is_marked_and_shown_unmodified(panel, panel_ctx):
    doc = panel_ctx.document
    x = np.asarray(panel.lost_bars.opts["x"])
    np.testing.assert_array_equal(x, [LOST_FRAME])
    doc.set_current_frame(LOST_FRAME)
    doc.set_manipulation(shape_gain=2.0)
    panel.render_now()
    np.testing.assert_array_equal(panel.manipulated_view.image, panel.original_view.image)
    assert "Lost frame" in panel.manipulated_view.message.toPlainText()
    assert panel.manipulated_view.message.isVisible()
    doc.set_current_frame(LOST_FRAME - 1)
    panel.render_now()
    assert not panel.manipulated_view.message.isVisible()


def test_clicking_the_residual_plot_jumps_to_that_frame(panel, panel_ctx, qtbot):
    doc = panel_ctx.document
    assert doc.current_frame == 0
    pos = panel.plot_point_to_widget(5.2, 0.01)
    qtbot.mouseClick(
        panel.residual_plot.viewport(),
        Qt.MouseButton.LeftButton,
        pos=QPoint(int(pos.x()), int(pos.y())),
    )
    assert doc.current_frame == 5
    panel.render_now()
    assert panel.frame_line.value() == 5


def test_playback_advances_at_the_clip_rate_and_pauses(panel, panel_ctx, qtbot):
    doc = panel_ctx.document
    panel.play_button.click()
    assert panel._play_timer.interval() == 40  # 25 fps
    qtbot.waitUntil(lambda: len(panel._shown_times) >= 3, timeout=5000)
    assert "showing" in panel.fps_label.text()
    panel.play_button.click()
    assert not panel._play_timer.isActive()
    stopped = doc.current_frame
    qtbot.wait(100)
    assert doc.current_frame == stopped


def test_no_clip_and_untracked_clip_say_what_to_do(qtbot, panel_ctx):
    doc = panel_ctx.document
    doc.set_track("clip", None)
    p = TrackingPanel(panel_ctx)
    qtbot.addWidget(p)
    p.render_now()
    assert "Track clip" in p.manipulated_view.message.toPlainText()
    assert p.track_button.isEnabled()
    doc.set_current_clip(None)
    p.render_now()
    assert "No clip" in p.original_view.message.toPlainText()
    assert not p.track_button.isEnabled()


@pytest.mark.skipif(
    importlib.util.find_spec("studio.pipeline.track") is None,
    reason="studio.pipeline.track not there yet",
)
def test_track_clip_runs_in_the_background_and_is_undoable(panel, panel_ctx, qtbot, preview_data):
    doc = panel_ctx.document
    doc.set_track("clip", None)
    doc.undo_stack.clear()
    panel.render_now()
    panel.track_button.click()
    assert panel.job is not None and panel.cancel_button.isEnabled()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert panel_ctx.errors == []
    track = doc.tracks["clip"]
    assert track.n_frames == N_FRAMES and track.model == "A"
    assert track.success.sum() >= N_FRAMES - 2
    # fitted to the exact landmarks the clip was made from
    ok = track.success
    err = np.linalg.norm(track.points[ok] - preview_data.points[ok], axis=-1)
    assert np.median(err) < 1.0
    # the colour appearance parameters are filled in (what the export projects)
    model = preview_data.model
    assert track.appearance_params.shape == (N_FRAMES, model.n_appearance_modes)
    i = int(np.flatnonzero(ok)[0])
    with VideoReader(preview_data.clip_path) as video:
        frame = video.read(i)
    # (the export's own projector at the points of the track's file)
    from studio.pipeline.export.frame import FaceBoxProjector

    np.testing.assert_array_equal(
        track.appearance_params[i], FaceBoxProjector(model)(frame, np.round(track.points[i], 4))
    )
    assert not panel.cancel_button.isEnabled() and panel.track_button.isEnabled()
    doc.undo()
    assert "clip" not in doc.tracks


@pytest.mark.skipif(
    importlib.util.find_spec("studio.pipeline.track") is None,
    reason="studio.pipeline.track not there yet",
)
def test_track_clip_can_be_cancelled(panel, panel_ctx, qtbot):
    doc = panel_ctx.document
    doc.set_track("clip", None)
    panel.track_button.click()
    panel.cancel_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert "clip" not in doc.tracks
    assert panel_ctx.errors == []


def test_zoom_to_face_frames_the_tracked_face(panel, panel_ctx):
    track = panel_ctx.document.tracks["clip"]
    bx0, bx1, by0, by1 = face_box(track.points, (176, 144))
    assert bx1 - bx0 < 176 or by1 - by0 < 144  # the face is smaller than the frame
    (x0, x1), (y0, y1) = panel.original_view.view.viewRange()
    assert x0 <= bx0 and x1 >= bx1 and y0 <= by0 and y1 >= by1
    assert (x1 - x0) < 176 or (y1 - y0) < 144  # zoomed in
    np.testing.assert_allclose(  # the three views are linked
        panel.manipulated_view.view.viewRange(), panel.original_view.view.viewRange()
    )
    panel.zoom_check.setChecked(False)
    (x0, x1), (y0, y1) = panel.original_view.view.viewRange()
    assert x0 <= 0 and x1 >= 176 and y0 <= 0 and y1 >= 144


def test_the_manipulated_view_names_the_settings(panel, panel_ctx):
    doc = panel_ctx.document
    assert panel.manipulated_view.title.text == "Manipulated (α 1, β 1; video pixels)"
    doc.set_manipulation(shape_gain=2.0, transfer_target="B", transfer_mode="map")
    panel.render_now()
    assert panel.manipulated_view.title.text == "Manipulated (α 2, β 1, map onto B; model only)"


def test_track_clip_starts_from_the_labelled_first_frame(panel, panel_ctx, qtbot, monkeypatch):
    import studio.pipeline.track as pipeline_track
    from studio.errors import Cancelled

    seen = {}

    def fake_track_video(video_path, model, init_points=None, **kw):
        seen["init"] = init_points
        raise Cancelled()

    monkeypatch.setattr(pipeline_track, "track_video", fake_track_video)
    doc = panel_ctx.document
    first = doc.tracks["clip"].points[0]
    doc.set_landmarks("clip", 0, first)
    panel.track_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=10000)
    np.testing.assert_array_equal(seen["init"], first)
    assert doc.tracks["clip"].n_frames == N_FRAMES  # a cancelled job changes nothing


def test_playback_keeps_the_clip_rate_by_dropping_frames(panel, panel_ctx):
    """A tick that comes late (a slow render) shows the frame the clip's clock says is
    due, not the next one: the clip plays at 25 fps however slow the preview is."""
    doc = panel_ctx.document
    now = [100.0]
    panel.clock = lambda: now[0]
    doc.set_current_frame(2)
    panel.set_playing(True)
    assert panel._play_timer.isActive()
    now[0] += 0.039  # not yet the next frame's time
    panel._on_play_tick()
    assert doc.current_frame == 2
    now[0] += 0.002  # 41 ms: frame 3 is due
    panel._on_play_tick()
    assert doc.current_frame == 3 and panel._dropped == 0
    now[0] += 4 * 0.04  # the render of frame 3 took 160 ms: frame 7 is due
    panel._on_play_tick()
    assert doc.current_frame == 7 and panel._dropped == 3
    n = doc.clip("clip").n_frames
    now[0] += (n - 7 + 1) * 0.04 + 0.001  # past the end: it loops round
    panel._on_play_tick()
    assert doc.current_frame == 1
    panel._shown_times.extend([0.0, 0.1, 0.2, 0.3])  # 10 frames a second shown
    panel._update_fps_label()
    assert panel.fps_label.text().startswith("showing 10.0 fps, ")
    assert "dropped to keep time" in panel.fps_label.text()
    panel.set_playing(False)
