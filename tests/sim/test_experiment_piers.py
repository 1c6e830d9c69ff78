"""The piers experiment end to end (golden): simulator, perception, NMPC station keeping, fits."""

import pytest

from sim.experiments.piers import pier_layout, run_piers, scan_headings_rad
from sim.scenario import load_scenario, parse_scenario


@pytest.mark.slow
def test_paper_piers_are_measured_within_ten_centimetres():
    result = run_piers(load_scenario("piers"), seed=0)
    assert result["all_found"] and result["extra_structures"] == 0
    assert result["collisions"] == 0 and result["dropped_frames"] == 0
    assert len(result["piers"]) == 3 and len(result["spacings"]) == 2
    assert result["max_error_m"] <= 0.10
    assert result["cloud_points"] > 1000
    for row in result["piers"]:
        assert row["true_diameter_m"] == pytest.approx(1.973)


@pytest.mark.slow
def test_another_layout_with_stations():
    data = pier_layout(n_piers=4, diameters_m=[1.2, 2.5, 1.6, 2.0], spacings_m=[5.0, 7.5, 6.0])
    scenario = parse_scenario(data, source="four.toml")
    assert len(scenario.scan_stations_m) == 1
    result = run_piers(scenario, seed=1)
    assert result["all_found"]
    assert result["max_error_m"] <= 0.15


def test_headings_cover_every_pier():
    scenario = parse_scenario(pier_layout(n_piers=3, diameters_m=[2.0] * 3, spacings_m=[7.0, 7.0]), source="three.toml")
    headings = scan_headings_rad(scenario, scenario.start_m, hfov_deg=70.0, range_m=10.0)
    assert 2 <= len(headings) <= 3


def test_a_scenario_without_cylinders_is_refused():
    with pytest.raises(ValueError, match="cylinder"):
        run_piers(load_scenario("pool"))
