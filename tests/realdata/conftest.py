"""The real-footage tier builds, tracks and exports a whole shared clip in one module
fixture: about 26 CPU seconds, but more than the suite's default pytest-timeout of 120 s of
wall time on a shared machine (it timed out in a two-worker run at load 20). These tests
get 600 s; a hang still fails with its stack."""

from __future__ import annotations

from pathlib import Path

import pytest

REALDATA_TIMEOUT = 600.0


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    for item in items:
        if here in item.path.parents and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(REALDATA_TIMEOUT))
