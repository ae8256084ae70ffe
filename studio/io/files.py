"""File helpers the readers, writers and records share: the content hash, a checked
``.npz`` reader."""

from __future__ import annotations

import hashlib
import io
import struct
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from studio.errors import StudioError

__all__ = ["file_sha256", "read_npz", "same_file"]


def file_sha256(
    path: str | Path, chunk_size: int = 1 << 20, stop: Callable[[], bool] | None = None
) -> str | None:
    """SHA-256 of a file's contents as 64 lower-case hex digits (settings records, the
    project's arrays check). ``stop``: asked before each block; when it answers True the
    hashing ends and None is returned (a hash computed beside other work that failed).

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
                if stop is not None and stop():
                    return None
                digest.update(block)
    except FileNotFoundError:
        raise StudioError("file not found", path) from None
    except IsADirectoryError:
        raise StudioError("is a folder, not a file", path) from None
    except OSError as e:
        raise StudioError(f"cannot be read ({e.strerror or e})", path) from None
    return digest.hexdigest()


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` name one file: the same inode where both exist (a link, a
    path with ``..``), else the same absolute path (``a`` need not exist yet)."""
    import os

    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


#: What reading a damaged ``.npz`` can raise, from the zip layer (bad zip, CRC, truncation),
#: zlib (a flipped byte in a deflate stream), or numpy's ``.npy`` header parser (a header
#: that asks for a huge or impossible array).
_ARCHIVE_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    OSError,
    ValueError,
    KeyError,
    struct.error,
    NotImplementedError,
    UnicodeDecodeError,
    OverflowError,
    MemoryError,
    SyntaxError,
)


def read_npz(
    source: str | Path | bytes,
    error: type[StudioError] = StudioError,
    path: str | Path | None = None,
) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive, each member's CRC checked, no pickles.

    Parameters
    ----------
    source : the file, or its bytes (then ``path`` names it in messages)
    error : the :class:`StudioError` subclass raised for a damaged archive

    Returns
    -------
    dict of member name (without ``.npy``) to array

    Raises
    ------
    error
        Not a zip archive, truncated, a CRC or zlib error, a member that is not a plain
        ``.npy`` array (an object array is refused, never unpickled); the message names the
        file and says what is wrong.
    """
    where = Path(path) if path is not None else (None if isinstance(source, bytes) else source)
    if isinstance(source, bytes):
        data = source
    else:
        try:
            data = Path(source).read_bytes()
        except FileNotFoundError:
            raise error("file not found", where) from None
        except IsADirectoryError:
            raise error("is a folder, not a file", where) from None
        except OSError as e:
            raise error(f"cannot be read ({e.strerror or e})", where) from None
    if not data:
        raise error("the file is empty", where)
    out: dict[str, np.ndarray] = {}
    name = ""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            for info in zf.infolist():
                name = info.filename
                member = zf.read(info)  # reads to the end: the CRC is checked
                key = name[: -len(".npy")] if name.endswith(".npy") else name
                out[key] = np.lib.format.read_array(io.BytesIO(member), allow_pickle=False)
    except _ARCHIVE_ERRORS as e:
        inside = f" (member {name!r})" if name else ""
        raise error(f"damaged archive{inside}: {_describe(e)}", where) from None
    return out


def _describe(e: BaseException) -> str:
    """A short, one-line description of an archive error."""
    if isinstance(e, MemoryError):
        return "an array header asks for more memory than there is"
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    kind = {
        zipfile.BadZipFile: "not a valid zip archive",
        zlib.error: "compressed data is corrupt",
        EOFError: "the file ends early (truncated)",
    }
    for cls, word in kind.items():
        if isinstance(e, cls):
            return f"{word} ({text})" if text else word
    if isinstance(e, ValueError) and "pickle" in text.lower():
        return "holds an object array (pickled data), which is never loaded"
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
