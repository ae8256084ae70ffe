"""The limit policy (``Manipulation.limit_mode``) and settings of old files (issue 8, 7).

"gain" (the default): the gain is honoured, the limit bounds the offsets. "training": every
mode within ``+-limit_sd`` of the training data before and after the gains, the behaviour
before the gain limits existed (``git show 21103bd:studio/core/manipulate.py``). Expected
values are written out by hand, or computed by the old rule in this file (``_old_frame``),
never with the module's own gain or limit helpers.
"""

from __future__ import annotations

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


def _vec(n, head):
    v = np.zeros(n)
    v[: len(head)] = head
    return v


def test_limit_mode_is_validated_and_round_trips():
    assert M.Manipulation().limit_mode == "gain"
    assert M.LIMIT_MODES == ("gain", "training")
    m = M.Manipulation(limit_mode="training", gain_reference="mean")
    d = m.to_dict()
    assert d["limit_mode"] == "training" and d["gain_reference"] == "mean"
    assert M.Manipulation.from_dict(d) == m and m != M.Manipulation()
    with pytest.raises(ValueError, match="limit_mode must be 'gain' or 'training'"):
        M.Manipulation(limit_mode="paper")
    # at gain 1 either policy leaves an in-limit face as tracked
    assert m.is_identity and M.Manipulation(limit_mode="training").is_identity
    assert not M.Manipulation(limit_mode="training", shape_gain=2.0).is_identity


def test_training_keeps_every_mode_within_the_limit_at_gain_3(synthetic_model):
    """Appearance (about the mean, no fold guard): clamp to +-3, times 3, clamp to +-3,
    written out by hand; the tracked 5 sd is clamped before the gain too."""
    m = synthetic_model
    n_a = m.n_appearance_modes
    lam = _vec(n_a, [0.5, -0.75, 2.0, 5.0, -0.25])
    zero = np.zeros(m.n_shape_modes)
    s = M.Manipulation(appearance_gain=3.0, limit_mode="training")
    out = _frame(m, s, zero, lam)[1]
    # 3 * [0.5, -0.75, 2, 3 (5 clamped first), -0.25] = [1.5, -2.25, 6, 9, -0.75] -> +-3
    np.testing.assert_array_equal(out, _vec(n_a, [1.5, -2.25, 3.0, 3.0, -0.75]))
    # at gain 1 a face tracked beyond the limit is clamped back (the old behaviour)
    out = _frame(m, M.Manipulation(limit_mode="training"), zero, lam)[1]
    np.testing.assert_array_equal(out, _vec(n_a, [0.5, -0.75, 2.0, 3.0, -0.25]))
    # offsets cannot push past either: 3 * 0.5 + 4 = 5.5 -> 3
    s = M.Manipulation(appearance_gain=3.0, appearance_mode_offsets=[4.0], limit_mode="training")
    assert _frame(m, s, zero, lam)[1][0] == 3.0


def test_gain_honours_gain_3_where_training_clamps(synthetic_model):
    """The same tracked face under "gain": exactly 3 times (9 sd for the 3 sd mode)."""
    m = synthetic_model
    n_a = m.n_appearance_modes
    lam = _vec(n_a, [0.5, -0.75, 2.0, 3.0, -0.25])
    zero = np.zeros(m.n_shape_modes)
    out = _frame(m, M.Manipulation(appearance_gain=3.0, limit_mode="gain"), zero, lam)[1]
    np.testing.assert_array_equal(out, _vec(n_a, [1.5, -2.25, 6.0, 9.0, -0.75]))
    assert np.max(np.abs(out)) == 9.0


@pytest.mark.parametrize("reference", ["mean", "neutral"])
def test_training_bounds_the_shape_at_gain_3(synthetic_model, reference):
    """Random tracked faces, some modes beyond 3 sd: under "training" no shape or appearance
    mode leaves +-3 sd at gain 3 (with offsets pushing out); under "gain" some do."""
    m = synthetic_model
    rng = np.random.default_rng(5)
    worst_training = worst_gain = 0.0
    for _ in range(12):
        p = rng.normal(0.0, 1.6, m.n_shape_modes)
        lam = rng.normal(0.0, 1.6, m.n_appearance_modes)
        kw = dict(
            shape_gain=3.0,
            appearance_gain=3.0,
            shape_mode_offsets=[1.0, -1.0],
            gain_reference=reference,
        )
        a, b, _ = _frame(m, M.Manipulation(limit_mode="training", **kw), p, lam)
        worst_training = max(worst_training, np.max(np.abs(a)), np.max(np.abs(b)))
        a, b, _ = _frame(m, M.Manipulation(limit_mode="gain", **kw), p, lam)
        worst_gain = max(worst_gain, np.max(np.abs(a)), np.max(np.abs(b)))
    assert worst_training <= 3.0
    assert worst_gain > 4.0


def test_gain_mode_shape_gain_is_exact_about_the_neutral_face(synthetic_model):
    """Under "gain" the shape at gain 3 is ``n + 3 (p - n)`` with ``n`` what gain 0 gives,
    also where that reaches past 3 sd."""
    m = synthetic_model
    lam = np.zeros(m.n_appearance_modes)
    p = _vec(m.n_shape_modes, [0.3, -0.25])
    n = _frame(m, M.Manipulation(shape_gain=0.0), p, lam)[0]
    out = _frame(m, M.Manipulation(shape_gain=3.0), p, lam)[0]
    np.testing.assert_allclose(out, n + 3.0 * (p - n), rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- the old rule


def _old_frame(model, settings, p, lam, t):
    """The manipulation of 21103bd written out: clamp each mode to +-L (and the joint
    radius), ``g * p + offsets`` about the mean, clamp again, fold guard toward the mean
    by bisection of ``t * p``."""
    s = settings
    L = s.limit_sd
    guard = M.FoldGuard.for_model(model.shape, model.template)
    allowed = guard.problems(model.shape.instance(p))

    def limit(v):
        v = np.clip(v, -L, L)
        if s.joint_limit:
            r = M.chi2_radius(len(v), L) if s.joint_limit is True else float(s.joint_limit)
            norm = float(np.linalg.norm(v))
            if norm > r:
                v = v * (r / norm)
        return v

    def pad(a, n, fill):
        out = np.full(n, fill)
        out[: len(a)] = a
        return out

    ramp = 1.0 if s.ramp is None else M.ramp_value(s.ramp, t)
    ns, na = len(p), len(lam)
    p = limit(p)
    lam = limit(lam)
    p = s.shape_gain * ramp * pad(s.shape_mode_gains, ns, 1.0) * p + pad(
        s.shape_mode_offsets, ns, 0.0
    )
    lam = s.appearance_gain * ramp * pad(s.appearance_mode_gains, na, 1.0) * lam + pad(
        s.appearance_mode_offsets, na, 0.0
    )
    p = limit(p)
    lam = limit(lam)
    if guard.is_folded(model.shape.instance(p), allowed):
        lo, hi = 0.0, 1.0
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            if guard.is_folded(model.shape.instance(mid * p), allowed):
                hi = mid
            else:
                lo = mid
        p = lo * p
        _old_frame.guarded += 1
    return p, lam


_old_frame.guarded = 0


@pytest.mark.parametrize(
    "kw",
    [
        dict(shape_gain=3.0, appearance_gain=0.5),
        dict(shape_gain=1.0),
        dict(shape_gain=2.0, shape_mode_gains=[0.5, 2.0], shape_mode_offsets=[0.0, 1.5]),
        dict(shape_gain=1.5, appearance_gain=2.0, joint_limit=True, limit_sd=2.0),
        dict(shape_gain=2.5, joint_limit=3.5, ramp=(0.0, 1.0, 2.0)),
        dict(shape_gain=6.0, appearance_gain=-1.0),
    ],
)
def test_training_about_the_mean_is_the_old_manipulation_bit_for_bit(synthetic_model, kw):
    """``gain_reference="mean"``, ``limit_mode="training"`` (what an old file reads as)
    gives exactly the numbers the manipulation gave before the gain limits, frames beyond
    the limits and folded by the gain included."""
    m = synthetic_model
    rng = np.random.default_rng(11)
    s = M.Manipulation(gain_reference="mean", limit_mode="training", **kw)
    _old_frame.guarded = 0
    for i in range(10):
        p = rng.normal(0.0, 1.5, m.n_shape_modes)
        lam = rng.normal(0.0, 1.5, m.n_appearance_modes)
        p[i % len(p)] = 4.0 * (-1) ** i  # beyond the limits as tracked
        t = 0.3 * i
        got_p, got_lam, _ = _frame(m, s, p, lam, t)
        want_p, want_lam = _old_frame(m, s, p, lam, t)
        np.testing.assert_array_equal(got_p, want_p)
        np.testing.assert_array_equal(got_lam, want_lam)
    if kw.get("shape_gain") == 6.0:  # the fold guard's way back is covered too
        assert _old_frame.guarded > 0


def test_settings_of_old_files():
    """Without gain_reference: what the old code used (mean, training); with it (written
    by the first gain limits) the limit policy was "gain"; keys present are kept."""
    assert M.settings_of_old_file({"shape_gain": 2.0}) == {
        "shape_gain": 2.0,
        "gain_reference": "mean",
        "limit_mode": "training",
    }
    assert M.settings_of_old_file({"gain_reference": "neutral"}) == {
        "gain_reference": "neutral",
        "limit_mode": "gain",
    }
    assert M.settings_of_old_file({"limit_mode": "gain"}) == {
        "gain_reference": "mean",
        "limit_mode": "gain",
    }
    old = M.Manipulation.from_dict(M.settings_of_old_file({}))
    assert (old.gain_reference, old.limit_mode) == ("mean", "training")
