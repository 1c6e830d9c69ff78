"""The topside's MAVLink link (core.io.mavlink_link) against a pymavlink "vehicle" in the test,
over real UDP on loopback (port 0 on both ends)."""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from core.config import Config, LiveConfig
from core.geometry import quat_from_euler, quat_to_matrix
from core.io import mavlink_link
from core.io.ardusub import NEUTRAL, Sticks
from core.io.mavlink_link import MavlinkLink, _TcpClient, cam_tilt_to_deg, odometry_from_ned
from core.types import Odometry, TiltAngle, VehicleEvent

WAIT_S = 10.0


def live(**changes) -> LiveConfig:
    config = Config()
    for key, value in changes.items():
        config = config.set(f"live.{key}", value)
    return config.live


def wait_for(condition: Callable[[], object], *, timeout_s: float = WAIT_S, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Vehicle:
    """A pymavlink peer playing the vehicle: udpout to the link, MAVLink 2, ardupilotmega. It
    records every message it receives (with its arrival time.monotonic()) on its own thread."""

    def __init__(self, port: int, *, system_id: int = 1, component_id: int = 1) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=system_id, source_component=component_id
        )
        self.mav = mavlink2.MAVLink(self.conn, srcSystem=system_id, srcComponent=component_id)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.lock = threading.Lock()
        self.received: list[tuple[float, object]] = []
        self.heartbeat_hz = 0.0
        self.base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.custom_mode = 19
        self.ack_result: int | None = None  # answer each COMMAND_LONG with this result
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.heartbeat()  # the link learns our address from the first datagram
        self._thread.start()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(
            mavlink2.MAV_TYPE_SUBMARINE,
            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
            self.base_mode,
            self.custom_mode,
            mavlink2.MAV_STATE_STANDBY,
        )

    def _run(self) -> None:
        next_heartbeat = time.monotonic()
        while not self._stop.is_set():
            if self.heartbeat_hz > 0 and time.monotonic() >= next_heartbeat:
                self.heartbeat()
                next_heartbeat = time.monotonic() + 1.0 / self.heartbeat_hz
            readable, _, _ = select.select([self.conn.port], [], [], 0.01)
            if not readable:
                continue
            data = self.conn.recv()
            for msg in self.parser.parse_buffer(bytes(data)) or []:
                with self.lock:
                    self.received.append((time.monotonic(), msg))
                if msg.get_type() == "COMMAND_LONG" and self.ack_result is not None:
                    self.mav.command_ack_send(msg.command, self.ack_result, 0, 0, msg.get_srcSystem(), 0)

    def messages(self, kind: str, *, since: float = 0.0) -> list:
        with self.lock:
            return [m for t, m in self.received if t >= since and m.get_type() == kind]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.conn.close()


@pytest.fixture
def make_link():
    made: list[MavlinkLink] = []

    def make(config: LiveConfig | None = None, *, clock=time.monotonic, start: bool = True, **options) -> MavlinkLink:
        link = MavlinkLink("udpin:127.0.0.1:0", config=config or LiveConfig(), clock=clock, **options)
        made.append(link)
        if start:
            link.start()
        return link

    yield make
    for link in made:
        link.close()
        assert link._thread is None or not link._thread.is_alive()


@pytest.fixture
def make_vehicle():
    made: list[Vehicle] = []

    def make(link: MavlinkLink, **options) -> Vehicle:
        vehicle = Vehicle(link.address[1], **options)
        made.append(vehicle)
        return vehicle

    yield make
    for vehicle in made:
        vehicle.close()


class Collector:
    """Everything the link's poll() returned so far."""

    def __init__(self, link: MavlinkLink) -> None:
        self.link = link
        self.items: list = []

    def __call__(self, kind: type | None = None, event: str | None = None) -> list:
        self.items.extend(self.link.poll())
        out = [m for m in self.items if kind is None or isinstance(m, kind)]
        if event is not None:
            out = [m for m in out if isinstance(m, VehicleEvent) and m.kind == event]
        return out


# ---------------------------------------------------------------------------------------- rates


def test_heartbeat_and_neutral_manual_control_go_out_all_the_time_at_their_rates(make_link, make_vehicle):
    config = live(manual_control_hz=25.0, telemetry_hz=20.0)
    link = make_link(config)
    vehicle = make_vehicle(link)
    vehicle.heartbeat_hz = 2.0
    wait_for(lambda: vehicle.messages("MANUAL_CONTROL"), what="the first MANUAL_CONTROL")
    start = time.monotonic()
    time.sleep(3.0)
    window = time.monotonic() - start
    manual = vehicle.messages("MANUAL_CONTROL", since=start)
    heartbeats = vehicle.messages("HEARTBEAT", since=start)
    # counted over the window, with generous bounds (the machine is shared)
    assert 0.6 * 25.0 * window <= len(manual) <= 1.3 * 25.0 * window + 2
    assert 0.5 * window <= len(heartbeats) <= 1.0 * window + 2
    assert all((m.target, m.x, m.y, m.z, m.r) == (config.vehicle_system_id, 0, 0, 500, 0) for m in manual), (
        "neutral unless sticks are given (z = 500)"
    )
    hb = heartbeats[0]
    assert hb.type == mavlink2.MAV_TYPE_GCS and hb.get_srcSystem() == 255 and hb.get_srcComponent() == 190
    assert manual[0].get_srcSystem() == config.gcs_system_id  # ArduSub's SYSID_MYGCS rule
    # on the vehicle's first heartbeat the link asked for ATTITUDE and LOCAL_POSITION_NED at 20 Hz,
    # and the NAMED_VALUE_FLOATs (CamTilt) at the tilt setpoints' 10 Hz
    asks = [m for m in vehicle.messages("COMMAND_LONG") if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert sorted((int(m.param1), int(m.param2)) for m in asks) == [(30, 50_000), (32, 50_000), (251, 100_000)]
    assert all((m.target_system, m.target_component) == (1, 1) for m in asks)
    status = link.status()
    assert status.connected and status.mode == "MANUAL" and not status.armed
    assert 1.0 <= status.rates_hz["HEARTBEAT"] <= 3.0
    assert status.heartbeat_age_s is not None and status.heartbeat_age_s < 2.0
    sent = link.manual_control_sent()
    assert len(sent) >= len(manual) and all(s == NEUTRAL for _, s in sent)


class FrozenClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_sticks_go_out_at_once_when_they_change_not_at_the_next_tick():
    """With the link's clock frozen no timed MANUAL_CONTROL is ever due: the one that carries new
    sticks can only have been sent because they changed."""
    clock = FrozenClock()
    link = MavlinkLink("udpin:127.0.0.1:0", config=LiveConfig(), clock=clock)
    vehicle = None
    try:
        link.start()
        vehicle = Vehicle(link.address[1])
        wait_for(lambda: link.status().connected, what="the heartbeat")
        time.sleep(0.3)
        # the first one was due at the start: it went out if the vehicle had spoken by then
        n0 = len(vehicle.messages("MANUAL_CONTROL"))
        time.sleep(0.3)
        assert n0 <= 1 and len(vehicle.messages("MANUAL_CONTROL")) == n0  # frozen: nothing due

        def sent_after_start() -> list:
            return vehicle.messages("MANUAL_CONTROL")[n0:]

        link.send_sticks(Sticks(120, -340, 800, 55))
        (m,) = wait_for(sent_after_start, what="the new sticks")
        assert (m.x, m.y, m.z, m.r) == (120, -340, 800, 55)
        link.send_sticks(Sticks(120, -340, 800, 55))  # the same again: nothing new to say
        link.send_sticks(None)
        wait_for(lambda: len(sent_after_start()) == 2, what="neutral")
        assert (sent_after_start()[-1].z, link.status().sticks) == (500, NEUTRAL)
        sent = link.manual_control_sent_s  # the live record: it grows as the link sends
        assert [s for _, s in link.manual_control_sent()][n0:] == [Sticks(120, -340, 800, 55), NEUTRAL]
        # time moves on: the cadence goes on with the current sticks
        clock.t += 1.0 / 25.0
        wait_for(lambda: len(sent_after_start()) == 3, what="the timed MANUAL_CONTROL")
        # the link records a send after the socket took it: the vehicle may have it a moment before
        wait_for(lambda: len(sent) == n0 + 3, what="the timed MANUAL_CONTROL in the link's record")
        assert list(sent)[-1] == (clock.t, NEUTRAL)
        with pytest.raises(TypeError, match="sticks: expected Sticks or None"):
            link.send_sticks((0, 0, 500, 0))  # type: ignore[arg-type]
    finally:
        link.close()
        if vehicle is not None:
            vehicle.close()


def test_a_link_that_closes_sends_neutral_sticks_last():
    """Sticks held without a timeout, then the link closed: without a neutral last word the
    vehicle would keep them until its pilot-input failsafe."""
    link = MavlinkLink("udpin:127.0.0.1:0", config=LiveConfig(), clock=time.monotonic)
    vehicle = None
    try:
        link.start()
        vehicle = Vehicle(link.address[1])
        wait_for(lambda: link.status().connected, what="the heartbeat")
        link.send_sticks(Sticks(400, 0, 500, 0))
        wait_for(lambda: len([m for m in vehicle.messages("MANUAL_CONTROL") if m.x == 400]) >= 3, what="the sticks")
        link.close()

        def last_sticks() -> tuple:
            m = vehicle.messages("MANUAL_CONTROL")[-1]
            return (m.x, m.y, m.z, m.r)

        wait_for(lambda: last_sticks() == (0, 0, 500, 0), what="neutral sticks last")
    finally:
        link.close()
        if vehicle is not None:
            vehicle.close()


def test_held_sticks_go_neutral_by_themselves_when_no_new_ones_come():
    """A caller that stalls (a loop that stops) must not leave the vehicle pushing: sticks given
    with ``hold_s`` go back to neutral in the link's own thread, with an event."""
    clock = FrozenClock()
    link = MavlinkLink("udpin:127.0.0.1:0", config=LiveConfig(), clock=clock)
    vehicle = None
    try:
        link.start()
        vehicle = Vehicle(link.address[1])
        wait_for(lambda: link.status().connected, what="the heartbeat")
        link.send_sticks(Sticks(300, 0, 600, 0), hold_s=0.5)
        wait_for(lambda: link.status().sticks == Sticks(300, 0, 600, 0), what="the sticks out")
        clock.t += 0.4  # within the hold: still pushing
        time.sleep(0.3)
        assert link.status().sticks == Sticks(300, 0, 600, 0) and link.stale_sticks == 0
        clock.t += 0.2  # past it, and nothing new came
        wait_for(lambda: link.status().sticks == NEUTRAL, what="neutral by itself")
        last = wait_for(lambda: vehicle.messages("MANUAL_CONTROL"), what="MANUAL_CONTROL")[-1]
        wait_for(lambda: vehicle.messages("MANUAL_CONTROL")[-1].z == 500, what="neutral on the wire")
        assert last is not None and link.stale_sticks == 1
        events = [m for m in link.poll() if getattr(m, "kind", "") == "link"]
        assert any("sticks neutral" in e.detail for e in events)
        with pytest.raises(ValueError, match="hold_s: must be finite and > 0"):
            link.send_sticks(Sticks(1, 0, 500, 0), hold_s=0.0)
    finally:
        link.close()
        if vehicle is not None:
            vehicle.close()


# ---------------------------------------------------------------------------------------- odometry


def test_a_known_ned_pose_and_attitude_give_the_expected_world_odometry(make_link, make_vehicle):
    link = make_link()
    vehicle = make_vehicle(link)
    got = Collector(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")
    # heading east (yaw 90 deg in NED), moving east at 1 m/s, 3 m deep, 1 m north and 2 m east
    vehicle.mav.attitude_send(1000, 0.0, 0.0, math.pi / 2, 0.1, 0.2, 0.3)
    wait_for(lambda: link.status().heading_deg is not None, what="the attitude")
    vehicle.mav.local_position_ned_send(1010, 1.0, 2.0, 3.0, 0.0, 1.0, 0.0)
    (odom,) = wait_for(lambda: got(Odometry), what="the odometry")
    assert np.allclose(odom.pose.position_m, [1.0, -2.0, -3.0])
    # facing east is yaw -90 deg in W (north-west-up)
    q = odom.pose.quaternion_wxyz
    # (MAVLink carries float32: pi / 2 is good to 1e-7)
    assert np.allclose(quat_to_matrix(q) @ [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], atol=1e-6)
    assert np.allclose(odom.twist.linear_m_s, [1.0, 0.0, 0.0], atol=1e-6)  # forward
    assert np.allclose(odom.twist.angular_rad_s, [0.1, -0.2, -0.3])  # FRD rates into FLU
    status = link.status()
    assert status.depth_m == pytest.approx(3.0) and status.heading_deg == pytest.approx(90.0)
    assert np.allclose(status.attitude_wxyz, q)
    assert status.position_ok


euler = st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
vec = st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3).map(np.array)


@given(euler, vec, vec, vec)
def test_odometry_from_ned_is_the_frame_change(angles, p_ned, v_ned, rates):
    """W = T NED and B = T FRD with T = diag(1, -1, -1): the pose is T p and T R_NED_FRD T, and
    the body velocity is T (R_NED_FRD^T v_ned) (the velocity in FRD, made FLU)."""
    t = np.diag([1.0, -1.0, -1.0])
    odom = odometry_from_ned(
        2.5, position_ned_m=p_ned, velocity_ned_m_s=v_ned, euler_frd_rad=angles, rates_frd_rad_s=rates
    )
    r_ned_frd = quat_to_matrix(quat_from_euler(*angles))
    assert odom.t_s == 2.5
    assert np.allclose(odom.pose.position_m, t @ p_ned)
    assert np.allclose(quat_to_matrix(odom.pose.quaternion_wxyz), t @ r_ned_frd @ t, atol=1e-9)
    assert np.allclose(odom.twist.linear_m_s, t @ (r_ned_frd.T @ v_ned), atol=1e-9)
    assert np.allclose(odom.twist.angular_rad_s, t @ rates)


@given(st.floats(0.0, 1.0))
def test_camtilt_is_the_servo_output_across_the_mounts_range(value):
    deg = cam_tilt_to_deg(value, range_deg=(-45.0, 45.0))
    assert deg == pytest.approx(45.0 - 90.0 * value)
    assert cam_tilt_to_deg(0.5, range_deg=(-60.0, 30.0)) == pytest.approx(-15.0)


# ---------------------------------------------------------------------------------------- telemetry


def test_telemetry_fills_the_status_and_tilt_and_statustext_come_through_poll(make_link, make_vehicle):
    link = make_link(cam_tilt_range_deg=(-45.0, 45.0))  # a BlueROV2's mount
    vehicle = make_vehicle(link)
    got = Collector(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")
    vehicle.base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    vehicle.custom_mode = 2
    vehicle.heartbeat()
    vehicle.mav.sys_status_send(0, 0, 0, 0, 15800, -1, 71, 0, 0, 0, 0, 0, 0)
    vehicle.mav.global_position_int_send(0, 0, 0, -2500, -2500, 0, 0, 0, 27000)
    vehicle.mav.named_value_float_send(0, b"PilotGain", 0.7)
    vehicle.mav.named_value_float_send(0, b"CamTilt", 0.25)
    vehicle.mav.mount_status_send(255, 190, -3000, 0, 0, 2)
    vehicle.mav.statustext_send(mavlink2.MAV_SEVERITY_WARNING, b"Leak Detected")
    wait_for(lambda: got(event="statustext"), what="the STATUSTEXT")
    # the depth sensor's depth (GLOBAL_POSITION_INT) wins over the EKF's LOCAL_POSITION_NED z
    vehicle.mav.local_position_ned_send(0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0)
    wait_for(lambda: link.status().position_ok, what="the position")
    status = link.status()
    assert status.armed and status.mode == "ALT_HOLD"
    assert status.battery_v == pytest.approx(15.8) and status.battery_pct == 71.0
    assert status.depth_m == pytest.approx(2.5) and status.heading_deg == pytest.approx(270.0)
    assert status.pilot_gain == pytest.approx(0.7) and link.pilot_gain == pytest.approx(0.7)
    assert status.statustext == ("WARNING: Leak Detected",)
    assert [e.detail for e in got(event="statustext")] == ["WARNING: Leak Detected"]
    tilts = got(TiltAngle)
    assert [round(math.degrees(t.angle_rad), 6) for t in tilts] == [22.5, -30.0]
    assert status.cam_tilt_deg == pytest.approx(-30.0)
    assert status.drops == 0 and status.bad == {}


def test_sequence_gaps_are_counted_as_drops(make_link, make_vehicle):
    link = make_link()
    vehicle = make_vehicle(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")
    vehicle.mav.seq = (vehicle.mav.seq + 3) % 256  # three packets "lost" on the way
    vehicle.heartbeat()
    wait_for(lambda: link.status().drops == 3, what="three drops")


def test_heartbeat_loss_is_reported_and_the_link_comes_back(make_link, make_vehicle):
    link = make_link(live(heartbeat_timeout_s=0.5))
    vehicle = make_vehicle(link)
    got = Collector(link)
    vehicle.heartbeat_hz = 10.0
    wait_for(lambda: got(event="link"), what="the first heartbeat")
    vehicle.heartbeat_hz = 0.0
    lost = wait_for(lambda: [e for e in got(event="link") if "lost" in e.detail], what="the loss")
    assert lost[0].detail.startswith("vehicle heartbeat lost (no HEARTBEAT for ")
    assert not link.status().connected and link.status().heartbeat_age_s > 0.5
    vehicle.heartbeat_hz = 10.0
    wait_for(lambda: [e for e in got(event="link") if e.detail == "vehicle heartbeat back"], what="the way back")
    assert link.status().connected
    # the message intervals are asked again after the reconnection
    wait_for(
        lambda: len([m for m in vehicle.messages("COMMAND_LONG") if m.command == 511]) == 6,
        what="the intervals asked again",
    )


def test_no_position_estimate_is_said_and_its_return_too(make_link, make_vehicle):
    link = make_link(no_position_after_s=0.5)
    vehicle = make_vehicle(link)
    got = Collector(link)
    deadline = time.monotonic() + WAIT_S
    while not got(event="no_position") and time.monotonic() < deadline:
        vehicle.mav.attitude_send(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        time.sleep(0.05)
    (event,) = got(event="no_position")
    assert "no LOCAL_POSITION_NED" in event.detail and "position control is off" in event.detail
    assert not link.status().position_ok and got(Odometry) == []
    vehicle.mav.local_position_ned_send(0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    wait_for(lambda: got(event="position"), what="the position back")
    assert link.status().position_ok and len(got(Odometry)) == 1
    # and a position that stops coming is not ok any more, even with nothing else arriving
    wait_for(lambda: not link.status().position_ok, what="the position getting old")


# ---------------------------------------------------------------------------------------- commands


def test_arm_mode_and_mount_commands_are_command_longs_to_the_vehicle(make_link, make_vehicle):
    link = make_link()
    vehicle = make_vehicle(link)
    vehicle.ack_result = mavlink2.MAV_RESULT_ACCEPTED
    got = Collector(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")
    link.arm(True)
    link.set_mode("alt_hold")
    link.mount_pitch(-30.0)
    link.arm(False)

    def commands():
        return [m for m in vehicle.messages("COMMAND_LONG") if m.command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]

    sent = wait_for(lambda: len(commands()) == 4 and commands(), what="four commands")
    arm, mode, mount, disarm = sent
    assert (arm.command, arm.param1, arm.target_system, arm.target_component) == (400, 1.0, 1, 1)
    assert (mode.command, mode.param1, mode.param2) == (176, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2.0)
    assert (mount.command, mount.param1, mount.param7) == (205, -30.0, mavlink2.MAV_MOUNT_MODE_MAVLINK_TARGETING)
    assert (disarm.command, disarm.param1) == (400, 0.0)
    wait_for(lambda: link.status().last_ack == ("MAV_CMD_COMPONENT_ARM_DISARM", "MAV_RESULT_ACCEPTED"), what="acks")
    assert got(event="refused") == [] and "refused" not in link.status().bad
    with pytest.raises(ValueError, match="unknown ArduSub mode 'LOITER'"):
        link.set_mode("LOITER")
    with pytest.raises(TypeError, match="armed: expected bool"):
        link.arm(1)  # type: ignore[arg-type]
    for bad in (math.nan, -3000.0):  # not a number; centidegrees by mistake
        with pytest.raises(ValueError, match=r"deg: must be finite and within -90\.\.90 degrees"):
            link.mount_pitch(bad)


def test_a_command_with_no_vehicle_to_hear_it_is_not_kept_for_later(make_link):
    link = make_link()
    got = Collector(link)
    link.arm(True)
    (event,) = wait_for(lambda: got(event="refused"), what="the command refused")
    assert event.detail == "MAV_CMD_COMPONENT_ARM_DISARM not sent: no vehicle on udpin:127.0.0.1:0 yet"


def test_a_command_the_vehicle_does_not_answer_is_said(make_link, make_vehicle):
    link = make_link()
    vehicle = make_vehicle(link)  # it answers no COMMAND_LONG
    got = Collector(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")
    link.set_mode("ALT_HOLD")
    details = wait_for(
        lambda: [e.detail for e in got(event="no_ack") if "DO_SET_MODE" in e.detail], what="the missing ack"
    )
    assert details == ["no COMMAND_ACK for MAV_CMD_DO_SET_MODE within 2.0 s"]
    assert vehicle.messages("COMMAND_LONG")


# ---------------------------------------------------------------------------------------- bad input


def test_each_bad_input_is_counted_and_reported_and_the_link_goes_on(make_link, make_vehicle):
    link = make_link()
    vehicle = make_vehicle(link)
    got = Collector(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")

    # non-finite telemetry: dropped, named
    vehicle.mav.attitude_send(0, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)
    wait_for(lambda: link.status().bad.get("non_finite") == 1, what="the NaN counted")
    vehicle.mav.local_position_ned_send(0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    wait_for(lambda: link.status().position_ok, what="the position")
    assert got(Odometry) == []  # the NaN attitude never became a pose

    # a message from another system id: ignored
    stranger = make_vehicle(link, system_id=7)
    stranger.custom_mode = 2
    stranger.heartbeat()
    wait_for(lambda: link.status().bad.get("foreign_system", 0) >= 1, what="the foreign system counted")
    assert link.status().mode == "MANUAL"
    other_gcs = make_vehicle(link, system_id=255, component_id=190)
    wait_for(lambda: link.status().bad.get("foreign_system", 0) >= 2, what="the other station counted")
    other_gcs.close()

    # a refused command
    vehicle.ack_result = mavlink2.MAV_RESULT_DENIED
    link.arm(True)
    (refused,) = wait_for(lambda: got(event="refused"), what="the refusal")
    assert refused.detail == "the vehicle refused MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_DENIED"
    assert link.status().last_ack == ("MAV_CMD_COMPONENT_ARM_DISARM", "MAV_RESULT_DENIED")

    # bytes that are not MAVLink, and a CamTilt out of its 0..1
    vehicle.conn.write(b"\x01\x02\x03 not mavlink")
    vehicle.mav.named_value_float_send(0, b"CamTilt", -30.0)
    wait_for(lambda: {"bad_data", "out_of_range"} <= set(link.status().bad), what="garbage and range counted")

    bad = link.status().bad
    assert bad["non_finite"] == 1 and bad["refused"] == 1 and bad["out_of_range"] == 1 and bad["bad_data"] >= 1
    details = [e.detail for e in got(event="bad_input")]
    assert any("ATTITUDE.roll is nan" in d for d in details)
    assert any("HEARTBEAT from system id 7 (the vehicle is 1): ignored" in d for d in details)
    assert any(
        "from system id 255 (the vehicle is 1): ignored (our own GCS id: another ground station" in d for d in details
    )
    assert any("CamTilt: must be in 0..1" in d for d in details)
    assert got(TiltAngle) == []
    # and the link goes on
    vehicle.heartbeat()
    n = len(vehicle.messages("MANUAL_CONTROL"))
    wait_for(lambda: len(vehicle.messages("MANUAL_CONTROL")) > n + 5, what="manual control going on")
    assert link._thread is not None and link._thread.is_alive()


def test_camtilt_reads_by_the_projects_head_unless_told_otherwise(make_link, make_vehicle):
    head = Config().pantilt
    link = make_link()
    vehicle = make_vehicle(link)
    got = Collector(link)
    for value in (0.0, 1.0):
        vehicle.mav.named_value_float_send(0, b"CamTilt", value)
    tilts = wait_for(lambda: len(got(TiltAngle)) == 2 and got(TiltAngle), what="two tilts")
    assert [math.degrees(t.angle_rad) for t in tilts] == pytest.approx([head.mech_max_deg, head.mech_min_deg])


def test_an_unexpected_error_in_the_thread_is_counted_and_the_link_goes_on(make_link, make_vehicle):
    """Whatever goes wrong inside the link's thread (here its clock fails once), the thread goes
    on: the sticks keep going out."""
    failures = []

    def clock() -> float:
        if threading.current_thread().name.startswith("mavlink") and not failures and link_ready.is_set():
            failures.append(1)
            raise RuntimeError("the clock failed")
        return time.monotonic()

    link_ready = threading.Event()
    link = make_link(clock=clock)
    vehicle = make_vehicle(link)
    got = Collector(link)
    wait_for(lambda: vehicle.messages("MANUAL_CONTROL"), what="manual control")
    link_ready.set()
    wait_for(lambda: link.status().bad.get("link_error") == 1, what="the error counted")
    assert any("RuntimeError: the clock failed" in e.detail for e in got(event="bad_input"))
    n = len(vehicle.messages("MANUAL_CONTROL"))
    wait_for(lambda: len(vehicle.messages("MANUAL_CONTROL")) > n + 5, what="manual control going on")


def test_a_link_nobody_polls_keeps_the_newest_and_counts_the_rest(make_link, make_vehicle, monkeypatch):
    monkeypatch.setattr(mavlink_link, "POLL_KEPT", 5)
    link = make_link()
    vehicle = make_vehicle(link)
    for i in range(20):
        vehicle.mav.statustext_send(mavlink2.MAV_SEVERITY_INFO, f"line {i}".encode())
    wait_for(lambda: link.status().statustext[-1:] == ("INFO: line 19",), what="the last line")
    kept = link.poll()
    assert len(kept) == 5 and kept[-1].detail == "INFO: line 19"
    assert link.status().bad["not_polled"] >= 16  # 20 lines and the heartbeat event, 5 kept


def test_a_message_its_handler_cannot_digest_is_counted_and_the_next_goes_on(make_link, make_vehicle, monkeypatch):
    def choke(link, msg, now):
        raise ValueError("cannot digest this")

    monkeypatch.setitem(MavlinkLink._HANDLERS, "MOUNT_STATUS", choke)
    link = make_link()
    vehicle = make_vehicle(link)
    got = Collector(link)
    vehicle.mav.mount_status_send(255, 190, -3000, 0, 0, 2)
    vehicle.mav.statustext_send(mavlink2.MAV_SEVERITY_INFO, b"still here")
    wait_for(lambda: got(event="statustext"), what="the next message")
    assert link.status().bad == {"bad_message": 1}
    assert any("MOUNT_STATUS not handled: ValueError: cannot digest this" in e.detail for e in got(event="bad_input"))


def test_bad_arguments_are_refused_at_construction():
    with pytest.raises(ValueError, match="url: expected"):
        MavlinkLink("serial:/dev/ttyACM0", config=LiveConfig(), clock=time.monotonic)
    with pytest.raises(ValueError, match="cam_tilt_range_deg"):
        MavlinkLink("udpin:127.0.0.1:0", config=LiveConfig(), clock=time.monotonic, cam_tilt_range_deg=(10, -10))


# ---------------------------------------------------------------------------------------- tlog


def read_tlog(path) -> list:
    """Every message of a .tlog, read by pymavlink's own log reader. That reader switches the whole
    process to MAVLink 2 when it meets a MAVLink 2 packet (os.environ["MAVLINK20"] and mavutil's
    module-wide dialect): put both back, so that no other test sees it."""
    env = os.environ.get("MAVLINK20")
    version = mavutil.mavlink.WIRE_PROTOCOL_VERSION
    log = mavutil.mavlink_connection(str(path))
    try:
        out = []
        while (msg := log.recv_match(blocking=False)) is not None:
            out.append(msg)
        return out
    finally:
        log.close()
        if env is None:
            os.environ.pop("MAVLINK20", None)
        else:
            os.environ["MAVLINK20"] = env
        if version != mavutil.mavlink.WIRE_PROTOCOL_VERSION:
            mavutil.set_dialect(mavutil.current_dialect)


def test_the_tlog_holds_what_was_received_and_sent_and_pymavlink_reads_it(make_link, make_vehicle, tmp_path):
    link = make_link()
    path = tmp_path / "dive.tlog"
    link.record_tlog(path)
    vehicle = make_vehicle(link)
    wait_for(lambda: link.status().connected, what="the heartbeat")
    vehicle.mav.attitude_send(1234, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    wait_for(lambda: link.status().rates_hz.get("ATTITUDE"), what="the attitude")
    wait_for(lambda: len(link.manual_control_sent_s) >= 3, what="some manual control")
    link.record_tlog(None)
    before = time.time()
    messages = read_tlog(path)
    kinds: dict[tuple[str, int], int] = {}
    stamps = []
    for msg in messages:
        if msg.get_type() == "BAD_DATA":
            raise AssertionError(f"the tlog holds bad data: {msg}")
        key = (msg.get_type(), msg.get_srcSystem())
        kinds[key] = kinds.get(key, 0) + 1
        stamps.append(msg._timestamp)
        if msg.get_type() == "ATTITUDE":
            assert msg.time_boot_ms == 1234 and msg.roll == pytest.approx(0.1)
    assert kinds[("HEARTBEAT", 1)] >= 1 and kinds[("ATTITUDE", 1)] == 1
    assert kinds[("MANUAL_CONTROL", 255)] >= 3 and kinds[("COMMAND_LONG", 255)] == 3  # the three message intervals
    assert stamps == sorted(stamps) and before - 60.0 < stamps[0] <= stamps[-1] <= before


# ---------------------------------------------------------------------------------------- tcp


class _SocketFile:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def write(self, buf: bytes) -> None:
        self.sock.sendall(buf)


def _tcp_vehicle_session(server: socket.socket) -> tuple[socket.socket, list]:
    """Accept the link's connection, say HEARTBEAT, and read what the link sends for a while."""
    server.settimeout(WAIT_S)
    conn, _ = server.accept()
    conn.settimeout(0.2)
    mav = mavlink2.MAVLink(_SocketFile(conn), srcSystem=1, srcComponent=1)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    got: list = []
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and len([m for m in got if m.get_type() == "MANUAL_CONTROL"]) < 3:
        mav.heartbeat_send(mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 19, 3)
        with contextlib.suppress(TimeoutError):
            got.extend(parser.parse_buffer(conn.recv(4096)) or [])
    return conn, got


def test_a_tcp_link_talks_and_dials_again_when_the_stream_drops():
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    link = MavlinkLink(f"tcp:127.0.0.1:{port}", config=LiveConfig(), clock=time.monotonic)
    try:
        link.start()
        got = Collector(link)
        conn, received = _tcp_vehicle_session(server)
        assert [m.get_type() for m in received].count("MANUAL_CONTROL") >= 3
        wait_for(lambda: link.status().connected, what="the heartbeat over TCP")
        assert any(e.detail == f"connected to tcp:127.0.0.1:{port}" for e in got(event="link"))
        conn.close()  # the vehicle's end drops the stream
        wait_for(lambda: [e for e in got(event="link") if "closed by the vehicle's end" in e.detail], what="the drop")
        conn, received = _tcp_vehicle_session(server)  # and the link dials again
        assert [m.get_type() for m in received].count("MANUAL_CONTROL") >= 3
        conn.close()
    finally:
        link.close()
        server.close()
    with pytest.raises(ValueError, match="url: expected tcp:HOST:PORT"):
        MavlinkLink("tcp:nowhere", config=LiveConfig(), clock=time.monotonic)


def test_a_full_tcp_stream_never_tears_a_packet():
    """Packets written while the peer does not read: each is sent whole or not at all (a TCP
    socket takes part of a packet when its buffer fills: the rest must follow before anything)."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        ours = socket.create_connection(server.getsockname())
        theirs, _ = server.accept()
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    ours.setblocking(False)
    client = _TcpClient("127.0.0.1", 9)
    client.port = ours
    mav = mavlink2.MAVLink(client, srcSystem=255, srcComponent=190)
    try:
        for i in range(5000):
            mav.named_value_float_send(i, b"CamTilt", 0.5)
        assert client.dropped_packets > 0  # the stream did fill up
        theirs.setblocking(False)
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        got: list = []

        def drain() -> None:
            with contextlib.suppress(BlockingIOError):
                while data := theirs.recv(65536):
                    got.extend(parser.parse_buffer(data) or [])

        drain()
        while client._pending:
            client.service(0.0)  # finishes the pending packet
            drain()
        ours.shutdown(socket.SHUT_WR)  # then read to the end of the stream: every byte sent
        theirs.settimeout(WAIT_S)
        while data := theirs.recv(65536):
            got.extend(parser.parse_buffer(data) or [])
        assert [m.get_type() for m in got if m.get_type() != "NAMED_VALUE_FLOAT"] == []
        assert len(got) == 5000 - client.dropped_packets
    finally:
        client.close()
        theirs.close()


# ---------------------------------------------------------------------------------------- emulator


def test_against_the_emulated_ardusub(make_link):
    """The link and the emulated vehicle (sim.emulator.ardusub) on loopback: telemetry becomes
    odometry and tilt, the GCS keeps the failsafes quiet, arming and sticks move the thrusters,
    and a position mode without a position estimate comes back refused."""
    emulator_module = pytest.importorskip("sim.emulator.ardusub")
    config = Config()
    head = config.pantilt
    link = make_link(config.live, cam_tilt_range_deg=(head.mech_min_deg, head.mech_max_deg))
    got = Collector(link)
    emulator = emulator_module.ArduSubEmulator(
        url=f"udpout:127.0.0.1:{link.address[1]}", config=config, position_estimate=False
    )
    # the vehicle 2 m deep, heading 30 deg to the west of north (yaw +30 deg in W), the head at -20 deg
    state = np.zeros(12)
    state[2], state[5] = -2.0, math.radians(30.0)
    outputs = []

    def run(seconds: float, until: Callable[[], object] | None = None) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            outputs.append(emulator.service(time.monotonic(), state=state, odometry=None, tilt_rad=math.radians(-20.0)))
            if until is not None and until():
                return
            time.sleep(0.01)

    try:
        run(WAIT_S, until=lambda: got(TiltAngle) and link.status().connected and link.status().heading_deg)
        status = link.status()
        assert status.mode == "MANUAL" and not status.armed and not status.position_ok
        assert status.heading_deg == pytest.approx(330.0, abs=0.01)  # NED heading: 30 deg west of north
        assert math.degrees(got(TiltAngle)[-1].angle_rad) == pytest.approx(-20.0, abs=0.1)
        run(3.0, until=lambda: got(event="no_position"))
        assert got(event="no_position") and got(Odometry) == []  # no DVL: no LOCAL_POSITION_NED
        link.set_mode("POSHOLD")
        run(WAIT_S, until=lambda: got(event="refused"))
        assert got(event="refused")[0].detail.startswith("the vehicle refused MAV_CMD_DO_SET_MODE")
        link.arm(True)
        run(WAIT_S, until=lambda: link.status().armed)
        link.send_sticks(Sticks(500, 0, 500, 0))  # half forward
        run(WAIT_S, until=lambda: outputs[-1].thrust.u[0] > 10.0)
        assert outputs[-1].thrust.u[0] > 10.0 and emulator.counts["foreign_sysid"] == 0
        assert emulator.counts["manual_control"] > 0 and emulator.counts["gcs_heartbeat"] > 0
        assert link.status().bad == {"refused": 1}
    finally:
        emulator.close()
