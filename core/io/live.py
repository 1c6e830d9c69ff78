"""A live vehicle: ArduSub over MAVLink and an Oculus sonar over its network protocol, as one
:class:`core.vehicle.Vehicle` in real time.

:class:`LiveVehicle` composes a :class:`core.io.mavlink_link.MavlinkLink` (odometry, the head's
angle, the vehicle's events; the sticks and the commands) and a
:class:`core.io.oculus_link.OculusSonar` (the pings; the fire settings). Each link has its own
thread and stamps what it receives with the one clock given here, the topside's monotonic clock at
arrival; :meth:`LiveVehicle.step` waits for real time to reach the end of its period and returns
what arrived in it, oldest first. The loops that drive the simulator drive this unchanged.

Safety rules, in this order (the vehicle's own failsafes come on top, on board):

- The sticks go out all the time (the link's thread, at ``live.manual_control_hz``), and they are
  neutral unless the pilot has *engaged* autonomy. Engaging needs the vehicle's heartbeat, the
  vehicle armed, a position estimate and the sonar; it is refused with the reason otherwise.
- Disengaging, the e-stop and a lost link always win: the sticks go neutral at once. The e-stop
  then disarms after ``live.estop_disarm_after_s`` (``live.estop = "neutral_then_disarm"``).
- No vehicle heartbeat for ``live.heartbeat_timeout_s``, no ping for ``live.sonar_timeout_s``, or
  no position estimate any more (the vehicle's LOCAL_POSITION_NED stops: no DVL lock) disengages
  with a ``VehicleEvent("autonomy", ...)`` that says why. Reconnection is the links' own; autonomy stays
  off until the pilot engages it again.
- A thrust command older than :data:`COMMAND_HOLD_S` is not held: if the loop stops giving
  commands (a stall, a pause), the link's own thread puts the sticks back to neutral.
- Every force goes through :func:`core.io.ardusub.force_to_sticks`, which refuses non-finite values
  and clamps to what the sticks can ask at the vehicle's pilot gain.

The pan-tilt head is the camera mount: the Autonomy's :class:`core.types.TiltCommand` drives a
:class:`core.pantilt.PanTilt` here, whose angle is sent as the mount's pitch setpoint at
``live.tilt_command_hz``; the measured angle comes back from the vehicle (CamTilt).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, cast

import numpy as np

from core.config import Config
from core.io.ardusub import force_to_sticks, max_force
from core.pantilt import PanTilt
from core.types import SonarFrame, SonarSpec, ThrustCommand, TiltCommand, VehicleEvent, VehicleOutput
from core.vehicle import Vehicle

if TYPE_CHECKING:
    from core.io.mavlink_link import MavlinkLink
    from core.io.oculus_link import OculusSonar

__all__ = [
    "COMMAND_HOLD_S",
    "ENGAGE_MODES",
    "LiveError",
    "LiveStatus",
    "LiveVehicle",
    "open_live_vehicle",
    "parse_sonar_address",
    "parse_vehicle_address",
]

logger = logging.getLogger(__name__)

COMMAND_HOLD_S = 0.5
"""[s] how long the last thrust command is held before the sticks go neutral."""

ENGAGE_MODES = ("MANUAL", "STABILIZE", "ALT_HOLD")
"""The vehicle modes autonomy may be engaged in: those where the sticks are forces (the NMPC
commands forces; ALT_HOLD holds depth itself at neutral throttle)."""


class LiveError(RuntimeError):
    """A pilot action the live vehicle refuses now; the message says why."""


@dataclass(frozen=True)
class LiveStatus:
    """What the console shows of the live link (any thread may read one)."""

    engaged: bool
    engage_reason: str  # why autonomy is off (empty when engaged)
    link: Any  # core.io.mavlink_link.LinkStatus
    sonar: Any  # core.io.oculus_link.SonarLinkStatus
    saturated: int  # thrust commands clamped by the sticks so far
    commands: int  # thrust commands turned into sticks so far


class LiveVehicle(Vehicle):
    """A live ROV on real time. See the module docstring for the safety rules.

    ``mavlink`` and ``sonar`` are built but not started; :meth:`start` starts them (the
    constructor does, unless ``start=False``). ``clock()`` [s] is the one clock both links stamp
    with (default: ``time.monotonic`` from now). ``max_lag_s``: a loop further behind real time
    than this jumps to now (nothing is dropped: what arrived comes in the next step)."""

    def __init__(
        self,
        *,
        mavlink: MavlinkLink,
        sonar: OculusSonar,
        config: Config,
        clock: Callable[[], float] | None = None,
        max_lag_s: float = 0.5,
        start: bool = True,
    ):
        if not (math.isfinite(max_lag_s) and max_lag_s > 0.0):
            raise ValueError(f"max_lag_s: must be finite and > 0, got {max_lag_s}")
        self.config = config.copy()
        self.mavlink = mavlink
        self.sonar = sonar
        self._clock = clock or _monotonic_from_now()
        self.max_lag_s = float(max_lag_s)
        self._t = self._clock()
        self._pending: list[VehicleOutput] = []
        self._lock = threading.Lock()
        self._engaged = False
        self._reason = "not engaged"
        self._last_command_s = -math.inf
        self._disarm_at: float | None = None
        self._spec = config.sonar.spec()
        self._head = PanTilt(config.pantilt)
        self._next_tilt_s = -math.inf
        self._link_ok: bool | None = None  # None: not yet heard from
        self._sonar_ok: bool | None = None
        self.saturated = 0
        self.commands = 0
        self.command_clock: collections.deque[float] = collections.deque(maxlen=100_000)  # clock() of each command
        self.events: list[VehicleEvent] = []  # what this vehicle itself raised (engage, watchdogs)
        self._own_queue: list[VehicleEvent] = []  # ... and not yet given out by step()
        self._head_t = self._t
        self._oculus_log: Any = None
        self.raw_paths: dict[str, str] = {}
        if start:
            self.start()

    def start(self) -> None:
        self.mavlink.start()
        self.sonar.start()

    # -- Vehicle interface -------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def sonar_spec(self) -> SonarSpec:
        return self._spec

    def step(self, dt_s: float) -> list[VehicleOutput]:
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s: must be a finite number >= 0, got {dt_s}")
        target = self._t + dt_s
        now = self._clock()
        if now < target:
            time.sleep(target - now)
            now = self._clock()
        if now - target > self.max_lag_s:  # far behind real time: catch up at once
            target = now
        # the watchdogs and the head first: if either raises, nothing received is lost (it stays in
        # the links' queues, and this vehicle's own events in its queue, for the next step)
        self._watch(target)
        self._drive_head(target)
        arrived = self._pending + self.mavlink.poll() + self.sonar.poll()
        due = [m for m in arrived if m.t_s <= target]
        self._pending = [m for m in arrived if m.t_s > target]
        with self._lock:
            own, self._own_queue = self._own_queue, []
        out = sorted([*due, *own], key=lambda m: m.t_s)  # stable: each link's order is kept
        floor = self._t
        for i, m in enumerate(out):  # stamped just before the last step ended but polled after it
            if m.t_s <= floor:
                out[i] = dataclasses.replace(m, t_s=math.nextafter(floor, math.inf))
            floor = out[i].t_s
        for m in out:
            if isinstance(m, SonarFrame):
                self._spec = m.spec
        self._t = target
        return out

    def command_thrust(self, command: ThrustCommand) -> None:
        """Sticks for the command's force when engaged; neutral otherwise."""
        self.command_clock.append(self._clock())
        with self._lock:
            if not self._engaged:
                self.mavlink.send_sticks(None)
                return
            live = self.config.live
            try:
                sticks, saturated = force_to_sticks(
                    command.u, gain=self.mavlink.pilot_gain, full_stick_force=live.full_stick_force
                )
            except ValueError as exc:  # never reached: ThrustCommand refuses non-finite values
                logger.error("thrust command refused: %s", exc)
                self.mavlink.send_sticks(None)
                return
            self.commands += 1
            self.saturated += int(saturated.any())
            self._last_command_s = self._clock()
            self.mavlink.send_sticks(sticks, hold_s=COMMAND_HOLD_S)

    def command_tilt(self, command: TiltCommand) -> None:
        self._head.command(command)

    def close(self) -> None:
        with self._lock:
            self._engaged = False
            self.mavlink.send_sticks(None)
        self.stop_raw_recording()
        self.sonar.close()
        self.mavlink.close()

    # -- pilot actions -------------------------------------------------------------------------

    @property
    def engaged(self) -> bool:
        return self._engaged

    def engage_blockers(self) -> list[str]:
        """Why autonomy cannot be engaged now (empty: it can)."""
        link = self.mavlink.status()
        sonar = self.sonar.status()
        live = self.config.live
        why = []
        age = link.heartbeat_age_s
        if age is None or age > live.heartbeat_timeout_s:
            why.append("no vehicle heartbeat")
        else:
            if not link.armed:
                why.append("the vehicle is disarmed")
            if link.mode not in ENGAGE_MODES:
                why.append(f"the vehicle is in {link.mode} (engage in {', '.join(ENGAGE_MODES)})")
            if not link.position_ok:
                why.append("no position estimate (LOCAL_POSITION_NED)")
        if not sonar.connected or sonar.last_ping_s is None or self._clock() - sonar.last_ping_s > live.sonar_timeout_s:
            why.append("no sonar pings")
        return why

    def engage(self) -> None:
        """Let the Autonomy's thrust reach the vehicle. Raises :class:`LiveError` naming every
        reason it cannot be now."""
        why = self.engage_blockers()
        if why:
            raise LiveError("cannot engage autonomy: " + "; ".join(why))
        with self._lock:
            self._engaged = True
            self._reason = ""
            self._disarm_at = None
            self._last_command_s = -math.inf
        self._event("autonomy", "engaged by the pilot")

    def disengage(self, reason: str = "disengaged by the pilot") -> None:
        """Neutral sticks at once; autonomy stays off until engaged again."""
        with self._lock:
            was = self._engaged
            self._engaged = False
            self._reason = reason
            self.mavlink.send_sticks(None)
        if was:
            self._event("autonomy", reason)

    def estop(self) -> None:
        """Neutral at once, then (``live.estop = "neutral_then_disarm"``) disarm."""
        self.disengage("e-stop")
        if self.config.live.estop == "neutral_then_disarm":
            self._disarm_at = self._clock() + self.config.live.estop_disarm_after_s
            if self.config.live.estop_disarm_after_s <= 0.0:
                self._disarm_now()

    def set_config(self, config: Config) -> None:
        """Take a changed config (the console's tuning): the ``[live]`` timeouts and calibration
        from now on, and, when the sonar's settings changed (``sonar.range_m``, ``live.oculus_*``),
        a new SimpleFire to the sonar at once."""
        from core.io.oculus import FireSettings

        fire = FireSettings.from_config(config)
        changed = fire != FireSettings.from_config(self.config)
        self.config = config.copy()
        if changed:
            self.sonar.configure(fire)

    def arm(self, armed: bool) -> None:
        """Arm or disarm (the vehicle answers with a COMMAND_ACK; a refusal comes as an event).
        Disarming disengages first."""
        if not armed:
            self.disengage("disarmed by the pilot")
        self.mavlink.arm(armed)

    def set_mode(self, name: str) -> None:
        self.mavlink.set_mode(name)

    def status(self) -> LiveStatus:
        return LiveStatus(
            engaged=self._engaged,
            engage_reason=self._reason,
            link=self.mavlink.status(),
            sonar=self.sonar.status(),
            saturated=self.saturated,
            commands=self.commands,
        )

    def start_raw_recording(self, base: str | os.PathLike[str]) -> dict[str, str]:
        """Record the raw streams beside a recording: the sonar's messages as an Oculus log
        (``BASE.oculus``, each stamped with its arrival) and the MAVLink stream both ways as a
        telemetry log (``BASE.tlog``). Returns the two paths."""
        from core.io.oculus_log import OculusLogWriter

        self.stop_raw_recording()
        base = Path(base)
        paths = {"oculus": str(base.with_name(base.name + ".oculus")), "tlog": str(base.with_name(base.name + ".tlog"))}
        self._oculus_log = OculusLogWriter(paths["oculus"])
        self.sonar.record_raw(cast(BinaryIO, _LogSink(self._oculus_log)))
        self.mavlink.record_tlog(paths["tlog"])
        self.raw_paths = paths
        return paths

    def stop_raw_recording(self) -> None:
        if self._oculus_log is not None:
            self.sonar.record_raw(None)
            self.mavlink.record_tlog(None)
            self._oculus_log.close()
            self._oculus_log = None

    def force_limits(self) -> np.ndarray:
        """The largest |force| (4,) the sticks can ask for at the vehicle's pilot gain."""
        return max_force(gain=self.mavlink.pilot_gain, full_stick_force=self.config.live.full_stick_force)

    # -- internals -------------------------------------------------------------------------

    def _event(self, kind: str, detail: str) -> None:
        e = VehicleEvent(self._clock(), kind, detail)
        with self._lock:
            self.events.append(e)
            self._own_queue.append(e)

    def _disarm_now(self) -> None:
        self._disarm_at = None
        self.mavlink.arm(False)

    def _watch(self, t: float) -> None:
        """The watchdogs: heartbeat, sonar, a stale command, the e-stop's disarm."""
        live = self.config.live
        link = self.mavlink.status()
        sonar = self.sonar.status()
        link_ok = link.heartbeat_age_s is not None and link.heartbeat_age_s <= live.heartbeat_timeout_s
        sonar_age = None if sonar.last_ping_s is None else t - sonar.last_ping_s
        sonar_ok = sonar.connected and sonar_age is not None and sonar_age <= live.sonar_timeout_s
        if self._engaged and not link_ok:
            age = "never" if link.heartbeat_age_s is None else f"{link.heartbeat_age_s:.1f} s"
            self.disengage(f"vehicle link lost (last heartbeat {age} ago): autonomy off")
        if self._engaged and link_ok and not link.position_ok:
            self.disengage("no position estimate (LOCAL_POSITION_NED stopped): autonomy off")
        if self._engaged and not sonar_ok:
            age = "never" if sonar_age is None else f"{sonar_age:.1f} s"
            self.disengage(f"sonar lost (last ping {age} ago): autonomy off")
        if link_ok != bool(self._link_ok) or (self._link_ok is None and link_ok):
            first = self._link_ok is None
            self._link_ok = link_ok
            self._event(
                "link",
                ("vehicle heartbeat: link up" if first else "vehicle heartbeat back")
                if link_ok
                else "vehicle heartbeat lost",
            )
        if sonar_ok != bool(self._sonar_ok) or (self._sonar_ok is None and sonar_ok):
            first = self._sonar_ok is None
            self._sonar_ok = sonar_ok
            self._event(
                "sonar", ("sonar pings: link up" if first else "sonar pings back") if sonar_ok else "sonar pings lost"
            )
        if self._disarm_at is not None and self._clock() >= self._disarm_at:
            self._disarm_now()

    def _drive_head(self, t: float) -> None:
        """Advance the head's setpoint to ``t`` and send it at ``live.tilt_command_hz``."""
        dt = max(0.0, t - self._head_t)
        self._head_t = t
        self._head.step(dt)
        if t >= self._next_tilt_s:
            self._next_tilt_s = t + 1.0 / self.config.live.tilt_command_hz
            self.mavlink.mount_pitch(math.degrees(self._head.angle_rad))


class _LogSink:
    """What the sonar's raw recording writes to: one whole message per call, stamped now."""

    def __init__(self, log: Any):
        self._log = log

    def write(self, message: bytes) -> int:
        self._log.write(bytes(message), time_s=time.time())
        return len(message)


def _monotonic_from_now() -> Callable[[], float]:
    epoch = time.monotonic()
    return lambda: time.monotonic() - epoch


def parse_vehicle_address(text: str) -> str:
    """The pymavlink connection string of ``--vehicle mavlink:URL`` (URL ``udpin:HOST:PORT``,
    ``udpout:HOST:PORT``, ``tcp:HOST:PORT``; IPv4 or a name, as pymavlink opens them; port 0 only to
    listen on any free port); ValueError says what is wrong."""
    kind, sep, url = str(text).partition(":")
    example = "e.g. mavlink:udpin:0.0.0.0:14550"
    if kind != "mavlink" or not sep:
        raise ValueError(f"--vehicle: expected mavlink:URL ({example}), got {text!r}")
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udpout", "udp", "tcp", "tcpin") or not host or not port.isdigit():
        raise ValueError(f"--vehicle: expected mavlink:udpin|udpout|tcp:HOST:PORT ({example}), got {text!r}")
    if ":" in host or host.startswith("["):
        raise ValueError(f"--vehicle: {host!r}: pymavlink opens IPv4 addresses and names only, got {text!r}")
    lo = 0 if scheme in ("udpin", "tcpin") else 1
    if not lo <= int(port) <= 65535:
        raise ValueError(f"--vehicle: port must be in {lo}..65535 for {scheme}, got {text!r}")
    return url


def parse_sonar_address(text: str) -> tuple[str, int]:
    """``(host, port)`` of ``--sonar oculus:HOST[:PORT]`` (port 52100 by default; an IPv6 address
    in brackets: ``oculus:[fe80::1]:52100``)."""
    kind, sep, rest = str(text).partition(":")
    example = "e.g. oculus:192.168.2.10"
    if kind != "oculus" or not sep or not rest:
        raise ValueError(f"--sonar: expected oculus:HOST[:PORT] ({example}), got {text!r}")
    if rest.startswith("["):
        host, close, tail = rest[1:].partition("]")
        if not close or not host or (tail and not tail.startswith(":")):
            raise ValueError(f"--sonar: expected oculus:[IPv6]:PORT, got {text!r}")
        port = tail[1:] if tail else "52100"
    elif rest.count(":") > 1:
        raise ValueError(f"--sonar: an IPv6 address goes in brackets (oculus:[fe80::1]:52100), got {text!r}")
    else:
        host, sep, port = rest.rpartition(":")
        if not sep:
            host, port = rest, "52100"
    if not host or not port.isdigit() or not 0 < int(port) <= 65535:
        raise ValueError(f"--sonar: expected oculus:HOST[:PORT] with a port in 1..65535, got {text!r}")
    return host, int(port)


def open_live_vehicle(
    vehicle: str,
    sonar: str,
    config: Config,
    *,
    clock: Callable[[], float] | None = None,
    sonar_status_port: int | None = None,
    sonar_status_host: str = "0.0.0.0",
    start: bool = True,
) -> LiveVehicle:
    """A started :class:`LiveVehicle` from the command line's ``--vehicle mavlink:URL`` and
    ``--sonar oculus:HOST[:PORT]``, configured by ``config`` (its ``[live]`` and ``[sonar]``).
    ``sonar_status_port``: the UDP port to hear the sonar's status broadcast on (52102 on a
    vehicle network; the part number and address it carries; None: not heard), bound on
    ``sonar_status_host``. ``start`` False: built, sockets open, threads not started (call
    :meth:`LiveVehicle.start`)."""
    from core.io.mavlink_link import MavlinkLink
    from core.io.oculus import FireSettings
    from core.io.oculus_link import OculusSonar

    url = parse_vehicle_address(vehicle)
    host, port = parse_sonar_address(sonar)
    clock = clock or _monotonic_from_now()
    live = config.live
    link = MavlinkLink(
        url,
        config=live,
        clock=clock,
        cam_tilt_range_deg=(config.pantilt.mech_min_deg, config.pantilt.mech_max_deg),  # MNT1_PITCH_MIN..MAX
    )
    oculus = OculusSonar(
        host=host,
        port=port,
        fire=FireSettings.from_config(config),
        clock=clock,
        vfov_rad=math.radians(config.sonar.vfov_deg),
        fan_height_px=config.sonar.fan_height_px,
        reconnect_min_s=live.reconnect_min_s,
        reconnect_max_s=live.reconnect_max_s,
        status_port=sonar_status_port,
        status_host=sonar_status_host,
    )
    return LiveVehicle(mavlink=link, sonar=oculus, config=config, clock=clock, start=start)
