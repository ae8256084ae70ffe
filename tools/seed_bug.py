"""Seed one bug in a scratch copy of the studio and see whether tests catch it.

    .venv/bin/python tools/seed_bug.py studio/core/fitter.py \
        "if upd < tol and it > pose_iterations:" \
        "if upd < 0.5 * tol and it > pose_iterations:" \
        tests/core/test_fitter_stopping.py

copies studio/, resources/, tests/ and pyproject.toml (the working tree, or with ``--base
COMMIT`` the tree of that commit, tests included: "would the old suite have seen it?") to
``--scratch`` (default /tmp/studio-seeded), replaces the first occurrence of OLD by NEW in
FILE there, runs pytest on the given tests in the copy and prints CAUGHT (a test failed)
or NOT CAUGHT. The repository is never touched. docs/dev/mutation.md lists the bugs
seeded for issue 12 and what caught them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file", help="file to break, relative to the repository")
    ap.add_argument("old", help="text to replace (its first occurrence)")
    ap.add_argument("new", help="replacement")
    ap.add_argument("tests", nargs="+", help="pytest arguments (test files, -k ...)")
    ap.add_argument("--base", help="a commit: use its tree (code and tests) instead")
    ap.add_argument("--scratch", type=Path, default=Path("/tmp/studio-seeded"))
    args, extra = ap.parse_known_args(argv)  # -k ... and other pytest options
    args.tests += extra

    scratch = args.scratch
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir(parents=True)
    if args.base:
        archive = subprocess.run(
            ["git", "archive", args.base, "studio", "resources", "tests", "pyproject.toml"],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(scratch)], input=archive, check=True)
    else:
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
        for d in ("studio", "resources", "tests"):
            shutil.copytree(ROOT / d, scratch / d, ignore=ignore)
        shutil.copy(ROOT / "pyproject.toml", scratch)
    target = scratch / args.file
    text = target.read_text(encoding="utf-8")
    if args.old not in text:
        print(f"seed_bug: the text to replace is not in {args.file}", file=sys.stderr)
        return 2
    target.write_text(text.replace(args.old, args.new, 1), encoding="utf-8")
    # run from the copy: its studio/ comes first on sys.path (before the editable install)
    env = dict(os.environ, PYTHONPATH=str(scratch), QT_QPA_PLATFORM="offscreen")
    r = subprocess.run(
        [sys.executable, "-m", "pytest", *args.tests, "-q", "-p", "no:cacheprovider", "-x"],
        cwd=scratch,
        env=env,
        capture_output=True,
        text=True,
    )
    lines = [line for line in r.stdout.splitlines() if line.strip()]
    print(lines[-1] if lines else r.stderr.strip().splitlines()[-1:])
    print("CAUGHT" if r.returncode == 1 else f"NOT CAUGHT (pytest exit {r.returncode})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
