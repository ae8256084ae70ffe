"""Export panel: a stimulus and a stimulus set exported through the panel in the background
(files that decode, with the right frame count), the settings record shown, cancel, and the
window responsive meanwhile."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import av
import numpy as np
import pytest
from PySide6.QtCore import QTimer

from studio.io.video import VideoReader
from studio.qt.panels.export import ExportPanel, parse_gains
from studio.qt.panels.tracking import TrackingPanel
from tests.qt.preview_data import LOST_FRAME, N_FRAMES


@pytest.fixture
def panel(qtbot, panel_ctx):
    p = ExportPanel(panel_ctx)
    qtbot.addWidget(p)
    p.show()
    return p


def decoded_frames(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def test_export_writes_a_stimulus_that_decodes(qtbot, panel, panel_ctx, tmp_path):
    doc = panel_ctx.document
    doc.set_manipulation(shape_gain=2.0)
    assert "shape α 2" in panel.summary_label.text()
    out = tmp_path / "out" / "stim.mp4"
    panel.set_output_path(out)
    panel.renderer_combo.setCurrentIndex(panel.renderer_combo.findData("cpu"))
    opened = []
    panel.open_url = opened.append
    panel.export_button.click()
    assert panel.job is not None and not panel.export_button.isEnabled()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    assert panel_ctx.errors == []
    frames = decoded_frames(out)
    assert len(frames) == N_FRAMES and frames[0].shape == (144, 176, 3)
    record = json.loads(out.with_suffix(".json").read_text())
    assert json.loads(panel.record_view.toPlainText()) == record
    assert panel.record_view.isReadOnly()
    assert record["frame_count"] == N_FRAMES and record["failed_frames"] == [LOST_FRAME]
    assert record["settings"]["manipulation"]["shape_gain"] == 2.0
    assert record["model"]["sha256"]  # the model went in as its file
    panel.open_folder_button.click()
    assert [u.toLocalFile() for u in opened] == [str(out.parent)]
    assert panel.export_button.isEnabled() and not panel.cancel_button.isEnabled()


def test_the_export_is_what_the_preview_shows(qtbot, panel, panel_ctx, tmp_path):
    doc = panel_ctx.document
    doc.set_manipulation(shape_gain=3.0, appearance_gain=2.0)
    doc.set_current_frame(3)
    preview = TrackingPanel(panel_ctx)
    qtbot.addWidget(preview)
    preview.render_now()
    shown = preview.manipulated_view.image.astype(int)
    source = preview.original_view.image.astype(int)
    out = tmp_path / "stim.mp4"
    panel.set_output_path(out)
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    written = decoded_frames(out)[3].astype(int)
    pts = doc.tracks["clip"].points[3]
    (x0, y0), (x1, y1) = np.floor(pts.min(0)).astype(int), np.ceil(pts.max(0)).astype(int)
    face = np.s_[y0 : y1 + 1, x0 : x1 + 1]
    to_shown = np.abs(written[face] - shown[face]).mean()
    to_source = np.abs(written[face] - source[face]).mean()
    assert to_shown < 4.0  # the same frame, up to H.264 (about 2.6 on this small face)
    assert to_source > 1.5 * to_shown  # and that frame is manipulated
    # exactly: the parameters the export wrote are those the preview rendered
    rows = list(csv.reader(panel.last_result.params_path.open()))
    header, row = rows[0], rows[1 + 3]
    _, p, lam, q = preview.engine.manipulated_params(
        panel_ctx.model("A"),
        doc.tracks["clip"],
        3,
        preview.original_view.image,
        doc.manipulation,
        None,
        doc.current_clip.fps,
    )
    values = dict(zip(header, row))
    np.testing.assert_allclose([float(values[f"pose_{k}"]) for k in ("a", "b", "tx", "ty")], q)
    np.testing.assert_allclose([float(values[f"shape_{k}"]) for k in range(len(p))], p)
    # (the appearance is projected from float32 warps: equal to float32 precision)
    np.testing.assert_allclose(
        [float(values[f"appearance_{k}"]) for k in range(len(lam))], lam, atol=1e-4
    )
    # the lost frame is written unmodified
    lost = decoded_frames(out)[LOST_FRAME].astype(int)
    with VideoReader(doc.current_clip.path) as video:
        original = video.read(LOST_FRAME).astype(int)
    assert np.abs(lost - original).mean() < 1.5


def long_clip(ctx, data, directory: Path, n: int) -> None:
    """Add clip "long": the test clip's frames cycled to ``n`` frames, with its track."""
    from studio.document import Track
    from studio.io.video import VideoWriter

    path = directory / "long.mp4"
    with VideoWriter(path, 25, 176, 144, preset="ultrafast") as out:
        for i in range(n):
            out.write(data.frames[i % len(data.frames)])
    doc = ctx.document
    t = doc.tracks["clip"]
    idx = np.arange(n) % t.n_frames
    doc.add_clip(path, person="A", fps=25, n_frames=n, clip_id="long")
    doc.set_track(
        "long",
        Track(
            points=t.points[idx],
            success=np.ones(n, bool),
            residual=t.residual[idx],
            shape_params=t.shape_params[idx],
            appearance_params=t.appearance_params[idx],
            pose=t.pose[idx],
            model="A",
        ),
    )
    doc.set_current_clip("long")


def test_cancel_stops_the_export_and_the_window_stays_responsive(
    qtbot, panel, panel_ctx, preview_data, tmp_path
):
    long_clip(panel_ctx, preview_data, tmp_path, 200)
    panel.renderer_combo.setCurrentIndex(panel.renderer_combo.findData("cpu"))
    out = tmp_path / "cancelled.mp4"
    panel.set_output_path(out)
    ticks_while_running = []
    timer = QTimer()
    timer.setInterval(5)
    timer.timeout.connect(
        lambda: ticks_while_running.append(panel.job is not None and panel.job.is_running)
    )
    timer.start()
    panel.export_button.click()
    job = panel.job
    qtbot.waitUntil(lambda: panel.progress.value() > 0, timeout=30000)
    assert job.is_running
    panel.cancel_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=30000)
    timer.stop()
    assert job.cancelled and panel_ctx.errors == []
    assert sum(ticks_while_running) >= 3  # the event loop ran while the job did
    assert not out.exists() and not out.with_suffix(".json").exists()
    assert not list(tmp_path.glob("cancelled*"))  # no partial or temporary file left
    assert panel.export_button.isEnabled()


def test_export_set_through_the_panel(qtbot, panel, panel_ctx, tmp_path):
    panel.gains_edit.setText("0.5, 2")
    panel.set_target_checked("B", True)
    assert panel.checked_targets() == [None, "B"]
    assert panel.set_count_label.text() == "= 4 stimuli"
    panel.set_dir_edit.setText(str(tmp_path / "stimuli"))
    panel.set_path_edit.setText(str(tmp_path / "SET.json"))
    panel.workers_spin.setValue(1)
    panel.renderer_combo.setCurrentIndex(panel.renderer_combo.findData("cpu"))
    panel.set_export_button.click()
    assert panel.set_job is not None and panel.set_cancel_button.isEnabled()
    qtbot.waitUntil(lambda: panel.set_job is None, timeout=120000)
    assert panel_ctx.errors == []
    manifest = json.loads(Path(panel.last_result).read_text())
    conds = manifest["conditions"]
    assert [c["status"] for c in conds] == ["ok"] * 4
    assert panel.set_result_line.plain.startswith("Exported the set: 4 of 4 stimuli")
    assert panel.set_result_line.path == Path(panel.last_result)
    for c in conds:
        assert len(decoded_frames(Path(c["path"]))) == N_FRAMES
    by_factors = {(c["factors"]["shape_gain"], c["target"] is not None) for c in conds}
    assert by_factors == {(0.5, False), (2.0, False), (0.5, True), (2.0, True)}
    assert {Path(c["path"]).name for c in conds} == {
        "clip_none_g0.5.mp4",
        "clip_none_g2.mp4",
        "clip_B_g0.5.mp4",
        "clip_B_g2.mp4",
    }
    # the record of one of them is shown
    assert json.loads(panel.record_view.toPlainText())["format"] == "studio-export"


def test_set_result_counts_skipped_as_made_and_names_the_failed(panel, tmp_path):
    """The batch engine marks a stimulus already current as "skipped" and one that could not
    be made as "failed" (or "cancelled" / "not run"): the panel's line must count the first as
    made and name the others."""
    manifest = tmp_path / "set.manifest.json"
    conds = [
        {"status": "ok", "path": str(tmp_path / "a.mp4")},
        {"status": "skipped", "path": str(tmp_path / "b.mp4")},
        {"status": "failed", "path": str(tmp_path / "c.mp4"), "error": "c.mp4: disk full"},
        {"status": "not run", "path": str(tmp_path / "d.mp4")},
    ]
    manifest.write_text(json.dumps({"format": "studio-export-manifest", "conditions": conds}))
    panel._on_set_exported(manifest)
    line = panel.set_result_line.plain
    assert line.startswith("Exported the set: 2 of 4 stimuli, 2 failed"), line
    text = panel.record_label.text()
    assert "c.mp4: c.mp4: disk full" in text and "d.mp4: not run" in text


def test_a_set_file_saves_and_loads_back_into_the_form(panel, tmp_path):
    panel.gains_edit.setText("0, 1, 3")
    panel.gain_factor_combo.setCurrentText("shape only")
    panel.set_target_checked("B", True)
    panel.set_target_checked(None, False)
    path = panel.save_set(tmp_path / "my_set.json")
    d = json.loads(path.read_text())
    assert d["format"] == "studio-export-set"
    assert [c["shape_gain"] for c in d["conditions"]] == [0.0, 1.0, 3.0]
    assert all("appearance_gain" not in c for c in d["conditions"])
    assert Path(d["track"]).exists()
    panel.gains_edit.setText("9")
    panel.set_target_checked(None, True)
    panel.gain_factor_combo.setCurrentText("shape and appearance")
    panel.load_set(path)
    assert parse_gains(panel.gains_edit.text()) == [0.0, 1.0, 3.0]
    assert panel.gain_factor_combo.currentText() == "shape only"
    assert panel.checked_targets() == ["B"]


def test_without_a_track_there_is_nothing_to_export(panel, panel_ctx):
    assert panel.export_button.isEnabled()
    panel_ctx.document.set_track("clip", None)
    assert not panel.export_button.isEnabled() and not panel.set_export_button.isEnabled()
    assert "not tracked" in panel.source_label.text()


def test_parse_gains():
    assert parse_gains("0.5, 1;2  3") == [0.5, 1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="x"):
        parse_gains("1, x")


def test_preview_smoothing_and_delay_are_the_exports(qtbot, panel, panel_ctx, tmp_path):
    from studio.document import Smoothing

    doc = panel_ctx.document
    doc.set_manipulation(
        shape_gain=1.5, smoothing=Smoothing(min_cutoff=2.0, beta=0.1), delay_frames=2
    )
    out = tmp_path / "smooth.mp4"
    panel.set_output_path(out)
    panel.renderer_combo.setCurrentIndex(panel.renderer_combo.findData("cpu"))
    panel.export_button.click()
    qtbot.waitUntil(lambda: panel.job is None, timeout=60000)
    rows = list(csv.reader(panel.last_result.params_path.open()))
    header = rows[0]
    preview = TrackingPanel(panel_ctx)
    qtbot.addWidget(preview)
    track = doc.tracks["clip"]
    for i in (0, 3, LOST_FRAME + 1, N_FRAMES - 1):  # also just after the lost frame
        doc.set_current_frame(i)
        preview.render_now()
        _, p, lam, q = preview.engine.manipulated_params(
            panel_ctx.model("A"),
            track,
            i,
            preview.original_view.image,
            doc.manipulation,
            None,
            doc.current_clip.fps,
        )
        values = dict(zip(header, rows[1 + i]))
        np.testing.assert_allclose(
            [float(values[f"shape_{k}"]) for k in range(len(p))], p, atol=1e-6
        )
        np.testing.assert_allclose(
            [float(values[f"pose_{k}"]) for k in ("a", "b", "tx", "ty")], q, atol=1e-6
        )
        np.testing.assert_allclose(
            [float(values[f"appearance_{k}"]) for k in range(len(lam))], lam, atol=1e-4
        )
