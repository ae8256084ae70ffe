"""Commands: undo/redo of each, merging (drags, slider sweeps, strokes), clean state."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from studio.core.template import delaunay_template
from studio.document import Document, commands
from studio.document.events import values_equal

from .conftest import MEAN, make_track, populate, session_state


def check_undo_redo(doc: Document, action: Callable[[], object]) -> None:
    """``action`` is one undo step: undo restores the state before, redo the state after.
    Leaves the document as before (undone)."""
    before = session_state(doc)
    n = doc.undo_stack.index
    action()
    after = session_state(doc)
    assert not values_equal(before, after), "the action changed nothing"
    assert doc.undo_stack.index == n + 1
    doc.undo()
    assert values_equal(session_state(doc), before)
    doc.redo()
    assert values_equal(session_state(doc), after)
    doc.undo()
    doc.redo()
    assert values_equal(session_state(doc), after)
    doc.undo()
    assert values_equal(session_state(doc), before)


@pytest.fixture
def session(doc, tmp_path):
    return populate(doc, tmp_path)


def test_every_command_undoes_and_redoes(session, tmp_path):
    doc = session
    a, b = doc.clip_ids
    part = doc.get_landmarks(a, 7)
    eight = delaunay_template(MEAN + 3, name="seven-c")
    actions = {
        "SetLandmarks frame": lambda: doc.set_landmarks(a, 0, MEAN * 1.1),
        "SetLandmarks new frame": lambda: doc.set_landmarks(a, 5, MEAN),
        "SetLandmarks point": lambda: doc.set_point(a, 7, 2, (1.0, 2.0)),
        "SetLandmarks unplace": lambda: doc.set_point(a, 0, 2, (np.nan, np.nan)),
        "MovePoint": lambda: doc.move_point(a, 0, 3, (5.0, 6.0)),
        "MovePoint many": lambda: doc.move_points(a, 0, [1, 2], [[1, 1], [2, 2]]),
        "AddLabelledFrame": lambda: doc.add_labelled_frame(b, 0),
        "AddLabelledFrame points": lambda: doc.add_labelled_frame(b, 1, MEAN),
        "RemoveLabelledFrame": lambda: doc.remove_labelled_frame(a, 7),
        "AddClip": lambda: doc.add_clip(tmp_path / "c.mp4", "carol", 25, 5),
        "RemoveClip": lambda: doc.remove_clip(a),
        "UpdateClip": lambda: doc.update_clip(b, fps=50.0, person="robert"),
        "SetManipulation": lambda: doc.set_manipulation(shape_gain=0.5),
        "SetManipulation many": lambda: doc.set_manipulation(pose_gain=1, smoothing=None),
        "SetManipulation mode": lambda: doc.set_mode_gain("shape", 0, 2.0),
        "reset_manipulation": doc.reset_manipulation,
        "SetTrack": lambda: doc.set_track(b, make_track(8, 7, seed=5)),
        "SetTrack replace": lambda: doc.set_track(a, make_track(10, 7, seed=6)),
        "SetTrack remove": lambda: doc.set_track(a, None),
        "AddModel": lambda: doc.add_model("carol", tmp_path / "c.json", "carol"),
        "AddModel replace": lambda: doc.add_model("bob-aam", tmp_path / "b2.json", replace=True),
        "RemoveModel": lambda: doc.remove_model("alice-aam"),
        "ImportLandmarks": lambda: doc.import_landmarks(b, {0: MEAN, 3: MEAN + 4, 5: part}),
        "SetTemplate": lambda: doc.set_template(eight),
    }
    for name, action in actions.items():
        try:
            check_undo_redo(doc, action)
        except AssertionError as e:
            raise AssertionError(f"{name}: {e}") from None


def test_remove_clip_brings_back_frames_track_and_position(session):
    doc = session
    a, b = doc.clip_ids
    frames = dict(doc.landmarks[a])
    track = doc.tracks[a]
    doc.remove_clip(a)
    assert doc.clip_ids == (b,) and a not in doc.landmarks and a not in doc.tracks
    doc.undo()
    assert doc.clip_ids == (a, b) and doc.tracks[a] is track
    assert values_equal(dict(doc.landmarks[a]), frames)


def test_import_landmarks_is_one_step_and_can_keep_existing(session):
    doc = session
    a = doc.clip_ids[0]
    old0 = doc.get_landmarks(a, 0)
    doc.import_landmarks(a, {f: MEAN + f for f in range(10)}, replace=False)
    assert doc.undo_stack.undo_text == "Import landmarks (10 frames)"
    assert doc.get_landmarks(a, 0) is old0  # kept
    assert np.array_equal(doc.get_landmarks(a, 4), MEAN + 4)
    doc.undo()
    assert doc.labelled_frames(a) == (0, 7)


def test_a_failed_command_records_nothing(session):
    doc = session
    a = doc.clip_ids[0]
    n, state = len(doc.undo_stack), session_state(doc)
    with pytest.raises(ValueError, match="not labelled"):
        doc.move_point(a, 3, 0, (1, 1))
    with pytest.raises(ValueError, match="already labelled"):
        doc.add_labelled_frame(a, 0)
    with pytest.raises(KeyError):
        doc.remove_model("nope")
    with pytest.raises(ValueError, match="already a model"):
        doc.add_model("bob-aam", "x.json")
    with pytest.raises(ValueError, match="beyond"):
        doc.update_clip(a, n_frames=5)  # frame 7 is labelled
    with pytest.raises(IndexError):
        doc.import_landmarks(a, {2: MEAN, 99: MEAN})  # checked before anything changes
    assert len(doc.undo_stack) == n and values_equal(session_state(doc), state)


def test_a_drag_of_50_moves_is_one_undo_step_even_with_pauses(session, clock, rec):
    doc = session
    a = doc.clip_ids[0]
    start = doc.get_landmarks(a, 0)
    n = len(doc.undo_stack)
    rec.clear()
    doc.begin_stroke("Drag point 3")
    path = [MEAN[3] + (0.5 * k, -0.25 * k) for k in range(1, 51)]
    for k, xy in enumerate(path):
        clock.advance(5.0 if k % 10 == 0 else 0.02)  # the user stops now and then
        doc.move_point(a, 0, 3, xy)
    doc.end_stroke()
    assert len(doc.undo_stack) == n + 1 and doc.undo_stack.undo_text == "Drag point 3"
    assert len(rec.of("landmarks_changed")) == 50  # every move redraws
    assert np.array_equal(doc.get_landmarks(a, 0)[3], path[-1])
    doc.undo()
    assert np.array_equal(doc.get_landmarks(a, 0), start)
    doc.redo()
    assert np.array_equal(doc.get_landmarks(a, 0)[3], path[-1])
    # the stroke merged into one command, not a list of 50
    top = doc.undo_stack.commands[-1]
    assert isinstance(top, commands.MacroCommand) and len(top.children) == 1


def test_quick_moves_merge_without_a_stroke_but_a_pause_splits_them(session, clock):
    doc = session
    a = doc.clip_ids[0]
    n = len(doc.undo_stack)
    for k in range(50):
        clock.advance(0.05)
        doc.move_point(a, 0, 3, (10.0 + k, 20.0))
    assert len(doc.undo_stack) == n + 1 and doc.undo_stack.undo_text == "Move point 3"
    clock.advance(2.0)  # longer than the merge window
    doc.move_point(a, 0, 3, (0.0, 0.0))
    clock.advance(0.05)
    doc.move_point(a, 0, 4, (0.0, 0.0))  # another point: another step
    assert len(doc.undo_stack) == n + 3
    doc.undo()
    doc.undo()
    assert np.array_equal(doc.get_landmarks(a, 0)[3], (59.0, 20.0))


def test_a_slider_sweep_merges_and_sweeping_back_leaves_no_step(session, clock, rec):
    doc = session
    n = len(doc.undo_stack)
    before = doc.manipulation
    rec.clear()
    doc.begin_stroke()  # slider pressed
    for v in np.linspace(-3, 3, 61):
        clock.advance(0.1)
        doc.set_mode_offset("shape", 3, v)
    doc.end_stroke()  # released
    assert len(doc.undo_stack) == n + 1
    assert doc.undo_stack.undo_text == "Change shape mode offsets"
    assert doc.manipulation.mode_offsets("shape", 5)[3] == 3.0
    assert rec.of("manipulation_changed") == [{"field": "shape_mode_offsets"}] * 61
    # keyboard steps of another slider, without press/release: merge by key and time
    for v in (0.5, 0.75, 1.0):
        clock.advance(0.3)
        doc.set_manipulation(shape_gain=v)
    assert len(doc.undo_stack) == n + 2
    doc.undo()
    doc.undo()
    assert doc.manipulation == before
    # a sweep that ends where it began changes nothing and records nothing
    doc.undo_stack.seal()
    with doc.stroke():
        for v in (1.0, 2.0, 0.0):
            doc.set_mode_offset("appearance", 0, v)
    assert doc.undo_stack.index == n and not doc.undo_stack.can_redo


def test_per_mode_sliders_are_separate_steps(session, clock):
    doc = session
    n = len(doc.undo_stack)
    doc.set_mode_offset("shape", 0, 1.0)
    clock.advance(0.1)
    doc.set_mode_offset("shape", 1, 1.0)
    clock.advance(0.1)
    doc.set_mode_offset("shape", 1, 2.0)
    assert len(doc.undo_stack) == n + 2


def test_undo_text_redo_text_and_history_events(doc, rec, tmp_path):
    assert (doc.undo_stack.undo_text, doc.undo_stack.redo_text) == ("", "")
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.add_labelled_frame(c.id, 2)
    assert doc.undo_stack.undo_text == "Add labelled frame 2"
    doc.undo()
    assert doc.undo_stack.redo_text == "Add labelled frame 2"
    assert doc.undo_stack.undo_text == "Add clip v"
    assert doc.undo_stack.can_undo and doc.undo_stack.can_redo
    assert rec.names().count("history_changed") == 3
    doc.undo()
    doc.undo()  # nothing left: no error
    assert not doc.undo_stack.can_undo


def test_clean_state_tracking(doc, rec, tmp_path, clock):
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.add_labelled_frame(c.id, 0, MEAN)
    assert doc.dirty
    doc.undo_stack.set_clean()  # saved
    assert not doc.dirty
    doc.move_point(c.id, 0, 1, (1, 1))
    assert doc.dirty
    doc.undo()
    assert not doc.dirty
    doc.redo()
    assert doc.dirty
    doc.undo_stack.set_clean()
    clock.advance(0.1)
    doc.move_point(c.id, 0, 1, (2, 2))  # would merge, but not into the saved state
    assert doc.dirty and doc.undo_stack.index == 4
    doc.undo()
    assert not doc.dirty and np.array_equal(doc.get_landmarks(c.id, 0)[1], (1, 1))
    doc.undo()
    doc.add_labelled_frame(c.id, 5)  # the saved state was in the redo branch: gone
    doc.undo()
    doc.undo()
    doc.redo()
    assert doc.dirty
    assert [e["dirty"] for e in rec.of("dirty_changed")] == [
        True,
        False,
        True,
        False,
        True,
        False,
        True,
        False,
        True,
    ]


def test_undo_inside_a_stroke_closes_it(session):
    doc = session
    a = doc.clip_ids[0]
    start = doc.get_landmarks(a, 0)
    doc.begin_stroke()
    doc.move_point(a, 0, 3, (1, 1))
    doc.move_point(a, 0, 3, (2, 2))
    doc.undo()  # Ctrl+Z during the drag
    assert np.array_equal(doc.get_landmarks(a, 0), start)
    doc.end_stroke()  # the mouse release afterwards is harmless
    assert not doc.undo_stack.in_stroke


def test_strokes_nest_and_group_different_commands(session):
    doc = session
    a, b = doc.clip_ids
    n = len(doc.undo_stack)
    with doc.stroke("Label two frames"):
        doc.add_labelled_frame(b, 0, MEAN)
        with doc.stroke():
            doc.move_point(b, 0, 1, (3, 3))
            doc.set_manipulation(pose_gain=2.0)
    assert len(doc.undo_stack) == n + 1 and doc.undo_stack.undo_text == "Label two frames"
    doc.undo()
    assert not doc.is_labelled(b, 0) and doc.manipulation.pose_gain == 0.0
    with doc.stroke():  # an empty stroke records nothing
        pass
    assert doc.undo_stack.index == n


def test_events_of_one_command_are_coalesced(session, rec):
    doc = session
    b = doc.clip_ids[1]
    rec.clear()
    doc.import_landmarks(b, {0: MEAN, 1: MEAN, 2: MEAN})
    assert rec.of("landmarks_changed") == [{"clip_id": b, "frame_index": f} for f in range(3)]
    assert rec.of("labelled_frames_changed") == [{"clip_id": b}]  # once, not three times


def test_history_limit(template, tmp_path):
    doc = Document(template, merge_window_s=0)
    doc.undo_stack.limit = 5
    c = doc.add_clip(tmp_path / "v.mp4")
    doc.undo_stack.set_clean()
    for f in range(8):
        doc.add_labelled_frame(c.id, f)
    assert len(doc.undo_stack) == 5
    while doc.undo_stack.can_undo:
        doc.undo()
    assert doc.labelled_frames(c.id) == (0, 1, 2) and doc.dirty  # clean state dropped


def test_listeners_see_a_consistent_stack(session):
    doc = session
    a = doc.clip_ids[0]
    seen = []
    doc.connect("landmarks_changed", lambda e: seen.append(doc.undo_stack.undo_text))
    doc.move_point(a, 0, 0, (9, 9))
    assert seen == ["Move point 0"]
