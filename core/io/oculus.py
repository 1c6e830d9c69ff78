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
    from core.perception.fan import FanRenderer

__all__ = [
    "OCULUS_ID",
    "SIMPLE_PING_RESULT",
    "OculusError",
    "OculusPing",
    "TcpPingReader",
    "is_oculus_file",
    "iter_stream",
    "parse_ping",
    "ping_to_frame",
    "read_pings",
]

logger = logging.getLogger(__name__)

OCULUS_ID = 0x4F53
SIMPLE_PING_RESULT = 0x23
HEADER_SIZE = 16
_HEADER = struct.Struct("<HHHHHIH")
_FIRE = struct.Struct("<BBBBBdddd")  # at 16
_RESULT = struct.Struct("<IIddddIBdHHIII")  # at 53
_BEARINGS_AT = 122
_MAX_MESSAGE = 64 << 20


class OculusError(ValueError):
    """A malformed Oculus message; ``offset`` is its byte offset in the file or stream."""

    def __init__(self, message: str, *, offset: int | None = None):
        super().__init__(message)
        self.offset = offset


@dataclass(frozen=True)
class OculusPing:
    """One SimplePingResult. ``image`` is (n_ranges, n_beams) in the sonar's own column order
    (uint8, or uint16 for 16-bit data); ``bearings_deg`` the sonar's own bearings (positive to
    starboard); ``gains`` the per-row gains when the sonar sent them; ``offset`` where the
    message began in its file or stream [bytes]."""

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

    @property
    def image_crc32(self) -> int:
        """zlib CRC-32 of the image block as sent (gain prefixes included)."""
        return zlib.crc32(self.image_bytes)

    @property
    def range_m(self) -> float:
        """The range the image spans: n_ranges x range resolution [m]."""
        return self.n_ranges * self.range_resolution_m


def parse_ping(message: bytes, *, offset: int = 0) -> OculusPing:
    """Parse one whole Oculus SimplePingResult message (header included).

    Raises :class:`OculusError` naming the field and the byte offset (``offset`` + the field's
    place in the message) of the first inconsistency."""
    n = len(message)
    if n < _BEARINGS_AT:
        raise OculusError(
            f"message at offset {offset}: {n} bytes, a SimplePingResult needs at least {_BEARINGS_AT}", offset=offset
        )
    oid, _src, _dst, msg_id, version, payload, _spare = _HEADER.unpack_from(message, 0)
    if oid != OCULUS_ID:
        raise OculusError(f"oculusId at offset {offset}: 0x{oid:04x}, expected 0x{OCULUS_ID:04x}", offset=offset)
    if msg_id != SIMPLE_PING_RESULT:
        raise OculusError(
            f"msgId at offset {offset + 6}: 0x{msg_id:02x} is not SimplePingResult (0x23)", offset=offset + 6
        )
    if version not in (0, 1):
        raise OculusError(
            f"msgVersion at offset {offset + 8}: {version} (only SimplePingResult versions 0 and 1 are read)",
            offset=offset + 8,
        )
    if HEADER_SIZE + payload != n:
        raise OculusError(
            f"payloadSize at offset {offset + 10}: {payload} + 16 header bytes != message length {n}",
            offset=offset + 10,
        )
    mode, _rate, _net, _gamma, flags, rng, gain, _sos, _sal = _FIRE.unpack_from(message, 16)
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
    ) = _RESULT.unpack_from(message, 53)
    if message_size != n:
        raise OculusError(
            f"messageSize at offset {offset + 118}: {message_size} != message length {n}", offset=offset + 118
        )
    if n_beams < 2 or n_ranges < 2:
        raise OculusError(
            f"nRanges/nBeams at offset {offset + 106}: {n_ranges} x {n_beams}, need at least 2 x 2", offset=offset + 106
        )
    if not (math.isfinite(res) and res > 0):
        raise OculusError(
            f"rangeResolution at offset {offset + 98}: {res} is not a positive length", offset=offset + 98
        )
    if data_size not in (0, 1):
        raise OculusError(
            f"dataSize at offset {offset + 97}: {data_size} (only 8- and 16-bit images are read)", offset=offset + 97
        )
    sample = 1 + data_size
    row = n_beams * sample + (4 if flags & 0x04 else 0)
    if image_size != n_ranges * row:
        raise OculusError(
            f"imageSize at offset {offset + 114}: {image_size} != {n_ranges} rows x {row} bytes", offset=offset + 114
        )
    if image_offset < _BEARINGS_AT + 2 * n_beams or image_offset + image_size > n:
        raise OculusError(
            f"imageOffset at offset {offset + 110}: {image_offset} (+{image_size}) does not fit a {n}-byte message "
            f"after {n_beams} bearings",
            offset=offset + 110,
        )
    bearings = np.frombuffer(message, "<i2", n_beams, _BEARINGS_AT).astype(np.float64) / 100.0
    if np.any(np.diff(bearings) <= 0):
        raise OculusError(
            f"bearings at offset {offset + _BEARINGS_AT}: not strictly ascending", offset=offset + _BEARINGS_AT
        )
    block = bytes(message[image_offset : image_offset + image_size])
    rows = np.frombuffer(block, np.uint8).reshape(n_ranges, row)
    gains = None
    if flags & 0x04:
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
