"""The NMPC: input checks, closed-loop setpoint, bounds, yaw wrap, failure fallback and hold,
compiled vs interpreted paths."""

import math

import numpy as np
import pytest

from core.config import Config
from core.control import codegen
from core.control import rov_model as m
from core.control.nmpc import Nmpc

SMALL_N = 20


def _config(steps: int = 100) -> Config:
    c = Config()
    c.mpc.steps = steps
    return c


def _at(x=0.0, y=0.0, z=-5.0, psi=0.0) -> np.ndarray:
    s = np.zeros(12)
    s[[0, 1, 2, 5]] = x, y, z, psi
    return s


def test_bad_inputs_raise_value_errors_naming_the_argument():
    c = _config(SMALL_N)
    mpc = Nmpc(c.mpc, c.rov)
    with pytest.raises(ValueError, match="state"):
        mpc.step(t_s=0.0, state=np.zeros(11), reference=np.zeros(4))
    bad = _at()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="state"):
        mpc.step(t_s=0.0, state=bad, reference=np.zeros(4))
    with pytest.raises(ValueError, match="reference"):
        mpc.step(t_s=0.0, state=_at(), reference=np.zeros((SMALL_N, 4)))
    with pytest.raises(ValueError, match="reference"):
        mpc.step(t_s=0.0, state=_at(), reference=lambda t: np.zeros(3))
    with pytest.raises(ValueError, match="reference"):
        mpc.step(t_s=0.0, state=_at(), reference=np.full(4, np.inf))
    with pytest.raises(ValueError, match="t_s"):
        mpc.step(t_s=math.nan, state=_at(), reference=np.zeros(4))
    with pytest.raises(ValueError, match="qp_solver"):
        Nmpc(c.mpc, c.rov, qp_solver="nope")
    assert mpc.solves == 0  # nothing was solved on bad input


def test_reference_as_callable_array_or_setpoint_gives_the_same_command():
    c = _config(SMALL_N)
    target = np.array([1.0, -0.5, -4.5, 0.3])
    cmds = []
    for ref in (target, np.tile(target, (SMALL_N + 1, 1)), lambda t: target):
        mpc = Nmpc(c.mpc, c.rov)
        cmds.append(mpc.step(t_s=0.0, state=_at(), reference=ref).command.u)
    np.testing.assert_allclose(cmds[0], cmds[1], atol=1e-9)
    np.testing.assert_allclose(cmds[0], cmds[2], atol=1e-9)
    assert np.linalg.norm(cmds[0]) > 1.0


def test_compiled_and_casadi_paths_agree():
    """The hand-written HPIPM wrapper and CasADi's own interfaces solve the same QP."""
    c = _config(SMALL_N)
    native = Nmpc(c.mpc, c.rov)
    if not native.backend.startswith("hpipm (compiled"):
        pytest.skip(f"no compiled path here: {native.codegen_error}")
    conic = Nmpc(c.mpc, c.rov, native_hpipm=False)
    interpreted = Nmpc(c.mpc, c.rov, qp_solver="proxqp", codegen=False)
    assert "conic" in conic.backend and "interpreted" in interpreted.backend
    state = _at(0.2, -0.1, -5.2, 0.4)
    state[6:9] = [0.1, 0.05, -0.02]
    ref = np.array([1.5, 0.5, -5.0, -0.2])
    for t in (0.0, 0.05, 0.10):
        a = native.step(t_s=t, state=state, reference=ref).command.u
        b = conic.step(t_s=t, state=state, reference=ref).command.u
        d = interpreted.step(t_s=t, state=state, reference=ref).command.u
        np.testing.assert_allclose(a, b, atol=0.01)
        np.testing.assert_allclose(a, d, atol=0.01)
    np.testing.assert_allclose(native.prediction, conic.prediction, atol=1e-3)


def test_falls_back_to_the_interpreted_path_without_a_compiler(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("TILTSCAN_CACHE_DIR", str(tmp_path / "cache"))
    c = _config(SMALL_N)
    mpc = Nmpc(c.mpc, c.rov)
    assert mpc.backend == "hpipm (CasADi conic, interpreted linearisation)"
    assert "compiler" in mpc.codegen_error
    cmd = mpc.step(t_s=0.0, state=_at(), reference=np.array([2.0, 0.0, -5.0, 0.0])).command
    assert mpc.failures == 0 and cmd.u[0] > 10.0
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").rglob("*.so"))


def test_compiled_libraries_are_cached_by_content(monkeypatch, tmp_path):
    if codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("TILTSCAN_CACHE_DIR", str(tmp_path))
    c = _config(10)
    Nmpc(c.mpc, c.rov)
    libs = sorted(p.name for p in tmp_path.rglob("*.so"))
    assert len(libs) == 1 and libs[0].startswith("tiltscan_rti-")
    Nmpc(c.mpc, c.rov)  # same problem: loaded, not rebuilt
    assert sorted(p.name for p in tmp_path.rglob("*.so")) == libs
    c.rov.mass_kg = 70.0  # another model: another library
    Nmpc(c.mpc, c.rov)
    assert len(list(tmp_path.rglob("*.so"))) == 2


def test_yaw_error_is_wrapped_the_short_way():
    c = _config(SMALL_N)
    moments = {}
    for psi0, psi_ref, sign in (
        (math.radians(-179.0), math.radians(179.0), -1.0),
        (math.radians(179.0), math.radians(-179.0), 1.0),
        (0.0, math.radians(2.0), 1.0),
        (0.0, math.radians(-2.0), -1.0),
    ):
        mpc = Nmpc(c.mpc, c.rov)
        cmd = mpc.step(t_s=0.0, state=_at(psi=psi0), reference=np.array([0.0, 0.0, -5.0, psi_ref])).command
        assert np.sign(cmd.u[3]) == sign, (psi0, psi_ref, cmd.u)
        moments[(psi0, psi_ref)] = abs(cmd.u[3])
    # across +-pi, a 2 degree error asks the same moment as a 2 degree error anywhere else
    values = list(moments.values())
    np.testing.assert_allclose(values, values[2], rtol=1e-3)


def test_a_failed_solve_never_reaches_the_thrusters_and_repeated_failures_hold_position():
    c = _config(SMALL_N)
    c.mpc.max_failures = 3
    mpc = Nmpc(c.mpc, c.rov)
    ref = np.array([2.0, 0.0, -5.0, 0.0])
    dt = 1.0 / c.mpc.rate_hz
    step_model = m.make_rk4_step(m.make_dynamics(c.rov), dt_s=0.005)
    state = _at()

    def advance(x, cmd):
        tau = m.thrusts_to_wrench(cmd.thrusts_n)
        for _ in range(round(dt / 0.005)):
            x = np.asarray(step_model(x, tau, np.zeros(3))).ravel()
        return x

    first = mpc.step(t_s=0.0, state=state, reference=ref)
    assert not first.failed and first.error is None and not first.holding and first.status == "success"
    np.testing.assert_array_equal(first.prediction, mpc.prediction)
    assert first.prediction.shape == (SMALL_N + 1, 12) and first.solve_ms == mpc.last_solve_ms
    cmd = first.command
    plan_u = mpc.predicted_inputs
    state = advance(state, cmd)
    real_solve = mpc._backend.solve

    def broken(**kwargs):
        xs, us, status, iters = real_solve(**kwargs)
        return xs, us * np.nan, status, iters

    def raising(**kwargs):
        raise RuntimeError("solver crashed")

    mpc._backend.solve = broken
    r1 = mpc.step(t_s=dt, state=state, reference=ref)
    assert r1.failed and r1.error and not r1.holding
    np.testing.assert_array_equal(r1.prediction, first.prediction)  # the last accepted plan's
    cmd1 = r1.command
    k = round(dt / mpc.dt_s)
    np.testing.assert_allclose(cmd1.u, np.clip(plan_u[k], c.mpc.u_min, c.mpc.u_max))  # the shifted plan
    assert np.all(np.isfinite(cmd1.thrusts_n))
    assert mpc.failures == 1 and mpc.consecutive_failures == 1 and not mpc.holding
    mpc._backend.solve = raising
    r2 = mpc.step(t_s=2 * dt, state=state, reference=ref)
    cmd2 = r2.command
    np.testing.assert_allclose(cmd2.u, np.clip(plan_u[2 * k], c.mpc.u_min, c.mpc.u_max))
    assert mpc.last_error.startswith("RuntimeError") and r2.error == mpc.last_error and r2.status == "exception"
    r3 = mpc.step(t_s=3 * dt, state=state, reference=ref)
    assert mpc.failures == 3 and mpc.holding and r3.failed and r3.holding
    np.testing.assert_allclose(mpc.hold_reference, state[[0, 1, 2, 5]])
    # the plan is 1 s long: once it has run out, the thrusters go neutral
    cmd_late = mpc.step(t_s=2.0, state=state, reference=ref).command
    np.testing.assert_array_equal(cmd_late.u, np.zeros(4))
    # the solver comes back: it holds (brakes towards the hold pose, not the 2 m target) ...
    mpc._backend.solve = real_solve
    moving = state.copy()
    moving[6] = 0.4  # drifting forward at 0.4 m/s
    held_result = mpc.step(t_s=2.05, state=moving, reference=ref)
    held = held_result.command
    assert not held_result.failed and held_result.holding and held_result.error is None
    assert mpc.holding and mpc.consecutive_failures == 0 and held.u[0] < 0.0
    for i in range(c.mpc.max_failures - 1):
        mpc.step(t_s=2.1 + 0.05 * i, state=state, reference=ref)
    assert not mpc.holding  # ... then goes back to the real reference
    resumed = mpc.step(t_s=3.0, state=state, reference=ref).command
    assert resumed.u[0] > 10.0 and mpc.failures == 4  # 3 broken + the late one


def test_input_bounds_and_thruster_limits_hold_in_a_large_step():
    c = _config()
    mpc = Nmpc(c.mpc, c.rov)
    lo, hi = np.array(c.mpc.u_min), np.array(c.mpc.u_max)
    for target in ([10.0, -10.0, -5.0, 3.0], [-10.0, 10.0, 0.0, -3.0], [0.0, 0.0, -15.0, 0.0]):
        mpc.reset()
        cmd = mpc.step(t_s=0.0, state=_at(), reference=np.array(target)).command
        assert np.all(cmd.u >= lo - 1e-9) and np.all(cmd.u <= hi + 1e-9)
        raw = m.ALLOCATION_A @ cmd.u
        assert np.max(np.abs(raw)) <= c.rov.thruster_max_n + 1e-3  # no thruster would saturate
        plan = mpc.predicted_inputs
        assert np.all(np.abs(plan @ m.ALLOCATION_A.T) <= c.rov.thruster_max_n + 1e-3)


@pytest.mark.slow
def test_closed_loop_reaches_a_setpoint_2m_away_within_15s_and_holds_it():
    from sim.bench.control import open_water_scenario, run_closed_loop

    scenario = open_water_scenario(start_yaw_deg=0.0)
    config = scenario.config()
    start = np.array(scenario.start_m)
    offset = np.array([1.0, -1.0, -math.sqrt(2.0)])  # 2.0 m away, and 45 deg of turn
    target = np.concatenate([start + offset, [math.radians(45.0)]])
    run = run_closed_loop(config=config, scenario=scenario, reference=lambda t: target, seconds=22.0)
    t, truth, u = run["t_s"], run["truth"], run["u"]
    dist = np.linalg.norm(truth[:, 0:3] - target[0:3], axis=1)
    assert dist[0] > 1.9
    inside = np.nonzero(dist <= 0.1)[0]
    assert inside.size and t[inside[0]] <= 15.0
    assert np.all(dist[t >= 15.0] <= 0.1)  # holds it once there
    assert abs(math.remainder(truth[-1, 5] - target[3], 2 * math.pi)) < math.radians(2.0)
    lo, hi = np.array(config.mpc.u_min), np.array(config.mpc.u_max)
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    assert run["mpc"].failures == 0
