"""The ``tiltscan bench`` table: every stage's time beside a reference measured in the same run.

Each row of ``stages`` has the stage's ``min_ms`` / ``median_ms`` / ``max_ms``, what its
``reference`` is, the reference's own ``reference_median_ms`` / ``reference_max_ms``, and
``ratio`` = reference median / stage median (how many times faster than the reference, or for a
budget, how many times the stage fits in it). The references:

- frontier extraction: the literal per-ray loop of Algorithm 1 (same image, same points);
- projection: eq. 6-9 written out per point, with a Python loop for the pose smoothing;
- map update and filter at 10k / 100k / 300k points: one full open3d statistical filter of the whole
  map (what a per-frame filter costs without the incremental one);
- occupancy update: rebuilding the occupancy grid from the whole cloud;
- replan: the planner's budget, one replan period (1 / ``planner.replan_rate_hz``);
- NMPC step: CasADi's textbook RTI (``sqpmethod`` + OSQP, one SQP iteration) on the same problem;
- sonar frame: the same pings cast against the world built from PyBullet primitives instead of
  triangle meshes (the alternative the simulator chose against); beside it (``backends``) the
  same pings with each ray-cast backend, pybullet and embree, and embree's speed-up;
- physics step: real time (one physics period); the ratio is the physics' realtime factor;
- closed loop: real time; the ratio is the pool mission's headless realtime factor (target 5), with
  ``budgets = "work"``, once per ray-cast backend, each with its wall ms per simulated second per
  stage (:func:`sim.bench.simulation.bench_closed_loop`).

The benchmarks of :mod:`sim.bench.perception`, :mod:`sim.bench.planner`, :mod:`sim.bench.control`
and :mod:`sim.bench.simulation` are its parts; their full reports stay beside the table
(``details``).
"""

from __future__ import annotations

import functools
import math
import platform
import time

from core.config import Config

__all__ = ["PARTS", "bench", "stage_row", "table_text"]

PARTS = ("perception", "planner", "control", "sim", "loop")
CLOSED_LOOP_TARGET = 5.0


def stage_row(
    stats: dict, *, reference: str, reference_stats: dict | None = None, budget_ms: float | None = None
) -> dict:
    """One row of the table from a :func:`core.timing.timing_stats` dict and its reference, either
    measured (``reference_stats``) or a budget (``budget_ms``)."""
    row = {k: _ms(stats.get(k)) for k in ("min_ms", "median_ms", "max_ms")}
    row["reference"] = reference
    if reference_stats is not None:
        row["reference_median_ms"] = _ms(reference_stats.get("median_ms"))
        row["reference_max_ms"] = _ms(reference_stats.get("max_ms"))
    else:
        row["reference_median_ms"] = row["reference_max_ms"] = None if budget_ms is None else round(float(budget_ms), 3)
    med, ref = row["median_ms"], row["reference_median_ms"]
    row["ratio"] = round(ref / med, 1) if med and ref else None
    return row


def _ms(value):
    """Milliseconds to 1 us, None kept."""
    return None if value is None else round(float(value), 3)


def _perception(quick: bool, stages: dict, details: dict) -> None:
    from sim.bench.perception import bench_frontier, bench_map, bench_projection

    f = bench_frontier(repeats=20 if quick else 50)
    details["frontier"] = f
    stages["frontier"] = stage_row(
        {"min_ms": f["min_ms"], "median_ms": f["median_ms"], "max_ms": f["max_ms"]},
        reference="literal Algorithm 1, one Python loop per ray",
        reference_stats={"median_ms": f["reference_median_ms"], "max_ms": f["reference_max_ms"]},
    )
    stages["frontier_robust"] = stage_row(
        {"min_ms": f["robust_min_ms"], "median_ms": f["robust_median_ms"], "max_ms": f["robust_max_ms"]},
        reference="the paper's threshold, same image and rays, interleaved call by call",
        reference_stats={"median_ms": f["robust_reference_median_ms"], "max_ms": f["robust_reference_max_ms"]},
    )
    p = bench_projection(repeats=50 if quick else 200)
    details["projection"] = p
    stages["projection"] = stage_row(
        p,
        reference=p["reference"],
        reference_stats={"median_ms": p["reference_median_ms"], "max_ms": p["reference_max_ms"]},
    )
    sizes = (10000, 100000) if quick else (10000, 100000, 300000)
    m = bench_map(sizes=sizes, frames=10 if quick else 50)
    details["map"] = m
    for size, row in m.items():
        stages[f"map_{size}"] = stage_row(
            row,
            reference="full open3d statistical filter of the whole map",
            reference_stats={"median_ms": row["full_filter_ms"], "max_ms": row["full_filter_ms"]},
        )


def _planner(quick: bool, stages: dict, details: dict) -> None:
    from sim.bench.planner import bench_planner

    pl = bench_planner(quick=quick)
    details["planner"] = pl
    occ = pl["occupancy"]
    stages["occupancy_update"] = stage_row(
        occ,
        reference="occupancy grid rebuilt from the whole cloud",
        reference_stats={"median_ms": occ["rebuild_ms"], "max_ms": occ["rebuild_ms"]},
    )
    budget = 1e3 / Config().planner.replan_rate_hz
    for key in ("pool", "forest"):
        stages[f"replan_{key}"] = stage_row(pl[key], reference="budget: one replan period", budget_ms=budget)


def _control(quick: bool, stages: dict, details: dict) -> None:
    from sim.bench.control import bench_control

    c = bench_control(quick=quick)
    details["control"] = c
    ref = c.get("reference") or {}
    stages["nmpc_step"] = stage_row(
        c["chosen"], reference=ref.get("implementation", "sqpmethod + osqp RTI"), reference_stats=ref
    )


def _sim(quick: bool, stages: dict, details: dict) -> None:
    from sim.bench.simulation import bench_sim

    s = bench_sim(quick=quick)
    details["sim"] = s
    stages["sonar_frame"] = stage_row(
        s["sonar_frame"],
        reference="the same pings on a world of PyBullet primitives",
        reference_stats=s["primitive_world_frame"],
    )
    b = s["backends"]
    stages["sonar_frame"]["backends"] = {
        "pybullet_median_ms": b["pybullet"]["ping"]["median_ms"],
        "embree_median_ms": b["embree"]["ping"]["median_ms"],
        "embree_speedup": b["embree_speedup"]["ping"],
        "raycast_embree_speedup": b["embree_speedup"]["raycast"],
    }
    physics_ms = s["physics_step_ms"]
    physics = {"min_ms": physics_ms, "median_ms": physics_ms, "max_ms": physics_ms}
    stages["physics_step"] = stage_row(
        physics, reference="budget: real time, one physics period", budget_ms=1e3 / s["physics_hz"]
    )
    stages["physics_step"]["note"] = "mean over the run (steps are too short to time one by one)"


def _loop(quick: bool, stages: dict, details: dict, *, max_sim_s: float | None = None) -> None:
    from sim.bench.simulation import bench_closed_loop

    result = bench_closed_loop(quick=quick, max_sim_s=max_sim_s)
    rtf = result["realtime_factor"]
    details["closed_loop"] = result
    stages["closed_loop"] = {
        "sim_time_s": result["sim_time_s"],
        "wall_time_s": result["wall_time_s"],
        "realtime_factor": rtf,
        "reference": "real time",
        "ratio": rtf,
        "target_ratio": CLOSED_LOOP_TARGET,
        "meets_target": bool(rtf >= CLOSED_LOOP_TARGET),
        "complete_mission": not quick and max_sim_s is None,
        "backend": result["backend"],
        "realtime_factor_by_backend": {b: r["realtime_factor"] for b, r in result["backends"].items()},
        "embree_realtime_ratio": result.get("embree_realtime_ratio"),
        "stages_ms_per_sim_s": {b: r["stages"] for b, r in result["backends"].items()},
    }


_RUNNERS = {"perception": _perception, "planner": _planner, "control": _control, "sim": _sim, "loop": _loop}


def bench(*, parts=PARTS, quick: bool = False, loop_max_sim_s: float | None = None) -> dict:
    """Run the chosen ``parts`` (of :data:`PARTS`); returns ``{"stages", "details", "machine",
    "wall_s"}`` plus, for the perception part, the ``frontier`` and ``map`` summaries at the top
    level (the keys the perception benchmark has always printed). ``loop_max_sim_s`` stops the
    loop part's missions after that much simulated time [s] (None: the ``quick`` or full length
    of :func:`sim.bench.simulation.bench_closed_loop`)."""
    parts = tuple(parts)
    for p in parts:
        if p not in _RUNNERS:
            raise ValueError(f"parts: unknown part {p!r}; choose from {', '.join(PARTS)}")
    wall0 = time.perf_counter()
    stages: dict = {}
    details: dict = {}
    runners = {**_RUNNERS, "loop": functools.partial(_loop, max_sim_s=loop_max_sim_s)}
    for p in parts:
        runners[p](quick, stages, details)
    out = {"stages": stages, "details": details}
    if "frontier" in details:
        f = details["frontier"]
        out["frontier"] = {
            "median_ms": f["median_ms"],
            "max_ms": f["max_ms"],
            "reference_median_ms": f["reference_median_ms"],
            "speedup": f["speedup"],
        }
        out["map"] = {size: {"median_ms": m["median_ms"], "max_ms": m["max_ms"]} for size, m in details["map"].items()}
    out["machine"] = {
        "cpus": _cpus(),
        "processor": platform.machine(),
        "python": platform.python_version(),
        "quick": quick,
    }
    out["wall_s"] = round(time.perf_counter() - wall0, 1)
    return out


def _cpus() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def table_text(result: dict) -> str:
    """The stage table as aligned text, one line per stage."""
    lines = [
        f"{'stage':<18}{'min ms':>9}{'median ms':>11}{'max ms':>9}   "
        f"{'reference median / max ms':<27}{'ratio':>7}  reference"
    ]
    for name, row in result["stages"].items():
        if name == "closed_loop":
            lines.append(
                f"{name:<18}realtime factor {row['realtime_factor']:.2f} over {row['sim_time_s']:.0f} s sim "
                f"(target {row['target_ratio']:.0f}, {'met' if row['meets_target'] else 'NOT met'})"
            )
            by_backend = row.get("realtime_factor_by_backend", {})
            if len(by_backend) > 1:
                factors = ", ".join(f"{b} {v:.2f}" for b, v in by_backend.items())
                lines.append(
                    f"{'':<18}realtime factor by ray-cast backend: {factors}; embree / pybullet "
                    f"{row['embree_realtime_ratio']}"
                )
            for backend, rows in row.get("stages_ms_per_sim_s", {}).items():
                lines.append(f"{'':<18}{backend}: wall ms per simulated second, min / median / max (share)")
                for r in rows:
                    lines.append(
                        f"{'':<20}{r['stage']:<16}{r['min_ms']:>9.1f}{r['median_ms']:>9.1f}{r['max_ms']:>9.1f}"
                        f"  ({100.0 * r['share']:.1f} %)"
                    )
            continue

        def f(v, w, d=3):
            return f"{v:>{w}.{d}f}" if isinstance(v, (int, float)) and math.isfinite(v) else f"{'-':>{w}}"

        ref = f"{f(row['reference_median_ms'], 10)} / {f(row['reference_max_ms'], 10)}   "
        lines.append(
            f"{name:<18}{f(row['min_ms'], 9)}{f(row['median_ms'], 11)}{f(row['max_ms'], 9)}   "
            f"{ref:<27}{f(row['ratio'], 7, 1)}  {row['reference']}"
        )
        if "backends" in row:
            b = row["backends"]
            pybullet_ms, embree_ms = f(b["pybullet_median_ms"], 0), f(b["embree_median_ms"], 0)
            speedup, raycast = f(b["embree_speedup"], 0, 1), f(b["raycast_embree_speedup"], 0, 1)
            lines.append(
                f"{'':<18}median ping: pybullet {pybullet_ms} ms, embree {embree_ms} ms "
                f"(embree {speedup}x faster; the raycast alone {raycast}x)"
            )
    return "\n".join(lines)
