"""The simulated vehicle's motion: the shared Fossen model, integrated finely, with disturbances.

The model is :func:`core.control.rov_model.make_dynamics`, the same function the MPC predicts
with; here it is integrated by RK4 at ``sim.physics_hz`` and driven by six thruster forces through
eq. 19, each saturated at ``rov.thruster_max_n``. Disturbances the controller does not know of:
a constant current (``sim.current_m_s``) and a random force held for one second
(``sim.force_noise_n``).
"""

from __future__ import annotations

import math

import numpy as np

from core.config import Config
from core.control.rov_model import N_STATES, make_dynamics, make_rk4_step, thrusts_to_wrench

__all__ = ["VehicleDynamics"]


class VehicleDynamics:
    """State x (12,) = (x, y, z, phi, theta, psi) in W and (u, v, w, p, q, r) in B."""

    def __init__(self, config: Config, *, start_m, start_yaw_rad: float, seed: int):
        self.dt_s = 1.0 / config.sim.physics_hz
        self.thruster_max_n = config.rov.thruster_max_n
        self._step = make_rk4_step(make_dynamics(config.rov), dt_s=self.dt_s)
        self.current_m_s = np.asarray(config.sim.current_m_s, dtype=float)
        self.force_noise_n = config.sim.force_noise_n
        self.rng = np.random.default_rng(seed)
        self.state = np.zeros(N_STATES)
        self.state[0:3] = start_m
        self.state[5] = start_yaw_rad
        self.thrusts_n = np.zeros(6)
        self._disturbance = np.zeros(6)
        self._disturbance_age_s = math.inf

    def set_thrusts(self, thrusts_n) -> bool:
        """Apply six thruster forces [N] (saturated here too). A non-finite set is refused and
        the thrusters go neutral; returns False then."""
        t = np.asarray(thrusts_n, dtype=float)
        if t.shape != (6,) or not np.all(np.isfinite(t)):
            self.thrusts_n = np.zeros(6)
            return False
        self.thrusts_n = np.clip(t, -self.thruster_max_n, self.thruster_max_n)
        return True

    def step(self) -> np.ndarray:
        """One integration step of ``dt_s``; returns the new state."""
        tau = thrusts_to_wrench(self.thrusts_n)
        if self.force_noise_n > 0.0:
            if self._disturbance_age_s >= 1.0:
                self._disturbance = np.concatenate([self.rng.normal(0.0, self.force_noise_n, 3), np.zeros(3)])
                self._disturbance_age_s = 0.0
            self._disturbance_age_s += self.dt_s
            tau = tau + self._disturbance
        x = np.asarray(self._step(self.state, tau, self.current_m_s)).ravel()
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"vehicle dynamics diverged from state {self.state}")
        # The surface: the vehicle floats with its centre at z = 0 and cannot rise further.
        if x[2] > 0.0:
            x[2] = 0.0
            x[8] = min(x[8], 0.0)
        self.state = x
        return x
