"""`tiltscan bench planner` in quick mode: the JSON it promises, with numbers that make sense."""

import json
import math

import numpy as np

from core.config import PlannerConfig
from core.planning.occupancy import Occupancy
from core.types import Trajectory
from sim.bench.planner import bench_planner, forest_cloud, random_pairs, trajectory_report


def test_forest_pillars_are_apart_and_pairs_are_free():
    cfg = PlannerConfig()
    cloud, pillars = forest_cloud(seed=3, config=cfg)
    assert pillars.shape == (50, 3)
    d = np.hypot(pillars[:, None, 0] - pillars[None, :, 0], pillars[:, None, 1] - pillars[None, :, 1])
    gaps = d - pillars[:, None, 2] - pillars[None, :, 2]
    assert gaps[~np.eye(50, dtype=bool)].min() >= 2.0
    occ = Occupancy(cfg)
    occ.add(cloud.points_m)
    pairs = random_pairs(occ, 20, lo=(-14, -14, -8.5), hi=(14, 14, -1.5), rng=np.random.default_rng(1))
    for a, b in pairs:
        assert 3.0 <= np.linalg.norm(b - a) <= 30.0
        assert not occ.inflated(np.stack([a, b])).any()


def test_the_independent_check_sees_a_trajectory_through_a_pillar():
    cfg = PlannerConfig()
    cloud, pillars = forest_cloud(seed=0, count=1, config=cfg)
    occ = Occupancy(cfg)
    occ.add(cloud.points_m)
    x, y, _ = pillars[0]
    q = np.array([[x - 4, y, -5.0]] * 3 + [[x, y, -5.0]] + [[x + 4, y, -5.0]] * 3)
    rep = trajectory_report(Trajectory(q, 20.0, 0.0), occ, cfg)
    assert rep["collides"] and not rep["limit_violation"]
    rep = trajectory_report(Trajectory(q, 0.5, 0.0), occ, cfg)
    assert rep["limit_violation"]


def test_quick_bench_reports_times_and_no_collisions():
    result = bench_planner(quick=True)
    json.dumps(result)
    for name in ("pool", "forest"):
        part = result[name]
        assert {"min_ms", "median_ms", "max_ms", "pairs", "collisions", "failures"} <= set(part)
        assert 0.0 < part["min_ms"] <= part["median_ms"] <= part["max_ms"]
        assert part["pairs"] == 10 and part["collisions"] == 0 and part["limit_violations"] == 0
        assert part["min_clearance_m"] >= PlannerConfig().inflation_m
    assert result["pairs"] == 20 and result["collisions"] == 0 and result["failures"] <= 2
    assert result["occupancy"]["same_as_rebuild"] and result["occupancy"]["deltas"] > 10
    mission = result["mission"]
    assert mission["completed"] and mission["collisions"] == 0 and mission["replans"] > 5
    assert math.isfinite(result["forest"]["median_ms"])
