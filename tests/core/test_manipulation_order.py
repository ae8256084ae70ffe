"""The order of the manipulation steps and the ramp's effect on both gains (issue 12).

``manipulate_frame`` documents: transfer -> (a copy or map: clamp) -> gains (times the
ramp) -> clamp (widened to hold the tracked values) -> fold guard. Expected values here
are written out by hand from that rule (and from the raised-cosine formula of the ramp),
never computed with the module's own helpers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from studio.core import manipulate as M
from studio.core.shape import similarity_from_pose

Q = similarity_from_pose(1.1, 2.0, 170.0, 140.0)


def _frame(model, settings, p, lam, t=0.0):
    state = M.prepare(model, settings)
    state.time_s = t
    return M.manipulate_frame(
        model, np.asarray(p, float), np.asarray(lam, float), Q, settings, state
    )


def _params(model, head):
    """(n,) zeros with ``head`` in the first modes."""

    def vec(n):
        v = np.zeros(n)
        v[: len(head)] = head
        return v

    return vec(model.n_shape_modes), vec(model.n_appearance_modes)


def test_a_tracked_face_beyond_the_limits_is_not_pulled_back(synthetic_model):
    """5 sd tracked, limit 3: at gain 0.5 half of it, 2.5 (the gain is not flattened by a
    clamp before it); at gain 1 exactly as tracked; at gain 2 no further out than it was
    tracked or than the limit's image (6)."""
    m = synthetic_model
    zero = np.zeros(m.n_shape_modes)
    _, lam = _params(m, [5.0, 2.0, -4.0, 0.5])
    out = _frame(m, M.Manipulation(appearance_gain=0.5, limit_sd=3.0), zero, lam)
    expect = np.zeros(m.n_appearance_modes)
    expect[:4] = [2.5, 1.0, -2.0, 0.25]
    np.testing.assert_array_equal(out[1], expect)
    np.testing.assert_array_equal(_frame(m, M.Manipulation(limit_sd=3.0), zero, lam)[1], lam)
    _, lam = _params(m, [7.0, 2.0, -4.0])
    out = _frame(m, M.Manipulation(appearance_gain=2.0, limit_sd=3.0), zero, lam)
    # 2 * [7, 2, -4] = [14, 4, -8], limited to [-6, 7] (7: as tracked), [-6, 6], [-6, 6]
    np.testing.assert_array_equal(out[1][:3], [7.0, 4.0, -6.0])


def test_limits_hold_after_the_gains(synthetic_model):
    """After the gains each mode is limited to ``+-limit_sd`` joined with the image of
    that interval under the gain (``+-max(1, |g|) * limit_sd`` for the appearance, whose
    gain is about the mean): a gain is not flattened by its own limit, the offsets (the
    sliders) cannot push past it."""
    m = synthetic_model
    _, lam = _params(m, [2.0, -1.0, 0.5, -2.5])
    s = M.Manipulation(appearance_gain=2.0, appearance_mode_offsets=[3.0, 0.0, 0.0, -3.0])
    out = _frame(m, s, np.zeros(m.n_shape_modes), lam)
    # 2 * [2, -1, 0.5, -2.5] + [3, 0, 0, -3] = [7, -2, 1, -8], limited to +-6
    np.testing.assert_array_equal(out[1][:4], [6.0, -2.0, 1.0, -6.0])
    s = M.Manipulation(appearance_gain=0.5, appearance_mode_offsets=[4.0, -5.0])
    out = _frame(m, s, np.zeros(m.n_shape_modes), lam)
    # 0.5 * [2, -1] + [4, -5] = [5, -5.5], limited to +-3 (the gain shrinks: limit_sd)
    np.testing.assert_array_equal(out[1][:2], [3.0, -3.0])


def test_offsets_are_added_after_the_gain(synthetic_model):
    m = synthetic_model
    _, lam = _params(m, [1.0, 1.0, 1.0])
    s = M.Manipulation(
        appearance_gain=0.5,
        appearance_mode_gains=[1.0, 4.0],
        appearance_mode_offsets=[1.0, 0.0, 2.0],
    )
    out = _frame(m, s, np.zeros(m.n_shape_modes), lam)
    # 0.5 * 1 + 1 = 1.5; 0.5 * 4 * 1 = 2; 0.5 * 1 + 2 = 2.5
    np.testing.assert_array_equal(out[1][:3], [1.5, 2.0, 2.5])


def test_shape_gain_is_linear_about_its_reference_after_the_limit(synthetic_model):
    """The shape gain scales about a fixed reference ``r`` (what gain 0 gives): at gain g,
    ``r + g * (p - r)``, also for a tracked face beyond ``+-limit_sd`` (not clamped
    first)."""
    m = synthetic_model
    lam = np.zeros(m.n_appearance_modes)
    p, _ = _params(m, [0.4, -0.3])
    r = _frame(m, M.Manipulation(shape_gain=0.0), p, lam)[0]
    assert np.array_equal(r, _frame(m, M.Manipulation(shape_gain=0.0), 0 * p, lam)[0])
    out = _frame(m, M.Manipulation(shape_gain=1.5), p, lam)[0]
    np.testing.assert_allclose(out, r + 1.5 * (p - r), rtol=0, atol=1e-12)
    # over the limit as tracked: 2.6 at limit 2, gain 0.5 halves it about r
    p[0] = 2.6
    out = _frame(m, M.Manipulation(shape_gain=0.5, limit_sd=2.0), p, lam)[0]
    np.testing.assert_allclose(out, r + 0.5 * (p - r), rtol=0, atol=1e-12)


def _ease(u):
    return 0.0 if u <= 0 else 1.0 if u >= 1 else (1 - math.cos(math.pi * u)) / 2


@pytest.mark.parametrize("t", [0.0, 1.0, 1.25, 1.5, 2.0, 2.6, 3.0, 5.0])
def test_the_ramp_multiplies_both_gains(synthetic_model, t):
    """A ramp from 0 to 1 over 2 s from 1 s: the appearance parameters are
    ``2 * ease((t - 1) / 2) * lambda`` at appearance gain 2, the shape's ``r + 1.5 * ease *
    (p - r)`` at shape gain 1.5 (``r``: the shape's gain-0 reference)."""
    m = synthetic_model
    p, lam = _params(m, [0.5, -0.4, 0.3])
    r = _frame(m, M.Manipulation(shape_gain=0.0), p, lam)[0]
    s = M.Manipulation(
        shape_gain=1.5, appearance_gain=2.0, ramp=M.Ramp(0.0, 1.0, duration_s=2.0, start_s=1.0)
    )
    out = _frame(m, s, p, lam, t)
    w = _ease((t - 1.0) / 2.0)
    np.testing.assert_allclose(out[1], 2.0 * w * lam, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out[0], r + 1.5 * w * (p - r), rtol=0, atol=1e-12)


def test_the_pipeline_ramps_at_frame_index_over_fps(synthetic_model):
    """Frame 15 at 10 fps is t = 1.5 s: a quarter of the way through the ramp above."""
    m = synthetic_model
    p, lam = _params(m, [0.5, -0.4, 0.3])
    s = M.Manipulation(appearance_gain=2.0, ramp=M.Ramp(0.5, 1.5, duration_s=2.0, start_s=1.0))
    pipe = M.ManipulationPipeline(m, s, fps=10.0)
    for i, t in ((0, 0.0), (15, 1.5), (25, 2.5), (40, 4.0)):
        out = pipe.step(i, p, lam, Q)
        r = 0.5 + (1.5 - 0.5) * _ease((t - 1.0) / 2.0)
        np.testing.assert_allclose(out.appearance_params, 2.0 * r * lam, rtol=1e-12, atol=1e-15)
