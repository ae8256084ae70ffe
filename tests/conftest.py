"""Shared fixtures: synthetic faces and models built from known parameters."""

from __future__ import annotations

import os
import resource
import time
from pathlib import Path

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

# Dask clusters in the tests (tests/pipeline/test_batch.py, tests/cli/test_batch_cli.py):
# an idle LocalCluster of 2 workers used about 0.1 CPU s per second of wall time with Dask's
# defaults (each process checks its event loop every 20 ms, samples the system every 0.5 s,
# the nannies check memory every 0.1 s), 0.05 with these settings; under a loaded machine a
# module's cluster lives for minutes. Nothing the tests check depends on them. Read when dask
# is first imported; the workers inherit the environment and the nanny passes the config on.
for _key, _value in {
    "DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL": "1s",
    "DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL": "5s",
    "DASK_DISTRIBUTED__WORKER__MEMORY__MONITOR_INTERVAL": "1s",
}.items():
    os.environ.setdefault(_key, _value)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


# One compute thread per xdist worker (docs/dev/testing.md): two workers on two cores
# otherwise run OpenBLAS and OpenCV with two threads each, and OpenBLAS's idle threads spin.
# Only this process is capped (not through the environment: the Dask workers and the
# `studio` subprocesses the tests start keep their own defaults and the engine's settings,
# which tests check). Tests marked `blas_threads` (they check the studio's own thread caps)
# run with the counts the libraries had before.
_NATURAL_BLAS: list[int] = []


def _blas_controls():
    from studio.core.threads import _openblas_controls

    return _openblas_controls()


def pytest_configure(config):
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    import cv2
    import numpy as np
    import scipy.special  # noqa: F401 - loads scipy's own OpenBLAS now, so it is capped too

    np.dot(np.ones((4, 4)), np.ones(4))
    cv2.setNumThreads(1)
    for get, put in _blas_controls():
        _NATURAL_BLAS.append(int(get()))
        put(1)


@pytest.fixture(autouse=True)
def _natural_blas_threads(request):
    """For tests marked `blas_threads` under xdist: the uncapped thread counts."""
    if not _NATURAL_BLAS or request.node.get_closest_marker("blas_threads") is None:
        yield
        return
    controls = _blas_controls()
    for (_, put), n in zip(controls, _NATURAL_BLAS):
        put(n)
    try:
        yield
    finally:
        for _, put in controls:
            put(1)


# Under xdist (`./run.sh test`: `--dist loadfile --no-loadscope-reorder`) the files are
# handed to the workers in collection order; these go first, heaviest first (CPU seconds per
# file from --cpu-durations, docs/dev/testing.md), the rest follow in their usual order. Left
# to itself xdist hands out the files with the most tests first, so the few-test heavy files
# (the real-footage tier, the batch CLI) came last while the other worker had nothing to do.
HEAVY_FIRST = (
    "tests/cli/test_batch_cli.py",
    "tests/pipeline/test_batch.py",
    "tests/qt/test_hd_trial_fixes.py",
    "tests/realdata/test_speaker_a.py",
    "tests/pipeline/test_live.py",  # (and paced sessions: wall time beyond its CPU)
    "tests/qt/test_export_panel.py",
    "tests/qt/test_tracking_panel.py",
    "tests/pipeline/test_export.py",
    "tests/pipeline/test_track.py",
    "tests/core/test_fitter.py",
    "tests/qt/test_app.py",
    "tests/qt/test_labelling_panel.py",
    "tests/pipeline/test_export_yuv.py",
    "tests/qt/test_labelling_flow.py",
    "tests/pipeline/test_export_render.py",
    "tests/qt/test_main_window.py",
    "tests/qt/test_full_flow.py",
    "tests/qt/test_wheel_and_title.py",
    "tests/pipeline/test_export_background.py",
    "tests/io/test_video.py",
)


def pytest_collection_modifyitems(config, items):
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    rank = {f: i for i, f in enumerate(HEAVY_FIRST)}
    # stable: every file's tests stay together and in their order
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))


@pytest.fixture(scope="session")
def synthetic_set():
    """20 synthetic training frames: (images, shapes, true params, face)."""
    from studio.core.synthetic import make_training_set

    return make_training_set(20, seed=1)


@pytest.fixture(scope="session")
def synthetic_model(synthetic_set):
    from studio.core.builder import build_aam

    images, shapes, _, face = synthetic_set
    return build_aam(images, shapes, face.template, person="synthetic")


@pytest.fixture(scope="session")
def synthetic_segmented_model(synthetic_set):
    from studio.core.builder import build_aam

    images, shapes, _, face = synthetic_set
    return build_aam(images, shapes, face.template, segmented=True, person="synthetic")


@pytest.fixture
def shared_video():
    """Path to a real development video, or skip when ../shared/data is absent."""

    def get(name: str) -> Path:
        p = SHARED_DATA / "video" / name
        if not p.exists():
            pytest.skip(f"development data {p} not present")
        return p

    return get


# --cpu-durations: where the suite's time goes when the machine is shared. Wall-clock
# durations (--durations) grow with the load of other jobs; CPU seconds (this process's
# threads plus the child processes it reaped during the phase) do not, so runs taken under
# different loads compare. Works with and without pytest-xdist (the figures travel to the
# controller in the reports' user_properties).


def pytest_addoption(parser):
    parser.addoption(
        "--cpu-durations",
        type=int,
        default=None,
        metavar="N",
        help="list the N tests (setup + call + teardown) that used the most CPU seconds "
        "(process and reaped children), and the CPU total per file; 0 lists all",
    )


def _cpu_seconds() -> float:
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _measured(item) -> bool:
    return item.config.getoption("cpu_durations") is not None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    t0 = _cpu_seconds() if _measured(item) else None
    yield
    if t0 is not None:
        item.user_properties.append(("cpu_setup", _cpu_seconds() - t0))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    t0 = _cpu_seconds() if _measured(item) else None
    yield
    if t0 is not None:
        item.user_properties.append(("cpu_call", _cpu_seconds() - t0))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
    t0 = _cpu_seconds() if _measured(item) else None
    yield
    if t0 is not None:
        item.user_properties.append(("cpu_teardown", _cpu_seconds() - t0))


_CPU: dict[str, dict[str, float]] = {}


def pytest_runtest_logreport(report):
    for name, value in getattr(report, "user_properties", ()):
        if isinstance(name, str) and name.startswith("cpu_"):
            _CPU.setdefault(report.nodeid, {})[name[4:]] = float(value)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    n = config.getoption("cpu_durations")
    if n is None or not _CPU:
        return
    tr = terminalreporter
    total = {k: sum(v.values()) for k, v in _CPU.items()}
    tr.write_sep("=", f"CPU seconds: {sum(total.values()):.1f} over {len(total)} tests")
    per_file: dict[str, float] = {}
    for nodeid, secs in total.items():
        f = nodeid.split("::", 1)[0]
        per_file[f] = per_file.get(f, 0.0) + secs
    for f, secs in sorted(per_file.items(), key=lambda kv: -kv[1])[: n or None]:
        tr.write_line(f"{secs:8.2f}s  {f}")
    tr.write_sep("-", "per test (setup / call / teardown)")
    for nodeid, secs in sorted(total.items(), key=lambda kv: -kv[1])[: n or None]:
        p = _CPU[nodeid]
        parts = " / ".join(f"{p.get(k, 0.0):.2f}" for k in ("setup", "call", "teardown"))
        tr.write_line(f"{secs:8.2f}s  ({parts})  {nodeid}")


@pytest.fixture(scope="module")
def gl_ctx():
    """A standalone EGL OpenGL context for one test module (skips without one)."""
    from studio.render.gl import GLUnavailable, create_context

    try:
        c = create_context()
    except GLUnavailable as e:
        pytest.skip(f"no EGL OpenGL context: {e}")
    yield c
    c.release()
