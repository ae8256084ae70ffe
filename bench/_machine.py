"""The machine a benchmark ran on, printed before its figures (one helper for every script).

The machine is shared, so the load average is part of it: other jobs on the two cores slow
every figure. Scripts add their own rows (GL renderer, codec versions) as ``(name, value)``
pairs. Run the scripts as ``.venv/bin/python bench/NAME.py``, so this folder is on the path.
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import cv2
import numpy as np

import studio

ROOT = Path(__file__).resolve().parents[1]

Row = tuple[str, str]


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def cores() -> str:
    """``"N (M)"``: the machine's cores and how many this process may use."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    return f"{os.cpu_count()} ({usable})"


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, or ``"n/a"``."""
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except (AttributeError, OSError):
        return "n/a"


def git_head() -> str:
    """The short commit of the checkout, or ``"?"``."""
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
    except OSError:
        return "?"
    return out or "?"


def gl_renderer() -> str:
    """The OpenGL renderer a standalone context gets, or why there is none."""
    try:
        from studio.render.gl import create_context

        ctx = create_context()
        name = f"{ctx.info.get('GL_RENDERER', '?')} (GL {ctx.version_code})"
        ctx.release()
        return name
    except Exception as e:  # noqa: BLE001 - a benchmark reports, it does not fail here
        return f"unavailable ({e})"


def machine_rows(*extra: Row) -> list[Row]:
    """Platform, CPU, cores (usable), load, software versions, then ``extra``."""
    return [
        ("platform", platform.platform()),
        ("cpu", cpu_model()),
        ("cores (usable)", cores()),
        ("load average", load_average()),
        ("python", platform.python_version()),
        ("numpy / OpenCV", f"{np.__version__} / {cv2.__version__}"),
        ("studio", f"{studio.__version__} (git {git_head()})"),
        *extra,
    ]


def print_machine(*extra: Row, title: str = "machine") -> None:
    """Print :func:`machine_rows` as an indented table under ``title``, then a blank line."""
    rows = machine_rows(*extra)
    width = max(len(k) for k, _ in rows)
    print(title)
    for k, v in rows:
        print(f"  {k:{width}s}  {v}")
    print()


def machine_line(*extra: Row, title: str = "machine") -> str:
    """:func:`machine_rows` on one line, for logs: ``machine: platform ...; cpu ...``."""
    return f"{title}: " + "; ".join(f"{k} {v}" for k, v in machine_rows(*extra))
