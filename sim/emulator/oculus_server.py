"""The emulator's Oculus sonar: the simulator's sonar frames served over the Oculus network
protocol, on real sockets (TCP data port, UDP status broadcast).

:class:`OculusServer` is driven by the emulator's loop: each :meth:`OculusServer.service` call
(non-blocking) accepts clients, reads their SimpleFire messages, sends each new frame to every
client that fired and is not in standby as a SimplePingResult of the version it fired with, at
no more than its fired ping rate, and sends the status broadcast when it is due.

How a frame becomes a ping, as a real sonar would answer the fire:

- range: the fired range (metres, or percent of the M750d's maximum in the fired mode: liboculus
  Constants.h) at the frame's range resolution; the frame's bins are cropped, or the image
  zero-padded beyond the simulated range;
- gain: the simulated image is taken as what the sonar gives at 50 %; the fired gain scales it
  linearly (``gain_pct / 50``), clipped to 0..255 (a simplification: the real receiver's gain
  curve is not published);
- beams: without FLAG_512_BEAMS an image of more than 256 beams is cut to 256 evenly picked
  beams (the M750d forms 256 or 512, liboculus Constants.h FlagBits);
- samples: 16-bit when FLAG_16BIT was fired (value x 256), a uint32 gain of 1 per row when
  FLAG_GAIN_PER_ROW was fired;
- frequency: 750 kHz in mode 1 and 1.2 MHz in mode 2 (the M750d's two modes);
- speed of sound: the fired one, or the frame's when the fire leaves it to the sonar (0);
- pingId: the frame's ``frame_id`` (so a topside frame names the simulated frame it shows);
- standby (pingRate 5): no pings, a messageDummy (msgId 0xff, no payload) once a second, as
  oculus_driver's utils.h expects of the real sonar after a standby fire.

A client that sends garbage (no 0x4f53 where a header should start, an implausible payloadSize,
a SimpleFire :func:`core.io.oculus.parse_fire` refuses) is dropped with a log line; nothing
raises out of :meth:`OculusServer.service`.
"""

from __future__ import annotations

import logging
import math
import socket
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from core.io.oculus import (
    _HEADER,
    FLAG_512_BEAMS,
    FLAG_GAIN_PER_ROW,
    HEADER_SIZE,
    MESSAGE_DUMMY,
    OCULUS_ID,
    PART_NUMBER_M750D,
    SIMPLE_FIRE,
    FireSettings,
    OculusError,
    encode_ping,
    encode_status,
    parse_fire,
)
from core.types import SonarFrame, SonarSpec

__all__ = ["FREQUENCY_HZ", "OculusServer"]

logger = logging.getLogger(__name__)

FREQUENCY_HZ = {1: 750e3, 2: 1.2e6}  # the M750d's masterMode 1 and 2
_REFERENCE_GAIN_PCT = 50.0
_MAX_CLIENT_PAYLOAD = 4096  # the topside sends SimpleFire (37 or 73 bytes of payload) and little else
_MAGIC = OCULUS_ID.to_bytes(2, "little")
_DUMMY = _HEADER.pack(OCULUS_ID, 0, 0, MESSAGE_DUMMY, 0, 0, 0)


@dataclass
class _Client:
    sock: socket.socket
    peer: str
    buf: bytearray = field(default_factory=bytearray)
    out: bytearray = field(default_factory=bytearray)
    fire: FireSettings | None = None
    next_s: float = -math.inf
    received: int = 0
    pings_sent: int = 0
    next_dummy_s: float = -math.inf


class OculusServer:
    """The emulated sonar (see the module's docstring).

    ``host``/``port`` the data port to listen on (port 0: any free one, see :attr:`address`);
    ``spec`` the simulated sonar's geometry (the frames carry their own); ``part_number`` what
    the status broadcast announces (the M750d is 1032); ``status_port`` the UDP port the status
    goes to (``None``: no broadcast) at ``status_host`` (a broadcast address such as
    192.168.2.255 on a vehicle network), ``status_hz`` times a second; ``device_ip`` the address
    the status names (default ``host`` when it is an IPv4 address, else 127.0.0.1);
    ``max_clients`` the connections served at once; ``max_backlog_bytes`` the unsent bytes a slow
    client may hold before its pings are skipped."""

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 52100,
        spec: SonarSpec,
        part_number: int = PART_NUMBER_M750D,
        status_port: int | None = 52102,
        status_host: str = "127.0.0.1",
        status_hz: float = 1.0,
        device_ip: str | None = None,
        max_clients: int = 4,
        max_backlog_bytes: int = 8 << 20,
    ):
        if not isinstance(spec, SonarSpec):
            raise ValueError(f"spec: expected SonarSpec, got {type(spec).__name__}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port < 65536:
            raise ValueError(f"port: must be an integer 0..65535, got {port!r}")
        if status_port is not None and (
            isinstance(status_port, bool) or not isinstance(status_port, int) or not 0 < status_port < 65536
        ):
            raise ValueError(f"status_port: must be None or an integer 1..65535, got {status_port!r}")
        if isinstance(part_number, bool) or not isinstance(part_number, int) or not 0 <= part_number <= 0xFFFF:
            raise ValueError(f"part_number: must be an integer 0..65535, got {part_number!r}")
        if not (math.isfinite(status_hz) and 0.0 < status_hz <= 100.0):
            raise ValueError(f"status_hz: must be in (0, 100], got {status_hz!r}")
        if not isinstance(max_clients, int) or max_clients < 1:
            raise ValueError(f"max_clients: must be an integer >= 1, got {max_clients!r}")
        self.spec = spec
        self.part_number = part_number
        if device_ip is None:
            device_ip = host if _is_ipv4(host) and host != "0.0.0.0" else "127.0.0.1"
        if not _is_ipv4(device_ip):
            raise ValueError(f"device_ip: not a dotted IPv4 address: {device_ip!r}")
        self.device_ip = device_ip
        self._status_to = None if status_port is None else (status_host, status_port)
        self._status_period_s = 1.0 / status_hz
        self._next_status_s = -math.inf
        self._max_clients = max_clients
        self._max_backlog = int(max_backlog_bytes)
        self.fired: FireSettings | None = None
        self.pings_sent = 0
        self.pings_skipped = 0
        self.status_sent = 0
        self.clients_dropped = 0
        self._clients: list[_Client] = []
        self._t0_s: float | None = None
        self._last_frame_t = -math.inf
        self._warned: set[str] = set()
        self._closed = False
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            # The port can be bound again at once after close() (a restarted emulator).
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(max_clients)
            self._listener.setblocking(False)
        except OSError:
            self._listener.close()
            raise
        bound = self._listener.getsockname()
        self._address = (str(bound[0]), int(bound[1]))
        self._status_sock: socket.socket | None = None
        if self._status_to is not None:
            self._status_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._status_sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self._status_sock.setblocking(False)
        logger.info("Oculus emulator on TCP %s:%d (part number %d)", *self._address, part_number)

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) the data port is actually bound to."""
        return self._address

    @property
    def clients(self) -> int:
        """The connections open now."""
        return len(self._clients)

    def close(self) -> None:
        """Close every connection and socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for c in self._clients:
            c.sock.close()
        self._clients.clear()
        self._listener.close()
        if self._status_sock is not None:
            self._status_sock.close()

    def __enter__(self) -> OculusServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def service(self, now_s: float, frames: Sequence[SonarFrame]) -> None:
        """Serve the sockets once, without blocking: accept, read the fires, send each frame of
        ``frames`` not sent before (newer ``t_s`` than any seen) to the clients due a ping,
        send the status broadcast when due. ``now_s`` is the emulator's clock [s]."""
        if self._closed:
            return
        try:
            now_s = float(now_s)
            if not math.isfinite(now_s):
                raise ValueError(f"now_s: must be finite, got {now_s}")
            if self._t0_s is None:
                self._t0_s = now_s
            self._accept()
            for c in list(self._clients):
                self._read(c)
            for frame in frames:
                if frame.t_s > self._last_frame_t:
                    self._last_frame_t = frame.t_s
                    self._serve_frame(frame, now_s)
            for c in self._clients:
                if c.fire is not None and c.fire.rate_hz == 0.0 and now_s >= c.next_dummy_s:
                    c.out.extend(_DUMMY)  # standby: no pings, a messageDummy a second
                    c.next_dummy_s = now_s + 1.0
            for c in list(self._clients):
                self._flush(c)
            self._broadcast(now_s)
        except Exception:  # the emulator's loop must go on
            logger.exception("Oculus emulator: service failed")

    # ---- the sockets ----

    def _drop(self, c: _Client, why: str, *, garbage: bool = False) -> None:
        (logger.warning if garbage else logger.info)("Oculus emulator: client %s dropped: %s", c.peer, why)
        c.sock.close()
        if c in self._clients:
            self._clients.remove(c)
        if garbage:
            self.clients_dropped += 1

    def _accept(self) -> None:
        while True:
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                logger.warning("Oculus emulator: accept failed: %s", exc)
                return
            name = f"{peer[0]}:{peer[1]}"
            if len(self._clients) >= self._max_clients:
                logger.warning("Oculus emulator: client %s refused: %d connections already", name, len(self._clients))
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.append(_Client(sock, name))
            logger.info("Oculus emulator: client %s connected", name)

    def _read(self, c: _Client) -> None:
        while True:
            try:
                data = c.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._drop(c, f"read failed ({exc})")
                return
            if not data:
                self._drop(c, "closed the connection")
                return
            c.buf.extend(data)
        while len(c.buf) >= 2:
            offset = c.received
            if c.buf[:2] != _MAGIC:
                found = int.from_bytes(c.buf[:2], "little")
                self._drop(c, f"oculusId at offset {offset}: 0x{found:04x}, expected 0x4f53", garbage=True)
                return
            if len(c.buf) < HEADER_SIZE:
                return
            _oid, _src, _dst, msg_id, _version, payload, _spare = _HEADER.unpack_from(c.buf, 0)
            if payload > _MAX_CLIENT_PAYLOAD:
                self._drop(c, f"payloadSize at offset {offset + 10}: {payload} bytes is implausible", garbage=True)
                return
            size = HEADER_SIZE + payload
            if len(c.buf) < size:
                return
            message = bytes(c.buf[:size])
            del c.buf[:size]
            c.received += size
            if msg_id != SIMPLE_FIRE:
                logger.debug("Oculus emulator: client %s: message 0x%02x ignored", c.peer, msg_id)
                continue
            try:
                fire = parse_fire(message, offset=offset)
            except OculusError as exc:
                self._drop(c, f"SimpleFire refused: {exc}", garbage=True)
                return
            if c.fire != fire:
                logger.info("Oculus emulator: client %s fired %s", c.peer, fire)
            c.fire = fire
            c.next_s = c.next_dummy_s = -math.inf  # a new fire answers at once
            self.fired = fire

    def _flush(self, c: _Client) -> None:
        while c.out:
            try:
                sent = c.sock.send(c.out)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._drop(c, f"send failed ({exc})")
                return
            del c.out[:sent]

    def _broadcast(self, now_s: float) -> None:
        if self._status_sock is None or self._status_to is None or now_s < self._next_status_s:
            return
        self._next_status_s += self._status_period_s
        if self._next_status_s <= now_s:  # the first, or after a stall: one period from now
            self._next_status_s = now_s + self._status_period_s
        connected = self._clients[0].peer.rsplit(":", 1)[0] if self._clients else "0.0.0.0"
        message = encode_status(
            part_number=self.part_number,
            device_ip=self.device_ip,
            connected_ip=connected if _is_ipv4(connected) else "0.0.0.0",
        )
        try:
            self._status_sock.sendto(message, self._status_to)
            self.status_sent += 1
        except OSError as exc:  # nobody listening (ECONNREFUSED on loopback), no route, ...
            logger.debug("Oculus emulator: status to %s:%d: %s", *self._status_to, exc)

    # ---- the pings ----

    def _serve_frame(self, frame: SonarFrame, now_s: float) -> None:
        cache: dict[tuple[FireSettings, int], bytes | None] = {}
        for c in self._clients:
            fire = c.fire
            if fire is None or fire.rate_hz <= 0.0:
                continue
            period = 1.0 / fire.rate_hz
            if now_s < c.next_s - 0.2 * period:
                continue
            # Each ping moves the next one a full period on (so the long-run rate is at most the
            # fired one), and at least 0.8 period after this one; a frame up to 0.2 period early
            # still goes (the simulator's frames jitter).
            c.next_s = max(c.next_s + period, now_s + 0.8 * period)
            if len(c.out) > self._max_backlog:
                self.pings_skipped += 1
                continue
            key = (fire, fire.version)
            if key not in cache:
                cache[key] = self._ping(frame, fire, now_s)
            message = cache[key]
            if message is None:
                continue
            c.out.extend(message)
            c.pings_sent += 1
            self.pings_sent += 1

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning("Oculus emulator: %s", text)

    def _ping(self, frame: SonarFrame, fire: FireSettings, now_s: float) -> bytes | None:
        """The SimplePingResult of ``frame`` as fired by ``fire``, or None (logged once)."""
        if frame.polar is None:
            self._warn_once("polar", "a frame without its polar image cannot be sent; skipped")
            return None
        spec = frame.spec
        bearings = np.asarray(spec.bearings_rad, dtype=np.float64)
        polar = frame.polar
        if not fire.flags & FLAG_512_BEAMS and spec.n_beams > 256:
            keep = np.unique(np.round(np.linspace(0, spec.n_beams - 1, 256)).astype(int))
            polar, bearings = polar[:, keep], bearings[keep]
        res = spec.range_resolution_m
        n_ranges = min(max(round(fire.range_metres() / res), 2), 0xFFFF)
        centres = (np.arange(n_ranges) + 0.5) * res
        src = np.floor((centres - spec.range_min_m) / res).astype(np.int64)
        inside = (src >= 0) & (src < spec.n_bins)
        image = np.zeros((n_ranges, polar.shape[1]), np.float64)
        image[inside] = polar[src[inside]]
        image *= fire.gain_pct / _REFERENCE_GAIN_PCT
        image_u8 = np.clip(np.round(image), 0, 255).astype(np.uint8)
        assert self._t0_s is not None
        try:
            message = encode_ping(
                image_u8=image_u8,
                bearings_rad=bearings,
                range_resolution_m=res,
                fire=fire,
                ping_id=frame.frame_id & 0xFFFFFFFF,
                ping_start_time_s=max(0.0, now_s - self._t0_s),
                frequency_hz=FREQUENCY_HZ[fire.master_mode],
                sound_speed_m_s=fire.sound_speed_m_s or spec.sound_speed_m_s,
                version=fire.version,
                gain_per_row=bool(fire.flags & FLAG_GAIN_PER_ROW),
            )
        except ValueError as exc:
            self._warn_once(f"encode {exc}", f"frame {frame.frame_id} cannot be sent: {exc}")
            return None
        return message


def _is_ipv4(text: str) -> bool:
    try:
        socket.inet_aton(text)
    except (OSError, TypeError):
        return False
    return isinstance(text, str) and text.count(".") == 3
