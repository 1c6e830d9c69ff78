"""tiltscan bench (sim/bench/table.py): the stage table, its references and ratios."""

import json
import math

import pytest

from sim.bench.table import PARTS, bench, stage_row, table_text


def test_stage_row_ratio_against_measured_and_budget_references():
    row = stage_row(
        {"min_ms": 1.0, "median_ms": 2.0, "max_ms": 4.0},
        reference="ref",
        reference_stats={"median_ms": 20.0, "max_ms": 30.0},
    )
    assert row["ratio"] == 10.0 and row["reference_max_ms"] == 30.0
    row = stage_row({"min_ms": 1.0, "median_ms": 4.0, "max_ms": 4.0}, reference="budget", budget_ms=100.0)
    assert row["ratio"] == 25.0 and row["reference_median_ms"] == 100.0
    assert stage_row({"median_ms": None}, reference="x", budget_ms=1.0)["ratio"] is None


def test_unknown_part_is_named():
    with pytest.raises(ValueError, match="'nonsense'"):
        bench(parts=("nonsense",))


@pytest.mark.slow
def test_quick_sim_and_loop_parts_fill_the_table():
    result = bench(parts=("sim", "loop"), quick=True, loop_max_sim_s=6.0)
    stages = result["stages"]
    assert set(stages) == {"sonar_frame", "physics_step", "closed_loop"}
    for name in ("sonar_frame", "physics_step"):
        row = stages[name]
        assert 0 < row["min_ms"] <= row["median_ms"] <= row["max_ms"]
        assert row["reference_median_ms"] > 0 and math.isfinite(row["ratio"])
    backends = stages["sonar_frame"]["backends"]
    assert backends["pybullet_median_ms"] > 0 and backends["embree_median_ms"] > 0
    assert backends["embree_speedup"] > 0 and backends["raycast_embree_speedup"] > 0
    loop = stages["closed_loop"]
    assert loop["sim_time_s"] >= 6.0 and loop["realtime_factor"] == loop["ratio"] > 0
    text = table_text(result)
    assert "sonar_frame" in text and "realtime factor" in text and "embree" in text
    json.dumps(result)  # JSON-serialisable as printed
    assert set(PARTS) >= {"perception", "planner", "control", "sim", "loop"}
