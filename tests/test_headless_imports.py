"""The layering of STYLE.md, checked by import-linter (napari's contracts, as a test).

The contracts live in pyproject.toml ([tool.importlinter]): core <- io, render <- document
<- pipeline <- cli, qt; PySide6/shiboken6/pyqtgraph only under studio.qt; moderngl only
in studio.render. ``lint-imports`` runs them in .ci/run too; here they run in the suite,
and a contract that must break on today's code shows the linter really sees the imports
(a linter that found no module would keep every contract).
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(config: Path | None = None) -> subprocess.CompletedProcess:
    cmd = [str(LINT)] + ([] if config is None else ["--config", str(config)])
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_the_layering_contracts_are_kept():
    r = _lint()
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3 kept, 0 broken" in r.stdout


def test_the_contracts_are_the_layering_of_style():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    contracts = {c["name"]: c for c in cfg["importlinter"]["contracts"]}
    layers = next(c for c in contracts.values() if c["type"] == "layers")["layers"]
    assert layers == [
        "studio.cli",
        "studio.qt",
        "studio.pipeline",
        "studio.document",
        "studio.io | studio.render",
        "studio.core",
    ]
    forbidden = [c for c in contracts.values() if c["type"] == "forbidden"]
    qt = next(c for c in forbidden if "PySide6" in c["forbidden_modules"])
    assert set(qt["source_modules"]) >= {
        "studio.core",
        "studio.io",
        "studio.render",
        "studio.document",
        "studio.pipeline",
        "studio.cli",
    }
    assert {"pyqtgraph", "shiboken6"} <= set(qt["forbidden_modules"])
    gl = next(c for c in forbidden if c["forbidden_modules"] == ["moderngl"])
    assert "studio.render" not in gl["source_modules"] and "studio.qt" in gl["source_modules"]


def test_the_linter_sees_the_real_imports(tmp_path):
    """Contracts that today's code breaks: studio.render imports moderngl and studio.qt
    imports PySide6 and studio.pipeline; the linter must report all three."""
    cfg = tmp_path / "broken.toml"
    cfg.write_text(
        """
[tool.importlinter]
root_package = "studio"
include_external_packages = true

[[tool.importlinter.contracts]]
name = "render without moderngl"
type = "forbidden"
source_modules = ["studio.render"]
forbidden_modules = ["moderngl"]

[[tool.importlinter.contracts]]
name = "qt without PySide6"
type = "forbidden"
source_modules = ["studio.qt"]
forbidden_modules = ["PySide6"]

[[tool.importlinter.contracts]]
name = "pipeline above qt"
type = "layers"
layers = ["studio.pipeline", "studio.qt"]
""",
        encoding="utf-8",
    )
    r = _lint(cfg)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "0 kept, 3 broken" in r.stdout
    assert "studio.render.gl -> moderngl" in r.stdout
