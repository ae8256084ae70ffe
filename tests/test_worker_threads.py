"""The suite's per-worker thread cap (tests/conftest.py): one OpenBLAS and one OpenCV thread
in each xdist worker, the libraries' own counts for tests marked ``blas_threads`` and in a
run without workers."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

import tests.conftest as suite
from studio.core.threads import blas_threads

UNDER_XDIST = bool(os.environ.get("PYTEST_XDIST_WORKER"))


@pytest.fixture
def openblas():
    np.dot(np.ones((4, 4)), np.ones(4))
    counts = blas_threads()
    if not counts:
        pytest.skip("no OpenBLAS library loaded")
    return counts


def test_a_worker_computes_on_one_thread(openblas):
    if not UNDER_XDIST:
        assert suite._NATURAL_BLAS == []  # nothing was capped
        pytest.skip("not an xdist worker: nothing is capped")
    assert openblas == [1] * len(openblas)
    assert cv2.getNumThreads() == 1
    assert len(suite._NATURAL_BLAS) == len(openblas)


@pytest.mark.blas_threads
def test_a_blas_threads_test_sees_the_counts_from_before_the_cap(openblas):
    if not UNDER_XDIST:
        pytest.skip("not an xdist worker: nothing is capped")
    assert openblas == suite._NATURAL_BLAS


def test_after_a_blas_threads_test_the_cap_is_back(openblas):
    if not UNDER_XDIST:
        pytest.skip("not an xdist worker: nothing is capped")
    assert openblas == [1] * len(openblas)
