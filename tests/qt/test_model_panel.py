"""The model panel: building a model through the panel, and the panel bound both ways."""

from __future__ import annotations

import numpy as np
import pytest

FRAMES = (0, 8, 16, 24, 32)


@pytest.fixture
def model_panel(window, demo_clip_path, demo_clip):
    cid = window.import_video(demo_clip_path, person="astronaut")
    window.document.import_landmarks(cid, {f: demo_clip.points[f] for f in FRAMES})
    return window.panels["Model"], cid


def test_building_from_labelled_frames_adds_a_model(window, model_panel, tmp_path):
    from studio.io.model_file import load_model

    panel, cid = model_panel
    doc = window.document
    assert panel.person_box.currentData() == "astronaut"
    assert "5 completely labelled frames in 1 clip" in panel.training_label.text()
    assert panel.build_btn.isEnabled()
    doc.set_landmarks(
        cid, 3, np.where(np.arange(68)[:, None] < 60, demo_clip_pts(doc, cid), np.nan)
    )
    assert "5 completely" in panel.training_label.text()  # a partial frame does not count
    panel.shape_var.setValue(99.0)
    panel.base_size.setValue(96)
    panel.segmented.setChecked(True)
    panel.seg_spins["mouth"].setValue(90.0)
    s = panel.settings()
    assert s["shape_variance"] == pytest.approx(0.99) and s["base_size"] == 96.0
    assert s["segmented"] and s["segment_variance"]["mouth"] == pytest.approx(0.9)
    job = panel.build()
    assert job is not None and not panel.build_btn.isEnabled()
    assert window.ctx.jobs.wait_all(120)
    assert window.errors == []
    assert list(doc.models) == ["astronaut"] and doc.current_model == "astronaut"
    ref = doc.models["astronaut"]
    assert ref.path.exists() and ref.path.name == "astronaut.model.npz"
    assert ref.path.parent == doc.clip(cid).path.parent / "models"  # untitled session
    m = load_model(ref.path)
    assert m.meta["n_training"] == 5 and m.meta["settings"]["base_size"] == 96.0
    assert [s.name for s in m.appearance.segments] == list(doc.template.segment_names)
    assert doc.undo_stack.undo_text.startswith("Add model")
    # the panel shows it
    assert panel.model_box.currentData() == "astronaut"
    assert panel.mode_box.count() == 1 + m.n_shape_modes + m.n_appearance_modes
    assert not panel.view.pixmap().isNull()
    assert panel.comp_box.count() == 1 + len(m.appearance.segments)
    assert "shape" in panel.table.text() and "mouth" in panel.table.text()
    assert panel.build_btn.isEnabled() and not panel.progress.isVisible()


def demo_clip_pts(doc, cid):
    return np.asarray(doc.get_landmarks(cid, 0))


def test_model_list_follows_the_document_and_drives_it(window, model_panel, stub_demo_dir):
    panel, cid = model_panel
    doc = window.document
    assert panel.model_box.currentData() is None and "No model yet" in panel.summary.text()
    path = stub_demo_dir / "astronaut.model.npz"
    doc.add_model("first", path, person="astronaut")
    doc.add_model("second", path, person="astronaut")
    items = [panel.model_box.itemData(i) for i in range(panel.model_box.count())]
    assert items == [None, "first", "second"] and panel.model_box.currentData() is None
    doc.set_current_model("second")
    assert panel.model_box.currentData() == "second"
    assert "second" in panel.summary.text() and not panel.view.pixmap().isNull()
    panel.model_box.setCurrentIndex(panel.model_box.findData("first"))
    assert doc.current_model == "first"
    panel.mode_box.setCurrentIndex(2)  # shape mode 2
    panel._step = 12  # a quarter cycle: +3 sd
    assert panel.sweep_value() == pytest.approx(3.0)
    panel._render_step()
    assert "+3.0 sd" in panel.sd_label.text()
    panel.remove_current()
    assert list(doc.models) == ["second"] and doc.current_model is None
    assert panel.model_box.currentData() is None
    doc.undo()
    assert list(doc.models) == ["first", "second"]
    name = panel.add_model_file(path)
    assert name == "astronaut" and doc.current_model == "astronaut"


def test_cancelling_a_build_adds_nothing(window, model_panel):
    panel, cid = model_panel
    job = panel.build()
    job.cancel()
    assert window.ctx.jobs.wait_all(120)
    assert window.document.models == {} and window.errors == []
    assert panel.build_btn.isEnabled()


def test_render_instance_centres_the_mean_face(stub_demo_dir):
    from studio.io.model_file import load_model
    from studio.qt.panels.model import BACKGROUND, mode_list, render_instance

    m = load_model(stub_demo_dir / "astronaut.model.npz")
    img = render_instance(m, size=200)
    face = np.any(img != BACKGROUND, axis=2)
    ys, xs = np.nonzero(face)
    assert abs((xs.min() + xs.max()) / 2 - 99.5) < 3 and abs((ys.min() + ys.max()) / 2 - 99.5) < 3
    assert 0.6 * 200 < max(np.ptp(xs), np.ptp(ys)) < 0.85 * 200
    modes = mode_list(m)
    assert len(modes) == m.n_shape_modes + m.n_appearance_modes
    assert sum(f for _, k, _, f in modes if k == "shape") == pytest.approx(
        m.shape.pca.retained, rel=1e-9
    )
