"""The EGO planner: straight when free, around obstacles with clearance, within the limits."""

import ctypes
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from core.config import PlannerConfig
from core.planning import bspline
from core.planning import ego as ego_module
from core.planning.ego import EgoPlanner, lbfgs, trapezoid_profile
from core.planning.occupancy import Occupancy


def _dense(traj, n=4000):
    t = np.linspace(traj.t0_s, traj.t_end_s, n)
    pos, vel, yaw = traj.sample_many(t)
    acc = bspline.evaluate(traj.control_points_m, traj.dt_s, t - traj.t0_s, derivative=2)
    return t, pos, vel, acc, yaw


def _within_limits(traj, cfg):
    _, _, vel, acc, _ = _dense(traj, 20000)
    return np.linalg.norm(vel, axis=1).max() <= cfg.max_vel_m_s * (1 + 1e-6) and np.linalg.norm(
        acc, axis=1
    ).max() <= cfg.max_acc_m_s2 * (1 + 1e-6)


def test_a_straight_line_when_free(build):
    cfg = build.config()
    planner = EgoPlanner(cfg, Occupancy(cfg))
    start, goal = np.array([-6.0, -1.0, -5.0]), np.array([6.0, 2.0, -4.0])
    r = planner.plan(start_m=start, goal_m=goal, t0_s=3.0)
    assert r.ok and r.stats["rounds"] == 0 and r.stats["astar_calls"] == 0
    _, pos, vel, _, _ = _dense(r.trajectory)
    d = (goal - start) / np.linalg.norm(goal - start)
    off_line = np.linalg.norm(np.cross(pos - start, d), axis=1)
    assert off_line.max() < 1e-6
    np.testing.assert_allclose(pos[0], start, atol=1e-9)
    np.testing.assert_allclose(pos[-1], goal, atol=1e-9)
    assert np.all(vel @ d >= -1e-9)  # never backwards
    assert r.trajectory.t0_s == 3.0
    # it uses the speed it is allowed: the cruise is at least 85 % of max_vel
    assert np.linalg.norm(vel, axis=1).max() >= 0.85 * cfg.max_vel_m_s


def test_goes_around_a_pillar_with_clearance_of_at_least_the_inflation(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    pillar = build.pillar(0.0, 0.0, 0.5)
    occ.add(pillar)
    planner = EgoPlanner(cfg, occ)
    r = planner.plan(start_m=[-5.0, 0.0, -5.0], goal_m=[5.0, 0.2, -5.0])
    assert r.ok, r.reason
    assert r.stats["rounds"] >= 1 and r.stats["pairs"] > 0
    _, pos, _, _, _ = _dense(r.trajectory, 20000)  # ~1.5 mm apart
    clearance = cKDTree(pillar).query(pos)[0]
    assert clearance.min() >= cfg.inflation_m
    assert not occ.inflated(pos).any()
    assert np.abs(pos[:, 1]).max() > 1.0  # really went around, not through
    assert _within_limits(r.trajectory, cfg)


def test_without_wall_budgets_only_the_work_budgets_bound_a_plan(build):
    """A 1 ms plan budget ends the plan round a pillar when wall budgets are on; off, the same
    plan is made, and made the same twice (it depends on its inputs alone)."""
    results = {}
    for wall in (True, False):
        cfg = build.config(plan_time_budget_ms=1.0, astar_time_budget_ms=0.01, wall_budgets=wall)
        occ = Occupancy(cfg)
        occ.add(build.pillar(0.0, 0.0, 0.5))
        results[wall] = [
            EgoPlanner(cfg, occ).plan(start_m=[-5.0, 0.0, -5.0], goal_m=[5.0, 0.2, -5.0]) for _ in range(2)
        ]
    assert not results[True][0].ok and "time budget" in results[True][0].reason
    a, b = results[False]
    assert a.ok and b.ok, (a.reason, b.reason)
    np.testing.assert_array_equal(a.trajectory.control_points_m, b.trajectory.control_points_m)


def test_respects_max_vel_and_max_acc_from_a_moving_start_and_joins_it(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    occ.add(build.pillar(0.0, 0.5, 0.6))
    planner = EgoPlanner(cfg, occ)
    v0, a0 = np.array([0.35, -0.2, 0.05]), np.array([0.05, 0.1, 0.0])
    start = np.array([-4.0, 1.0, -5.0])
    r = planner.plan(
        start_m=start, goal_m=[4.0, -0.5, -6.0], start_velocity_m_s=v0, start_acceleration_m_s2=a0, t0_s=10.0
    )
    assert r.ok, r.reason
    traj = r.trajectory
    assert _within_limits(traj, cfg)
    p, v, _ = traj.sample(10.0)
    a = bspline.evaluate(traj.control_points_m, traj.dt_s, [0.0], derivative=2)[0]
    np.testing.assert_allclose(p, start, atol=1e-9)
    if not r.stats["start_velocity_scaled"]:
        np.testing.assert_allclose(v, v0, atol=1e-9)
        np.testing.assert_allclose(a, a0, atol=1e-9)
    _, pos, vel, _, _ = _dense(traj, 10000)
    assert not occ.inflated(pos).any()
    assert np.linalg.norm(vel[-1]) < 1e-9  # comes to rest at the goal


def test_yaw_follows_the_direction_of_horizontal_motion(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    occ.add(build.pillar(0.0, 0.0, 0.5))
    r = EgoPlanner(cfg, occ).plan(start_m=[-5.0, 0.0, -5.0], goal_m=[5.0, 0.0, -5.0], yaw0_rad=2.5)
    assert r.ok
    _t, _, vel, _, yaw = _dense(r.trajectory, 3000)
    speed_h = np.hypot(vel[:, 0], vel[:, 1])
    moving = speed_h > 2 * cfg.yaw_min_speed_m_s
    err = np.angle(np.exp(1j * (yaw[moving] - np.arctan2(vel[moving, 1], vel[moving, 0]))))
    assert np.abs(err).max() < 0.05
    assert yaw[0] == pytest.approx(2.5)  # at rest: the previous yaw
    assert np.abs(np.diff(yaw)).max() < 0.5  # continuous (unwrapped) along the samples
    assert np.ptp(np.unwrap(np.arctan2(vel[moving, 1], vel[moving, 0]))) > 0.3  # it did turn


def test_blocked_or_enclosed_ends_fail_with_a_reason_and_no_trajectory(build):
    cfg = build.config()
    occ = Occupancy(cfg)
    occ.add(build.pillar(0.0, 0.0, 0.5))
    occ.add(build.box_shell([3.0, -1.5, -6.5], [6.0, 1.5, -3.5]))
    planner = EgoPlanner(cfg, occ)
    r = planner.plan(start_m=[-5.0, 0.0, -5.0], goal_m=[0.7, 0.0, -5.0])
    assert not r.ok and r.trajectory is None and "goal" in r.reason
    r = planner.plan(start_m=[0.0, 0.8, -5.0], goal_m=[-5.0, 0.0, -5.0])
    assert not r.ok and "start" in r.reason
    r = planner.plan(start_m=[-5.0, 3.0, -5.0], goal_m=[4.5, 0.0, -5.0])  # inside the closed box
    assert not r.ok and r.trajectory is None and r.reason


def test_bad_input_gets_a_clear_error(build):
    cfg = build.config()
    planner = EgoPlanner(cfg, Occupancy(cfg))
    with pytest.raises(ValueError, match=r"goal_m.*finite"):
        planner.plan(start_m=[0.0, 0.0, -5.0], goal_m=[np.nan, 0.0, -5.0])
    with pytest.raises(ValueError, match=r"goal_m.*outside the planner's map"):
        planner.plan(start_m=[0.0, 0.0, -5.0], goal_m=[30.0, 0.0, -5.0])
    with pytest.raises(ValueError, match=r"start_m.*outside"):
        planner.plan(start_m=[0.0, 0.0, 2.0], goal_m=[1.0, 0.0, -5.0])
    with pytest.raises(ValueError, match=r"start_velocity_m_s.*shape"):
        planner.plan(start_m=[0.0, 0.0, -5.0], goal_m=[1.0, 0.0, -5.0], start_velocity_m_s=[0.0, 0.0])


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 40.0), st.floats(-1.0, 1.0), st.floats(0.1, 1.0), st.floats(0.05, 1.0))
def test_the_initial_speed_profile_stays_within_its_limits(distance, v_start, v_max, a_max):
    total, s_of_t = trapezoid_profile(distance, v_start, v_max, a_max)
    t = np.linspace(0.0, total, 4001)
    s = s_of_t(t)
    assert s[0] == 0.0 and s[-1] == pytest.approx(distance, rel=1e-9, abs=1e-9)
    v = np.diff(s) / np.diff(t)
    assert np.all(v >= -1e-9) and v.max() <= v_max * (1 + 1e-3)
    acc = np.diff(v) / np.diff(t)[1:]
    assert np.abs(acc).max() <= a_max * 1.05 + 1e-6


def test_own_lbfgs_minimises_the_rosenbrock_function():
    def rosen(x):
        f = float(np.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2))
        g = np.zeros_like(x)
        g[:-1] = -400.0 * x[:-1] * (x[1:] - x[:-1] ** 2) - 2.0 * (1 - x[:-1])
        g[1:] += 200.0 * (x[1:] - x[:-1] ** 2)
        return f, g

    x, iterations, evaluations = lbfgs(rosen, np.full(6, -1.0), max_iterations=500, gtol=1e-9, ftol=0.0)
    np.testing.assert_allclose(x, np.ones(6), atol=1e-4)
    assert iterations < 500 and evaluations >= iterations
    assert math.isfinite(rosen(x)[0])


@settings(max_examples=80, deadline=None)
@given(
    st.integers(7, 80),
    st.integers(0, 120),
    st.floats(0.05, 1.0),
    st.floats(0.1, 2.0),
    st.booleans(),
    st.integers(0, 2**31 - 1),
)
def test_the_compiled_optimiser_cost_is_the_numpy_cost_bit_for_bit(m, n_pairs, sf, dt, fast, seed):
    # random curves (fast ones beyond the speed and acceleration limits), pairs inside the
    # surface, in the penalty's cubic part and beyond its knee, and the refinement's weights
    if ego_module.prepare_native() is not None:
        pytest.skip(f"no compiled cost: {ego_module.native_error()}")
    rng = np.random.default_rng(seed)
    base = np.cumsum(rng.normal(scale=1.0 if fast else 0.1, size=(m, 3)), axis=0)
    idx = rng.integers(3, m - 3, n_pairs)
    pp = base[idx] + rng.normal(scale=sf, size=(len(idx), 3))
    pv = rng.normal(size=(len(idx), 3))
    pv /= np.linalg.norm(pv, axis=1, keepdims=True)
    options = {"sf": sf, "ks": 6.25, "kc": 2.0 * (1 + seed % 7), "kd": 50.0 if seed % 2 else 0.5, "dt": dt}
    options |= {"vm2": 0.45**2, "am2": 0.2**2}
    numpy_cost = ego_module._numpy_cost(base, idx, pp, pv, **options)
    compiled = ego_module._compiled_cost(ego_module._native_cost(), base, idx, pp, pv, **options)
    for _ in range(3):
        x = (base[3 : m - 3] + rng.normal(scale=0.2, size=(m - 6, 3))).ravel()
        f_ref, g_ref = numpy_cost(x)
        f, g = compiled(x)
        assert f == f_ref and g.dtype == g_ref.dtype and g.shape == g_ref.shape
        assert g.tobytes() == g_ref.tobytes()


def test_a_compiled_cost_that_rounds_otherwise_is_refused():
    if ego_module.prepare_native() is not None:
        pytest.skip(f"no compiled cost: {ego_module.native_error()}")
    fn = ego_module._native_cost()

    def off_by_one_ulp(*args):
        fn(*args)
        g = np.ctypeslib.as_array(ctypes.cast(args[20], ctypes.POINTER(ctypes.c_double)), shape=(12,))
        g[9] = np.nextafter(g[9], np.inf)  # the first free control point's x

    ego_module._check_native(fn)
    with pytest.raises(ego_module.CodegenError, match="disagrees"):
        ego_module._check_native(off_by_one_ulp)
    # what the C cannot check, its wrapper does: no write beyond the buffers
    base = np.zeros((6, 3))
    options = {"sf": 0.3, "ks": 1.0, "kc": 1.0, "kd": 1.0, "dt": 0.5, "vm2": 1.0, "am2": 1.0}
    with pytest.raises(ValueError, match="base"):
        ego_module._compiled_cost(fn, base, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), **options)
    with pytest.raises(ValueError, match="idx"):
        ego_module._compiled_cost(fn, np.zeros((9, 3)), np.array([9]), np.zeros((1, 3)), np.ones((1, 3)), **options)


def test_compiled_and_numpy_costs_plan_the_same_trajectories(build):
    # around a pillar and a box (rebounds, A* guides, time reallocation from a moving start):
    # the compiled cost gives the numpy cost's plans to the last bit
    cfg = build.config()
    occ = Occupancy(cfg)
    occ.add(build.pillar(0.0, 0.0, 0.5))
    occ.add(build.box_shell([2.5, -3.0, -7.0], [3.5, 1.0, -3.0]))
    compiled, reference = EgoPlanner(cfg, occ), EgoPlanner(cfg, occ, native=False)
    assert not reference.native
    if ego_module.prepare_native() is None:
        assert compiled.native
    cases = [
        ((-4.0, 0.2, -5.0), (5.5, -0.3, -5.0), (0.0, 0.0, 0.0)),
        ((-4.0, -1.0, -5.0), (6.0, 0.5, -4.0), (0.3, 0.1, 0.0)),
        ((5.5, 2.0, -5.0), (-4.0, -0.5, -6.0), (-0.2, -0.2, 0.05)),
    ]
    rounds = 0
    for start, goal, v0 in cases:
        a = compiled.plan(start_m=start, goal_m=goal, start_velocity_m_s=v0, t0_s=1.0)
        b = reference.plan(start_m=start, goal_m=goal, start_velocity_m_s=v0, t0_s=1.0)
        assert a.ok == b.ok and a.reason == b.reason
        assert {k: v for k, v in a.stats.items() if not k.endswith("_ms")} == {
            k: v for k, v in b.stats.items() if not k.endswith("_ms")
        }
        if a.ok:
            assert a.trajectory.control_points_m.tobytes() == b.trajectory.control_points_m.tobytes()
            assert a.trajectory.dt_s == b.trajectory.dt_s
        rounds += a.stats["rounds"]
    assert rounds > 0
    with pytest.raises(ValueError, match="native"):
        EgoPlanner(cfg, occ, native=0)  # type: ignore[arg-type]


def test_the_dense_samples_end_on_the_curves_end():
    # the last sample is bspline.evaluate's end point to the bit; a non-finite curve raises
    cfg = PlannerConfig()
    planner = EgoPlanner(cfg, Occupancy(cfg))
    rng = np.random.default_rng(3)
    for m in (4, 7, 30):
        q = np.cumsum(rng.normal(size=(m, 3)), axis=0)
        pts = planner._dense(q)[0]
        assert pts[-1].tobytes() == bspline.evaluate(q, 1.0, [float(m - 3)])[0].tobytes()
    q[5, 1] = np.nan
    with pytest.raises(ValueError):
        planner._dense(q)
