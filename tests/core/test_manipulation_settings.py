"""The manipulation settings' values (studio.core.manipulate.Manipulation, Ramp, Smoothing):
validation, the canonical per-mode arrays, and the ramp's curve."""

import math

import numpy as np
import pytest

from studio.core.manipulate import Manipulation, Ramp, Smoothing, ease, ramp_value


def test_per_mode_arrays_are_kept_without_trailing_neutral_entries():
    m = Manipulation(shape_mode_gains=[1.0, 0.5, 1.0, 1.0], appearance_mode_offsets=[0, 2, 0])
    assert np.array_equal(m.shape_mode_gains, [1.0, 0.5])
    assert np.array_equal(m.appearance_mode_offsets, [0.0, 2.0])
    assert Manipulation(shape_mode_gains=[1, 1], shape_mode_offsets=[0.0]) == Manipulation()
    assert not m.shape_mode_gains.flags.writeable


def test_joint_limit_is_a_flag_or_a_radius():
    assert Manipulation(joint_limit=True).joint_limit is True
    assert Manipulation(joint_limit=np.bool_(False)).joint_limit is False
    assert Manipulation(joint_limit=2).joint_limit == 2.0
    for bad in ("yes", 0.0, -1.0, float("inf"), None):
        with pytest.raises(ValueError, match="joint_limit"):
            Manipulation(joint_limit=bad)


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"shape_gain": "big"}, "shape_gain must be a number, got 'big'"),
        ({"pose_gain": None}, "pose_gain must be a number"),
        ({"shape_gain": True}, "shape_gain must be a number, got True"),
        ({"appearance_gain": float("nan")}, "appearance_gain must be finite"),
        ({"limit_sd": 0}, "limit_sd must be > 0"),
        ({"shape_mode_offsets": [[1.0]]}, "shape_mode_offsets must be 1-D"),
        ({"appearance_mode_gains": [1.0, np.inf]}, "appearance_mode_gains must be finite"),
        ({"smoothing": (0.0, 1.0)}, "min_cutoff > 0"),
        ({"smoothing": {"min_cutoff": 1.0, "beta": -1.0}}, "beta >= 0"),
        ({"ramp": (0, 1, -1)}, "ramp duration_s must be >= 0"),
        ({"ramp": (0, 1, 2, float("nan"))}, "ramp start_s must be finite"),
    ],
)
def test_invalid_settings_are_refused_with_the_setting_named(bad, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("[", r"\[")):
        Manipulation(**bad)


def test_smoothing_and_ramp_from_tuples_and_dicts():
    m = Manipulation(smoothing=(2.0, 0.5), ramp={"from_gain": 0, "to_gain": 2, "duration_s": 3})
    assert m.smoothing == Smoothing(2.0, 0.5, 1.0)
    assert m.ramp == Ramp(0.0, 2.0, 3.0, 0.0)
    assert Manipulation.from_dict(m.to_dict()) == m
    assert m.to_dict()["ramp"] == {
        "from_gain": 0.0,
        "to_gain": 2.0,
        "duration_s": 3.0,
        "start_s": 0,
    }


def test_the_ramp_is_a_raised_cosine_from_its_start():
    r = Ramp(from_gain=0.5, to_gain=2.5, duration_s=4.0, start_s=1.0)
    assert ramp_value(r, 0.0) == 0.5 and ramp_value(r, 1.0) == 0.5
    assert ramp_value(r, 3.0) == pytest.approx(1.5)  # half way
    assert ramp_value(r, 2.0) == pytest.approx(0.5 + 2.0 * (1 - math.cos(math.pi / 4)) / 2)
    assert ramp_value(r, 5.0) == 2.5 and ramp_value(r, 100.0) == 2.5
    assert [ease(u) for u in (-1.0, 0.0, 0.5, 1.0, 2.0)] == [0.0, 0.0, pytest.approx(0.5), 1.0, 1.0]
