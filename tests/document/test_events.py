"""The evented base: emit only on change, batching coalesces, blocking drops."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from studio.document.events import Event, EventEmitter, values_equal

from .conftest import MEAN, Recorder


class Thing(EventEmitter):
    EVENTS = ("a_changed", "b_changed")


def test_connect_emit_disconnect():
    t = Thing()
    rec = Recorder()
    assert t.connect("a_changed", rec) is rec
    t.connect("a_changed", rec)  # twice: still called once
    t.emit("a_changed", value=3)
    t.emit("b_changed")
    assert rec.names() == ["a_changed"]
    ev = rec.events[0]
    assert isinstance(ev, Event) and ev.value == 3 and ev.source is t and ev.info == {"value": 3}
    with pytest.raises(AttributeError, match="no info 'other'"):
        _ = ev.other
    t.disconnect("a_changed", rec)
    t.emit("a_changed", value=4)
    assert len(rec.events) == 1


def test_wildcard_and_disconnect_everything():
    t = Thing()
    rec = Recorder()
    t.connect("*", rec)
    t.emit("a_changed")
    t.emit("b_changed", x=1)
    assert rec.names() == ["a_changed", "b_changed"]
    t.disconnect()
    t.emit("a_changed")
    assert len(rec.events) == 2


def test_unknown_event_names_are_refused():
    t = Thing()
    with pytest.raises(ValueError, match="no event 'a_chnged'"):
        t.connect("a_chnged", print)
    with pytest.raises(ValueError):
        t.emit("c_changed")


def test_batch_coalesces_identical_emissions_and_keeps_distinct_ones():
    t = Thing()
    rec = Recorder()
    t.connect("*", rec)
    with t.batch():
        for _ in range(50):
            t.emit("a_changed", clip_id="c", frame_index=40)
        t.emit("a_changed", clip_id="c", frame_index=41)
        with t.batch():  # nested: joins the outer batch
            t.emit("b_changed", selection=(1, 2))
            t.emit("b_changed", selection=(1, 2))
        assert rec.events == []  # nothing delivered before the outermost batch ends
    assert [(e.name, e.info) for e in rec.events] == [
        ("a_changed", {"clip_id": "c", "frame_index": 40}),
        ("a_changed", {"clip_id": "c", "frame_index": 41}),
        ("b_changed", {"selection": (1, 2)}),
    ]


def test_batch_coalesces_array_infos_by_value():
    t = Thing()
    rec = Recorder()
    t.connect("a_changed", rec)
    with t.batch():
        t.emit("a_changed", value=np.arange(3.0))
        t.emit("a_changed", value=np.arange(3.0))
        t.emit("a_changed", value=np.arange(4.0))
    assert len(rec.events) == 2


def test_blocked_drops_emissions():
    t = Thing()
    rec = Recorder()
    t.connect("*", rec)
    with t.blocked(["a_changed"]):
        t.emit("a_changed")
        t.emit("b_changed")
    with t.blocked():
        t.emit("b_changed")
    t.emit("a_changed")
    assert rec.names() == ["b_changed", "a_changed"]


def test_a_failing_listener_does_not_stop_the_batch_for_others():
    t = Thing()
    rec = Recorder()

    def bad(event):
        raise RuntimeError("listener bug")

    t.connect("a_changed", bad)
    t.connect("b_changed", rec)
    with pytest.raises(RuntimeError, match="listener bug"):
        with t.batch():
            t.emit("a_changed")
            t.emit("b_changed")
    assert rec.names() == ["b_changed"]


def test_bound_methods_are_weak():
    t = Thing()

    class Panel:
        calls = 0

        def _on_a_changed(self, event):
            Panel.calls += 1

    p = Panel()
    t.connect("a_changed", p._on_a_changed)
    t.emit("a_changed")
    assert Panel.calls == 1
    del p
    gc.collect()
    t.emit("a_changed")
    assert Panel.calls == 1
    assert t.listeners("a_changed") == []


def test_values_equal():
    a = MEAN.copy()
    a[2] = np.nan
    assert values_equal(a, a.copy())  # NaN == NaN: not a change
    b = a.copy()
    b[0, 0] += 1e-9
    assert not values_equal(a, b)
    assert not values_equal(a, a[:3])
    assert not values_equal(a, None) and values_equal(None, None)
    assert values_equal({"x": a}, {"x": a.copy()})
    assert values_equal((1, 2.0), (1, 2.0)) and not values_equal((1, 2), [1, 2])
    assert values_equal(float("nan"), float("nan"))
    assert values_equal(np.array(["a"]), np.array(["a"]))
