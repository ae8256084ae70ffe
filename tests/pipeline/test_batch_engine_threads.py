"""The batch engine leaves no thread of its own running.

A ``distributed.Client`` whose connection fails raised from its constructor with its
event-loop thread ("IO loop") started and nothing left to stop it: every run given a
scheduler that does not answer left a thread for the rest of the process (found by
recording ``threading.enumerate()`` round every test of the suite: the one thread a test
file left running past its end was test_batch's unreachable-scheduler test's). The engine
now asks the scheduler first, on a thread of its own that has ended when it returns."""

from __future__ import annotations

import threading

import pytest

from studio.pipeline.batch import BatchError
from studio.pipeline.batch.engine import EngineOptions, _probe_scheduler, run_jobs


def _new_threads(before: set[threading.Thread]) -> list[str]:
    return [t.name for t in threading.enumerate() if t not in before and t.is_alive()]


def test_an_unreachable_scheduler_leaves_no_thread_running():
    before = set(threading.enumerate())
    for _ in range(2):  # (each attempt left one more)
        with pytest.raises(
            BatchError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"
        ):
            run_jobs([], EngineOptions(scheduler="tcp://127.0.0.1:9", connect_timeout=1), None)
    assert _new_threads(before) == []


def test_a_scheduler_address_of_an_unknown_scheme_is_a_one_line_error():
    """(It was an internal error: the ValueError of ``distributed.comm``.)"""
    with pytest.raises(BatchError, match=r"at foo://x:1 \(unknown address scheme 'foo'"):
        run_jobs([], EngineOptions(scheduler="foo://x:1", connect_timeout=1), None)


def test_the_probe_answers_for_a_running_scheduler_and_ends():
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=0, processes=False, dashboard_address=":0", scheduler_port=0
    ) as cluster:
        before = set(threading.enumerate())
        _probe_scheduler(cluster.scheduler_address, 5.0)  # no error: it answered
        assert _new_threads(before) == []
    with pytest.raises(OSError, match="127.0.0.1:9"):
        _probe_scheduler("tcp://127.0.0.1:9", 0.5)
