"""The Trajectory message: sampling everywhere (before, during, after), yaw, validation."""

import math

import numpy as np
import pytest

from core.types import PlannerEvent, PlannerOutput, PlannerStatus, Trajectory


def _line(points, dt=1.0, t0=0.0, **kw):
    return Trajectory(np.asarray(points, dtype=float), dt, t0, **kw)


def test_defined_before_the_start_and_beyond_the_end():
    q = [[0, 0, -5], [0, 0, -5], [0, 0, -5], [1, 0, -5], [2, 0, -5], [2, 0, -5], [2, 0, -5]]
    traj = _line(q, dt=2.0, t0=10.0, yaw0_rad=1.0)
    assert traj.duration_s == 8.0 and traj.t_end_s == 18.0
    p, v, yaw = traj.sample(5.0)
    np.testing.assert_allclose(p, [0, 0, -5]) and np.testing.assert_allclose(v, 0.0)
    assert yaw == pytest.approx(1.0)  # at rest before moving: the previous yaw
    p, v, yaw = traj.sample(14.0)
    assert v[0] > 0.0 and yaw == pytest.approx(0.0, abs=1e-9)
    p, v, yaw = traj.sample(1000.0)
    np.testing.assert_allclose(p, [2, 0, -5]) and np.testing.assert_allclose(v, 0.0)
    assert yaw == pytest.approx(0.0, abs=1e-9)  # the last yaw is kept
    np.testing.assert_allclose(traj.end_m, [2, 0, -5])


def test_yaw_follows_horizontal_motion_and_is_kept_while_moving_vertically():
    q = (
        [[0, 0, -5]] * 3
        + [[0, -1, -5], [0, -2, -5]]
        + [[0, -2, -5]] * 2
        + [[0, -2, -6], [0, -2, -7]]
        + [[0, -2, -7]] * 3
    )
    traj = _line(q, dt=1.0, yaw0_rad=0.3)
    t = np.linspace(0.0, traj.duration_s, 1000)
    _pos, vel, yaw = traj.sample_many(t)
    moving_h = np.hypot(vel[:, 0], vel[:, 1]) > 0.1
    np.testing.assert_allclose(yaw[moving_h], -math.pi / 2, atol=1e-6)
    diving = (np.abs(vel[:, 2]) > 0.1) & (np.hypot(vel[:, 0], vel[:, 1]) < 1e-9)
    assert diving.any()
    np.testing.assert_allclose(yaw[diving], -math.pi / 2, atol=1e-6)  # nearly stationary horizontally: kept


def test_yaw_is_continuous_along_samples_and_wrapped_per_sample():
    a = np.linspace(0.0, 4 * math.pi, 60)
    q = np.column_stack([3 * np.cos(a), 3 * np.sin(a), np.full_like(a, -5.0)])
    traj = Trajectory(q, 0.5, 0.0)
    t = np.linspace(0.5, traj.duration_s - 0.5, 2000)
    _, _, yaw = traj.sample_many(t)
    assert np.abs(np.diff(yaw)).max() < 0.1  # no 2 pi jumps
    assert yaw[-1] - yaw[0] > 3 * math.pi  # it really went round twice
    assert -math.pi <= yaw[0] < math.pi
    single = np.array([traj.sample(x)[2] for x in t[::50]])
    assert np.all((single >= -math.pi) & (single < math.pi))
    np.testing.assert_allclose(np.angle(np.exp(1j * (single - yaw[::50]))), 0.0, atol=1e-9)
    ref = traj.reference(t[:100])
    assert ref.shape == (100, 4)


def test_sampling_a_horizon_equals_sampling_each_time():
    # Vectorised horizon sampling (what the NMPC asks for every tick) gives what the scalar
    # sampler gives at each time; its speed is a benchmark figure, not a unit test's.
    traj = Trajectory(np.random.default_rng(0).normal(size=(80, 3)), 0.9, 0.0)
    horizon = np.linspace(5.0, 6.0, 100)
    p, v, yaw = traj.sample_many(horizon)
    for i in (0, 37, 99):
        pi, vi, yi = traj.sample(float(horizon[i]))
        np.testing.assert_allclose(p[i], pi, atol=1e-12)
        np.testing.assert_allclose(v[i], vi, atol=1e-12)
        assert abs(math.remainder(yaw[i] - yi, math.tau)) < 1e-9  # sample_many's yaw is unwrapped


def test_hold_and_validation():
    h = Trajectory.hold([1.0, 2.0, -3.0], t0_s=4.0, yaw_rad=0.5, reason="enclosed")
    assert h.is_hold and h.hold_reason == "enclosed"
    p, v, yaw = h.sample(100.0)
    np.testing.assert_allclose(p, [1, 2, -3]) and np.testing.assert_allclose(v, 0.0)
    assert yaw == pytest.approx(0.5)
    with pytest.raises(ValueError, match="reason"):
        Trajectory.hold([0, 0, 0], t0_s=0.0, yaw_rad=0.0, reason="")
    with pytest.raises(ValueError, match=r"Trajectory.control_points_m.*M >= 4"):
        Trajectory(np.zeros((3, 3)), 1.0, 0.0)
    with pytest.raises(ValueError, match=r"Trajectory.control_points_m.*non-finite"):
        Trajectory(np.full((4, 3), np.nan), 1.0, 0.0)
    with pytest.raises(ValueError, match=r"Trajectory.dt_s"):
        Trajectory(np.zeros((4, 3)), 0.0, 0.0)
    with pytest.raises(ValueError, match=r"Trajectory.t0_s"):
        Trajectory(np.zeros((4, 3)), 1.0, math.nan)
    with pytest.raises(ValueError, match="t_s"):
        h.sample(math.inf)
    with pytest.raises(ValueError):
        h.control_points_m[0, 0] = 1.0  # read-only


def test_planner_messages_validate():
    h = Trajectory.hold([0, 0, -1], t0_s=0.0, yaw_rad=0.0, reason="x")
    with pytest.raises(ValueError, match=r"PlannerEvent.kind"):
        PlannerEvent(0.0, "exploded")
    with pytest.raises(ValueError, match=r"PlannerStatus.mode"):
        PlannerStatus(0.0, "flying")
    status = PlannerStatus(0.0, "holding", local_goal_m=[1, 2, 3], reason="x")
    out = PlannerOutput(h, status, [PlannerEvent(0.0, "hold", "x")])
    assert isinstance(out.events, tuple) and out.events[0].kind == "hold"
    with pytest.raises(ValueError, match=r"PlannerOutput.events"):
        PlannerOutput(h, status, ["hold"])
    with pytest.raises(ValueError, match=r"PlannerOutput.trajectory"):
        PlannerOutput(None, status)
