"""A process-wide cap on BLAS threads, for jobs whose matrix products are small.

OpenBLAS worker threads busy-wait after each call. The studio's per-frame products (a
projection, an instance) are small, so on a two-core machine those threads only compete
with decoding, encoding, capture and the GL driver: measured, they made an export twice as
slow on a loaded machine and raised the live loop's p95 latency from about 20 ms to 80 ms.
One thread loses nothing there.

The cap is reference counted: the first holder sets every loaded OpenBLAS library to ``n``
threads, the last one to leave restores the counts that were there before, so an export
and a live session running at once (or nested) do not undo each other's cap. While the
cap is held, a later holder's ``n`` is ignored.

Only OpenBLAS is controlled (numpy's and scipy's wheels ship it), through its own
``openblas_set_num_threads`` functions found in ``/proc/self/maps``; elsewhere (no OpenBLAS
loaded, no ``/proc``) everything here is a no-op. A library loaded after the cap is taken
would start with its own thread count, and scipy loads its OpenBLAS lazily (at the first
``scipy.special``, ``scipy.linalg``, ...), so taking the cap loads scipy's first when scipy
is installed.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import re
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["acquire_blas_limit", "blas_threads", "limit_blas_threads", "release_blas_limit"]

_LIB_RE = re.compile(r"(/\S*openblas\S*\.so[\w.\-]*)")
_NAMES = (
    "scipy_openblas_{}_num_threads64_",
    "openblas_{}_num_threads64_",
    "scipy_openblas_{}_num_threads",
    "openblas_{}_num_threads",
)


def _openblas_controls() -> list[tuple[Callable[[], int], Callable[[int], None]]]:
    """(get, set) thread-count functions of every OpenBLAS library loaded (Linux)."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    out = []
    for path in sorted(set(_LIB_RE.findall(maps))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _NAMES:
            get = getattr(lib, name.format("get"), None)
            put = getattr(lib, name.format("set"), None)
            if get is not None and put is not None:
                get.restype = ctypes.c_int
                get.argtypes = []
                put.argtypes = [ctypes.c_int]
                out.append((get, put))
                break
    return out


def _load_lazy_libraries() -> None:
    """Load scipy's OpenBLAS (a separate library from numpy's) so the cap reaches it."""
    try:
        importlib.import_module("scipy.special")
    except ImportError:  # pragma: no cover - scipy is a dependency
        pass


def blas_threads() -> list[int]:
    """Thread counts of the loaded OpenBLAS libraries, in library path order (may be empty)."""
    return [int(get()) for get, _ in _openblas_controls()]


_lock = threading.Lock()
_users = 0
_restore: list[tuple[Callable[[int], None], int]] = []


def acquire_blas_limit(n: int = 1) -> None:
    """Cap BLAS threads at ``n`` until the matching :func:`release_blas_limit`.

    For holders whose start and end are in different places (a live session acquires on
    its first frame and releases when it closes); otherwise use :func:`limit_blas_threads`.
    """
    global _users, _restore
    if int(n) < 1:
        raise ValueError(f"BLAS thread cap must be >= 1, got {n}")
    with _lock:
        _users += 1
        if _users > 1:
            return
        _load_lazy_libraries()
        controls = _openblas_controls()
        _restore = [(put, int(get())) for get, put in controls]
        for put, _ in _restore:
            put(int(n))


def release_blas_limit() -> None:
    """Leave the cap taken by :func:`acquire_blas_limit`; the last holder restores the counts."""
    global _users, _restore
    with _lock:
        if _users == 0:
            return
        _users -= 1
        if _users == 0:
            for put, k in _restore:
                put(k)
            _restore = []


@contextlib.contextmanager
def limit_blas_threads(n: int = 1) -> Iterator[None]:
    """Run the block with BLAS capped at ``n`` threads (restored afterwards)."""
    acquire_blas_limit(n)
    try:
        yield
    finally:
        release_blas_limit()
