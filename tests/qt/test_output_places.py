"""Where new models and stimuli go: beside the project; for an untitled session beside the
video unless that folder is read-only (even for root, who could write there), else the
per-user data folder. The stimulus's default name follows the settings."""

from __future__ import annotations

import os

from studio.document import Document
from studio.qt.panels.model import default_models_dir, default_output_dir, writable_dir
from tests.qt.preview_data import setup_document


def test_read_only_folders_are_left_alone(tmp_path, monkeypatch):
    data = tmp_path / "shared" / "videos"
    data.mkdir(parents=True)
    (data / "a.mp4").write_bytes(b"")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    doc = Document()
    doc.add_clip(data / "a.mp4", "a", 25, 10)
    assert writable_dir(data / "models")  # (not there yet: its parent decides)
    assert default_models_dir(doc) == data / "models"
    os.chmod(data, 0o555)
    try:
        assert not writable_dir(data / "models") and not writable_dir(data)
        assert default_models_dir(doc) == tmp_path / "xdg" / "stimulus-studio" / "models"
        assert default_output_dir(doc, "stimuli").parent == tmp_path / "xdg" / "stimulus-studio"
    finally:
        os.chmod(data, 0o755)
    doc._set_path(tmp_path / "proj" / "p.studio.json")  # a saved session: beside it
    assert default_output_dir(doc, "stimuli") == tmp_path / "proj" / "stimuli"


def test_the_stimulus_name_follows_the_settings(window, preview_data):
    doc = window.document
    setup_document(doc, preview_data)
    export = window.panels["Export"]
    assert export.out_edit.text().endswith("clip_rerendered.mp4")
    doc.set_manipulation(shape_gain=1.5, pose_gain=0.0)
    assert export.out_edit.text().endswith("clip_shape1.5_pose0.mp4")
    doc.set_manipulation(transfer_target="B", transfer_mode="map")
    assert export.out_edit.text().endswith("clip_shape1.5_pose0_map-B.mp4")
    export.out_edit.setText("/elsewhere/mine.mp4")
    export.out_edit.textEdited.emit("/elsewhere/mine.mp4")  # the user typed a name: kept
    doc.set_manipulation(shape_gain=2.0)
    assert export.out_edit.text() == "/elsewhere/mine.mp4"
