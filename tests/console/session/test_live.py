"""A session on a live vehicle, driven by the session's commands and ticks without the loop thread:
the real LiveVehicle (its engage, e-stop and watchdog rules) over stand-in links, for the rules;
and the real links against the emulated vehicle (in a thread here, on loopback sockets), for what
the vehicle does."""

import math

import pytest

from console.access import AccessError
from console.session import Session
from console.session.live import REAL_TIME, live_view
from core.types import VehicleEvent


@pytest.fixture
def live_session(pool_scenario, stand_in_live, tmp_path):
    vehicle = stand_in_live(pool_scenario.mission_config())
    s = Session(pool_scenario, speed=1.0, live_vehicle=vehicle, workspace=tmp_path / "ws")
    yield s
    s.close()


def _titles(session):
    alerts, _ = session.alerts_since(0)
    return [(a.level, a.title, a.body) for a in alerts]


def test_a_live_session_runs_only_in_real_time(pool_scenario, stand_in_live, live_session, tmp_path):
    c = live_session.commands
    assert c.live and live_session.live is live_session.vehicle
    for speed in (0.0, 2.0, 5.0, math.inf):
        with pytest.raises(ValueError, match=f"speed: {REAL_TIME}: only 1x"):
            c.set_speed(speed, role="pilot")
    c.set_speed(1.0, role="pilot")  # the one speed there is
    with pytest.raises(ValueError, match=f"step: not available: {REAL_TIME}"):
        c.step_once(role="pilot")
    with pytest.raises(ValueError, match=f"scenario: not available: {REAL_TIME}"):
        c.switch_scenario("pool", role="pilot")
    with pytest.raises(ValueError, match=f"speed: {REAL_TIME}: only 1x, got 0x"):
        Session(pool_scenario, speed=0.0, live_vehicle=stand_in_live(), workspace=tmp_path / "other")


def test_a_reset_keeps_the_vehicle_and_its_links_and_disengages(live_session):
    s = live_session
    v, link = s.vehicle, s.vehicle.mavlink
    v.mavlink.state["armed"] = True
    v.engage()
    autonomy = s.autonomy
    s.commands.reset(role="pilot")
    s.apply_commands()
    assert s.vehicle is v and s.live is v and not link.closed and not v.sonar.closed
    assert s.autonomy is not autonomy  # only the Autonomy is new
    assert not v.engaged and link.sticks[-1] is None  # neutral at once
    s.tick()  # the vehicle's own event comes out with its next step
    titles = _titles(s)
    assert ("info", "Reset", "pool: mission anew, autonomy off (engage it again), map cleared") in titles
    assert ("info", "Autonomy off", "autonomy off: the session was reset by the pilot") in titles


def test_close_closes_the_live_vehicle(pool_scenario, stand_in_live, tmp_path):
    v = stand_in_live()
    Session(pool_scenario, live_vehicle=v, workspace=tmp_path / "ws").close()
    assert v.mavlink.closed and v.sonar.closed and v.mavlink.sticks[-1] is None


def test_arming_and_the_mode_are_queued_for_the_loop(live_session):
    s, link = live_session, live_session.vehicle.mavlink
    s.commands.arm(True, role="pilot")
    s.commands.set_vehicle_mode("STABILIZE", role="pilot")
    assert link.commands == []  # nothing before the loop applies them
    s.apply_commands()
    assert link.commands == [("arm", True), ("mode", "STABILIZE")]
    assert ("info", "Arming", "asked the vehicle to arm") in _titles(s)
    assert ("info", "Vehicle mode", "asked the vehicle for STABILIZE") in _titles(s)
    for bad in ("stabilize", "FLY", "", 19, None, True):
        with pytest.raises(ValueError, match="vehicle mode: must be one of STABILIZE, ACRO, ALT_HOLD"):
            s.commands.set_vehicle_mode(bad, role="pilot")
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="arm: armed must be true or false"):
            s.commands.arm(bad, role="pilot")
    s.apply_commands()
    assert link.commands == [("arm", True), ("mode", "STABILIZE")]


def test_disarm_disengage_and_the_estop_act_at_once_without_the_loop(live_session):
    s, v = live_session, live_session.vehicle
    link = v.mavlink
    link.state["armed"] = True
    v.engage()
    s.commands.disengage(role="pilot")
    assert not v.engaged and link.sticks[-1] is None  # before any apply_commands or tick
    v.engage()
    s.commands.arm(False, role="pilot")
    assert not v.engaged and link.commands[-1] == ("arm", False)
    link.state["armed"] = True
    v.engage()
    n = len(link.commands)
    s.commands.emergency_stop(True, role="pilot")
    assert not v.engaged and link.sticks[-1] is None and len(link.commands) == n  # neutral now, disarm later
    s.apply_commands()
    assert s.autonomy.emergency_stop
    deadline = v.time_s + 5.0
    while ("arm", False) not in link.commands[n:] and v.time_s < deadline:
        s.tick()  # the vehicle's watchdog disarms estop_disarm_after_s later
    assert link.commands[n:].count(("arm", False)) == 1
    titles = _titles(s)
    assert ("error", "Emergency stop", "neutral sticks, autonomy off") in titles
    assert ("error", "Autonomy off", "e-stop") in titles


def test_engaging_is_refused_with_every_reason_and_while_the_estop_holds(live_session):
    s, v = live_session, live_session.vehicle
    link = v.mavlink
    link.state.update(armed=False, mode="POSHOLD", position_ok=False, position_estimate=False)
    v.sonar.pinging = False
    s.commands.engage(role="pilot")
    s.apply_commands()
    assert not v.engaged
    (refusal,) = [a for a in _titles(s) if a[1] == "Engage refused"]
    assert refusal[0] == "warning"
    for reason in ("the vehicle is disarmed", "the vehicle is in POSHOLD", "no position estimate", "no sonar pings"):
        assert reason in refusal[2]
    snap_live = live_view(v, now_s=v.time_s)
    assert len(snap_live["blockers"]) == 4 and not snap_live["engaged"]
    link.state.update(armed=True, mode="MANUAL", position_ok=True, position_estimate=True)
    v.sonar.pinging = True
    s.commands.emergency_stop(True, role="pilot")
    s.commands.engage(role="pilot")
    s.apply_commands()
    assert not v.engaged
    assert ("warning", "Engage refused", "the emergency stop is engaged: release it first") in _titles(s)
    s.commands.emergency_stop(False, role="pilot")
    s.commands.engage(role="pilot")
    s.apply_commands()
    assert ("info", "Stop released", "autonomy stays off: engage it again") in _titles(s)
    assert v.engaged and live_view(v)["blockers"] == []
    s.tick()
    assert ("info", "Autonomy engaged", "engaged by the pilot") in _titles(s)


def test_an_observer_can_do_none_of_the_pilot_actions(live_session):
    s, link = live_session, live_session.vehicle.mavlink
    link.state["armed"] = True
    s.vehicle.engage()
    c = s.commands
    for act in (
        lambda: c.arm(True, role="observer"),
        lambda: c.arm(False, role="observer"),
        lambda: c.set_vehicle_mode("MANUAL", role="observer"),
        lambda: c.engage(role="observer"),
        lambda: c.disengage(role="observer"),
        lambda: c.emergency_stop(True, role="observer"),
    ):
        with pytest.raises(AccessError, match="needs the pilot role"):
            act()
    assert s._commands.empty() and link.commands == [] and s.vehicle.engaged
    with pytest.raises(ValueError, match="role: must be one of"):
        c.engage(role="admin")


def test_the_pilot_actions_need_a_live_vehicle(session):
    c = session.commands
    assert not c.live and session.live is None
    for act, what in (
        (lambda: c.arm(True, role="pilot"), "arm"),
        (lambda: c.arm(False, role="pilot"), "arm"),
        (lambda: c.set_vehicle_mode("MANUAL", role="pilot"), "vehicle mode"),
        (lambda: c.engage(role="pilot"), "engage"),
        (lambda: c.disengage(role="pilot"), "disengage"),
    ):
        with pytest.raises(ValueError, match=f"{what}: only on a live vehicle"):
            act()
    assert session._commands.empty()


def test_the_vehicles_events_become_alerts(live_session):
    s, link = live_session, live_session.vehicle.mavlink
    t = s.vehicle.time_s
    link.events += [
        VehicleEvent(t + 0.01, "statustext", "CRITICAL: Leak Detected"),
        VehicleEvent(t + 0.02, "statustext", "WARNING: PreArm: Compass not calibrated"),
        VehicleEvent(t + 0.03, "statustext", "INFO: ArduSub V4.1.0"),
        VehicleEvent(t + 0.04, "link", "vehicle heartbeat lost (no HEARTBEAT for 2.1 s)"),
        VehicleEvent(t + 0.05, "refused", "the vehicle refused MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_DENIED"),
        VehicleEvent(t + 0.06, "bad_input", "non_finite: ATTITUDE.roll is nan: message dropped"),
        VehicleEvent(t + 0.07, "no_position", "no LOCAL_POSITION_NED for 3.0 s while ATTITUDE arrives"),
        VehicleEvent(t + 0.08, "sonar", "connected to 192.168.2.10:52100"),
    ]
    for _ in range(5):  # each comes out with the step its time falls in
        s.tick()
    titles = _titles(s)
    for expected in (
        ("error", "Vehicle CRITICAL", "Leak Detected"),
        ("warning", "Vehicle WARNING", "PreArm: Compass not calibrated"),
        ("info", "Vehicle INFO", "ArduSub V4.1.0"),
        ("error", "Vehicle link", "vehicle heartbeat lost (no HEARTBEAT for 2.1 s)"),
        ("warning", "Vehicle refused", "the vehicle refused MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_DENIED"),
        ("warning", "Bad input", "non_finite: ATTITUDE.roll is nan: message dropped"),
        ("warning", "No position estimate", "no LOCAL_POSITION_NED for 3.0 s while ATTITUDE arrives"),
        ("info", "Sonar", "connected to 192.168.2.10:52100"),
    ):
        assert expected in titles


def test_the_snapshot_carries_the_links_status(live_session):
    s = live_session
    s.tick()
    s.publish()
    live = s.snapshot.live
    assert live["engaged"] is False and live["reason"] == "not engaged"
    assert live["blockers"] == ["the vehicle is disarmed"]
    assert live["link"]["mode"] == "MANUAL" and live["link"]["depth_m"] == 1.25 and live["link"]["drops"] == 2
    assert live["sonar"]["part_number"] == 1032 and live["sonar"]["bad"] == {"wrong_id": 3}
    assert 0.0 <= live["sonar_age_s"] < 5.0
    s.vehicle.mavlink.state["armed"] = True
    s.vehicle.engage()
    s.tick()
    s.publish()
    assert s.snapshot.live["engaged"] is True and s.snapshot.live["blockers"] == []


def test_a_status_that_cannot_be_read_is_shown_and_the_loop_goes_on(live_session):
    s = live_session
    link = s.vehicle.mavlink
    del link.state["position_ok"]  # a link whose status lacks a field the engage check reads
    s.tick()
    s.publish()
    assert s.snapshot.live["blockers"][0].startswith("cannot tell (AttributeError")

    def broken():
        raise RuntimeError("link gone")

    link.status = broken
    s.publish()
    assert s.snapshot.live == {"error": "status: RuntimeError: link gone"}


def test_the_autonomy_stops_even_when_the_vehicle_cannot_be_told(live_session):
    s = live_session

    def broken():
        raise RuntimeError("MavlinkLink: closed")

    s.vehicle.estop = broken
    with pytest.raises(RuntimeError, match="closed"):
        s.commands.emergency_stop(True, role="pilot")
    s.apply_commands()
    assert s.autonomy.emergency_stop


def test_engaging_narrows_the_nmpc_bounds_to_what_the_sticks_can_ask(live_session):
    s, v = live_session, live_session.vehicle
    v.mavlink.state.update(armed=True, pilot_gain=0.3)
    wide = s.autonomy.config.mpc
    s.commands.engage(role="pilot")
    s.apply_commands()
    reach = v.force_limits()
    s.tick()  # the Autonomy takes a new config at its next step
    mpc = s.autonomy.config.mpc
    assert v.engaged
    assert mpc.u_max == [min(a, float(b)) for a, b in zip(wide.u_max, reach, strict=True)]
    assert mpc.u_min == [max(a, -float(b)) for a, b in zip(wide.u_min, reach, strict=True)]
    assert mpc.u_max != wide.u_max and s.config.mpc == mpc  # what the UIs show is what is in force
    assert ("info", "NMPC bounds", "force bounds narrowed to the sticks' reach at pilot gain 0.30") in _titles(s)


def test_a_live_recording_keeps_the_raw_streams_beside_it(live_session):
    s, v = live_session, live_session.vehicle
    path = s.commands.start_recording("recordings/dive.mcap", role="pilot")
    s.apply_commands()
    base = str(path).removesuffix(".mcap")
    assert v.mavlink.tlog == base + ".tlog" and v.sonar.raw is not None
    assert (path.parent / "dive.oculus").exists()
    assert ("info", "Raw streams", "recording dive.oculus, dive.tlog beside the MCAP") in _titles(s)
    s.tick()
    s.commands.stop_recording(role="pilot")
    s.apply_commands()
    assert v.mavlink.tlog is None and v.sonar.raw is None and path.exists()


def test_a_failing_step_disengages_the_live_vehicle_and_the_loop_goes_on(live_session):
    s, v = live_session, live_session.vehicle
    link = v.mavlink
    link.state["armed"] = True
    v.engage()

    def broken():
        raise RuntimeError("bad message")

    link.poll = broken
    assert not s._guarded_tick()
    assert not v.engaged and link.sticks[-1] is None and s.speed == 1.0
    for _ in range(5):
        s._guarded_tick()
    assert s.speed == 1.0  # not paused: a live vehicle runs in real time
    titles = _titles(s)
    assert ("error", "Step failed", "RuntimeError: bad message") in titles
    assert any(t[1] == "Loop failing" for t in titles)


# -- against the emulated vehicle: the real links over loopback ---------------------------------------


@pytest.fixture
def emulated(pool_scenario):
    """The emulator (simulator, emulated ArduSub and Oculus) in a thread of this process, sending
    MAVLink to a free loopback port: yields (emulator, that port); stopped after."""
    import threading

    from console.live_bench import free_udp_port
    from sim.emulator.emulator import Emulator

    port = free_udp_port()
    emu = Emulator(pool_scenario, mavlink_url=f"udpout:127.0.0.1:{port}", oculus_port=0, status_port=None)
    thread = threading.Thread(target=emu.run, name="emulator", daemon=True)
    thread.start()
    yield emu, port
    emu.stop.set()
    thread.join(timeout=20.0)
    emu.close()
    assert not thread.is_alive()


def test_arming_a_reset_and_the_estop_on_the_emulated_vehicle(pool_scenario, emulated, tmp_path):
    from console.browser import wait_until
    from core.io.live import open_live_vehicle

    emu, port = emulated
    host, oport = emu.oculus_address
    vehicle = open_live_vehicle(
        f"mavlink:udpin:127.0.0.1:{port}", f"oculus:{host}:{oport}", pool_scenario.mission_config()
    )
    s = Session(pool_scenario, live_vehicle=vehicle, workspace=tmp_path / "ws")
    try:

        def ticking(predicate):
            def go():
                s.apply_commands()
                s.tick()
                return predicate()

            return go

        wait_until(ticking(lambda: vehicle.mavlink.status().connected), 30.0, "the vehicle's heartbeat")
        link_thread = vehicle.mavlink._thread
        s.commands.arm(True, role="pilot")
        wait_until(ticking(lambda: emu.ardusub.armed), 20.0, "the emulated vehicle armed")
        wait_until(ticking(lambda: ("info", "Vehicle INFO", "Arming motors") in _titles(s)), 10.0, "its STATUSTEXT")
        autonomy = s.autonomy
        s.commands.reset(role="pilot")
        s.apply_commands()
        assert s.autonomy is not autonomy and s.vehicle is vehicle and vehicle.mavlink._thread is link_thread
        for _ in range(20):  # the link goes on: heartbeats keep coming, the vehicle stays armed
            s.tick()
        status = vehicle.mavlink.status()
        assert status.connected and status.heartbeat_age_s < 2.0 and emu.ardusub.armed
        s.commands.emergency_stop(True, role="pilot")
        wait_until(ticking(lambda: not emu.ardusub.armed), 20.0, "the e-stop's disarm on the vehicle")
        wait_until(ticking(lambda: ("info", "Vehicle INFO", "Disarming motors") in _titles(s)), 10.0, "its STATUSTEXT")
    finally:
        s.close()
    assert not vehicle.mavlink._thread.is_alive()  # the session closed the vehicle and its links
