"""Blueprint Subsea Oculus sonar pings: the SimplePingResult message, from a file or a TCP stream.

The sonar sends each ping over TCP as one message: a 16-byte header, then the fire parameters,
then the ping's results, then ``nBeams`` int16 bearings [1/100 deg], then the image at
``imageOffset`` from the start of the message. Everything is little-endian and packed (no
padding). Offsets from the start of the message (version 0 and 1 of SimplePingResult):

====== ====== ============================  ====== ====== ==============================
offset type   field                         offset type   field
====== ====== ============================  ====== ====== ==============================
0      u16    oculusId (0x4f53)             53     u32    pingId
2      u16    srcDeviceId                   57     u32    status
4      u16    dstDeviceId                   61     f64    frequency [Hz]
6      u16    msgId (0x23 SimplePingResult) 69     f64    temperature (unreliable)
8      u16    msgVersion                    77     f64    pressure (unreliable)
10     u32    payloadSize (after header)    85     f64    speedOfSoundUsed [m/s]
14     u16    spare                         93     u32    pingStartTime
16     u8     masterMode (1 low, 2 high f)  97     u8     dataSize (0: 8 bit, 1: 16 bit, ...)
17     u8     pingRate                      98     f64    rangeResolution [m]
18     u8     networkSpeed                  106    u16    nRanges
19     u8     gammaCorrection               108    u16    nBeams
20     u8     flags                         110    u32    imageOffset
21     f64    range demand [m or %]         114    u32    imageSize
29     f64    gain [%]                      118    u32    messageSize
37     f64    speed of sound demand [m/s]   122    i16[]  bearings [1/100 deg]
45     f64    salinity [ppt]
====== ====== ============================  ====== ====== ==============================

``flags`` bit 2 (0x04) puts a uint32 gain in front of every range row of the image. The image
is range-major: one row per range bin, ``nBeams`` samples in it.

Bearings: the Oculus reports them positive to starboard (its display draws beam 0 on the port
side); the project's bearings are positive to port (the sonar frame's +y), so they are negated
and the columns reversed to keep them ascending. The bearing table is uneven, and the fan is
drawn through it (:class:`core.perception.fan.FanRenderer`).

Version 2 of SimplePingResult (``OculusSimplePingResult2`` of Oculus.h, which liboculus's
DataRx.cpp reads when ``msgVersion == 2``) echoes the longer SimpleFire 2 (``extFlags`` and eight
reserved words: 89 bytes to the end of it), then: pingId 89, status 93, frequency 97,
temperature 105, pressure 113, heading 121, pitch 129, roll 137 [deg, f64 each],
speedOfSoundUsed 145, pingStartTime 153 (f64 seconds since the sonar powered up), dataSize 161,
rangeResolution 162, nRanges 170, nBeams 172, four spare u32 174..189, imageOffset 190,
imageSize 194, messageSize 198, and the bearings at 202 (``sizeof(OculusSimplePingResult2)``,
where liboculus's SimplePingResult.h reads them). The ENSTA Bretagne oculus_driver
(OculusMessage.h) found the gain flag of version 2 unreliable and deduces the per-row gains
from imageSize; so does :func:`parse_ping` for version 2.

The per-row gain is read as a little-endian uint32 (as oculus_driver's helpers.h does;
liboculus's GainData.h reinterprets the same 4 bytes as a float).

The topside sends SimpleFire (msgId 0x15) to configure the sonar: :class:`FireSettings`,
:func:`encode_fire`, :func:`parse_fire`. Version 1 is ``OculusSimpleFireMessage`` (53 bytes),
version 2 ``OculusSimpleFireMessage2`` (89 bytes: + extFlags, + 8 reserved u32). The sonar
announces itself on UDP 52102 with ``OculusStatusMsg`` (142 bytes): :func:`encode_status`,
:func:`parse_status`. Oculus.h gives that message no msgId of its own; liboculus's StatusRx.cpp
and oculus_driver's StatusListener.cpp recognise it by its size, and so does this module (with
the oculusId). Its IP addresses are four bytes in network order (liboculus's SonarStatus.cpp
applies ``ntohl`` to the little-endian word; oculus_driver's print_utils.cpp prints the low byte
first).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

from core.types import SonarFrame, SonarSpec

if TYPE_CHECKING:
    from core.config import Config
    from core.perception.fan import FanRenderer

__all__ = [
    "DATA_PORT",
    "EXT_FLAG_32BIT",
    "FLAG_16BIT",
    "FLAG_512_BEAMS",
    "FLAG_GAIN_ASSIST",
    "FLAG_GAIN_PER_ROW",
    "FLAG_RANGE_METRES",
    "FLAG_SIMPLE_RETURN",
    "MESSAGE_DUMMY",
    "OCULUS_ID",
    "PART_NUMBER_M750D",
    "PING_RATES",
    "SIMPLE_FIRE",
    "SIMPLE_PING_RESULT",
    "STATUS_MESSAGE_SIZE",
    "STATUS_PORT",
    "FireSettings",
    "OculusError",
    "OculusPing",
    "OculusStatus",
    "TcpPingReader",
    "encode_fire",
    "encode_ping",
    "encode_status",
    "is_oculus_file",
    "iter_stream",
    "parse_fire",
    "parse_ping",
    "parse_status",
    "ping_to_frame",
    "read_pings",
]

logger = logging.getLogger(__name__)

OCULUS_ID = 0x4F53
DATA_PORT = 52100
STATUS_PORT = 52102
# OculusMessageType of Oculus.h.
SIMPLE_FIRE = 0x15
SIMPLE_PING_RESULT = 0x23
MESSAGE_DUMMY = 0xFF
# SimpleFire flags: the bits named in liboculus's Constants.h (FlagBits) after Oculus.h's comment.
FLAG_RANGE_METRES = 0x01  # range demand in metres (else percent of the maximum range)
FLAG_16BIT = 0x02  # 16-bit samples (else 8-bit)
FLAG_GAIN_PER_ROW = 0x04  # a uint32 gain in front of every range row
FLAG_SIMPLE_RETURN = 0x08  # answer with SimplePingResult (else the full return message)
FLAG_GAIN_ASSIST = 0x10  # "gain assistance"
FLAG_512_BEAMS = 0x40  # 512 beams (else 256)
EXT_FLAG_32BIT = 0x200  # extFlags of SimpleFire 2: 32-bit samples (Oculus.h's comment)
# PingRateType of Oculus.h: code -> maximum ping rate [Hz]; 5 is standby (no pings).
PING_RATES: dict[int, float] = {0: 10.0, 1: 15.0, 2: 40.0, 3: 5.0, 4: 2.0, 5: 0.0}
PING_RATE_STANDBY = 5
PART_NUMBER_M750D = 1032  # OculusPartNumberType partNumberM750d
# The M750d's maximum ranges by masterMode (liboculus Constants.h, Oculus_M750d): for ranges in percent.
MAX_RANGE_M: dict[int, float] = {1: 120.0, 2: 40.0}
HEADER_SIZE = 16
_HEADER = struct.Struct("<HHHHHIH")
_FIRE = struct.Struct("<BBBBBdddd")  # at 16, the fields of OculusSimpleFireMessage after the header
_FIRE2_TAIL = struct.Struct("<I8I")  # at 53: extFlags, reserved[8] of OculusSimpleFireMessage2
_FIRE_SIZE = HEADER_SIZE + _FIRE.size  # 53
_FIRE2_SIZE = _FIRE_SIZE + _FIRE2_TAIL.size  # 89
_RESULT = struct.Struct("<IIddddIBdHHIII")  # at 53: OculusSimplePingResult after its fire message
_RESULT2 = struct.Struct("<IIddddddddBdHHIIIIIII")  # at 89: OculusSimplePingResult2 after its fire message
_BEARINGS_AT = 122  # sizeof(OculusSimplePingResult)
_BEARINGS2_AT = 202  # sizeof(OculusSimplePingResult2)
# Byte offsets of the fields the checks name, by layout (1: versions 0 and 1, 2: version 2).
_AT: dict[int, dict[str, int]] = {
    1: {
        "dataSize": 97,
        "rangeResolution": 98,
        "nRanges": 106,
        "imageOffset": 110,
        "imageSize": 114,
        "messageSize": 118,
    },
    2: {
        "dataSize": 161,
        "rangeResolution": 162,
        "nRanges": 170,
        "imageOffset": 190,
        "imageSize": 194,
        "messageSize": 198,
    },
}
_STATUS = struct.Struct("<IHHI6I4s4s4s6s8dd")  # at 16: OculusStatusMsg after its header
STATUS_MESSAGE_SIZE = HEADER_SIZE + _STATUS.size  # 142 = sizeof(OculusStatusMsg)
_MAX_MESSAGE = 64 << 20


class OculusError(ValueError):
    """A malformed Oculus message; ``offset`` is its byte offset in the file or stream, ``field``
    the Oculus.h name of the field found wrong (``None`` when it is the stream itself)."""

    def __init__(self, message: str, *, offset: int | None = None, field: str | None = None):
        super().__init__(message)
        self.offset = offset
        self.field = field


@dataclass(frozen=True)
class OculusPing:
    """One SimplePingResult. ``image`` is (n_ranges, n_beams) in the sonar's own column order
    (uint8, or uint16 for 16-bit data); ``bearings_deg`` the sonar's own bearings (positive to
    starboard); ``gains`` the per-row gains when the sonar sent them; ``offset`` where the
    message began in its file or stream [bytes]. ``ping_start_time`` is the raw field of
    version 0/1 (a uint32 whose unit Oculus.h does not give), or the microseconds of version 2's
    ``ping_start_time_s``; heading, pitch, roll [deg] and ``ping_start_time_s`` [s since the
    sonar powered up] are only in version 2 (``None`` otherwise)."""

    msg_version: int
    ping_id: int
    status: int
    master_mode: int
    flags: int
    range_demand: float
    gain_percent: float
    frequency_hz: float
    speed_of_sound_m_s: float
    ping_start_time: int
    range_resolution_m: float
    n_ranges: int
    n_beams: int
    bearings_deg: np.ndarray
    image_offset: int
    image_size: int
    image: np.ndarray
    gains: np.ndarray | None
    image_bytes: bytes
    offset: int = 0
    ping_rate: int = 0
    heading_deg: float | None = None
    pitch_deg: float | None = None
    roll_deg: float | None = None
    ping_start_time_s: float | None = None
    ext_flags: int | None = None

    @property
    def image_crc32(self) -> int:
        """zlib CRC-32 of the image block as sent (gain prefixes included)."""
        return zlib.crc32(self.image_bytes)

    @property
    def range_m(self) -> float:
        """The range the image spans: n_ranges x range resolution [m]."""
        return self.n_ranges * self.range_resolution_m


def _bad(what: str, field: str, at: int, offset: int) -> OculusError:
    return OculusError(f"{field} at offset {offset + at}: {what}", offset=offset + at, field=field)


def _check_header(message: bytes, offset: int, msg_id: int, name: str) -> tuple[int, int]:
    """``(msgVersion, payloadSize)`` of a message that must be ``name`` (id ``msg_id``), versions
    0 to 2; :class:`OculusError` naming the header's field and its byte offset otherwise."""
    n = len(message)
    if n < HEADER_SIZE:
        raise OculusError(
            f"message at offset {offset}: {n} bytes, shorter than the {HEADER_SIZE}-byte header",
            offset=offset,
            field="payloadSize",
        )
    oid, _src, _dst, got_id, version, payload, _spare = _HEADER.unpack_from(message, 0)
    if oid != OCULUS_ID:
        raise _bad(f"0x{oid:04x}, expected 0x{OCULUS_ID:04x}", "oculusId", 0, offset)
    if got_id != msg_id:
        raise _bad(f"0x{got_id:02x} is not {name} (0x{msg_id:02x})", "msgId", 6, offset)
    if version not in (0, 1, 2):
        raise _bad(f"{version} ({name} versions 0, 1 and 2 are read)", "msgVersion", 8, offset)
    return int(version), int(payload)


def parse_ping(message: bytes, *, offset: int = 0) -> OculusPing:
    """Parse one whole Oculus SimplePingResult message (header included), version 0, 1 or 2.

    Raises :class:`OculusError` naming the field and the byte offset (``offset`` + the field's
    place in the message) of the first inconsistency."""
    n = len(message)
    version, payload = _check_header(message, offset, SIMPLE_PING_RESULT, "SimplePingResult")
    layout = 2 if version == 2 else 1
    bearings_at = _BEARINGS2_AT if layout == 2 else _BEARINGS_AT
    if n < bearings_at:
        raise OculusError(
            f"message at offset {offset}: {n} bytes, a SimplePingResult version {version} needs at least {bearings_at}",
            offset=offset,
            field="payloadSize",
        )
    if HEADER_SIZE + payload != n:
        raise _bad(f"{payload} + 16 header bytes != message length {n}", "payloadSize", 10, offset)
    mode, rate, _net, _gamma, flags, rng, gain, _sos, _sal = _FIRE.unpack_from(message, HEADER_SIZE)
    heading = pitch = roll = start_s = None
    ext_flags = None
    if layout == 1:
        (
            ping_id,
            status,
            freq,
            _temp,
            _press,
            sos_used,
            start,
            data_size,
            res,
            n_ranges,
            n_beams,
            image_offset,
            image_size,
            message_size,
        ) = _RESULT.unpack_from(message, _FIRE_SIZE)
    else:
        ext_flags = _FIRE2_TAIL.unpack_from(message, _FIRE_SIZE)[0]
        (
            ping_id,
            status,
            freq,
            _temp,
            _press,
            heading,
            pitch,
            roll,
            sos_used,
            start_s,
            data_size,
            res,
            n_ranges,
            n_beams,
            *_spares,
            image_offset,
            image_size,
            message_size,
        ) = _RESULT2.unpack_from(message, _FIRE2_SIZE)
        start = round(start_s * 1e6) if math.isfinite(start_s) else 0
    at = _AT[layout]
    if message_size != n:
        raise _bad(f"{message_size} != message length {n}", "messageSize", at["messageSize"], offset)
    if n_beams < 2 or n_ranges < 2:
        raise _bad(f"{n_ranges} x {n_beams}, need at least 2 x 2", "nRanges/nBeams", at["nRanges"], offset)
    if not (math.isfinite(res) and res > 0):
        raise _bad(f"{res} is not a positive length", "rangeResolution", at["rangeResolution"], offset)
    if data_size not in (0, 1):
        raise _bad(f"{data_size} (only 8- and 16-bit images are read)", "dataSize", at["dataSize"], offset)
    sample = 1 + data_size
    has_gains = bool(flags & FLAG_GAIN_PER_ROW)
    row = n_beams * sample + (4 if has_gains else 0)
    if layout == 2 and image_size != n_ranges * row:
        # oculus_driver (OculusMessage.h): version 2's gain flag is unreliable, the size tells.
        other = n_beams * sample + (0 if has_gains else 4)
        if image_size == n_ranges * other:
            has_gains, row = not has_gains, other
    if image_size != n_ranges * row:
        raise _bad(f"{image_size} != {n_ranges} rows x {row} bytes", "imageSize", at["imageSize"], offset)
    if image_offset < bearings_at + 2 * n_beams or image_offset + image_size > n:
        raise _bad(
            f"{image_offset} (+{image_size}) does not fit a {n}-byte message after {n_beams} bearings",
            "imageOffset",
            at["imageOffset"],
            offset,
        )
    bearings = np.frombuffer(message, "<i2", n_beams, bearings_at).astype(np.float64) / 100.0
    if np.any(np.diff(bearings) <= 0):
        raise _bad("not strictly ascending", "bearings", bearings_at, offset)
    block = bytes(message[image_offset : image_offset + image_size])
    rows = np.frombuffer(block, np.uint8).reshape(n_ranges, row)
    gains = None
    if has_gains:
        gains = rows[:, :4].copy().view("<u4").reshape(n_ranges)
        rows = rows[:, 4:]
    image = np.ascontiguousarray(rows).view("<u2" if sample == 2 else np.uint8).reshape(n_ranges, n_beams).copy()
    return OculusPing(
        version,
        ping_id,
        status,
        mode,
        flags,
        rng,
        gain,
        freq,
        sos_used,
        start,
        res,
        n_ranges,
        n_beams,
        bearings,
        image_offset,
        image_size,
        image,
        gains,
        block,
        offset,
        ping_rate=rate,
        heading_deg=heading,
        pitch_deg=pitch,
        roll_deg=roll,
        ping_start_time_s=start_s,
        ext_flags=ext_flags,
    )


def _u(name: str, value: int, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < (1 << bits):
        raise ValueError(f"{name}: must be an integer 0..{(1 << bits) - 1}, got {value!r}")
    return int(value)


def _real(name: str, value: float, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name}: must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name}: must be finite and in [{lo}, {hi}], got {value!r}")
    return v


@dataclass(frozen=True)
class FireSettings:
    """The SimpleFire demand (Oculus.h ``OculusSimpleFireMessage``/``2``).

    ``master_mode`` 1 = low frequency (750 kHz on the M750d, wide aperture), 2 = high frequency
    (1.2 MHz, narrow); ``ping_rate`` a PingRateType code (:data:`PING_RATES`; 5 = standby);
    ``network_speed`` [Mbit/s], 0 or 255 = the link's; ``gamma`` the gammaCorrection byte (255 =
    1.0, 127 = 0.5); ``flags`` the FLAG_* bits; ``range_m`` the range demand, in metres with
    :data:`FLAG_RANGE_METRES`, else in percent of the maximum; ``gain_pct`` [%];
    ``sound_speed_m_s`` 0 = the sonar's own, from ``salinity_ppt`` (0 = fresh water);
    ``ext_flags`` the extFlags word of SimpleFire version 2, ``None`` for a version-1 message.
    Every field is checked; a bad one raises ``ValueError`` naming it."""

    master_mode: int = 1
    ping_rate: int = 0
    network_speed: int = 0xFF
    gamma: int = 127
    flags: int = FLAG_RANGE_METRES | FLAG_SIMPLE_RETURN
    range_m: float = 10.0
    gain_pct: float = 50.0
    sound_speed_m_s: float = 0.0
    salinity_ppt: float = 0.0
    ext_flags: int | None = None

    def __post_init__(self) -> None:
        if self.master_mode not in (1, 2) or isinstance(self.master_mode, bool):
            raise ValueError(
                f"FireSettings.master_mode: must be 1 (low frequency) or 2 (high), got {self.master_mode!r}"
            )
        if isinstance(self.ping_rate, bool) or self.ping_rate not in PING_RATES:
            raise ValueError(f"FireSettings.ping_rate: must be a PingRateType code 0..5, got {self.ping_rate!r}")
        for name in ("network_speed", "gamma", "flags"):
            object.__setattr__(self, name, _u(f"FireSettings.{name}", getattr(self, name), 8))
        object.__setattr__(self, "master_mode", int(self.master_mode))
        object.__setattr__(self, "ping_rate", int(self.ping_rate))
        hi = 1000.0 if self.flags & FLAG_RANGE_METRES else 100.0
        rng = _real("FireSettings.range_m", self.range_m, 0.0, hi)
        if rng <= 0.0:
            raise ValueError(f"FireSettings.range_m: must be > 0, got {self.range_m!r}")
        object.__setattr__(self, "range_m", rng)
        object.__setattr__(self, "gain_pct", _real("FireSettings.gain_pct", self.gain_pct, 0.0, 100.0))
        sos = _real("FireSettings.sound_speed_m_s", self.sound_speed_m_s, 0.0, 2000.0)
        if 0.0 < sos < 1000.0:
            raise ValueError(f"FireSettings.sound_speed_m_s: 0 (the sonar's own) or 1000..2000, got {sos}")
        object.__setattr__(self, "sound_speed_m_s", sos)
        object.__setattr__(self, "salinity_ppt", _real("FireSettings.salinity_ppt", self.salinity_ppt, 0.0, 60.0))
        if self.ext_flags is not None:
            object.__setattr__(self, "ext_flags", _u("FireSettings.ext_flags", self.ext_flags, 32))

    @property
    def version(self) -> int:
        """The SimpleFire version these settings are sent as: 2 with ``ext_flags``, else 1."""
        return 1 if self.ext_flags is None else 2

    @property
    def rate_hz(self) -> float:
        """The maximum ping rate the code asks for [Hz]; 0 in standby."""
        return PING_RATES[self.ping_rate]

    def range_metres(self) -> float:
        """The range demand in metres (a percent demand taken of the M750d's maximum range in
        the fired mode: liboculus Constants.h, 120 m at 750 kHz, 40 m at 1.2 MHz)."""
        if self.flags & FLAG_RANGE_METRES:
            return self.range_m
        return self.range_m / 100.0 * MAX_RANGE_M[self.master_mode]

    @classmethod
    def from_config(cls, config: Config) -> FireSettings:
        """The settings of a configuration: range ``sonar.range_m`` in metres, frequency mode,
        ping rate, gain and gamma from ``live.oculus_*``; 8-bit samples, no per-row gain, simple
        return, 512 beams when ``sonar.n_beams`` is over 256; the sonar's own speed of sound,
        fresh water; a version-1 message."""
        live = config.live
        flags = FLAG_RANGE_METRES | FLAG_SIMPLE_RETURN
        if config.sonar.n_beams > 256:
            flags |= FLAG_512_BEAMS
        return cls(
            master_mode=live.oculus_master_mode,
            ping_rate=live.oculus_ping_rate,
            gamma=live.oculus_gamma,
            flags=flags,
            range_m=config.sonar.range_m,
            gain_pct=live.oculus_gain_pct,
        )


def _check_version(version: int, allowed: tuple[int, ...], what: str) -> int:
    if isinstance(version, bool) or version not in allowed:
        raise ValueError(f"version: {what} versions are {allowed}, got {version!r}")
    return int(version)


def _fire_bytes(fire: FireSettings, *, layout: int, flags: int | None = None) -> bytes:
    body = _FIRE.pack(
        fire.master_mode,
        fire.ping_rate,
        fire.network_speed,
        fire.gamma,
        fire.flags if flags is None else flags,
        fire.range_m,
        fire.gain_pct,
        fire.sound_speed_m_s,
        fire.salinity_ppt,
    )
    if layout == 2:
        body += _FIRE2_TAIL.pack(fire.ext_flags or 0, *([0] * 8))
    return body


def encode_fire(fire: FireSettings, *, version: int | None = None, src: int = 0, dst: int = 0) -> bytes:
    """The SimpleFire message (header included) of ``fire``: version 1 (53 bytes) or 2 (89 bytes,
    with extFlags); by default the version ``fire.version`` says. ``src``/``dst`` are the header's
    device ids (the sonar ignores dstDeviceId: liboculus SonarConfiguration.cpp)."""
    if not isinstance(fire, FireSettings):
        raise ValueError(f"fire: expected FireSettings, got {type(fire).__name__}")
    version = _check_version(fire.version if version is None else version, (1, 2), "SimpleFire")
    if version == 1 and fire.ext_flags:
        raise ValueError(f"version: 1 has no extFlags, but fire.ext_flags is 0x{fire.ext_flags:x}")
    src, dst = _u("src", src, 16), _u("dst", dst, 16)
    body = _fire_bytes(fire, layout=version)
    return _HEADER.pack(OCULUS_ID, src, dst, SIMPLE_FIRE, version, len(body), 0) + body


def parse_fire(message: bytes, *, offset: int = 0) -> FireSettings:
    """The settings of one whole SimpleFire message (version 0 or 1: 53 bytes; 2: 89 bytes).
    Raises :class:`OculusError` naming the field and its byte offset."""
    n = len(message)
    version, payload = _check_header(message, offset, SIMPLE_FIRE, "SimpleFire")
    size = _FIRE2_SIZE if version == 2 else _FIRE_SIZE
    if payload != size - HEADER_SIZE or n != size:
        raise _bad(
            f"{payload} (message of {n} bytes); SimpleFire version {version} has {size - HEADER_SIZE}",
            "payloadSize",
            10,
            offset,
        )
    mode, rate, net, gamma, flags, rng, gain, sos, sal = _FIRE.unpack_from(message, HEADER_SIZE)
    ext = _FIRE2_TAIL.unpack_from(message, _FIRE_SIZE)[0] if version == 2 else None
    names = {
        "master_mode": ("masterMode", 16),
        "ping_rate": ("pingRate", 17),
        "network_speed": ("networkSpeed", 18),
        "gamma": ("gammaCorrection", 19),
        "flags": ("flags", 20),
        "range_m": ("range", 21),
        "gain_pct": ("gainPercent", 29),
        "sound_speed_m_s": ("speedOfSound", 37),
        "salinity_ppt": ("salinity", 45),
        "ext_flags": ("extFlags", 53),
    }
    try:
        return FireSettings(mode, rate, net, gamma, flags, rng, gain, sos, sal, ext)
    except ValueError as exc:
        attr = str(exc).split(":", 1)[0].removeprefix("FireSettings.")
        field, at = names.get(attr, ("message", 0))
        raise OculusError(f"{field} at offset {offset + at}: {exc}", offset=offset + at, field=field) from None


def _centidegrees(bearings_rad: np.ndarray) -> np.ndarray:
    """The project's bearings (ascending, positive to port) as the Oculus table: int16 hundredths
    of a degree, positive to starboard, ascending (the columns reversed)."""
    cd: np.ndarray = np.round(-np.rad2deg(bearings_rad[::-1]) * 100.0)
    if cd.size and (cd.min() < -32768 or cd.max() > 32767):
        raise ValueError("bearings_rad: beyond the int16 hundredths of a degree of the Oculus table")
    if np.any(np.diff(cd) <= 0):
        raise ValueError("bearings_rad: two bearings fall on the same 0.01 deg of the Oculus table")
    table: np.ndarray = cd.astype("<i2")
    return table


def encode_ping(
    *,
    image_u8: np.ndarray,
    bearings_rad: np.ndarray,
    range_resolution_m: float,
    fire: FireSettings,
    ping_id: int,
    ping_start_time_s: float,
    frequency_hz: float,
    sound_speed_m_s: float,
    version: int = 1,
    heading_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
    gain_per_row: bool = False,
    image_offset: int | None = None,
) -> bytes:
    """One SimplePingResult message (header included) of a polar image in the PROJECT's
    conventions: ``image_u8`` (n_ranges, n_beams), bin 0 nearest, columns in ``bearings_rad``
    order (ascending, positive to port). The message carries the sonar's order (bearings positive
    to starboard, the columns reversed), so :func:`parse_ping` then :func:`ping_to_frame` give
    the image back, and the bearings to the table's 0.01 deg.

    ``fire`` is echoed (as the sonar echoes the fire it answers); with :data:`FLAG_16BIT` in
    ``fire.flags`` the samples are 16-bit (value x 256, which :func:`ping_to_frame` shifts back).
    ``gain_per_row`` puts a uint32 gain of 1 in front of every row and sets
    :data:`FLAG_GAIN_PER_ROW` in the echoed flags. ``version`` 1 has no heading, pitch or roll
    and a uint32 pingStartTime, written here in microseconds (Oculus.h gives no unit); version 2
    has them all and a float64 pingStartTime [s]. ``image_offset`` (default: right after the
    bearings) may leave padding before the image, as the real sonar does (at 2048)."""
    version = _check_version(version, (1, 2), "SimplePingResult")
    if not isinstance(fire, FireSettings):
        raise ValueError(f"fire: expected FireSettings, got {type(fire).__name__}")
    image = np.asarray(image_u8)
    if image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError(f"image_u8: expected a 2-D uint8 array, got {image.dtype} of shape {image.shape}")
    n_ranges, n_beams = image.shape
    if not (2 <= n_ranges <= 0xFFFF and 2 <= n_beams <= 0xFFFF):
        raise ValueError(f"image_u8: {n_ranges} x {n_beams}; nRanges and nBeams must be 2..65535")
    bearings = np.asarray(bearings_rad, dtype=np.float64)
    if bearings.shape != (n_beams,) or not np.all(np.isfinite(bearings)):
        raise ValueError(f"bearings_rad: expected {n_beams} finite bearings, got shape {bearings.shape}")
    if np.any(np.diff(bearings) <= 0):
        raise ValueError("bearings_rad: must be strictly ascending")
    table = _centidegrees(bearings)
    res = _real("range_resolution_m", range_resolution_m, 0.0, 1e3)
    if res <= 0.0:
        raise ValueError(f"range_resolution_m: must be > 0, got {range_resolution_m!r}")
    ping_id = _u("ping_id", ping_id, 32)
    start_s = _real("ping_start_time_s", ping_start_time_s, 0.0, 1e9)
    freq = _real("frequency_hz", frequency_hz, 1.0, 1e9)
    sos = _real("sound_speed_m_s", sound_speed_m_s, 1.0, 1e4)
    attitude = [
        _real(n, v, -360.0, 360.0)
        for n, v in (("heading_deg", heading_deg), ("pitch_deg", pitch_deg), ("roll_deg", roll_deg))
    ]
    wide = bool(fire.flags & FLAG_16BIT)
    flags = (fire.flags | FLAG_GAIN_PER_ROW) if gain_per_row else (fire.flags & ~FLAG_GAIN_PER_ROW)
    samples = image[:, ::-1]
    if wide:
        samples = samples.astype("<u2") << 8
    rows = np.ascontiguousarray(samples).view(np.uint8).reshape(n_ranges, -1)
    if gain_per_row:
        rows = np.concatenate([np.ones((n_ranges, 1), "<u4").view(np.uint8), rows], axis=1)
    block = rows.tobytes()
    bearings_at = _BEARINGS2_AT if version == 2 else _BEARINGS_AT
    first = bearings_at + 2 * n_beams
    if image_offset is None:
        image_offset = first
    if (
        isinstance(image_offset, bool)
        or not isinstance(image_offset, int)
        or not first <= image_offset <= first + (1 << 20)
    ):
        raise ValueError(f"image_offset: must be an integer from {first} (after the bearings), got {image_offset!r}")
    total = image_offset + len(block)
    if total >= 1 << 32:
        raise ValueError(f"image_u8: a {total}-byte message does not fit payloadSize")
    head = _HEADER.pack(OCULUS_ID, 0, 0, SIMPLE_PING_RESULT, version, total - HEADER_SIZE, 0)
    echo = _fire_bytes(fire, layout=version, flags=flags)
    data_size = 1 if wide else 0
    if version == 1:
        result = _RESULT.pack(
            ping_id,
            0,
            freq,
            0.0,
            0.0,
            sos,
            round(start_s * 1e6) & 0xFFFFFFFF,
            data_size,
            res,
            n_ranges,
            n_beams,
            image_offset,
            len(block),
            total,
        )
    else:
        result = _RESULT2.pack(
            ping_id,
            0,
            freq,
            0.0,
            0.0,
            *attitude,
            sos,
            start_s,
            data_size,
            res,
            n_ranges,
            n_beams,
            0,
            0,
            0,
            0,
            image_offset,
            len(block),
            total,
        )
    out = b"".join((head, echo, result, table.tobytes(), bytes(image_offset - first), block))
    assert len(out) == total
    return out


@dataclass(frozen=True)
class OculusStatus:
    """One status broadcast (Oculus.h ``OculusStatusMsg``, UDP 52102). ``device_ip`` etc. are
    dotted quads; ``status`` the raw status word (bits 0-2 OculusMasterStatusType, 3 = main
    program running; liboculus StatusRx.cpp reads the rest); ``firmware`` the six words of
    OculusVersionInfo; ``temperatures_c`` the eight temperature fields."""

    device_ip: str
    part_number: int
    device_id: int = 0
    device_type: int = 1
    status: int = 3
    ip_mask: str = "255.255.255.0"
    connected_ip: str = "0.0.0.0"
    mac: str = "00:00:00:00:00:00"
    firmware: tuple[int, ...] = (0, 0, 0, 0, 0, 0)
    temperatures_c: tuple[float, ...] = (0.0,) * 8
    pressure_bar: float = 0.0
    msg_id: int = 0


def encode_status(
    *,
    part_number: int = PART_NUMBER_M750D,
    device_ip: str = "127.0.0.1",
    ip_mask: str = "255.255.255.0",
    connected_ip: str = "0.0.0.0",
    device_id: int = 0,
    device_type: int = 1,
    status: int = 3,
    mac: str = "00:00:00:00:00:00",
    firmware: tuple[int, ...] = (0, 0, 0, 0, 0, 0),
    temperatures_c: tuple[float, ...] = (0.0,) * 8,
    pressure_bar: float = 0.0,
    msg_id: int = 0,
) -> bytes:
    """The 142-byte status broadcast of a sonar (``OculusStatusMsg``): by default an M750d (part
    1032), an imaging sonar (deviceType 1), running its main program (status 3). ``msg_id`` fills
    the header's msgId, for which Oculus.h names no value."""
    addresses = []
    for name, ip in (("device_ip", device_ip), ("ip_mask", ip_mask), ("connected_ip", connected_ip)):
        if not isinstance(ip, str) or ip.count(".") != 3:
            raise ValueError(f"{name}: not a dotted IPv4 address: {ip!r}")
        try:
            addresses.append(socket.inet_aton(ip))
        except OSError:
            raise ValueError(f"{name}: not a dotted IPv4 address: {ip!r}") from None
    try:
        mac_b = bytes(int(x, 16) for x in mac.split(":"))
    except (ValueError, AttributeError):
        mac_b = b""
    if len(mac_b) != 6:
        raise ValueError(f"mac: expected six hex bytes as aa:bb:cc:dd:ee:ff, got {mac!r}")
    if len(firmware) != 6 or len(temperatures_c) != 8:
        raise ValueError("firmware: six words and temperatures_c: eight values expected")
    body = _STATUS.pack(
        _u("device_id", device_id, 32),
        _u("device_type", device_type, 16),
        _u("part_number", part_number, 16),
        _u("status", status, 32),
        *(_u("firmware", w, 32) for w in firmware),
        *addresses,
        mac_b,
        *(_real("temperatures_c", t, -1e6, 1e6) for t in temperatures_c),
        _real("pressure_bar", pressure_bar, -1e6, 1e6),
    )
    head = _HEADER.pack(OCULUS_ID, device_id & 0xFFFF, 0, _u("msg_id", msg_id, 16), 0, len(body), 0)
    return head + body


def parse_status(message: bytes) -> OculusStatus:
    """One status broadcast datagram. Raises :class:`OculusError` naming what is wrong."""
    n = len(message)
    if n != STATUS_MESSAGE_SIZE:
        raise OculusError(
            f"status message: {n} bytes, an OculusStatusMsg has {STATUS_MESSAGE_SIZE}", offset=0, field="payloadSize"
        )
    oid, _src, _dst, msg_id, _version, payload, _spare = _HEADER.unpack_from(message, 0)
    if oid != OCULUS_ID:
        raise _bad(f"0x{oid:04x}, expected 0x{OCULUS_ID:04x}", "oculusId", 0, 0)
    if payload != _STATUS.size:
        raise _bad(f"{payload}, an OculusStatusMsg has {_STATUS.size}", "payloadSize", 10, 0)
    dev_id, dev_type, part, status, *rest = _STATUS.unpack_from(message, HEADER_SIZE)
    firmware, (ip, mask, connected, mac), temps, pressure = rest[:6], rest[6:10], rest[10:18], rest[18]
    return OculusStatus(
        device_ip=socket.inet_ntoa(ip),
        part_number=part,
        device_id=dev_id,
        device_type=dev_type,
        status=status,
        ip_mask=socket.inet_ntoa(mask),
        connected_ip=socket.inet_ntoa(connected),
        mac=":".join(f"{b:02x}" for b in mac),
        firmware=tuple(firmware),
        temperatures_c=tuple(temps),
        pressure_bar=pressure,
        msg_id=msg_id,
    )


def _read_exact(read: Callable[[int], bytes], n: int, what: str, offset: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        part = read(n - got)
        if not part:
            if got == 0 and what == "header":
                return b""
            raise OculusError(f"{what} at offset {offset}: stream ended after {got} of {n} bytes", offset=offset)
        chunks.append(part)
        got += len(part)
    return b"".join(chunks)


def iter_stream(
    read: Callable[[int], bytes], *, start_offset: int = 0, pings_only: bool = True
) -> Iterator[OculusPing]:
    """Messages from a byte source ``read(n) -> bytes`` (a file's or a socket's), one after the
    other; messages other than SimplePingResult are skipped. Ends cleanly at the end of the
    source between messages; a message cut short raises :class:`OculusError` with its offset."""
    offset = start_offset
    while True:
        head = _read_exact(read, HEADER_SIZE, "header", offset)
        if not head:
            return
        oid, _s, _d, msg_id, _v, payload, _sp = _HEADER.unpack(head)
        if oid != OCULUS_ID:
            raise OculusError(
                f"oculusId at offset {offset}: 0x{oid:04x}, expected 0x{OCULUS_ID:04x} (not an Oculus stream, "
                "or out of step)",
                offset=offset,
            )
        if payload > _MAX_MESSAGE:
            raise OculusError(
                f"payloadSize at offset {offset + 10}: {payload} bytes is implausible", offset=offset + 10
            )
        body = _read_exact(read, payload, f"message of {HEADER_SIZE + payload} bytes", offset)
        if msg_id == SIMPLE_PING_RESULT or not pings_only:
            yield parse_ping(head + body, offset=offset)
        offset += HEADER_SIZE + payload


def read_pings(path: str | os.PathLike[str]) -> list[OculusPing]:
    """Every SimplePingResult in a file of recorded Oculus traffic, in order."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return list(iter_stream(f.read))
    except OSError as exc:
        raise OculusError(f"{path}: cannot read ({exc})") from None
    except OculusError as exc:
        raise OculusError(f"{path}: {exc}", offset=exc.offset) from None


def is_oculus_file(path: str | os.PathLike[str]) -> bool:
    """True when the file starts with an Oculus message header."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
    except OSError:
        return False
    return len(head) == 2 and struct.unpack("<H", head)[0] == OCULUS_ID


class TcpPingReader:
    """Pings from an Oculus sonar (or anything speaking its protocol) over TCP.

    ``TcpPingReader(host, port, timeout_s=...)`` connects; iterate it for pings, ``close()`` or
    use it as a context manager. The sonar's data port is 52100. A silent link raises
    :class:`OculusError` after ``timeout_s``."""

    def __init__(self, host: str, port: int = 52100, *, timeout_s: float = 5.0):
        if not (isinstance(port, int) and 0 < port < 65536):
            raise ValueError(f"port: must be an integer 1..65535, got {port!r}")
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as exc:
            raise OculusError(f"{host}:{port}: cannot connect ({exc})") from None
        self._file: BinaryIO = self._sock.makefile("rb")
        self.address = f"{host}:{port}"
        logger.info("%s: connected to the Oculus data port", self.address)

    def _read(self, n: int) -> bytes:
        try:
            return self._file.read(n)
        except TimeoutError:
            raise OculusError(f"{self.address}: no data within the timeout") from None
        except OSError as exc:
            raise OculusError(f"{self.address}: read failed ({exc})") from None

    def __iter__(self) -> Iterator[OculusPing]:
        return iter_stream(self._read)

    def close(self) -> None:
        try:
            self._file.close()
        finally:
            self._sock.close()

    def __enter__(self) -> TcpPingReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_RENDERERS: dict[tuple[bytes, float, int, int, float], FanRenderer] = {}


def ping_spec(ping: OculusPing, *, vfov_rad: float = math.radians(12.0)) -> SonarSpec:
    """The ping's geometry in the project's conventions (bearings positive to port, ascending).
    The vertical aperture is not in the message: ``vfov_rad`` gives it."""
    bearings = -np.deg2rad(ping.bearings_deg[::-1])
    steps = np.diff(bearings)
    return SonarSpec(
        range_max_m=ping.range_m,
        hfov_rad=float(bearings[-1] - bearings[0]),
        vfov_rad=vfov_rad,
        n_beams=ping.n_beams,
        beam_width_rad=float(np.median(steps)),
        n_bins=ping.n_ranges,
        range_min_m=0.0,
        bearings_rad=bearings,
        sound_speed_m_s=ping.speed_of_sound_m_s if ping.speed_of_sound_m_s > 0 else 1500.0,
    )


def ping_to_frame(
    ping: OculusPing,
    *,
    t_s: float,
    fan_height_px: int | None = None,
    vfov_rad: float = math.radians(12.0),
    frame_id: int | None = None,
) -> SonarFrame:
    """A :class:`SonarFrame` of one ping: the polar image (16-bit data scaled to 8 bits) with its
    columns in ascending port-positive bearing order, and its fan drawn through the real bearing
    table at ``fan_height_px`` (default: one pixel per range bin)."""
    from core.perception.fan import FanRenderer

    spec = ping_spec(ping, vfov_rad=vfov_rad)
    polar = ping.image[:, ::-1]
    if polar.dtype != np.uint8:
        polar = (polar >> 8).astype(np.uint8)
    height = int(fan_height_px or ping.n_ranges)
    assert spec.bearings_rad is not None  # SonarSpec.__post_init__ always sets it
    key = (spec.bearings_rad.tobytes(), spec.range_max_m, spec.n_bins, height, spec.vfov_rad)
    renderer = _RENDERERS.get(key)
    if renderer is None:
        if len(_RENDERERS) > 8:
            _RENDERERS.clear()
        renderer = _RENDERERS[key] = FanRenderer(spec, height_px=height)
    polar = np.ascontiguousarray(polar)
    return SonarFrame(
        t_s=t_s,
        image=renderer.render(polar),
        spec=renderer.spec,
        polar=polar,
        frame_id=ping.ping_id if frame_id is None else frame_id,
    )
