"""The nonlinear MPC of the paper (eq. 20, Table 5) as a real-time iteration on the shared model.

Problem (one per control tick, at time t with measured state x0):

    min  sum_{k=1..N} ||x_k - x_ref,k||^2_Q  +  sum_{k=0..N-1} ||u_k||^2_R          (eq. 20)
    s.t. x_{k+1} = F(x_k, u_k)   (one RK4 step of core.control.rov_model over dt = T/N, Table 5's ERK)
         x_0 = x0,   u_min <= u_k <= u_max                                         (Table 5)
         |t_i| <= thruster_max_n for the thrust t = A u of every thruster            (ours, see below)

with the 12-state Q of Table 5 (non-zero on x, y, z and psi only), the reference eta_d = (x, y, z,
psi) sampled from the planner's trajectory at t + k dt, x_ref = (x_d, y_d, z_d, 0, 0, psi_d, 0, ...)
(roll, pitch and velocities have weight 0 in Table 5; if given a weight they are pulled to 0), and
the yaw error wrapped: psi_d is moved by a multiple of 2 pi to within pi of the linearisation
trajectory's yaw at each stage, so the cost stays smooth and the vehicle turns the short way, with
the natural hysteresis of the previous plan near +-pi. The paper has no terminal cost;
``terminal_weight`` scales Q at k = N (1.0 = eq. 20 as printed, the default).

Real-time iteration (SQP-RTI, Table 5): one Gauss-Newton SQP step per tick. The previous solution,
shifted by the time elapsed since it was computed (with its last sample repeated), is the
linearisation trajectory; x_0 is the measurement. Each tick linearises F on every interval (one
evaluation of a CasADi function giving F, dF/dx, dF/du) and solves one structured QP.

Thruster limits (ours): the model is driven by tau = K A u, but the vehicle gets K sat(A u) (eq. 18
with per-thruster saturation, rov_model.allocate). Table 5's bounds allow u_1 = 150 N where each of
the four horizontal thrusters already saturates at 120 N, so a prediction with K A u would promise
thrust that never comes. With ``thruster_limits`` (default) the QP also bounds the four horizontal
thrusts |A_i u| <= thruster_max_n (four linear constraints per stage) and tightens the heave bound to
the two vertical thrusters' limit; the prediction is then exact and saturation never acts.

QP solver choice, measured on this machine (2-core AMD EPYC, `tiltscan bench control`: wall time of
the whole ``step`` over 60 RTI ticks of a closed-loop 2 m / 1 m / 1 m / 90 deg manoeuvre; 12 states,
4 inputs, 4 thruster constraints per stage; median / max in ms after the cold-start tick):

    solver (path)                                  N = 20        N = 50        N = 100
    hpipm, compiled C wrapper (the default)        0.34 / 0.55   0.74 / 1.2    1.44 / 2.3
    hpipm, CasADi conic, compiled linearisation    1.2  / 1.7    3.0  / 4.2    6.5  / 8.5
    hpipm, CasADi conic, interpreted (fallback)    2.3  / 3.2    5.7  / 6.9    11.8 / 13.8
    osqp                                           2.2  / 7.2    5.7  / 45     11.3 / 221
    qrqp                                           1.4  / 20     3.1  / 95     fails 26 of 27
    proxqp                                         6.6  / 11     33   / 100    460  / 560
    highs                                          20   / 31     95   / 210    141 / 930, fails
    daqp (dense, needs 1e-6 regularisation)        41   / 111    530  / 550    (skipped)
    qpoases (dense)                                51   / 309    one solve 15 s (skipped)
    fatrop (conic)                                 returns u = 0 with "success": it ignores the cost
                                                   (also on a 3-variable test QP); not usable
    reference: nlpsol sqpmethod + osqp, 1 iter     -             -             33 / 34

Why HPIPM compiled: the QP of a multiple-shooting OCP is banded, and HPIPM's Riccati-based
interior point (the solver acados uses) costs O(N (nx + nu)^3) per iteration, 3-10 iterations from
the shifted warm start; the wrapper (core.control.codegen.NativeRti) does the linearisation
(CasADi-generated C for F, dF/dx, dF/du: about 0.35 ms for N = 100) and the QP in one C call, with
x_0 eliminated and only the real bounds (CasADi's conic interface gives HPIPM a box on every
variable, 1e8 for an infinite bound, and goes through its generic sparse layout: about 5 ms more at
N = 100). HPIPM and BLASFEO ship with casadi, so
nothing else is installed; without a C compiler the CasADi-conic HPIPM path is used (11.8 ms at
N = 100). OSQP's ADMM struggles with Q / R spanning 1e5 (long tails); the dense solvers see 1612
variables. HPIPM's relative-formulation modes ("speed", "balance", "robust") hit their iteration
limit on every QP of the conic path (presumably the 1e8 pseudo-bounds), so ``hpipm_mode`` defaults
to "speed_abs" on both paths (it was also the fastest on the compiled one).

Control period vs shooting interval: the plan has dt = T/N = 10 ms steps, but its first input is
held for a whole control period (1/rate_hz = 50 ms at the defaults); feedback absorbs the mismatch
(circle at 0.3 m/s: 0.022 m RMS, see the benchmark).

Failures: a QP that does not report success, raises, or returns a non-finite value is never used.
The command then comes from the previous good plan at the current time ("shifted previous
solution"), or is zero once that plan has run out; after ``max_failures`` failures in a row the
controller holds position (reference = the pose at that moment, zero velocity) until it has solved
the hold problem ``max_failures`` times in a row, then tries the real reference again. Each tick's
result says whether it failed, why, and whether the controller holds; ``failures`` and
``consecutive_failures`` count them.

Timing: the wall time of the whole ``step`` (sampling the reference, warm start, linearisation, QP,
checks, allocation) is ``last_solve_ms``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
import numpy.typing as npt

from core.config import QP_SOLVERS, MpcConfig, QpSolver, RovConfig
from core.control import rov_model
from core.control.codegen import HPIPM_MODES, HPIPM_STATUS, CodegenError, NativeRti, compile_function
from core.types import NmpcResult, ThrustCommand

__all__ = ["ETA_INDEX", "Nmpc", "make_stage_function"]

ETA_INDEX = (0, 1, 2, 5)
"""Indices of eta = (x, y, z, psi) in the 12-state."""

NX, NU = rov_model.N_STATES, 4
_TWO_PI = 2.0 * math.pi
_MIN_R = 1e-9  # a zero input weight would make the QP singular; it is raised to this
_CONIC_REG = 1e-9  # added to the diagonal of the conic path's Hessian (see _ConicBackend)
_DENSE_REG = 1e-6  # daqp factorises H and fails outright below about this (u changes by < 0.01 N)


def make_stage_function(rov: RovConfig, *, dt_s: float, name: str = "rov_stage") -> ca.Function:
    """(x (12,), u (4,)) -> (x_next, A = dx_next/dx (12, 12), B = dx_next/du (12, 4)): one RK4 step
    of :func:`rov_model.make_dynamics` over ``dt_s`` seconds with tau = K A u (no saturation; see the
    module docstring) and no current, as an SX function (dense outputs)."""
    if not dt_s > 0.0:
        raise ValueError(f"dt_s: must be > 0, got {dt_s}")
    step = rov_model.make_rk4_step(rov_model.make_dynamics(rov), dt_s=dt_s)
    ka = ca.DM(rov_model.THRUSTER_K @ rov_model.ALLOCATION_A)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    x_next = step(x, ca.mtimes(ka, u), ca.DM.zeros(3))
    a = ca.densify(ca.jacobian(x_next, x))
    b = ca.densify(ca.jacobian(x_next, u))
    return ca.Function(name, [x, u], [x_next, a, b], ["x", "u"], ["x_next", "A", "B"])


class Nmpc:
    """The RTI-NMPC. ``config`` supplies the horizon, steps, weights, bounds, the QP solver and
    whether to compile; ``rov`` the model and the thruster limit.

    Keyword options: ``qp_solver`` and ``codegen`` override the config's; ``thruster_limits``
    (default True) adds the per-thruster constraints; ``terminal_weight`` scales Q at the last
    stage; ``hpipm_mode`` is HPIPM's mode ("speed_abs", "speed", "balance", "robust");
    ``qp_options`` are passed to a CasADi conic solver as they are; ``native_hpipm=False`` sends
    an hpipm QP through CasADi's conic interface even when the compiled path is available (for
    benchmarks).

    ``step`` returns a :class:`core.types.NmpcResult`: the command, the prediction, whether the
    tick failed and why, whether it holds. The controller also keeps, for benchmarks and
    ``stats()``: ``prediction`` (N+1, 12) and ``predicted_inputs`` (N, 4) of the last accepted
    plan, ``last_solve_ms``, ``last_qp_iterations``, ``last_status``, ``last_error``, ``solves``,
    ``failures``, ``consecutive_failures``, ``holding`` (and ``hold_reference``), ``backend``
    (which path runs) and ``codegen_error`` (why the compiled one does not, if so).
    """

    def __init__(
        self,
        config: MpcConfig,
        rov: RovConfig,
        *,
        qp_solver: QpSolver | None = None,
        codegen: bool | None = None,
        thruster_limits: bool = True,
        terminal_weight: float = 1.0,
        hpipm_mode: str = "speed_abs",
        qp_options: dict[str, Any] | None = None,
        native_hpipm: bool = True,
    ):
        self.config = config
        self.rov = rov
        self.N = int(config.steps)
        if self.N < 2:
            raise ValueError(f"config.steps: must be >= 2, got {config.steps}")
        if not config.horizon_s > 0.0:
            raise ValueError(f"config.horizon_s: must be > 0, got {config.horizon_s}")
        self.dt_s = float(config.horizon_s) / self.N
        self.qp_solver = config.qp_solver if qp_solver is None else qp_solver
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver: must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
        use_codegen = getattr(config, "codegen", True) if codegen is None else bool(codegen)
        if hpipm_mode not in HPIPM_MODES:
            raise ValueError(f"hpipm_mode: must be one of {sorted(HPIPM_MODES)}, got {hpipm_mode!r}")
        if not (math.isfinite(terminal_weight) and terminal_weight >= 0.0):
            raise ValueError(f"terminal_weight: must be finite and >= 0, got {terminal_weight}")
        q_diag = _vector("config.q_diag", config.q_diag, NX)
        r_diag = _vector("config.r_diag", config.r_diag, NU)
        if np.any(q_diag < 0.0) or np.any(r_diag < 0.0):
            raise ValueError("config.q_diag / config.r_diag: weights must be >= 0")
        self.u_min = _vector("config.u_min", config.u_min, NU)
        self.u_max = _vector("config.u_max", config.u_max, NU)
        if np.any(self.u_min >= self.u_max):
            raise ValueError(f"config.u_min: must be < config.u_max, got {self.u_min} and {self.u_max}")
        self.max_failures = int(config.max_failures)
        self.thruster_max_n = float(rov.thruster_max_n)
        self.thruster_limits = bool(thruster_limits)

        n = self.N
        self._q_stage = np.tile(q_diag, (n + 1, 1))
        self._q_stage[0] = 0.0
        self._q_stage[n] *= terminal_weight
        self._r_diag = np.maximum(r_diag, _MIN_R)
        lbu, ubu = self.u_min.copy(), self.u_max.copy()
        if self.thruster_limits:
            lbu[2] = max(lbu[2], -self.thruster_max_n)  # thrusters 5 and 6 give -u3 each
            ubu[2] = min(ubu[2], self.thruster_max_n)
            self._D = np.array(rov_model.ALLOCATION_A[:4])  # the four horizontal thrusters
        else:
            self._D = np.zeros((0, NU))
        self._lbu, self._ubu = lbu, ubu
        ng = self._D.shape[0]

        stage = make_stage_function(rov, dt_s=self.dt_s, name=f"rov_stage_{n}")
        self.codegen_error: str | None = None
        backend: _NativeBackend | _ConicBackend | None = None
        if self.qp_solver == "hpipm" and use_codegen and native_hpipm:
            try:
                backend = _NativeBackend(self, stage, ng=ng, mode=hpipm_mode)
            except CodegenError as exc:
                self.codegen_error = str(exc)
        if backend is None:
            backend = _ConicBackend(self, stage, ng=ng, codegen=use_codegen, mode=hpipm_mode, options=qp_options)
        self._backend: _NativeBackend | _ConicBackend = backend
        self.backend = self._backend.name

        self.failures = 0
        self.consecutive_failures = 0
        self.solves = 0
        self.holding = False
        self.hold_reference: np.ndarray | None = None
        self.last_solve_ms = 0.0
        self.last_qp_iterations = 0
        self.last_status = "none"
        self.last_error: str | None = None
        self._hold_successes = 0
        self._plan_t: float | None = None
        self._plan_x: np.ndarray | None = None
        self._plan_u: np.ndarray | None = None

    # -- public ------------------------------------------------------------------------------

    @property
    def prediction(self) -> np.ndarray | None:
        """The predicted states (N+1, 12) of the last accepted plan, x_0 first (None before any)."""
        return None if self._plan_x is None else self._plan_x.copy()

    @property
    def predicted_inputs(self) -> np.ndarray | None:
        """The planned inputs u_k (N, 4) of the last accepted plan."""
        return None if self._plan_u is None else self._plan_u.copy()

    @property
    def prediction_times_s(self) -> np.ndarray | None:
        """The times [s] of the ``prediction`` rows."""
        return None if self._plan_t is None else self._plan_t + self.dt_s * np.arange(self.N + 1)

    def horizon_times(self, t_s: float) -> np.ndarray:
        """The times [s] of the N+1 stages of a tick at ``t_s``: where a reference is sampled."""
        return t_s + self.dt_s * np.arange(self.N + 1)

    def reset(self) -> None:
        """Forget the warm start and the hold (counters of failures are kept)."""
        self._plan_t = self._plan_x = self._plan_u = None
        self.holding = False
        self.hold_reference = None
        self.consecutive_failures = 0
        self._hold_successes = 0

    def stats(self) -> dict[str, Any]:
        """What the console and benchmarks report."""
        return {
            "backend": self.backend,
            "qp_solver": self.qp_solver,
            "N": self.N,
            "solves": self.solves,
            "failures": self.failures,
            "consecutive_failures": self.consecutive_failures,
            "holding": self.holding,
            "last_solve_ms": round(self.last_solve_ms, 3),
            "last_qp_iterations": self.last_qp_iterations,
            "last_status": self.last_status,
            "codegen_error": self.codegen_error,
        }

    def step(
        self, *, t_s: float, state: npt.ArrayLike, reference: npt.ArrayLike | Callable[[float], npt.ArrayLike]
    ) -> NmpcResult:
        """One control tick: the command to apply from ``t_s`` on, with this tick's prediction,
        failure (and its error) and whether the controller holds (:class:`core.types.NmpcResult`).

        ``state`` (12,): x, y, z [m] in W, roll, pitch, yaw [rad], u, v, w [m/s], p, q, r [rad/s] in B.
        ``reference``: eta_d = (x, y, z [m], psi [rad]) at t_s + k dt for k = 0..N, as an (N+1, 4)
        array, a callable t_s -> (4,), or one (4,) setpoint for the whole horizon (row 0 is not
        used: eq. 20's state cost starts at k = 1).
        """
        wall0 = time.perf_counter()
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"t_s: must be finite, got {t_s}")
        x0 = np.array(state, dtype=np.float64)
        if x0.shape != (NX,):
            raise ValueError(f"state: expected shape ({NX},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"state: contains non-finite values {x0}")
        ref = self._sample_reference(reference, t_s)  # checked even while holding
        if self.holding:
            assert self.hold_reference is not None  # set whenever holding is
            ref = np.tile(self.hold_reference, (self.N + 1, 1))

        xbar, ubar = self._warm_start(t_s, x0)
        q = self._cost_gradient(ref, xbar)
        r = np.zeros((self.N, NU))
        self.solves += 1
        ok = False
        try:
            xs, us, status, iters = self._backend.solve(xbar=xbar, ubar=ubar, x0=x0, q=q, r=r)
            self.last_status, self.last_qp_iterations = status, iters
            ok = status == "success" and bool(np.all(np.isfinite(xs)) and np.all(np.isfinite(us)))
            self.last_error = None if ok else f"QP status {status}"
        except Exception as exc:  # a solver that raises is a failed solve, never a crash
            self.last_status, self.last_error = "exception", f"{type(exc).__name__}: {exc}"

        if ok:
            self._plan_t, self._plan_x, self._plan_u = t_s, xs, us
            self.consecutive_failures = 0
            u = us[0]
            if self.holding:
                self._hold_successes += 1
                if self._hold_successes >= self.max_failures:
                    self.holding = False
        else:
            self.failures += 1
            self.consecutive_failures += 1
            u = self._fallback_input(t_s)
            if self.consecutive_failures >= self.max_failures and not self.holding:
                self.holding = True
                self.hold_reference = x0[list(ETA_INDEX)].copy()
                self._hold_successes = 0
        u = np.clip(np.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0), self.u_min, self.u_max)
        thrusts = rov_model.allocate(u, thruster_max_n=self.thruster_max_n)
        self.last_solve_ms = 1e3 * (time.perf_counter() - wall0)
        return NmpcResult(
            command=ThrustCommand(t_s=t_s, u=u, thrusts_n=thrusts),
            prediction=self.prediction,
            failed=not ok,
            error=self.last_error,
            holding=self.holding,
            status=self.last_status,
            qp_iterations=self.last_qp_iterations,
            solve_ms=self.last_solve_ms,
        )

    # -- internals ---------------------------------------------------------------------------

    def _sample_reference(self, reference: npt.ArrayLike | Callable[[float], npt.ArrayLike], t_s: float) -> np.ndarray:
        n = self.N
        if callable(reference):
            times = self.horizon_times(t_s)
            try:
                rows = [np.asarray(reference(float(t)), dtype=np.float64) for t in times]
            except (TypeError, ValueError) as exc:
                raise ValueError(f"reference: the callable failed ({exc})") from None
            if any(row.shape != (4,) for row in rows):
                raise ValueError("reference: a callable must return shape (4,) = (x, y, z, psi)")
            ref = np.stack(rows)
        else:
            try:
                ref = np.asarray(reference, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"reference: cannot convert to an array ({exc})") from None
            if ref.shape == (4,):
                ref = np.tile(ref, (n + 1, 1))
            if ref.shape != (n + 1, 4):
                raise ValueError(f"reference: expected shape ({n + 1}, 4), (4,) or a callable, got {ref.shape}")
        if not np.all(np.isfinite(ref)):
            raise ValueError("reference: contains non-finite values")
        return ref

    def _warm_start(self, t_s: float, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The linearisation trajectory: the last good plan shifted to ``t_s``, x_0 = x0."""
        n = self.N
        shift = None
        if self._plan_t is not None:
            shift = round((t_s - self._plan_t) / self.dt_s)
            if shift < 0 or shift >= n:
                shift = None
        if shift is None:
            xbar = np.tile(x0, (n + 1, 1))
            ubar = np.zeros((n, NU))
        else:
            xs, us = self._plan_x, self._plan_u
            assert xs is not None and us is not None  # set with _plan_t
            xbar = np.concatenate([xs[shift:], np.repeat(xs[-1:], shift, axis=0)])
            ubar = np.concatenate([us[shift:], np.repeat(us[-1:], shift, axis=0)])
            turns = round((xbar[0, 5] - x0[5]) / _TWO_PI)
            if turns:
                xbar[:, 5] -= _TWO_PI * turns
        xbar[0] = x0
        return xbar, ubar

    def _cost_gradient(self, ref: np.ndarray, xbar: np.ndarray) -> np.ndarray:
        """q_k = -Q_k x_ref,k (the QP's cost is 0.5 x'Qx + q'x per stage) with the yaw reference
        unwrapped to within pi of the linearisation trajectory."""
        xref = np.zeros((self.N + 1, NX))
        xref[:, 0:3] = ref[:, 0:3]
        psi_bar = xbar[:, 5]
        xref[:, 5] = psi_bar + np.mod(ref[:, 3] - psi_bar + math.pi, _TWO_PI) - math.pi
        q = -self._q_stage * xref
        q[0] = 0.0
        return q

    def _fallback_input(self, t_s: float) -> np.ndarray:
        """The previous good plan's input at ``t_s``; zero (neutral thrusters) once it has run out."""
        if self._plan_t is not None:
            k = round((t_s - self._plan_t) / self.dt_s)
            if 0 <= k < self.N:
                assert self._plan_u is not None  # set with _plan_t
                u: np.ndarray = self._plan_u[k].copy()
                return u
        return np.zeros(NU)


def _vector(name: str, value: npt.ArrayLike, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected {n} finite numbers, got {value!r}")
    return arr


class _NativeBackend:
    """HPIPM through the compiled C wrapper (core.control.codegen.NativeRti)."""

    def __init__(self, mpc: Nmpc, stage: ca.Function, *, ng: int, mode: str):
        n = mpc.N
        self.rti = NativeRti(stage, N=n, ng=ng, mode=mode, iter_max=50, tol=1e-6)
        self.rti.set_constant(
            Q=np.stack([np.diag(row) for row in mpc._q_stage]),
            R=np.tile(np.diag(mpc._r_diag), (n, 1, 1)),
            lbu=np.tile(mpc._lbu, (n, 1)),
            ubu=np.tile(mpc._ubu, (n, 1)),
            D=np.tile(mpc._D, (n, 1, 1)),
            lg=np.full((n, ng), -mpc.thruster_max_n),
            ug=np.full((n, ng), mpc.thruster_max_n),
        )
        self.name = f"hpipm (compiled C, mode {mode})"

    def solve(
        self, *, xbar: np.ndarray, ubar: np.ndarray, x0: np.ndarray, q: np.ndarray, r: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        xs, us, status, iters, _ = self.rti.step(xbar=xbar, ubar=ubar, x0=x0, q=q, r=r)
        return xs, us, HPIPM_STATUS.get(status, f"status {status}"), iters


class _ConicBackend:
    """The same QP given to a CasADi conic solver in multiple-shooting form.

    Variables w = (x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N); constraints per stage k: the
    linearised dynamics A_k x_k + B_k u_k - x_{k+1} = -b_k, then D u_k in [lg, ug] (the order
    HPIPM's and fatrop's structure detection expect); x_0 fixed by its bounds. The sparsity is
    built once; each tick only the numbers change. The linearisation of all N intervals is one
    mapped CasADi function, compiled when ``codegen`` is on and a compiler works.
    """

    def __init__(
        self, mpc: Nmpc, stage: ca.Function, *, ng: int, codegen: bool, mode: str, options: dict[str, Any] | None
    ):
        n, nx, nu = mpc.N, NX, NU
        self.n, self.ng = n, ng
        self.block = nx + nu
        self.nw = n * self.block + nx
        self.na = n * (nx + ng)
        lin = stage.map(f"rov_lin_{n}", "serial", n, [], [])
        compiled = "interpreted"
        if codegen:
            try:
                x_chk = np.tile(np.linspace(-0.2, 0.3, nx)[:, None], (1, n))
                u_chk = np.tile(np.linspace(5.0, -5.0, nu)[:, None], (1, n))
                lin = compile_function(lin, check_inputs=[x_chk, u_chk])
                compiled = "compiled"
            except CodegenError as exc:
                mpc.codegen_error = mpc.codegen_error or str(exc)
        self.lin = lin
        # Hessian (constant) and the sparsity of the constraint matrix
        h = np.zeros(self.nw)
        for k in range(1, n + 1):
            h[k * self.block : k * self.block + nx] = mpc._q_stage[k]
        for k in range(n):
            h[k * self.block + nx : k * self.block + nx + nu] = mpc._r_diag
        h = h + (_DENSE_REG if mpc.qp_solver == "daqp" else _CONIC_REG)
        self.H = ca.DM(ca.Sparsity.diag(self.nw), h)
        rows, cols, src = [], [], []  # src: index into [A_0 | B_0 | A_1 | ... (column-major)] or const
        n_dyn = n * (nx * nx + nx * nu)
        consts = [-1.0, *list(mpc._D.ravel())]
        for k in range(n):
            r0, cx, cu, cn = k * (nx + ng), k * self.block, k * self.block + nx, (k + 1) * self.block
            base = k * (nx * nx + nx * nu)
            for j in range(nx):
                for i in range(nx):
                    rows.append(r0 + i)
                    cols.append(cx + j)
                    src.append(base + j * nx + i)
            for j in range(nu):
                for i in range(nx):
                    rows.append(r0 + i)
                    cols.append(cu + j)
                    src.append(base + nx * nx + j * nx + i)
            for i in range(nx):
                rows.append(r0 + i)
                cols.append(cn + i)
                src.append(n_dyn)
            for i in range(ng):
                for j in range(nu):
                    if mpc._D[i, j] != 0.0:
                        rows.append(r0 + nx + i)
                        cols.append(cu + j)
                        src.append(n_dyn + 1 + i * nu + j)
        sp = ca.Sparsity.triplet(self.na, self.nw, rows, cols)
        # the order of the structural non-zeros (column-major) relative to our triplets
        order = np.lexsort((np.asarray(rows), np.asarray(cols)))
        self.A_sp = sp
        self.a_src = np.asarray(src)[order]
        self.consts = np.asarray(consts)
        opts = _conic_options(mpc.qp_solver, n=n, ng=ng, mode=mode)
        opts.update(options or {})
        self.solver = ca.conic("mpc_qp", mpc.qp_solver, {"h": self.H.sparsity(), "a": sp}, opts)
        self.lbx = np.full(self.nw, -np.inf)
        self.ubx = np.full(self.nw, np.inf)
        for k in range(n):
            self.lbx[k * self.block + nx : (k + 1) * self.block] = mpc._lbu
            self.ubx[k * self.block + nx : (k + 1) * self.block] = mpc._ubu
        self.lba = np.zeros(self.na)
        self.uba = np.zeros(self.na)
        if ng:
            for k in range(n):
                r0 = k * (nx + ng) + nx
                self.lba[r0 : r0 + ng] = -mpc.thruster_max_n
                self.uba[r0 : r0 + ng] = mpc.thruster_max_n
        self.lam_x = np.zeros(self.nw)
        self.lam_a = np.zeros(self.na)
        self.name = f"{mpc.qp_solver} (CasADi conic, {compiled} linearisation)"

    def solve(
        self, *, xbar: np.ndarray, ubar: np.ndarray, x0: np.ndarray, q: np.ndarray, r: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n, nx, nu, ng = self.n, NX, NU, self.ng
        xk = xbar[:n].copy()
        xk[0] = x0
        x_next, a, b = (np.asarray(v) for v in self.lin(xk.T, ubar.T))
        a = a.reshape(nx, nx, n, order="F")  # a[:, :, k] = A_k
        b = b.reshape(nx, nu, n, order="F")
        x_next = x_next.T
        src = np.concatenate(
            [
                np.concatenate(
                    [a.transpose(2, 1, 0).reshape(n, -1), b.transpose(2, 1, 0).reshape(n, -1)], axis=1
                ).ravel(),
                self.consts,
            ]
        )
        a_num = ca.DM(self.A_sp, src[self.a_src])
        offset = x_next - np.einsum("ijk,kj->ki", a, xk) - np.einsum("ijk,kj->ki", b, ubar)
        lba, uba = self.lba.copy(), self.uba.copy()
        gap = lba.reshape(n, nx + ng)
        gap[:, :nx] = -offset
        uba.reshape(n, nx + ng)[:, :nx] = -offset
        g = np.zeros(self.nw)
        g[: n * self.block].reshape(n, self.block)[:, :nx] = q[:n]
        g[: n * self.block].reshape(n, self.block)[:, nx:] = r
        g[n * self.block :] = q[n]
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[:nx] = x0
        ubx[:nx] = x0
        w0 = np.concatenate([np.concatenate([xbar[:n], ubar], axis=1).ravel(), xbar[n]])
        sol = self.solver(
            h=self.H, g=g, a=a_num, lba=lba, uba=uba, lbx=lbx, ubx=ubx, x0=w0, lam_x0=self.lam_x, lam_a0=self.lam_a
        )
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        blocks = w[: n * self.block].reshape(n, self.block)
        xs = np.concatenate([blocks[:, :nx], w[n * self.block :][None]], axis=0)
        us = blocks[:, nx:].copy()
        success = bool(stats.get("success", False))
        if success:
            self.lam_x = np.nan_to_num(np.asarray(sol["lam_x"]).ravel())
            self.lam_a = np.nan_to_num(np.asarray(sol["lam_a"]).ravel())
        status = "success" if success else str(stats.get("return_status", "failed"))
        iters = stats.get("iter_count", -1)
        return xs, us, status, int(iters) if isinstance(iters, (int, float)) else -1


def _conic_options(solver: str, *, n: int, ng: int, mode: str) -> dict[str, Any]:
    """Quiet, reasonably tight settings per CasADi conic plugin."""
    structure = {"N": n, "nx": [NX] * (n + 1), "nu": [NU] * n + [0], "ng": [ng] * n + [0]}
    opts: dict[str, Any] = {"error_on_fail": False}
    if solver == "hpipm":
        opts.update(structure)
        opts["hpipm"] = {"mode": mode, "iter_max": 50}
    elif solver == "fatrop":
        opts.update(structure)
        opts["structure_detection"] = "manual"
        opts["fatrop"] = {"print_level": 0}
    elif solver == "osqp":
        opts["osqp"] = {"verbose": False, "eps_abs": 1e-5, "eps_rel": 1e-5, "max_iter": 4000, "polish": True}
    elif solver == "qrqp":
        opts.update({"print_iter": False, "print_header": False, "print_info": False})
    elif solver == "qpoases":
        opts.update({"printLevel": "none"})
    elif solver == "highs":
        opts["highs"] = {"output_flag": False}
    elif solver == "proxqp":
        opts["proxqp"] = {"verbose": False}
    return opts
