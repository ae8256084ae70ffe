"""Mutation-test one module with mutmut and print its kill rate.

    .venv/bin/python tools/mutation.py studio/core/manipulate.py
    .venv/bin/python tools/mutation.py core/fitter.py --tests tests/core/test_fitter.py
    .venv/bin/python tools/mutation.py io/model_file.py --survivors out/survivors.txt

The working tree is copied (studio/, tests/, resources/, pyproject.toml) into a scratch folder
(``--workdir``, default ``/tmp/studio-mutation/<module>``), so the run sees one snapshot
while others keep editing, and mutmut's ``mutants/`` folder never lands in the repository.
In the copy, ``[tool.mutmut]`` is narrowed to the one module and to its fast test files
(the table below, or ``--tests``); mutmut then runs, under ``nice``, with one worker by
default (the machine is shared), only the tests that execute the mutated function.

Kill rate = (killed + timeout + segfault) / (all mutants - skipped). "no tests" mutants
(code no selected test runs) count as survivors: they are what the tests cannot see.
Exit status 0 when the rate reaches ``--fail-under`` (default 0), else 1.
See docs/dev/mutation.md for how to read the result and docs/dev/mutation-survivors.md
for the survivors judged equivalent.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The fast tests that pin each module. A module not listed gets the test files under
# tests/core, tests/io, tests/pipeline and tests/property that import it.
TESTS: dict[str, list[str]] = {
    "studio/core/manipulate.py": [
        "tests/core/test_manipulate.py",
        "tests/core/test_manipulation_settings.py",
        "tests/core/test_manipulation_order.py",
        "tests/core/test_manipulate_details.py",
        "tests/core/test_gain_fidelity.py",
        "tests/property/test_manipulate_props.py",
        "tests/property/test_copy_map_props.py",
        "tests/core/test_manipulate_mutants.py",
    ],
    "studio/core/fitter.py": [
        "tests/core/test_fitter.py",
        "tests/core/test_fitter_stopping.py",
        "tests/core/test_fitter_mutants.py",
        "tests/pipeline/test_track_fitter_choice.py",
    ],
    "studio/io/model_file.py": [
        "tests/io/test_model_file.py",
        "tests/io/test_model_file_checks.py",
        "tests/property/test_roundtrip_props.py",
        "tests/io/test_model_file_mutants.py",
        "tests/io/test_model_file_templates.py",
        "tests/io/test_model_file_fill.py",
        "tests/io/test_model_file_fill_mutants.py",
    ],
    "studio/pipeline/track.py": [
        "tests/pipeline/test_track.py",
        "tests/pipeline/test_track_schedule.py",
        "tests/pipeline/test_track_mutants.py",
        "tests/pipeline/test_track_blas.py",
    ],
    "studio/pipeline/track_csv.py": [
        "tests/pipeline/test_track.py",
        "tests/pipeline/test_track_schedule.py",
        "tests/property/test_roundtrip_props.py",
        "tests/pipeline/test_track_csv_mutants.py",
    ],
}

KILLED = ("killed", "timeout", "segfault", "caught by type check")

# Appended to the scratch copy's tests/conftest.py. mutmut forks one child per mutant from
# the process that ran the stats pass, and each child would rebuild every module- and
# session-scoped fixture (synthetic models: seconds each). Caching their values at module
# level lets the children inherit them: a run 5-10x faster. The values were computed with no
# mutant active, so a mutant that only changes what a fixture builds is not seen through that
# fixture (conservative: it can lower the kill rate, never raise it).
FIXTURE_CACHE_PLUGIN = """

# ---- added by tools/mutation.py (scratch copy only): fixture values survive mutmut's fork
import inspect as _mutation_inspect

from _pytest.fixtures import pytest_fixture_setup as _mutation_default_setup

_MUTATION_FIXTURE_CACHE = {}


@pytest.hookimpl(tryfirst=True)
def pytest_fixture_setup(fixturedef, request):
    if fixturedef.scope not in ("module", "session", "package", "class"):
        return None
    if not fixturedef.baseid.startswith("tests") or _mutation_inspect.isgeneratorfunction(
        fixturedef.func
    ):
        return None
    if {"tmp_path_factory", "tmpdir_factory"} & set(fixturedef.argnames):
        return None
    key = (fixturedef.baseid, fixturedef.argname, repr(getattr(request, "param", None)))
    if key in _MUTATION_FIXTURE_CACHE:
        result = _MUTATION_FIXTURE_CACHE[key]
        fixturedef.cached_result = (result, fixturedef.cache_key(request), None)
        return result
    result = _mutation_default_setup(fixturedef, request)
    _MUTATION_FIXTURE_CACHE[key] = result
    return result
"""


def module_path(name: str) -> str:
    """``core/fitter.py``, ``studio.core.fitter`` or ``studio/core/fitter.py`` -> the last."""
    name = name.strip()
    if not name.endswith(".py"):
        name = name.replace(".", "/") + ".py"
    if not name.startswith("studio/"):
        name = "studio/" + name
    if not (ROOT / name).is_file():
        raise SystemExit(f"mutation: {name} does not exist under {ROOT}")
    return name


def default_tests(module: str) -> list[str]:
    if module in TESTS:
        return [t for t in TESTS[module] if (ROOT / t).is_file()]
    dotted = module[: -len(".py")].replace("/", ".")
    pkg, _, leaf = dotted.rpartition(".")
    pattern = re.compile(rf"\b{re.escape(dotted)}\b|from {re.escape(pkg)} import .*\b{leaf}\b")
    found = []
    for folder in ("tests/core", "tests/io", "tests/pipeline", "tests/property"):
        for f in sorted((ROOT / folder).glob("test_*.py")):
            if pattern.search(f.read_text(encoding="utf-8")):
                found.append(str(f.relative_to(ROOT)))
    return found


def mutmut_section(
    module: str, tests: list[str], timeout_multiplier: float = 15.0, isolation: str = "fork"
) -> str:
    def toml_list(xs: list[str]) -> str:
        return "[" + ", ".join(f'"{x}"' for x in xs) + "]"

    return (
        "[tool.mutmut]\n"
        'source_paths = ["studio"]\n'
        f"only_mutate = {toml_list([module])}\n"
        'also_copy = ["resources"]\n'
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-x", "-q"]\n'
        f"pytest_add_cli_args_test_selection = {toml_list(tests)}\n"
        f"timeout_multiplier = {float(timeout_multiplier)}\n"
        f'process_isolation = "{isolation}"\n'
    )


def copy_tests(workdir: Path) -> None:
    """The working tree's tests/ into the scratch copy, with the fixture-cache plugin."""
    if (workdir / "tests").exists():
        shutil.rmtree(workdir / "tests")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "tests", workdir / "tests", ignore=ignore)
    conftest = workdir / "tests" / "conftest.py"
    conftest.write_text(conftest.read_text(encoding="utf-8") + FIXTURE_CACHE_PLUGIN)


def write_config(
    workdir: Path, module: str, tests: list[str], timeout_multiplier: float, isolation: str = "fork"
) -> None:
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    # drop the repository's [tool.mutmut] table (up to the next table) and put ours instead
    text = re.sub(r"(?ms)^\[tool\.mutmut\]\n.*?(?=^\[|\Z)", "", text)
    (workdir / "pyproject.toml").write_text(
        text.rstrip() + "\n\n" + mutmut_section(module, tests, timeout_multiplier, isolation),
        encoding="utf-8",
    )


def prepare(
    workdir: Path,
    module: str,
    tests: list[str],
    timeout_multiplier: float = 15.0,
    isolation: str = "fork",
) -> None:
    if workdir.exists():
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "mutants")
    for d in ("studio", "resources"):
        shutil.copytree(ROOT / d, workdir / d, ignore=ignore)
    copy_tests(workdir)
    write_config(workdir, module, tests, timeout_multiplier, isolation)


def statuses(workdir: Path, mutmut: str, env: dict[str, str]) -> dict[str, str]:
    r = subprocess.run(
        [mutmut, "results", "--all", "true"],
        cwd=workdir,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    out = {}
    for line in r.stdout.splitlines():
        m = re.match(r"\s+(\S+): (.+)$", line)
        if m:
            out[m.group(1)] = m.group(2).strip()
    return out


def kill_rate(status: dict[str, str]) -> tuple[float, Counter]:
    """Kill rate (%) over the mutants that ran (not "skipped", not "not checked": a run
    limited with ``--mutants`` leaves the others unchecked)."""
    counts = Counter(status.values())
    tested = len(status) - counts.get("skipped", 0) - counts.get("not checked", 0)
    killed = sum(counts.get(k, 0) for k in KILLED)
    return (100.0 * killed / tested if tested else 0.0), counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("module", help="e.g. core/manipulate.py or studio.core.fitter")
    ap.add_argument("--tests", nargs="+", help="test files to run (default: the table above)")
    ap.add_argument("--workdir", type=Path, help="scratch folder (default /tmp/studio-mutation/..)")
    ap.add_argument("--max-children", type=int, default=1, help="mutmut workers (default 1)")
    ap.add_argument("--survivors", type=Path, help="write each survivor's diff to this file")
    ap.add_argument("--fail-under", type=float, default=0.0, help="exit 1 below this kill rate")
    ap.add_argument("--report-only", action="store_true", help="re-read a finished run's results")
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="keep the workdir's copy of studio/, tests/ and its mutants (the snapshot of an "
        "earlier run); copy only the --refresh test files anew: the same mutants rated with "
        "new tests (the others' tests may test code the snapshot does not have)",
    )
    ap.add_argument(
        "--isolation",
        choices=["fork", "forkserver", "spawn"],
        default="fork",
        help="mutmut's process_isolation: 'forkserver' when the tests leave threads behind "
        "(track.py's video tests: forked workers then hang on an inherited lock, and the "
        "wall-clock limit records the hang as a 'timeout', i.e. killed)",
    )
    ap.add_argument(
        "--refresh",
        nargs="+",
        default=[],
        help="with --reuse: test files to copy from the working tree into the snapshot",
    )
    ap.add_argument(
        "--timeout-multiplier",
        type=float,
        default=15.0,
        help="mutmut's timeout_multiplier (CPU limit = 2 x this x (test time + 1 s)); "
        "mutmut's default 15 lets a looping mutant of a 30 s test set burn 15 minutes",
    )
    ap.add_argument(
        "--mutants",
        type=Path,
        help="run only these mutants (a file of mutmut names, one a line; globs allowed)",
    )
    args = ap.parse_args(argv)

    module = module_path(args.module)
    tests = args.tests or default_tests(module)
    if not tests:
        raise SystemExit(f"mutation: no test file imports {module}; name some with --tests")
    workdir = args.workdir or Path("/tmp/studio-mutation") / module.replace("/", "_")[:-3]
    bindir = Path(sys.executable).parent
    mutmut = str(bindir / "mutmut")
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", PYTHONDONTWRITEBYTECODE="1")
    # one BLAS / OpenCV thread per mutant: the machine is shared, and mutmut's timeout counts
    # CPU time over all threads (OpenCV's pool made slow fits look like timeouts: "killed")
    for var in (
        "OMP_NUM_THREADS",
        "OPENBLAS_NUM_THREADS",
        "MKL_NUM_THREADS",
        "OPENCV_FOR_THREADS_NUM",
    ):
        env.setdefault(var, "1")
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"

    if not args.report_only:
        if args.reuse and (workdir / "mutants").is_dir():
            for t in args.refresh:
                (workdir / t).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(ROOT / t, workdir / t)
            write_config(workdir, module, tests, args.timeout_multiplier, args.isolation)
        else:
            prepare(workdir, module, tests, args.timeout_multiplier, args.isolation)
        print(f"mutation: {module} with {' '.join(tests)} in {workdir}", flush=True)
        cmd = ["nice", "-n", "10", mutmut, "run", "--max-children", str(args.max_children)]
        if args.mutants is not None:
            names = args.mutants.read_text(encoding="utf-8").split()
            cmd += [n for n in names if n]
        with open(workdir / "mutmut-run.log", "w", encoding="utf-8") as log:
            r = subprocess.run(cmd, cwd=workdir, env=env, stdout=log, stderr=subprocess.STDOUT)
        if r.returncode != 0:
            print(f"mutation: mutmut run failed ({r.returncode}); see {workdir}/mutmut-run.log")
            return 2

    status = statuses(workdir, mutmut, env)
    if args.mutants is not None:
        import fnmatch

        wanted = args.mutants.read_text(encoding="utf-8").split()
        status = {k: v for k, v in status.items() if any(fnmatch.fnmatch(k, w) for w in wanted)}
    rate, counts = kill_rate(status)
    print(
        f"mutation: {module}: {len(status)} mutants, "
        + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    )
    print(f"mutation: {module}: kill rate {rate:.1f}%")
    survivors = sorted(k for k, v in status.items() if v not in KILLED and v != "skipped")
    if args.survivors is not None:
        args.survivors.parent.mkdir(parents=True, exist_ok=True)
        with open(args.survivors, "w", encoding="utf-8") as f:
            for name in survivors:
                r = subprocess.run(
                    [mutmut, "show", name], cwd=workdir, env=env, capture_output=True, text=True
                )
                f.write(r.stdout + "\n")
        print(f"mutation: {len(survivors)} survivor diffs in {args.survivors}")
    return 0 if rate >= args.fail_under else 1


if __name__ == "__main__":
    sys.exit(main())
