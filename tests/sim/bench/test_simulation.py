"""The closed-loop benchmark's rows: one per stage, ms of wall time per simulated second."""

from __future__ import annotations

import json

import pytest

from sim.bench.simulation import LOOP_STAGES, bench_closed_loop, bench_sim, elevation_rays_study


@pytest.mark.slow
def test_loop_rows_per_stage_for_both_backends():
    result = bench_closed_loop(max_sim_s=3.0)
    assert set(result["backends"]) == {"pybullet", "embree"} and result["budgets"] == "work"
    assert result["embree_realtime_ratio"] > 0
    for backend, run in result["backends"].items():
        assert run["sim_time_s"] == pytest.approx(3.0) and run["seconds"] == 3, backend
        rows = {r["stage"]: r for r in run["stages"]}
        assert list(rows) == [*LOOP_STAGES, "other", "total"]
        for name, r in rows.items():
            if name != "other":
                assert 0.0 <= r["min_ms"] <= r["median_ms"] <= r["max_ms"], (backend, name)
            assert r["min_ms"] <= r["mean_ms"] <= r["max_ms"]
        # Every stage ran in each second (the planner too: it plans from the first control tick).
        assert all(rows[name]["min_ms"] > 0.0 for name in LOOP_STAGES), backend
        # The stages are disjoint parts of the wall time: they sum to at most the total.
        staged = sum(rows[name]["mean_ms"] for name in LOOP_STAGES)
        assert staged <= rows["total"]["mean_ms"] + 1e-6
        assert rows["other"]["min_ms"] >= -1e-3  # rounding only
        assert sum(r["share"] for n, r in rows.items() if n != "total") == pytest.approx(1.0, abs=1e-3)
        assert rows["total"]["share"] == 1.0
        # The total is the run's wall time less set-up: within the runner's own measure.
        assert 3.0 * rows["total"]["mean_ms"] <= 1e3 * run["wall_time_s"] + 1.0
    assert result["backend"] in result["backends"]
    json.dumps(result)


@pytest.mark.slow
def test_sim_bench_times_both_backends_and_the_compiled_model_beside_its_numpy_path():
    result = bench_sim(quick=True)
    b = result["backends"]
    assert b["pings"] > 10 and result["frames"] >= b["pings"] and result["rays_per_frame"] == 512 * 32
    for stats in (
        b["pybullet"]["ping"],
        b["embree"]["raycast"],
        result["sonar_frame"],
        result["primitive_world_frame"],
    ):
        assert 0.0 < stats["min_ms"] <= stats["median_ms"] <= stats["max_ms"]
    assert set(b["embree_speedup"]) == {"ping", "raycast"} and min(b["embree_speedup"].values()) > 0.0
    assert set(b["compiled"]) == {"model", "render", "ping"}
    for part, row in b["compiled"].items():
        assert row["speedup"] > 0.0, part
        for side in ("compiled", "numpy"):
            assert 0.0 < row[side]["min_ms"] <= row[side]["median_ms"] <= row[side]["max_ms"], (part, side)
    assert b["compiled"]["ping"]["compiled"] == b["embree"]["ping"]
    json.dumps(result)


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="backends"):
        bench_closed_loop(backends=("optix",))
    with pytest.raises(ValueError, match="max_sim_s"):
        bench_closed_loop(max_sim_s=0.5)


@pytest.mark.slow
def test_the_default_elevation_rays_converge_well_under_the_speckle():
    # The choice of raycast.elevation_rays (docs/architecture.md): against 4x the rays, on a
    # grazing floor, a pillar with its shadow and an oblique wall, the clean image's error stays
    # under 0.3 of the speckle's ping-to-ping change (its 99th percentile under a half) and the
    # frontier within one range bin. 16 rays, the former default, fail the pillar's 99th
    # percentile (55 grey levels against the speckle's 75).
    from core.config import RaycastConfig

    rays = RaycastConfig().elevation_rays
    study = elevation_rays_study(counts=(rays,), reference=4 * rays, pings=5)
    for scene, rows in study["scenes"].items():
        got, speckle = rows[str(rays)], rows["speckle"]
        assert got["image_err"] < 0.3 * speckle["image_err"], scene
        assert got["image_p99"] < 0.5 * speckle["image_p99"], scene
        assert got["frontier_bins"] == 0.0 and got["frontier_p95_bins"] <= 1.0, scene
        assert got["frontier_missing"] <= 1 and got["frontier_points"] >= 20, scene
