"""Autosave in the background, and recovery after a crash."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from studio.document import (
    Autosaver,
    discard_recoverable,
    find_recoverable,
    load_project,
    recover,
    save_project,
)
from studio.document import autosave as autosave_mod
from studio.errors import ProjectFileError

from .conftest import MEAN, assert_same_session, populate, view_state


def dead_pid() -> int:
    """The pid of a process that has finished (and been reaped)."""
    p = subprocess.run([sys.executable, "-c", "pass"], check=True)
    del p
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_autosaves_only_when_dirty_and_due(doc, tmp_path, clock):
    d = tmp_path / "autosave"
    saver = Autosaver(doc, d, interval_s=30, session_id="s1", clock=clock)
    try:
        assert (
            saver.lock_path.exists()
            and json.loads(saver.lock_path.read_text())["pid"] == os.getpid()
        )
        clock.advance(60)
        assert not saver.tick()  # nothing changed
        c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
        doc.set_landmarks(c.id, 2, MEAN)
        assert saver.tick() and saver.flush(10)
        assert saver.json_path.exists() and saver.n_saved == 1
        doc.move_point(c.id, 2, 0, (1, 1))
        clock.advance(10)
        assert not saver.tick()  # not due yet
        clock.advance(25)
        assert saver.tick() and saver.flush(10) and saver.n_saved == 2
        auto = load_project(saver.json_path)
        assert np.array_equal(auto.get_landmarks(c.id, 2)[0], (1, 1))
        clock.advance(60)
        assert not saver.tick()  # no change since the last autosave
        # saving the project makes the autosave pointless: it is removed
        save_project(doc, tmp_path / "proj")
        clock.advance(60)
        assert saver.tick() and saver.flush(10)
        assert not saver.json_path.exists() and not saver.npz_path.exists()
        assert saver.lock_path.exists()
    finally:
        saver.close()
    assert list(d.iterdir()) == []  # a clean close leaves nothing


def test_the_snapshot_is_taken_when_tick_is_called(doc, tmp_path, clock):
    saver = Autosaver(doc, tmp_path, interval_s=0, session_id="s2", clock=clock)
    c = doc.add_clip(tmp_path / "v.mp4", "p", 25, 10)
    doc.set_landmarks(c.id, 0, MEAN)
    assert saver.save_now()
    doc.set_landmarks(c.id, 0, MEAN + 5)  # after the snapshot: not in this autosave
    saver.flush(10)
    assert np.array_equal(load_project(saver.json_path).get_landmarks(c.id, 0), MEAN)
    saver.close()


def test_find_recoverable_ignores_running_sessions(doc, tmp_path):
    saver = Autosaver(doc, tmp_path, session_id="live")
    doc.add_clip(tmp_path / "v.mp4")
    saver.save_now()
    saver.flush(10)
    assert find_recoverable(tmp_path) == []  # our own process holds the lock
    with pytest.raises(ProjectFileError, match="still running"):
        discard_recoverable(saver.json_path)
    saver.close()
    assert find_recoverable(tmp_path / "nothing-here") == []


def test_a_lock_with_a_dead_pid_is_recoverable(doc, tmp_path):
    populate(doc, tmp_path)
    save_project(doc, tmp_path / "proj")
    doc.set_manipulation(shape_gain=2.5)  # unsaved work
    saver = Autosaver(doc, tmp_path / "auto", session_id="crashed")
    saver.save_now()
    saver.flush(10)
    saver.close(keep=True)  # files stay, as after a crash
    lock = json.loads(saver.lock_path.read_text())
    lock["pid"] = dead_pid()
    saver.lock_path.write_text(json.dumps(lock))
    found = find_recoverable(tmp_path / "auto")
    assert [r.session_id for r in found] == ["crashed"]
    assert found[0].project_path == tmp_path / "proj.studio.json"
    back = recover(found[0])
    assert_same_session(doc, back)
    assert back.dirty and back.path == tmp_path / "proj.studio.json"
    discard_recoverable(found[0])
    assert list((tmp_path / "auto").iterdir()) == []


def test_a_reused_pid_does_not_keep_a_crashed_session_hidden(tmp_path):
    if autosave_mod._process_start(os.getpid()) is None:
        pytest.skip("no /proc: process start times unavailable")
    lock = autosave_mod._lock_info()
    lock["process_start"] = "1"  # our pid, but "started" at another time: a reused pid
    (tmp_path / "old.lock").write_text(json.dumps(lock))
    assert not autosave_mod._lock_alive(tmp_path / "old.lock")
    lock["process_start"] = autosave_mod._process_start(os.getpid())
    (tmp_path / "old.lock").write_text(json.dumps(lock))
    assert autosave_mod._lock_alive(tmp_path / "old.lock")
    lock["host"] = "another-machine"
    lock["pid"] = dead_pid()
    (tmp_path / "old.lock").write_text(json.dumps(lock))
    assert autosave_mod._lock_alive(tmp_path / "old.lock")  # cannot tell: assume running


CRASHING_SESSION = textwrap.dedent(
    """
    import os, sys
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from studio.core.template import Template
    from studio.document import Autosaver, Document, save_project
    from document.conftest import MEAN, populate
    import numpy as np

    root = Path({root!r})
    template = Template.from_dict({template!r})
    doc = Document(template)
    populate(doc, root)
    save_project(doc, root / "study")
    doc.move_point(doc.clip_ids[0], 0, 3, (1.0, 2.0))   # unsaved work
    doc.set_mode_offset("appearance", 4, 2.0)
    saver = Autosaver(doc, root / "auto", interval_s=0)
    saver.tick()
    saver.flush()
    doc.undo_stack.set_clean()   # so the reference below is written without touching doc
    save_project(doc, root / "reference")
    os._exit(3)                  # a crash: no close, no cleanup
    """
)


def test_recovery_after_a_real_crash(tmp_path, template):
    script = CRASHING_SESSION.format(
        tests=str(Path(__file__).parents[1]), root=str(tmp_path), template=template.to_dict()
    )
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    found = find_recoverable(tmp_path / "auto")
    assert len(found) == 1
    assert found[0].project_path == tmp_path / "study.studio.json"
    back = recover(found[0].path)
    ref = load_project(tmp_path / "reference.studio.json")
    assert_same_session(back, ref)
    assert view_state(back) == view_state(ref)
    assert np.array_equal(back.get_landmarks(back.clip_ids[0], 0)[3], (1.0, 2.0))
    assert back.dirty and back.path == tmp_path / "study.studio.json"
    assert not back.undo_stack.can_undo
    # the recovered session gets autosaved by its new autosaver right away (it is dirty)
    saver = Autosaver(back, tmp_path / "auto")
    assert saver.tick()
    saver.close()
    assert len(find_recoverable(tmp_path / "auto")) == 1  # the crashed one, until discarded


def test_a_damaged_autosave_is_listed_and_recover_says_why(tmp_path):
    (tmp_path / "x.autosave.json").write_text("{ not json")
    found = find_recoverable(tmp_path)
    assert [r.session_id for r in found] == ["x"] and found[0].project_path is None
    with pytest.raises(ProjectFileError, match="not valid JSON") as info:
        recover(found[0])
    assert info.value.path == tmp_path / "x.autosave.json"


def test_a_failing_write_is_reported_and_retried(doc, tmp_path, clock):
    errors = []
    saver = Autosaver(
        doc, tmp_path, interval_s=0, session_id="s3", clock=clock, on_error=errors.append
    )
    saver.json_path.mkdir()  # the autosave cannot be written where a folder is
    doc.add_clip(tmp_path / "v.mp4")
    assert saver.tick() and saver.flush(10)
    assert isinstance(saver.last_error, OSError) and errors == [saver.last_error]
    saver.json_path.rmdir()
    assert saver.tick() and saver.flush(10)  # no new change, but it tries again
    assert saver.last_error is None and saver.json_path.exists()
    saver.close()
