"""``tiltscan bench control``: NMPC solve times per QP solver and horizon, closed-loop tracking.

Three parts, all in one process on this machine:

* ``nmpc``: for N = 20, 50, 100 and every QP solver (HPIPM compiled, HPIPM through CasADi's conic
  interface with compiled and with interpreted linearisation, and CasADi's other conic plugins),
  the wall time of ``Nmpc.step`` over the ticks of one closed-loop manoeuvre on the shared model
  (a 2 m / 1 m / 1 m / 90 deg combined step, the vehicle integrated by ``sim.dynamics`` at the
  physics rate between ticks). The first (cold-start) tick is reported apart as ``first_ms``;
  min / median / p99 / max are over the others. A slow solver stops after a wall-time budget
  (``truncated``) and is skipped at the larger N once its median passed 100 ms or its max 250 ms
  (``skipped``). ``first_u_diff_vs_hpipm`` compares the cold-start command (the same QP for all)
  with the compiled HPIPM's, which catches a solver that "succeeds" with a wrong answer.
  ``reference``: CasADi's textbook RTI, ``nlpsol("sqpmethod")`` with OSQP and one
  SQP iteration per tick, on the same problem at N = 100, and the chosen solver's speed-up over it.
* ``tracking``: the simulator (open water, small sonar) in a plain closed loop at ``mpc.rate_hz``:
  steps of 2 m in x, y, z (down) and 90 deg in yaw from rest, settle time = from the step until
  the error stays inside 5 % of the step; a 2 m radius circle at 0.3 m/s with the heading along
  the path, RMS 3-D position error after the first 5 s, with perfect odometry, and (full mode)
  with white odometry noise of 0.25 m through the estimator and through the paper's smoother.
* ``estimator``: RMS position error of raw white odometry (sigma 0.25 m) on a straight 0.3 m/s run
  against the filter's and the smoother's.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import sys
import time
from collections.abc import Callable

import casadi as ca
import numpy as np

from core.config import QP_SOLVERS, Config
from core.control.estimator import make_pose_source, state_from_odometry
from core.control.nmpc import Nmpc, make_stage_function
from core.control.rov_model import ALLOCATION_A, allocate
from core.timing import timing_stats as _stats
from core.types import Odometry, ThrustCommand
from sim.dynamics import VehicleDynamics
from sim.odometry import OdometrySensor
from sim.scenario import Scenario, parse_scenario
from sim.simulator import Simulator

__all__ = ["bench_control", "circle_reference", "open_water_scenario", "run_closed_loop", "settle_time_s"]

SMALL_SONAR = {
    "sonar": {"n_beams": 64, "n_bins": 64, "fan_height_px": 64, "frame_rate_hz": 1.0},
    "raycast": {"elevation_rays": 1},
}
CIRCLE_RADIUS_M = 2.0
CIRCLE_SPEED_M_S = 0.3
DEPTH_M = 5.0


@contextlib.contextmanager
def _quiet():
    """Silence C-level stdout/stderr (qpOASES, fatrop and others print banners and iteration
    logs whatever their options say), so that ``--json`` output stays JSON."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def open_water_scenario(
    *, start_m=(0.0, 0.0, -DEPTH_M), start_yaw_deg: float = 0.0, overrides: dict | None = None
) -> Scenario:
    """A 60 x 60 x 25 m open-water world with nothing in it, the head held level and a small,
    slow sonar (the controller is what is measured here)."""
    data = {
        "name": "open-water",
        "world": {"size_m": [60.0, 60.0, 30.0], "floor_depth_m": 25.0, "walls": False},
        "vehicle": {"start_m": list(start_m), "start_yaw_deg": float(start_yaw_deg)},
        "mission": {"hold": True},
        "pantilt": {"mode": "hold", "hold_deg": 0.0},
        **SMALL_SONAR,
    }
    for section, values in (overrides or {}).items():
        data[section] = {**data.get(section, {}), **values}
    return parse_scenario(data, source="open-water.toml")


def circle_reference(
    *,
    centre_m=(0.0, 0.0),
    radius_m: float = CIRCLE_RADIUS_M,
    speed_m_s: float = CIRCLE_SPEED_M_S,
    depth_m: float = DEPTH_M,
) -> Callable[[float], np.ndarray]:
    """eta_d(t) on a counter-clockwise circle starting at (centre + (radius, 0)), heading along it."""
    omega = speed_m_s / radius_m
    cx, cy = centre_m

    def ref(t_s: float) -> np.ndarray:
        a = omega * max(t_s, 0.0)
        return np.array([cx + radius_m * math.cos(a), cy + radius_m * math.sin(a), -depth_m, a + math.pi / 2.0])

    return ref


def run_closed_loop(
    *,
    config: Config,
    scenario: Scenario,
    reference: Callable[[float], np.ndarray],
    seconds: float,
    pose: str = "truth",
    mpc: Nmpc | None = None,
    odometry_hook: Callable[[Odometry], Odometry] | None = None,
) -> dict:
    """The plain closed loop: every 1 / mpc.rate_hz the simulator advances, the pose (``"truth"``
    or ``"odometry"`` through :func:`make_pose_source`) goes to ``Nmpc.step``, its command to the
    thrusters. ``odometry_hook`` may corrupt each odometry message before the pose source sees it.

    Returns arrays ``t_s`` (ticks), ``truth`` (true 12-state after each advance), ``fed`` (the
    state given to the MPC), ``reference`` (eta_d at ``t_s``), ``u``, ``solve_ms`` and the MPC and
    pose source objects."""
    if pose not in ("truth", "odometry"):
        raise ValueError(f"pose: must be 'truth' or 'odometry', got {pose!r}")
    mpc = mpc or Nmpc(config.mpc, config.rov)
    source = make_pose_source(config) if pose == "odometry" else None
    dt = 1.0 / config.mpc.rate_hz
    out = {"t_s": [], "truth": [], "fed": [], "reference": [], "u": [], "solve_ms": []}
    fed = None
    with Simulator(scenario, config=config) as sim:
        while sim.time_s < seconds - 1e-9:
            messages = sim.step(dt)
            truth = sim.truth().state
            if source is None:
                fed = truth
            else:
                for m in messages:
                    if isinstance(m, Odometry):
                        m = odometry_hook(m) if odometry_hook else m
                        got = source.on_odometry(m).odometry
                        if got is not None:
                            fed = state_from_odometry(got)
                if fed is None:
                    continue
            t = sim.time_s
            command: ThrustCommand = mpc.step(t_s=t, state=fed, reference=reference).command
            sim.command_thrust(command)
            out["t_s"].append(t)
            out["truth"].append(truth)
            out["fed"].append(np.array(fed))
            out["reference"].append(np.asarray(reference(t), dtype=float))
            out["u"].append(command.u)
            out["solve_ms"].append(mpc.last_solve_ms)
    result = {k: np.asarray(v) for k, v in out.items()}
    result["mpc"] = mpc
    result["pose_source"] = source
    return result


def settle_time_s(t_s: np.ndarray, error: np.ndarray, band: float) -> float | None:
    """The first time after which |error| stays within ``band`` to the end (None: never)."""
    outside = np.nonzero(np.abs(error) > band)[0]
    if outside.size == 0:
        return float(t_s[0])
    last = outside[-1]
    return None if last + 1 >= len(t_s) else float(t_s[last + 1])


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


# -- solve-time benchmark -----------------------------------------------------------------------


def _manoeuvre_reference(start: np.ndarray) -> np.ndarray:
    return np.array([start[0] + 2.0, start[1] + 1.0, start[2] - 1.0, start[5] + math.pi / 2.0])


def _time_solver(
    config: Config,
    *,
    n: int,
    solver: str,
    codegen: bool,
    native: bool,
    ticks: int,
    budget_s: float,
    u_first_ref: np.ndarray | None = None,
) -> dict:
    c = config.copy()
    c.mpc.steps = n
    entry = {"N": n, "solver": solver, "codegen": codegen}
    t_build = time.perf_counter()
    try:
        mpc = Nmpc(c.mpc, c.rov, qp_solver=solver, codegen=codegen, native_hpipm=native)
    except Exception as exc:  # a plugin that cannot even be built is reported, not fatal
        entry.update(
            {
                "backend": None,
                "error": f"{type(exc).__name__}: {str(exc)[:200]}",
                "solves": 0,
                "failures": 0,
                **_stats([]),
                "first_ms": None,
                "truncated": False,
            }
        )
        return entry
    build_s = time.perf_counter() - t_build
    dyn = VehicleDynamics(c, start_m=(0.0, 0.0, -DEPTH_M), start_yaw_rad=0.0, seed=0)
    ref = _manoeuvre_reference(dyn.state)
    dt = 1.0 / c.mpc.rate_hz
    substeps = round(dt / dyn.dt_s)
    times = []
    wall0 = time.perf_counter()
    truncated = False
    for k in range(ticks):
        cmd = mpc.step(t_s=k * dt, state=dyn.state, reference=ref).command
        times.append(mpc.last_solve_ms)
        if k == 0:
            entry["first_u"] = [round(float(v), 4) for v in cmd.u]
            if u_first_ref is not None:  # the cold-start QP is the same for every solver
                entry["first_u_diff_vs_hpipm"] = round(float(np.max(np.abs(cmd.u - u_first_ref))), 4)
        dyn.set_thrusts(cmd.thrusts_n)
        for _ in range(substeps):
            dyn.step()
        if time.perf_counter() - wall0 > budget_s and k + 1 < ticks:
            truncated = True
            break
    entry.update(
        {
            "backend": mpc.backend,
            "solves": len(times),
            "failures": mpc.failures,
            **_stats(times[1:] if len(times) > 1 else times),
            "first_ms": round(times[0], 3),
            "truncated": truncated,
            "build_s": round(build_s, 2),
            "final_error_m": round(float(np.linalg.norm(dyn.state[0:3] - ref[0:3])), 4),
        }
    )
    if mpc.codegen_error:
        entry["codegen_error"] = mpc.codegen_error[:200]
    return entry


def _reference_rti(config: Config, *, ticks: int, budget_s: float) -> dict:
    """CasADi's textbook RTI: the multiple-shooting NLP of the same problem (eq. 20, Table 5
    bounds, thruster limits) given to nlpsol("sqpmethod") with OSQP and max_iter = 1, warm-started
    with the previous solution and multipliers; the exact Hessian is regularised to convexity
    (OSQP refuses an indefinite one)."""
    c = config
    n = c.mpc.steps
    dt = c.mpc.horizon_s / n
    stage = make_stage_function(c.rov, dt_s=dt)
    nx, nu = 12, 4
    xs = ca.SX.sym("X", nx, n + 1)
    us = ca.SX.sym("U", nu, n)
    p = ca.SX.sym("p", nx + 4)  # x0, eta_d (held over the horizon)
    q = np.asarray(c.mpc.q_diag)
    r = np.asarray(c.mpc.r_diag)
    cost = 0
    g = [xs[:, 0] - p[:nx]]
    t_max = c.rov.thruster_max_n
    for k in range(n):
        g.append(stage(xs[:, k], us[:, k])[0] - xs[:, k + 1])
        g.append(ca.mtimes(ca.DM(ALLOCATION_A[:4]), us[:, k]))
        e = ca.vertcat(xs[0:3, k + 1] - p[nx : nx + 3], xs[5, k + 1] - p[nx + 3])
        cost += ca.sumsqr(ca.sqrt(ca.DM(q[[0, 1, 2, 5]])) * e) + ca.sumsqr(ca.sqrt(ca.DM(r)) * us[:, k])
    w = ca.vertcat(ca.vec(xs), ca.vec(us))
    nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}
    opts = {
        "qpsol": "osqp",
        "max_iter": 1,
        "print_header": False,
        "print_iteration": False,
        "print_time": False,
        "print_status": False,
        "error_on_fail": False,
        "convexify_strategy": "regularize",
        "qpsol_options": {"osqp": {"verbose": False}, "error_on_fail": False},
    }
    solver = ca.nlpsol("reference_rti", "sqpmethod", nlp, opts)
    lbu = np.array(c.mpc.u_min)
    ubu = np.array(c.mpc.u_max)
    lbu[2], ubu[2] = max(lbu[2], -t_max), min(ubu[2], t_max)
    lbw = np.concatenate([np.full(nx * (n + 1), -np.inf), np.tile(lbu, n)])
    ubw = np.concatenate([np.full(nx * (n + 1), np.inf), np.tile(ubu, n)])
    lbg = np.concatenate([np.zeros(nx)] + [np.concatenate([np.zeros(nx), np.full(4, -t_max)])] * n)
    ubg = np.concatenate([np.zeros(nx)] + [np.concatenate([np.zeros(nx), np.full(4, t_max)])] * n)
    dyn = VehicleDynamics(c, start_m=(0.0, 0.0, -DEPTH_M), start_yaw_rad=0.0, seed=0)
    ref = _manoeuvre_reference(dyn.state)
    w0 = np.concatenate([np.tile(dyn.state, n + 1), np.zeros(nu * n)])
    lam_x = np.zeros(w0.size)
    lam_g = np.zeros(lbg.size)
    dt_ctrl = 1.0 / c.mpc.rate_hz
    substeps = round(dt_ctrl / dyn.dt_s)
    times, failures = [], 0
    wall0 = time.perf_counter()
    for _ in range(ticks):
        t0 = time.perf_counter()
        try:
            sol = solver(
                x0=w0,
                p=np.concatenate([dyn.state, ref]),
                lbx=lbw,
                ubx=ubw,
                lbg=lbg,
                ubg=ubg,
                lam_x0=lam_x,
                lam_g0=lam_g,
            )
            wv = np.asarray(sol["x"]).ravel()
        except RuntimeError:
            wv = np.full(w0.size, np.nan)
        times.append(1e3 * (time.perf_counter() - t0))
        u0 = wv[nx * (n + 1) : nx * (n + 1) + nu]
        if not np.all(np.isfinite(wv)):
            failures += 1
            u0 = np.zeros(nu)
        else:
            w0, lam_x, lam_g = wv, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        dyn.set_thrusts(allocate(np.clip(u0, lbu, ubu), thruster_max_n=t_max))
        for _ in range(substeps):
            dyn.step()
        if time.perf_counter() - wall0 > budget_s:
            break
    return {
        "implementation": "casadi nlpsol sqpmethod + osqp, max_iter 1 (RTI), warm-started",
        "N": n,
        "solves": len(times),
        "failures": failures,
        **_stats(times[1:] if len(times) > 1 else times),
        "first_ms": round(times[0], 3),
    }


# -- tracking -------------------------------------------------------------------------------------


def _step_runs(config: Config, *, seconds: float) -> dict:
    settle, overshoot, final, within_bounds = {}, {}, {}, True
    u_min, u_max = np.array(config.mpc.u_min), np.array(config.mpc.u_max)
    for axis, index, size in (("x", 0, 2.0), ("y", 1, 2.0), ("z", 2, -2.0), ("psi", 3, math.pi / 2.0)):
        scenario = open_water_scenario()
        start = np.array([0.0, 0.0, -DEPTH_M, 0.0])
        target = start.copy()
        target[index] += size
        run = run_closed_loop(
            config=scenario.config(config),
            scenario=scenario,
            reference=lambda t, target=target: target,
            seconds=seconds,
        )
        eta = run["truth"][:, [0, 1, 2, 5]]
        err = eta[:, index] - target[index]
        if axis == "psi":
            err = _wrap(err)
        band = 0.05 * abs(size)
        settle[axis] = settle_time_s(run["t_s"], err, band)
        overshoot[axis] = round(float(max(0.0, np.max(np.sign(size) * err))), 4)  # past the target
        final[axis] = round(float(abs(err[-1])), 4)
        within_bounds &= bool(np.all(run["u"] >= u_min - 1e-9) and np.all(run["u"] <= u_max + 1e-9))
    return {
        "step_settle_s": {k: (round(v, 2) if v is not None else None) for k, v in settle.items()},
        "step_overshoot": overshoot,
        "step_final_error": final,
        "inputs_within_bounds": within_bounds,
    }


def _circle_run(
    config: Config, *, seconds: float, pose: str = "truth", sigma_m: float = 0.0, estimator: bool = False
) -> dict:
    overrides = {"odometry": {"sigma_m": sigma_m, "noise": "white"}, "estimator": {"enabled": estimator}}
    scenario = open_water_scenario(start_m=(CIRCLE_RADIUS_M, 0.0, -DEPTH_M), start_yaw_deg=90.0, overrides=overrides)
    ref = circle_reference()
    run = run_closed_loop(config=scenario.config(config), scenario=scenario, reference=ref, seconds=seconds, pose=pose)
    keep = run["t_s"] >= 5.0
    err = run["truth"][keep, 0:3] - run["reference"][keep, 0:3]
    norm = np.linalg.norm(err, axis=1)
    return {
        "rms_m": round(float(np.sqrt(np.mean(norm**2))), 4),
        "max_m": round(float(norm.max()), 4),
        "solve_ms": _stats(run["solve_ms"]),
        "failures": run["mpc"].failures,
    }


def _straight_run_estimator(config: Config, *, seconds: float, seed: int = 1) -> dict:
    c = config.updated({"odometry": {"sigma_m": 0.25, "noise": "white"}})
    sensor = OdometrySensor(c.odometry, seed=seed)
    est = make_pose_source(c.updated({"estimator": {"enabled": True}}))
    smooth = make_pose_source(c.updated({"estimator": {"enabled": False}}))
    yaw, speed = 0.4, CIRCLE_SPEED_M_S
    raw_e, est_e, sm_e = [], [], []
    period = 1.0 / c.odometry.rate_hz
    for k in range(int(seconds / period)):
        t = k * period
        state = np.zeros(12)
        state[0:3] = [speed * t * math.cos(yaw), speed * t * math.sin(yaw), -DEPTH_M]
        state[5], state[6] = yaw, speed
        msg = sensor.measure(t, state)
        a, b = est.on_odometry(msg).odometry, smooth.on_odometry(msg).odometry
        if t >= 5.0 and a is not None and b is not None:
            raw_e.append(msg.pose.position_m - state[0:3])
            est_e.append(a.pose.position_m - state[0:3])
            sm_e.append(b.pose.position_m - state[0:3])

    def rms(e):
        return float(np.sqrt(np.mean(np.sum(np.asarray(e) ** 2, axis=1))))

    raw, filt, sm = rms(raw_e), rms(est_e), rms(sm_e)
    return {
        "raw_rms_m": round(raw, 4),
        "estimator_rms_m": round(filt, 4),
        "smoother_rms_m": round(sm, 4),
        "estimator_reduction": round(raw / filt, 2),
        "smoother_reduction": round(raw / sm, 2),
        "gated": est.gated,
    }


def bench_control(*, quick: bool = False) -> dict:
    """Run the benchmark; returns the JSON-ready dict described in the module docstring.
    ``quick``: fewer ticks and solvers, shorter manoeuvres (a smoke test, about 10 s here; the
    full run takes about 75 s)."""
    wall0 = time.perf_counter()
    config = Config()
    ns = (20, 100) if quick else (20, 50, 100)
    ticks = 12 if quick else 60
    budget = 1.0 if quick else 6.0
    runs: list[tuple[str, bool, bool]] = [("hpipm", True, True), ("hpipm", True, False), ("hpipm", False, False)]
    others = ("osqp", "qrqp") if quick else tuple(s for s in QP_SOLVERS if s != "hpipm")
    runs += [(s, True, False) for s in others]
    nmpc = []
    previous: dict[tuple, dict] = {}
    for n in ns:
        u_ref = None
        for solver, codegen, native in runs:
            if quick and n == 100 and not (solver == "hpipm" and native):
                continue
            prev = previous.get((solver, codegen, native))
            if prev and prev.get("median_ms") and (prev["median_ms"] > 100.0 or prev["max_ms"] > 250.0):
                nmpc.append(
                    {
                        "N": n,
                        "solver": solver,
                        "codegen": codegen,
                        "backend": prev.get("backend"),
                        "solves": 0,
                        "failures": 0,
                        **_stats([]),
                        "first_ms": None,
                        "truncated": True,
                        "skipped": f"too slow at N = {prev['N']} (median {prev['median_ms']} ms, "
                        f"max {prev['max_ms']} ms)",
                    }
                )
                continue
            with _quiet():
                entry = _time_solver(
                    config,
                    n=n,
                    solver=solver,
                    codegen=codegen,
                    native=native,
                    ticks=ticks,
                    budget_s=budget,
                    u_first_ref=u_ref,
                )
            if u_ref is None and entry.get("first_u") is not None:
                u_ref = np.array(entry["first_u"])  # the compiled HPIPM runs first
            entry["native"] = native
            previous[(solver, codegen, native)] = entry
            nmpc.append(entry)
    # the configuration Nmpc(config.mpc, config.rov) builds: the first run tuple (native allowed)
    default = config.mpc
    chosen_entry = next(
        e
        for e in nmpc
        if e["N"] == default.steps
        and e["solver"] == default.qp_solver
        and e["codegen"] == default.codegen
        and e.get("native", False)
    )
    chosen = {
        k: chosen_entry.get(k)
        for k in ("N", "solver", "backend", "min_ms", "median_ms", "p99_ms", "max_ms", "first_ms")
    }
    with _quiet():
        reference = _reference_rti(config, ticks=6 if quick else 30, budget_s=3.0 if quick else 10.0)
    if reference.get("median_ms") and chosen["median_ms"]:
        reference["speedup_of_chosen"] = round(reference["median_ms"] / chosen["median_ms"], 1)

    step_s = 10.0 if quick else 15.0
    lap_s = 2.0 * math.pi * CIRCLE_RADIUS_M / CIRCLE_SPEED_M_S
    circle_s = 15.0 if quick else 5.0 + lap_s
    steps = _step_runs(config, seconds=step_s)
    circle = _circle_run(config, seconds=circle_s)
    tracking = {
        "circle_rms_m": circle["rms_m"],
        "circle_max_m": circle["max_m"],
        "circle": {
            "radius_m": CIRCLE_RADIUS_M,
            "speed_m_s": CIRCLE_SPEED_M_S,
            "seconds": round(circle_s, 1),
            "solve_ms": circle["solve_ms"],
            "failures": circle["failures"],
        },
        **steps,
    }
    if not quick:
        noisy_est = _circle_run(config, seconds=circle_s, pose="odometry", sigma_m=0.25, estimator=True)
        noisy_sm = _circle_run(config, seconds=circle_s, pose="odometry", sigma_m=0.25, estimator=False)
        tracking["circle_rms_noisy_odometry_m"] = {
            "sigma_m": 0.25,
            "estimator": noisy_est["rms_m"],
            "smoother": noisy_sm["rms_m"],
        }
    estimator = _straight_run_estimator(config, seconds=30.0 if quick else 60.0)
    return {
        "nmpc": nmpc,
        "chosen": chosen,
        "reference": reference,
        "tracking": tracking,
        "estimator": estimator,
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "casadi": ca.__version__,
            "quick": quick,
        },
        "wall_s": round(time.perf_counter() - wall0, 1),
    }
