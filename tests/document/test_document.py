"""The document: its state, its events (only on a real change), its view state."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studio.core.template import delaunay_template
from studio.document import (
    Clip,
    Document,
    Manipulation,
    Ramp,
    Smoothing,
    Track,
    register_model_loader,
)
from studio.errors import TemplateError

from .conftest import MEAN, make_track, populate


def test_a_new_document_is_clean_and_empty(doc):
    assert not doc.dirty and doc.path is None
    assert doc.clips == () and doc.people == () and dict(doc.models) == {}
    assert doc.manipulation == Manipulation()
    assert doc.current_clip_id is None and doc.current_frame == 0 and doc.selection == ()
    assert not doc.undo_stack.can_undo


def test_clips_people_and_ids(doc, rec, tmp_path):
    a = doc.add_clip(tmp_path / "alice happy.mp4", "alice", 25, 100)
    a2 = doc.add_clip(tmp_path / "alice happy.mp4", "alice", 25, 100)
    doc.add_clip(tmp_path / "bob.mp4", "bob", 30, 50, clip_id="b1")
    doc.add_model("carol", tmp_path / "carol.json", "carol")
    assert (a.id, a2.id) == ("alice_happy", "alice_happy-2")
    assert doc.clip_ids == ("alice_happy", "alice_happy-2", "b1")
    assert doc.people == ("alice", "bob", "carol")
    assert doc.clips_of("alice") == (a, a2)
    assert doc.clip("b1").path == tmp_path / "bob.mp4"
    assert rec.of("clips_changed")[0] == {"clip_id": "alice_happy", "action": "added"}
    assert rec.of("models_changed") == [{"name": "carol", "action": "added"}]
    assert rec.of("dirty_changed") == [{"dirty": True}]  # once, on the first change
    with pytest.raises(ValueError, match="already a clip"):
        doc.add_clip(tmp_path / "x.mp4", clip_id="b1")
    with pytest.raises(KeyError, match="no clip 'zz'"):
        doc.clip("zz")
    with pytest.raises(ValueError, match="fps"):
        Clip("c", tmp_path, "p", fps=0)
    with pytest.raises(ValueError, match="clip id"):
        Clip("a/b", tmp_path)
    doc.update_clip("b1", person="robert")
    assert doc.clip("b1").person == "robert"
    assert rec.of("clips_changed")[-1] == {"clip_id": "b1", "action": "changed"}


def test_landmarks_partial_frames_and_readonly(doc, rec, tmp_path):
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    rec.clear()
    doc.add_labelled_frame(c.id, 4)
    pts = doc.get_landmarks(c.id, 4)
    assert pts.shape == (7, 2) and np.all(np.isnan(pts))
    assert rec.names() == ["landmarks_changed", "labelled_frames_changed", "history_changed"]
    assert rec.of("landmarks_changed") == [{"clip_id": c.id, "frame_index": 4}]
    doc.set_point(c.id, 4, 3, (10.0, 20.0))
    pts = doc.landmarks[c.id][4]
    assert np.array_equal(pts[3], [10.0, 20.0]) and np.isnan(pts[0]).all()
    assert not doc.is_complete(c.id, 4)
    doc.set_landmarks(c.id, 4, MEAN)
    assert doc.is_complete(c.id, 4) and doc.labelled_frames(c.id) == (4,)
    with pytest.raises(ValueError, match="read-only"):
        doc.landmarks[c.id][4][0, 0] = 1.0
    with pytest.raises(TypeError):
        doc.landmarks[c.id][5] = MEAN  # the mapping is read-only too
    with pytest.raises(TemplateError, match=r"needs \(7, 2\)"):
        doc.set_landmarks(c.id, 5, MEAN[:6])
    with pytest.raises(TemplateError, match="inf"):
        doc.set_landmarks(c.id, 5, np.full((7, 2), np.inf))
    with pytest.raises(IndexError, match="out of range"):
        doc.set_landmarks(c.id, 10, MEAN)
    with pytest.raises(IndexError, match="point 7"):
        doc.set_point(c.id, 4, 7, (1, 1))
    assert doc.labelled_frames(c.id) == (4,)  # failed edits changed nothing


def test_events_fire_only_on_a_real_change(doc, rec, tmp_path):
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.set_landmarks(c.id, 2, MEAN)
    doc.set_manipulation(shape_gain=2.0)
    doc.set_selection([3, 1])
    doc.set_current(c.id, 5)
    n_steps = len(doc.undo_stack)
    rec.clear()
    doc.set_landmarks(c.id, 2, MEAN.copy())  # equal values
    doc.move_point(c.id, 2, 0, MEAN[0])
    doc.set_manipulation(shape_gain=2.0)
    doc.set_mode_offset("shape", 0, 0.0)  # pads with the neutral 0: equal
    doc.set_selection((1, 3, 3))
    doc.set_current(c.id, 5)
    doc.set_track(c.id, None)
    assert [n for n in rec.names() if n != "history_changed"] == []
    assert len(doc.undo_stack) == n_steps  # nothing recorded either
    assert doc.selection == (1, 3)


def test_manipulation_events_name_each_changed_field(doc, rec):
    doc.set_manipulation(shape_gain=1.5, appearance_gain=0.5, limit_sd=3.0)
    assert rec.of("manipulation_changed") == [{"field": "shape_gain"}, {"field": "appearance_gain"}]
    rec.clear()
    doc.set_mode_offset("appearance", 2, 1.0)
    assert rec.of("manipulation_changed") == [{"field": "appearance_mode_offsets"}]
    assert np.array_equal(doc.manipulation.appearance_mode_offsets, [0.0, 0.0, 1.0])


def test_manipulation_values_and_helpers():
    m = Manipulation(smoothing=(1.0, 0.1), ramp={"from_gain": 0, "to_gain": 2, "duration_s": 3})
    assert m.smoothing == Smoothing(1.0, 0.1) and m.ramp == Ramp(0.0, 2.0, 3.0)
    m = m.with_mode_value("shape", "gains", 2, 0.5)
    assert np.array_equal(m.shape_mode_gains, [1.0, 1.0, 0.5])
    assert np.array_equal(m.mode_gains("shape", 5), [1, 1, 0.5, 1, 1])
    assert np.array_equal(m.mode_gains("shape", 2), [1, 1])
    assert np.array_equal(m.mode_offsets("appearance", 3), [0, 0, 0])
    assert Manipulation.from_dict(m.to_dict()) == m
    assert m.changed_fields(Manipulation()) == ["shape_mode_gains", "smoothing", "ramp"]
    for bad in (
        {"transfer_mode": "swap"},
        {"limit_sd": 0},
        {"shape_gain": float("nan")},
        {"delay_frames": -1},
        {"delay_frames": 1.5},
        {"smoothing": (0.0, 1.0)},
        {"ramp": (0, 1, -1)},
        {"joint_limit": "yes"},
        {"shape_mode_offsets": [[1.0]]},
    ):
        with pytest.raises(ValueError):
            Manipulation(**bad)
    with pytest.raises(ValueError, match="no manipulation setting"):
        m.replace(alpha=1.0)
    with pytest.raises(ValueError):
        m.mode_gains("pose", 3)


def test_view_state_is_not_undoable_and_not_dirty(doc, rec, tmp_path):
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.add_model("m", tmp_path / "m.json")
    doc.undo_stack.set_clean()
    rec.clear()
    doc.set_current(c.id, 42)  # clamped to the clip
    doc.set_current_model("m")
    doc.set_selection([0, 6])
    assert doc.current_frame == 9 and doc.current_clip == c and doc.current_model == "m"
    assert rec.of("current_clip_changed") == [{"clip_id": c.id}]
    assert rec.of("current_frame_changed") == [{"clip_id": c.id, "frame_index": 9}]
    assert rec.of("selection_changed") == [{"selection": (0, 6)}]
    assert not doc.dirty and len(doc.undo_stack) == 2
    with pytest.raises(IndexError):
        doc.set_selection([7])
    with pytest.raises(KeyError):
        doc.set_current_model("nope")
    doc.remove_clip(c.id)  # the current clip goes: nothing is current
    assert doc.current_clip_id is None


def test_tracks(doc, rec, tmp_path):
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    t = make_track(10, 7)
    doc.set_track(c.id, t)
    assert doc.tracks[c.id] is t and rec.of("tracks_changed") == [{"clip_id": c.id}]
    with pytest.raises(ValueError, match="read-only"):
        t.points[0, 0, 0] = 0
    with pytest.raises(TemplateError, match="track has 5 points"):
        doc.set_track(c.id, make_track(10, 5))
    with pytest.raises(ValueError, match="residual has 9 frames"):
        type(t)(t.points, t.success, t.residual[:9], t.shape_params, t.appearance_params, t.pose)
    assert make_track(10, 7) == t and make_track(10, 7, seed=2) != t


def test_model_loading_goes_through_the_registered_loader(doc, rec, tmp_path):
    doc.add_model("m", tmp_path / "m.json", "p")
    with pytest.raises(RuntimeError, match="no model loader"):
        doc.load_model("m")
    calls = []
    register_model_loader(lambda path: calls.append(path) or {"model at": path})
    try:
        doc.undo_stack.set_clean()
        rec.clear()
        obj = doc.load_model("m")
        assert obj == {"model at": tmp_path / "m.json"} and doc.models["m"].loaded is obj
        assert doc.load_model("m") is obj and len(calls) == 1  # cached
        assert rec.of("model_loaded") == [{"name": "m"}] and not doc.dirty
    finally:
        register_model_loader(None)
    own = Document(doc.template, model_loader=lambda p: "own")
    own.add_model("m", tmp_path / "m.json")
    assert own.load_model("m") == "own"


def test_template_changes_are_refused_while_landmarks_disagree(doc, tmp_path):
    eight = delaunay_template(np.vstack([MEAN, [[50.0, 120.0]]]), name="eight")
    same_size = delaunay_template(MEAN + 1, name="seven-b")
    doc.set_template(eight)  # nothing labelled yet: fine
    assert doc.n_points == 8
    doc.undo()
    assert doc.template.name == "seven"
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.set_landmarks(c.id, 0, MEAN)
    with pytest.raises(TemplateError, match="remove them first"):
        doc.set_template(eight)
    doc.set_template(same_size)
    assert doc.template is same_size


def test_missing_files_and_repr(tmp_path, doc):
    (tmp_path / "here.mp4").write_bytes(b"")
    doc.add_clip(tmp_path / "here.mp4")
    doc.add_clip(tmp_path / "gone.mp4")
    assert doc.missing_files() == [tmp_path / "gone.mp4"]
    assert "2 clips" in repr(doc) and "dirty" in repr(doc)


def test_populate_builds_the_session_other_tests_use(doc, tmp_path):
    populate(doc, Path(tmp_path))
    assert doc.people == ("alice", "bob")
    assert doc.labelled_frames("alice_happy") == (0, 7)
    assert doc.manipulation.transfer_mode == "map"
    assert np.array_equal(doc.manipulation.shape_mode_offsets, [0, 0, -1.25])


def test_a_lost_frame_never_looks_like_a_fit():
    n, k = 4, 3
    pts = np.arange(n * k * 2, dtype=float).reshape(n, k, 2)
    pts[3, 1] = np.nan  # "success" with a missing point: lost
    t = Track(
        points=pts,
        success=[True, False, True, True],
        residual=[0.1, 0.9, 0.2, 0.3],
        shape_params=np.ones((n, 2)),
        appearance_params=np.ones((n, 5)),
        pose=np.zeros((n, 4)),  # zeros: a valid similarity, which a lost frame must not show
        model="m",
    )
    assert t.lost.tolist() == [False, True, False, True] and t.success.tolist() == [1, 0, 1, 0]
    for a in (t.shape_params, t.appearance_params, t.pose):
        assert np.isnan(a[[1, 3]]).all() and np.isfinite(a[[0, 2]]).all()
        assert not a.flags.writeable
    assert np.array_equal(t.points[1], pts[1])  # the rejected fit's points stay, for display
    assert np.array_equal(t.residual, [0.1, 0.9, 0.2, 0.3])
    assert Track(**{n: getattr(t, n) for n in Track.ARRAYS}, model="m") == t
    empty = Track(pts[:0], [], [], np.zeros((0, 2)), np.zeros((0, 0)), np.zeros((0, 4)))
    assert empty.n_frames == 0 and empty.lost.shape == (0,)
