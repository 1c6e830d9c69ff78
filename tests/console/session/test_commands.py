"""The session's commands without a browser: roles, checks at once in the caller's thread, and
what the loop applies from the queue (on a fresh session each, driven without its thread)."""

import math

import numpy as np
import pytest

from console.access import AccessError
from core.config import Config, ConfigError, load_config
from core.io.reader import read_recording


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


def _tick_until(session, done, what, max_ticks=2000):
    for _ in range(max_ticks):
        session.tick()
        if done():
            return
    raise AssertionError(f"not within {max_ticks} ticks: {what}")


def test_adding_or_moving_a_waypoint_keeps_the_missions_progress(session, tmp_path):
    c = session.commands
    start = np.array(session.scenario.start_m, dtype=float)
    near, far = start + np.array([1.5, 0.0, 0.0]), start + np.array([6.0, 0.0, 0.0])
    c.set_waypoints([near, far], role="pilot")  # a new mission, from its first waypoint
    session.apply_commands()
    a = session.autonomy

    def position():
        return session.vehicle.truth().state[0:3]

    # waypoint 0 reached, and the vehicle well on its way to 1 (out of waypoint 0's tolerance)
    _tick_until(session, lambda: a.mission_progress == 1 and np.linalg.norm(position() - near) > 1.0, "on leg 1")
    c.add_waypoint(far + np.array([0.0, 2.0, 0.0]), role="pilot")
    session.apply_commands()
    session.tick()
    assert a.mission_progress == 1 and len(a.mission.waypoints_m) == 3  # 0 stays reached, 1 stays the target
    moved = far + np.array([0.0, 1.0, -0.5])
    c.move_waypoint(1, moved, role="pilot")  # the target itself: still the target, at its new place
    session.apply_commands()
    session.tick()
    assert a.mission_progress == 1 and a.planner_output.status.waypoint_index == 1
    np.testing.assert_allclose(a.mission.waypoints_m[1], moved)
    c.move_waypoint(0, start + np.array([0.0, 1.0, 0.0]), role="pilot")  # a reached one: stays reached
    session.apply_commands()
    session.tick()
    assert a.mission_progress == 1
    session.publish()
    assert session.snapshot.waypoint_index == 1  # the scene draws waypoint 0 as reached
    # a recording started now begins with the mission and its progress (a replay flies on from there)
    c.start_recording(tmp_path / "mid.mcap", role="pilot")
    session.apply_commands()
    session.tick()
    c.stop_recording(role="pilot")
    session.apply_commands()
    recorded = [r.value for r in read_recording(tmp_path / "mid.mcap") if r.topic == "/mission"]
    assert [m.reached for m in recorded] == [1]
    c.set_waypoints(session.waypoints_m, role="pilot")  # the same list as a new mission: from the first
    session.apply_commands()
    session.tick()
    assert a.mission_progress == 0
