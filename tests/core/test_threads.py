"""The process-wide BLAS thread cap (studio.core.threads)."""

import threading

import numpy as np
import pytest

from studio.core import threads
from studio.core.threads import (
    acquire_blas_limit,
    blas_threads,
    limit_blas_threads,
    release_blas_limit,
)

# the suite caps each xdist worker at one BLAS thread; these tests need the real counts
pytestmark = pytest.mark.blas_threads


@pytest.fixture
def openblas():
    """The thread counts before the test; skips where no OpenBLAS is loaded."""
    np.dot(np.ones((4, 4)), np.ones(4))  # numpy's BLAS is loaded by now
    import scipy.special  # noqa: F401  (and scipy's, which taking the cap loads)

    before = blas_threads()
    if not before:
        pytest.skip("no OpenBLAS library loaded")
    yield before
    assert blas_threads() == before
    assert threads._users == 0


def test_the_block_runs_capped_and_the_counts_come_back(openblas):
    with limit_blas_threads(1):
        assert blas_threads() == [1] * len(openblas)
    assert blas_threads() == openblas


def test_counts_come_back_after_an_error(openblas):
    with pytest.raises(RuntimeError), limit_blas_threads(1):
        raise RuntimeError("boom")
    assert blas_threads() == openblas


def test_nested_holders_keep_the_cap_until_the_last_leaves(openblas):
    acquire_blas_limit(1)
    with limit_blas_threads(2):  # a later holder's n is ignored while the cap is held
        assert blas_threads() == [1] * len(openblas)
    assert blas_threads() == [1] * len(openblas)  # the first holder still holds it
    release_blas_limit()
    assert blas_threads() == openblas


def test_acquire_and_release_on_different_threads(openblas):
    seen = []
    t = threading.Thread(target=lambda: (acquire_blas_limit(1), seen.append(blas_threads())))
    t.start()
    t.join()
    assert seen == [[1] * len(openblas)]
    release_blas_limit()


def test_a_release_without_a_holder_changes_nothing(openblas):
    release_blas_limit()
    assert threads._users == 0
    with limit_blas_threads(1):
        assert blas_threads() == [1] * len(openblas)


def test_a_cap_below_one_is_refused():
    with pytest.raises(ValueError, match=">= 1"):
        acquire_blas_limit(0)
    assert threads._users == 0


def test_the_cap_reaches_scipys_blas_loaded_after_numpys(tmp_path):
    """scipy loads its own OpenBLAS lazily; taking the cap loads it, so it is capped too."""
    import os
    import subprocess
    import sys

    code = """
import re, numpy
from studio.core import threads
def libs():
    return sorted(set(re.findall(r"(/\\S*openblas\\S*\\.so[\\w.\\-]*)",
                                 open("/proc/self/maps").read())))
before = libs()
threads.acquire_blas_limit(1)
during, capped = libs(), threads.blas_threads()
threads.release_blas_limit()
after = threads.blas_threads()
import scipy.special
print(len(before), len(during), len(libs()), capped, after)
"""
    env = {k: v for k, v in os.environ.items() if "NUM_THREADS" not in k}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.split(maxsplit=3)
    n_before, n_during, n_all = int(out[0]), int(out[1]), int(out[2])
    if n_all < 2:
        pytest.skip("scipy's OpenBLAS is not a separate library here")
    assert n_before == 1 and n_during == 2  # scipy's loaded by taking the cap
    capped, after = out[3].split("] ")
    assert capped + "]" == "[1, 1]"
    if (os.cpu_count() or 1) <= 32:  # OpenBLAS starts with one thread per core
        assert after.strip() == str([os.cpu_count() or 1] * 2)  # restored
