"""``tiltscan bench planner``: EGO replan times on two maps and trajectory safety over 200 pairs.

* ``pool``: the pool scenario's map as the sonar builds it: the simulator (``load_scenario("pool")``)
  with zero thrust, the head sweeping -30 .. +5 deg, put in turn at a few poses along the mission
  (full mode: 4 poses x one full sweep of 7 s; quick: 2 poses x 3.5 s), every frame through
  :class:`core.perception.pipeline.Perception`; each cloud delta goes into the planner's
  :class:`Occupancy` as it arrives (the incremental update timed per delta, beside the reference:
  one rebuild from all the deltas, which must give the same grid, ``same_as_rebuild``).
* ``forest``: 50 vertical pillars (radius 0.25 .. 0.6 m, from the floor to the surface, at least
  2 m apart surface to surface) at seeded random places in the 30 x 30 m map, their surfaces
  sampled every 0.1 m with 3 cm noise.
* ``pairs``: on each map, random start/goal pairs (uniform in the pool's water / in the map, at
  depths 1.5 .. 8.5 m, both at least half a cell clear of the inflation, 3 .. 30 m apart), planned from rest with
  :meth:`EgoPlanner.plan`: the timed replan. ``collisions``: returned trajectories that touch an
  inflated cell when sampled every 2 cm of path (an independent check of the planner's own);
  ``failures``: pairs with no trajectory (stop-and-hold). ``min_clearance_m`` is the smallest
  distance from any sample to a map point, ``limit_violations`` samples over max_vel or max_acc.
* ``mission``: the pool mission flown by :class:`core.planning.replan.Planner` with the vehicle on
  its own reference (perfect tracking), replanning at ``replan_rate_hz``: replans, their times,
  collisions and the mission's duration.

Times are wall-clock on this machine, one thread; min / median / max per map.
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.config import Config, PlannerConfig
from core.planning.ego import EgoPlanner
from core.planning.occupancy import Occupancy
from core.planning.replan import Planner
from core.timing import timing_stats
from core.types import Cloud, Odometry, SonarFrame, TiltAngle, Trajectory

__all__ = ["bench_planner", "forest_cloud", "pool_cloud", "random_pairs", "trajectory_report"]

FOREST_PILLARS = 50
PAIRS_PER_MAP = 100
QUICK_PAIRS_PER_MAP = 10


def pool_cloud(*, quick: bool = False, occupancy: Occupancy | None = None) -> tuple[Cloud, list[float], np.ndarray]:
    """The pool's cloud from simulated sweeps; also feeds each delta to ``occupancy`` (if given).
    Returns the final filtered cloud, the per-delta update times [ms] and every delta's points
    stacked (what the occupancy has seen)."""
    from core.perception.pipeline import Perception
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario("pool")
    config = scenario.config()
    perception = Perception(config)
    poses = [
        ((-8.0, -3.0, -2.0), 0.0),
        ((8.0, 3.0, -4.0), math.pi),
        ((-8.0, 3.0, -4.0), 0.0),
        ((8.0, -3.0, -6.0), math.pi),
    ]
    seconds = 7.0
    if quick:
        poses, seconds = poses[:2], 3.5
    update_ms = []
    seen = []
    with Simulator(scenario, config=config) as sim:
        for position, yaw in poses:
            sim.reset_vehicle(np.asarray(position, dtype=float), yaw)
            for message in sim.step(seconds):
                delta = None
                if isinstance(message, SonarFrame):
                    delta = perception.on_sonar(message).cloud_delta
                elif isinstance(message, Odometry):
                    perception.on_odometry(message)
                elif isinstance(message, TiltAngle):
                    perception.on_tilt(message)
                if delta is not None and len(delta):
                    seen.append(delta.points_m)
                if delta is not None and len(delta) and occupancy is not None:
                    t0 = time.perf_counter()
                    occupancy.add(delta.points_m)
                    update_ms.append(1e3 * (time.perf_counter() - t0))
    seen_points = np.concatenate(seen) if seen else np.zeros((0, 3), np.float32)
    return perception.cloud(), update_ms, seen_points


def forest_cloud(
    *, seed: int = 0, count: int = FOREST_PILLARS, config: PlannerConfig | None = None
) -> tuple[Cloud, np.ndarray]:
    """``count`` pillars in the planner's map: returns the cloud and the pillars (K, 3) rows
    (x, y, radius)."""
    cfg = config or PlannerConfig()
    rng = np.random.default_rng(seed)
    half = np.asarray(cfg.map_size_m[:2]) / 2.0 - 1.0
    centre = np.asarray(cfg.map_center_xy_m)
    pillars: list[tuple[float, float, float]] = []
    attempts = 0
    while len(pillars) < count:
        attempts += 1
        if attempts > 100000:
            raise RuntimeError(f"forest_cloud: could place only {len(pillars)} of {count} pillars")
        r = float(rng.uniform(0.25, 0.6))
        xy = centre + rng.uniform(-half + r, half - r)
        if all(math.hypot(xy[0] - x, xy[1] - y) >= r + rr + 2.0 for x, y, rr in pillars):
            pillars.append((float(xy[0]), float(xy[1]), r))
    z = np.arange(cfg.ground_height_m + 0.05, 0.0, 0.1)
    chunks = []
    for x, y, r in pillars:
        n = max(8, math.ceil(2 * math.pi * r / 0.1))
        a = np.arange(n) * 2 * math.pi / n
        ring = np.column_stack([x + r * np.cos(a), y + r * np.sin(a)])
        pts = np.column_stack([np.tile(ring, (z.size, 1)), np.repeat(z, n)])
        chunks.append(pts)
    pts = np.concatenate(chunks) + rng.normal(0.0, 0.03, size=(sum(c.shape[0] for c in chunks), 3))
    n = pts.shape[0]
    return Cloud(pts.astype(np.float32), np.zeros(n), np.full(n, 200, np.uint8)), np.asarray(pillars)


def random_pairs(
    occupancy: Occupancy,
    n: int,
    *,
    lo,
    hi,
    rng: np.random.Generator,
    min_distance_m: float = 3.0,
    max_distance_m: float = 30.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` start/goal pairs uniform in the box lo .. hi, min .. max apart, both with half a cell
    of free space around them (what :meth:`EgoPlanner.plan` asks of a goal)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 1000 * n:
            raise RuntimeError("random_pairs: could not find enough free pairs")
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        if not min_distance_m <= float(np.linalg.norm(b - a)) <= max_distance_m:
            continue
        h = occupancy.resolution_m / 2.0
        corners = np.array([[i, j, k] for i in (-h, h) for j in (-h, h) for k in (-h, h)])
        if occupancy.inflated(np.concatenate([a + corners, b + corners])).any():
            continue
        out.append((a, b))
    return out


def trajectory_report(
    traj: Trajectory, occupancy: Occupancy, config: PlannerConfig, *, tree=None, spacing_m: float = 0.02
) -> dict:
    """An independent check of one trajectory: samples every ``spacing_m`` of path (by time at
    the speed limit), inflated hits, limit excess and (with a cKDTree of the map points) the
    smallest distance to the map."""
    n = max(2, math.ceil(traj.duration_s * config.max_vel_m_s / spacing_m) + 1)
    t = np.linspace(traj.t0_s, traj.t_end_s, n)
    pos, vel, _ = traj.sample_many(t)
    from core.planning.bspline import evaluate

    acc = evaluate(traj.control_points_m, traj.dt_s, t - traj.t0_s, derivative=2)
    speed = np.linalg.norm(vel, axis=1)
    accel = np.linalg.norm(acc, axis=1)
    out = {
        "collides": bool(occupancy.inflated(pos).any()),
        "max_speed_m_s": float(speed.max()),
        "max_acc_m_s2": float(accel.max()),
        "limit_violation": bool(
            speed.max() > config.max_vel_m_s * (1 + 1e-6) or accel.max() > config.max_acc_m_s2 * (1 + 1e-6)
        ),
    }
    if tree is not None:
        out["min_clearance_m"] = float(tree.query(pos)[0].min())
    return out


def _run_pairs(occupancy: Occupancy, config: PlannerConfig, pairs, points: np.ndarray) -> dict:
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    planner = EgoPlanner(config, occupancy)
    ms, avoid_ms, failures, collisions, violations, fallbacks, realloc, scaled = [], [], 0, 0, 0, 0, 0, 0
    reasons: dict[str, int] = {}
    clearance = math.inf
    for start, goal in pairs:
        result = planner.plan(start_m=start, goal_m=goal)
        ms.append(result.elapsed_ms)
        if result.stats["rounds"] or not result.ok:
            avoid_ms.append(result.elapsed_ms)
        realloc += int(result.stats["reallocations"] > 0)
        scaled += int(result.stats["start_velocity_scaled"])
        if not result.ok:
            failures += 1
            reasons[result.reason] = reasons.get(result.reason, 0) + 1
            continue
        fallbacks += int(result.stats["fallback"])
        rep = trajectory_report(result.trajectory, occupancy, config, tree=tree)
        collisions += int(rep["collides"])
        violations += int(rep["limit_violation"])
        clearance = min(clearance, rep["min_clearance_m"])
    avoid = timing_stats(avoid_ms)
    return {
        **timing_stats(ms),
        "pairs": len(pairs),
        "failures": failures,
        "collisions": collisions,
        "limit_violations": violations,
        "fallbacks": fallbacks,
        "time_reallocated": realloc,
        "start_velocity_scaled": scaled,
        "avoiding": {"pairs": len(avoid_ms), "median_ms": avoid["median_ms"], "max_ms": avoid["max_ms"]},
        "min_clearance_m": round(clearance, 3) if math.isfinite(clearance) else None,
        "failure_reasons": reasons,
    }


def _fly_mission(config: Config, cloud: Cloud, *, quick: bool) -> dict:
    """The pool mission on the pool map with perfect tracking: the vehicle is put on the
    trajectory's reference at every 0.1 s step."""
    from sim.scenario import load_scenario

    scenario = load_scenario("pool")
    planner = Planner(config.planner)
    position = np.asarray(scenario.start_m, dtype=float)
    velocity = np.zeros(3)
    waypoints = np.asarray(scenario.waypoints_m)
    if quick:
        waypoints = waypoints[:1]
    dt = 0.1
    t = 0.0
    out = planner.step(t, position_m=position, velocity_m_s=velocity, cloud=cloud, waypoints_m=waypoints)
    collisions = 0
    holds = 0
    limit = 600.0
    while out.status.mode != "done" and t < limit:
        t += dt
        position, velocity, _ = out.trajectory.sample(t)
        if planner.occupancy.inflated(position[None])[0]:
            collisions += 1
        out = planner.step(t, position_m=position, velocity_m_s=velocity)
        holds += sum(e.kind == "hold" for e in out.events)
    ms = planner.replan_ms
    return {
        **timing_stats(ms),
        "replans": len(ms),
        "completed": out.status.mode == "done",
        "time_s": round(t, 1),
        "collisions": collisions,
        "holds": holds,
        "failures": planner.failures,
    }


def bench_planner(*, quick: bool = False, seed: int = 0) -> dict:
    """Run the benchmark; returns a JSON-serialisable dict (see the module docstring):
    ``{"pool": {...}, "forest": {...}, "pairs", "collisions", "failures", "occupancy", "mission"}``."""
    config = Config()
    pcfg = config.planner
    rng = np.random.default_rng(seed)
    n_pairs = QUICK_PAIRS_PER_MAP if quick else PAIRS_PER_MAP

    occ_pool = Occupancy(pcfg)
    cloud, update_ms, seen = pool_cloud(quick=quick, occupancy=occ_pool)
    occ_ref = Occupancy(pcfg)
    t0 = time.perf_counter()
    occ_ref.rebuild(seen)
    rebuild_ms = 1e3 * (time.perf_counter() - t0)
    pool_pairs = random_pairs(occ_pool, n_pairs, lo=(-9.3, -4.3, -8.5), hi=(9.3, 4.3, -1.5), rng=rng)
    pool = _run_pairs(occ_pool, pcfg, pool_pairs, seen.astype(float))
    pool["cloud_points"] = len(cloud)

    forest, _ = forest_cloud(seed=seed, config=pcfg)
    occ_forest = Occupancy(pcfg)
    occ_forest.add(forest.points_m)
    half = np.asarray(pcfg.map_size_m[:2]) / 2.0 - 1.0
    c = np.asarray(pcfg.map_center_xy_m)
    forest_pairs = random_pairs(occ_forest, n_pairs, lo=(*(c - half), -8.5), hi=(*(c + half), -1.5), rng=rng)
    forest_result = _run_pairs(occ_forest, pcfg, forest_pairs, forest.points_m.astype(float))
    forest_result["cloud_points"] = len(forest)

    seen_cloud = Cloud(seen, np.zeros(len(seen)), np.zeros(len(seen), np.uint8))
    mission = _fly_mission(config, seen_cloud, quick=quick)
    upd = timing_stats(update_ms)
    return {
        "pool": pool,
        "forest": forest_result,
        "pairs": pool["pairs"] + forest_result["pairs"],
        "collisions": pool["collisions"] + forest_result["collisions"],
        "failures": pool["failures"] + forest_result["failures"],
        "limit_violations": pool["limit_violations"] + forest_result["limit_violations"],
        "occupancy": {
            **upd,
            "deltas": len(update_ms),
            "rebuild_ms": round(rebuild_ms, 3),
            "ratio": round(rebuild_ms / upd["median_ms"], 1) if upd["median_ms"] else None,
            "same_as_rebuild": bool(np.array_equal(occ_pool.blocked_flat(), occ_ref.blocked_flat())),
            "occupied_cells": occ_pool.occupied_count,
        },
        "mission": mission,
        "quick": quick,
    }


if __name__ == "__main__":  # pragma: no cover
    import json
    import sys

    print(json.dumps(bench_planner(quick="--quick" in sys.argv), indent=2))
