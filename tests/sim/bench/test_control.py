"""`tiltscan bench control` in quick mode: the JSON it promises, with numbers that make sense."""

import json
import math

import pytest

from sim.bench.control import bench_control, settle_time_s


def test_settle_time_is_the_last_exit_from_the_band():
    import numpy as np

    t = np.arange(10.0)
    assert settle_time_s(t, np.array([5, 4, 3, 0.5, 2, 0.5, 0.1, 0.0, 0.0, 0.0]), 1.0) == 5.0
    assert settle_time_s(t, np.zeros(10), 1.0) == 0.0
    assert settle_time_s(t, np.r_[np.zeros(9), 3.0], 1.0) is None


@pytest.mark.slow
def test_quick_bench_reports_solvers_chosen_configuration_and_tracking():
    result = bench_control(quick=True)
    json.dumps(result)  # serialisable as it is
    entries = result["nmpc"]
    assert {e["N"] for e in entries} >= {20, 100}
    for e in entries:
        assert {"N", "solver", "median_ms", "max_ms", "failures"} <= set(e)
    chosen = result["chosen"]
    assert chosen["N"] == 100 and chosen["solver"] == "hpipm"
    assert 0.0 < chosen["median_ms"] <= chosen["max_ms"]
    ours = [e for e in entries if e["N"] == 20 and e["solver"] == "hpipm"]
    assert len(ours) == 3 and all(e["failures"] == 0 for e in ours)
    tracking = result["tracking"]
    assert tracking["circle_rms_m"] <= 0.10
    assert set(tracking["step_settle_s"]) == {"x", "y", "z", "psi"}
    assert all(v is not None and v < 15.0 for v in tracking["step_settle_s"].values())
    assert tracking["inputs_within_bounds"]
    assert result["estimator"]["estimator_reduction"] >= 3.0
    assert math.isfinite(result["reference"]["median_ms"])
