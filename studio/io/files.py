"""File helpers the readers, writers and records share: the content hash."""

from __future__ import annotations

import hashlib
from pathlib import Path

from studio.errors import StudioError

__all__ = ["file_sha256"]


def file_sha256(path: str | Path, chunk_size: int = 1 << 20) -> str:
    """SHA-256 of a file's contents as 64 lower-case hex digits (settings records, the
    project's arrays check).

    Raises
    ------
    StudioError
        If the file cannot be read (naming it).
    """
    path = Path(path)
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while block := f.read(chunk_size):
                digest.update(block)
    except FileNotFoundError:
        raise StudioError("file not found", path) from None
    except IsADirectoryError:
        raise StudioError("is a folder, not a file", path) from None
    except OSError as e:
        raise StudioError(f"cannot be read ({e.strerror or e})", path) from None
    return digest.hexdigest()
