"""dlib's 68-point predictor through studio.pipeline.autolandmark (skipped without it)."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core.template import RESOURCES, load_template
from studio.pipeline import autolandmark


def test_suits_only_the_ibug68_template():
    from studio.core.synthetic import face_template

    assert autolandmark.suits_template(load_template("ibug68"))
    t = face_template()
    assert autolandmark.suits_template(t) == (t.n_points == 68 and t.name.startswith("ibug"))
    assert "non-commercial" in autolandmark.LICENCE_NOTE


@pytest.mark.skipif(not autolandmark.available(), reason="dlib predictor not installed")
def test_astronaut_matches_the_shipped_landmarks():
    """resources/demo/astronaut.pts was made with this predictor (see its README)."""
    import skimage.data

    from studio.io.landmarks import read_landmarks

    found = autolandmark.detect_landmarks(skimage.data.astronaut())
    ref = read_landmarks(RESOURCES / "demo" / "astronaut.pts")
    assert len(found) == 1 and found[0].shape == (68, 2)
    assert np.abs(found[0] - ref).max() <= 3.0
    assert np.sqrt(((found[0] - ref) ** 2).sum(1)).mean() < 1.5


@pytest.mark.skipif(not autolandmark.available(), reason="dlib predictor not installed")
def test_no_face_no_landmarks():
    assert autolandmark.detect_landmarks(np.full((120, 160, 3), 90, np.uint8)) == []
