"""The topside's MAVLink link to an ArduSub vehicle (pymavlink on a UDP or TCP socket).

One daemon thread owns the socket: it receives everything the vehicle sends, and it sends the
GCS HEARTBEAT at 1 Hz and MANUAL_CONTROL at ``[live] manual_control_hz`` all the time (neutral
sticks unless :meth:`MavlinkLink.send_sticks` gave others, and at once when they change), so
that the vehicle's pilot-input and GCS failsafes never fire while the topside runs. The session
loop calls :meth:`MavlinkLink.poll` for the measurements and events, and
:meth:`MavlinkLink.status` for a snapshot of the link.

The facts, from the sources:

- ArduSub takes MANUAL_CONTROL only from its GCS system id (``SYSID_MYGCS``, default 255) and
  with ``target`` its own id (``ArduSub/GCS_Mavlink.cpp``); our ids are ``[live]
  gcs_system_id`` / ``gcs_component_id``, the vehicle's ``vehicle_system_id``.
- HEARTBEAT: ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED`` is armed, ``custom_mode`` the mode
  (``ArduSub/GCS_Mavlink.cpp`` ``base_mode()``, ``custom_mode()``; names from pymavlink's
  ``mode_mapping_sub`` via :mod:`core.io.ardusub`).
- ``MAV_CMD_SET_MESSAGE_INTERVAL``: param1 the message id, param2 the interval in microseconds
  (``libraries/GCS_MAVLink/GCS_Common.cpp`` ``set_message_interval``), answered by COMMAND_ACK.
- LOCAL_POSITION_NED: position and velocity both in the local NED frame (``GCS_Common.cpp``
  ``send_local_position`` sends ``get_velocity_NED``), and not sent at all while the vehicle has
  no position estimate. ATTITUDE: Z-Y-X Euler angles of FRD in NED and the FRD body rates
  (``ArduSub`` ``send_attitude``: ``ahrs.roll, pitch, yaw`` and the gyro).
- NAMED_VALUE_FLOAT "CamTilt" is *not* an angle: ArduSub sends
  ``1 - (get_output_norm(k_mount_tilt) / 2 + 0.5)`` (``ArduSub/GCS_Mavlink.cpp`` ``send_info``),
  the tilt servo's output in 0..1, 0 at the top of the mount's range (``MNT1_PITCH_MAX``, in
  older firmware ``MNT_ANGMAX_TIL``) and 1 at the bottom (``MNT1_PITCH_MIN``). The link maps it
  linearly onto ``cam_tilt_range_deg``, which must be the vehicle's mount range (default: the
  project's head, ``[pantilt] mech_min_deg .. mech_max_deg``, which the emulator sets as its
  MNT1_PITCH_MIN / MAX). MOUNT_STATUS ``pointing_a`` (pitch in centidegrees, the
  ardupilotmega dialect) is an angle and is used as it is. "PilotGain" is the pilot gain.
- SYS_STATUS ``voltage_battery`` [mV] (UINT16_MAX: unknown) and ``battery_remaining`` [%] (-1:
  unknown); GLOBAL_POSITION_INT ``relative_alt`` [mm above home, the surface; 0 without a depth
  sensor]: depth = -relative_alt, preferred to LOCAL_POSITION_NED's z (the EKF origin's); ``hdg``
  [cdeg].
- MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm, 0 disarm), MAV_CMD_DO_SET_MODE (param1
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 the custom mode), MAV_CMD_DO_MOUNT_CONTROL (param1
  pitch in degrees, param7 MAV_MOUNT_MODE_MAVLINK_TARGETING): the ardupilotmega dialect's
  ``common.xml``; ``libraries/AP_Mount/AP_Mount_Backend.cpp`` takes param1 as degrees and
  rejects a pitch beyond +-90 degrees as centidegrees sent by mistake.

Frames (docs/architecture.md): W = (n, -e, -d) on the vehicle's NED origin, B = FLU; the
conversions are :mod:`core.io.ardusub`'s. Every message is stamped ``clock()`` at arrival;
``time_boot_ms`` is not used as a stamp.

Commands (arm, mode, mount) go out at once or not at all: with no vehicle on the link yet they
are refused (a ``refused`` event), never kept for later; one that gets no COMMAND_ACK within 2 s
is reported (``no_ack``).

Bad input never raises out of the thread: a message from another system id, non-finite
telemetry, a value out of its range, bytes that are not MAVLink, and a COMMAND_ACK that refuses
a command are each counted in ``LinkStatus.bad`` by reason and reported as a ``VehicleEvent``
(at most one event per reason and second while a flood lasts; the counts are exact).

pymavlink has no type hints: its connection and messages are ``Any`` here, and everything that
leaves this module is typed.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, ClassVar

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from core.config import LiveConfig, PanTiltConfig
from core.geometry import quat_from_euler, quat_to_matrix
from core.io.ardusub import (
    NEUTRAL,
    Sticks,
    frd_to_flu_euler,
    frd_to_flu_vector,
    mode_name,
    mode_number,
    ned_to_world,
)
from core.types import Odometry, Pose, TiltAngle, Twist, VehicleEvent

__all__ = [
    "LinkMessage",
    "LinkStatus",
    "MavlinkLink",
    "attitude_to_world",
    "cam_tilt_to_deg",
    "odometry_from_ned",
]

log = logging.getLogger(__name__)

LinkMessage = Odometry | TiltAngle | VehicleEvent

URL_SCHEMES = ("udpin:", "udpout:", "tcp:")
HEARTBEAT_PERIOD_S = 1.0
RATE_WINDOW_S = 5.0
STATUSTEXT_KEPT = 20
MANUAL_CONTROL_KEPT = 20_000
POLL_KEPT = 10_000  # messages poll() keeps when nobody polls (about 3 minutes of telemetry)
BAD_EVENT_EVERY_S = 1.0
ACK_TIMEOUT_S = 2.0
TCP_RETRY_MIN_S = 0.2
TCP_RETRY_MAX_S = 2.0
TCP_CONNECT_TIMEOUT_S = 0.5
_UINT16_MAX = 65535


def attitude_to_world(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of B (FLU) in W (NWU) of an ArduSub ATTITUDE (Z-Y-X Euler
    of FRD in NED)."""
    q: np.ndarray = quat_from_euler(*frd_to_flu_euler(roll_rad, pitch_rad, yaw_rad))
    return q


def odometry_from_ned(
    t_s: float,
    *,
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    euler_frd_rad: tuple[float, float, float],
    rates_frd_rad_s: np.ndarray,
) -> Odometry:
    """An :class:`Odometry` in the project's frames of LOCAL_POSITION_NED (position and velocity
    in NED) and ATTITUDE (Euler angles of FRD in NED, body rates in FRD).

    The pose is ``(ned_to_world(p), q_W_B)``; the twist is in B: the NED velocity turned into W
    and then into B with ``R_W_B^T``, and the body rates changed from FRD to FLU. Raises
    ValueError (naming the field) on non-finite input."""
    q = attitude_to_world(*euler_frd_rad)
    v_world = ned_to_world(np.asarray(velocity_ned_m_s, dtype=float))
    v_body = quat_to_matrix(q).T @ v_world
    return Odometry(
        float(t_s),
        Pose(ned_to_world(np.asarray(position_ned_m, dtype=float)), q),
        Twist(v_body, frd_to_flu_vector(np.asarray(rates_frd_rad_s, dtype=float))),
    )


def cam_tilt_to_deg(value: float, *, range_deg: tuple[float, float]) -> float:
    """The mount's pitch [deg] of ArduSub's NAMED_VALUE_FLOAT "CamTilt" (0 at the top of the
    mount's range, 1 at the bottom; ``ArduSub/GCS_Mavlink.cpp`` ``send_info``). ValueError for a
    value outside 0..1 (with a small tolerance for float rounding)."""
    v = float(value)
    if not (math.isfinite(v) and -1e-3 <= v <= 1.0 + 1e-3):
        raise ValueError(f"CamTilt: must be in 0..1 (the tilt servo's normalised output), got {value}")
    lo, hi = range_deg
    return float(hi - min(max(v, 0.0), 1.0) * (hi - lo))


@dataclass(frozen=True)
class LinkStatus:
    """A snapshot of the MAVLink link (every time in the link's clock, every rate over the last
    5 s). ``connected``: a vehicle HEARTBEAT came within ``[live] heartbeat_timeout_s``.
    ``drops``: MAVLink sequence gaps of the vehicle's messages. ``bad``: refused input by reason.
    ``last_ack``: (command, result) of the last COMMAND_ACK. ``statustext``: the last 20
    STATUSTEXT lines as "SEVERITY: text". ``position_ok``: LOCAL_POSITION_NED came within
    ``no_position_after_s`` (the vehicle has a position estimate). ``sticks``: what
    MANUAL_CONTROL carries now. ``attitude_wxyz``: the latest ATTITUDE as q_W_B (known without
    a position estimate too). Unknown values are None."""

    connected: bool = False
    heartbeat_age_s: float | None = None
    armed: bool = False
    mode: str = ""
    system_status: str = ""
    rates_hz: dict[str, float] = field(default_factory=dict)
    received: int = 0
    sent: int = 0
    drops: int = 0
    bad: dict[str, int] = field(default_factory=dict)
    depth_m: float | None = None
    heading_deg: float | None = None
    battery_v: float | None = None
    battery_pct: float | None = None
    pilot_gain: float = 0.5
    cam_tilt_deg: float | None = None
    last_ack: tuple[str, str] | None = None
    statustext: tuple[str, ...] = ()
    position_ok: bool = False
    sticks: Sticks = NEUTRAL
    attitude_wxyz: tuple[float, float, float, float] | None = None


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink2.enums.get(enum, {}).get(int(value))
    return str(entry.name) if entry is not None else f"{enum}({value})"


def _text(value: Any) -> str:
    if isinstance(value, bytes | bytearray):
        return bytes(value).split(b"\x00", 1)[0].decode("utf-8", errors="replace")
    return str(value).split("\x00", 1)[0]


class _TcpClient:
    """A TCP client transport with pymavlink's connection interface as this module uses it
    (``port``, ``recv``, ``write``, ``close``), dialling again with a doubling wait (0.2 .. 2 s)
    when the stream drops or cannot be opened. pymavlink's own ``mavtcp`` blocks and sleeps while
    it reconnects and prints to stdout, which a link thread (and a ``--json`` run) cannot have."""

    udp_server = False

    def __init__(self, host: str, port: int) -> None:
        self.destination = (host, int(port))
        self.port: socket.socket | None = None
        self._next_try_s = 0.0
        self._wait_s = TCP_RETRY_MIN_S
        self._failing = False
        self._pending = b""  # the unsent end of a packet the stream took only in part
        self.dropped_packets = 0  # whole packets not sent because the stream was full
        self.news: list[str] = []  # connection changes for the link to report

    def service(self, now_s: float) -> bool:
        """Dial when disconnected and the wait is over (True when a new connection was opened);
        send what a full stream left pending."""
        if self.port is not None:
            self._flush()
            return False
        if now_s < self._next_try_s:
            return False
        host, port = self.destination
        try:
            sock = socket.create_connection(self.destination, timeout=TCP_CONNECT_TIMEOUT_S)
        except OSError as exc:
            self._next_try_s = now_s + self._wait_s
            self._wait_s = min(2.0 * self._wait_s, TCP_RETRY_MAX_S)
            if not self._failing:  # once an outage, not at every try
                self.news.append(f"cannot connect to tcp:{host}:{port} ({exc}); trying again every <= 2 s")
            self._failing = True
            return False
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.port = sock
        self._wait_s = TCP_RETRY_MIN_S
        self._failing = False
        self.news.append(f"connected to tcp:{host}:{port}")
        return True

    def _drop(self, why: str) -> None:
        if self.port is not None:
            self.port.close()
            self.port = None
            self._pending = b""
            self.news.append(f"tcp:{self.destination[0]}:{self.destination[1]} {why}")

    def _flush(self) -> None:
        if self.port is None or not self._pending:
            return
        try:
            sent = self.port.send(self._pending)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(f"dropped: {exc}")
            return
        self._pending = self._pending[sent:]

    def recv(self, n: int) -> bytes:
        if self.port is None:
            return b""
        try:
            data = self.port.recv(n)
        except BlockingIOError:
            return b""
        except OSError as exc:
            self._drop(f"dropped: {exc}")
            return b""
        if not data:
            self._drop("closed by the vehicle's end")
        return data

    def write(self, buf: bytes) -> None:
        """Send one whole packet or none: a packet the stream takes in part is finished before
        the next one goes; while it is pending, new packets are dropped whole (as UDP would)."""
        if self.port is None:
            return
        self._flush()
        if self._pending:
            self.dropped_packets += 1
            return
        try:
            sent = self.port.send(buf)
        except BlockingIOError:
            self.dropped_packets += 1
            return
        except OSError as exc:
            self._drop(f"dropped: {exc}")
            return
        self._pending = bytes(buf[sent:])

    def close(self) -> None:
        if self.port is not None:
            self.port.close()
            self.port = None


class _Wire:
    """The file pymavlink's encoder writes to: the socket, and the .tlog when one is open."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link._write(bytes(buf))


class MavlinkLink:
    """The topside's MAVLink link to an ArduSub vehicle.

    ``url`` is pymavlink's: ``"udpin:0.0.0.0:14550"`` (listen; BlueOS sends to the topside's
    14550), ``"udpout:HOST:PORT"`` or ``"tcp:HOST:PORT"``. ``clock`` stamps every message
    (seconds, monotonic). ``cam_tilt_range_deg`` is the mount's (MNT1_PITCH_MIN, MNT1_PITCH_MAX)
    in degrees, to read "CamTilt" (None: ``[pantilt]``'s default mechanical limits; pass the
    session's ``(config.pantilt.mech_min_deg, config.pantilt.mech_max_deg)``).
    ``no_position_after_s``: ATTITUDE arriving without any LOCAL_POSITION_NED for this long is
    reported as "no_position".

    The socket is opened here (so that :attr:`address` is known at once); :meth:`start` starts
    the thread, :meth:`close` stops and joins it and closes the socket and the .tlog."""

    def __init__(
        self,
        url: str,
        *,
        config: LiveConfig,
        clock: Callable[[], float],
        cam_tilt_range_deg: tuple[float, float] | None = None,
        no_position_after_s: float = 2.0,
    ) -> None:
        if not isinstance(url, str) or not url.startswith(URL_SCHEMES):
            raise ValueError(f"url: expected {', '.join(s + 'HOST:PORT' for s in URL_SCHEMES)}, got {url!r}")
        if not isinstance(config, LiveConfig):
            raise ValueError(f"config: expected LiveConfig, got {type(config).__name__}")
        if not callable(clock):
            raise ValueError("clock: expected a callable returning seconds")
        if cam_tilt_range_deg is None:
            head = PanTiltConfig()
            cam_tilt_range_deg = (head.mech_min_deg, head.mech_max_deg)
        lo, hi = (float(v) for v in cam_tilt_range_deg)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"cam_tilt_range_deg: expected (min, max) with min < max, got {cam_tilt_range_deg}")
        if not (math.isfinite(no_position_after_s) and no_position_after_s > 0.0):
            raise ValueError(f"no_position_after_s: must be > 0, got {no_position_after_s}")
        self.url = url
        self.config = config
        self._clock = clock
        self._tilt_range = (lo, hi)
        self._no_position_after_s = float(no_position_after_s)
        self._mc_period_s = 1.0 / float(config.manual_control_hz)
        self._interval_us = round(1e6 / float(config.telemetry_hz))

        self._conn: Any
        if url.startswith("tcp:"):
            host, _, port = url[4:].rpartition(":")
            if not host or not port.isdigit():
                raise ValueError(f"url: expected tcp:HOST:PORT, got {url!r}")
            self._conn = _TcpClient(host, int(port))
        else:
            self._conn = mavutil.mavlink_connection(
                url, source_system=config.gcs_system_id, source_component=config.gcs_component_id
            )
        # our own MAVLink 2 codec (ardupilotmega), one to send and one to parse: pymavlink's
        # connection object picks its protocol version from a process-wide environment variable
        self._mav: Any = mavlink2.MAVLink(
            _Wire(self), srcSystem=config.gcs_system_id, srcComponent=config.gcs_component_id
        )
        self._parser: Any = self._new_parser()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

        self._lock = threading.Lock()  # everything below that two threads touch
        self._out: deque[LinkMessage] = deque(maxlen=POLL_KEPT)  # what poll() hands on
        self._commands: deque[tuple[int, tuple[float, ...]]] = deque()  # COMMAND_LONGs to send
        self._sticks = NEUTRAL
        self._sticks_changed = False
        self._sticks_until = math.inf  # clock time the sticks go back to neutral by themselves
        self.stale_sticks = 0  # how often they did
        self.manual_control_sent_s: deque[tuple[float, Sticks]] = deque(maxlen=MANUAL_CONTROL_KEPT)
        """(clock time, sticks) of each MANUAL_CONTROL sent, the last 20000, appended by the link's
        thread as it sends: read it whole with ``list(...)`` or :meth:`manual_control_sent`, never
        with a Python loop over the live deque (it may grow meanwhile)."""
        self._tlog: IO[bytes] | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False

        # link state (written by the link thread, read under the lock)
        self._connected = False
        self._last_heartbeat_s: float | None = None
        self._armed = False
        self._mode = ""
        self._system_status = ""
        self._arrivals: dict[str, deque[float]] = {}
        self._received = 0
        self._sent = 0
        self._drops = 0
        self._last_seq: dict[tuple[int, int], int] = {}
        self._bad: dict[str, int] = {}
        self._bad_event_s: dict[str, float] = {}
        self._depth_m: float | None = None
        self._depth_from_pressure = False
        self._heading_deg: float | None = None
        self._battery_v: float | None = None
        self._battery_pct: float | None = None
        self._pilot_gain = float(config.pilot_gain)
        self._cam_tilt_deg: float | None = None
        self._last_ack: tuple[str, str] | None = None
        self._awaiting_ack: dict[int, float] = {}  # command id -> clock time of the oldest unanswered
        self._statustext: deque[str] = deque(maxlen=STATUSTEXT_KEPT)
        self._attitude: tuple[float, float, float, float, float, float] | None = None
        self._last_attitude_s: float | None = None
        self._last_position_s: float | None = None
        self._position_ok = False
        self._no_position_reported = False
        self._started_s = float(clock())

    @staticmethod
    def _new_parser() -> Any:
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True  # bad bytes become BAD_DATA messages, not exceptions
        return parser

    # ------------------------------------------------------------------ public

    @property
    def address(self) -> tuple[str, int]:
        """The local (host, port) the link's socket is bound to (for port 0 in tests; ("", 0)
        while a TCP link is not connected)."""
        sock = self._conn.port
        if sock is None:
            return "", 0
        host, port = sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def pilot_gain(self) -> float:
        """The vehicle's pilot gain: its NAMED_VALUE_FLOAT "PilotGain", else ``[live] pilot_gain``."""
        with self._lock:
            return self._pilot_gain

    def manual_control_sent(self) -> list[tuple[float, Sticks]]:
        """A copy of :attr:`manual_control_sent_s`, taken under the link's lock."""
        with self._lock:
            return list(self.manual_control_sent_s)

    def start(self) -> None:
        """Start the link's thread (once)."""
        if self._closed:
            raise RuntimeError("MavlinkLink: closed")
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name=f"mavlink {self.url}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (joined), close the socket and the .tlog. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.warning("mavlink link thread did not stop within 5 s")
        with contextlib.suppress(OSError):
            self._conn.close()
        self._wake_r.close()
        self._wake_w.close()
        with self._lock:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def poll(self) -> list[LinkMessage]:
        """Everything that arrived since the last call, oldest first: an :class:`Odometry` per
        LOCAL_POSITION_NED, a :class:`TiltAngle` per CamTilt / MOUNT_STATUS, and the events."""
        with self._lock:
            out = list(self._out)
            self._out.clear()
        return out

    def send_sticks(self, sticks: Sticks | None, *, hold_s: float | None = None) -> None:
        """The sticks that MANUAL_CONTROL carries from now on (None: neutral); sent at once when
        they change, then at the configured rate. ``hold_s``: the link's thread puts them back to
        neutral by itself if no new sticks come within this many seconds (a stalled caller must
        not leave the vehicle pushing); None holds them until changed."""
        if sticks is None:
            sticks = NEUTRAL
        if not isinstance(sticks, Sticks):
            raise TypeError(f"sticks: expected Sticks or None, got {type(sticks).__name__}")
        if hold_s is not None and not (math.isfinite(hold_s) and hold_s > 0.0):
            raise ValueError(f"hold_s: must be finite and > 0, got {hold_s}")
        until = math.inf if hold_s is None or sticks == NEUTRAL else float(self._clock()) + hold_s
        with self._lock:
            self._sticks_until = until
            if sticks == self._sticks:
                return
            self._sticks = sticks
            self._sticks_changed = True
        self._wake()

    def arm(self, armed: bool) -> None:
        """Ask the vehicle to arm (True) or disarm (False): MAV_CMD_COMPONENT_ARM_DISARM. The
        COMMAND_ACK comes back through :meth:`poll` (a refusal) and :meth:`status`."""
        if not isinstance(armed, bool):
            raise TypeError(f"armed: expected bool, got {type(armed).__name__}")
        self._command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if armed else 0.0,))

    def set_mode(self, name: str) -> None:
        """Ask the vehicle for a flight mode by name (``core.io.ardusub.MODES``; ValueError for
        another): MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED."""
        number = float(mode_number(name))
        self._command(mavlink2.MAV_CMD_DO_SET_MODE, (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), number))

    def mount_pitch(self, deg: float) -> None:
        """Point the camera mount (the sonar's tilt head) at ``deg`` degrees of pitch (> 0 up):
        MAV_CMD_DO_MOUNT_CONTROL. ValueError for an angle that is not finite or beyond +-90."""
        value = float(deg)
        if not (math.isfinite(value) and -90.0 <= value <= 90.0):
            raise ValueError(f"deg: must be finite and within -90..90 degrees, got {deg}")
        targeting = float(mavlink2.MAV_MOUNT_MODE_MAVLINK_TARGETING)
        self._command(mavlink2.MAV_CMD_DO_MOUNT_CONTROL, (value, 0.0, 0.0, 0.0, 0.0, 0.0, targeting))

    def record_tlog(self, path: str | Path | None) -> None:
        """From now on append every MAVLink message received and sent to ``path`` as a .tlog
        (8-byte big-endian microseconds since the epoch, then the packet); None stops."""
        new = open(path, "ab") if path is not None else None  # noqa: SIM115 (kept open, closed here)
        with self._lock:
            old, self._tlog = self._tlog, new
        if old is not None:
            old.close()

    def status(self) -> LinkStatus:
        """A snapshot of the link, safe from any thread."""
        now = float(self._clock())
        with self._lock:
            euler = self._attitude
        attitude = None
        if euler is not None:
            w, x, y, z = (float(v) for v in attitude_to_world(*euler[:3]))
            attitude = (w, x, y, z)
        with self._lock:
            span = max(1e-3, min(RATE_WINDOW_S, now - self._started_s))
            rates = {}
            for name, times in self._arrivals.items():
                n = sum(1 for t in times if t > now - RATE_WINDOW_S)
                if n:
                    rates[name] = n / span
            return LinkStatus(
                connected=self._connected,
                heartbeat_age_s=None if self._last_heartbeat_s is None else now - self._last_heartbeat_s,
                armed=self._armed,
                mode=self._mode,
                system_status=self._system_status,
                rates_hz=rates,
                received=self._received,
                sent=self._sent,
                drops=self._drops,
                bad=dict(self._bad),
                depth_m=self._depth_m,
                heading_deg=self._heading_deg,
                battery_v=self._battery_v,
                battery_pct=self._battery_pct,
                pilot_gain=self._pilot_gain,
                cam_tilt_deg=self._cam_tilt_deg,
                last_ack=self._last_ack,
                statustext=tuple(self._statustext),
                position_ok=self._position_ok
                and self._last_position_s is not None
                and now - self._last_position_s <= self._no_position_after_s,
                sticks=self._sticks,
                attitude_wxyz=attitude,
            )

    # ------------------------------------------------------------------ the thread

    def _wake(self) -> None:
        with contextlib.suppress(OSError):  # full (the thread is waking anyway) or closed
            self._wake_w.send(b"\x00")

    def _command(self, command: int, params: tuple[float, ...]) -> None:
        if self._closed:
            raise RuntimeError("MavlinkLink: closed")
        with self._lock:
            self._commands.append((command, params))
        self._wake()

    def _run(self) -> None:
        now = next_heartbeat = next_manual = -math.inf  # both due at once
        while not self._stop.is_set():
            try:
                now = float(self._clock())
                if isinstance(self._conn, _TcpClient):
                    self._service_tcp(now)
                timeout = max(0.0, min(next_heartbeat, next_manual) - now)
                wake = self._wake_r.fileno()
                fd = self._fileno()
                fds = [wake] if fd is None else [wake, fd]
                readable, _, _ = select.select(fds, [], [], min(timeout, 0.1))
                if wake in readable:
                    self._drain_wake()
                if fd is not None and fd in readable:
                    self._receive()
                if self._stop.is_set():
                    break
                now = float(self._clock())
                self._send_commands()
                stale = False
                with self._lock:
                    if now > self._sticks_until and self._sticks != NEUTRAL:  # the caller stalled
                        self._sticks, self._sticks_changed, self._sticks_until = NEUTRAL, True, math.inf
                        self.stale_sticks += 1
                        stale = True
                    changed, self._sticks_changed = self._sticks_changed, False
                    sticks = self._sticks
                if stale:
                    self._emit(VehicleEvent(now, "link", "no new thrust command in time: sticks neutral"))
                if changed or now >= next_manual:
                    self._send_manual_control(sticks, now)
                    # keep the cadence; after a stick change, or when late by a period, restart it
                    following = next_manual + self._mc_period_s
                    next_manual = now + self._mc_period_s if changed or following <= now else following
                if now >= next_heartbeat:
                    self._send_heartbeat()
                    following = next_heartbeat + HEARTBEAT_PERIOD_S
                    next_heartbeat = following if following > now else now + HEARTBEAT_PERIOD_S
                self._check_timeouts(now)
            except Exception as exc:  # never let the thread die: say what happened and go on
                log.exception("mavlink link: unexpected error")
                stamp = now if math.isfinite(now) else 0.0  # the last good clock reading
                self._bad_input("link_error", f"link thread: {type(exc).__name__}: {exc}", stamp)
                time.sleep(0.05)
        # the last word is neutral: the sticks last sent would otherwise hold on board until the
        # vehicle's pilot-input failsafe (FS_PILOT_TIMEOUT, 3 s)
        try:
            self._send_manual_control(NEUTRAL, float(self._clock()))
        except Exception:
            log.exception("mavlink link: the last neutral MANUAL_CONTROL could not be sent")

    def _service_tcp(self, now: float) -> None:
        conn: _TcpClient = self._conn
        if conn.service(time.monotonic()):
            self._parser = self._new_parser()  # a new stream: no half packet from the old one
        news, conn.news = conn.news, []
        for line in news:
            self._emit(VehicleEvent(now, "link", line))

    def _fileno(self) -> int | None:
        port = getattr(self._conn, "port", None)
        try:
            return int(port.fileno()) if port is not None else None
        except (OSError, ValueError):
            return None

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _write(self, buf: bytes) -> None:
        """Send one packet (called by pymavlink's encoder on the link thread) and log it."""
        try:
            self._conn.write(buf)
        except OSError as exc:
            self._bad_input("send_error", f"send failed: {exc}", float(self._clock()))
            return
        with self._lock:
            self._sent += 1
            if self._tlog is not None:
                self._tlog_append(buf)

    def _tlog_append(self, buf: bytes) -> None:
        assert self._tlog is not None
        self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)

    def _can_send(self) -> bool:
        # a udpin socket knows where to send only once a peer has sent to it
        if isinstance(self._conn, _TcpClient):
            return self._conn.port is not None
        return not (getattr(self._conn, "udp_server", False) and not self._conn.clients)

    def _send_heartbeat(self) -> None:
        if self._can_send():
            self._mav.heartbeat_send(
                mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE
            )

    def _send_manual_control(self, sticks: Sticks, now: float) -> None:
        if not self._can_send():
            return
        self._mav.manual_control_send(self.config.vehicle_system_id, sticks.x, sticks.y, sticks.z, sticks.r, 0)
        with self._lock:
            self.manual_control_sent_s.append((now, sticks))

    def _send_command_long(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._mav.command_long_send(self.config.vehicle_system_id, self.config.vehicle_component_id, command, 0, *p)
        with self._lock:
            self._awaiting_ack.setdefault(command, float(self._clock()))

    def _send_commands(self) -> None:
        while True:
            with self._lock:
                if not self._commands:
                    return
                command, params = self._commands.popleft()
            if not self._can_send():  # never kept for later: a late arm would surprise the pilot
                name = _enum_name("MAV_CMD", command)
                self._emit(
                    VehicleEvent(float(self._clock()), "refused", f"{name} not sent: no vehicle on {self.url} yet")
                )
                continue
            self._send_command_long(command, *params)

    def _ask_intervals(self) -> None:
        for msg_id in (mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            self._send_command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), float(self._interval_us))
        # CamTilt comes in ArduSub's NAMED_VALUE_FLOAT burst (send_info, 2 Hz by default): the head's
        # angle is needed as often as its setpoints go out, for the sonar's pose between reports
        tilt_us = round(1e6 / self.config.tilt_command_hz)
        self._send_command_long(
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, float(mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT), float(tilt_us)
        )

    def _check_timeouts(self, now: float) -> None:
        events: list[VehicleEvent] = []
        with self._lock:
            if self._connected and self._last_heartbeat_s is not None:
                age = now - self._last_heartbeat_s
                if age > self.config.heartbeat_timeout_s:
                    self._connected = False
                    events.append(VehicleEvent(now, "link", f"vehicle heartbeat lost (no HEARTBEAT for {age:.1f} s)"))
            if self._last_attitude_s is not None and now - self._last_attitude_s < self._no_position_after_s:
                since = self._last_position_s if self._last_position_s is not None else self._started_s
                if now - since > self._no_position_after_s and not self._no_position_reported:
                    self._no_position_reported = True
                    self._position_ok = False
                    events.append(
                        VehicleEvent(
                            now,
                            "no_position",
                            f"no LOCAL_POSITION_NED for {now - since:.1f} s while ATTITUDE arrives: the vehicle "
                            "has no position estimate (no DVL or positioning system?); position control is off",
                        )
                    )
            for command, sent_s in list(self._awaiting_ack.items()):
                if now - sent_s > ACK_TIMEOUT_S:
                    del self._awaiting_ack[command]
                    name = _enum_name("MAV_CMD", command)
                    events.append(
                        VehicleEvent(now, "no_ack", f"no COMMAND_ACK for {name} within {ACK_TIMEOUT_S:.1f} s")
                    )
            for event in events:
                self._push(event)

    # ------------------------------------------------------------------ receiving

    def _receive(self) -> None:
        for _ in range(256):  # what is waiting now, bounded so that the sends are never starved
            try:
                data = self._conn.recv(65535)  # UDP: one datagram (b"" or "" when none); TCP: what is there
            except OSError as exc:
                self._bad_input("receive_error", f"receive failed: {exc}", float(self._clock()))
                return
            if not data:
                return
            now = float(self._clock())
            try:
                messages = self._parser.parse_buffer(bytes(data)) or []
            except Exception as exc:  # pymavlink raises for what robust parsing misses
                self._bad_input("bad_data", f"undecodable bytes ({len(data)} B): {exc}", now)
                continue
            for msg in messages:
                try:
                    self._handle(msg, now)
                except Exception as exc:  # a message its handler cannot digest: the others go on
                    log.debug("mavlink link: %s not handled", msg, exc_info=True)
                    self._bad_input("bad_message", f"{msg.get_type()} not handled: {type(exc).__name__}: {exc}", now)

    def _handle(self, msg: Any, now: float) -> None:
        kind = str(msg.get_type())
        if kind == "BAD_DATA":
            self._bad_input("bad_data", f"bytes that are not MAVLink ({len(msg.data)} B): {msg.reason}", now)
            return
        sysid, compid = int(msg.get_srcSystem()), int(msg.get_srcComponent())
        with self._lock:
            self._received += 1
            if self._tlog is not None:
                self._tlog_append(bytes(msg.get_msgbuf()))
        if sysid != self.config.vehicle_system_id:
            hint = ""
            if sysid == self.config.gcs_system_id:
                hint = " (our own GCS id: another ground station is on the link, and ArduSub takes its sticks too)"
            self._bad_input(
                "foreign_system",
                f"{kind} from system id {sysid} (the vehicle is {self.config.vehicle_system_id}): ignored{hint}",
                now,
                source=str(sysid),
            )
            return
        self._count_sequence(sysid, compid, int(msg.get_seq()))
        with self._lock:
            times = self._arrivals.setdefault(kind, deque())
            times.append(now)
            while times and times[0] <= now - RATE_WINDOW_S:
                times.popleft()
        bad_field = self._non_finite_field(msg)
        if bad_field is not None:
            self._bad_input("non_finite", f"{kind}.{bad_field} is {getattr(msg, bad_field)}: message dropped", now)
            return
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return
        if kind != "STATUSTEXT" and compid != self.config.vehicle_component_id:
            return  # another component of the vehicle (camera, companion): not the autopilot's state
        handler(self, msg, now)

    @staticmethod
    def _non_finite_field(msg: Any) -> str | None:
        for name in msg.get_fieldnames():
            value = getattr(msg, name, None)
            if isinstance(value, float) and not math.isfinite(value):
                return str(name)
            if isinstance(value, list) and any(isinstance(v, float) and not math.isfinite(v) for v in value):
                return str(name)
        return None

    def _count_sequence(self, sysid: int, compid: int, seq: int) -> None:
        with self._lock:
            last = self._last_seq.get((sysid, compid))
            if last is not None:
                self._drops += (seq - last - 1) % 256
            self._last_seq[(sysid, compid)] = seq

    def _bad_input(self, reason: str, detail: str, now: float, *, source: str = "") -> None:
        """Count ``reason`` and report it, at most once a second per reason and ``source``."""
        with self._lock:
            count = self._bad.get(reason, 0) + 1
            self._bad[reason] = count
            key = f"{reason}:{source}"
            last = self._bad_event_s.get(key)
            if last is None or now - last >= BAD_EVENT_EVERY_S:
                self._bad_event_s[key] = now
                suffix = f" ({count} so far)" if count > 1 else ""
                self._push(VehicleEvent(now, "bad_input", f"{reason}: {detail}{suffix}"))

    def _push(self, message: LinkMessage) -> None:
        """Queue one message for poll() (the lock held): when nobody polls, the oldest go first."""
        if len(self._out) == self._out.maxlen:
            self._bad["not_polled"] = self._bad.get("not_polled", 0) + 1
        self._out.append(message)

    def _emit(self, message: LinkMessage) -> None:
        with self._lock:
            self._push(message)

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        if int(msg.type) == mavlink2.MAV_TYPE_GCS:
            return
        with self._lock:
            first = self._last_heartbeat_s is None
            back = not self._connected
            self._connected = True
            self._last_heartbeat_s = now
            self._armed = bool(int(msg.base_mode) & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            self._mode = mode_name(int(msg.custom_mode))
            self._system_status = _enum_name("MAV_STATE", int(msg.system_status)).removeprefix("MAV_STATE_")
            mode = self._mode
        if back:
            detail = (
                f"vehicle heartbeat ({mode}, system {self.config.vehicle_system_id})"
                if first
                else "vehicle heartbeat back"
            )
            self._emit(VehicleEvent(now, "link", detail))
            self._ask_intervals()

    def _on_attitude(self, msg: Any, now: float) -> None:
        with self._lock:
            self._attitude = (
                float(msg.roll),
                float(msg.pitch),
                float(msg.yaw),
                float(msg.rollspeed),
                float(msg.pitchspeed),
                float(msg.yawspeed),
            )
            self._last_attitude_s = now
            self._heading_deg = math.degrees(float(msg.yaw)) % 360.0

    def _on_local_position(self, msg: Any, now: float) -> None:
        with self._lock:
            attitude = self._attitude
            self._last_position_s = now
            if not self._depth_from_pressure:
                self._depth_m = float(msg.z)
            regained = self._no_position_reported
            self._no_position_reported = False
            self._position_ok = True
        if regained:
            self._emit(VehicleEvent(now, "position", "LOCAL_POSITION_NED arrives again: position estimate back"))
        if attitude is None:
            return  # no attitude yet: the pose would be incomplete
        odometry = odometry_from_ned(
            now,
            position_ned_m=np.array([msg.x, msg.y, msg.z], dtype=float),
            velocity_ned_m_s=np.array([msg.vx, msg.vy, msg.vz], dtype=float),
            euler_frd_rad=attitude[:3],
            rates_frd_rad_s=np.array(attitude[3:], dtype=float),
        )
        self._emit(odometry)

    def _on_global_position(self, msg: Any, now: float) -> None:
        with self._lock:
            # the depth sensor's, relative to home at the surface: preferred to the EKF's origin
            self._depth_from_pressure = True
            self._depth_m = -float(msg.relative_alt) / 1000.0
            if self._attitude is None and int(msg.hdg) != _UINT16_MAX:
                self._heading_deg = float(msg.hdg) / 100.0

    def _on_sys_status(self, msg: Any, now: float) -> None:
        with self._lock:
            mv = int(msg.voltage_battery)
            self._battery_v = None if mv == _UINT16_MAX else mv / 1000.0
            pct = int(msg.battery_remaining)
            self._battery_pct = None if pct < 0 else float(pct)

    def _on_named_value_float(self, msg: Any, now: float) -> None:
        name = _text(msg.name)
        value = float(msg.value)
        if name == "PilotGain":
            if not 0.1 - 1e-6 <= value <= 1.0 + 1e-6:
                self._bad_input(
                    "out_of_range", f"NAMED_VALUE_FLOAT PilotGain = {value} (expected 0.1..1.0): ignored", now
                )
                return
            with self._lock:
                self._pilot_gain = value
        elif name == "CamTilt":
            try:
                deg = cam_tilt_to_deg(value, range_deg=self._tilt_range)
            except ValueError as exc:
                self._bad_input("out_of_range", f"NAMED_VALUE_FLOAT {exc}: ignored", now)
                return
            self._tilt(deg, now)

    def _on_mount_status(self, msg: Any, now: float) -> None:
        self._tilt(float(msg.pointing_a) / 100.0, now)

    def _tilt(self, deg: float, now: float) -> None:
        with self._lock:
            self._cam_tilt_deg = deg
            self._push(TiltAngle(now, math.radians(deg)))

    def _on_statustext(self, msg: Any, now: float) -> None:
        line = f"{_enum_name('MAV_SEVERITY', int(msg.severity)).removeprefix('MAV_SEVERITY_')}: {_text(msg.text)}"
        with self._lock:
            self._statustext.append(line)
            self._push(VehicleEvent(now, "statustext", line))

    def _on_command_ack(self, msg: Any, now: float) -> None:
        target = int(getattr(msg, "target_system", 0) or 0)
        if target not in (0, self.config.gcs_system_id):
            return  # another station's command
        command = _enum_name("MAV_CMD", int(msg.command))
        result = _enum_name("MAV_RESULT", int(msg.result))
        with self._lock:
            self._last_ack = (command, result)
            if int(msg.result) != mavlink2.MAV_RESULT_IN_PROGRESS:
                self._awaiting_ack.pop(int(msg.command), None)
        if int(msg.result) not in (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_IN_PROGRESS):
            with self._lock:
                self._bad["refused"] = self._bad.get("refused", 0) + 1
            self._emit(VehicleEvent(now, "refused", f"the vehicle refused {command}: {result}"))

    _HANDLERS: ClassVar[dict[str, Callable[[MavlinkLink, Any, float], None]]] = {
        "HEARTBEAT": _on_heartbeat,
        "ATTITUDE": _on_attitude,
        "LOCAL_POSITION_NED": _on_local_position,
        "GLOBAL_POSITION_INT": _on_global_position,
        "SYS_STATUS": _on_sys_status,
        "NAMED_VALUE_FLOAT": _on_named_value_float,
        "MOUNT_STATUS": _on_mount_status,
        "STATUSTEXT": _on_statustext,
        "COMMAND_ACK": _on_command_ack,
    }
