"""Compositor.region_bound: a box holding Compositor.region of the unmanipulated face, for
shapes that move, scale, cross their lips and leave the frame; a few px larger at most."""

from __future__ import annotations

import numpy as np
import pytest

from studio.core.render_video import RING_FRACTION
from studio.core.template import face_size
from studio.render.compositor import ComposeOptions, Compositor

W, H = 320, 240


@pytest.fixture(scope="module")
def comp(synthetic_model):
    c = Compositor(synthetic_model, (W, H), "cpu", ComposeOptions())
    yield c
    c.close()


def _shapes(model, rng, n):
    """Tracked-like shapes: the mean shape scaled, rotated, moved, noisy; some with the
    inner lips crossed (the lower above the upper), some partly or wholly off the frame."""
    strips = Compositor(model, (W, H), "cpu", ComposeOptions())._impl.mesh.strips
    base = model.base.base_points
    c0 = base.mean(0)
    for k in range(n):
        a = rng.uniform(-0.4, 0.4)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        s = rng.uniform(0.5, 2.5)
        centre = rng.uniform([-60, -60], [W + 60, H + 60]) if k % 4 == 3 else [W / 2, H / 2]
        pts = (base - c0) @ rot.T * s + centre + rng.normal(0, 1.5, base.shape)
        if strips is not None and k % 3 == 0:  # lips pressed past each other
            up, lo = strips.upper, strips.lower
            pts[up], pts[lo] = pts[lo].copy() + [0, 2.0], pts[up].copy() - [0, 2.0]
        yield pts


def test_the_bound_holds_the_region_of_the_tracked_face(comp, synthetic_model):
    rng = np.random.default_rng(11)
    crossed = 0
    strips = comp._impl.mesh.strips
    for pts in _shapes(synthetic_model, rng, 60):
        r = comp.region(pts, pts)
        b = comp.region_bound(pts)
        if strips is not None and not np.array_equal(strips.uncross(pts), pts):
            crossed += 1
        if r is None:
            continue
        assert b is not None
        assert b[0] <= r[0] and b[1] <= r[1] and r[2] <= b[2] and r[3] <= b[3], (r, b)
        # a few px more: the rays' slant, the 1 px of rounding; never the ring's reach again
        slack = 0.5 * RING_FRACTION * face_size(pts) + 3
        assert max(r[0] - b[0], r[1] - b[1], b[2] - r[2], b[3] - r[3]) <= slack
    assert strips is None or crossed > 0  # the uncrossing was exercised


def test_the_bound_of_a_face_off_the_frame_is_none_and_model_mode_is_the_frame(
    comp, synthetic_model
):
    pts = synthetic_model.base.base_points + [W + 500.0, 0.0]
    assert comp.region(pts, pts) is None and comp.region_bound(pts) is None
    m = Compositor(synthetic_model, (W, H), "cpu", ComposeOptions(mode="model"))
    try:
        assert m.region_bound(synthetic_model.base.base_points) == (0, 0, W, H)
    finally:
        m.close()
