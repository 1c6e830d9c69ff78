"""ArduSub's vectored-frame mixing, and the golden test of the whole chain: sticks -> RC -> motor
mix -> PWM -> thrust -> the project's wrench equals core.io.ardusub.sticks_to_force with the
default [live] full_stick_force."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.config import LiveConfig, RovConfig
from core.control.rov_model import ALLOCATION_A, THRUSTER_K, thrusts_to_wrench
from core.io.ardusub import NEUTRAL, Sticks, sticks_to_force
from sim.emulator.mixing import (
    MOTOR_TO_THRUSTER,
    VECTORED_FACTORS,
    MotorInputs,
    inputs_from_sticks,
    mix_vectored,
    motor_pwm,
    motors_to_thrusters,
    pwm_to_thrust,
    rc_norm,
    sticks_to_thrusts,
)

T = RovConfig().thruster_max_n
FULL = LiveConfig().full_stick_force


def _wrench4(thrusts):
    w = thrusts_to_wrench(thrusts)
    return np.array([w[0], w[1], w[2], w[5]])


@st.composite
def linear_region(draw):
    """Sticks and a gain for which no motor saturates and the forward/vertical decoupling does
    not bite (|forward| + |lateral| + |yaw| <= 1 and |forward| + |throttle| <= 1, normalised)."""
    gain = draw(st.floats(0.1, 1.0))
    x, y, r = (draw(st.integers(-1000, 1000)) for _ in range(3))
    dz = draw(st.integers(-500, 500))
    horizontal = gain * (abs(x) + abs(y) + abs(r)) / 1000.0
    if horizontal > 0.98:
        scale = 0.98 / horizontal
        x, y, r = int(x * scale), int(y * scale), int(r * scale)
    room = 0.98 - gain * abs(x) / 1000.0
    if gain * abs(dz) / 500.0 > room:
        dz = int(dz * room / (gain * abs(dz) / 500.0))
    return Sticks(x=x, y=y, z=500 + dz, r=r), gain


@given(linear_region())
def test_golden_chain_sticks_to_wrench_equals_sticks_to_force(case):
    sticks, gain = case
    _, thrusts = sticks_to_thrusts(sticks, gain=gain, thruster_max_n=T)
    emulated = _wrench4(thrusts)
    expected = sticks_to_force(sticks, gain=gain, full_stick_force=FULL)
    # rounding: each RC channel and each motor PWM truncates to whole microseconds (C's int16),
    # so each thruster is off by less than (3 + 1) us * T / 400 us; the defaults are printed to 0.1
    per_thruster = 4.0 / 400.0 * T
    bound = np.abs(THRUSTER_K) @ np.full(6, per_thruster)
    tol = np.array([bound[0], bound[1], bound[2], bound[5]]) + 0.05
    assert np.all(np.abs(emulated - expected) <= tol), (sticks, gain, emulated, expected)


def test_the_default_full_stick_force_is_what_one_full_axis_gives_through_the_mixer():
    for axis, sticks in enumerate(
        (Sticks(x=1000), Sticks(y=-1000), Sticks(z=1000), Sticks(r=-1000))  # + forward, left, up, ccw
    ):
        _, thrusts = sticks_to_thrusts(sticks, gain=1.0, thruster_max_n=T)
        wrench = _wrench4(thrusts)
        assert wrench[axis] == pytest.approx(FULL[axis], abs=0.05)
        others = np.delete(wrench, axis)
        assert np.allclose(others, 0.0, atol=1e-9)


def test_the_vectored_factors_are_ardusubs():
    # AP_Motors6DOF.cpp, SUB_FRAME_VECTORED: (roll, pitch, yaw, throttle, forward, lateral)
    assert VECTORED_FACTORS.tolist() == [
        [0, 0, 1, 0, -1, 1],
        [0, 0, -1, 0, -1, -1],
        [0, 0, -1, 0, 1, 1],
        [0, 0, 1, 0, 1, -1],
        [1, 0, 0, -1, 0, 0],
        [-1, 0, 0, -1, 0, 0],
    ]


def test_the_motor_map_sends_each_motor_to_the_thruster_that_pushes_the_same_way():
    """Motor i's factors (forward, lateral to starboard, yaw clockwise, throttle up) in FRD are
    the project's ALLOCATION_A row of its thruster in FLU (sway and yaw change sign)."""
    for motor, thruster in enumerate(MOTOR_TO_THRUSTER):
        yaw, throttle, forward, lateral = VECTORED_FACTORS[motor, [2, 3, 4, 5]]
        flu = np.array([forward, -lateral, throttle, -yaw])
        assert np.array_equal(flu, ALLOCATION_A[thruster - 1]), (motor + 1, thruster)
    assert sorted(MOTOR_TO_THRUSTER) == [1, 2, 3, 4, 5, 6]


def test_combined_demands_clip_per_motor_without_normalisation():
    # full forward and full yaw at gain 1: motors 1 and 3 ask for 0, 2 and 4 for -2 and 2 -> clipped
    outputs = mix_vectored(MotorInputs(forward=1.0, yaw=1.0))
    assert outputs.tolist() == [0.0, -1.0, 0.0, 1.0, 0.0, 0.0]
    _, thrusts = sticks_to_thrusts(Sticks(x=1000, r=1000), gain=1.0, thruster_max_n=T)
    assert np.all(np.abs(thrusts) <= T)
    linear = sticks_to_force(Sticks(x=1000, r=1000), gain=1.0, full_stick_force=FULL)
    assert _wrench4(thrusts)[0] < linear[0] - 1.0  # saturation costs surge


def test_forward_vertical_decoupling_limits_the_rear_motors():
    # going forward the rear motors are 3, 4 (direction +1): limited to 1 - K |throttle| = 0.5
    out = mix_vectored(MotorInputs(forward=0.8, throttle=0.5))
    assert out[:4].tolist() == pytest.approx([-0.8, -0.8, 0.5, 0.5])
    out = mix_vectored(MotorInputs(forward=-0.8, throttle=0.5))
    assert out[:4].tolist() == pytest.approx([0.5, 0.5, -0.8, -0.8])
    assert mix_vectored(MotorInputs(forward=0.8, throttle=0.5), fv_coupling=0.0)[2] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="MOT_FV_CPLNG_K"):
        mix_vectored(MotorInputs(), fv_coupling=2.0)


def test_pwm_is_truncated_clamped_and_neutral_when_disarmed():
    assert motor_pwm(np.array([0.5, -0.5, 0.00249, -0.00249, 2.0, -2.0])).tolist() == [
        1700,
        1300,
        1500,
        1499,
        1900,
        1100,
    ]
    assert motor_pwm(np.ones(6), armed=False).tolist() == [1500] * 6
    assert pwm_to_thrust(np.array([1900, 1100, 1500, 1700, 1300, 1600]), thruster_max_n=T).tolist() == pytest.approx(
        [T, -T, 0.0, T / 2, -T / 2, T / 4]
    )
    with pytest.raises(ValueError, match="outputs"):
        motor_pwm(np.array([np.nan, 0, 0, 0, 0, 0]))


def test_rc_norm_is_about_the_trim():
    assert rc_norm(1500) == 0.0
    assert rc_norm(1900) == 1.0
    assert rc_norm(1100) == -1.0
    assert rc_norm(1700) == 0.5
    assert rc_norm(2100) == 1.0
    with pytest.raises(ValueError, match="pwm_us"):
        rc_norm(float("nan"))


def test_neutral_sticks_make_no_thrust_and_the_vertical_motors_push_up_on_z():
    pwm, thrusts = sticks_to_thrusts(NEUTRAL, gain=0.5, thruster_max_n=T)
    assert pwm.tolist() == [1500] * 6
    assert np.all(thrusts == 0.0)
    inputs = inputs_from_sticks(Sticks(z=1000), gain=0.5)
    assert inputs.throttle == pytest.approx(0.5)
    pwm, thrusts = sticks_to_thrusts(Sticks(z=1000), gain=0.5, thruster_max_n=T)
    assert pwm.tolist() == [1500, 1500, 1500, 1500, 1300, 1300]  # throttle factor -1
    assert _wrench4(thrusts)[2] == pytest.approx(T)  # two thrusters at half: up


@given(st.lists(st.floats(-1e3, 1e3), min_size=6, max_size=6))
def test_motors_to_thrusters_is_a_permutation(values):
    out = motors_to_thrusters(np.array(values))
    assert sorted(out.tolist()) == sorted(values)
    assert out[1] == values[0] and out[0] == values[1] and out[3] == values[2] and out[2] == values[3]
