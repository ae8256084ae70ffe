"""The suite runs on two worker processes (pytest-xdist, docs/dev/testing.md): under ``-n 2`` a
failing test still shows its traceback, and a hung test still fails through pytest-timeout
with its stack, instead of stalling a worker. Checked on a scratch test folder in a
subprocess, as tests/test_timeout.py does for the serial run."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRATCH = """
import threading


def test_a_wrong_sum():
    expected = 5
    assert 2 + 2 == expected, "two and two"


def test_waits_forever():
    threading.Event().wait()


def test_fine():
    assert True
"""


def test_the_test_extra_installs_xdist():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    extra = cfg["project"]["optional-dependencies"]["test"]
    assert any(d.startswith("pytest-xdist") for d in extra), extra


def test_under_two_workers_a_failure_shows_its_traceback_and_a_hang_times_out(tmp_path):
    (tmp_path / "test_scratch.py").write_text(SCRATCH, encoding="utf-8")
    # only the two plugins under test (xdist, pytest-timeout): the others' start-up in three
    # processes would cost more CPU than the check itself
    cmd = [sys.executable, "-m", "pytest", "-p", "xdist.plugin", "-p", "pytest_timeout"]
    cmd += ["-p", "no:cacheprovider", "-n", "2", "--timeout", "3"]
    env = dict(os.environ, PYTEST_DISABLE_PLUGIN_AUTOLOAD="1")
    r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "2 failed, 1 passed" in out, out
    # the failing assertion with its source line and the values
    assert "def test_a_wrong_sum" in out and "assert 2 + 2 == expected" in out, out
    assert "AssertionError: two and two" in out, out
    # the hang: pytest-timeout's failure with the stack of the waiting call, and no worker lost
    assert "Timeout" in out and "threading.Event().wait()" in out, out
    assert "crashed" not in out and "replacing crashed worker" not in out, out
