"""The document layer: the one model-and-session object every view shares, its commands
and undo stack, versioned atomic project files, autosave and crash recovery. No Qt."""

from studio.core.manipulate import Ramp, Smoothing  # the document's settings use the core's
from studio.document.autosave import (
    Autosaver,
    Recoverable,
    default_autosave_dir,
    discard_recoverable,
    find_recoverable,
    recover,
)
from studio.document.commands import Command, MacroCommand, UndoStack
from studio.document.document import (
    Clip,
    Document,
    Manipulation,
    ModelRef,
    Track,
    register_model_loader,
)
from studio.document.events import Event, EventEmitter
from studio.document.project import load_project, save_project

__all__ = [
    "Autosaver",
    "Clip",
    "Command",
    "Document",
    "Event",
    "EventEmitter",
    "MacroCommand",
    "Manipulation",
    "ModelRef",
    "Ramp",
    "Recoverable",
    "Smoothing",
    "Track",
    "UndoStack",
    "default_autosave_dir",
    "discard_recoverable",
    "find_recoverable",
    "load_project",
    "recover",
    "register_model_loader",
    "save_project",
]
