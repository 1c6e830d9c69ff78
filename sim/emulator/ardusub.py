"""A stand-in ArduSub autopilot over a real pymavlink socket: what ``tiltscan emulate`` puts on
the wire so that the topside cannot tell it from a BlueROV2 running ArduSub, as far as the live
link uses it.

The emulator owns no thread and no clock of its own: the emulator loop (:mod:`sim.emulator`)
calls :meth:`ArduSubEmulator.service` with the time and the simulator's state; service receives
everything waiting on the socket, acts on it, runs the failsafes and sends the telemetry that is
due. Its output is the thrust the vehicle's six thrusters make and the mount's target.

Each behaviour follows ArduSub's sources (file names in ArduPilot/ardupilot):

- The system-id rule (``ArduSub/GCS_Mavlink.cpp``, ``handle_message``): MANUAL_CONTROL is taken
  only from the GCS system id (``gcs().sysid_is_gcs``: parameter MAV_GCS_SYSID, formerly
  SYSID_MYGCS, default 255) and only with ``target`` = our SYSID_THISMAV; RC_CHANNELS_OVERRIDE
  only from the GCS id and with ``target_system`` = ours. Anything else is dropped silently (here
  also counted, ``foreign_sysid`` / ``wrong_target``). An accepted MANUAL_CONTROL refreshes the
  pilot-input failsafe (``failsafe.last_pilot_input_ms``) and counts as a GCS heartbeat
  (``sysid_mygcs_seen``); so does a HEARTBEAT from the GCS id (``libraries/GCS_MAVLink/
  GCS_Common.cpp``). Commands (COMMAND_LONG, SET_MODE) are taken from any system, as in
  ArduPilot, when addressed to us (or broadcast, target 0).
- Modes (``ArduSub/mode.h``, ``ArduSub/mode.cpp`` ``set_mode``): HEARTBEAT ``custom_mode`` is the
  mode number; GUIDED, AUTO, POSHOLD and CIRCLE ``requires_GPS`` and are refused without a
  position estimate (STATUSTEXT "Mode change failed: NAME requires position", COMMAND_ACK
  FAILED); an unknown number is refused too. MAV_CMD_DO_SET_MODE and SET_MODE need
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in the base mode, else DENIED (GCS_Common.cpp
  ``_set_mode_common``);
  SET_MODE is acknowledged with ``command`` = 11 (its message id), as ArduPilot does. The
  vehicle boots in MANUAL (``joystick.cpp`` ``init_joystick``).
- Mode behaviour (``ArduSub/mode_manual.cpp``, ``mode_stabilize.cpp``, ``mode_althold.cpp``):
  the pilot's input lives in RC channels 1..6 (pitch, roll, throttle, yaw, forward, lateral),
  written by MANUAL_CONTROL (``joystick.cpp``) or RC_CHANNELS_OVERRIDE (65535 = leave, 0 =
  release, which reads neutral here as there is no RC receiver). MANUAL passes the channels
  through the mixer; STABILIZE does here too (the emulator does not run ArduSub's attitude
  controller: the simulated hull is passively stable in roll and pitch); ALT_HOLD turns the
  throttle channel into a climb rate, zero within THR_DZ (100 us) of mid stick, and holds the
  target depth with a PD loop on the true depth standing in for ArduSub's position controller.
  The autonomous modes, when allowed, hold neutral (the emulator flies no missions). A mode
  change shows in the HEARTBEAT sent at once; ArduSub sends no STATUSTEXT for it.
- Arming (``libraries/GCS_MAVLink/GCS_Common.cpp`` ``handle_command_component_arm_disarm``,
  ``ArduSub/GCS_Mavlink.cpp`` ``base_mode``): MAV_CMD_COMPONENT_ARM_DISARM param1 1/0, ACCEPTED
  (also when already in that state); armed shows as MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT
  ``base_mode``; STATUSTEXT "Arming motors" / "Disarming motors" (AP_Arming). Disarmed, every
  motor sits at 1500 us (``AP_Motors6DOF::output_min``).
- Sticks (``joystick.cpp``, ``Parameters.cpp`` JS_GAIN_DEFAULT 0.5, JS_GAIN_MIN 0.25, JS_GAIN_MAX
  1.0, JS_THR_GAIN 1.0): see :mod:`sim.emulator.mixing` for the whole chain into the thrusters.
  The gain is reported as NAMED_VALUE_FLOAT "PilotGain".
- Failsafes (``ArduSub/failsafe.cpp``, defaults in ``ArduSub/Parameters.cpp`` and
  ``ArduSub/config.h``): pilot input (FS_PILOT_INPUT 2 = disarm, 1 = warn, 0 = off;
  FS_PILOT_TIMEOUT 3 s): no accepted MANUAL_CONTROL / RC_CHANNELS_OVERRIDE for the timeout ->
  once, STATUSTEXT CRITICAL "Lost manual control", neutral controls, then disarm. GCS (FS_GCS_ENABLE
  2 = disarm, 1 = warn, 3 = depth hold, 4 = surface; FS_GCS_TIMEOUT 5 s): only once a GCS has been
  seen; STATUSTEXT WARNING "MYGCS: 255, heartbeat lost" every 30 s; the action once, if armed.
  While a failsafe is active HEARTBEAT ``system_status`` is MAV_STATE_CRITICAL
  (``vehicle_system_status``); ACTIVE when armed, STANDBY otherwise. (ArduSub skips the
  pilot-input check in SITL; the emulator stands in for a real board, so it runs it.)
- Telemetry (``libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp``: ArduSub's default stream
  rates SR*_RAW_SENS 2, EXT_STAT 2, RC_CHAN 2, POSITION 3, EXTRA1 10, EXTRA2 10, EXTRA3 3 Hz, and
  which message is in which stream): HEARTBEAT 1 Hz (MAV_TYPE_SUBMARINE, MAV_AUTOPILOT_ARDUPILOTMEGA);
  ATTITUDE (EXTRA1); VFR_HUD (EXTRA2); GLOBAL_POSITION_INT and LOCAL_POSITION_NED (POSITION; the
  latter only with a position estimate, e.g. a DVL); SYS_STATUS and the NAMED_VALUE_FLOATs of
  ``send_info`` (EXT_STAT); SERVO_OUTPUT_RAW (RC_CHAN); SCALED_PRESSURE2, the external depth
  sensor (RAW_SENS). MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval us: > 0 sets,
  0 default, -1 off; whole ms within 1 ms..60 s) changes one message's rate; a message the
  emulator does not send is FAILED with STATUSTEXT "No ap_message for mavlink id (N)"
  (GCS_Common.cpp ``set_message_interval``, ``set_mavlink_message_id_interval``).
- GLOBAL_POSITION_INT (``ArduSub/GCS_Mavlink.cpp`` ``global_position_int_alt`` /
  ``_relative_alt``): ``alt`` and ``relative_alt`` are the altitude in mm, i.e. -depth; lat and
  lon are 0 here (no GPS under water; the emulator sets no EKF origin).
- The mount (``libraries/AP_Mount/AP_Mount_Backend.cpp`` ``handle_command_do_mount_control``):
  MAV_CMD_DO_MOUNT_CONTROL with param7 = MAV_MOUNT_MODE_MAVLINK_TARGETING (2) sets the pitch target
  to param1 degrees (FAILED with "invalid angle targets" beyond +-90); RETRACT and NEUTRAL set the
  target to 0; the target is limited to MNT1_PITCH_MIN..MAX (here the head's mechanical limits).
  "CamTilt" is what ArduSub reports (``send_info``): ``1 - (servo_norm / 2 + 0.5)``, the tilt
  servo's position as 0..1 (1 at MNT1_PITCH_MIN, 0 at MNT1_PITCH_MAX), not an angle:
  :func:`cam_tilt_value` and :func:`cam_tilt_to_pitch_deg` convert.

Frames: the emulator publishes the simulator's W state as NED by ``W = (n, -e, -d)``
(:func:`core.io.ardusub.world_to_ned`), so the topside's W is the simulator's W; attitude as FRD in
NED (:func:`core.io.ardusub.frd_to_flu_euler` is its own inverse).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.config import Config
from core.control.rov_model import thrusts_to_wrench
from core.io.ardusub import (
    MODES,
    NEUTRAL,
    RC_TRIM_US,
    Sticks,
    frd_to_flu_euler,
    frd_to_flu_vector,
    mode_name,
    sticks_to_rc,
    world_to_ned,
)
from core.types import Odometry, ThrustCommand
from sim.emulator.mixing import (
    FV_CPLNG_K_DEFAULT,
    MotorInputs,
    mix_vectored,
    motor_pwm,
    motors_to_thrusters,
    pwm_to_thrust,
    rc_norm,
)

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks MAVLink 2 from this when it loads a dialect
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = [
    "DEFAULT_PARAMS",
    "POSITION_MODES",
    "STREAM_OF_MESSAGE",
    "ArduSubEmulator",
    "EmulatorOutput",
    "cam_tilt_to_pitch_deg",
    "cam_tilt_value",
]

log = logging.getLogger(__name__)

MAV = mavlink2

POSITION_MODES = frozenset({MODES["GUIDED"], MODES["AUTO"], MODES["POSHOLD"], MODES["CIRCLE"]})
"""The modes whose ``requires_GPS()`` is true (``ArduSub/mode.h``): refused without a position."""

# failsafe actions (ArduSub/Parameters.cpp @Values)
FS_PILOT_DISABLED, FS_PILOT_WARN, FS_PILOT_DISARM = 0, 1, 2
FS_GCS_DISABLED, FS_GCS_WARN, FS_GCS_DISARM, FS_GCS_HOLD, FS_GCS_SURFACE = 0, 1, 2, 3, 4

DEFAULT_PARAMS: dict[str, float] = {
    "MAV_GCS_SYSID": 255.0,
    "FS_PILOT_INPUT": float(FS_PILOT_DISARM),
    "FS_PILOT_TIMEOUT": 3.0,
    "FS_GCS_ENABLE": float(FS_GCS_DISARM),
    "FS_GCS_TIMEOUT": 5.0,
    "JS_GAIN_DEFAULT": 0.5,
    "JS_GAIN_MIN": 0.25,
    "JS_GAIN_MAX": 1.0,
    "JS_THR_GAIN": 1.0,
    "MOT_FV_CPLNG_K": FV_CPLNG_K_DEFAULT,
    "SR0_RAW_SENS": 2.0,
    "SR0_EXT_STAT": 2.0,
    "SR0_RC_CHAN": 2.0,
    "SR0_POSITION": 3.0,
    "SR0_EXTRA1": 10.0,
    "SR0_EXTRA2": 10.0,
    "SR0_EXTRA3": 3.0,
}
"""ArduSub's defaults for what the emulator models (sources in the module docstring). Also taken:
SYSID_MYGCS (the older name of MAV_GCS_SYSID), MNT1_PITCH_MIN / MNT1_PITCH_MAX (deg; default: the
head's mechanical limits ``pantilt.mech_min_deg`` / ``mech_max_deg``)."""

_PARAM_ALIASES = {"SYSID_MYGCS": "MAV_GCS_SYSID"}

STREAM_OF_MESSAGE: dict[str, str] = {
    "SCALED_PRESSURE2": "SR0_RAW_SENS",
    "SYS_STATUS": "SR0_EXT_STAT",
    "NAMED_VALUE_FLOAT": "SR0_EXT_STAT",
    "SERVO_OUTPUT_RAW": "SR0_RC_CHAN",
    "GLOBAL_POSITION_INT": "SR0_POSITION",
    "LOCAL_POSITION_NED": "SR0_POSITION",
    "ATTITUDE": "SR0_EXTRA1",
    "VFR_HUD": "SR0_EXTRA2",
    "SYSTEM_TIME": "SR0_EXTRA3",
}
"""The stream each periodic message belongs to (GCS_MAVLink_Parameters.cpp); HEARTBEAT is 1 Hz."""

_MESSAGE_IDS: dict[str, int] = {
    "HEARTBEAT": MAV.MAVLINK_MSG_ID_HEARTBEAT,
    "SCALED_PRESSURE2": MAV.MAVLINK_MSG_ID_SCALED_PRESSURE2,
    "SYS_STATUS": MAV.MAVLINK_MSG_ID_SYS_STATUS,
    "NAMED_VALUE_FLOAT": MAV.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
    "SERVO_OUTPUT_RAW": MAV.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "GLOBAL_POSITION_INT": MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "LOCAL_POSITION_NED": MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE": MAV.MAVLINK_MSG_ID_ATTITUDE,
    "VFR_HUD": MAV.MAVLINK_MSG_ID_VFR_HUD,
    "SYSTEM_TIME": MAV.MAVLINK_MSG_ID_SYSTEM_TIME,
}

_WATER_DENSITY_KG_M3 = 1000.0  # BARO_SPEC_GRAV default 1.0: fresh water
_SURFACE_PRESSURE_PA = 101325.0
_GRAVITY_M_S2 = 9.80665
_WATER_TEMPERATURE_C = 18.0
_MAX_MESSAGES_PER_SERVICE = 2000
_GCS_WARN_EVERY_S = 30.0
_DEPTH_HOLD_KP = 1.5  # throttle (-1..1) per metre of depth error (ours, for ALT_HOLD)
_DEPTH_HOLD_KD = 2.0  # throttle per m/s of vertical speed error (ours)
_THROTTLE_DEADZONE_US = 100.0  # THR_DZ default (ArduSub/config.h THR_DZ_DEFAULT)
_PILOT_CLIMB_M_S = 0.5  # climb rate at full throttle stick in ALT_HOLD (ours)


def cam_tilt_value(pitch_deg: float, *, pitch_min_deg: float, pitch_max_deg: float) -> float:
    """ArduSub's NAMED_VALUE_FLOAT "CamTilt" for a mount pitch (``ArduSub/GCS_Mavlink.cpp``
    ``send_info``: ``1 - (servo_norm / 2 + 0.5)``, the servo's normalised output over the mount's
    pitch range): 1 at ``pitch_min_deg``, 0 at ``pitch_max_deg``."""
    lo, hi = float(pitch_min_deg), float(pitch_max_deg)
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"pitch range: need finite min < max, got {pitch_min_deg}..{pitch_max_deg}")
    pitch = min(max(float(pitch_deg), lo), hi)
    norm = 2.0 * (pitch - lo) / (hi - lo) - 1.0
    return 1.0 - (norm / 2.0 + 0.5)


def cam_tilt_to_pitch_deg(value: float, *, pitch_min_deg: float, pitch_max_deg: float) -> float:
    """The mount pitch [deg] that a "CamTilt" value (0..1) reports: the inverse of :func:`cam_tilt_value`."""
    lo, hi = float(pitch_min_deg), float(pitch_max_deg)
    v = float(value)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"CamTilt: must be in 0..1, got {value}")
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"pitch range: need finite min < max, got {pitch_min_deg}..{pitch_max_deg}")
    return hi - v * (hi - lo)


@dataclass(frozen=True)
class EmulatorOutput:
    """What one :meth:`ArduSubEmulator.service` call leaves for the simulator.

    ``thrust``: the six thrusters' forces (project order) and their equivalent generalised force
    ``u``; zeros when disarmed or neutral. ``mount_target_rad``: the mount's current pitch target
    (> 0 up), None until a mount command set one. ``events``: the log lines of this call."""

    thrust: ThrustCommand
    mount_target_rad: float | None
    events: list[str] = field(default_factory=list)


class ArduSubEmulator:
    """ArduSub over MAVLink 2 on ``url`` (pymavlink: "udpout:HOST:PORT", "udpin:HOST:PORT",
    "tcp:HOST:PORT"), as system ``system_id``, component 1 (MAV_COMP_ID_AUTOPILOT1).

    ``params`` override :data:`DEFAULT_PARAMS` (unknown names raise ValueError).
    ``position_estimate``: whether the vehicle has a position (DVL): without one there is no
    LOCAL_POSITION_NED and the position modes are refused. ``clock`` gives the boot time that
    ``time_boot_ms`` counts from; ``service``'s ``now_s`` must be on the same clock."""

    def __init__(
        self,
        *,
        url: str = "udpout:127.0.0.1:14550",
        config: Config,
        system_id: int = 1,
        params: Mapping[str, float] | None = None,
        position_estimate: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ):
        if isinstance(system_id, bool) or not isinstance(system_id, int) or not 1 <= system_id <= 255:
            raise ValueError(f"system_id: must be an integer in 1..255, got {system_id!r}")
        if not isinstance(url, str) or not url:
            raise ValueError(f"url: expected a pymavlink connection string, got {url!r}")
        self.config = config
        self.system_id = system_id
        self.position_estimate = bool(position_estimate)
        self.thruster_max_n = float(config.rov.thruster_max_n)
        self.params: dict[str, float] = dict(DEFAULT_PARAMS)
        self.params["MNT1_PITCH_MIN"] = float(config.pantilt.mech_min_deg)
        self.params["MNT1_PITCH_MAX"] = float(config.pantilt.mech_max_deg)
        for name, value in (params or {}).items():
            key = _PARAM_ALIASES.get(str(name).upper(), str(name).upper())
            if key not in self.params:
                raise ValueError(f"params: unknown parameter {name!r} (known: {', '.join(sorted(self.params))})")
            v = float(value)
            if not math.isfinite(v):
                raise ValueError(f"params: {name} must be finite, got {value}")
            self.params[key] = v
        if self.params["MNT1_PITCH_MAX"] <= self.params["MNT1_PITCH_MIN"]:
            raise ValueError("params: MNT1_PITCH_MAX must be above MNT1_PITCH_MIN")
        # init_joystick (joystick.cpp): the gain starts at JS_GAIN_DEFAULT within MIN..MAX and 0.1..1
        g = min(max(self.params["JS_GAIN_DEFAULT"], self.params["JS_GAIN_MIN"]), self.params["JS_GAIN_MAX"])
        self.pilot_gain = min(max(g, 0.1), 1.0)

        self._clock = clock
        self._boot_s = float(clock())
        self.armed = False
        self.mode = MODES["MANUAL"]
        self.counts: dict[str, int] = {
            "manual_control": 0,
            "rc_override": 0,
            "foreign_sysid": 0,
            "wrong_target": 0,
            "gcs_heartbeat": 0,
            "command_long": 0,
            "set_mode": 0,
            "refused": 0,
            "bad_data": 0,
            "receive_errors": 0,
            "sent": 0,
        }
        self.manual_control_arrivals_s: list[float] = []
        self.log: list[str] = []
        self._events: list[str] = []
        self._sticks = NEUTRAL
        self._rc = np.full(6, float(RC_TRIM_US))  # RC overrides of channels 1..6 [us]
        self._last_service_s: float | None = None
        self._last_pilot_input_s: float | None = None  # failsafe.last_pilot_input_ms (0 at boot)
        self._gcs_last_seen_s: float | None = None  # sysid_mygcs_last_seen_time_ms (0 = never)
        self._failsafe_pilot = False
        self._failsafe_gcs = False
        self._last_gcs_warn_s: float | None = None
        self._hold_depth_m: float | None = None
        self._mount_target_deg: float | None = None
        self._pwm = np.full(6, 1500, dtype=int)
        self._intervals_s: dict[str, float | None] = {}
        self._next_due_s: dict[str, float] = {}
        for name in _MESSAGE_IDS:
            self._intervals_s[name] = self._default_interval_s(name)
        self._state = np.zeros(12)
        self._odometry: Odometry | None = None
        self._tilt_rad = 0.0
        self._battery_v = 15.8
        self._now_s = self._boot_s
        self._closed = False
        self.conn: Any = mavutil.mavlink_connection(
            url, source_system=system_id, source_component=1, dialect="ardupilotmega"
        )
        # MAVLink 2 whatever dialect module mavutil picked: our own encoder on its socket
        self.conn.mav = MAV.MAVLink(self.conn, srcSystem=system_id, srcComponent=1)
        self.conn.mav.robust_parsing = True
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False

    # ------------------------------------------------------------------ public

    @property
    def gcs_system_id(self) -> int:
        return int(self.params["MAV_GCS_SYSID"])

    @property
    def sticks(self) -> Sticks:
        """The last accepted MANUAL_CONTROL's sticks (neutral after the pilot-input failsafe)."""
        return self._sticks

    @property
    def pwm_us(self) -> np.ndarray:
        """The six motor PWMs [us] (ArduSub's motors 1..6) of the last service call."""
        return self._pwm.copy()

    def interval_s(self, message: str) -> float | None:
        """The current send interval [s] of a periodic message (None = not sent)."""
        return self._intervals_s[message]

    def service(
        self,
        now_s: float,
        *,
        state: np.ndarray,
        odometry: Odometry | None,
        tilt_rad: float,
        battery_v: float = 15.8,
    ) -> EmulatorOutput:
        """Receive everything waiting, act on it, run the failsafes, send the telemetry that is
        due, and return the thrust. ``state`` (12,) is the simulator's true state (eta in W, nu
        in B); ``odometry`` the latest noisy odometry (the vehicle's navigation estimate; None:
        none yet); ``tilt_rad`` the head's angle. Never blocks; never raises for what arrives."""
        if self._closed:
            raise RuntimeError("ArduSubEmulator: service() after close()")
        now = float(now_s)
        if not math.isfinite(now):
            raise ValueError(f"now_s: must be finite, got {now_s}")
        x = np.asarray(state, dtype=float)
        if x.shape != (12,) or not np.all(np.isfinite(x)):
            raise ValueError(f"state: expected 12 finite values, got shape {x.shape}")
        if odometry is not None and not isinstance(odometry, Odometry):
            raise ValueError(f"odometry: expected Odometry or None, got {type(odometry).__name__}")
        tilt = float(tilt_rad)
        if not math.isfinite(tilt):
            raise ValueError(f"tilt_rad: must be finite, got {tilt_rad}")
        self._now_s = now
        self._state = x
        self._odometry = odometry
        self._tilt_rad = tilt
        self._battery_v = float(battery_v) if math.isfinite(float(battery_v)) else 0.0
        self._events = []

        self._receive(now)
        self._failsafe_pilot_input_check(now)
        self._failsafe_gcs_check(now)
        thrusts = self._run_motors(x)
        self._send_due(now)
        wrench = thrusts_to_wrench(thrusts)
        u = np.array([wrench[0], wrench[1], wrench[2], wrench[5]])
        target = None if self._mount_target_deg is None else math.radians(self._mount_target_deg)
        return EmulatorOutput(ThrustCommand(now, u, thrusts), target, list(self._events))

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.conn.close()
        except OSError as exc:  # pragma: no cover - closing a socket hardly fails
            log.warning("ardusub emulator: closing the link: %s", exc)

    # ------------------------------------------------------------------ receiving

    def _receive(self, now: float) -> None:
        """Read every waiting datagram (or stream chunk) and act on each message in it. On UDP a
        datagram carries whole packets, so a packet left incomplete by bad bytes is dropped at
        the next datagram instead of swallowing good packets after it."""
        udp = isinstance(self.conn, mavutil.mavudp)
        mav = self.conn.mav
        for _ in range(_MAX_MESSAGES_PER_SERVICE):
            try:
                data = self.conn.recv()
            except OSError as exc:
                self.counts["receive_errors"] += 1
                log.debug("ardusub emulator: receive: %s", exc)
                return
            if not data:
                return
            if udp and mav.buf_len() > 0:
                self.counts["bad_data"] += 1  # the rest of a broken packet
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
            try:
                messages = mav.parse_buffer(data) or []
            except Exception as exc:  # pymavlink raises on what it cannot decode
                self.counts["bad_data"] += 1
                log.debug("ardusub emulator: parse: %s", exc)
                continue
            for msg in messages:
                try:
                    self._handle(msg, now)
                except Exception as exc:  # nothing that arrives may stop the vehicle
                    self.counts["receive_errors"] += 1
                    log.warning("ardusub emulator: handling %s: %s", msg.get_type(), exc)

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counts["bad_data"] += 1
            return
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if src == self.gcs_system_id:
                self.counts["gcs_heartbeat"] += 1
                self._gcs_last_seen_s = now
            return
        if kind == "MANUAL_CONTROL":
            if src != self.gcs_system_id:
                self.counts["foreign_sysid"] += 1
                return
            if msg.target != self.system_id:
                self.counts["wrong_target"] += 1
                return
            self._manual_control(msg, now)
            return
        if kind == "RC_CHANNELS_OVERRIDE":
            if src != self.gcs_system_id:
                self.counts["foreign_sysid"] += 1
                return
            if msg.target_system != self.system_id:
                self.counts["wrong_target"] += 1
                return
            self.counts["rc_override"] += 1
            for i in range(6):
                value = int(getattr(msg, f"chan{i + 1}_raw"))
                if value == 0xFFFF:  # "ignore this field" (MAVLink; GCS_Common.cpp)
                    continue
                # 0 releases the override: with no RC receiver the channel reads neutral here
                self._rc[i] = RC_TRIM_US if value == 0 else min(max(value, 1100), 1900)
            self._pilot_input(now)
            return
        if kind == "COMMAND_LONG":
            if msg.target_system not in (0, self.system_id):
                self.counts["wrong_target"] += 1
                return
            self.counts["command_long"] += 1
            self._command_long(msg, now)
            return
        if kind == "SET_MODE":
            if msg.target_system != self.system_id:
                self.counts["wrong_target"] += 1
                return
            self.counts["set_mode"] += 1
            result = self._set_mode_common(int(msg.base_mode), int(msg.custom_mode), now)
            self._ack(MAV.MAVLINK_MSG_ID_SET_MODE, result, msg)
            return

    def _pilot_input(self, now: float) -> None:
        self._last_pilot_input_s = now
        self._gcs_last_seen_s = now  # "a RC override message is considered to be a 'heartbeat'"

    def _manual_control(self, msg: Any, now: float) -> None:
        try:
            sticks = Sticks(
                x=min(max(int(msg.x), -1000), 1000),
                y=min(max(int(msg.y), -1000), 1000),
                z=min(max(int(msg.z), 0), 1000),
                r=min(max(int(msg.r), -1000), 1000),
            )
        except ValueError:
            sticks = NEUTRAL
        self.counts["manual_control"] += 1
        self.manual_control_arrivals_s.append(now)
        self._sticks = sticks
        rc = sticks_to_rc(sticks, gain=self.pilot_gain, throttle_gain=self.params["JS_THR_GAIN"])
        self._rc[:] = [RC_TRIM_US, RC_TRIM_US, rc["throttle"], rc["yaw"], rc["forward"], rc["lateral"]]
        self._pilot_input(now)

    # ------------------------------------------------------------------ commands

    def _ack(self, command: int, result: int, msg: Any) -> None:
        if result != MAV.MAV_RESULT_ACCEPTED:
            self.counts["refused"] += 1
        self._send(
            lambda: self.conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    def _command_long(self, msg: Any, now: float) -> None:
        cmd = int(msg.command)
        if cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            p1 = float(msg.param1)
            if p1 == 1.0:
                self._arm(now)
                result = MAV.MAV_RESULT_ACCEPTED
            elif p1 == 0.0:
                self._disarm(now, "GCS command")
                result = MAV.MAV_RESULT_ACCEPTED
            else:
                result = MAV.MAV_RESULT_UNSUPPORTED
        elif cmd == MAV.MAV_CMD_DO_SET_MODE:
            result = self._set_mode_common(int(msg.param1), int(msg.param2), now)
        elif cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(msg.param1, msg.param2, now)
        elif cmd == MAV.MAV_CMD_DO_MOUNT_CONTROL:
            result = self._mount_control(msg, now)
        else:
            result = MAV.MAV_RESULT_UNSUPPORTED
        self._ack(cmd, result, msg)

    def _arm(self, now: float) -> None:
        if self.armed:
            return
        self.armed = True
        self._note(now, "armed")
        self._statustext(MAV.MAV_SEVERITY_INFO, "Arming motors")

    def _disarm(self, now: float, why: str) -> None:
        if not self.armed:
            return
        self.armed = False
        self._note(now, f"disarmed ({why})")
        self._statustext(MAV.MAV_SEVERITY_INFO, "Disarming motors")

    def _set_mode_common(self, base_mode: int, custom_mode: int, now: float) -> int:
        if not base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return int(MAV.MAV_RESULT_DENIED)  # "supported but has invalid parameters"
        return int(
            MAV.MAV_RESULT_ACCEPTED if self._set_mode(custom_mode, now, "GCS command") else MAV.MAV_RESULT_FAILED
        )

    def _set_mode(self, mode: int, now: float, why: str) -> bool:
        """``Sub::set_mode`` (ArduSub/mode.cpp)."""
        if mode == self.mode:
            return True
        if mode not in MODES.values():
            self._statustext(MAV.MAV_SEVERITY_WARNING, f"No such mode {mode}")
            return False
        if mode in POSITION_MODES and not self.position_estimate:
            self._statustext(MAV.MAV_SEVERITY_WARNING, f"Mode change failed: {mode_name(mode)} requires position")
            return False
        old = self.mode
        self.mode = mode
        self._hold_depth_m = None
        # ArduSub announces a mode change by the HEARTBEAT it sends at once, not by a STATUSTEXT
        self._note(now, f"mode {mode_name(old)} -> {mode_name(mode)} ({why})")
        self._send_message("HEARTBEAT", now)  # set_mode sends one at once, besides the 1 Hz ones
        return True

    def _set_message_interval(self, message_id: float, interval_us: float, now: float) -> int:
        """``GCS_MAVLINK::set_message_interval`` (GCS_Common.cpp): 0 = the default rate, -1 = off,
        else the interval in whole milliseconds within 1 ms..60 s; a message id the vehicle does
        not schedule is FAILED with "No ap_message for mavlink id (N)"."""
        names = {v: k for k, v in _MESSAGE_IDS.items()}
        mid = int(message_id) if math.isfinite(float(message_id)) else -1
        interval = float(interval_us)
        if mid not in names or not math.isfinite(interval):
            self._statustext(MAV.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({mid})")
            return int(MAV.MAV_RESULT_FAILED)
        name = names[mid]
        if interval == 0:
            self._intervals_s[name] = self._default_interval_s(name)
        elif interval == -1 or interval < 0:
            self._intervals_s[name] = None
        else:
            self._intervals_s[name] = min(max(int(interval) // 1000, 1), 60000) * 1e-3
        self._next_due_s[name] = now
        return int(MAV.MAV_RESULT_ACCEPTED)

    def _mount_control(self, msg: Any, now: float) -> int:
        mode = int(msg.param7)
        if mode == MAV.MAV_MOUNT_MODE_MAVLINK_TARGETING:
            pitch, roll, yaw = float(msg.param1), float(msg.param2), float(msg.param3)
            if (
                not all(math.isfinite(v) for v in (pitch, roll, yaw))
                or abs(pitch) > 90
                or abs(roll) > 180
                or abs(yaw) > 360
            ):
                self._statustext(MAV.MAV_SEVERITY_WARNING, "Mount: invalid angle targets")
                return int(MAV.MAV_RESULT_FAILED)
            lo, hi = self.params["MNT1_PITCH_MIN"], self.params["MNT1_PITCH_MAX"]
            self._mount_target_deg = min(max(pitch, lo), hi)
            return int(MAV.MAV_RESULT_ACCEPTED)
        if mode in (MAV.MAV_MOUNT_MODE_RETRACT, MAV.MAV_MOUNT_MODE_NEUTRAL):
            self._mount_target_deg = 0.0
            return int(MAV.MAV_RESULT_ACCEPTED)
        if mode in (MAV.MAV_MOUNT_MODE_RC_TARGETING, MAV.MAV_MOUNT_MODE_HOME_LOCATION):
            return int(MAV.MAV_RESULT_ACCEPTED)
        return int(MAV.MAV_RESULT_UNSUPPORTED)

    # ------------------------------------------------------------------ failsafes

    def _failsafe_pilot_input_check(self, now: float) -> None:
        """``Sub::failsafe_pilot_input_check`` (ArduSub/failsafe.cpp)."""
        action = int(self.params["FS_PILOT_INPUT"])
        if action == FS_PILOT_DISABLED:
            self._failsafe_pilot = False
            return
        last = self._boot_s if self._last_pilot_input_s is None else self._last_pilot_input_s
        if now < last + self.params["FS_PILOT_TIMEOUT"]:
            self._failsafe_pilot = False
            return
        if self._failsafe_pilot:
            return
        self._failsafe_pilot = True
        self._note(now, "failsafe: lost manual control")
        self._statustext(MAV.MAV_SEVERITY_CRITICAL, "Lost manual control")
        self._sticks = NEUTRAL  # set_neutral_controls()
        self._rc[:] = RC_TRIM_US
        if action == FS_PILOT_DISARM:
            self._disarm(now, "pilot input failsafe")

    def _failsafe_gcs_check(self, now: float) -> None:
        """``Sub::failsafe_gcs_check`` (ArduSub/failsafe.cpp)."""
        action = int(self.params["FS_GCS_ENABLE"])
        if action == FS_GCS_DISABLED or self._gcs_last_seen_s is None:
            return
        if now - self._gcs_last_seen_s < self.params["FS_GCS_TIMEOUT"]:
            self._failsafe_gcs = False
            return
        if self._last_gcs_warn_s is None or now - self._last_gcs_warn_s > _GCS_WARN_EVERY_S:
            self._last_gcs_warn_s = now
            self._statustext(MAV.MAV_SEVERITY_WARNING, f"MYGCS: {self.gcs_system_id}, heartbeat lost")
        if self._failsafe_gcs or not self.armed:
            return
        self._failsafe_gcs = True
        self._note(now, "failsafe: GCS heartbeat lost")
        if action == FS_GCS_DISARM:
            self._disarm(now, "GCS failsafe")
        elif action == FS_GCS_HOLD:
            if not self._set_mode(MODES["ALT_HOLD"], now, "GCS failsafe"):
                self._disarm(now, "GCS failsafe, depth hold failed")
        elif action == FS_GCS_SURFACE and not self._set_mode(MODES["SURFACE"], now, "GCS failsafe"):
            self._disarm(now, "GCS failsafe, surface failed")

    # ------------------------------------------------------------------ motors

    def _run_motors(self, x: np.ndarray) -> np.ndarray:
        dt = 0.0 if self._last_service_s is None else max(0.0, self._now_s - self._last_service_s)
        self._last_service_s = self._now_s
        if not self.armed:
            self._pwm = np.full(6, 1500, dtype=int)
            self._hold_depth_m = None
            return np.zeros(6)
        inputs = self._mode_inputs(x, dt)
        outputs = mix_vectored(inputs, fv_coupling=self.params["MOT_FV_CPLNG_K"])
        self._pwm = motor_pwm(outputs, armed=True)
        return motors_to_thrusters(pwm_to_thrust(self._pwm, thruster_max_n=self.thruster_max_n))

    def _mode_inputs(self, x: np.ndarray, dt: float) -> MotorInputs:
        """The motor inputs of the current mode from the RC channels (1 pitch, 2 roll, 3 throttle,
        4 yaw, 5 forward, 6 lateral; ``joystick.cpp``)."""
        if self.mode in POSITION_MODES or self.mode == MODES["SURFACE"]:
            return MotorInputs()  # the emulator flies no missions: it holds still
        pitch, roll, throttle_us, yaw, forward, lateral = self._rc
        throttle = rc_norm(throttle_us)
        if self.mode == MODES["ALT_HOLD"]:
            throttle = self._depth_hold(x, throttle_us, dt)
        return MotorInputs(
            roll=rc_norm(roll),
            pitch=rc_norm(pitch),
            yaw=rc_norm(yaw),
            throttle=throttle,
            forward=rc_norm(forward),
            lateral=rc_norm(lateral),
        )

    def _depth_hold(self, x: np.ndarray, throttle_us: float, dt: float) -> float:
        """ALT_HOLD's vertical control (``ArduSub/mode_althold.cpp`` ``control_depth``): the
        throttle channel asks for a climb rate, zero within THR_DZ (100 us) of mid stick, so the
        target depth stays put; the emulator's PD loop on the true depth stands in for ArduSub's
        position controller (gains and the full-stick climb rate are ours)."""
        depth_m = -float(x[2])
        if self._hold_depth_m is None:
            self._hold_depth_m = depth_m
        offset_us = float(throttle_us) - RC_TRIM_US
        climb_m_s = 0.0
        if abs(offset_us) > _THROTTLE_DEADZONE_US:
            excess = (abs(offset_us) - _THROTTLE_DEADZONE_US) / (400.0 - _THROTTLE_DEADZONE_US)
            climb_m_s = math.copysign(min(excess, 1.0) * _PILOT_CLIMB_M_S, offset_us)
        self._hold_depth_m = max(0.0, self._hold_depth_m - climb_m_s * dt)
        climb_now_m_s = float(self._world_velocity(x)[2])
        throttle = _DEPTH_HOLD_KP * (depth_m - self._hold_depth_m) + _DEPTH_HOLD_KD * (climb_m_s - climb_now_m_s)
        return min(max(throttle, -1.0), 1.0)

    # ------------------------------------------------------------------ telemetry

    def _default_interval_s(self, name: str) -> float | None:
        if name == "HEARTBEAT":
            return 1.0
        rate = self.params[STREAM_OF_MESSAGE[name]]
        return None if rate <= 0 else 1.0 / rate

    def _send_due(self, now: float) -> None:
        for name, interval in self._intervals_s.items():
            if interval is None:
                continue
            if name == "LOCAL_POSITION_NED" and not self.position_estimate:
                continue
            due = self._next_due_s.get(name, now)
            if now < due:
                continue
            self._next_due_s[name] = due + interval if now - due < interval else now + interval
            self._send_message(name, now)

    def _time_boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._boot_s) * 1000.0) & 0xFFFFFFFF

    def _world_velocity(self, x: np.ndarray) -> np.ndarray:
        phi, theta, psi = x[3], x[4], x[5]
        cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
        rot = np.array(
            [
                [ct * cp, -cf * sp + sf * st * cp, sf * sp + cf * st * cp],
                [ct * sp, cf * cp + sf * st * sp, -sf * cp + cf * st * sp],
                [-st, sf * ct, cf * ct],
            ]
        )
        out: np.ndarray = rot @ x[6:9]
        return out

    def _nav_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(position W, euler (phi, theta, psi) of B in W, world velocity W, body rates B) as the
        vehicle's navigation sees them: the odometry where there is one, else the truth."""
        x = self._state
        position = x[0:3].copy()
        euler = x[3:6].copy()
        velocity = self._world_velocity(x)
        rates = x[9:12].copy()
        odo = self._odometry
        if odo is not None:
            position = np.asarray(odo.pose.position_m, dtype=float)
            w, qx, qy, qz = (float(v) for v in odo.pose.quaternion_wxyz)
            euler = np.array(
                [
                    math.atan2(2 * (w * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy)),
                    math.asin(max(-1.0, min(1.0, 2 * (w * qy - qz * qx)))),
                    math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)),
                ]
            )
            state = x.copy()
            state[3:6] = euler
            state[6:9] = odo.twist.linear_m_s
            velocity = self._world_velocity(state)
            rates = np.asarray(odo.twist.angular_rad_s, dtype=float)
        return position, euler, velocity, rates

    def _send_message(self, name: str, now: float) -> None:
        mav = self.conn.mav
        t_ms = self._time_boot_ms(now)
        position, euler, velocity, rates = self._nav_state()
        ned = world_to_ned(position)
        ned_velocity = world_to_ned(velocity)
        depth_m = -float(self._state[2])  # the depth sensor measures the true depth
        if name == "HEARTBEAT":
            base = (
                MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
                | MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            )
            if self.mode in POSITION_MODES:
                base |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.armed:
                base |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
            if self._failsafe_pilot or self._failsafe_gcs:
                status = MAV.MAV_STATE_CRITICAL
            else:
                status = MAV.MAV_STATE_ACTIVE if self.armed else MAV.MAV_STATE_STANDBY
            self._send(
                lambda: mav.heartbeat_send(
                    MAV.MAV_TYPE_SUBMARINE, MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status
                )
            )
        elif name == "ATTITUDE":
            roll, pitch, yaw = frd_to_flu_euler(*euler)  # its own inverse: B in W -> FRD in NED
            p, q, r = frd_to_flu_vector(rates)
            self._send(lambda: mav.attitude_send(t_ms, roll, pitch, yaw, p, q, r))
        elif name == "LOCAL_POSITION_NED":
            self._send(
                lambda: mav.local_position_ned_send(t_ms, *(float(v) for v in ned), *(float(v) for v in ned_velocity))
            )
        elif name == "GLOBAL_POSITION_INT":
            alt_mm = round(-depth_m * 1000.0)
            heading_cdeg = round(math.degrees(-euler[2]) * 100.0) % 36000
            vel_cm = [round(v * 100.0) for v in ned_velocity]
            self._send(lambda: mav.global_position_int_send(t_ms, 0, 0, alt_mm, alt_mm, *vel_cm, heading_cdeg))
        elif name == "VFR_HUD":
            heading = round(math.degrees(-euler[2])) % 360
            speed = float(np.linalg.norm(velocity[0:2]))
            throttle = round(100.0 * _inputs_throttle(self._pwm))
            self._send(lambda: mav.vfr_hud_send(speed, speed, heading, throttle, -depth_m, float(velocity[2])))
        elif name == "SCALED_PRESSURE2":
            pressure_pa = _SURFACE_PRESSURE_PA + _WATER_DENSITY_KG_M3 * _GRAVITY_M_S2 * max(depth_m, 0.0)
            self._send(
                lambda: mav.scaled_pressure2_send(t_ms, pressure_pa / 100.0, 0.0, int(_WATER_TEMPERATURE_C * 100), 0)
            )
        elif name == "SYS_STATUS":
            sensors = (
                MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | MAV.MAV_SYS_STATUS_AHRS
            )
            voltage_mv = int(min(max(self._battery_v, 0.0), 65.0) * 1000.0)
            self._send(lambda: mav.sys_status_send(sensors, sensors, sensors, 0, voltage_mv, -1, -1, 0, 0, 0, 0, 0, 0))
        elif name == "SERVO_OUTPUT_RAW":
            pwm = [int(v) for v in self._pwm] + [0] * 10
            self._send(lambda: mav.servo_output_raw_send((t_ms * 1000) & 0xFFFFFFFF, 0, *pwm))
        elif name == "NAMED_VALUE_FLOAT":
            tilt = cam_tilt_value(
                math.degrees(self._tilt_rad),
                pitch_min_deg=self.params["MNT1_PITCH_MIN"],
                pitch_max_deg=self.params["MNT1_PITCH_MAX"],
            )
            values = (
                ("CamTilt", tilt),
                ("CamPan", 0.5),
                ("TetherTrn", 0.0),
                ("Lights1", 0.0),
                ("Lights2", 0.0),
                ("PilotGain", self.pilot_gain),
                ("InputHold", 0.0),
                ("RollPitch", 0.0),
            )
            for key, value in values:
                self._send(lambda k=key, v=value: mav.named_value_float_send(t_ms, k.encode("ascii"), float(v)))
        elif name == "SYSTEM_TIME":
            self._send(lambda: mav.system_time_send(int(time.time() * 1e6), t_ms))

    def _statustext(self, severity: int, text: str) -> None:
        self._send(lambda: self.conn.mav.statustext_send(severity, text.encode("ascii", "replace")[:50]))

    def _send(self, sender: Callable[[], object]) -> None:
        try:
            sender()
            self.counts["sent"] += 1
        except OSError as exc:  # a full buffer or no route: telemetry is best effort, as on UDP
            log.debug("ardusub emulator: send: %s", exc)

    def _note(self, now: float, text: str) -> None:
        line = f"{now - self._boot_s:9.3f} s {text}"
        self.log.append(line)
        self._events.append(line)
        log.info("ardusub emulator: %s", text)


def _inputs_throttle(pwm: np.ndarray) -> float:
    """The vertical motors' mean output (0..1 magnitude) for VFR_HUD's throttle [%]."""
    return float(min(1.0, abs(np.mean(pwm[4:6]) - 1500.0) / 400.0))
