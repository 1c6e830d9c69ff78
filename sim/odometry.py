"""The simulated navigation: true pose and velocity corrupted as the scenario says.

``white``: independent Gaussian errors on x and y per sample (the paper's protocol; none on depth
and yaw, which a depth sensor and a compass measure well). ``drift``: a first-order Gauss-Markov
process on x and y with stationary std ``sigma_m`` and correlation time ``correlation_s``,
discretised exactly, so the stationary std holds at any rate. Body velocity (DVL-like) gets its
own small white noise. Everything draws from one seeded generator.
"""

from __future__ import annotations

import math

import numpy as np

from core.config import OdometryConfig
from core.geometry import quat_from_euler
from core.types import Odometry, Pose, Twist

__all__ = ["OdometrySensor"]


class OdometrySensor:
    def __init__(self, config: OdometryConfig, *, seed: int):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.error_xy_m = np.zeros(2)
        if config.noise == "drift" and config.sigma_m > 0.0:
            self.error_xy_m = self.rng.normal(0.0, config.sigma_m, 2)  # start in the stationary state
        self._last_t: float | None = None

    def measure(self, t_s: float, state: np.ndarray) -> Odometry:
        """An Odometry message at ``t_s`` from the true 12-state (eta in W, nu in B)."""
        c = self.config
        if c.noise == "white":
            self.error_xy_m = self.rng.normal(0.0, c.sigma_m, 2) if c.sigma_m > 0.0 else np.zeros(2)
        elif c.sigma_m > 0.0 and self._last_t is not None:
            a = math.exp(-(t_s - self._last_t) / c.correlation_s)
            self.error_xy_m = a * self.error_xy_m + c.sigma_m * math.sqrt(1.0 - a * a) * self.rng.normal(0.0, 1.0, 2)
        self._last_t = t_s
        position = np.array(state[0:3], dtype=float)
        position[:2] += self.error_xy_m
        quat = quat_from_euler(state[3], state[4], state[5])
        linear = np.array(state[6:9], dtype=float)
        if c.dvl_sigma_m_s > 0.0:
            linear = linear + self.rng.normal(0.0, c.dvl_sigma_m_s, 3)
        return Odometry(t_s=t_s, pose=Pose(position, quat), twist=Twist(linear, np.array(state[9:12], dtype=float)))
