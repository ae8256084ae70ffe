"""studio.render.gl.set_llvmpipe_threads: llvmpipe's thread count for the process's
contexts, set only before the first one (Mesa reads it once per process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import studio.render.gl as gl

CHILD = r"""
import json, os, sys
import studio.render.gl as gl

def llvmpipe_threads():
    n = 0
    for t in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{t}/comm") as f:
                n += f.read().startswith("llvmpipe")
        except OSError:
            pass
    return n

out = {}
if sys.argv[1] == "set-first":
    out["set"] = gl.set_llvmpipe_threads(0)
    out["env"] = os.environ.get("LP_NUM_THREADS")
try:
    ctx = gl.create_context()
except gl.GLUnavailable as e:
    print(json.dumps({"skip": str(e)}))
    raise SystemExit(0)
out["renderer"] = ctx.info.get("GL_RENDERER", "")
ctx.finish()
out["threads"] = llvmpipe_threads()
out["set_after"] = gl.set_llvmpipe_threads(1)
out["env_after"] = os.environ.get("LP_NUM_THREADS")
ctx.release()
print(json.dumps(out))
"""


def _child(mode: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    r = subprocess.run(
        [sys.executable, "-c", CHILD, mode],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    out = json.loads(r.stdout.strip().splitlines()[-1])
    if "skip" in out:
        pytest.skip(f"no EGL OpenGL context: {out['skip']}")
    if "llvmpipe" not in out["renderer"]:
        pytest.skip(f"not llvmpipe: {out['renderer']}")
    return out


@pytest.mark.gl
def test_set_before_the_first_context_runs_llvmpipe_without_threads():
    out = _child("set-first")
    assert out["set"] is True and out["env"] == "0"
    assert out["threads"] == 0
    # once a context exists the count is Mesa's already: not changed, and said so
    assert out["set_after"] is False and out["env_after"] == "0"


@pytest.mark.gl
def test_after_the_first_context_nothing_is_set():
    out = _child("context-first")
    assert out["threads"] > 0  # llvmpipe's default: worker threads
    assert out["set_after"] is False and out["env_after"] is None


def test_the_environment_wins_and_counts_are_checked(monkeypatch):
    monkeypatch.setattr(gl, "_made_context", False)
    monkeypatch.setenv("LP_NUM_THREADS", "3")
    assert gl.set_llvmpipe_threads(0) is False
    assert os.environ["LP_NUM_THREADS"] == "3"
    assert gl.set_llvmpipe_threads(3) is True
    monkeypatch.delenv("LP_NUM_THREADS")
    with pytest.raises(ValueError, match=">= 0"):
        gl.set_llvmpipe_threads(-1)
    assert "LP_NUM_THREADS" not in os.environ
    assert gl.set_llvmpipe_threads(2) is True and os.environ["LP_NUM_THREADS"] == "2"
