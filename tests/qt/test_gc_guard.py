"""Garbage cycles are freed in the GUI thread, never in a job's worker thread
(studio/qt/gc_guard.py): a worker that makes many cycles does not free any of them itself."""

from __future__ import annotations

import gc
import threading

from studio.qt.gc_guard import GuiThreadCollector


class Cycle:
    freed_in: list[int] = []

    def __init__(self):
        self.me = self  # a reference cycle: only the cyclic collector frees it

    def __del__(self):
        Cycle.freed_in.append(threading.get_ident())


def make_cycles(n=30000):
    for _ in range(n):
        Cycle()


def run_in_a_thread(fn):
    t = threading.Thread(target=fn)
    t.start()
    t.join()
    return t


def test_without_the_guard_a_worker_frees_cycles_itself(_gc_in_the_gui_thread):
    _gc_in_the_gui_thread.close()  # the plain interpreter: automatic collection on
    assert gc.isenabled()
    Cycle.freed_in = []
    main = threading.get_ident()
    run_in_a_thread(make_cycles)
    # the allocations crossed the threshold inside the worker: it collected there
    assert Cycle.freed_in and any(t != main for t in Cycle.freed_in)
    gc.collect()


def test_with_the_guard_cycles_are_freed_in_the_gui_thread(qtbot, _gc_in_the_gui_thread):
    collector = _gc_in_the_gui_thread
    assert isinstance(collector, GuiThreadCollector) and not gc.isenabled()
    gc.collect()
    Cycle.freed_in = []
    main = threading.get_ident()
    run_in_a_thread(make_cycles)
    assert Cycle.freed_in == []  # nothing freed by the worker
    qtbot.waitUntil(lambda: len(Cycle.freed_in) > 0, timeout=5000)  # the GUI timer did
    assert set(Cycle.freed_in) == {main} and collector.collections >= 1


def test_close_gives_automatic_collection_back(qapp):
    assert not gc.isenabled()  # (the suite's guard)
    c = GuiThreadCollector(parent=qapp)
    c.close()
    assert not gc.isenabled()  # it was off when this one started
    gc.enable()
    c2 = GuiThreadCollector(parent=qapp)
    assert not gc.isenabled()
    c2.close()
    assert gc.isenabled()
    gc.disable()  # back to the suite guard's state for its own close
