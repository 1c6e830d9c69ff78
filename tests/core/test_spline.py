"""The one B-spline evaluation: the message type and the planner sample the same curve, bit for bit."""

import numpy as np

from core import spline
from core.planning import bspline
from core.types import Trajectory


def _curve(seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 2.0, (9, 3))


def test_position_velocity_is_evaluate_of_orders_0_and_1():
    q, dt = _curve(), 0.7
    tau = np.linspace(-0.5, 6 * dt + 0.5, 301)  # beyond both ends: clamped
    pos, vel = spline.position_velocity(q, dt, tau)
    np.testing.assert_array_equal(pos, spline.evaluate(q, dt, tau, 0))
    np.testing.assert_array_equal(vel, spline.evaluate(q, dt, tau, 1))
    np.testing.assert_array_equal(pos[0], spline.evaluate(q, dt, np.array([0.0]))[0])


def test_the_trajectory_and_the_planner_share_the_evaluation():
    q, dt = _curve(), 0.7
    traj = Trajectory(q, dt, t0_s=10.0)
    t = np.linspace(10.0, traj.t_end_s, 97)
    pos, vel, _ = traj.sample_many(t)
    np.testing.assert_array_equal(pos, bspline.evaluate(q, dt, t - 10.0))
    np.testing.assert_array_equal(vel[:-1], bspline.evaluate(q, dt, (t - 10.0)[:-1], derivative=1))
    np.testing.assert_array_equal(traj.end_m, bspline.evaluate(q, dt, [traj.duration_s])[0])
    assert bspline.BASIS is spline.BASIS and bspline.segment_weights is spline.segment_weights


def test_at_a_knot_the_weights_are_the_textbook_ones():
    np.testing.assert_allclose(spline.segment_weights([0.0], 0)[0], [1 / 6, 4 / 6, 1 / 6, 0.0])
    np.testing.assert_allclose(spline.segment_weights([0.0], 1)[0], [-0.5, 0.0, 0.5, 0.0])
    np.testing.assert_allclose(spline.segment_weights([0.0], 2)[0], [1.0, -2.0, 1.0, 0.0])
