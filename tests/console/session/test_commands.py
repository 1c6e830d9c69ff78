"""The session's commands without a browser: roles, checks at once in the caller's thread, and
what the loop applies from the queue (on a fresh session each, driven without its thread)."""

import math

import numpy as np
import pytest

from console.access import AccessError
from core.config import Config, ConfigError, load_config


def test_an_observer_cannot_change_anything(session):
    c = session.commands
    before = session.config.frontier.threshold
    for call in (
        lambda: c.set_param("frontier.threshold", 200, role="observer"),
        lambda: c.emergency_stop(True, role="observer"),
        lambda: c.set_speed(1.0, role="observer"),
        lambda: c.set_waypoints([[0.0, 0.0, -2.0]], role="observer"),
        lambda: c.reset(role="observer"),
    ):
        with pytest.raises(AccessError, match="pilot"):
            call()
    assert session.config.frontier.threshold == before
    with pytest.raises(ValueError, match="role"):
        c.set_param("frontier.threshold", 200, role="admin")


def test_a_parameter_applies_on_the_next_step(session):
    session.commands.set_param("frontier.threshold", 231, role="pilot")
    assert session.config.frontier.threshold == 231
    assert session.autonomy.config.frontier.threshold != 231  # not yet: queued for the loop
    session.apply_commands()
    session.tick()
    assert session.autonomy.config.frontier.threshold == 231
    assert session.autonomy.perception.extractor.config.threshold == 231


def test_bad_values_are_refused_by_name_and_nothing_changes(session):
    c = session.commands
    version = session.config_version
    with pytest.raises(ConfigError, match=r"frontier\.threshold"):
        c.set_param("frontier.threshold", 300, role="pilot")
    with pytest.raises(ConfigError, match=r"pantilt\.sweep_min_deg"):
        c.set_param("pantilt.sweep_min_deg", 10.0, role="pilot")  # above sweep_max_deg
    with pytest.raises(ConfigError, match="nosuch"):
        c.set_param("planner.nosuch", 1.0, role="pilot")
    with pytest.raises(ConfigError, match="index"):
        c.set_param("mpc.q_diag[12]", 1.0, role="pilot")
    with pytest.raises(ConfigError, match="finite"):
        c.set_param("planner.max_vel_m_s", math.nan, role="pilot")
    assert session.config_version == version


def test_an_element_of_a_list_field_and_the_odometry_reach_the_vehicle(session):
    session.commands.set_param("mpc.q_diag[5]", 111.0, role="pilot")
    session.commands.set_param("odometry.sigma_m", 0.25, role="pilot")
    session.apply_commands()
    session.tick()
    assert session.autonomy.config.mpc.q_diag[5] == 111.0
    assert session.autonomy.config.mpc.q_diag[0] == Config().mpc.q_diag[0]
    assert session.vehicle.odometry.config.sigma_m == 0.25


def test_save_config_writes_toml_that_loads_back_equal(session, tmp_path):
    session.commands.set_param("planner.inflation_m", 0.75, role="pilot")
    path = session.commands.save_config(tmp_path / "tuned.toml", role="pilot")
    assert load_config(path) == session.config
    with pytest.raises(ValueError, match=r"\.toml"):
        session.commands.save_config(tmp_path / "tuned.txt", role="pilot")


def test_mission_edits_are_checked_and_applied(session):
    c = session.commands
    with pytest.raises(ValueError, match="outside the water"):
        c.add_waypoint([0.0, 0.0, 3.0], role="pilot")
    with pytest.raises(ValueError, match="no waypoint 9"):
        c.move_waypoint(9, [0.0, 0.0, -2.0], role="pilot")
    n = len(session.waypoints_m)
    c.add_waypoint([1.0, 2.0, -3.0], role="pilot")
    c.move_waypoint(n, [2.0, 2.0, -3.0], role="pilot")
    session.apply_commands()
    assert len(session.autonomy.mission.waypoints_m) == n + 1
    np.testing.assert_allclose(session.autonomy.mission.waypoints_m[-1], [2.0, 2.0, -3.0])


def test_emergency_stop_reaches_the_autonomy_before_the_next_step(session):
    session.commands.emergency_stop(True, role="pilot")
    session.apply_commands()
    assert session.autonomy.emergency_stop
    alerts, _ = session.alerts_since(0)
    assert any(a.title == "Emergency stop" for a in alerts)
    session.commands.emergency_stop(False, role="pilot")
    session.apply_commands()
    assert not session.autonomy.emergency_stop


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        ("frontier.threshold", True, "frontier.threshold: expected an integer, got True"),
        ("frontier.threshold", "200", "frontier.threshold: expected an integer, got '200'"),
        ("frontier.threshold", 200.0, "frontier.threshold: expected an integer, got 200.0"),
        ("frontier.threshold", None, "frontier.threshold: expected an integer, got None"),
        ("mapping.depth_filter", 1, "mapping.depth_filter: expected true or false, got 1"),
        ("mapping.depth_filter", "true", "mapping.depth_filter: expected true or false"),
        ("planner.inflation_m", "0.5", "planner.inflation_m: expected a finite number, got '0.5'"),
        ("planner.inflation_m", False, "planner.inflation_m: expected a finite number, got False"),
        ("planner.inflation_m", math.inf, "planner.inflation_m: expected a finite number, got inf"),
        ("planner.inflation_m", [0.5], "planner.inflation_m: expected a finite number"),
        ("frontier.method", 1, "frontier.method: expected a string, got 1"),
        ("frontier.method", "bogus", "frontier.method: must be one of"),
        ("mpc.q_diag[0]", True, r"mpc.q_diag\[0\]: expected a finite number, got True"),
        ("mpc.q_diag[0]", "1", r"mpc.q_diag\[0\]: expected a finite number"),
        ("mpc.q_diag", [1.0, "2", 3.0, 4.0, 5.0, 6.0], "mpc.q_diag: expected a list of finite numbers"),
    ],
)
def test_a_parameter_must_have_the_fields_type_before_anything_converts_it(session, path, value, expected):
    before = session.config.to_dict()
    with pytest.raises(ConfigError, match=expected):
        session.commands.set_param(path, value, role="pilot")
    assert session.config.to_dict() == before and session.config_version == 0


def test_well_typed_parameters_are_taken_as_their_fields_type(session):
    c = session.commands
    c.set_param("frontier.threshold", np.int64(190), role="pilot")
    c.set_param("planner.inflation_m", 1, role="pilot")  # an integer is a number
    c.set_param("mapping.depth_filter", np.bool_(False), role="pilot")
    c.set_param("mpc.q_diag[1]", np.float32(12.5), role="pilot")
    cfg = session.config
    assert type(cfg.frontier.threshold) is int and cfg.frontier.threshold == 190
    assert type(cfg.planner.inflation_m) is float and cfg.planner.inflation_m == 1.0
    assert cfg.mapping.depth_filter is False and cfg.mpc.q_diag[1] == 12.5


def test_the_other_commands_refuse_mistyped_values_by_name(session):
    c = session.commands
    for call, expected in (
        (lambda: c.emergency_stop("yes", role="pilot"), "emergency stop: engaged must be true or false"),
        (lambda: c.emergency_stop(1, role="pilot"), "emergency stop"),
        (lambda: c.set_speed("2", role="pilot"), "speed"),
        (lambda: c.set_speed(True, role="pilot"), "speed"),
        (lambda: c.set_hold_heading("90", role="pilot"), "heading"),
        (lambda: c.set_hold_heading(True, role="pilot"), "heading"),
        (lambda: c.set_hold_heading(math.nan, role="pilot"), "heading"),
        (lambda: c.add_waypoint(["1", 2.0, -3.0], role="pilot"), "mission: each point must be 3 numbers"),
        (lambda: c.add_waypoint([True, 2.0, -3.0], role="pilot"), "mission: each point must be 3 numbers"),
        (lambda: c.add_waypoint([1.0, 2.0], role="pilot"), "mission: each point must be 3 numbers"),
        (lambda: c.set_waypoints("0,0,-2", role="pilot"), "mission: expected a list of"),
        (lambda: c.set_waypoints(np.array([["a", "b", "c"]]), role="pilot"), "mission: points must be numbers"),
        (lambda: c.set_waypoints([[0.0, 0.0, math.nan]], role="pilot"), "mission: waypoints must be finite"),
        (
            lambda: c.move_waypoint("0", [0.0, 0.0, -2.0], role="pilot"),
            "mission: a waypoint's index must be an integer",
        ),
        (lambda: c.move_waypoint(True, [0.0, 0.0, -2.0], role="pilot"), "mission: a waypoint's index"),
        (lambda: c.switch_scenario(3, role="pilot"), "scenario: expected a scenario name or file"),
        (lambda: c.switch_scenario("  ", role="pilot"), "scenario: expected a scenario name or file"),
        (lambda: c.set_config({"frontier": {}}, role="pilot"), "config: expected a Config, got dict"),
    ):
        with pytest.raises(ValueError, match=expected):
            call()
    assert session._commands.empty()
