"""The ROV model: allocation signs, terminal speeds the damping predicts, energy of Coriolis."""

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.config import RovConfig
from core.control import rov_model as m

PARAMS = RovConfig()


def _terminal_speed(force_n: float, linear: float, quadratic: float) -> float:
    """Positive root of quadratic v^2 + linear v = force."""
    return (-linear + math.sqrt(linear * linear + 4.0 * quadratic * force_n)) / (2.0 * quadratic)


def _simulate(tau, seconds: float, *, x0=None, dt=0.01):
    step = m.make_rk4_step(m.make_dynamics(PARAMS), dt_s=dt, substeps=2)
    x = np.zeros(12) if x0 is None else np.array(x0, float)
    for _ in range(int(seconds / dt)):
        x = np.asarray(step(x, tau, np.zeros(3))).ravel()
    return x


def test_ka_is_diagonal_with_positive_gains():
    ka = m.THRUSTER_K @ m.ALLOCATION_A
    rows = [0, 1, 2, 5]  # surge, sway, heave, yaw rows of tau
    np.testing.assert_allclose(ka[rows], np.diag([2.828, 2.828, 2.0, 1.176]), atol=1e-9)
    np.testing.assert_allclose(ka[[3, 4]], 0.0)


@pytest.mark.parametrize("axis,tau_row", [(0, 0), (1, 1), (2, 2), (3, 5)])
@given(st.floats(1.0, 40.0))
def test_each_u_component_drives_its_own_axis_with_the_pinned_sign(axis, tau_row, magnitude):
    for sign in (1.0, -1.0):
        u = np.zeros(4)
        u[axis] = sign * magnitude
        tau = m.command_to_wrench(u, thruster_max_n=1e6)
        assert np.sign(tau[tau_row]) == sign
        others = [i for i in range(6) if i != tau_row]
        np.testing.assert_allclose(tau[others], 0.0, atol=1e-9)


def test_positive_u_moves_forward_left_up_and_turns_left():
    expectations = [(0, 6, +1), (1, 7, +1), (2, 8, +1), (3, 11, +1)]  # (u index, state index, sign)
    for ui, si, sign in expectations:
        u = np.zeros(4)
        u[ui] = 20.0
        x = _simulate(m.command_to_wrench(u, thruster_max_n=120.0), 2.0)
        assert np.sign(x[si]) == sign, (ui, x)
        if ui == 3:
            assert x[5] > 0.0  # yaw grows counter-clockwise


def test_saturation_is_per_thruster_and_refuses_nan():
    t = m.allocate([1000.0, 0.0, 0.0, 0.0], thruster_max_n=120.0)
    assert np.all(np.abs(t) <= 120.0) and np.max(np.abs(t)) == 120.0
    with pytest.raises(ValueError, match="non-finite"):
        m.allocate([np.nan, 0, 0, 0], thruster_max_n=120.0)
    with pytest.raises(ValueError, match="shape"):
        m.allocate([1.0, 0.0], thruster_max_n=120.0)


def test_zero_thrust_rises_at_the_terminal_speed_the_damping_predicts():
    x = _simulate(np.zeros(6), 40.0, x0=[0, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    expected = _terminal_speed(m.restoring_heave_force_n(PARAMS), PARAMS.linear_damping[2], PARAMS.quadratic_damping[2])
    assert 0.03 < expected < 0.06
    assert math.isclose(x[8], expected, rel_tol=0.02)
    np.testing.assert_allclose(x[[3, 4]], 0.0, atol=1e-6)  # no roll or pitch from pure heave


def test_constant_surge_force_reaches_its_terminal_speed():
    force = 100.0
    x = _simulate(np.array([force, 0, 0, 0, 0, 0]), 30.0)
    expected = _terminal_speed(force, PARAMS.linear_damping[0], PARAMS.quadratic_damping[0])
    assert math.isclose(x[6], expected, rel_tol=0.01)
    assert abs(x[4]) < 0.1  # surge with CG below CB pitches a little, and settles


def test_coriolis_does_no_work():
    rng = np.random.default_rng(1)
    mass = m.mass_matrix(PARAMS)
    for _ in range(20):
        x = np.zeros(12)
        x[6:12] = rng.normal(size=6)
        # with no damping, no restoring and no force, kinetic energy must be conserved: nu^T M nu_dot = 0
        p = RovConfig(linear_damping=[0.0] * 6, quadratic_damping=[0.0] * 6, net_buoyancy_kg=0.0, cg_m=[0.0, 0.0, 0.0])
        fn = m.make_dynamics(p)
        nu_dot = np.asarray(fn(x, np.zeros(6), np.zeros(3))).ravel()[6:]
        power = x[6:] @ m.mass_matrix(p) @ nu_dot
        assert abs(power) < 1e-9
    assert mass.shape == (6, 6) and np.allclose(mass, mass.T)


def test_dynamics_is_a_casadi_function_usable_symbolically():
    f = m.make_dynamics(PARAMS)
    x = ca.MX.sym("x", 12)
    jac = ca.Function("j", [x], [ca.jacobian(f(x, ca.DM.zeros(6), ca.DM.zeros(3)), x)])
    assert np.all(np.isfinite(np.asarray(jac(np.zeros(12)))))
