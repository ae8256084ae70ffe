"""Shared fixtures: synthetic faces and models built from known parameters."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def synthetic_set():
    """20 synthetic training frames: (images, shapes, true params, face)."""
    from studio.core.synthetic import make_training_set

    return make_training_set(20, seed=1)


@pytest.fixture(scope="session")
def synthetic_model(synthetic_set):
    from studio.core.builder import build_aam

    images, shapes, _, face = synthetic_set
    return build_aam(images, shapes, face.template, person="synthetic")


@pytest.fixture(scope="session")
def synthetic_segmented_model(synthetic_set):
    from studio.core.builder import build_aam

    images, shapes, _, face = synthetic_set
    return build_aam(images, shapes, face.template, segmented=True, person="synthetic")


@pytest.fixture
def shared_video():
    """Path to a real development video, or skip when ../shared/data is absent."""

    def get(name: str) -> Path:
        p = SHARED_DATA / "video" / name
        if not p.exists():
            pytest.skip(f"development data {p} not present")
        return p

    return get
