"""Run ``studio ARGS`` in this process with a fault injected (tests/faults).

    python tests/faults/_runner.py [--fault-fsize BYTES] [--fault-sigint-at N] -- ARGS...

``--fault-fsize``: no file may grow beyond BYTES (``RLIMIT_FSIZE``; Python ignores
SIGXFSZ, so a write fails with EFBIG, as on a full disk). ``--fault-sigint-at``: the
process sends itself SIGINT (a real signal, as Ctrl-C does) at the Nth call of the
command line's progress display, i.e. in the middle of the job.
"""

from __future__ import annotations

import os
import resource
import signal
import sys


def main() -> int:
    argv = sys.argv[1:]
    fsize = sigint_at = None
    while argv and argv[0] != "--":
        opt, value = argv[0], int(argv[1])
        argv = argv[2:]
        if opt == "--fault-fsize":
            fsize = value
        elif opt == "--fault-sigint-at":
            sigint_at = value
        else:
            raise SystemExit(f"unknown option {opt}")
    argv = argv[1:]
    if sigint_at is not None:
        from studio.cli import progress

        real = progress.ProgressLine.__call__
        calls = [0]

        def call(self, done: int, total: int) -> None:
            calls[0] += 1
            if calls[0] == sigint_at:
                os.kill(os.getpid(), signal.SIGINT)
            real(self, done, total)

        progress.ProgressLine.__call__ = call
    from studio.cli.main import main as studio_main

    if fsize is not None:  # after the imports (Python itself writes nothing then)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    return studio_main(argv)


if __name__ == "__main__":
    sys.exit(main())
