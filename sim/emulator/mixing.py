"""How ArduSub turns pilot input into thruster forces on a BlueROV2-style vectored frame, as pure
functions: RC PWM -> normalised input -> motor mix -> motor PWM -> thrust [N] -> the project's
thrusters.

Facts, from ArduSub's sources:

- ``ArduSub/joystick.cpp`` (``transform_manual_control_to_rc_override``): MANUAL_CONTROL axes become
  RC overrides (see :func:`core.io.ardusub.sticks_to_rc`).
- ``libraries/RC_Channel/RC_Channel.cpp`` (``norm_input``): an RC channel's input normalised to
  -1..1 about its trim, ``(pwm - trim) / (max - trim)`` above trim and ``(pwm - trim) / (trim - min)``
  below (RCn_MIN/TRIM/MAX 1100/1500/1900 on ArduSub).
- ``ArduSub/mode_manual.cpp``: MANUAL passes the normalised channels straight to the motors
  (``set_forward``, ``set_lateral``, ``set_throttle`` (bidirectional, -1..1 after
  ``get_throttle_bidirectional``), ``set_yaw`` times ``ACRO_YAW_P / ACRO_YAW_P`` = 1 by default,
  roll and pitch from the neutral roll/pitch channels).
- ``libraries/AP_Motors/AP_Motors6DOF.cpp``:

  - ``setup_motors`` case ``SUB_FRAME_VECTORED`` (FRAME_CONFIG 1, ArduSub's default,
    ``ArduSub/Parameters.cpp``): the factors of :data:`VECTORED_FACTORS`.
  - ``output_armed_stabilizing_vectored``: each motor gets ``rpy + linear`` where
    ``rpy = roll*Fr + pitch*Fp + yaw*Fy`` and ``linear = throttle*Ft + forward*Ff + lateral*Fl``,
    times MOT_n_DIRECTION, clamped to -1..1. There is NO normalisation on this frame (the
    ``rpt_max``/``yfl_max`` normalisation is only in ``output_armed_stabilizing_vectored_6dof``):
    a motor asked for more than 1 is clipped, so combined demands saturate per motor. The only
    coupling is the forward/vertical decoupling: with ``limit = max(0, 1 - FV_CPLNG_K * |throttle|)``
    (MOT_FV_CPLNG_K, default 1.0) the forward input of the "rear" vectored motors is clamped to
    +-limit, the rear ones being those whose ``forward_coupling_direction = {-1, -1, 1, 1, 0, 0}``
    has the sign of the forward input (motors 3, 4 going forward, 1, 2 going backwards).
  - ``calc_thrust_to_pwm``: ``PWM = 1500 + out * 400``, cast to int16 (truncation), clamped to
    MOT_PWM_MIN..MAX 1100..1900. Disarmed (``output_min``): every motor at 1500.

Thrust: the emulator makes a motor's force linear in its PWM offset, ``F = (PWM - 1500) / 400 *
rov.thruster_max_n``. This is a simplification of a Blue Robotics T200 (whose curve is non-linear,
asymmetric forward/reverse, and has a dead band of about +-25 us around 1500).

The map from ArduSub's motors to the project's thrusters (:mod:`core.control.rov_model`,
ALLOCATION_A / THRUSTER_K). A motor's positive output pushes, in ArduSub's FRD body frame, along
its factors: motor 1 (forward -1, lateral +1, yaw +1) pushes back and to starboard and turns
clockwise, which in the project's FLU frame is (-0.707, -0.707) with a clockwise (negative) yaw:
the project's thruster 2. Likewise motor 2 -> thruster 1, motor 3 -> thruster 4, motor 4 ->
thruster 3; motors 5 and 6 (throttle -1) are the vertical thrusters 5 and 6 (positive output
pushes down, as the project's positive t5, t6 do). Every direction is +1: the map is the
permutation :data:`MOTOR_TO_THRUSTER`. The project's model has no roll moment from the vertical
thrusters, so ArduSub's roll factors (+-1 on motors 5, 6) have no effect there; MANUAL's roll
input is neutral anyway.

With these, a single axis at full stick and gain g drives each of its thrusters at g *
thruster_max_n: surge and sway 4 * 0.707 * g * T, heave 2 * g * T, yaw 4 * 0.294 * g * T. That is
:func:`core.io.ardusub.sticks_to_force` with ``[live] full_stick_force`` = (2.828 T, 2.828 T, 2 T,
1.176 T): (339.4, 339.4, 240.0, 141.1) at T = 120 N, the defaults. The chain is linear (and equals
``sticks_to_force``) while no motor saturates (|forward| + |lateral| + |yaw| <= 1 in normalised
input) and the forward/vertical decoupling does not bite (|forward| <= 1 - FV_CPLNG_K * |throttle|).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.io.ardusub import RC_MAX_US, RC_MIN_US, RC_TRIM_US, Sticks, sticks_to_rc

__all__ = [
    "AXES",
    "FORWARD_COUPLING_DIRECTION",
    "FV_CPLNG_K_DEFAULT",
    "MOTOR_TO_THRUSTER",
    "VECTORED_FACTORS",
    "MotorInputs",
    "inputs_from_sticks",
    "mix_vectored",
    "motor_pwm",
    "motors_to_thrusters",
    "pwm_to_thrust",
    "rc_norm",
    "sticks_to_thrusts",
]

AXES = ("roll", "pitch", "yaw", "throttle", "forward", "lateral")
"""The columns of :data:`VECTORED_FACTORS`, in ``add_motor_raw_6dof``'s argument order."""

VECTORED_FACTORS = np.array(
    [
        # roll, pitch, yaw, throttle, forward, lateral
        [0.0, 0.0, 1.0, 0.0, -1.0, 1.0],  # motor 1
        [0.0, 0.0, -1.0, 0.0, -1.0, -1.0],  # motor 2
        [0.0, 0.0, -1.0, 0.0, 1.0, 1.0],  # motor 3
        [0.0, 0.0, 1.0, 0.0, 1.0, -1.0],  # motor 4
        [1.0, 0.0, 0.0, -1.0, 0.0, 0.0],  # motor 5
        [-1.0, 0.0, 0.0, -1.0, 0.0, 0.0],  # motor 6
    ]
)
"""AP_Motors6DOF.cpp ``setup_motors``, ``SUB_FRAME_VECTORED``: rows motors 1..6, columns :data:`AXES`."""
VECTORED_FACTORS.setflags(write=False)

FORWARD_COUPLING_DIRECTION = (-1, -1, 1, 1, 0, 0)
"""AP_Motors6DOF.cpp ``output_armed_stabilizing_vectored``: which motors' forward input the
forward/vertical decoupling limits (those whose sign matches the forward input's)."""

FV_CPLNG_K_DEFAULT = 1.0
"""MOT_FV_CPLNG_K's default (AP_Motors6DOF.cpp ``var_info``, ``FV_CPLNG_K``)."""

MOTOR_TO_THRUSTER = (2, 1, 4, 3, 5, 6)
"""The project's thruster (1-based, rows of ALLOCATION_A) that ArduSub's motor 1..6 drives, each
with direction +1 (see the module docstring)."""


def rc_norm(
    pwm_us: float, *, trim_us: float = RC_TRIM_US, min_us: float = RC_MIN_US, max_us: float = RC_MAX_US
) -> float:
    """``RC_Channel::norm_input``: an RC input [us] as -1..1 about its trim (RC_Channel.cpp)."""
    pwm = float(pwm_us)
    if not math.isfinite(pwm):
        raise ValueError(f"pwm_us: must be finite, got {pwm_us}")
    if pwm < trim_us:
        if min_us >= trim_us:
            return 0.0
        ret = (pwm - trim_us) / (trim_us - min_us)
    else:
        if max_us <= trim_us:
            return 0.0
        ret = (pwm - trim_us) / (max_us - trim_us)
    return min(max(ret, -1.0), 1.0)


@dataclass(frozen=True)
class MotorInputs:
    """The six normalised inputs AP_Motors6DOF mixes (each -1..1): FRD axes, throttle + up."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    throttle: float = 0.0
    forward: float = 0.0
    lateral: float = 0.0

    def __post_init__(self) -> None:
        for name in AXES:
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"MotorInputs.{name}: must be finite, got {value}")
            object.__setattr__(self, name, min(max(value, -1.0), 1.0))

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, name) for name in AXES])


def inputs_from_sticks(sticks: Sticks, *, gain: float, throttle_gain: float = 1.0) -> MotorInputs:
    """What MANUAL mode hands the motors for ``sticks`` (joystick.cpp -> RC overrides ->
    ``norm_input`` -> mode_manual.cpp); roll and pitch stay neutral (joystick.cpp sets their
    channels to 1500 plus the trims, which are zero unless a button moved them)."""
    rc = sticks_to_rc(sticks, gain=gain, throttle_gain=throttle_gain)
    return MotorInputs(
        yaw=rc_norm(rc["yaw"]),
        throttle=rc_norm(rc["throttle"]),
        forward=rc_norm(rc["forward"]),
        lateral=rc_norm(rc["lateral"]),
    )


def mix_vectored(
    inputs: MotorInputs,
    *,
    fv_coupling: float = FV_CPLNG_K_DEFAULT,
    motor_reverse: Sequence[float] = (1, 1, 1, 1, 1, 1),
) -> np.ndarray:
    """``output_armed_stabilizing_vectored``: the six motor outputs (-1..1), motors 1..6.

    ``fv_coupling`` is MOT_FV_CPLNG_K (0..1.5); ``motor_reverse`` MOT_1..6_DIRECTION (+-1)."""
    k = float(fv_coupling)
    if not (math.isfinite(k) and 0.0 <= k <= 1.5):
        raise ValueError(f"fv_coupling: must be in 0..1.5 (MOT_FV_CPLNG_K), got {fv_coupling}")
    reverse = np.asarray(motor_reverse, dtype=float)
    if reverse.shape != (6,) or not np.all(np.isin(reverse, (-1.0, 1.0))):
        raise ValueError(f"motor_reverse: expected six values of +1 or -1, got {list(motor_reverse)}")
    f = VECTORED_FACTORS
    limit = max(0.0, 1.0 - k * abs(inputs.throttle))
    out = np.zeros(6)
    for i in range(6):
        rpy = inputs.roll * f[i, 0] + inputs.pitch * f[i, 1] + inputs.yaw * f[i, 2]
        forward = inputs.forward
        direction = FORWARD_COUPLING_DIRECTION[i]
        if forward != 0.0 and direction != 0 and (forward < 0) == (direction < 0):
            forward = min(max(forward, -limit), limit)
        linear = inputs.throttle * f[i, 3] + forward * f[i, 4] + inputs.lateral * f[i, 5]
        out[i] = min(max(reverse[i] * (rpy + linear), -1.0), 1.0)
    return out


def motor_pwm(outputs: np.ndarray, *, armed: bool = True) -> np.ndarray:
    """``calc_thrust_to_pwm``: motor outputs (6,) -> PWM [us] (6,) ints, truncated toward zero as
    C's int16 conversion does, clamped to 1100..1900; all 1500 when disarmed (``output_min``)."""
    out = np.asarray(outputs, dtype=float)
    if out.shape != (6,) or not np.all(np.isfinite(out)):
        raise ValueError(f"outputs: expected six finite motor outputs, got {out.tolist()}")
    if not armed:
        return np.full(6, RC_TRIM_US, dtype=int)
    pwm = np.trunc(RC_TRIM_US + out * 400.0).astype(int)
    return np.clip(pwm, RC_MIN_US, RC_MAX_US)


def pwm_to_thrust(pwm_us: np.ndarray, *, thruster_max_n: float) -> np.ndarray:
    """Each motor's force [N] from its PWM: linear in the offset from 1500, +-``thruster_max_n``
    at 1100/1900 (a simplification of a T200, see the module docstring)."""
    top = float(thruster_max_n)
    if not (math.isfinite(top) and top > 0.0):
        raise ValueError(f"thruster_max_n: must be finite and > 0, got {thruster_max_n}")
    pwm = np.asarray(pwm_us, dtype=float)
    if pwm.shape != (6,) or not np.all(np.isfinite(pwm)):
        raise ValueError(f"pwm_us: expected six finite PWM values, got {pwm.tolist()}")
    out: np.ndarray = np.clip((pwm - RC_TRIM_US) / 400.0, -1.0, 1.0) * top
    return out


def motors_to_thrusters(motor_values: np.ndarray) -> np.ndarray:
    """ArduSub's motors 1..6 (6,) reordered as the project's thrusters 1..6 (:data:`MOTOR_TO_THRUSTER`)."""
    values = np.asarray(motor_values, dtype=float)
    if values.shape != (6,):
        raise ValueError(f"motor_values: expected shape (6,), got {values.shape}")
    out = np.zeros(6)
    for motor, thruster in enumerate(MOTOR_TO_THRUSTER):
        out[thruster - 1] = values[motor]
    return out


def sticks_to_thrusts(
    sticks: Sticks,
    *,
    gain: float,
    thruster_max_n: float,
    throttle_gain: float = 1.0,
    fv_coupling: float = FV_CPLNG_K_DEFAULT,
    armed: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """The whole MANUAL-mode chain for ``sticks``: ``(pwm_us (6,) motors 1..6, thrusts_n (6,) in
    the project's thruster order)``."""
    outputs = mix_vectored(inputs_from_sticks(sticks, gain=gain, throttle_gain=throttle_gain), fv_coupling=fv_coupling)
    pwm = motor_pwm(outputs, armed=armed)
    return pwm, motors_to_thrusters(pwm_to_thrust(pwm, thruster_max_n=thruster_max_n))
