"""The session's commands without a browser: roles, checks at once in the caller's thread, and
what the loop applies from the queue (on a fresh session each, driven without its thread)."""

import math
import os
from pathlib import Path

import numpy as np
import pytest

import sim.scenario
from console.access import AccessError
from console.session import Session
from console.session.recording import recording_file
from console.workspace import (
    WorkspaceError,
    WorkspaceFileExists,
    _shown,  # how a long name is shown in a message (cut, its length said)
)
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


@pytest.fixture
def in_workspace(pool_scenario, tmp_path):
    """A fresh pool session whose workspace is ``tmp/ws``, beside ``tmp/outside`` (a file there)."""
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "kept.toml").write_text("kept = true\n")
    s = Session(pool_scenario, speed=0.0, workspace=tmp_path / "ws")
    yield s
    s.close()


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_save_config_writes_toml_that_loads_back_equal(in_workspace, tmp_path):
    s = in_workspace
    s.commands.set_param("planner.inflation_m", 0.75, role="pilot")
    path = s.commands.save_config("configs/tuned.toml", role="pilot")
    assert path == tmp_path / "ws" / "configs" / "tuned.toml"
    assert load_config(path) == s.config
    with pytest.raises(ValueError, match=r"\.toml"):
        s.commands.save_config("tuned.txt", role="pilot")
    with pytest.raises(AccessError):
        s.commands.save_config("other.toml", role="observer")
    assert _files(tmp_path / "ws") == ["configs/tuned.toml"]


def test_save_config_outside_the_workspace_is_refused(in_workspace, tmp_path):
    s = in_workspace
    os.makedirs(tmp_path / "ws")
    os.symlink(tmp_path / "outside", tmp_path / "ws" / "link")
    for name, words in (
        ("../outside/kept.toml", "outside the workspace"),
        ("../../../../../../tmp/x.toml", "outside the workspace"),
        ("link/kept.toml", "outside the workspace"),
        ("link/new.toml", "outside the workspace"),
        (str(tmp_path / "outside" / "kept.toml"), "absolute path"),
        ("~/x.toml", "not expanded"),
    ):
        with pytest.raises(WorkspaceError, match=words) as err:
            s.commands.save_config(name, role="pilot", overwrite=True)  # even confirmed
        assert _shown(name) in str(err.value) and str(tmp_path / "ws") in str(err.value)
    assert (tmp_path / "outside" / "kept.toml").read_text() == "kept = true\n"
    assert _files(tmp_path / "outside") == ["kept.toml"] and _files(tmp_path / "ws") == []


def test_save_config_replaces_a_file_only_when_confirmed(in_workspace, tmp_path):
    s = in_workspace
    (tmp_path / "ws" / "configs").mkdir(parents=True)
    existing = tmp_path / "ws" / "configs" / "mine.toml"
    existing.write_text("[frontier]\nthreshold = 99\n")
    with pytest.raises(WorkspaceFileExists, match=r"'configs/mine\.toml' exists already"):
        s.commands.save_config("configs/mine.toml", role="pilot")
    assert existing.read_text() == "[frontier]\nthreshold = 99\n"
    assert s.commands.save_config("configs/mine.toml", role="pilot", overwrite=True) == existing
    assert load_config(existing) == s.config


def test_a_recording_goes_in_the_workspace(in_workspace, tmp_path):
    s = in_workspace
    absolute = tmp_path / "outside" / "rec.mcap"
    with pytest.raises(WorkspaceError, match="absolute path") as err:
        s.commands.start_recording(absolute, role="pilot")
    assert _shown(str(absolute)) in str(err.value) and str(tmp_path / "ws") in str(err.value)
    with pytest.raises(WorkspaceError, match="outside the workspace"):
        s.commands.start_recording("../outside/rec.mcap", role="pilot")
    s.apply_commands()
    assert not absolute.exists() and s.recorder is None
    path = s.commands.start_recording(role="pilot")  # the default name
    assert path.parent == tmp_path / "ws" / "recordings" and path.name.startswith("pool-") and path.suffix == ".mcap"
    s.apply_commands()
    assert s.recorder is not None
    s.commands.stop_recording(role="pilot")
    s.apply_commands()
    assert s.last_recording["complete"] and s.last_recording["path"] == str(path)
    with pytest.raises(WorkspaceFileExists, match="exists already"):
        s.commands.start_recording(s.workspace.relative(path), role="pilot")
    assert s.commands.start_recording(s.workspace.relative(path), role="pilot", overwrite=True) == path
    s.apply_commands()
    assert s.recorder is not None
    assert _files(tmp_path / "outside") == ["kept.toml"]


def test_two_default_recording_names_in_one_second_do_not_collide(in_workspace):
    s = in_workspace
    first = recording_file(None, "pool", workspace=s.workspace)
    second = recording_file(None, "pool", workspace=s.workspace)
    assert first != second and first.parent == second.parent == s.workspace.root / "recordings"


def test_a_scenario_file_must_be_in_the_workspace(in_workspace, tmp_path):
    s = in_workspace
    shipped = Path(sim.scenario.__file__).parent / "scenarios" / "pool.toml"
    mine = shipped.read_text().replace('name = "pool"', 'name = "mine"', 1)
    (tmp_path / "outside" / "mine.toml").write_text(mine)
    (tmp_path / "ws" / "scenarios").mkdir(parents=True)
    (tmp_path / "ws" / "scenarios" / "mine.toml").write_text(mine)

    def refusal(name):
        with pytest.raises(WorkspaceError) as err:
            s.commands.switch_scenario(name, role="pilot")
        return str(err.value).replace(repr(name), "NAME")

    # a file outside is refused in the same words whether it exists (and parses) or not
    assert refusal("/etc/passwd") == refusal("/etc/no-such-file")
    assert refusal("/etc/shadow") == refusal("/etc/no-such-file")
    assert "absolute path" in refusal("/etc/passwd")
    assert refusal("../outside/mine.toml") == refusal("../outside/none.toml")
    assert "outside the workspace" in refusal("../outside/mine.toml")
    assert refusal("../../../../../../etc/passwd") == refusal("../../../../../../etc/no-such-file")
    with pytest.raises(WorkspaceError, match=r"no file 'scenarios/none\.toml' in the workspace"):
        s.commands.switch_scenario("scenarios/none.toml", role="pilot")
    with pytest.raises(ValueError, match="unknown scenario 'nowhere'"):
        s.commands.switch_scenario("nowhere", role="pilot")
    s.apply_commands()
    assert s.scenario.name == "pool"  # nothing was queued
    s.commands.switch_scenario("scenarios/mine.toml", role="pilot")
    s.apply_commands()
    assert s.scenario.name == "mine"
    s.commands.switch_scenario("piers", role="pilot")  # a shipped one, by name
    s.apply_commands()
    assert s.scenario.name == "piers"


def test_the_operators_own_scenario_file_may_lie_outside(pool_scenario, tmp_path):
    shipped = Path(sim.scenario.__file__).parent / "scenarios" / "pool.toml"
    theirs = tmp_path / "theirs.toml"
    theirs.write_text(shipped.read_text().replace('name = "pool"', 'name = "theirs"', 1))
    s = Session(pool_scenario, speed=0.0, workspace=tmp_path / "ws", allowed_scenarios=(str(theirs),))
    try:
        s.commands.switch_scenario(str(theirs), role="pilot")
        s.apply_commands()
        assert s.scenario.name == "theirs"
    finally:
        s.close()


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


def test_the_fsync_setting_reaches_the_next_recording_and_the_one_in_progress(session, tmp_path):
    c = session.commands
    with pytest.raises(AccessError, match="pilot"):
        c.set_recording_fsync(True, role="observer")
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="record fsync"):
            c.set_recording_fsync(bad, role="pilot")
    assert c.recording_fsync is False
    c.start_recording("plain.mcap", role="pilot")
    session.apply_commands()
    assert session.recorder.fsync is False
    c.set_recording_fsync(True, role="pilot")  # while recording: the chunks from now on
    assert c.recording_fsync is True and session.recorder.fsync is True
    session.tick()
    c.stop_recording(role="pilot")
    session.apply_commands()
    assert session.last_recording["fsync"] is True and session.last_recording["complete"]
    c.start_recording("synced.mcap", role="pilot")
    session.apply_commands()
    assert session.recorder.fsync is True
    c.stop_recording(role="pilot")
    session.apply_commands()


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
    path = c.start_recording("mid.mcap", role="pilot")
    session.apply_commands()
    session.tick()
    c.stop_recording(role="pilot")
    session.apply_commands()
    recorded = [r.value for r in read_recording(path) if r.topic == "/mission"]
    assert [m.reached for m in recorded] == [1]
    c.set_waypoints(session.waypoints_m, role="pilot")  # the same list as a new mission: from the first
    session.apply_commands()
    session.tick()
    assert a.mission_progress == 0
