"""The Autonomy: bad messages counted and skipped, failsafes that trip and clear, tilt commands."""

import math

import numpy as np
import pytest

from core.autonomy import Autonomy, step_closed_loop
from core.types import ConfigChange, Mission, Odometry, SonarFrame, TiltAngle
from core.vehicle import Vehicle
from sim.scenario import load_scenario
from sim.simulator import Simulator

SMALL = {"sonar": {"n_beams": 128, "n_bins": 256, "fan_height_px": 256}, "raycast": {"elevation_rays": 4}}


def _setup(**overrides):
    scenario = load_scenario("pool")
    config = scenario.mission_config().updated({**SMALL, **overrides})
    return scenario, config


def _drive(sim, autonomy, seconds, *, keep=lambda m: True):
    outs = []
    end = sim.time_s + seconds
    while sim.time_s < end - 1e-9:
        for message in sim.step(0.05):
            if not keep(message):
                continue
            out = autonomy.step(message)
            outs.append(out)
            if out.tilt is not None:
                sim.command_tilt(out.tilt)
            if out.thrust is not None:
                sim.command_thrust(out.thrust)
    return outs


def _events(outs, kind):
    return [e for o in outs for e in o.events if e.kind == kind]


def test_bad_messages_are_counted_and_the_loop_goes_on():
    scenario, config = _setup()
    with Simulator(scenario, config=config) as sim:
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        outs = _drive(sim, autonomy, 1.0)
        good = [o for o in outs if o.thrust is not None]
        assert good and autonomy.rejected == 0
        # what views need comes with the step: the frontier of each frame, the guides of each plan
        assert len([o for o in outs if o.frontier is not None]) == autonomy.counts["sonar"] > 0
        planned = [o for o in outs if o.trajectory is not None]
        assert planned and all(isinstance(o.guides_m, tuple) for o in planned)
        assert all(o.guides_m is None for o in outs if o.trajectory is None)
        assert all(o.prediction is not None and o.prediction.shape[1] == 12 for o in good)
        # a source that bypassed the type checks: a NaN inside an odometry message
        odom = Odometry(
            sim.time_s + 0.01,
            *(lambda o: (o.pose, o.twist))([m for m in sim.step(0.05) if isinstance(m, Odometry)][-1]),
        )
        object.__setattr__(odom.pose, "position_m", np.array([np.nan, 0.0, -2.0]))
        out = autonomy.step(odom)
        assert autonomy.rejected == 1 and autonomy.gated == 0 and out.thrust is None
        assert any("nonfinite" in e.detail for e in _events([out], "rejected"))
        # a timestamp going backwards, and something that is no message at all
        back = autonomy.step(TiltAngle(0.001, 0.0))
        other = autonomy.step("not a message")
        assert autonomy.rejected == 3
        assert any("TiltAngle.t_s" in e.detail for e in _events([back], "rejected"))
        assert any("str" in e.detail for e in _events([other], "rejected"))
        later = _drive(sim, autonomy, 1.0)
        assert any(o.thrust is not None for o in later)
        assert all(np.all(np.isfinite(o.thrust.thrusts_n)) for o in later if o.thrust is not None)


def test_sonar_timeout_holds_and_clears():
    scenario, config = _setup(autonomy={"sonar_timeout_s": 1.0})
    with Simulator(scenario, config=config) as sim:
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        _drive(sim, autonomy, 3.0)
        outs = _drive(sim, autonomy, 3.0, keep=lambda m: not isinstance(m, SonarFrame))
        trips = [e for e in _events(outs, "sonar_timeout") if e.active]
        assert trips and "no sonar frame" in trips[0].detail
        x_at_trip = sim.truth().state[0]
        outs = _drive(sim, autonomy, 2.0, keep=lambda m: not isinstance(m, SonarFrame))
        assert abs(sim.truth().state[0] - x_at_trip) < 0.3  # holding, not cruising on
        outs = _drive(sim, autonomy, 1.0)
        assert [e for e in _events(outs, "sonar_timeout") if e.active is False]
        assert "sonar_timeout" not in autonomy.active


def test_odometry_timeout_goes_neutral_and_clears():
    scenario, config = _setup(autonomy={"odometry_timeout_s": 0.5})
    with Simulator(scenario, config=config) as sim:
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        _drive(sim, autonomy, 2.0)
        outs = _drive(sim, autonomy, 1.5, keep=lambda m: not isinstance(m, Odometry))
        assert [e for e in _events(outs, "odometry_timeout") if e.active]
        last = [o.thrust for o in outs if o.thrust is not None][-1]
        assert np.all(last.thrusts_n == 0.0) and np.all(last.u == 0.0)
        outs = _drive(sim, autonomy, 1.0)
        assert [e for e in _events(outs, "odometry_timeout") if e.active is False]
        assert any(np.any(o.thrust.thrusts_n != 0.0) for o in outs if o.thrust is not None)


def test_the_head_is_told_to_sweep_and_config_changes_apply_next_step():
    scenario, config = _setup()
    with Simulator(scenario, config=config) as sim:
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        outs = _drive(sim, autonomy, 0.2)
        tilts = [o.tilt for o in outs if o.tilt is not None]
        assert len(tilts) == 1 and math.isclose(tilts[0].min_rad, math.radians(-30.0))
        autonomy.set_config(config.set("pantilt.sweep_min_deg", -20.0).set("frontier.threshold", 150))
        assert autonomy.config.frontier.threshold == 180  # not yet
        outs = _drive(sim, autonomy, 0.2)
        tilts = [o.tilt for o in outs if o.tilt is not None]
        assert len(tilts) == 1 and math.isclose(tilts[0].min_rad, math.radians(-20.0))
        assert autonomy.perception.extractor.config.threshold == 150
        with pytest.raises(ValueError, match=r"frontier.threshold"):
            autonomy.set_config(config.set("frontier.threshold", 999))


def test_gated_odometry_keeps_control_alive_on_the_filters_prediction():
    from core.types import Pose

    scenario, config = _setup(estimator={"enabled": True}, autonomy={"odometry_timeout_s": 0.5})
    with Simulator(scenario, config=config) as sim:
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        _drive(sim, autonomy, 2.0)
        outs = []
        end = sim.time_s + 1.0
        while sim.time_s < end - 1e-9:  # one second of odometry jumping 5 m sideways
            for m in sim.step(0.05):
                if isinstance(m, Odometry):
                    m = Odometry(
                        m.t_s, Pose(m.pose.position_m + np.array([0.0, 5.0, 0.0]), m.pose.quaternion_wxyz), m.twist
                    )
                out = autonomy.step(m)
                outs.append(out)
                if out.thrust is not None:
                    sim.command_thrust(out.thrust)
        assert autonomy.gated >= 15 and autonomy.rejected == 0  # gated, not malformed
        assert all("position" in e.detail for e in _events(outs, "gated"))
        assert not _events(outs, "rejected")
        assert not _events(outs, "odometry_timeout")
        commands = [o.thrust for o in outs if o.thrust is not None]
        assert len(commands) >= 15 and all(np.all(np.isfinite(c.thrusts_n)) for c in commands)
        assert abs(autonomy.state[1] - sim.truth().state[1]) < 0.3  # the jump never reached the state


def test_a_frame_without_a_pose_is_dropped_with_its_reason_and_still_shows_its_frontier():
    scenario, config = _setup()
    with Simulator(scenario, config=config) as sim:
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        frames = [m for m in sim.step(0.5) if isinstance(m, SonarFrame)]
        out = autonomy.step(frames[-1])  # no odometry and no tilt yet
        dropped = _events([out], "dropped_frame")
        assert len(dropped) == 1 and "odometry" in dropped[0].detail
        assert out.frontier is not None and out.cloud_delta is None and out.map_removed == 0
        assert {"perception", "frontier", "projection"} <= set(out.timings_ms) and "map" not in out.timings_ms
        assert autonomy.rejected == 0


def test_the_mission_is_one_value_given_and_exposed():
    scenario, config = _setup()
    autonomy = Autonomy(config)
    assert autonomy.mission.waypoints_m is None and autonomy.mission.hold_m is None  # no mission
    mission = Mission(0.0, waypoints_m=scenario.waypoints_m)
    autonomy.set_mission(mission)
    assert autonomy.mission is mission
    autonomy.set_mission(Mission(1.0, waypoints_m=np.zeros((0, 3))))  # an empty list: no mission
    assert autonomy.mission.waypoints_m is None and autonomy.mission.hold_m is None and autonomy.mission.t_s == 1.0
    hold = Mission(2.0, hold_m=[1.0, 2.0, -3.0], hold_yaw_rad=0.5)
    autonomy.set_mission(hold)
    assert autonomy.mission is hold
    with pytest.raises(ValueError, match="mission"):
        autonomy.set_mission({"hold_m": [1.0, 2.0, -3.0]})
    assert autonomy.mission is hold


class _Tap(Vehicle):
    """The simulator, with every command it is given written to a shared log, and a ConfigChange
    and a Mission slipped into its stream after its first odometry (as a recording played with
    its controls gives them)."""

    def __init__(self, sim, log, controls):
        self.sim, self.log, self.controls = sim, log, list(controls)

    @property
    def time_s(self):
        return self.sim.time_s

    @property
    def sonar_spec(self):
        return self.sim.sonar_spec

    def step(self, dt_s):
        out = []
        for m in self.sim.step(dt_s):
            out.append(m)
            if isinstance(m, Odometry) and self.controls:
                out.extend(self.controls)
                self.controls = []
        return out

    def command_thrust(self, command):
        self.log.append(("thrust", command))
        self.sim.command_thrust(command)

    def command_tilt(self, command):
        self.log.append(("tilt", command))
        self.sim.command_tilt(command)


class _Recorder:
    def __init__(self, log):
        self.log = log

    def write(self, message):
        self.log.append(("message", message))

    def write_step(self, out):
        self.log.append(("out", out))


@pytest.mark.parametrize("with_on_control", [True, False])
def test_step_closed_loop_steps_in_order_and_commands_at_once(with_on_control):
    scenario, config = _setup()
    log = []
    change = ConfigChange(0.0, config.set("planner.inflation_m", 0.8))
    mission = Mission(0.0, hold_m=[0.0, 0.0, -3.0])
    with Simulator(scenario, config=config) as sim:
        vehicle = _Tap(sim, log, [change, mission])
        autonomy = Autonomy(config, mission=Mission(0.0, waypoints_m=scenario.waypoints_m))
        on_control = (lambda m: log.append(("control", m))) if with_on_control else None
        pairs = []
        for _ in range(10):  # 0.5 s
            pairs += step_closed_loop(vehicle, autonomy, 0.05, recorder=_Recorder(log), on_control=on_control)
    kinds = [k for k, _ in log]
    # Every message the Autonomy stepped on came back, in order, each with its own output.
    assert [m for m, _ in pairs] == [m for k, m in log if k == "message"]
    assert [o for _, o in pairs] == [o for k, o in log if k == "out"]
    assert {type(m) for m, _ in pairs} >= {SonarFrame, Odometry, TiltAngle}
    assert autonomy.rejected == 0 and autonomy.counts["odometry"] == sum(isinstance(m, Odometry) for m, _ in pairs)
    # The recorder saw each message just before its output.
    for i, k in enumerate(kinds):
        if k == "out":
            assert kinds[i - 1] in ("message",)
    # Each command went to the vehicle at once: right after the output that carried it.
    commands = [(i, k, c) for i, (k, c) in enumerate(log) if k in ("thrust", "tilt")]
    assert any(k == "thrust" for _, k, _ in commands) and any(k == "tilt" for _, k, _ in commands)
    for i, kind, command in commands:
        j = i - 1
        while log[j][0] in ("thrust", "tilt"):
            j -= 1
        assert log[j][0] == "out" and getattr(log[j][1], kind) is command
    # The controls never reached the Autonomy or the recorder: given to on_control in their
    # place (after the first odometry), or dropped without one.
    recorded = [m for k, m in log if k == "message"]
    assert change not in recorded and mission not in recorded
    controls = [m for k, m in log if k == "control"]
    if with_on_control:
        first_odometry = next(i for i, (k, m) in enumerate(log) if k == "message" and isinstance(m, Odometry))
        assert controls == [change, mission]
        after = [k for k in kinds[first_odometry + 2 :] if k not in ("thrust", "tilt")]
        assert after[:2] == ["control", "control"]  # the odometry, its output and commands, then them
    else:
        assert controls == []
    assert autonomy.mission.waypoints_m is not None  # the slipped-in Mission did not change the Autonomy


def test_holding_station_the_planners_map_still_follows_the_cloud_and_progress_is_the_planners():
    scenario, config = _setup()
    with Simulator(scenario, config=config) as sim:
        hold = Mission(0.0, hold_m=scenario.start_m, hold_yaw_rad=0.0)
        autonomy = Autonomy(config, mission=hold)
        _drive(sim, autonomy, 3.0)
        assert autonomy.counts["sonar"] > 0 and len(autonomy.cloud()) > 0
        # nothing was planned, yet the planner's map holds the cloud (the console draws its inflation)
        assert autonomy.planner_output is None and autonomy.planner.occupancy.occupied_count > 0
        assert autonomy.mission_progress == 0  # no waypoints
        edited = Mission(sim.time_s, waypoints_m=scenario.waypoints_m, reached=2)
        autonomy.set_mission(edited)
        assert autonomy.mission_progress == 2  # the mission's until the planner takes it
        _drive(sim, autonomy, 0.2)
        assert autonomy.planner_output.status.waypoint_index == 2 == autonomy.mission_progress
