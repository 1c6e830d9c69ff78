"""Uniform cubic B-splines: derivatives, continuity, boundary conditions and fitting."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.planning import bspline
from core.types import Trajectory

control_points = st.integers(min_value=4, max_value=12).flatmap(
    lambda m: arrays(np.float64, (m, 3), elements=st.floats(-5.0, 5.0, allow_nan=False, width=64))
)
knot_intervals = st.floats(0.2, 2.0)


@settings(max_examples=80, deadline=None)
@given(control_points, knot_intervals, st.floats(0.02, 0.98))
def test_numerical_derivatives_match_the_analytic_ones(q, dt, frac):
    duration = (q.shape[0] - 3) * dt
    t = frac * duration
    h = 1e-5 * dt
    for order in (1, 2, 3):
        lower = bspline.evaluate(q, dt, [t - h, t + h], derivative=order - 1)
        numeric = (lower[1] - lower[0]) / (2 * h)
        analytic = bspline.evaluate(q, dt, [t], derivative=order)[0]
        # jerk is piecewise constant: skip a central difference straddling a knot
        if order == 3 and int((t - h) / dt) != int((t + h) / dt):
            continue
        scale = 1.0 + np.abs(analytic).max()
        np.testing.assert_allclose(numeric, analytic, atol=2e-4 * scale / dt**order)


@settings(max_examples=80, deadline=None)
@given(control_points, knot_intervals)
def test_position_velocity_and_acceleration_are_continuous_across_knots(q, dt):
    m = q.shape[0]
    eps = 1e-9 * dt
    for knot in range(1, m - 3):
        t = knot * dt
        for order in (0, 1, 2):
            left, right = bspline.evaluate(q, dt, [t - eps, t + eps], derivative=order)
            np.testing.assert_allclose(left, right, atol=1e-6 * (1 + np.abs(q).max()) / dt**order)


@settings(max_examples=60, deadline=None)
@given(control_points, knot_intervals)
def test_the_speed_never_exceeds_the_largest_velocity_control_point(q, dt):
    v_cp = np.linalg.norm(bspline.control_point_derivatives(q, dt, 1), axis=1).max()
    a_cp = np.linalg.norm(bspline.control_point_derivatives(q, dt, 2), axis=1).max()
    t = np.linspace(0.0, (q.shape[0] - 3) * dt, 400)
    assert np.linalg.norm(bspline.evaluate(q, dt, t, derivative=1), axis=1).max() <= v_cp * (1 + 1e-9) + 1e-12
    assert np.linalg.norm(bspline.evaluate(q, dt, t, derivative=2), axis=1).max() <= a_cp * (1 + 1e-9) + 1e-12


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (3, 3), elements=st.floats(-3.0, 3.0)), knot_intervals)
def test_boundary_control_points_give_the_requested_state(state, dt):
    p, v, a = state
    q = np.concatenate([bspline.boundary_control_points(p, v, a, dt), [[9.0, 9.0, 9.0]]])
    np.testing.assert_allclose(bspline.evaluate(q, dt, [0.0])[0], p, atol=1e-9)
    np.testing.assert_allclose(bspline.evaluate(q, dt, [0.0], derivative=1)[0], v, atol=1e-9)
    np.testing.assert_allclose(bspline.evaluate(q, dt, [0.0], derivative=2)[0], a, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(control_points, knot_intervals)
def test_the_trajectory_message_samples_the_same_curve(q, dt):
    traj = Trajectory(q, dt, 5.0)
    t = np.linspace(0.0, (q.shape[0] - 3) * dt, 50)
    pos, vel, _ = traj.sample_many(5.0 + t)
    np.testing.assert_allclose(pos, bspline.evaluate(q, dt, t), atol=1e-9)
    np.testing.assert_allclose(vel[:-1], bspline.evaluate(q, dt, t[:-1], derivative=1), atol=1e-9)


def test_fit_reproduces_a_constant_speed_line_and_the_boundary_derivatives():
    dt = 0.5
    samples = np.column_stack([np.arange(11) * 0.2, np.zeros(11), np.full(11, -3.0)])
    v = np.array([0.4, 0.0, 0.0])
    q = bspline.fit(samples, dt, start_velocity_m_s=v, end_velocity_m_s=v)
    assert q.shape == (13, 3)
    knots = np.arange(11) * dt
    np.testing.assert_allclose(bspline.evaluate(q, dt, knots), samples, atol=1e-9)
    np.testing.assert_allclose(bspline.evaluate(q, dt, [0.0, 10 * dt], derivative=1), [v, v], atol=1e-9)


def test_fit_of_samples_from_rest_to_rest_starts_and_ends_at_rest():
    dt = 1.0
    s = np.linspace(0.0, 1.0, 9)
    smooth = 10 * s**3 - 15 * s**4 + 6 * s**5  # zero velocity and acceleration at both ends
    samples = np.column_stack([4.0 * smooth, 2.0 * smooth, np.zeros(9)])
    q = bspline.fit(samples, dt)
    ends = bspline.evaluate(q, dt, [0.0, 8.0], derivative=1)
    assert np.abs(ends).max() < 1e-3
    np.testing.assert_allclose(bspline.evaluate(q, dt, np.arange(9.0)), samples, atol=0.02)


def test_bad_input_names_the_argument():
    q = np.zeros((5, 3))
    with pytest.raises(ValueError, match="control_points"):
        bspline.evaluate(np.zeros((3, 3)), 1.0, [0.0])
    with pytest.raises(ValueError, match="dt_s"):
        bspline.evaluate(q, 0.0, [0.0])
    with pytest.raises(ValueError, match="tau_s"):
        bspline.evaluate(q, 1.0, [np.nan])
    with pytest.raises(ValueError, match="samples_m"):
        bspline.fit(np.zeros((1, 3)), 1.0)
    with pytest.raises(ValueError, match="start_velocity_m_s"):
        bspline.fit(np.zeros((4, 3)), 1.0, start_velocity_m_s=[np.nan, 0, 0])
    with pytest.raises(ValueError, match="derivative"):
        bspline.evaluate(q, 1.0, [0.0], derivative=4)
