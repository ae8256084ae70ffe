"""Atomic file writes: write to a temporary file beside the target, fsync, then os.replace.

Every writer of the studio goes through :func:`atomic_path`, so a failed write (disk full,
a file-size limit) leaves the previous file byte-identical and raises one
:class:`~studio.errors.FileWriteError` naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from studio.errors import FileWriteError


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is left untouched. A failure
    to write (the disk full, a file-size limit, no permission: an ``OSError`` while making,
    writing, syncing or moving the temporary file) is raised as
    :class:`~studio.errors.FileWriteError` naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{path.name}.", suffix=suffix or ".tmp", dir=str(path.parent)
        )
        os.close(fd)
    except OSError as e:
        raise write_error(path, e) from None
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
        except OSError as e:
            # a write to the temporary file (no file name, or its own): name the target.
            # An OSError about another file (a reader's) passes unchanged.
            if isinstance(e, FileWriteError) or e.filename not in (None, str(tmp_path)):
                raise
            raise write_error(path, e) from None
        try:
            with open(tmp_path, "rb+") as f:
                os.fsync(f.fileno())
            # mkstemp makes 0600 files; give the result the permissions a plain open() would
            os.chmod(tmp_path, 0o666 & ~_umask())
            os.replace(tmp_path, path)
        except OSError as e:
            raise write_error(path, e) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


_WHY = {
    errno.EFBIG: "a file-size limit was reached",
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is exceeded",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "no permission to write there",
    errno.EPERM: "no permission to write there",
    errno.EISDIR: "a folder of that name is in the way",
    errno.EEXIST: "a file is in the way of its folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
}


def write_error(path: str | Path, e: OSError) -> FileWriteError:
    """The :class:`FileWriteError` for an ``OSError`` met while writing ``path``."""
    text = e.strerror or str(e) or type(e).__name__
    why = _WHY.get(e.errno)
    detail = f"{text}: {why}" if why else text
    return FileWriteError(
        f"cannot be written ({detail}); the previous file, if any, is unchanged", path, e.errno
    )


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write plain (non-object) arrays to an .npz atomically. Object arrays are refused."""
    for k, v in arrays.items():
        if np.asarray(v).dtype == object:
            raise TypeError(f"array {k!r} has dtype object; refusing to write pickled data")
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    write_bytes_atomic(path, buf.getvalue())
