"""The EGO-Planner method (Zhou et al., RA-L 2021) on the sonar's occupancy grid.

One call of :meth:`EgoPlanner.plan`, from a start state (position, velocity, acceleration) to rest
at a local goal:

1. **Initial trajectory.** A straight line to the goal, timed by a speed profile at 90 % of
   ``max_vel_m_s`` / ``max_acc_m_s2`` (:func:`trapezoid_profile`: from the start's speed along the
   line, smooth-step ramps, cruise, down to rest), sampled every knot interval and fitted
   (:func:`core.planning.bspline.fit`) with the start's velocity and acceleration and zero end
   velocity and acceleration. The knot interval is ``control_point_spacing_m / max_vel_m_s``
   (EGO's 0.4 m at full speed), shortened so that the curve has at least 6 segments. The first
   three control points are then set exactly from the start state and the last three to the
   goal, and stay fixed: the trajectory starts in the current state (replans join smoothly) and
   ends at rest on the goal. A collision-free line is returned as it is (after the limit check).
2. **{p, v} pairs** (EGO's ``initControlPoints``). The curve is sampled; each run of samples that
   may touch an inflated cell gets an A* guide path between the free samples either side of it.
   The free control points that dominate the run's segments (``Q_{s+1}``, ``Q_{s+2}`` of each
   segment s) get a pair: ``v`` points from the control point to where the guide crosses the plane
   through it normal to the tangent ``Q_{j+1} - Q_{j-1}`` (the nearest guide point if it does not
   cross); ``p`` is the obstacle surface on that line (marching from the guide towards the control
   point, the last free sample before the first inflated one; the control point itself when the
   whole line is free).
3. **Optimisation** of the free control points with L-BFGS (:func:`lbfgs`, ours, preconditioned by
   the smoothness Hessian) on ``lambda_smooth J_s + lambda_collision J_c + lambda_feasibility J_d``:

   - ``J_s = sum |Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i|^2 / s^2``: squared third differences
     (jerk, up to the constant dt^-3), dimensionless with the control point spacing ``s``;
   - ``J_c = sum_pairs F((c - d) / c)``, ``d = (Q - p) . v``, ``c = clearance_m``: ``F(x) = 0`` for
     x <= 0, ``x^3`` for 0 < x <= 1, ``3x^2 - 3x + 1`` beyond (EGO's C2 penalty, dimensionless: 1
     on the inflated surface);
   - ``J_d = sum max(|V_i|^2 / vmax^2 - 1, 0)^2 + sum max(|A_i|^2 / amax^2 - 1, 0)^2`` on the
     velocity and acceleration control points: norms, not EGO's per-axis limits, since by the
     convex hull property ``|V_i| <= vmax`` bounds the speed itself.

   Dimensionless terms keep Table 4's weights meaningful at this ROV's 0.45 m/s (EGO's metre and
   m/s units were tuned for 2 m/s drones); that scaling is our choice.
4. **Rebound.** After each round (``optimizer_iterations`` iterations) the curve is checked again;
   runs that still collide get new A* guides and pairs, except for control points an existing pair
   already sees inside its obstacle (``d < 0``: EGO's rule), and the collision weight doubles with
   every round (ours: without it the smoothness term can hold a point on the surface for ever).
   At most ``max_rebounds`` rounds.
5. **Time reallocation.** ``r = max(speed_max / max_vel, sqrt(acc_max / max_acc))`` from the exact
   acceleration maximum (acceleration is piecewise linear: its maximum is a knot value ``|A_i|``)
   and the speed's (a quartic per segment, evaluated densely). If ``r > 1`` the knot interval is
   stretched by ``r``, which scales every speed by 1/r and acceleration by 1/r^2. From rest that is
   exact (the start points coincide for any knot interval). From a moving start the fixed start
   points are recomputed for the new interval (the start state is kept) and the curve is refined
   (one round with the feasibility term 100 x stronger, aiming at 97 % of the limits) and checked
   again, at most ``max_time_reallocations`` times. Of the collision-free candidates, the one
   needing the least stretch is kept, and whatever excess it has left is removed by stretching
   alone (same curve, still collision-free; the start speed then shrinks by that ratio, reported as
   ``start_velocity_scaled``).
6. **Check.** A curve is accepted only if it cannot touch an inflated cell: samples at most half a
   cell apart, each checked with a margin covering the path to its neighbours
   (:meth:`EgoPlanner.curve_blocked`). The goal must have half a cell of free space around it.
   If the rebound fails, the method runs once more from the A* path of the whole start-goal
   segment (resampled by the speed profile) as the initial trajectory.

A* guides (ours where EGO is silent): heuristic weight ``astar_heuristic_weight``, no corner
cutting, and an extra cost in the shell ``astar_near_margin_m`` outside the inflation so that guides
avoid slots a smooth curve cannot follow; if that search runs out of budget, once more with three
times the weight. ``plan_time_budget_ms`` bounds the whole plan (with ``wall_budgets`` off, only
the work budgets bound it: rounds, iterations, A* expansions). A failure never returns a
trajectory, always a reason.
"""

from __future__ import annotations

import ctypes
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
import numpy.typing as npt

from core.config import PlannerConfig
from core.native import CodegenError, CompiledPart, load_c_function
from core.planning import bspline
from core.planning.astar import AStarResult, astar
from core.planning.occupancy import Occupancy
from core.types import Trajectory, as_array

__all__ = ["EgoPlanner", "PlanResult", "lbfgs", "native_error", "prepare_native", "trapezoid_profile"]

PROFILE_FRACTION = 0.9  # of max_vel / max_acc for the initial timing
MIN_SEGMENTS = 6
SPEED_SAMPLES_PER_SEGMENT = 64
SPEED_MARGIN = 1e-4  # relative, covers the sampling of the speed's maximum
GOAL_MARGIN_CELLS = 0.5  # a goal needs this much free space around it (L-inf, in cells)
REFINE_FEASIBILITY_SCALE = 100.0  # the feasibility term's weight factor while refining after a stretch
FEASIBILITY_TARGET = 0.97  # the refinement aims a little below the limits
PRECONDITION_SHIFT = 10.0  # the preconditioner's diagonal shift, times the collision curvature scale kc / c^2
COLLISION_ESCALATION = 2.0  # the collision weight doubles with every rebound round of one loop
MAX_ESCALATION = 64.0  # ... up to this factor (stiffer only kinks the curve)

_CORNER_SIGNS = np.array([[i, j, k] for i in (-1.0, 1.0) for j in (-1.0, 1.0) for k in (-1.0, 1.0)])
_CORNER_SIGNS.setflags(write=False)
_END_WEIGHTS = bspline.segment_weights([1.0])  # (1, 4): a segment's weights at its end, u = 1
_END_WEIGHTS.setflags(write=False)
_add_reduce = np.add.reduce

_Pairs: TypeAlias = tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]
"""The rebound pairs, one array per round: (control point indices, surface points p, directions v)."""


@dataclass
class PlanResult:
    """The outcome of one plan: ``ok`` with a ``trajectory``, or not with a ``reason``.
    ``stats``: rounds, astar_calls, astar_expanded, iterations, pairs, reallocations,
    time_ratio, start_velocity_scaled, fallback (the A* initial path was used), escalation (the
    last collision weight factor), and the timings in ms (``astar_ms``, ``optimise_ms``).
    ``guides_m``: the A* guide paths (each (K, 3) in W) the plan searched, in order (for views)."""

    ok: bool
    trajectory: Trajectory | None
    reason: str = ""
    elapsed_ms: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    guides_m: tuple[np.ndarray, ...] = ()


def _vec(name: str, value: npt.ArrayLike) -> np.ndarray:
    """A finite 3-vector as a writable float64 array, or a ValueError naming ``name``."""
    return np.array(as_array(name, value, (3,)))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def trapezoid_profile(
    distance_m: float, v_start_m_s: float, v_max_m_s: float, a_max_m_s2: float
) -> tuple[float, Callable[[npt.ArrayLike], np.ndarray]]:
    """A 1-D speed profile along a path of ``distance_m``: from ``v_start`` (clipped to
    [0, v_max] and to what can still stop in the distance) up to at most ``v_max`` and down to rest
    at the end, with smooth-step speed ramps (``v = v0 + (v1 - v0)(3x^2 - 2x^3)``, peak
    acceleration ``a_max``) so that a B-spline fitted to it does not ring. Returns
    ``(duration_s, s(t))`` with ``s`` vectorised."""
    d = max(float(distance_m), 0.0)
    a = float(a_max_m_s2)
    vs = min(max(float(v_start_m_s), 0.0), float(v_max_m_s), math.sqrt(d * a / 0.75))
    vc = float(v_max_m_s)
    if 0.75 * (vc * vc - vs * vs) / a + 0.75 * vc * vc / a > d:
        vc = math.sqrt((d * a / 0.75 + vs * vs) / 2.0)
    t1 = 1.5 * (vc - vs) / a
    d1 = 0.5 * (vs + vc) * t1
    t3 = 1.5 * vc / a
    d3 = 0.5 * vc * t3
    t2 = max(d - d1 - d3, 0.0) / vc if vc > 0 else 0.0
    total = t1 + t2 + t3

    def ramp_distance(x: np.ndarray, v0: float, v1: float, duration: float) -> np.ndarray:
        # integral of v0 + (v1 - v0)(3x^2 - 2x^3) over [0, x] times the duration
        return duration * (v0 * x + (v1 - v0) * (x**3 - 0.5 * x**4))

    def s_of_t(t: npt.ArrayLike) -> np.ndarray:
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, total)
        x1 = np.clip(t / t1, 0.0, 1.0) if t1 > 0 else np.ones_like(t)
        s1 = ramp_distance(x1, vs, vc, t1)
        s2 = d1 + vc * np.clip(t - t1, 0.0, t2)
        x3 = np.clip((t - t1 - t2) / t3, 0.0, 1.0) if t3 > 0 else np.zeros_like(t)
        s3 = ramp_distance(x3, vc, 0.0, t3)
        s = np.where(t < t1, s1, np.where(t < t1 + t2, s2, d1 + vc * t2 + s3))
        return np.clip(s, 0.0, d)

    return total, s_of_t


def lbfgs(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    *,
    max_iterations: int,
    memory: int = 8,
    first_step: float = 0.1,
    gtol: float = 1e-7,
    ftol: float = 1e-10,
    inverse_hessian0: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, int, int]:
    """Minimise ``fun(x) -> (f, grad)`` from ``x0`` with limited-memory BFGS (Nocedal & Wright,
    Numerical Optimization, Algorithm 7.4/7.5: the two-loop recursion) and a backtracking Armijo
    line search; a pair (s, y) is kept only when s.y > 0, so the implied Hessian stays positive
    definite. ``inverse_hessian0(q) -> H0 q`` is the initial inverse Hessian (a preconditioner);
    without it H0 = gamma I (the usual s.y / y.y scaling) and the first step moves at most
    ``first_step`` (units of x). Returns ``(x, iterations, evaluations)``.

    Ours rather than scipy's L-BFGS-B: on this 2-core machine scipy's bundled, threaded BLAS made
    each L-BFGS-B iteration cost milliseconds on 150-variable problems (it is ~20 us here)."""
    x = np.array(x0, dtype=np.float64)
    f, g = fun(x)
    evaluations = 1
    s_hist: list[np.ndarray] = []
    y_hist: list[np.ndarray] = []
    rho_hist: list[float] = []
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if float(np.max(np.abs(g))) < gtol:
            iterations -= 1
            break
        q = g.copy()
        alphas = []
        for s, y, rho in zip(reversed(s_hist), reversed(y_hist), reversed(rho_hist), strict=True):
            a = rho * float(s @ q)
            q -= a * y
            alphas.append(a)
        if inverse_hessian0 is not None:
            q = inverse_hessian0(q)
        elif s_hist:
            q *= float(s_hist[-1] @ y_hist[-1]) / float(y_hist[-1] @ y_hist[-1])
        else:
            q *= min(1.0, first_step / max(float(np.linalg.norm(g)), 1e-300))
        for s, y, rho, a in zip(s_hist, y_hist, rho_hist, reversed(alphas), strict=True):
            b = rho * float(y @ q)
            q += (a - b) * s
        d = -q
        slope = float(g @ d)
        if slope >= 0.0:  # not a descent direction: restart from steepest descent
            s_hist.clear()
            y_hist.clear()
            rho_hist.clear()
            d = -(
                inverse_hessian0(g)
                if inverse_hessian0 is not None
                else g * min(1.0, first_step / max(float(np.linalg.norm(g)), 1e-300))
            )
            slope = float(g @ d)
        step = 1.0
        while True:
            x_new = x + step * d
            f_new, g_new = fun(x_new)
            evaluations += 1
            if f_new <= f + 1e-4 * step * slope or step < 1e-8:
                break
            step *= 0.5
        if f_new > f:  # the line search found nothing better
            break
        s = x_new - x
        y = g_new - g
        sy = float(s @ y)
        if sy > 1e-12:
            s_hist.append(s)
            y_hist.append(y)
            rho_hist.append(1.0 / sy)
            if len(s_hist) > memory:
                s_hist.pop(0), y_hist.pop(0), rho_hist.pop(0)
        converged = abs(f - f_new) <= ftol * max(1.0, abs(f))
        x, f, g = x_new, f_new, g_new
        if converged:
            break
    return x, iterations, evaluations


_Cost: TypeAlias = Callable[[np.ndarray], tuple[float, np.ndarray]]


def _numpy_cost(
    base: np.ndarray,
    idx: np.ndarray,
    pp: np.ndarray,
    pv: np.ndarray,
    *,
    sf: float,
    ks: float,
    kc: float,
    kd: float,
    dt: float,
    vm2: float,
    am2: float,
) -> _Cost:
    """The optimiser's cost and gradient over the free control points (see the module docstring,
    step 3): ``base`` (m, 3) the control points (the first and last three fixed), the pairs'
    control point indices ``idx``, surface points ``pp`` and directions ``pv``; ``sf`` the
    clearance [m], ``ks``, ``kc``, ``kd`` the weights, ``dt`` the knot interval [s], ``vm2`` and
    ``am2`` the squared limits. The numpy reference of the compiled cost (``ego.c``)."""
    m = base.shape[0]
    idx3 = (3 * idx[:, None] + np.arange(3)).ravel()
    free = slice(3, m - 3)
    counts_shape = (m, 3)

    def cost(x: np.ndarray) -> tuple[float, np.ndarray]:
        qq = base.copy()
        qq[free] = x.reshape(-1, 3)
        g = np.zeros(counts_shape)
        jerk = qq[3:] - 3.0 * qq[2:-1] + 3.0 * qq[1:-2] - qq[:-3]
        f = ks * float(np.sum(jerk * jerk))
        gj = 2.0 * ks * jerk
        g[3:] += gj
        g[2:-1] -= 3.0 * gj
        g[1:-2] += 3.0 * gj
        g[:-3] -= gj
        if idx.size:
            d = np.einsum("pd,pd->p", qq[idx] - pp, pv)
            xx = (sf - d) / sf
            pos = xx > 0.0
            inner = xx <= 1.0
            fval = np.where(pos, np.where(inner, xx**3, 3.0 * xx * xx - 3.0 * xx + 1.0), 0.0)
            dval = np.where(pos, np.where(inner, 3.0 * xx * xx, 6.0 * xx - 3.0), 0.0)
            f += kc * float(fval.sum())
            gc = (-kc / sf) * dval[:, None] * pv
            # one bincount over (point, axis) bins: per bin the same sums in the same order
            g += np.bincount(idx3, weights=gc.ravel(), minlength=3 * m).reshape(m, 3)
        vel = np.diff(qq, axis=0) / dt
        ev = np.einsum("id,id->i", vel, vel) / vm2 - 1.0
        ev = np.maximum(ev, 0.0)
        f += kd * float(np.sum(ev * ev))
        gv = (kd * 4.0 / vm2 / dt) * ev[:, None] * vel
        g[1:] += gv
        g[:-1] -= gv
        acc = (qq[2:] - 2.0 * qq[1:-1] + qq[:-2]) / dt**2
        ea = np.einsum("id,id->i", acc, acc) / am2 - 1.0
        ea = np.maximum(ea, 0.0)
        f += kd * float(np.sum(ea * ea))
        ga = (kd * 4.0 / am2 / dt**2) * ea[:, None] * acc
        g[2:] += ga
        g[1:-1] -= 2.0 * ga
        g[:-2] += ga
        return f, g[free].ravel()

    return cost


def _compiled_cost(
    fn: Callable[..., None],
    base: np.ndarray,
    idx: np.ndarray,
    pp: np.ndarray,
    pv: np.ndarray,
    *,
    sf: float,
    ks: float,
    kc: float,
    kd: float,
    dt: float,
    vm2: float,
    am2: float,
) -> _Cost:
    """:func:`_numpy_cost` compiled (``ts_ego_cost`` of ``ego.c``): the same cost and gradient bit
    for bit. The element-wise work runs in C; the four sums of squares stay numpy's ``np.sum``
    over the arrays it writes (numpy's pairwise summation), added up as the reference does."""
    m = base.shape[0]
    if base.shape != (m, 3) or m < 7:
        raise ValueError(f"base: expected (m >= 7, 3) control points (one free at least), got {base.shape}")
    if len(idx) and (int(idx.min()) < 0 or int(idx.max()) >= m):
        raise ValueError(f"idx: pair control point indices must lie in 0..{m - 1}")
    base = np.ascontiguousarray(base, dtype=np.float64)
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    pp = np.ascontiguousarray(pp, dtype=np.float64)
    pv = np.ascontiguousarray(pv, dtype=np.float64)
    n_pairs = len(idx)
    qq, vel, acc, bins = np.empty((m, 3)), np.empty((m - 1, 3)), np.empty((m - 2, 3)), np.empty(3 * m)
    jerk2, fval, ev2, ea2 = np.empty((m - 3, 3)), np.empty(n_pairs), np.empty(m - 1), np.empty(m - 2)
    # the reference's scalars, in its order of operations
    scalars = (sf, 2.0 * ks, -kc / sf, dt, vm2, kd * 4.0 / vm2 / dt, dt**2, am2, kd * 4.0 / am2 / dt**2)
    fixed = (base.ctypes.data, m, idx.ctypes.data, pp.ctypes.data, pv.ctypes.data, n_pairs, *scalars)
    work = (qq.ctypes.data, vel.ctypes.data, acc.ctypes.data, bins.ctypes.data)
    terms = (jerk2.ctypes.data, fval.ctypes.data, ev2.ctypes.data, ea2.ctypes.data)

    keep = (base, idx, pp, pv, qq, vel, acc, bins)

    def cost(x: np.ndarray, _buffers: tuple[np.ndarray, ...] = keep) -> tuple[float, np.ndarray]:
        # _buffers: the arrays behind the addresses in fixed and work live as long as cost does
        x = np.ascontiguousarray(x, dtype=np.float64)
        g = np.empty((m, 3))
        fn(x.ctypes.data, *fixed, *work, g.ctypes.data, *terms)
        # np.sum(a) is np.add.reduce(a, axis=None): the same reduction without np.sum's dispatch
        f = ks * float(_add_reduce(jerk2, axis=None))
        if n_pairs:
            f += kc * float(_add_reduce(fval, axis=None))
        f += kd * float(_add_reduce(ev2, axis=None))
        f += kd * float(_add_reduce(ea2, axis=None))
        return f, g[3 : m - 3].ravel()

    return cost


_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[Callable[..., None]] = CompiledPart(
    lambda: _load_native(),
    fallback="planner: the optimiser runs its numpy cost (slower)",
    logger=_log,
)


def native_error() -> str | None:
    """Why the compiled optimiser cost is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error


def prepare_native() -> str | None:
    """Build (or load from the cache) the compiled optimiser cost now; returns :func:`native_error`.
    Once per process; :class:`EgoPlanner` calls it when it is made."""
    return _NATIVE.prepare()


def _native_cost() -> Callable[..., None] | None:
    """``ts_ego_cost`` of ``ego.c`` (built at first use, cached per user by :mod:`core.native`), or
    None when it cannot be built or disagrees with :func:`_numpy_cost` on a check set: then the
    numpy cost runs, a warning is logged once, and :func:`native_error` says why."""
    return _NATIVE.get()


def _load_native() -> Callable[..., None]:
    d, p = ctypes.c_double, ctypes.c_void_p
    fn: Callable[..., None] = load_c_function(
        package="core.planning",
        source="ego.c",
        library="tiltscan_ego",
        symbol="ts_ego_cost",
        restype=None,
        argtypes=[
            p,
            p,
            ctypes.c_longlong,
            p,
            p,
            p,
            ctypes.c_longlong,
            d,
            d,
            d,
            d,
            d,
            d,
            d,
            d,
            d,
            p,
            p,
            p,
            p,
            p,
            p,
            p,
            p,
            p,
        ],
    )
    _check_native(fn)
    return fn


def _check_native(fn: Callable[..., None]) -> None:
    """The compiled cost against :func:`_numpy_cost` on fixed random curves and pairs, inside and
    beyond the penalty's knee and the limits: raises :class:`CodegenError` on any difference of a
    bit (a compiler, a libm or a numpy build that rounds otherwise), so the numpy cost runs."""
    rng = np.random.default_rng(2024)
    for m, n_pairs in ((7, 0), (12, 5), (40, 60), (90, 200)):
        base = np.cumsum(rng.normal(scale=0.3, size=(m, 3)), axis=0)
        idx = rng.integers(3, m - 3, n_pairs)
        pp = base[idx] + rng.normal(scale=0.2, size=(n_pairs, 3))
        pv = rng.normal(size=(n_pairs, 3))
        pv /= np.linalg.norm(pv, axis=1, keepdims=True)
        options = {"sf": 0.3, "ks": 6.25, "kc": 2.0, "kd": 0.5, "dt": 0.6, "vm2": 0.04, "am2": 0.01}
        x = (base[3 : m - 3] + rng.normal(scale=0.1, size=(m - 6, 3))).ravel()
        f_ref, g_ref = _numpy_cost(base, idx, pp, pv, **options)(x)
        f, g = _compiled_cost(fn, base, idx, pp, pv, **options)(x)
        if f != f_ref or g.tobytes() != g_ref.tobytes():
            raise CodegenError(f"the compiled optimiser cost disagrees with the numpy one (m = {m}, {n_pairs} pairs)")


def _along_polyline(path: np.ndarray, s: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    return np.stack([np.interp(s, cum, path[:, k]) for k in range(3)], axis=1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive index ranges of the True runs of a bool array."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


class EgoPlanner:
    """EGO-style B-spline planning on an :class:`Occupancy` (see the module docstring).
    ``native`` (default) runs the optimiser's cost and gradient compiled (``ego.c``, built at
    first use by :mod:`core.native`): the same numbers bit for bit as its numpy cost, which runs
    without a C compiler (:func:`native_error` says why) or with ``native=False``; :attr:`native`
    says which runs."""

    def __init__(self, config: PlannerConfig, occupancy: Occupancy, *, native: bool = True):
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        self._native = native and _native_cost() is not None
        self.config = config
        self.occupancy = occupancy
        self._weights_cache: dict[int, np.ndarray] = {}
        self._precond_cache: dict[tuple[int, float, float], np.ndarray] = {}
        self._deadline = math.inf
        self._guides: list[np.ndarray] = []  # the A* guide paths of the plan in progress

    @property
    def native(self) -> bool:
        """The optimiser's cost runs compiled (else its numpy reference)."""
        return self._native

    def set_config(self, config: PlannerConfig, occupancy: Occupancy | None = None) -> None:
        self.config = config
        if occupancy is not None:
            self.occupancy = occupancy

    # -- public --------------------------------------------------------------------------------

    def plan(
        self,
        *,
        start_m: npt.ArrayLike,
        goal_m: npt.ArrayLike,
        start_velocity_m_s: npt.ArrayLike = (0.0, 0.0, 0.0),
        start_acceleration_m_s2: npt.ArrayLike = (0.0, 0.0, 0.0),
        t0_s: float = 0.0,
        yaw0_rad: float = 0.0,
    ) -> PlanResult:
        """Plan from the start state to rest at ``goal_m`` (all (3,) in W; the trajectory starts at
        ``t0_s``, ``yaw0_rad`` is held until the vehicle moves). Raises ValueError for non-finite
        input or a start or goal outside the map; returns ``ok=False`` with a reason when no safe
        trajectory was found (start or goal inside the inflation, A* failed, collisions left)."""
        t_start = time.perf_counter()
        start = _vec("start_m", start_m)
        goal = _vec("goal_m", goal_m)
        v0 = _vec("start_velocity_m_s", start_velocity_m_s)
        a0 = _vec("start_acceleration_m_s2", start_acceleration_m_s2)
        for name, value in (("t0_s", t0_s), ("yaw0_rad", yaw0_rad)):
            if not math.isfinite(float(value)):
                raise ValueError(f"{name}: must be finite, got {value}")
        occ = self.occupancy
        inside = occ.contains(np.stack([start, goal]))
        if not inside[0]:
            raise ValueError(
                f"start_m: {start.tolist()} lies outside the planner's map "
                f"{occ.origin_m.tolist()} .. {occ.upper_m.tolist()}"
            )
        if not inside[1]:
            raise ValueError(
                f"goal_m: {goal.tolist()} lies outside the planner's map "
                f"{occ.origin_m.tolist()} .. {occ.upper_m.tolist()}"
            )
        cfg = self.config
        v0 = _clip_norm(v0, cfg.max_vel_m_s)
        a0 = _clip_norm(a0, cfg.max_acc_m_s2)
        self._deadline = t_start + cfg.plan_time_budget_ms / 1e3 if cfg.wall_budgets else math.inf
        self._guides = []
        stats = {
            "rounds": 0,
            "astar_calls": 0,
            "astar_expanded": 0,
            "astar_ms": 0.0,
            "iterations": 0,
            "optimise_ms": 0.0,
            "pairs": 0,
            "reallocations": 0,
            "time_ratio": 1.0,
            "start_velocity_scaled": False,
            "fallback": False,
            "escalation": 1.0,
        }

        def done(ok: bool, traj: Trajectory | None, reason: str = "") -> PlanResult:
            return PlanResult(ok, traj, reason, 1e3 * (time.perf_counter() - t_start), stats, tuple(self._guides))

        blocked = occ.inflated(np.stack([start, goal]))
        if blocked[0]:
            return done(False, None, "start lies inside an inflated obstacle")
        if blocked[1]:
            return done(False, None, "goal lies inside an inflated obstacle")
        if not self.goal_clear(goal[None])[0]:
            return done(False, None, f"goal lies within {GOAL_MARGIN_CELLS:g} cell of an inflated cell")
        if float(np.linalg.norm(goal - start)) < 1e-6 and float(np.linalg.norm(v0)) < 1e-6:
            at_goal = np.repeat(goal[None, :], 4, axis=0)
            return done(
                True, Trajectory(at_goal, 1.0, t0_s, yaw0_rad=yaw0_rad, yaw_min_speed_m_s=cfg.yaw_min_speed_m_s)
            )

        path = np.stack([start, goal])
        q, dt, reason = self._solve(path, start, v0, a0, goal, stats)
        if q is None and time.perf_counter() < self._deadline:
            guide = self._guide(start, goal, stats)
            if not guide.ok:
                return done(False, None, f"{reason}; whole-segment {guide.reason}")
            if time.perf_counter() > self._deadline:
                return done(False, None, f"{reason}; plan time budget of {cfg.plan_time_budget_ms:g} ms exhausted")
            stats["fallback"] = True
            q, dt, reason2 = self._solve(guide.path_m, start, v0, a0, goal, stats)
            if q is None:
                return done(False, None, f"{reason}; from the A* path: {reason2}")
        elif q is None:
            return done(False, None, f"{reason}; plan time budget of {cfg.plan_time_budget_ms:g} ms exhausted")
        assert dt is not None  # _solve gives dt with q
        traj = Trajectory(q, dt, t0_s, yaw0_rad=yaw0_rad, yaw_min_speed_m_s=cfg.yaw_min_speed_m_s)
        return done(True, traj)

    def straight(
        self,
        *,
        start_m: npt.ArrayLike,
        goal_m: npt.ArrayLike,
        start_velocity_m_s: npt.ArrayLike = (0.0, 0.0, 0.0),
        start_acceleration_m_s2: npt.ArrayLike = (0.0, 0.0, 0.0),
        t0_s: float = 0.0,
        yaw0_rad: float = 0.0,
    ) -> Trajectory:
        """The initial trajectory only (straight, timed, within the limits; no obstacle check):
        what a short escape move out of the inflation uses."""
        start = _vec("start_m", start_m)
        goal = _vec("goal_m", goal_m)
        cfg = self.config
        v0 = _clip_norm(_vec("start_velocity_m_s", start_velocity_m_s), cfg.max_vel_m_s)
        a0 = _clip_norm(_vec("start_acceleration_m_s2", start_acceleration_m_s2), cfg.max_acc_m_s2)
        q, dt = self._initial(np.stack([start, goal]), start, v0, a0, goal)
        ratio = self._limit_ratio(q, dt)
        if ratio > 1.0:
            dt *= ratio * (1.0 + 1e-6)
        return Trajectory(q, dt, t0_s, yaw0_rad=yaw0_rad, yaw_min_speed_m_s=cfg.yaw_min_speed_m_s)

    # -- the method ----------------------------------------------------------------------------

    def _initial(
        self, path: np.ndarray, start: np.ndarray, v0: np.ndarray, a0: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, float]:
        cfg = self.config
        vmax, amax = PROFILE_FRACTION * cfg.max_vel_m_s, PROFILE_FRACTION * cfg.max_acc_m_s2
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        length = float(seg.sum())
        direction = (path[1] - path[0]) / seg[0] if seg[0] > 0 else np.zeros(3)
        total, s_of_t = trapezoid_profile(length, float(v0 @ direction), vmax, amax)
        dt_nominal = cfg.control_point_spacing_m / cfg.max_vel_m_s
        n_seg = max(MIN_SEGMENTS, math.ceil(total / dt_nominal - 1e-9))
        dt = max(total, 1e-3) / n_seg
        samples = _along_polyline(path, s_of_t(np.arange(n_seg + 1) * dt))
        q = bspline.fit(samples, dt, start_velocity_m_s=v0, start_acceleration_m_s2=a0)
        q[:3] = bspline.boundary_control_points(start, v0, a0, dt)
        q[-3:] = goal
        return q, dt

    def _solve(
        self,
        path: np.ndarray,
        start: np.ndarray,
        v0: np.ndarray,
        a0: np.ndarray,
        goal: np.ndarray,
        stats: dict[str, Any],
    ) -> tuple[np.ndarray, float, str] | tuple[None, None, str]:
        """Initial trajectory along ``path``, then pairs / optimisation / rebound / time
        reallocation. Returns (control points, dt, "") or (None, None, reason)."""
        cfg = self.config
        q0, dt = self._initial(path, start, v0, a0, goal)
        pairs: _Pairs = ([], [], [])  # control point index, p, v
        q, reason = self._rebound_loop(q0, dt, pairs, stats)
        if q is None:
            return None, None, reason
        moving = bool(np.any(v0 != 0.0) or np.any(a0 != 0.0))
        best: tuple[float, np.ndarray, float] | None = None  # the least stretched candidate: (ratio, q, dt)
        for _ in range(cfg.max_time_reallocations + 1):
            ratio = self._limit_ratio(q, dt)
            if best is None or ratio < best[0]:
                best = (ratio, q, dt)
            if ratio <= 1.0 or stats["reallocations"] >= cfg.max_time_reallocations:
                break
            stats["reallocations"] += 1
            dt *= ratio * (1.0 + 1e-3)
            if not moving:  # at rest the start points coincide for any dt: the stretch is exact
                continue
            q = q.copy()
            q[:3] = bspline.boundary_control_points(start, v0, a0, dt)
            q = self._optimise(q, dt, pairs, stats, escalation=stats["escalation"], refine=True)
            q2, reason = self._rebound_loop(q, dt, pairs, stats, escalation0=stats["escalation"])
            if q2 is None:
                break  # keep the best candidate so far
            q = q2
        assert best is not None  # the loop runs at least once (max_time_reallocations >= 0)
        ratio, q, dt = best
        if ratio > 1.0:
            dt *= ratio * (1.0 + 1e-6)
            stats["start_velocity_scaled"] = bool(np.linalg.norm(v0) > 1e-9)
        stats["time_ratio"] = ratio
        return q, dt, ""

    def _rebound_loop(
        self, q: np.ndarray, dt: float, pairs: _Pairs, stats: dict[str, Any], *, escalation0: float = 1.0
    ) -> tuple[np.ndarray | None, str]:
        cfg = self.config
        for round_in_loop in range(cfg.max_rebounds + 1):
            pts, seg, bad = self._check(q)
            if not bad.any():
                return q, ""
            if bad[0]:
                return None, "the start of the curve is inside an inflated obstacle"
            added = 0
            for a, b in _runs(bad):
                if b + 1 >= pts.shape[0]:
                    return None, "the end of the curve is inside an inflated obstacle"
                n, reason = self._add_pairs(q, pts[a - 1], pts[b + 1], seg[a], seg[b], pairs, stats)
                if reason:
                    return None, reason
                added += n
            if added == 0 and not pairs[0]:
                return None, "collision near the fixed start or end control points"
            if time.perf_counter() > self._deadline:
                return (
                    None,
                    f"plan time budget of {cfg.plan_time_budget_ms:g} ms exhausted after {stats['rounds']} rounds",
                )
            stats["rounds"] += 1
            stats["escalation"] = min(escalation0 * COLLISION_ESCALATION**round_in_loop, MAX_ESCALATION)
            q = self._optimise(q, dt, pairs, stats, escalation=stats["escalation"])
        return None, f"collisions left after {stats['rounds']} optimisation rounds"

    def _guide(self, a_pt: np.ndarray, b_pt: np.ndarray, stats: dict[str, Any]) -> AStarResult:
        """A* from a_pt to b_pt with the near-shell cost (paths that keep clear of slots too
        narrow for a smooth curve); if that ran out of budget or found nothing, once more with
        three times the heuristic weight (greedier: a long detour through clutter needs many
        expansions)."""
        cfg = self.config
        w = cfg.astar_heuristic_weight
        for near_cost, weight in ((cfg.astar_near_cost, w), (cfg.astar_near_cost, 3.0 * w)):
            guide = astar(
                self.occupancy,
                a_pt,
                b_pt,
                max_nodes=cfg.astar_max_nodes,
                time_budget_ms=cfg.astar_time_budget_ms if cfg.wall_budgets else None,
                heuristic_weight=weight,
                near_cost=near_cost,
            )
            stats["astar_calls"] += 1
            stats["astar_expanded"] += guide.expanded
            stats["astar_ms"] += guide.elapsed_ms
            if guide.ok or "inside" in guide.reason or "no free path" in guide.reason:
                break
        if guide.ok:
            self._guides.append(np.array(guide.path_m))
        return guide

    def _add_pairs(
        self,
        q: np.ndarray,
        a_pt: np.ndarray,
        b_pt: np.ndarray,
        seg_a: np.ndarray,
        seg_b: np.ndarray,
        pairs: _Pairs,
        stats: dict[str, Any],
    ) -> tuple[int, str]:
        occ = self.occupancy
        guide = self._guide(a_pt, b_pt, stats)
        if not guide.ok:
            return 0, guide.reason
        m = q.shape[0]
        lo, hi = max(int(seg_a) + 1, 3), min(int(seg_b) + 2, m - 4)
        if lo > hi:
            return 0, ""
        js = np.arange(lo, hi + 1)
        path = guide.path_m
        tangent = q[js + 1] - q[js - 1]
        tn = np.linalg.norm(tangent, axis=1, keepdims=True)
        tangent = np.divide(tangent, tn, out=np.zeros_like(tangent), where=tn > 1e-12)
        rel = path[None, :, :] - q[js][:, None, :]  # (J, K, 3)
        side = np.einsum("jkd,jd->jk", rel, tangent)
        cross = (side[:, :-1] < 0.0) & (side[:, 1:] >= 0.0)
        has = cross.any(axis=1)
        k = np.argmax(cross, axis=1)
        s0 = side[np.arange(js.size), k]
        s1 = side[np.arange(js.size), k + 1]
        frac = np.divide(-s0, s1 - s0, out=np.zeros_like(s0), where=(s1 - s0) > 1e-12)
        hit = path[k] + frac[:, None] * (path[k + 1] - path[k])
        nearest = path[np.argmin(np.linalg.norm(rel, axis=2), axis=1)]
        hit = np.where(has[:, None], hit, nearest)
        vec = hit - q[js]
        length = np.linalg.norm(vec, axis=1)
        ok = length > 1e-6
        if not ok.any():
            return 0, ""
        js, hit, vec, length = js[ok], hit[ok], vec[ok], length[ok]
        v = vec / length[:, None]
        # surface: march from the guide point towards the control point; last free before inflated
        found, dist = occ.first_hit(hit, q[js])
        step = occ.resolution_m / 4.0
        back = np.maximum(dist - step, 0.0)
        p = np.where(found[:, None], hit - np.minimum(back, length)[:, None] * v, q[js])
        if pairs[0]:
            # EGO's rebound rule: a control point that an existing pair already sees inside its
            # obstacle (d < 0) gets no new pair; the escalating weight pushes it out.
            old_j = np.concatenate(pairs[0])
            old_d = np.einsum("pd,pd->p", q[old_j] - np.concatenate(pairs[1]), np.concatenate(pairs[2]))
            inside = np.zeros(q.shape[0], dtype=bool)
            inside[old_j[old_d < 0.0]] = True
            keep = ~inside[js]
            js, p, v = js[keep], p[keep], v[keep]
            if js.size == 0:
                return 0, ""
        pairs[0].append(js)
        pairs[1].append(p)
        pairs[2].append(v)
        stats["pairs"] += int(js.size)
        return int(js.size), ""

    def goal_clear(self, points_m: npt.ArrayLike) -> np.ndarray:
        """(N,) bool: the cube of half-edge half a cell around each point is free. A goal must be
        this clear: the curve's last samples (within a quarter cell of it) then pass their own
        margin checks (see :meth:`curve_blocked`)."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        return ~self.blocked_samples(pts, GOAL_MARGIN_CELLS * self.occupancy.resolution_m)

    def blocked_samples(self, pts: np.ndarray, margin_m: npt.ArrayLike) -> np.ndarray:
        """(S,) bool: the cube of half-edge ``margin_m`` (scalar or (S,)) around each sample
        touches an inflated cell (or leaves the map). A margin of at most half a cell makes its 8
        corners enough: such a cube meets only the cells its corners lie in."""
        h = np.broadcast_to(np.asarray(margin_m, dtype=np.float64), (pts.shape[0],))
        corners = pts[:, None, :] + h[:, None, None] * _CORNER_SIGNS[None]
        blocked = self.occupancy.inflated(corners.reshape(-1, 3)).reshape(-1, 8).any(axis=1)
        assert isinstance(blocked, np.ndarray)  # a 2-D array reduced along one axis
        return blocked

    def curve_blocked(self, q: np.ndarray, *, from_knots: float = 0.0) -> np.ndarray:
        """Sample the curve (control points ``q``) at most half a cell apart and return (S,) bool,
        True where the curve may touch an inflated cell: each sample is checked with a margin of
        half the longest possible path to its neighbours (a bound from the velocity control
        points), so all False means the continuous curve is free. The start and end samples are
        checked as points (the start is where the vehicle is; the goal was checked free). Samples
        before ``from_knots`` (local time / dt) are reported False."""
        _, _, bad = self._check(q, from_knots=from_knots)
        blocked: np.ndarray = bad
        return blocked

    def _check(self, q: np.ndarray, *, from_knots: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pts, seg, u_knots, margin = self._dense(q)
        margin[0] = margin[-1] = 0.0
        bad = self.blocked_samples(pts, margin)
        bad[u_knots < from_knots - 1e-9] = False
        return pts, seg, bad

    def _dense(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Samples at most half a cell apart: points (S, 3), segment (S,), local time in knots
        (S,), margin (S,) [m] (half the bound on the path to the next or previous sample)."""
        m = q.shape[0]
        n_seg = m - 3
        spacing = self.occupancy.resolution_m / 2.0
        step = np.linalg.norm(np.diff(q, axis=0), axis=1)  # |dQ_j|, j = 0 .. m-2
        longest = float(step.max())
        n = max(2, math.ceil(longest / spacing))
        w = self._weights(n)
        window = q[np.arange(n_seg)[:, None] + np.arange(4)]  # (S, 4, 3)
        pts = np.einsum("uk,skd->sud", w, window).reshape(-1, 3)
        # the curve's end, as bspline.evaluate(q, 1.0, [n_seg]) makes it (q is finite: n is)
        end = np.einsum("nk,nkd->nd", _END_WEIGHTS, np.array(q[n_seg - 1 : n_seg + 3])[None])
        pts = np.concatenate([pts, end])
        seg = np.concatenate([np.repeat(np.arange(n_seg), n), [n_seg - 1]])
        u_knots = np.concatenate([(np.arange(n_seg)[:, None] + np.arange(n)[None, :] / n).reshape(-1), [float(n_seg)]])
        arc = np.maximum(np.maximum(step[:-2], step[1:-1]), step[2:]) / n  # per segment, bound between samples
        seg_margin = 0.5 * np.maximum(arc, np.concatenate([[0.0], arc[:-1]]))
        margin = seg_margin[seg]
        return pts, seg, u_knots, margin

    def _smoothness_inverse(self, m: int, ks: float, shift: float) -> np.ndarray:
        """(H_s + shift I)^-1 on the free control points (one axis; the smoothness Hessian is the
        same for x, y and z): L-BFGS's initial inverse Hessian. The jerk term's Hessian is
        2 ks D^T D (D: third differences), badly conditioned (~M^6): preconditioning with it
        is what makes the optimisation converge in tens of iterations."""
        key = (m, round(ks, 12), round(shift, 12))
        inv = self._precond_cache.get(key)
        if inv is None:
            d = np.zeros((m - 3, m))
            rows = np.arange(m - 3)
            for k, c in enumerate((-1.0, 3.0, -3.0, 1.0)):
                d[rows, rows + k] = c
            h = 2.0 * ks * (d.T @ d)[3 : m - 3, 3 : m - 3] + shift * np.eye(m - 6)
            inv = np.linalg.inv(h)
            if len(self._precond_cache) > 64:
                self._precond_cache.clear()
            self._precond_cache[key] = inv
        return inv

    def _weights(self, n: int) -> np.ndarray:
        w = self._weights_cache.get(n)
        if w is None:
            w = bspline.segment_weights(np.arange(n) / n)
            self._weights_cache[n] = w
        return w

    def _limit_ratio(self, q: np.ndarray, dt: float) -> float:
        """max(1, max speed / max_vel, sqrt(max |acc| / max_acc)) of the curve. The acceleration
        is piecewise linear: its maximum norm is at a knot, exactly ``max |A_i|``. The squared
        speed is a quartic per segment, evaluated from its coefficients at 64 points per segment
        (within ~1e-5 of its maximum; ``SPEED_MARGIN`` covers that)."""
        cfg = self.config
        acc = np.linalg.norm(np.diff(q, n=2, axis=0), axis=1).max() / dt**2
        n_seg = q.shape[0] - 3
        window = q[np.arange(n_seg)[:, None] + np.arange(4)]  # (S, 4, 3)
        coef = np.einsum("pk,skd->spd", bspline.BASIS, window) / dt  # position coefficients of u^p
        c0, c1, c2 = coef[:, 1], 2.0 * coef[:, 2], 3.0 * coef[:, 3]  # velocity = c0 + c1 u + c2 u^2
        e = [
            np.einsum("sd,sd->s", c0, c0),
            2.0 * np.einsum("sd,sd->s", c0, c1),
            np.einsum("sd,sd->s", c1, c1) + 2.0 * np.einsum("sd,sd->s", c0, c2),
            2.0 * np.einsum("sd,sd->s", c1, c2),
            np.einsum("sd,sd->s", c2, c2),
        ]
        u = np.linspace(0.0, 1.0, SPEED_SAMPLES_PER_SEGMENT + 1)[None, :]
        speed2 = (((e[4][:, None] * u + e[3][:, None]) * u + e[2][:, None]) * u + e[1][:, None]) * u + e[0][:, None]
        speed = math.sqrt(max(float(speed2.max()), 0.0))
        return max(1.0, speed / (cfg.max_vel_m_s * (1.0 - SPEED_MARGIN)), math.sqrt(float(acc) / cfg.max_acc_m_s2))

    def _optimise(
        self,
        q: np.ndarray,
        dt: float,
        pairs: _Pairs,
        stats: dict[str, Any],
        *,
        escalation: float = 1.0,
        refine: bool = False,
    ) -> np.ndarray:
        cfg = self.config
        t0 = time.perf_counter()
        m = q.shape[0]
        if pairs[0]:
            idx, pp, pv = (np.concatenate(part) for part in pairs)
        else:
            idx, pp, pv = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        sf = cfg.clearance_m
        ks = cfg.lambda_smooth / cfg.control_point_spacing_m**2
        kc = cfg.lambda_collision * escalation
        kd = cfg.lambda_feasibility * (REFINE_FEASIBILITY_SCALE if refine else 1.0)
        target = FEASIBILITY_TARGET if refine else 1.0
        vm2 = (target * cfg.max_vel_m_s) ** 2
        am2 = (target * cfg.max_acc_m_s2) ** 2
        base = q.copy()
        free = slice(3, m - 3)
        options = {"sf": sf, "ks": ks, "kc": kc, "kd": kd, "dt": dt, "vm2": vm2, "am2": am2}
        compiled = _native_cost() if self._native and m >= 7 else None  # 7: a free control point at least
        if compiled is not None:
            cost = _compiled_cost(compiled, base, idx, pp, pv, **options)
        else:
            cost = _numpy_cost(base, idx, pp, pv, **options)

        x0 = q[free].ravel()
        if x0.size == 0:
            return q.copy()
        pinv = self._smoothness_inverse(m, ks, PRECONDITION_SHIFT * kc / sf**2)

        def h0(vec: np.ndarray) -> np.ndarray:
            out: np.ndarray = (pinv @ vec.reshape(-1, 3)).ravel()
            return out

        x, nit, _ = lbfgs(
            cost,
            x0,
            max_iterations=int(cfg.optimizer_iterations),
            first_step=0.1 * cfg.control_point_spacing_m,
            inverse_hessian0=h0,
            gtol=1e-6,
            ftol=1e-7,
        )
        stats["iterations"] += nit
        stats["optimise_ms"] += 1e3 * (time.perf_counter() - t0)
        out = q.copy()
        out[free] = x.reshape(-1, 3)
        return out
