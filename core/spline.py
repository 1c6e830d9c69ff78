"""Evaluation of uniform cubic B-splines: the one implementation behind ``Trajectory`` and planning.

A curve is ``M >= 4`` control points ``Q`` (M, 3) and a knot interval ``dt``; it has ``M - 3``
segments and runs over local time ``tau`` in [0, (M - 3) dt]. On segment ``s`` with
``u = tau / dt - s`` in [0, 1]::

    p(u) = [1, u, u^2, u^3] @ BASIS @ Q[s:s+4]

:class:`core.types.Trajectory` samples itself with these functions, and
:mod:`core.planning.bspline` builds its checked evaluation, fitting and boundary conditions on
them. This module depends on numpy alone, so that the message types need nothing of planning.
The functions here do not check their input: callers do.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["BASIS", "evaluate", "position_velocity", "segment_weights"]

BASIS = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0
"""Power-basis matrix of the uniform cubic B-spline. Rows: coefficients of u^0 .. u^3; columns:
the 4 control points of a segment."""


def segment_weights(u: npt.ArrayLike, derivative: int = 0) -> np.ndarray:
    """Weights (N, 4) on a segment's 4 control points at parameters ``u`` (N,) for the
    ``derivative``-th derivative with respect to u (divide by dt**derivative for time)."""
    u = np.atleast_1d(np.asarray(u, dtype=np.float64))
    one, zero = np.ones_like(u), np.zeros_like(u)
    if derivative == 0:
        powers = [one, u, u * u, u * u * u]
    elif derivative == 1:
        powers = [zero, one, 2.0 * u, 3.0 * u * u]
    elif derivative == 2:
        powers = [zero, zero, 2.0 * one, 6.0 * u]
    elif derivative == 3:
        powers = [zero, zero, zero, 6.0 * one]
    else:
        raise ValueError(f"derivative: must be 0, 1, 2 or 3, got {derivative}")
    return np.stack(powers, axis=1) @ BASIS


def _locate(n_seg: int, dt_s: float, tau_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(segment index (N,), parameter u (N,)) of local times ``tau_s``, clamped to [0, duration]."""
    x = np.clip(tau_s / dt_s, 0.0, float(n_seg))
    seg = np.minimum(x.astype(np.int64), n_seg - 1)
    return seg, x - seg


def evaluate(control_points: np.ndarray, dt_s: float, tau_s: np.ndarray, derivative: int = 0) -> np.ndarray:
    """The ``derivative``-th time derivative (N, 3) at local times ``tau_s`` (N,), clamped to
    [0, duration]. ``control_points`` (M >= 4, 3) float64, ``dt_s`` > 0, ``tau_s`` finite (N,)."""
    seg, u = _locate(control_points.shape[0] - 3, dt_s, tau_s)
    w = segment_weights(u, derivative) / dt_s**derivative
    out: np.ndarray = np.einsum("nk,nkd->nd", w, control_points[seg[:, None] + np.arange(4)])
    return out


def position_velocity(control_points: np.ndarray, dt_s: float, tau_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity (N, 3) at local times ``tau_s`` (N,), clamped to [0, duration]; the
    segments are looked up once for both."""
    seg, u = _locate(control_points.shape[0] - 3, dt_s, tau_s)
    window = control_points[seg[:, None] + np.arange(4)]  # (N, 4, 3)
    w_pos = segment_weights(u, 0)
    w_vel = segment_weights(u, 1) / dt_s
    return np.einsum("nk,nkd->nd", w_pos, window), np.einsum("nk,nkd->nd", w_vel, window)
