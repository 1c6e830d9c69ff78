"""ArduSub's stick conventions and frames (core.io.ardusub)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink import mavutil

from core.geometry import quat_from_euler
from core.io.ardusub import (
    MODES,
    NEUTRAL,
    Sticks,
    force_to_sticks,
    frd_to_flu_euler,
    max_force,
    mode_name,
    mode_number,
    ned_to_world,
    sticks_to_force,
    sticks_to_rc,
)

FULL = np.array([339.4, 339.4, 240.0, 141.1])
gains = st.floats(0.1, 1.0)
forces = st.lists(st.floats(-2000.0, 2000.0), min_size=4, max_size=4).map(np.array)


def test_the_modes_are_pymavlinks_table_for_a_submarine():
    assert {v: k for k, v in MODES.items()} == mavutil.mode_mapping_sub
    assert mode_number("manual") == 19 and mode_name(2) == "ALT_HOLD" and mode_name(99) == "MODE(99)"
    with pytest.raises(ValueError, match="unknown ArduSub mode 'LOITER'"):
        mode_number("LOITER")


def test_zero_force_is_neutral_and_500_is_the_throttle_neutral():
    sticks, saturated = force_to_sticks(np.zeros(4), gain=0.5, full_stick_force=FULL)
    assert sticks == NEUTRAL and sticks.neutral and (sticks.z == 500) and not saturated.any()
    assert sticks_to_rc(NEUTRAL, gain=0.5) == {"forward": 1500, "lateral": 1500, "throttle": 1500, "yaw": 1500}


def test_the_signs_at_the_boundary():
    """Forward, left, up, counter-clockwise in B: x > 0, y < 0 (starboard is +), z > 500, r < 0."""
    sticks, _ = force_to_sticks(np.array([50.0, 50.0, 50.0, 20.0]), gain=1.0, full_stick_force=FULL)
    assert sticks.x > 0 and sticks.y < 0 and sticks.z > 500 and sticks.r < 0


@given(forces, gains)
def test_sticks_give_back_the_force_within_one_step_or_the_saturation(u, gain):
    sticks, saturated = force_to_sticks(u, gain=gain, full_stick_force=FULL)
    back = sticks_to_force(sticks, gain=gain, full_stick_force=FULL)
    top = max_force(gain=gain, full_stick_force=FULL)
    step = top / np.array([1000.0, 1000.0, 500.0, 1000.0])
    expected = np.clip(u, -top, top)
    assert np.all(np.abs(back - expected) <= 0.5 * step + 1e-9)
    assert np.array_equal(saturated, np.abs(u) > top)


@given(st.integers(-1000, 1000), st.integers(-1000, 1000), st.integers(0, 1000), st.integers(-1000, 1000), gains)
def test_rc_pwm_is_joystick_cpps_formula_and_stays_in_1100_1900(x, y, z, r, gain):
    rc = sticks_to_rc(Sticks(x, y, z, r), gain=gain)
    assert all(1100 <= v <= 1900 for v in rc.values())
    assert rc["forward"] == int(x * 0.4 * gain + 1500)
    assert abs(rc["throttle"] - (1500 + (z - 500) * 0.8 * gain)) <= 1


@pytest.mark.parametrize("bad", [[math.nan, 0, 0, 0], [0, math.inf, 0, 0]])
def test_a_non_finite_force_never_becomes_sticks(bad):
    with pytest.raises(ValueError, match="u: must be finite"):
        force_to_sticks(np.array(bad, dtype=float), gain=0.5, full_stick_force=FULL)


def test_sticks_are_checked():
    with pytest.raises(ValueError, match=r"Sticks\.z: must be in 0\.\.1000"):
        Sticks(0, 0, -1, 0)
    with pytest.raises(ValueError, match=r"Sticks\.x: expected an integer"):
        Sticks(True, 0, 500, 0)
    with pytest.raises(ValueError, match="gain: must be in"):
        force_to_sticks(np.zeros(4), gain=0.0, full_stick_force=FULL)


@given(st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.1, 3.1))
def test_the_attitude_conversion_is_the_frame_change(roll, pitch, yaw):
    """R_W_B = T R_NED_FRD T with T = diag(1, -1, -1): the converted Euler angles give that matrix."""
    t = np.diag([1.0, -1.0, -1.0])

    def matrix(q):
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )

    r_ned = matrix(quat_from_euler(roll, pitch, yaw))
    r_w = matrix(quat_from_euler(*frd_to_flu_euler(roll, pitch, yaw)))
    assert np.allclose(r_w, t @ r_ned @ t, atol=1e-9)
    assert np.allclose(ned_to_world([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
