"""Issue 8 point 5 in the window: the Tracking panel's preview shows the exported pixels.

The preview renders through the export's own per-frame renderer
(:class:`studio.pipeline.export.frame.FrameRenderer`) with the export form's settings, so a
decoded frame of the stimulus equals the preview's image up to the H.264 coding error, in
both render modes; a preview at a slightly wrong gain is told apart from it.
"""

from __future__ import annotations

import json

import av
import numpy as np
import pytest

from studio.qt.panels.export import ExportPanel
from studio.qt.panels.tracking import TrackingPanel

FRAMES = (2, 5, 8, 11)
GAIN = 1.6
WRONG_GAIN = 1.2


def decoded(path):
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


@pytest.mark.parametrize("mode", ["video", "model"])
def test_the_preview_shows_the_exported_pixels(qtbot, panel_ctx, tmp_path, mode):
    doc = panel_ctx.document
    export = ExportPanel(panel_ctx)
    qtbot.addWidget(export)
    preview = TrackingPanel(panel_ctx)
    qtbot.addWidget(preview)
    # the render mode chosen in the preview is the export's (one form state)
    preview.render_combo.setCurrentIndex(preview.render_combo.findData(mode))
    assert export.render_combo.currentData() == mode
    export.renderer_combo.setCurrentIndex(export.renderer_combo.findData("cpu"))
    doc.set_manipulation(shape_gain=GAIN, appearance_gain=GAIN)

    def shown(frames):
        out = {}
        for i in frames:
            doc.set_current_frame(i)
            preview.render_now()
            out[i] = preview.manipulated_view.image.astype(int)
        return out

    right = shown(FRAMES)
    source = {}
    for i in FRAMES:
        doc.set_current_frame(i)
        preview.render_now()
        source[i] = preview.original_view.image.astype(int)
    out = tmp_path / f"stim-{mode}.mp4"
    export.set_output_path(out)
    export.export_button.click()
    qtbot.waitUntil(lambda: export.job is None, timeout=120000)
    assert panel_ctx.errors == []
    assert export.last_result.renderer == "cpu"
    written = decoded(out)
    # the coding error itself: the preview's frames through the export's encoder settings
    from studio.io.video import VideoWriter

    coded_path = tmp_path / "preview-coded.mp4"
    h, w = right[FRAMES[0]].shape[:2]
    rec = json.loads(export.last_result.record_path.read_text())
    crf, preset = rec["settings"]["crf"], rec["settings"]["preset"]
    with VideoWriter(coded_path, 25.0, w, h, crf=crf, preset=preset) as vw:
        for i in FRAMES:
            vw.write(right[i].astype(np.uint8))
    coded = dict(zip(FRAMES, decoded(coded_path)))
    doc.set_manipulation(shape_gain=WRONG_GAIN, appearance_gain=WRONG_GAIN)
    wrong = shown(FRAMES)
    margins = []
    for i in FRAMES:
        pts = doc.tracks["clip"].points[i]
        (x0, y0), (x1, y1) = np.floor(pts.min(0)).astype(int), np.ceil(pts.max(0)).astype(int)
        face = np.s_[y0 : y1 + 1, x0 : x1 + 1]
        wr = written[i].astype(int)[face]
        to_preview = np.abs(wr - right[i][face]).mean()
        coding = np.abs(coded[i].astype(int)[face] - right[i][face]).mean()
        to_wrong = np.abs(wr - wrong[i][face]).mean()
        to_source = np.abs(wr - source[i][face]).mean()
        # the same pixels up to H.264: no further from the preview than the preview's own
        # frame coded with the same settings (a little slack: other neighbouring frames)
        assert to_preview <= 1.25 * coding + 0.25, (mode, i, to_preview, coding)
        # ... and nearer to it than to a preview at a wrong gain, or to the source
        assert to_wrong > 1.1 * to_preview, (mode, i, to_preview, to_wrong)
        assert to_source > 1.1 * to_preview, (mode, i, to_preview, to_source)
        margins.append(to_wrong - to_preview)
    assert np.mean(margins) > 1.0  # gain 1.2 instead of 1.6 is seen, above the coding error


def test_a_failing_opengl_leaves_the_preview_on_the_cpu(qtbot, panel_ctx, monkeypatch):
    """A GL failure (a shader that does not compile, seen in the HD trial) is no error
    dialog: the preview draws with the CPU and says so."""
    import studio.pipeline.export.frame as frame_mod

    real = frame_mod.FrameRenderer

    def fake(*a, renderer="gl", **k):
        if renderer == "gl":
            raise RuntimeError("GLSL Compiler failed")
        return real(*a, renderer=renderer, **k)

    monkeypatch.setattr(frame_mod, "FrameRenderer", fake)
    doc = panel_ctx.document
    doc.set_manipulation(shape_gain=1.5)
    preview = TrackingPanel(panel_ctx)
    qtbot.addWidget(preview)
    preview.render_now()
    assert panel_ctx.errors == []
    assert preview.manipulated_view.image is not None
    assert not preview.manipulated_view.message.isVisible()
    assert {s.fr.renderer_name for s in preview.engine._streams.values()} == {"cpu"}
    assert any("GLSL Compiler failed" in n for n in preview.engine.notes)
