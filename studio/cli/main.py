"""The ``studio`` command: subcommands for batch work, or the GUI when none is given.

    studio build TRAIN_DIR -o MODEL ...       build a model from labelled images
    studio fit -m MODEL IN_DIR -o OUT_DIR     fit a model to images from starting shapes
    studio label VIDEO -o TRAIN_DIR           diverse frames, auto-landmarked
    studio track VIDEO -m MODEL -o TRACK.csv  track a face through a video
    studio track-set VIDEOS... -m MODEL -o DIR  many videos (Dask: cores, cluster, Slurm)
    studio export ... / export-set ...        stimulus export
    studio [--demo] [PROJECT]                 the studio window

Every subcommand is a module of this package (``SUBCOMMANDS``, a fixed list, so startup
does not depend on what else is installed) providing either ``add_parser(subparsers)``
(returning its parser) and ``run(args) -> int``, or ``register(subparsers)`` which sets
``func`` on its parsers. Modules import their heavy dependencies inside ``run`` so that
``studio --help`` is quick. Errors a user can cause (:class:`studio.errors.StudioError`)
print ``studio: error: <message>`` and exit with status 2, without a traceback; a failed
write exits with 1, an interruption with 130 (see :func:`main`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from collections.abc import Sequence

import studio
from studio.errors import Cancelled, FileWriteError, StudioError

#: Subcommand modules (``studio.cli.<name>``), in the order ``--help`` lists them.
SUBCOMMANDS: tuple[str, ...] = (
    "label",
    "build",
    "fit",
    "track",
    "track_set",
    "export",
    "export_set",
    "live",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="studio",
        description="Stimulus Studio: person-specific Active Appearance Models, tracking, "
        "manipulation and re-rendering of faces. Without a subcommand the studio window "
        "opens.",
    )
    parser.add_argument("--version", action="version", version=f"studio {studio.__version__}")
    parser.add_argument("--demo", action="store_true", help="open the window on the demo session")
    parser.add_argument("--project", metavar="FILE", help="open the window on this project")
    parser.add_argument("--screenshot", metavar="PNG", help=argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        mod = importlib.import_module(f"studio.cli.{name}")
        if hasattr(mod, "register"):
            mod.register(sub)
        else:
            p = mod.add_parser(sub)
            p.set_defaults(func=mod.run)
    return parser


def _subcommand_names(parser: argparse.ArgumentParser) -> set[str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return set(action.choices)
    return set()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``studio`` command; returns the exit status.

    Every failure ends in one line on stderr, never a traceback: ``studio: error: <file>:
    <problem>`` with status 2 for bad input (:class:`StudioError`), 1 for a failed write
    (:class:`FileWriteError` or any other ``OSError``, e.g. a full disk) and for an internal
    error (set ``STUDIO_DEBUG=1`` to see its traceback), 130 when interrupted (Ctrl-C).
    """
    try:
        return _main(argv)
    except (Cancelled, KeyboardInterrupt):
        newline = "\n" if getattr(sys.stderr, "isatty", lambda: False)() else ""
        print(f"{newline}studio: interrupted", file=sys.stderr)
        return 130
    except FileWriteError as e:
        print(f"studio: error: {e}", file=sys.stderr)
        return 1
    except StudioError as e:
        print(f"studio: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of our output went away (`studio ... | head`)
        with contextlib.suppress(OSError):
            sys.stderr.close()
        return 1
    except OSError as e:
        print(f"studio: error: {_os_error_line(e)}", file=sys.stderr)
        return 1
    except MemoryError:
        print("studio: error: out of memory", file=sys.stderr)
        return 1
    except Exception as e:  # a bug: one line, the traceback only on request
        if os.environ.get("STUDIO_DEBUG"):
            raise
        print(
            f"studio: error: internal error ({type(e).__name__}: {_first_line(e)}); "
            "run with STUDIO_DEBUG=1 for the details and please report it",
            file=sys.stderr,
        )
        return 1


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else ""


def _os_error_line(e: OSError) -> str:
    """``<file>: <problem>`` for an OSError that no reader or writer turned into a
    StudioError."""
    what = e.strerror or _first_line(e) or type(e).__name__
    where = e.filename if e.filename is not None else None
    if where is None:
        return f"{what} (an input or output file could not be read or written)"
    other = f" -> {e.filename2}" if getattr(e, "filename2", None) else ""
    return f"{where}{other}: {what}"


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    # `studio PROJECT`: a first argument that is no subcommand or option but a project file
    if argv and not argv[0].startswith("-") and argv[0] not in _subcommand_names(parser):
        argv = ["--project", *argv]
    args = parser.parse_args(argv)
    if args.command is None:
        return _gui(args)
    return int(args.func(args) or 0)


def _gui(args: argparse.Namespace) -> int:
    try:
        app = importlib.import_module("studio.qt.app")
    except ModuleNotFoundError as e:
        missing = e.name or ""
        if missing == "studio.qt.app" or missing.startswith(("PySide6", "pyqtgraph")):
            what = "the studio window is not available in this installation"
            print(
                f"studio: error: {what} ({e}); the subcommands work: studio --help", file=sys.stderr
            )
            return 2
        raise
    return int(app.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
