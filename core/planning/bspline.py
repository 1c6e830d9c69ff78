"""Uniform cubic B-splines: evaluation, derivatives, boundary conditions and fitting.

A curve is ``M >= 4`` control points ``Q`` (M, 3) [m] and a knot interval ``dt_s``. It has
``M - 3`` segments and runs over local time ``tau`` in [0, (M - 3) dt]. On segment ``s`` with
``u = tau / dt - s`` in [0, 1]::

    p(u) = [1, u, u^2, u^3] @ BASIS @ Q[s:s+4]

(the standard matrix form of the uniform cubic B-spline, e.g. Qin, "General matrix
representations for B-splines", 1998). Derivatives differentiate the power basis and divide by
``dt`` per order. The derivative curves are again B-splines on the finite differences of ``Q``:
velocity control points ``V_i = (Q_{i+1} - Q_i) / dt``, acceleration ``A_i = (V_{i+1} - V_i) / dt``;
the convex-hull property (the curve at any time is a convex combination of 4 consecutive control
points) then bounds the speed by ``max |V_i|``: the planner's feasibility terms work on those.

At a knot (u = 0 on segment s): ``p = (Q_s + 4 Q_{s+1} + Q_{s+2}) / 6``,
``v = (Q_{s+2} - Q_s) / (2 dt)``, ``a = (Q_s - 2 Q_{s+1} + Q_{s+2}) / dt^2``;
:func:`boundary_control_points` inverts these, :func:`fit` solves them in least squares.

The evaluation itself (``BASIS``, :func:`segment_weights`) is :mod:`core.spline`'s, the one that
:class:`core.types.Trajectory` samples with; this module adds the checks, the derivative control
points, the boundary conditions and the fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core import spline
from core.spline import BASIS, segment_weights
from core.types import as_array

__all__ = [
    "BASIS",
    "UniformBSpline",
    "boundary_control_points",
    "control_point_derivatives",
    "evaluate",
    "fit",
    "segment_weights",
]


def _check_points(name: str, q: npt.ArrayLike) -> np.ndarray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 4:
        raise ValueError(f"{name}: expected shape (M >= 4, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not math.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt_s: must be a finite number > 0, got {dt_s}")
    return dt


def _check_vec(name: str, value: npt.ArrayLike) -> np.ndarray:
    """A finite 3-vector as a writable float64 array, or a ValueError naming ``name``."""
    return np.array(as_array(name, value, (3,)))


def evaluate(control_points: npt.ArrayLike, dt_s: float, tau_s: npt.ArrayLike, *, derivative: int = 0) -> np.ndarray:
    """The ``derivative``-th time derivative (0 position [m], 1 velocity [m/s], 2 acceleration
    [m/s^2], 3 jerk [m/s^3]) at local times ``tau_s`` (N,) [s], clamped to [0, duration].
    Returns (N, 3)."""
    q = _check_points("control_points", control_points)
    dt = _check_dt(dt_s)
    tau = np.atleast_1d(np.asarray(tau_s, dtype=np.float64))
    if tau.ndim != 1 or not np.all(np.isfinite(tau)):
        raise ValueError(f"tau_s: expected finite values of shape (N,), got shape {tau.shape}")
    return spline.evaluate(q, dt, tau, derivative)


def control_point_derivatives(control_points: npt.ArrayLike, dt_s: float, order: int) -> np.ndarray:
    """The control points of the ``order``-th derivative curve: (M - order, 3) finite differences
    divided by dt**order (velocity, acceleration, jerk control points)."""
    q = _check_points("control_points", control_points)
    dt = _check_dt(dt_s)
    if order not in (1, 2, 3):
        raise ValueError(f"order: must be 1, 2 or 3, got {order}")
    return np.diff(q, n=order, axis=0) / dt**order


def boundary_control_points(
    position_m: npt.ArrayLike, velocity_m_s: npt.ArrayLike, acceleration_m_s2: npt.ArrayLike, dt_s: float
) -> np.ndarray:
    """The 3 control points (3, 3) that give a knot the state (p, v, a): the first three of a
    curve starting in that state (or, reversed in time, the last three of one ending in it)."""
    p = _check_vec("position_m", position_m)
    v = _check_vec("velocity_m_s", velocity_m_s)
    a = _check_vec("acceleration_m_s2", acceleration_m_s2)
    dt = _check_dt(dt_s)
    q1 = p - dt * dt * a / 6.0
    return np.stack([q1 - dt * v + dt * dt * a / 2.0, q1, q1 + dt * v + dt * dt * a / 2.0])


def fit(
    samples_m: npt.ArrayLike,
    dt_s: float,
    *,
    start_velocity_m_s: npt.ArrayLike = (0.0, 0.0, 0.0),
    start_acceleration_m_s2: npt.ArrayLike = (0.0, 0.0, 0.0),
    end_velocity_m_s: npt.ArrayLike = (0.0, 0.0, 0.0),
    end_acceleration_m_s2: npt.ArrayLike = (0.0, 0.0, 0.0),
    boundary_weight: float = 100.0,
) -> np.ndarray:
    """Control points (K + 2, 3) of the curve through ``samples_m`` (K >= 2, 3) taken at times
    ``k * dt_s``, with the given velocity and acceleration at both ends.

    K positions and 4 boundary derivatives give K + 4 equations for K + 2 unknowns; they are solved
    in least squares with the end positions and derivatives weighted by ``boundary_weight`` (so
    they hold to about 1/weight^2 of the residual, the interior samples are approximated)."""
    pts = np.asarray(samples_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ValueError(f"samples_m: expected shape (K >= 2, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("samples_m: contains non-finite values")
    dt = _check_dt(dt_s)
    vs = _check_vec("start_velocity_m_s", start_velocity_m_s)
    as_ = _check_vec("start_acceleration_m_s2", start_acceleration_m_s2)
    ve = _check_vec("end_velocity_m_s", end_velocity_m_s)
    ae = _check_vec("end_acceleration_m_s2", end_acceleration_m_s2)
    k = pts.shape[0]
    m = k + 2
    a = np.zeros((k + 4, m))
    b = np.zeros((k + 4, 3))
    rows = np.arange(k)
    a[rows, rows] = 1.0 / 6.0
    a[rows, rows + 1] = 4.0 / 6.0
    a[rows, rows + 2] = 1.0 / 6.0
    b[:k] = pts
    w = np.ones(k + 4)
    w[0] = w[k - 1] = boundary_weight
    # start velocity and acceleration (knot 0), end ones (knot k - 1)
    a[k, [0, 2]] = [-1.0 / (2.0 * dt), 1.0 / (2.0 * dt)]
    b[k] = vs
    a[k + 1, [0, 1, 2]] = [1.0 / dt**2, -2.0 / dt**2, 1.0 / dt**2]
    b[k + 1] = as_
    a[k + 2, [k - 1, k + 1]] = [-1.0 / (2.0 * dt), 1.0 / (2.0 * dt)]
    b[k + 2] = ve
    a[k + 3, [k - 1, k, k + 1]] = [1.0 / dt**2, -2.0 / dt**2, 1.0 / dt**2]
    b[k + 3] = ae
    w[k:] = boundary_weight
    # scale derivative rows to position units so that the weights mean the same thing
    w[k : k + 4 : 2] *= dt
    w[k + 1 : k + 4 : 2] *= dt * dt
    sol: np.ndarray = np.linalg.lstsq(a * w[:, None], b * w[:, None], rcond=None)[0]
    return sol


@dataclass(frozen=True)
class UniformBSpline:
    """A uniform cubic B-spline: ``control_points_m`` (M >= 4, 3) and knot interval ``dt_s``.
    Times are local, in [0, ``duration_s``] (clamped outside)."""

    control_points_m: np.ndarray
    dt_s: float

    def __post_init__(self) -> None:
        q = _check_points("control_points_m", self.control_points_m).copy()
        q.setflags(write=False)
        object.__setattr__(self, "control_points_m", q)
        object.__setattr__(self, "dt_s", _check_dt(self.dt_s))

    @property
    def duration_s(self) -> float:
        return (int(self.control_points_m.shape[0]) - 3) * self.dt_s

    def position(self, tau_s: npt.ArrayLike) -> np.ndarray:
        return evaluate(self.control_points_m, self.dt_s, tau_s, derivative=0)

    def velocity(self, tau_s: npt.ArrayLike) -> np.ndarray:
        return evaluate(self.control_points_m, self.dt_s, tau_s, derivative=1)

    def acceleration(self, tau_s: npt.ArrayLike) -> np.ndarray:
        return evaluate(self.control_points_m, self.dt_s, tau_s, derivative=2)

    def jerk(self, tau_s: npt.ArrayLike) -> np.ndarray:
        return evaluate(self.control_points_m, self.dt_s, tau_s, derivative=3)

    def derivative_control_points(self, order: int) -> np.ndarray:
        return control_point_derivatives(self.control_points_m, self.dt_s, order)
