"""Config: paper defaults, validation naming the field, TOML round trip."""

import math

import pytest

from core.config import Config, ConfigError, load_config, save_config


def test_defaults_are_the_papers_and_validate():
    c = Config().validate()
    assert c.sonar.range_m == 10.0 and c.sonar.hfov_deg == 70.0 and c.sonar.vfov_deg == 12.0
    assert c.sonar.n_beams == 512 and c.sonar.beam_width_deg == 0.6
    assert (c.pantilt.sweep_min_deg, c.pantilt.sweep_max_deg) == (-30.0, 5.0)
    assert c.pantilt.mech_max_deg - c.pantilt.mech_min_deg == 75.0
    assert c.frontier.threshold == 180 and (c.frontier.angle_min_deg, c.frontier.angle_max_deg) == (25.0, 155.0)
    assert c.rov.mass_kg == 68.0 and c.rov.net_buoyancy_kg == 0.2
    assert c.planner.inflation_m == 0.6 and c.planner.max_vel_m_s == 0.45 and c.planner.ground_height_m == -10.0
    assert c.mpc.steps == 100 and c.mpc.q_diag[:6] == [200, 200, 300, 0, 0, 150]
    assert c.mpc.u_min == [-100, -100, -200, -150] and c.mpc.u_max == [150, 150, 200, 150]
    spec = c.sonar.spec()
    assert math.isclose(spec.hfov_rad, math.radians(70.0)) and spec.n_beams == 512


def test_toml_round_trip(tmp_path):
    c = Config().set("frontier.threshold", 150).set("mpc.q_diag", [1.0] * 12).set("odometry.noise", "drift")
    path = tmp_path / "c.toml"
    save_config(c, path)
    back = load_config(path)
    assert back == c
    assert back.frontier.threshold == 150 and back.odometry.noise == "drift"


@pytest.mark.parametrize(
    "path,value,words",
    [
        ("frontier.threshold", 300, ["frontier.threshold", "<= 255"]),
        ("frontier.threshold", "high", ["frontier.threshold", "number"]),
        ("frontier.threshold", 1.5, ["frontier.threshold", "integer"]),
        ("sonar.range_m", float("nan"), ["sonar.range_m", "finite"]),
        ("odometry.noise", "pink", ["odometry.noise", "white"]),
        ("mpc.r_diag", [1.0, 2.0], ["mpc.r_diag", "4 numbers"]),
        ("pantilt.sweep_min_deg", 10.0, ["pantilt.sweep_min_deg", "sweep_max_deg"]),
        ("estimator.enabled", 1, ["estimator.enabled", "true or false"]),
    ],
)
def test_bad_values_name_the_field(path, value, words):
    with pytest.raises(ConfigError) as err:
        Config().set(path, value)
    for w in words:
        assert w in str(err.value)
    assert str(err.value).count(path) == 1  # named once, not once by the field and again by set()


def test_unknown_key_and_section_in_file_are_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[frontier]\nthreshhold = 100\n")
    with pytest.raises(ConfigError, match=r"bad.toml.*\[frontier\].*threshhold"):
        load_config(path)
    path.write_text("[frontiers]\nthreshold = 100\n")
    with pytest.raises(ConfigError, match=r"bad.toml.*frontiers"):
        load_config(path)
    path.write_text("[frontier\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(path)


def test_set_returns_a_copy():
    base = Config()
    changed = base.set("planner.inflation_m", 0.9)
    assert base.planner.inflation_m == 0.6 and changed.planner.inflation_m == 0.9


def test_metadata_describes_fields():
    meta = Config.describe("frontier.threshold")
    assert meta["lo"] == 0 and meta["hi"] == 255 and "I_th" in meta["doc"]
    with pytest.raises(ConfigError, match="nope"):
        Config.describe("frontier.nope")


def test_each_choice_list_has_one_source():
    from typing import get_args

    from core.config import (
        ELEVATION_MODELS,
        FRONTIER_METHODS,
        ODOMETRY_NOISES,
        QP_SOLVERS,
        RAYCAST_BACKENDS,
        SMOOTHINGS,
        QpSolver,
        RaycastBackend,
    )
    from core.perception.frontier import METHODS
    from core.types import TILT_MODES, TiltMode

    assert get_args(QpSolver) == QP_SOLVERS and QP_SOLVERS[0] == "hpipm"
    assert TILT_MODES == get_args(TiltMode) == ("triangle", "hold")
    for path, choices in (
        ("mpc.qp_solver", QP_SOLVERS),
        ("pantilt.mode", TILT_MODES),
        ("frontier.method", FRONTIER_METHODS),
        ("frontier.smoothing", SMOOTHINGS),
        ("sync.elevation_model", ELEVATION_MODELS),
        ("odometry.noise", ODOMETRY_NOISES),
        ("raycast.backend", RAYCAST_BACKENDS),
    ):
        assert Config.describe(path)["choices"] is choices, path
    assert METHODS is FRONTIER_METHODS
    with pytest.raises(ConfigError, match=r"mpc.qp_solver"):
        Config().set("mpc.qp_solver", "cplex")
    assert get_args(RaycastBackend) == RAYCAST_BACKENDS == ("pybullet", "embree")
    assert Config().raycast.backend == "embree"  # the faster; pybullet stays the reference
    with pytest.raises(ConfigError, match=r"raycast.backend"):
        Config().set("raycast.backend", "optix")


def test_frontier_detection_fields_round_trip_through_a_config_file(tmp_path):
    config = Config()
    values = {
        "method": "relative",
        "min_range_m": 0.4,
        "cfar_floor": 20,
        "cfar_background": True,
        "skip_zero_px": True,
        "relative_factor": 1.7,
        "relative_k": 0.5,
        "background_percentile": 30.0,
        "background_rings_px": 3,
        "min_run_px": 4,
        "consistency_beams": 2,
        "consistency_min": 3,
        "consistency_m": 0.25,
    }
    for key, value in values.items():
        setattr(config.frontier, key, value)
    path = tmp_path / "c.toml"
    save_config(config, path)
    back = load_config(path)
    assert {key: getattr(back.frontier, key) for key in values} == values
    path.write_text("[frontier]\nconsistency_beams = 1\nconsistency_min = 3\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"frontier\.consistency_min"):
        load_config(path)
    path.write_text("[frontier]\nmin_run_px = 0\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"frontier\.min_run_px"):
        load_config(path)
