"""The piers experiment end to end (golden): simulator, perception, NMPC station keeping, fits."""

import itertools
import math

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


def test_random_layouts_report_a_crashed_layout_with_its_seed(tmp_path, monkeypatch):
    """Both layouts crash for real in their workers (TILTSCAN_TRIAL_FAULT): each is listed with
    its layout and seed, the campaign ends, and no statistic claims a complete set."""
    from sim.experiments.campaign import FAULT_ENV
    from sim.experiments.piers import run_random_layouts

    monkeypatch.setenv(FAULT_ENV, "5:raise,6:exit")
    out = tmp_path / "layouts.jsonl"
    result = run_random_layouts(count=2, seed=5, workers=2, out=out)
    assert [(c["layout"], c["seed"]) for c in result["crashed"]] == [(0, 5), (1, 6)]
    assert result["crashed"][0]["error"].startswith("RuntimeError: ")
    assert result["crashed"][1]["error"] == "the worker process died: exit code 70"
    assert result["layouts"] == [] and not result["all_found"] and result["max_error_m"] is None
    assert len(out.read_text().splitlines()) == 2


def test_random_layouts_resume_refuses_another_campaigns_file(tmp_path):
    import json

    from sim.experiments.campaign import ResumeError
    from sim.experiments.piers import layout_trials, run_random_layouts

    out = tmp_path / "layouts.jsonl"
    out.write_text(json.dumps({"trial": layout_trials(count=1, seed=3)[0], "result": {}}) + "\n")
    expected = "line 1: it was run with layouts_seed = 3, this campaign has layouts_seed = 0"
    with pytest.raises(ResumeError, match=expected):
        run_random_layouts(count=2, seed=0, out=out, resume=True)
    assert layout_trials(count=3, seed=3)[0] == layout_trials(count=1, seed=3)[0]  # layout k does not depend on count


def test_layout_trials_keep_their_fields_and_pair_the_settings_on_the_same_layouts():
    """Without noise or registration the trials are as before (an old ``--out`` resumes); with
    them every layout is measured once per setting, with the same seed and piers."""
    from sim.experiments.piers import layout_trials

    plain = layout_trials(count=2, seed=4)
    assert all("noise" not in t and "registration" not in t for t in plain)
    paired = layout_trials(count=2, seed=4, noise="dead_reckoning", registration=[True, False])
    assert [(t["registration"], t["layout"], t["seed"]) for t in paired] == [
        (True, 0, 4),
        (True, 1, 5),
        (False, 0, 4),
        (False, 1, 5),
    ]
    for t in paired:
        twin = plain[t["layout"]]
        assert t["noise"] == "dead_reckoning"
        assert {k: v for k, v in t.items() if k not in ("noise", "registration")} == twin


def test_random_layouts_refuse_a_bad_registration_or_noise():
    from core.config import ConfigError
    from sim.experiments.piers import run_random_layouts

    with pytest.raises(ValueError, match="registration: expected on, off or both once each"):
        run_random_layouts(count=1, registration=[False, False])
    with pytest.raises(ValueError, match=r"--set registration\.enabled"):
        run_random_layouts(count=1, registration=[True], overrides={"registration.enabled": False})
    with pytest.raises(ConfigError, match=r"odometry\.noise"):
        run_random_layouts(count=1, noise="gyro")


@pytest.mark.slow
def test_the_piers_command_measures_once_per_registration_setting(capsys):
    """``experiment piers --noise dead_reckoning --registration on,off``: the paper's piers twice,
    same seed; the noise and the setting reach each run's config (a registration summary, with
    sweeps, only with it on), and each run has its pier error and final position error."""
    import json

    from console.cli import main

    assert main(["experiment", "piers", "--noise", "dead_reckoning", "--registration", "on,off", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    on, off = result["runs"]
    assert (on["registration_enabled"], off["registration_enabled"]) == (True, False)
    assert result["noise"] == on["noise"] == off["noise"] == "dead_reckoning"
    assert on["registration"]["sweeps"] >= 1 and off["registration"] is None
    for run in (on, off):
        assert run["all_found"] and run["max_error_m"] is not None
        assert run["final_position_error_m"] >= 0.0


def test_one_station_layouts_are_pier_fields_in_range_and_in_view_of_their_station():

    from sim.experiments.piers import layout_trials, pier_field

    trials = layout_trials(count=30, seed=3, stations="one")
    assert all(t["stations"] == "one" and "spacings_m" not in t for t in trials)
    assert {t["piers"] for t in trials} == {2, 3, 4, 5}
    for t in trials:
        assert all(1.0 <= d <= 3.0 for d in t["diameters_m"]) and len(t["centers_m"]) == t["piers"]
        scenario = parse_scenario(pier_field(diameters_m=t["diameters_m"], centers_m=t["centers_m"]), source="f.toml")
        assert len(scenario.scan_stations_m) == 0 and list(scenario.start_m) == [0.0, 0.0, -3.0]
        assert scenario.config().flare.enabled  # one station: the flanks' flare corrected
        spans = []
        for i, o in enumerate(scenario.obstacles):
            d = math.hypot(o.center_m[0], o.center_m[1])
            assert math.sqrt(d * d - o.radius_m**2) <= 8.5 and d - o.radius_m >= 2.0  # in range, not too near
            others = [math.dist(o.center_m[:2], p.center_m[:2]) for p in scenario.obstacles[:i]]
            if others:
                assert 4.0 <= min(others) <= 9.0  # 4-9 m from its nearest earlier neighbour
            spans.append((math.atan2(o.center_m[1], o.center_m[0]), math.asin(o.radius_m / d)))
        for (b1, h1), (b2, h2) in itertools.combinations(spans, 2):
            assert abs(math.remainder(b1 - b2, 2 * math.pi)) > h1 + h2  # none hides another
        headings = scan_headings_rad(scenario, scenario.start_m, hfov_deg=70.0, range_m=10.0)
        for b, h in spans:  # every pier whole inside the fan at one of the headings
            assert min(abs(math.remainder(b - x, 2 * math.pi)) for x in headings) + h <= 35.0 * math.pi / 180
    assert "stations" not in layout_trials(count=1, seed=3)[0]  # abeam trials are as before
    abeam = parse_scenario(pier_layout(n_piers=2, diameters_m=[1, 2], spacings_m=[5]), source="a.toml")
    assert not abeam.config().flare.enabled
    assert load_scenario("piers").config().flare.enabled  # the paper's layout, one station too
    with pytest.raises(ValueError, match="stations"):
        layout_trials(count=1, stations="two")
    with pytest.raises(ValueError, match="stations"):
        pier_layout(n_piers=2, diameters_m=[1, 1], spacings_m=[5], stations="none")
    with pytest.raises(ValueError, match="centers_m"):
        pier_field(diameters_m=[1.0, 2.0], centers_m=[[5.0, 0.0]])


@pytest.mark.slow
def test_from_one_station_the_flare_correction_brings_the_far_piers_in():
    """Layout 1 of seed 0 from one station (a field of four piers): its 1.06 m pier at 7.8 m
    is off by 0.074 m without the correction; with it (the one-station fields' default), every
    pier is within 0.05 m."""
    from sim.experiments.piers import _layout, layout_trials

    trial = layout_trials(count=2, seed=0, stations="one")[1]
    plain = _layout({**trial, "set": {"flare.enabled": False}})
    corrected = _layout(trial)
    assert plain["all_found"] and corrected["all_found"] and corrected["stations"] == 1
    assert corrected["max_error_m"] <= 0.05 < plain["max_error_m"]


@pytest.mark.slow
def test_from_one_station_a_far_pier_the_map_filter_thinned_is_found():
    """Layout 11 of seed 0: three piers within 3.7 m of the station and a 1.78 m one at 7.8 m.
    The map's statistical filter, one threshold for the whole cloud, leaves the far pier's
    points only near the horizontal (too few slices for a structure); the second fit, to the
    points before the filter, finds it, and no pier is counted twice."""
    from sim.experiments.piers import _layout, layout_trials

    trial = layout_trials(count=12, seed=0, stations="one")[11]
    result = _layout(trial)
    assert result["all_found"] and result["extra_structures"] == 0
    assert result["max_error_m"] <= 0.10


@pytest.mark.slow
def test_from_one_station_a_pier_at_the_fans_edge_is_measured_within_ten_centimetres():
    """Layout 0 of seed 0: its 1.03 m pier at 7.66 m is seen at the fan's edge by pings tilted
    some 25 deg down, whose steeper rays still hit it beside its flank where the ray it is
    placed along passes by; with the cone's spread in the weights (the one-station fit) it is
    within 0.10 m (0.122 m without), and within 2 sigma."""
    from sim.experiments.piers import _layout, layout_trials

    trial = layout_trials(count=1, seed=0, stations="one")[0]
    result = _layout(trial)
    assert result["all_found"] and result["extra_structures"] == 0
    assert result["max_error_m"] <= 0.10
    (far,) = [p for p in result["pier_errors"] if abs(p["true_diameter_m"] - 1.033) < 0.001]
    assert far["error_m"] <= 2.0 * far["sigma_m"]


@pytest.mark.slow
def test_with_dead_reckoning_the_re_laid_map_measures_the_piers_the_as_laid_one_smears():
    """Layout 1 of seed 0 (four piers, a station abeam of each) under dead reckoning with
    registration on: the map as laid reads its 1.0 m pier 0.15 m off (each arc laid with the drift
    of its moment); re-laid with the pose graph over the sweeps, every error is within 0.10 m."""
    from sim.experiments.piers import _layout, layout_trials

    trial = layout_trials(count=2, seed=0, noise="dead_reckoning", registration=[True])[1]
    result = _layout(trial)
    assert result["all_found"] and result["as_laid"]["all_found"]
    assert result["as_laid"]["max_error_m"] > 0.12
    assert result["max_error_m"] <= 0.10
    assert result["registration"]["accepted"] >= 1


def test_the_as_laid_summary_needs_every_layout_for_its_min_and_max():
    from sim.experiments.piers import _as_laid_summary

    def layout(v):
        return {"as_laid": {"max_error_m": v, "all_found": v is not None}}

    assert _as_laid_summary([{"max_error_m": 0.1}], 1) is None  # registration off: no as-laid map
    assert _as_laid_summary([layout(0.2), layout(0.1), layout(0.15)], 3) == {"min": 0.1, "median": 0.15, "max": 0.2}
    assert _as_laid_summary([layout(0.2), layout(None)], 2) == {"min": None, "median": 0.2, "max": None}
    assert _as_laid_summary([layout(0.2)], 2) == {"min": None, "median": 0.2, "max": None}
