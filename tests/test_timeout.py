"""A hung test fails with a stack trace instead of stalling the run (pytest-timeout; the
suite's default is pyproject.toml's ``timeout``)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_suite_has_a_default_timeout():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert 0 < cfg["tool"]["pytest"]["ini_options"]["timeout"] <= 300


def test_a_hung_test_fails_with_its_stack(tmp_path):
    (tmp_path / "test_hang.py").write_text(
        "import threading\n\n\ndef test_waits_forever():\n    threading.Event().wait()\n",
        encoding="utf-8",
    )
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--timeout", "2"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "Timeout" in out and "test_waits_forever" in out and "wait" in out
    assert "1 failed" in out
