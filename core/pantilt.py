"""The pan-tilt head's motion: one pitch axis swung or held, with rate and range limits.

The simulator's head is one of these; so is the setpoint a live vehicle's camera mount is sent
(:mod:`core.io.live`), which the mount then follows."""

from __future__ import annotations

import math

from core.config import PanTiltConfig
from core.types import TiltCommand

__all__ = ["PanTilt"]


class PanTilt:
    """A rate-limited, range-limited pitch head.

    ``mode`` "triangle" sweeps between the commanded min and max at the commanded rate, turning
    at each end; "hold" drives to the target and stays. The commanded rate is capped by the
    motor's ``max_rate_deg_s`` and every angle by the mechanical limits. Angles in rad.
    """

    def __init__(self, config: PanTiltConfig):
        self.mech_min_rad = math.radians(config.mech_min_deg)
        self.mech_max_rad = math.radians(config.mech_max_deg)
        self.max_rate_rad_s = math.radians(config.max_rate_deg_s)
        start = config.sweep_min_deg if config.mode == "triangle" else config.hold_deg
        self.angle_rad = self._clip(math.radians(start))
        self._direction = 1.0
        self.command(
            TiltCommand(
                t_s=0.0,
                mode=config.mode,
                min_rad=math.radians(config.sweep_min_deg),
                max_rad=math.radians(config.sweep_max_deg),
                rate_rad_s=math.radians(config.rate_deg_s),
                target_rad=math.radians(config.hold_deg),
            )
        )

    def _clip(self, angle: float) -> float:
        return min(max(angle, self.mech_min_rad), self.mech_max_rad)

    def command(self, command: TiltCommand) -> None:
        self.mode = command.mode
        self.min_rad = self._clip(command.min_rad)
        self.max_rad = self._clip(command.max_rad)
        self.target_rad = self._clip(command.target_rad)
        self.rate_rad_s = min(command.rate_rad_s, self.max_rate_rad_s)

    def step(self, dt_s: float) -> float:
        """Advance ``dt_s`` seconds; returns the new angle [rad]."""
        travel = self.rate_rad_s * dt_s
        if self.mode == "hold":
            error = self.target_rad - self.angle_rad
            self.angle_rad += max(-travel, min(travel, error))
            return self.angle_rad
        lo, hi = self.min_rad, self.max_rad
        if hi - lo < 1e-12:
            self.angle_rad += max(-travel, min(travel, lo - self.angle_rad))
            return self.angle_rad
        if self.angle_rad < lo:  # outside the sweep after a new command: enter it first
            moved = min(travel, lo - self.angle_rad)
            self.angle_rad, travel, self._direction = self.angle_rad + moved, travel - moved, 1.0
        elif self.angle_rad > hi:
            moved = min(travel, self.angle_rad - hi)
            self.angle_rad, travel, self._direction = self.angle_rad - moved, travel - moved, -1.0
        travel %= 2.0 * (hi - lo)  # whole round trips change nothing
        while travel > 0.0:
            goal = hi if self._direction > 0 else lo
            distance = abs(goal - self.angle_rad)
            if distance >= travel:
                self.angle_rad += self._direction * travel
                break
            self.angle_rad = goal
            travel -= distance
            self._direction = -self._direction
        return self.angle_rad
