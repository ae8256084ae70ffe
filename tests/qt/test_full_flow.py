"""The whole flow through the window's widgets (issue 4's acceptance): import a video, label
three frames (one by a suggestion), build, track, set a gain, export; the stimulus exists
and decodes, and its settings record holds the gain and the session's model.

The clip is the generated talking astronaut (tests/qt/demo_stub.py) with its exact
landmarks, so the clicks land where the points are."""

from __future__ import annotations

import hashlib
import json

import av
import numpy as np
from PySide6.QtCore import QPointF, Qt
from PySide6.QtTest import QTest


def screen_pos(canvas, xy):
    """Viewport pixel of image position ``xy``."""
    return canvas.mapFromScene(canvas.view.mapViewToScene(QPointF(*xy)))


def click_points(panel, points) -> None:
    """Place every point by clicking the canvas, in the order the panel asks for them."""
    canvas = panel.canvas
    for _ in range(len(points)):
        k = panel.next_point()
        QTest.mouseClick(
            canvas.viewport(), Qt.MouseButton.LeftButton, pos=screen_pos(canvas, points[k])
        )


def test_import_label_build_track_gain_export(window, qtbot, demo_clip_path, demo_clip, tmp_path):
    doc = window.document
    jobs = window.ctx.jobs
    # 1 import (what File > Import Video... calls with the chosen file)
    cid = window.import_video(demo_clip_path, person="astronaut")
    assert window.welcome.isHidden() and doc.clip(cid).n_frames == 40
    lab = window.panels["Labelling"]
    window.docks["Labelling"].raise_()
    assert jobs.wait_all(30)
    assert window.save_to(tmp_path / "flow.studio.json")  # the model goes beside it

    # 2 suggest three frames; go to each with N and label it
    job = lab.suggest_frames(3, face_only=False)
    assert jobs.wait_all(60) and job.error is None
    suggested = lab.suggested()
    assert len(suggested) == 3 and doc.suggested_frames(cid) == tuple(suggested)
    assert doc.current_frame == suggested[0]  # the suggestion went to the first
    lab.canvas.setFocus()
    for f in suggested[:2]:  # two by clicking the 68 points
        assert doc.current_frame == f
        click_points(lab, demo_clip.points[f])
        assert np.allclose(doc.get_landmarks(cid, f), demo_clip.points[f], atol=1.0)
        QTest.keyClick(lab.canvas, Qt.Key.Key_N)  # the next suggested frame to label
    third = suggested[2]
    assert doc.current_frame == third
    if lab.auto_all_btn.isEnabled():  # the predictor is installed: its suggestion
        QTest.mouseClick(lab.auto_all_btn, Qt.MouseButton.LeftButton)
        assert jobs.wait_all(60)
        undo = "Auto-landmark 1 suggested frame"
    else:  # else the nearest labelled frame's points, dragged later if need be
        QTest.keyClick(lab.canvas, Qt.Key.Key_C)
        undo = f"Copy landmarks from frame {lab.suggested()[1]}"
    assert doc.undo_stack.undo_text.startswith(undo.split(" from")[0])
    assert doc.is_complete(cid, third) and lab.to_label() == []
    assert "Build model" in lab.count_label.text()

    # 3 build
    model_panel = window.panels["Model"]
    window.docks["Model"].raise_()
    assert model_panel.build_btn.isEnabled()
    QTest.mouseClick(model_panel.build_btn, Qt.MouseButton.LeftButton)
    assert jobs.wait_all(120) and window.errors == []
    model_file = doc.models[doc.current_model].path
    assert model_file.is_file() and model_file.parent == tmp_path / "models"
    # the build's result stays in the Model panel, with a link to the file
    assert model_panel.result_line.isVisible() and model_panel.result_line.path == model_file

    # 4 track
    tracking = window.panels["Tracking"]
    window.docks["Tracking"].raise_()
    QTest.mouseClick(tracking.track_button, Qt.MouseButton.LeftButton)
    assert jobs.wait_all(120) and window.errors == []
    track = doc.tracks[cid]
    assert track.n_frames == 40 and track.success.sum() >= 36
    assert tracking.result_line.isVisible()
    assert tracking.result_line.plain.startswith(f"Tracked {cid} with ")

    # 5 a gain, typed into the Parameters panel's spin box
    params = window.panels["Parameters"]
    window.docks["Parameters"].raise_()
    spin = params.shape_gain.spin
    spin.setFocus()
    spin.selectAll()
    QTest.keyClicks(spin, "1.5")
    QTest.keyClick(spin, Qt.Key.Key_Return)
    assert doc.manipulation.shape_gain == 1.5

    # 6 export (the CPU renderer: the test does not depend on an OpenGL driver)
    export = window.panels["Export"]
    window.docks["Export"].raise_()
    assert export.out_edit.text().endswith(f"{cid}_shape1.5.mp4")  # named after the gain
    out = tmp_path / "stimuli" / "astronaut-exaggerated.mp4"
    export.set_output_path(out)
    export.renderer_combo.setCurrentIndex(export.renderer_combo.findData("cpu"))
    QTest.mouseClick(export.export_button, Qt.MouseButton.LeftButton)
    assert jobs.wait_all(180) and window.errors == []
    with av.open(str(out)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 40 and frames[0].shape == (384, 384, 3)
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["settings"]["manipulation"]["shape_gain"] == 1.5
    # made from this session's model and video, with every frame tracked
    assert record["model"]["sha256"] == hashlib.sha256(model_file.read_bytes()).hexdigest()
    assert record["frame_count"] == 40
