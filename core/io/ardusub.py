"""ArduSub's conventions as plain functions: its flight modes, its MANUAL_CONTROL sticks and how
the vehicle scales them, and the frames it reports in.

Both ends of the live link use this one module: the topside (:mod:`core.io.mavlink_link`) turns
the NMPC's generalised force into sticks, and the emulator (:mod:`sim.emulator`) turns the sticks
back into thrust the way the vehicle does. The facts come from ArduSub's sources:

- ``ArduSub/joystick.cpp`` (``transform_manual_control_to_rc_override``): x, y and r run from
  -1000 to 1000 and become RC PWM ``1500 + axis * 0.4 * gain``; z runs from 0 to 1000 with 500
  neutral and becomes ``1500 + (z - 500) * 0.8 * gain * JS_THR_GAIN``; every channel is clamped to
  1100..1900 us. Override channels (0-based): 0 pitch, 1 roll, 2 throttle, 3 yaw, 4 forward,
  5 lateral. The gain starts at ``JS_GAIN_DEFAULT`` (0.5), within 0.1..1.0.
- pymavlink's ``mavutil.mode_mapping_sub``: the ``custom_mode`` numbers of the modes.

Sticks are in ArduSub's body frame FRD: x forward, y to starboard, z up (ascend above 500), r
clockwise seen from above. The project's body frame B is FLU with yaw counter-clockwise, so sway
and yaw change sign at this boundary. The world: ArduSub's local frame is NED; the project's W
is taken as North-West-Up on the same origin, so ``W = (n, -e, -d)``.

Forces: a normalised axis input ``n = (pwm - 1500) / 400`` in -1..1 produces ``n`` times the
vehicle's full-stick force on that axis (``[live] full_stick_force``, a calibration of the
vehicle: thrusters, frame and ESCs). So the stick for a force F at pilot gain g is
``1000 * F / (g * F_full)`` (x, r) and ``500 + 500 * F / (g * F_full)`` (z); at most ``g *
F_full`` can be asked for on each axis, and :func:`force_to_sticks` clamps to that and says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "MODES",
    "NEUTRAL",
    "RC_MAX_US",
    "RC_MIN_US",
    "RC_TRIM_US",
    "Sticks",
    "force_to_sticks",
    "frd_to_flu_euler",
    "frd_to_flu_vector",
    "max_force",
    "mode_name",
    "mode_number",
    "ned_to_world",
    "sticks_to_force",
    "sticks_to_rc",
    "world_to_ned",
]

MODES: dict[str, int] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "CIRCLE": 7,
    "SURFACE": 9,
    "POSHOLD": 16,
    "MANUAL": 19,
}
"""ArduSub's flight modes by name: the ``custom_mode`` of its HEARTBEAT and of a mode change."""

RC_MIN_US = 1100
RC_MAX_US = 1900
RC_TRIM_US = 1500


def mode_name(custom_mode: int) -> str:
    """The name of an ArduSub ``custom_mode`` (``"MODE(n)"`` for a number it does not have)."""
    for name, number in MODES.items():
        if number == custom_mode:
            return name
    return f"MODE({custom_mode})"


def mode_number(name: str) -> int:
    """The ``custom_mode`` of a mode name (case-insensitive); ValueError names the known ones."""
    key = str(name).strip().upper()
    if key not in MODES:
        raise ValueError(f"mode: unknown ArduSub mode {name!r} (known: {', '.join(MODES)})")
    return MODES[key]


@dataclass(frozen=True)
class Sticks:
    """One MANUAL_CONTROL's axes, in ArduSub's units: ``x`` forward, ``y`` to starboard and ``r``
    clockwise in -1000..1000; ``z`` up in 0..1000 with 500 neutral."""

    x: int = 0
    y: int = 0
    z: int = 500
    r: int = 0

    def __post_init__(self) -> None:
        for name, lo in (("x", -1000), ("y", -1000), ("z", 0), ("r", -1000)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"Sticks.{name}: expected an integer, got {value!r}")
            if not lo <= int(value) <= 1000:
                raise ValueError(f"Sticks.{name}: must be in {lo}..1000, got {value}")
            object.__setattr__(self, name, int(value))

    @property
    def neutral(self) -> bool:
        return self == NEUTRAL


NEUTRAL = Sticks()
"""Neutral sticks: what goes to the vehicle whenever autonomy is not engaged."""


def _check_gain(gain: float) -> float:
    g = float(gain)
    if not (math.isfinite(g) and 0.0 < g <= 1.0):
        raise ValueError(f"gain: must be in (0, 1], got {gain}")
    return g


def _check_full(full_stick_force: npt.ArrayLike) -> np.ndarray:
    full = np.asarray(full_stick_force, dtype=float)
    if full.shape != (4,):
        raise ValueError(f"full_stick_force: expected shape (4,), got {full.shape}")
    if not (np.all(np.isfinite(full)) and np.all(full > 0.0)):
        raise ValueError(f"full_stick_force: must be finite and > 0, got {full.tolist()}")
    return full


def max_force(*, gain: float, full_stick_force: npt.ArrayLike) -> np.ndarray:
    """The largest |force| (4,) [N, N, N, N m] the sticks can ask for on each axis of B at ``gain``."""
    return _check_gain(gain) * _check_full(full_stick_force)


def force_to_sticks(u: npt.ArrayLike, *, gain: float, full_stick_force: npt.ArrayLike) -> tuple[Sticks, np.ndarray]:
    """The sticks that ask the vehicle for the generalised force ``u`` (4,) = (surge N + forward,
    sway N + left, heave N + up, yaw N m + counter-clockwise) in B, at pilot ``gain``.

    Returns ``(sticks, saturated)``: ``saturated`` (4,) bool marks the axes clamped to what the
    sticks can ask (:func:`max_force`). A non-finite ``u`` raises ValueError: it must never reach
    the thrusters."""
    u = np.asarray(u, dtype=float)
    if u.shape != (4,):
        raise ValueError(f"u: expected shape (4,), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"u: must be finite, got {u.tolist()}")
    # normalised inputs on ArduSub's axes (forward, starboard, up, clockwise)
    n = np.array([u[0], -u[1], u[2], -u[3]]) / max_force(gain=gain, full_stick_force=full_stick_force)
    saturated = np.abs(n) > 1.0
    n = np.clip(n, -1.0, 1.0)
    sticks = Sticks(
        x=round(1000.0 * n[0]),
        y=round(1000.0 * n[1]),
        z=round(500.0 + 500.0 * n[2]),
        r=round(1000.0 * n[3]),
    )
    return sticks, saturated


def sticks_to_force(sticks: Sticks, *, gain: float, full_stick_force: npt.ArrayLike) -> np.ndarray:
    """The generalised force (4,) in B that ``sticks`` ask for at ``gain`` (the inverse of
    :func:`force_to_sticks` up to the sticks' integer steps)."""
    top = max_force(gain=gain, full_stick_force=full_stick_force)
    n = np.array([sticks.x / 1000.0, sticks.y / 1000.0, (sticks.z - 500) / 500.0, sticks.r / 1000.0])
    out: np.ndarray = np.array([n[0], -n[1], n[2], -n[3]]) * top
    return out


def sticks_to_rc(sticks: Sticks, *, gain: float, throttle_gain: float = 1.0) -> dict[str, int]:
    """The RC override PWM [us] ArduSub makes of ``sticks`` (``joystick.cpp``): forward, lateral,
    throttle and yaw, each clamped to 1100..1900."""
    g = _check_gain(gain)
    rpy = 0.4 * g
    thr = 0.8 * g * float(throttle_gain)

    def clamp(value: float) -> int:
        return int(min(max(int(value), RC_MIN_US), RC_MAX_US))  # C's int16 cast truncates

    return {
        "forward": clamp(sticks.x * rpy + RC_TRIM_US),
        "lateral": clamp(sticks.y * rpy + RC_TRIM_US),
        "throttle": clamp(sticks.z * thr + (RC_TRIM_US - 500.0 * thr)),
        "yaw": clamp(sticks.r * rpy + RC_TRIM_US),
    }


def ned_to_world(v: npt.ArrayLike) -> np.ndarray:
    """A point or vector in ArduSub's local NED (..., 3) in the project's W (North-West-Up)."""
    a = np.asarray(v, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"v: expected shape (..., 3), got {a.shape}")
    out: np.ndarray = a * np.array([1.0, -1.0, -1.0])
    return out


def world_to_ned(v: npt.ArrayLike) -> np.ndarray:
    """A point or vector in W (..., 3) in NED (its own inverse: the same sign flips)."""
    return ned_to_world(v)


def frd_to_flu_vector(v: npt.ArrayLike) -> np.ndarray:
    """A body vector (velocity, angular rate) from ArduSub's FRD into the project's B (FLU)."""
    return ned_to_world(v)


def frd_to_flu_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """ArduSub's ATTITUDE (Z-Y-X Euler of FRD in NED) as Z-Y-X Euler of B (FLU) in W (NWU):
    roll stays, pitch and yaw change sign (conjugation by diag(1, -1, -1))."""
    return float(roll_rad), -float(pitch_rad), -float(yaw_rad)
