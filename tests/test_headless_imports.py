"""Qt and GL stay out of the core: import every headless package with PySide6, pyqtgraph
and moderngl blocked (napari's import-linter contract, as a test)."""

import pkgutil
import subprocess
import sys
from pathlib import Path

import studio

HEADLESS = ["studio.core", "studio.io", "studio.document", "studio.pipeline", "studio.cli"]

SCRIPT = r"""
import importlib, importlib.abc, pkgutil, sys

BLOCKED = ("PySide6", "pyqtgraph", "moderngl", "shiboken6")

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"headless import of {name} is forbidden")
        return None

sys.meta_path.insert(0, Block())
import studio
failed = []
for pkg_name in %r:
    pkg = importlib.import_module(pkg_name)
    for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
        try:
            importlib.import_module(info.name)
        except ImportError as e:
            failed.append(f"{info.name}: {e}")
print("\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_headless_packages_import_without_qt_or_gl():
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT % (HEADLESS,)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_every_headless_module_was_found():
    root = Path(studio.__file__).parent
    mods = [m.name for m in pkgutil.walk_packages([str(root / "core")], "studio.core.")]
    assert "studio.core.fitter" in mods or "studio.core.builder" in mods
