"""The ROV model: Fossen's 6-DOF equations as one pure CasADi factory, and thruster allocation.

One model, two uses: the simulator integrates :func:`make_dynamics` finely (with its own
disturbances) and the MPC uses the same function as its prediction model.

State x (12,) = eta (x, y, z [m] in W; phi, theta, psi [rad], Z-Y-X Euler of B in W) and
nu (u, v, w [m/s]; p, q, r [rad/s]) in B. Control input of the dynamics: the generalised force
tau (6,) = (X, Y, Z [N], K, M, N [N m]) in B.

Frames: we write the model directly in the project's frames (W z-up, B = x forward, y left, z up)
rather than in NED/FRD. Fossen's equations
    M nu_dot + C(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau,     eta_dot = J(eta) nu
hold in any right-handed pair of frames; only the restoring term depends on which way is down,
and there gravity acts along -z of W. So no conversion is needed at the boundary.

Coefficients (the paper publishes only Table 3): rigid-body inertia of a uniform box of Table 3's
mass and size; added mass, linear and quadratic damping from :class:`core.config.RovConfig`,
which cites where they come from. The Coriolis matrices use Fossen's skew-symmetric form
(Handbook of Marine Craft Hydrodynamics, 2011, Thm. 3.2 / eq. 6.43), valid for any M, which
conserves kinetic energy (nu^T C(nu) nu = 0). A constant, irrotational current enters through the
relative velocity nu_r = nu - (R^T v_c, 0) in the added-mass Coriolis and damping terms.

Thruster allocation (eq. 18-19): t = A u, tau = K t. As printed, K A = diag(-2.828, 2.828, -2,
1.176) on (surge, sway, heave, yaw): positive u1 would push backwards and positive u3 down. We pin
the convention positive u = +x forward, +y left, +z up, +yaw counter-clockwise seen from above by
flipping the surge and heave rows of the printed K (a relabelling of the horizontal thrusters'
positive directions and of the vertical ones'), so that K A = diag(2.828, 2.828, 2, 1.176): still
diagonal, so each u component drives exactly one degree of freedom. Tests pin every sign.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import numpy.typing as npt

from core.config import RovConfig

__all__ = [
    "ALLOCATION_A",
    "N_STATES",
    "THRUSTER_K",
    "allocate",
    "command_to_wrench",
    "make_dynamics",
    "make_rk4_step",
    "mass_matrix",
    "restoring_heave_force_n",
    "rigid_body_inertia",
    "thrusts_to_wrench",
]

N_STATES = 12

# Eq. 18: t = A u, rows = thrusters 1..6, columns = (surge, sway, heave, yaw).
ALLOCATION_A = np.array(
    [
        [-1.0, 1.0, 0.0, 1.0],
        [-1.0, -1.0, 0.0, -1.0],
        [1.0, 1.0, 0.0, -1.0],
        [1.0, -1.0, 0.0, 1.0],
        [0.0, 0.0, -1.0, 0.0],
        [0.0, 0.0, -1.0, 0.0],
    ]
)
ALLOCATION_A.setflags(write=False)

_K_PRINTED = np.array(
    [
        [0.707, 0.707, -0.707, -0.707, 0.0, 0.0],
        [0.707, -0.707, 0.707, -0.707, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 1.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.294, -0.294, -0.294, 0.294, 0.0, 0.0],
    ]
)
# Eq. 19 with the surge and heave rows flipped (see the module docstring): tau = K t in B.
THRUSTER_K = np.diag([-1.0, 1.0, -1.0, 1.0, 1.0, 1.0]) @ _K_PRINTED
THRUSTER_K.setflags(write=False)


def _skew(v: ca.SX) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def _skew_np(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rigid_body_inertia(params: RovConfig) -> np.ndarray:
    """M_RB (6x6) about the body origin (Fossen eq. 3.44) for a uniform box of Table 3's size
    whose centre of gravity sits at ``params.cg_m``."""
    m = params.mass_kg
    lx, ly, lz = params.length_m, params.width_m, params.height_m
    inertia_cg = np.diag([m * (ly**2 + lz**2) / 12.0, m * (lx**2 + lz**2) / 12.0, m * (lx**2 + ly**2) / 12.0])
    s = _skew_np(np.asarray(params.cg_m, dtype=float))
    inertia_o = inertia_cg - m * s @ s
    return np.block([[m * np.eye(3), -m * s], [m * s, inertia_o]])


def mass_matrix(params: RovConfig) -> np.ndarray:
    """M = M_RB + M_A (6x6), with a diagonal added-mass matrix from ``params.added_mass``."""
    return rigid_body_inertia(params) + np.diag(np.asarray(params.added_mass, dtype=float))


def _coriolis(mat: np.ndarray, nu: ca.SX) -> ca.SX:
    """Fossen's skew-symmetric C(nu) of a 6x6 inertia matrix (Thm. 3.2 / eq. 6.43)."""
    m11, m12, m21, m22 = mat[:3, :3], mat[:3, 3:], mat[3:, :3], mat[3:, 3:]
    nu1, nu2 = nu[:3], nu[3:]
    a = ca.mtimes(ca.DM(m11), nu1) + ca.mtimes(ca.DM(m12), nu2)
    b = ca.mtimes(ca.DM(m21), nu1) + ca.mtimes(ca.DM(m22), nu2)
    z = ca.DM.zeros(3, 3)
    c: ca.SX = ca.vertcat(ca.horzcat(z, -_skew(a)), ca.horzcat(-_skew(a), -_skew(b)))
    return c


def _rotation(phi: ca.SX, theta: ca.SX, psi: ca.SX) -> ca.SX:
    """Eq. 14: R = R_z(psi) R_y(theta) R_x(phi), body to world."""
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(ct * cp, -cf * sp + sf * st * cp, sf * sp + cf * st * cp),
        ca.horzcat(ct * sp, cf * cp + sf * st * sp, -sf * cp + cf * st * sp),
        ca.horzcat(-st, sf * ct, cf * ct),
    )


def _euler_rates(phi: ca.SX, theta: ca.SX) -> ca.SX:
    """Eq. 15: T(phi, theta), body rates to Euler-angle rates."""
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, tt = ca.cos(theta), ca.tan(theta)
    return ca.vertcat(
        ca.horzcat(1, sf * tt, cf * tt),
        ca.horzcat(0, cf, -sf),
        ca.horzcat(0, sf / ct, cf / ct),
    )


def restoring_heave_force_n(params: RovConfig) -> float:
    """Net vertical force in W when level, buoyancy minus weight [N] (+ = up)."""
    return params.net_buoyancy_kg * params.gravity_m_s2


def make_dynamics(params: RovConfig, *, name: str = "rov_dynamics") -> ca.Function:
    """The continuous dynamics x_dot = f(x, tau, v_current) as a CasADi Function.

    Inputs: x (12,), tau (6,) generalised force in B [N, N m], v_current (3,) water velocity in
    W [m/s]. Output: x_dot (12,). Pure: builds a function from parameters and nothing else.
    """
    x = ca.SX.sym("x", N_STATES)
    tau = ca.SX.sym("tau", 6)
    v_c = ca.SX.sym("v_current", 3)
    phi, theta, psi = x[3], x[4], x[5]
    nu = x[6:12]

    rot = _rotation(phi, theta, psi)
    nu_c = ca.vertcat(ca.mtimes(rot.T, v_c), ca.DM.zeros(3, 1))
    nu_r = nu - nu_c

    m_rb = rigid_body_inertia(params)
    m_a = np.diag(np.asarray(params.added_mass, dtype=float))
    m_inv = np.linalg.inv(m_rb + m_a)

    d_lin = np.asarray(params.linear_damping, dtype=float)
    d_quad = np.asarray(params.quadratic_damping, dtype=float)
    damping = ca.DM(d_lin) * nu_r + ca.DM(d_quad) * ca.fabs(nu_r) * nu_r

    weight = params.mass_kg * params.gravity_m_s2
    buoyancy = weight + restoring_heave_force_n(params)
    f_g = ca.mtimes(rot.T, ca.DM([0.0, 0.0, -weight]))
    f_b = ca.mtimes(rot.T, ca.DM([0.0, 0.0, buoyancy]))
    r_g = ca.DM(np.asarray(params.cg_m, dtype=float))
    r_b = ca.DM(np.asarray(params.cb_m, dtype=float))
    restoring = -ca.vertcat(f_g + f_b, ca.cross(r_g, f_g) + ca.cross(r_b, f_b))

    coriolis = ca.mtimes(_coriolis(m_rb, nu), nu) + ca.mtimes(_coriolis(m_a, nu_r), nu_r)
    nu_dot = ca.mtimes(ca.DM(m_inv), tau - coriolis - damping - restoring)
    eta_dot = ca.vertcat(ca.mtimes(rot, nu[:3]), ca.mtimes(_euler_rates(phi, theta), nu[3:]))
    return ca.Function(name, [x, tau, v_c], [ca.vertcat(eta_dot, nu_dot)], ["x", "tau", "v_current"], ["x_dot"])


def make_rk4_step(dynamics: ca.Function, *, dt_s: float, substeps: int = 1, name: str = "rov_rk4") -> ca.Function:
    """x_next = F(x, tau, v_current): ``substeps`` classic RK4 steps over ``dt_s`` seconds, with
    tau and the current held constant (the ERK integrator of Table 5)."""
    if not dt_s > 0.0:
        raise ValueError(f"dt_s: must be > 0, got {dt_s}")
    if substeps < 1:
        raise ValueError(f"substeps: must be >= 1, got {substeps}")
    x = ca.SX.sym("x", N_STATES)
    tau = ca.SX.sym("tau", 6)
    v_c = ca.SX.sym("v_current", 3)
    h = dt_s / substeps
    xk = x
    for _ in range(substeps):
        k1 = dynamics(xk, tau, v_c)
        k2 = dynamics(xk + 0.5 * h * k1, tau, v_c)
        k3 = dynamics(xk + 0.5 * h * k2, tau, v_c)
        k4 = dynamics(xk + h * k3, tau, v_c)
        xk = xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function(name, [x, tau, v_c], [xk], ["x", "tau", "v_current"], ["x_next"])


def allocate(u: npt.ArrayLike, *, thruster_max_n: float) -> np.ndarray:
    """Eq. 18 with per-thruster saturation: the six thruster forces [N] for u (4,) =
    (surge N, sway N, heave N, yaw N m), each clipped to +-``thruster_max_n``.

    Non-finite u is refused: it must never reach a thruster.
    """
    u = np.asarray(u, dtype=np.float64)
    if u.shape != (4,):
        raise ValueError(f"u: expected shape (4,), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"u: contains non-finite values {u}")
    out: np.ndarray = np.clip(ALLOCATION_A @ u, -thruster_max_n, thruster_max_n)
    return out


def thrusts_to_wrench(thrusts_n: npt.ArrayLike) -> np.ndarray:
    """Eq. 19: tau (6,) in B from the six thruster forces [N]."""
    t = np.asarray(thrusts_n, dtype=np.float64)
    if t.shape != (6,):
        raise ValueError(f"thrusts_n: expected shape (6,), got {t.shape}")
    out: np.ndarray = THRUSTER_K @ t
    return out


def command_to_wrench(u: npt.ArrayLike, *, thruster_max_n: float) -> np.ndarray:
    """tau = K sat(A u): what a generalised command does to the vehicle."""
    return thrusts_to_wrench(allocate(u, thruster_max_n=thruster_max_n))
