"""dlib's 68-point predictor through studio.pipeline.autolandmark (skipped without it)."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core.template import RESOURCES, load_template
from studio.pipeline import autolandmark


def test_suits_only_the_ibug68_template():
    """The predictor's 68 points in iBUG order suit the iBUG-68 template (and only
    templates of that name and size): not 68 points of another order, nor a template that
    keeps the iBUG name with other points."""
    from studio.core.synthetic import face_layout
    from studio.core.template import delaunay_template

    assert autolandmark.suits_template(load_template("ibug68"))
    layout = face_layout()
    assert autolandmark.suits_template(delaunay_template(layout, name="iBUG68-retriangulated"))
    assert not autolandmark.suits_template(delaunay_template(layout, name="custom"))
    assert not autolandmark.suits_template(delaunay_template(layout, name="my-68-points"))
    assert not autolandmark.suits_template(delaunay_template(layout[:51], name="ibug51"))
    assert not autolandmark.suits_template(delaunay_template(layout[17:], name="ibug68"))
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
