"""The emulated ArduSub against a pymavlink topside in the test, over real loopback UDP (port 0 on
both ends). The emulator runs on a virtual clock (``service(now_s)``): timeouts and rates are
checked in that time, and the tests wait for the sockets with generous real-time timeouts."""

import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.config import Config
from core.io.ardusub import MODES, Sticks, sticks_to_force
from core.types import Odometry, Pose, Twist
from sim.emulator.ardusub import (
    ArduSubEmulator,
    cam_tilt_to_pitch_deg,
    cam_tilt_value,
)
from sim.emulator.mixing import sticks_to_thrusts

from pymavlink import mavutil  # isort: skip  (after the emulator: it selects MAVLink 2)

CONFIG = Config()
MAV = mavutil.mavlink
WAIT_S = 10.0  # generous real-time bound for loopback delivery


class Topside:
    """A ground station: pymavlink udpin on a port the OS chose."""

    def __init__(self, *, sysid=255, compid=190):
        self.conn = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=sysid, source_component=compid, dialect="ardupilotmega"
        )
        self.port = self.conn.port.getsockname()[1]
        self.received = []

    def drain(self):
        while True:
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            if m.get_type() != "BAD_DATA":
                self.received.append(m)

    def of(self, kind, **fields):
        return [m for m in self.received if m.get_type() == kind and all(getattr(m, k) == v for k, v in fields.items())]

    def close(self):
        self.conn.close()


def _state(*, position=(0.0, 0.0, -2.0), euler=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    return np.array([*position, *euler, *velocity, *rates], dtype=float)


class Rig:
    def __init__(self, **kwargs):
        self.top = Topside()
        self.t = 0.0
        self.state = _state()
        self.odometry = None
        self.tilt_rad = 0.0
        self.outputs = []
        self.emu = ArduSubEmulator(url=f"udpout:127.0.0.1:{self.top.port}", config=CONFIG, clock=lambda: 0.0, **kwargs)

    def service(self):
        out = self.emu.service(self.t, state=self.state, odometry=self.odometry, tilt_rad=self.tilt_rad)
        self.outputs.append(out)
        self.top.drain()
        return out

    def run(self, seconds, *, dt=0.01, each=None):
        """Advance the virtual clock by ``seconds`` in steps of ``dt``."""
        end = self.t + seconds - 1e-9
        out = None
        while self.t < end:
            self.t = round(self.t + dt, 9)
            if each is not None:
                each()
            out = self.service()
        return out

    def wait(self, predicate, what):
        """Service at the same virtual time until ``predicate()`` (socket delivery)."""
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            self.service()
            if predicate():
                return
            time.sleep(0.002)
        raise AssertionError(f"timed out waiting for {what}")

    def connect(self):
        """The first HEARTBEAT tells the topside's udpin where the vehicle is."""
        self.wait(lambda: self.top.of("HEARTBEAT"), "the first heartbeat")

    def command(self, command, *params, target=1):
        p = list(params) + [0.0] * (7 - len(params))
        n = len(self.top.of("COMMAND_ACK", command=command))
        self.top.conn.mav.command_long_send(target, 1, command, 0, *p)
        self.wait(lambda: len(self.top.of("COMMAND_ACK", command=command)) > n, f"the ack of command {command}")
        return self.top.of("COMMAND_ACK", command=command)[-1]

    def sticks(self, sticks, *, conn=None, target=1):
        n = self.emu.counts["manual_control"]
        (conn or self.top.conn).mav.manual_control_send(target, sticks.x, sticks.y, sticks.z, sticks.r, 0)
        return n

    def send_sticks(self, sticks):
        n = self.sticks(sticks)
        self.wait(lambda: self.emu.counts["manual_control"] > n, "the sticks to arrive")

    def arm(self):
        ack = self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == MAV.MAV_RESULT_ACCEPTED
        assert self.emu.armed

    def close(self):
        self.emu.close()
        self.top.close()


@pytest.fixture
def rig():
    r = Rig()
    r.connect()
    yield r
    r.close()


def _last_heartbeat(rig):
    rig.wait(lambda: rig.top.of("HEARTBEAT"), "a heartbeat")
    return rig.top.of("HEARTBEAT")[-1]


def _heartbeat_after(rig, seconds=1.05):
    n = len(rig.top.of("HEARTBEAT"))
    rig.run(seconds)
    rig.wait(lambda: len(rig.top.of("HEARTBEAT")) > n, "a new heartbeat")
    return rig.top.of("HEARTBEAT")[-1]


# ---------------------------------------------------------------- identity, heartbeat, arming


def test_heartbeat_says_submarine_ardupilot_manual_disarmed_over_mavlink2(rig):
    hb = _last_heartbeat(rig)
    assert hb.type == MAV.MAV_TYPE_SUBMARINE
    assert hb.autopilot == MAV.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == MODES["MANUAL"]
    assert hb.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == MAV.MAV_STATE_STANDBY
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 magic


def test_arm_and_disarm_are_acknowledged_flagged_and_announced(rig):
    rig.arm()
    hb = _heartbeat_after(rig)
    assert hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == MAV.MAV_STATE_ACTIVE
    assert [m.text for m in rig.top.of("STATUSTEXT")][-1] == "Arming motors"
    ack = rig.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED and not rig.emu.armed
    rig.wait(lambda: rig.top.of("STATUSTEXT", text="Disarming motors"), "the disarm text")
    assert any("armed" in line for line in rig.emu.log) and any("disarmed" in line for line in rig.emu.log)
    assert not _heartbeat_after(rig).base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED


def test_an_unknown_command_is_unsupported_and_counted_as_refused(rig):
    ack = rig.command(MAV.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == MAV.MAV_RESULT_UNSUPPORTED
    assert rig.emu.counts["refused"] == 1


# ---------------------------------------------------------------- the system-id rule and the sticks


def test_sticks_from_the_gcs_drive_the_thrusters_as_ardusub_mixes_them(rig):
    sticks = Sticks(x=400, y=-200, z=700, r=300)
    rig.send_sticks(sticks)
    out = rig.service()
    assert np.all(out.thrust.thrusts_n == 0.0)  # disarmed: motors neutral
    assert rig.emu.pwm_us.tolist() == [1500] * 6
    rig.arm()
    out = rig.service()
    _, expected = sticks_to_thrusts(sticks, gain=0.5, thruster_max_n=CONFIG.rov.thruster_max_n)
    assert out.thrust.thrusts_n.tolist() == pytest.approx(expected.tolist())
    force = sticks_to_force(sticks, gain=0.5, full_stick_force=CONFIG.live.full_stick_force)
    assert out.thrust.u.tolist() == pytest.approx(force.tolist(), abs=4.0)
    assert rig.emu.manual_control_arrivals_s and rig.emu.counts["manual_control"] == 1
    # SERVO_OUTPUT_RAW carries the six PWM
    rig.run(0.6)
    rig.wait(lambda: rig.top.of("SERVO_OUTPUT_RAW"), "servo outputs")
    servo = rig.top.of("SERVO_OUTPUT_RAW")[-1]
    pwm = [getattr(servo, f"servo{i}_raw") for i in range(1, 7)]
    assert pwm == rig.emu.pwm_us.tolist() and pwm != [1500] * 6


def test_manual_control_from_another_system_or_for_another_target_is_dropped_and_counted(rig):
    rig.arm()
    emu_port = rig.emu.conn.port.getsockname()[1]
    foreign = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{emu_port}", source_system=200, source_component=190, dialect="ardupilotmega"
    )
    try:
        foreign.mav.manual_control_send(1, 1000, 0, 500, 0, 0)
        rig.wait(lambda: rig.emu.counts["foreign_sysid"] == 1, "the foreign message")
        rig.top.conn.mav.manual_control_send(2, 1000, 0, 500, 0, 0)  # ours, but for vehicle 2
        rig.wait(lambda: rig.emu.counts["wrong_target"] == 1, "the mis-addressed message")
        out = rig.service()
        assert np.all(out.thrust.thrusts_n == 0.0)
        assert rig.emu.counts["manual_control"] == 0 and rig.emu.manual_control_arrivals_s == []
        # a heartbeat from another system does not count as the GCS either
        foreign.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        time.sleep(0.05)
        rig.service()
        assert rig.emu.counts["gcs_heartbeat"] == 0
    finally:
        foreign.close()


def test_the_gcs_system_id_is_a_parameter():
    rig = Rig(params={"SYSID_MYGCS": 200})
    try:
        rig.connect()
        assert rig.emu.gcs_system_id == 200
        rig.sticks(Sticks(x=100))  # from 255: now foreign
        rig.wait(lambda: rig.emu.counts["foreign_sysid"] == 1, "the message from 255")
        assert rig.emu.counts["manual_control"] == 0
    finally:
        rig.close()


def test_bad_bytes_are_counted_and_nothing_stops(rig):
    emu_port = rig.emu.conn.port.getsockname()[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.sendto(b"\xfd\x09garbage that is not mavlink" * 3, ("127.0.0.1", emu_port))
        rig.wait(lambda: rig.emu.counts["bad_data"] >= 1, "the bad bytes")
    rig.send_sticks(Sticks(x=10))  # still alive
    assert rig.emu.counts["manual_control"] == 1


# ---------------------------------------------------------------- modes


def test_modes_change_by_command_and_by_set_mode_and_show_in_the_heartbeat(rig):
    flag = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    ack = rig.command(MAV.MAV_CMD_DO_SET_MODE, flag, MODES["ALT_HOLD"])
    assert ack.result == MAV.MAV_RESULT_ACCEPTED and rig.emu.mode == MODES["ALT_HOLD"]
    rig.wait(lambda: rig.top.of("HEARTBEAT", custom_mode=MODES["ALT_HOLD"]), "the heartbeat in ALT_HOLD")
    rig.top.conn.mav.set_mode_send(1, flag, MODES["STABILIZE"])
    rig.wait(lambda: rig.top.of("COMMAND_ACK", command=MAV.MAVLINK_MSG_ID_SET_MODE), "the SET_MODE ack")
    assert rig.top.of("COMMAND_ACK", command=MAV.MAVLINK_MSG_ID_SET_MODE)[-1].result == MAV.MAV_RESULT_ACCEPTED
    assert rig.emu.mode == MODES["STABILIZE"]
    assert rig.command(MAV.MAV_CMD_DO_SET_MODE, 0, MODES["MANUAL"]).result == MAV.MAV_RESULT_DENIED
    assert rig.command(MAV.MAV_CMD_DO_SET_MODE, flag, 42).result == MAV.MAV_RESULT_FAILED
    assert rig.emu.mode == MODES["STABILIZE"]
    assert any("STABILIZE" in line for line in rig.emu.log)


def test_position_modes_are_refused_without_a_position_estimate():
    rig = Rig(position_estimate=False)
    try:
        rig.connect()
        flag = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        for mode in ("POSHOLD", "GUIDED", "AUTO", "CIRCLE"):
            ack = rig.command(MAV.MAV_CMD_DO_SET_MODE, flag, MODES[mode])
            assert ack.result == MAV.MAV_RESULT_FAILED, mode
        rig.wait(
            lambda: rig.top.of("STATUSTEXT", text="Mode change failed: POSHOLD requires position"), "the refusal text"
        )
        assert rig.emu.mode == MODES["MANUAL"] and rig.emu.counts["refused"] == 4
        assert rig.command(MAV.MAV_CMD_DO_SET_MODE, flag, MODES["ALT_HOLD"]).result == MAV.MAV_RESULT_ACCEPTED
    finally:
        rig.close()


def test_position_modes_are_allowed_with_a_position_estimate(rig):
    flag = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert rig.command(MAV.MAV_CMD_DO_SET_MODE, flag, MODES["POSHOLD"]).result == MAV.MAV_RESULT_ACCEPTED
    assert _heartbeat_after(rig).base_mode & MAV.MAV_MODE_FLAG_GUIDED_ENABLED


def test_alt_hold_holds_the_depth_within_the_throttle_deadzone_and_climbs_outside_it(rig):
    rig.arm()
    rig.send_sticks(Sticks(z=500))
    flag = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert rig.command(MAV.MAV_CMD_DO_SET_MODE, flag, MODES["ALT_HOLD"]).result == MAV.MAV_RESULT_ACCEPTED
    rig.state = _state(position=(0.0, 0.0, -2.0))
    assert rig.service().thrust.u[2] == pytest.approx(0.0, abs=1e-9)  # holds 2 m
    rig.state = _state(position=(0.0, 0.0, -2.4))  # sank 0.4 m
    assert rig.service().thrust.u[2] > 10.0  # pushes up
    rig.state = _state(position=(0.0, 0.0, -1.6))
    assert rig.service().thrust.u[2] < -10.0
    rig.state = _state(position=(0.0, 0.0, -2.0))
    rig.send_sticks(Sticks(z=600))  # 1540 us: inside THR_DZ, still holding 2 m
    assert rig.run(1.0).thrust.u[2] == pytest.approx(0.0, abs=1e-9)
    rig.send_sticks(Sticks(z=1000))  # 1700 us: climb; the target rises while the hull stays
    first = rig.run(0.1).thrust.u[2]
    later = rig.run(1.0).thrust.u[2]
    assert 0.0 < first < later


# ---------------------------------------------------------------- failsafes


def test_pilot_input_failsafe_goes_neutral_then_disarms_after_its_timeout(rig):
    rig.arm()
    rig.send_sticks(Sticks(x=500))
    t0 = rig.t
    rig.run(2.9)
    assert rig.emu.armed and np.any(rig.service().thrust.thrusts_n != 0.0)
    rig.run(0.2)
    assert not rig.emu.armed and rig.emu.sticks == Sticks()
    assert np.all(rig.service().thrust.thrusts_n == 0.0)
    assert rig.t - t0 >= 3.0
    rig.wait(lambda: rig.top.of("STATUSTEXT", text="Lost manual control"), "the failsafe text")
    assert rig.top.of("STATUSTEXT", text="Lost manual control")[-1].severity == MAV.MAV_SEVERITY_CRITICAL
    assert _heartbeat_after(rig).system_status == MAV.MAV_STATE_CRITICAL
    assert any("lost manual control" in line for line in rig.emu.log)
    rig.send_sticks(Sticks())  # input again: the failsafe clears
    assert _heartbeat_after(rig).system_status == MAV.MAV_STATE_STANDBY


def test_steady_sticks_keep_the_pilot_failsafe_away(rig):
    rig.arm()
    rig.run(10.0, dt=0.05, each=lambda: rig.sticks(Sticks(x=200)))
    rig.wait(lambda: rig.emu.counts["manual_control"] >= 150, "most of the sticks")
    assert rig.emu.armed
    assert not rig.top.of("STATUSTEXT", text="Lost manual control")


def test_pilot_failsafe_warn_only_goes_neutral_but_stays_armed():
    rig = Rig(params={"FS_PILOT_INPUT": 1})
    try:
        rig.connect()
        rig.arm()
        rig.send_sticks(Sticks(x=500))
        rig.run(3.1)
        assert rig.emu.armed and rig.emu.sticks == Sticks()
        assert np.all(rig.service().thrust.thrusts_n == 0.0)
    finally:
        rig.close()


def test_gcs_failsafe_disarms_after_its_timeout_once_a_gcs_was_seen():
    rig = Rig(params={"FS_PILOT_INPUT": 0})
    try:
        rig.connect()
        rig.arm()
        rig.run(8.0)  # no GCS seen yet: nothing happens
        assert rig.emu.armed
        rig.top.conn.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        rig.wait(lambda: rig.emu.counts["gcs_heartbeat"] == 1, "the GCS heartbeat")
        rig.run(4.9)
        assert rig.emu.armed
        rig.run(0.2)
        assert not rig.emu.armed
        rig.wait(lambda: rig.top.of("STATUSTEXT", text="MYGCS: 255, heartbeat lost"), "the GCS failsafe text")
        assert any("GCS heartbeat lost" in line for line in rig.emu.log)
    finally:
        rig.close()


def test_manual_control_counts_as_the_gcs_heartbeat():
    rig = Rig(params={"FS_PILOT_INPUT": 0})
    try:
        rig.connect()
        rig.arm()
        rig.run(12.0, dt=0.05, each=lambda: rig.sticks(Sticks()))
        assert rig.emu.armed
        rig.run(5.1)
        assert not rig.emu.armed
    finally:
        rig.close()


def test_gcs_failsafe_can_hold_depth_instead():
    rig = Rig(params={"FS_PILOT_INPUT": 0, "FS_GCS_ENABLE": 3})
    try:
        rig.connect()
        rig.arm()
        rig.send_sticks(Sticks())
        rig.run(5.1)
        assert rig.emu.armed and rig.emu.mode == MODES["ALT_HOLD"]
    finally:
        rig.close()


# ---------------------------------------------------------------- telemetry


def _count_over(rig, seconds):
    """Run ``seconds`` of virtual time; wait until every message sent meanwhile has arrived."""
    kinds = ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
    start = {k: len(rig.top.of(k)) for k in kinds}
    received0, sent0 = len(rig.top.received), rig.emu.counts["sent"]
    rig.run(seconds)
    sent = rig.emu.counts["sent"] - sent0
    rig.wait(lambda: len(rig.top.received) >= received0 + sent, "the telemetry")  # loopback: all of it
    return {k: len(rig.top.of(k)) - v for k, v in start.items()}


def test_telemetry_comes_at_ardusubs_default_stream_rates(rig):
    rig.top.received.clear()
    n = _count_over(rig, 10.0)
    assert n["HEARTBEAT"] == pytest.approx(10, abs=1)  # 1 Hz
    assert n["ATTITUDE"] == pytest.approx(100, abs=1)  # SR_EXTRA1 10 Hz
    assert n["LOCAL_POSITION_NED"] == pytest.approx(30, abs=1)  # SR_POSITION 3 Hz
    assert n["GLOBAL_POSITION_INT"] == pytest.approx(30, abs=1)
    for kind, rate in (("SYS_STATUS", 2), ("SERVO_OUTPUT_RAW", 2), ("SCALED_PRESSURE2", 2), ("VFR_HUD", 10)):
        assert len(rig.top.of(kind)) == pytest.approx(10 * rate, abs=1), kind
    gains = rig.top.of("NAMED_VALUE_FLOAT", name="PilotGain")
    assert len(gains) == pytest.approx(20, abs=1) and gains[-1].value == pytest.approx(0.5)
    assert rig.top.of("NAMED_VALUE_FLOAT", name="CamTilt")


def test_set_message_interval_changes_one_messages_rate(rig):
    ack = rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_ATTITUDE, 20000)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED and rig.emu.interval_s("ATTITUDE") == pytest.approx(0.02)
    ack = rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50000)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    rig.top.received.clear()
    n = _count_over(rig, 4.0)
    assert n["ATTITUDE"] == pytest.approx(200, abs=2)  # 50 Hz
    assert n["LOCAL_POSITION_NED"] == pytest.approx(80, abs=2)  # 20 Hz
    assert n["GLOBAL_POSITION_INT"] == pytest.approx(12, abs=1)  # its stream rate still
    assert rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    rig.top.received.clear()
    assert _count_over(rig, 2.0)["ATTITUDE"] == 0
    assert rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_ATTITUDE, 0).result == 0
    assert rig.emu.interval_s("ATTITUDE") == pytest.approx(0.1)  # back to the default
    ack = rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_HIL_SENSOR, 10000)
    assert ack.result == MAV.MAV_RESULT_FAILED
    assert rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_VFR_HUD, 200).result == 0
    assert rig.emu.interval_s("VFR_HUD") == pytest.approx(0.001)  # no finer than 1 ms
    rig.wait(
        lambda: rig.top.of("STATUSTEXT", text=f"No ap_message for mavlink id ({MAV.MAVLINK_MSG_ID_HIL_SENSOR})"),
        "denial",
    )


def test_positions_are_the_simulators_w_state_in_ned_and_depth_is_minus_alt(rig):
    rig.state = _state(
        position=(1.0, 2.0, -3.0), euler=(0.1, 0.2, 0.3), velocity=(0.5, 0.0, 0.0), rates=(0.0, 0.0, 0.2)
    )
    rig.top.received.clear()
    rig.run(1.0)
    rig.wait(lambda: rig.top.of("LOCAL_POSITION_NED") and rig.top.of("ATTITUDE"), "positions")
    lp = rig.top.of("LOCAL_POSITION_NED")[-1]
    assert (lp.x, lp.y, lp.z) == pytest.approx((1.0, -2.0, 3.0))
    att = rig.top.of("ATTITUDE")[-1]
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.1, -0.2, -0.3), abs=1e-6)
    assert att.yawspeed == pytest.approx(-0.2, abs=1e-6)
    gp = rig.top.of("GLOBAL_POSITION_INT")[-1]
    assert gp.relative_alt == -3000 and gp.alt == -3000
    rig.wait(lambda: rig.top.of("SCALED_PRESSURE2"), "the depth sensor")
    assert rig.top.of("SCALED_PRESSURE2")[-1].press_abs == pytest.approx(
        (101325 + 1000 * 9.80665 * 3.0) / 100, rel=1e-4
    )
    rig.wait(lambda: rig.top.of("SYS_STATUS"), "the battery")
    assert rig.top.of("SYS_STATUS")[-1].voltage_battery == 15800


def test_the_odometry_is_what_the_vehicle_reports_when_given(rig):
    rig.odometry = Odometry(
        0.0, Pose(np.array([4.0, 5.0, -6.0])), Twist(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0]))
    )
    rig.top.received.clear()
    rig.run(1.0)
    rig.wait(lambda: rig.top.of("LOCAL_POSITION_NED"), "positions")
    lp = rig.top.of("LOCAL_POSITION_NED")[-1]
    assert (lp.x, lp.y, lp.z) == pytest.approx((4.0, -5.0, 6.0))


def test_without_a_position_estimate_there_is_no_local_position_but_depth_remains():
    rig = Rig(position_estimate=False)
    try:
        rig.connect()
        rig.run(2.0)
        rig.wait(lambda: rig.top.of("GLOBAL_POSITION_INT"), "depth")
        assert not rig.top.of("LOCAL_POSITION_NED")
        assert rig.top.of("GLOBAL_POSITION_INT")[-1].relative_alt == -2000
    finally:
        rig.close()


# ---------------------------------------------------------------- the mount


def test_mount_control_sets_the_tilt_target_in_degrees(rig):
    assert rig.service().mount_target_rad is None
    targeting = MAV.MAV_MOUNT_MODE_MAVLINK_TARGETING
    ack = rig.command(MAV.MAV_CMD_DO_MOUNT_CONTROL, -20.0, 0, 0, 0, 0, 0, targeting)
    assert ack.result == MAV.MAV_RESULT_ACCEPTED
    assert rig.service().mount_target_rad == pytest.approx(math.radians(-20.0))
    rig.command(MAV.MAV_CMD_DO_MOUNT_CONTROL, -80.0, 0, 0, 0, 0, 0, targeting)  # beyond the head's travel
    assert rig.service().mount_target_rad == pytest.approx(math.radians(CONFIG.pantilt.mech_min_deg))
    ack = rig.command(MAV.MAV_CMD_DO_MOUNT_CONTROL, -2000.0, 0, 0, 0, 0, 0, targeting)  # centidegrees by mistake
    assert ack.result == MAV.MAV_RESULT_FAILED
    assert rig.service().mount_target_rad == pytest.approx(math.radians(CONFIG.pantilt.mech_min_deg))
    rig.command(MAV.MAV_CMD_DO_MOUNT_CONTROL, 0, 0, 0, 0, 0, 0, MAV.MAV_MOUNT_MODE_NEUTRAL)
    assert rig.service().mount_target_rad == 0.0


def test_cam_tilt_reports_the_heads_angle_as_ardusub_normalises_it(rig):
    rig.tilt_rad = math.radians(-30.0)
    rig.top.received.clear()
    rig.run(1.0)
    rig.wait(lambda: rig.top.of("NAMED_VALUE_FLOAT", name="CamTilt"), "CamTilt")
    value = rig.top.of("NAMED_VALUE_FLOAT", name="CamTilt")[-1].value
    lo, hi = CONFIG.pantilt.mech_min_deg, CONFIG.pantilt.mech_max_deg
    assert value == pytest.approx((hi - -30.0) / (hi - lo), abs=1e-6)
    assert cam_tilt_to_pitch_deg(value, pitch_min_deg=lo, pitch_max_deg=hi) == pytest.approx(-30.0, abs=1e-4)


@given(st.floats(-60.0, 15.0))
def test_cam_tilt_value_and_back(pitch_deg):
    value = cam_tilt_value(pitch_deg, pitch_min_deg=-60.0, pitch_max_deg=15.0)
    assert 0.0 <= value <= 1.0
    assert cam_tilt_to_pitch_deg(value, pitch_min_deg=-60.0, pitch_max_deg=15.0) == pytest.approx(pitch_deg, abs=1e-9)


# ---------------------------------------------------------------- checks and lifetime


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown parameter 'FS_NOPE'"):
        ArduSubEmulator(url="udpout:127.0.0.1:9", config=CONFIG, params={"FS_NOPE": 1})
    with pytest.raises(ValueError, match="system_id"):
        ArduSubEmulator(url="udpout:127.0.0.1:9", config=CONFIG, system_id=0)


def test_service_refuses_non_finite_state_and_close_is_final():
    emu = ArduSubEmulator(url="udpout:127.0.0.1:9", config=CONFIG, clock=lambda: 0.0)
    try:
        with pytest.raises(ValueError, match="state"):
            emu.service(0.1, state=np.full(12, np.nan), odometry=None, tilt_rad=0.0)
        out = emu.service(0.2, state=_state(), odometry=None, tilt_rad=0.0)
        assert np.all(out.thrust.thrusts_n == 0.0)
    finally:
        emu.close()
    emu.close()  # idempotent
    with pytest.raises(RuntimeError, match="after close"):
        emu.service(0.3, state=_state(), odometry=None, tilt_rad=0.0)


def test_rc_channels_override_from_the_gcs_drives_the_thrusters_too(rig):
    rig.arm()
    ignore = 0xFFFF
    n = rig.emu.counts["rc_override"]
    rig.top.conn.mav.rc_channels_override_send(1, 1, ignore, ignore, ignore, ignore, 1700, ignore, 0, 0)
    rig.wait(lambda: rig.emu.counts["rc_override"] > n, "the override")
    out = rig.service()
    assert out.thrust.u[0] == pytest.approx(0.5 * CONFIG.live.full_stick_force[0], abs=1.0)  # forward at half
    assert out.thrust.u[[1, 2, 3]].tolist() == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    rig.run(2.9)
    assert rig.emu.armed  # it counts as pilot input
    emu_port = rig.emu.conn.port.getsockname()[1]
    foreign = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{emu_port}", source_system=7, source_component=1, dialect="ardupilotmega"
    )
    try:
        foreign.mav.rc_channels_override_send(1, 1, ignore, ignore, ignore, ignore, 1100, ignore, 0, 0)
        rig.wait(lambda: rig.emu.counts["foreign_sysid"] == 1, "the foreign override")
        assert rig.service().thrust.u[0] > 0.0
    finally:
        foreign.close()
