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
    assert len(scenario.scan_stations_m) == 3  # one abeam of every pier; the first is the start
    result = run_piers(scenario, seed=1)
    assert result["all_found"]
    assert result["max_error_m"] <= 0.15


def test_headings_show_every_pier_whole():
    import math

    hfov = 70.0
    for diameters, spacings in (([2.0] * 3, [7.0, 7.0]), ([3.0, 1.0, 3.0], [4.0, 4.0]), ([1.0, 2.5], [9.0])):
        scenario = parse_scenario(
            pier_layout(n_piers=len(diameters), diameters_m=diameters, spacings_m=spacings), source="layout.toml"
        )
        for station in [scenario.start_m, *scenario.scan_stations_m]:
            headings = scan_headings_rad(scenario, station, hfov_deg=hfov, range_m=10.0, margin_deg=4.0)
            for o in scenario.obstacles:
                dist = math.hypot(o.center_m[0] - station[0], o.center_m[1] - station[1])
                if dist - o.radius_m >= 9.0:
                    continue
                bearing = math.atan2(o.center_m[1] - station[1], o.center_m[0] - station[0])
                half = math.degrees(math.asin(o.radius_m / dist)) + 4.0
                offsets = [abs(math.degrees(math.remainder(bearing - h, 2 * math.pi))) for h in headings]
                assert min(offsets) + half <= hfov / 2 + 1e-9, (diameters, station, o.name)


def test_a_scenario_without_cylinders_is_refused():
    with pytest.raises(ValueError, match="cylinder"):
        run_piers(load_scenario("pool"))


def test_random_layouts_refuse_a_bad_count():
    from sim.experiments.piers import run_random_layouts

    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="count"):
            run_random_layouts(count=bad)
