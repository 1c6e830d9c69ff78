"""Where a live vehicle is: the command line's ``--vehicle mavlink:URL`` and ``--sonar
oculus:HOST[:PORT]``, checked, and the :class:`core.io.live.LiveVehicle` they open.

``--vehicle mavlink:URL``: ``URL`` is a pymavlink connection string (``mavutil.mavlink_connection``)
of one of the forms :data:`MAVLINK_SCHEMES` names: ``udpin:HOST:PORT`` listens (what a topside does
for BlueOS, which sends to ``udpout:192.168.2.1:14550``; port 0 takes any free port),
``udpout:HOST:PORT`` sends first, ``tcp:HOST:PORT`` dials, ``tcpin:HOST:PORT`` accepts (``udp`` is
pymavlink's alias of ``udpin``). HOST is an IPv4 address or a name: pymavlink's ``mavudp`` and
``mavtcp`` (``mavutil.py``) open ``AF_INET`` sockets. Serial ports are not offered: ArduSub on a
BlueROV2 is reached through BlueOS over the tether's Ethernet.

``--sonar oculus:HOST[:PORT]``: the Oculus's address and its TCP data port (default
:data:`OCULUS_DATA_PORT` 52100, the port Blueprint's ViewPoint uses; liboculus
``include/liboculus/Constants.h`` names it too). An IPv6 address goes in brackets:
``oculus:[fe80::1]:52100``.

Every refusal is a ``ValueError`` naming the option, what was given and what is expected.
"""

from __future__ import annotations

import importlib
import ipaddress
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from core.config import Config
    from core.io.live import LiveVehicle

__all__ = [
    "MAVLINK_SCHEMES",
    "OCULUS_DATA_PORT",
    "MavlinkSource",
    "SonarSource",
    "open_live_vehicle",
    "parse_sonar_source",
    "parse_vehicle_source",
]

MAVLINK_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
"""The pymavlink connection kinds ``--vehicle mavlink:KIND:HOST:PORT`` takes."""

OCULUS_DATA_PORT = 52100
"""The Oculus's TCP data port (SimpleFire in, SimplePingResult out)."""

_LISTENING = ("udpin", "udp", "tcpin")  # these bind: port 0 asks the system for a free one


@dataclass(frozen=True)
class MavlinkSource:
    """A checked ``--vehicle``: ``url`` is the pymavlink connection string (``scheme:host:port``)."""

    scheme: str
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"

    @property
    def listens(self) -> bool:
        """True when the topside waits for the vehicle (it binds ``host:port``)."""
        return self.scheme in _LISTENING


@dataclass(frozen=True)
class SonarSource:
    """A checked ``--sonar``: the Oculus's host and TCP data port."""

    host: str
    port: int = OCULUS_DATA_PORT


def _check_host(option: str, given: str, host: str) -> str:
    if not host:
        raise ValueError(f"{option}: no host in {given!r}")
    if any(c.isspace() for c in host) or "/" in host or "@" in host:
        raise ValueError(f"{option}: {host!r} in {given!r} is not a host name or an address")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        labels = host.rstrip(".").split(".")
        if not all(lab and len(lab) <= 63 and all(c.isalnum() or c == "-" for c in lab) for lab in labels):
            raise ValueError(f"{option}: {host!r} in {given!r} is not a host name or an address") from None
    return host


def _check_port(option: str, given: str, text: str, *, zero_ok: bool) -> int:
    if not text.isdigit():
        raise ValueError(f"{option}: the port {text!r} in {given!r} is not a number")
    port = int(text)
    lo = 0 if zero_ok else 1
    if not lo <= port <= 65535:
        raise ValueError(f"{option}: the port {port} in {given!r} must be in {lo}..65535")
    return port


def _split_host_port(option: str, given: str, text: str) -> tuple[str, str | None]:
    """``HOST[:PORT]`` or ``[V6ADDR][:PORT]`` -> (host, port text or None)."""
    if text.startswith("["):
        end = text.find("]")
        if end < 0:
            raise ValueError(f"{option}: an unclosed '[' in {given!r} (an IPv6 address goes in brackets)")
        host, rest = text[1:end], text[end + 1 :]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"{option}: {host!r} in {given!r} is not an IPv6 address") from None
        if not rest:
            return host, None
        if not rest.startswith(":"):
            raise ValueError(f"{option}: expected ':PORT' after ']' in {given!r}, got {rest!r}")
        return host, rest[1:]
    if text.count(":") > 1:
        raise ValueError(f"{option}: put an IPv6 address in brackets, as in [{text}], in {given!r}")
    host, sep, port = text.partition(":")
    return host, (port if sep else None)


def parse_vehicle_source(text: str, *, option: str = "--vehicle") -> MavlinkSource:
    """``mavlink:SCHEME:HOST:PORT`` (SCHEME one of :data:`MAVLINK_SCHEMES`), checked; ValueError
    naming what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"{option}: expected a string such as mavlink:udpin:0.0.0.0:14550, got {text!r}")
    kind, sep, url = text.partition(":")
    if not sep or kind != "mavlink":
        raise ValueError(
            f"{option}: {text!r} is not a vehicle this console can drive; expected mavlink:URL, as in "
            "mavlink:udpin:0.0.0.0:14550 (ArduSub through BlueOS)"
        )
    scheme, sep, rest = url.partition(":")
    if not sep or scheme not in MAVLINK_SCHEMES:
        raise ValueError(
            f"{option}: {url!r} is not a MAVLink connection this console takes; expected one of "
            f"{', '.join(s + ':HOST:PORT' for s in MAVLINK_SCHEMES)}"
        )
    if rest.startswith("[") or rest.count(":") > 1:
        raise ValueError(
            f"{option}: {text!r}: pymavlink's UDP and TCP links take an IPv4 address or a host name "
            "(mavutil.py opens AF_INET sockets and splits HOST:PORT at the one colon)"
        )
    host, port = _split_host_port(option, text, rest)
    if port is None:
        raise ValueError(f"{option}: no port in {text!r}; expected {scheme}:HOST:PORT (BlueOS sends to 14550)")
    return MavlinkSource(
        scheme=scheme,
        host=_check_host(option, text, host),
        port=_check_port(option, text, port, zero_ok=scheme in _LISTENING),
    )


def parse_sonar_source(text: str, *, option: str = "--sonar") -> SonarSource:
    """``oculus:HOST[:PORT]`` (PORT default :data:`OCULUS_DATA_PORT`), checked; ValueError naming
    what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"{option}: expected a string such as oculus:192.168.2.10, got {text!r}")
    kind, sep, rest = text.partition(":")
    if not sep or kind != "oculus":
        raise ValueError(
            f"{option}: {text!r} is not a sonar this console reads; expected oculus:HOST[:PORT], as in "
            f"oculus:192.168.2.10 (an Oculus M750d, TCP port {OCULUS_DATA_PORT})"
        )
    host, port = _split_host_port(option, text, rest)
    return SonarSource(
        host=_check_host(option, text, host),
        port=OCULUS_DATA_PORT if port is None else _check_port(option, text, port, zero_ok=False),
    )


def open_live_vehicle(
    vehicle: str | MavlinkSource,
    sonar: str | SonarSource,
    config: Config,
    *,
    clock: Callable[[], float] | None = None,
    start: bool = True,
) -> LiveVehicle:
    """The :class:`core.io.live.LiveVehicle` of ``--vehicle`` and ``--sonar`` (strings are
    parsed first: a bad one is a ValueError naming it), its links built from ``config.live``
    (and the sonar's fire settings from ``config.sonar`` and ``config.live``), stamping with
    ``clock`` (default: ``time.monotonic`` from now), started unless ``start=False``."""
    from core.config import Config
    from core.io.live import LiveVehicle
    from core.io.mavlink_link import MavlinkLink
    from core.io.oculus_link import OculusSonar

    fire_settings = importlib.import_module("core.io.oculus").FireSettings

    mav = vehicle if isinstance(vehicle, MavlinkSource) else parse_vehicle_source(vehicle)
    son = sonar if isinstance(sonar, SonarSource) else parse_sonar_source(sonar)
    if not isinstance(config, Config):
        raise ValueError(f"config: expected a core.config.Config, got {type(config).__name__}")
    config = config.validate()
    if clock is None:
        epoch = time.monotonic()

        def clock() -> float:
            return time.monotonic() - epoch

    live = config.live
    link = MavlinkLink(mav.url, config=live, clock=clock)
    try:
        oculus = OculusSonar(
            host=son.host,
            port=son.port,
            fire=fire_settings.from_config(config),
            clock=clock,
            vfov_rad=math.radians(config.sonar.vfov_deg),
            reconnect_min_s=live.reconnect_min_s,
            reconnect_max_s=live.reconnect_max_s,
        )
    except BaseException:
        link.close()
        raise
    try:
        return LiveVehicle(mavlink=link, sonar=oculus, config=config, clock=clock, start=start)
    except BaseException:
        oculus.close()
        link.close()
        raise
