"""Suggested frames: view state of the document (an event on a real change, not undoable,
not dirty), saved in the project's ``view`` and read back leniently."""

from __future__ import annotations

import json

import pytest

from studio.document import load_project, save_project

from .conftest import populate


def test_suggested_frames_are_view_state(doc, rec, tmp_path):
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.undo_stack.set_clean()
    n_steps = len(doc.undo_stack)
    rec.clear()
    assert doc.suggested_frames(c.id) == ()
    doc.set_suggested_frames(c.id, [7, 2, 7, 5])
    assert doc.suggested_frames(c.id) == (2, 5, 7)
    assert rec.of("suggested_frames_changed") == [{"clip_id": c.id}]
    doc.set_suggested_frames(c.id, (5, 7, 2))  # the same frames: no event
    assert len(rec.of("suggested_frames_changed")) == 1
    assert not doc.dirty and len(doc.undo_stack) == n_steps
    with pytest.raises(IndexError, match="frame 10 out of range"):
        doc.set_suggested_frames(c.id, [3, 10])
    assert doc.suggested_frames(c.id) == (2, 5, 7)  # a refused call changes nothing
    with pytest.raises(KeyError):
        doc.set_suggested_frames("nope", [1])
    doc.set_suggested_frames(c.id, [])
    assert doc.suggested_frames(c.id) == () and len(rec.of("suggested_frames_changed")) == 2
    doc.set_suggested_frames(c.id, [4])
    doc.remove_clip(c.id)  # the clip's suggestions go with it
    again = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10, clip_id=c.id)
    assert doc.suggested_frames(again.id) == ()


def test_suggested_frames_round_trip_through_the_project(doc, tmp_path):
    session = populate(doc, tmp_path)
    a, b = session.clip_ids
    session.set_suggested_frames(a, [1, 4, 9])
    path = save_project(session, tmp_path / "s")
    meta = json.loads(path.read_text())
    assert meta["view"]["suggested"] == {a: [1, 4, 9]}
    back = load_project(path)
    assert back.suggested_frames(a) == (1, 4, 9) and back.suggested_frames(b) == ()
    assert not back.dirty and not back.undo_stack.can_undo


def test_stale_suggestions_are_dropped_not_an_error(doc, tmp_path):
    session = populate(doc, tmp_path)
    a, b = session.clip_ids  # a has 10 frames, b has 8
    path = save_project(session, tmp_path / "s")
    meta = json.loads(path.read_text())
    meta["view"]["suggested"] = {a: [3, 10, -1, "x", 2.5, True, 0], b: "junk", "gone": [1]}
    path.write_text(json.dumps(meta))
    back = load_project(path)
    assert back.suggested_frames(a) == (0, 3) and back.suggested_frames(b) == ()
    meta["view"]["suggested"] = [1, 2]  # not an object at all
    path.write_text(json.dumps(meta))
    assert load_project(path).suggested_frames(a) == ()
