"""Errors a user can cause. Each message names the file (and line) and the problem."""

from __future__ import annotations

from pathlib import Path


class StudioError(Exception):
    """Base class for every error the studio reports to a user instead of a traceback."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f", line {line}"
            where += ": "
        super().__init__(where + message)
        self.problem = message


class LandmarkFileError(StudioError):
    """A landmark file is malformed or does not match the template."""


class TemplateError(StudioError):
    """A template is malformed, or two things built on different templates were combined."""


class ModelFileError(StudioError):
    """A model file is damaged, from another format version, or from another template."""


class VideoError(StudioError):
    """A video cannot be opened, is truncated, or a camera stopped delivering frames."""


class ProjectFileError(StudioError):
    """A project (session) file is damaged or from a newer version."""


class FileWriteError(StudioError, OSError):
    """A file could not be written (disk full, a file-size limit, no permission); the
    previous file at that path, if any, is unchanged. Also an ``OSError`` (``errno`` kept),
    so code that catches ``OSError`` around a write still does. The CLI exits with 1."""

    def __init__(self, message: str, path: str | Path | None = None, errno: int | None = None):
        super().__init__(message, path)
        self.errno = errno


class Cancelled(Exception):
    """A long job was cancelled by its caller."""
