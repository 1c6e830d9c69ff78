"""The topside's link to an Oculus sonar: its TCP data stream (port 52100) and its UDP status
broadcast (port 52102).

:class:`OculusSonar` owns one daemon thread. It dials the sonar, sends the SimpleFire that
configures it (at once, after :meth:`OculusSonar.configure` and after every reconnection), reads
the stream message by message and turns each good SimplePingResult into a
:class:`core.types.SonarFrame` stamped ``clock()`` at the moment the whole message had arrived.
The session loop drains frames and :class:`core.types.VehicleEvent` s with
:meth:`OculusSonar.poll`.

The stream is read as liboculus's DataRx.cpp reads it (:class:`StreamReader`, which has no
sockets): find the 0x4f53 oculusId, read the 16-byte header, read ``payloadSize`` more bytes.
What is wrong is counted by reason in :attr:`SonarLinkStatus.bad` and reported as a
``bad_input`` event naming the field and its byte offset in the connection's stream, and reading
goes on:

- ``oculus_id``: bytes where a header should start; skipped to the next 0x4f53;
- ``payload_size``: a payloadSize over ``max_payload_bytes`` (skipped to the next 0x4f53), or too
  short for the SimplePingResult it announces, or disagreeing with the ping's messageSize;
- ``image_size``: an imageSize that is not nRanges x (nBeams x sample size, + 4 with row gains);
- ``ping_fields``: any other field :func:`core.io.oculus.parse_ping` refuses;
- ``truncated``: the stream cut in the middle of a message;
- ``status``: a status datagram that is not a 142-byte OculusStatusMsg.

When the stream drops, cannot be opened, or stays silent for ``stall_timeout_s`` while the sonar
should be pinging, the link dials again after a wait that doubles from ``reconnect_min_s`` to
``reconnect_max_s`` (back to the minimum once a connection has delivered a ping). Nothing raises
out of the thread.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, BinaryIO

from core.io.oculus import (
    _BEARINGS2_AT,
    _BEARINGS_AT,
    _HEADER,
    HEADER_SIZE,
    OCULUS_ID,
    SIMPLE_PING_RESULT,
    FireSettings,
    OculusError,
    encode_fire,
    parse_ping,
    parse_status,
    ping_to_frame,
)
from core.types import SonarFrame, VehicleEvent

__all__ = ["BAD_REASONS", "Message", "OculusSonar", "Refusal", "SonarLinkStatus", "StreamReader"]

logger = logging.getLogger(__name__)

_MAGIC = OCULUS_ID.to_bytes(2, "little")  # b"SO"
BAD_REASONS = ("oculus_id", "payload_size", "image_size", "ping_fields", "truncated", "status")
_FIELD_REASONS = {"imageSize": "image_size", "payloadSize": "payload_size", "messageSize": "payload_size"}
_RATE_WINDOW_S = 5.0
_MAX_BAD_EVENTS = 100  # per connection; beyond it bad input is counted and logged, not reported


@dataclass(frozen=True)
class SonarLinkStatus:
    """A snapshot of the link. ``last_ping_s`` is the clock time of the last good ping;
    ``rate_hz`` the ping rate over the last 5 s; ``reconnects`` the connections made after the
    first; ``bad`` the refusals by reason (:data:`BAD_REASONS`); ``part_number`` and
    ``device_ip`` come from the status broadcast (``None`` before one arrived);
    ``retry_delay_s`` the wait before the next attempt to connect (the backoff)."""

    address: str
    connected: bool
    pings: int
    last_ping_s: float | None
    rate_hz: float
    reconnects: int
    bad: dict[str, int] = field(default_factory=dict)
    part_number: int | None = None
    device_ip: str | None = None
    fire: FireSettings | None = None
    connect_failures: int = 0
    other_messages: int = 0
    dropped_frames: int = 0
    bytes_received: int = 0
    recording: bool = False
    last_error: str = ""
    retry_delay_s: float = 0.0


@dataclass(frozen=True)
class Message:
    """One whole message of the stream: its msgId, its bytes (header included) and the byte
    offset where it began."""

    msg_id: int
    offset: int
    data: bytes


@dataclass(frozen=True)
class Refusal:
    """Bytes of the stream refused: ``reason`` one of :data:`BAD_REASONS`, ``detail`` naming the
    field and its byte offset."""

    reason: str
    detail: str


class StreamReader:
    """Cuts an Oculus TCP byte stream into whole messages, however it was split, as
    liboculus's DataRx.cpp does: the 0x4f53 oculusId, the 16-byte header, ``payloadSize`` more
    bytes. Where no oculusId starts a header, or the payloadSize is over ``max_payload_bytes``,
    the bytes are refused once and skipped to the next 0x4f53 (resynchronisation). A
    SimplePingResult whose payloadSize is too short for its version is refused whole. No
    sockets, no threads: :class:`OculusSonar` feeds it what it receives."""

    def __init__(self, *, max_payload_bytes: int = 16 << 20):
        if not isinstance(max_payload_bytes, int) or max_payload_bytes < HEADER_SIZE:
            raise ValueError(f"max_payload_bytes: must be an integer >= 16, got {max_payload_bytes!r}")
        self._max = max_payload_bytes
        self._buf = bytearray()
        self._skipping = False
        self.offset = 0  # the stream offset of the first byte not yet taken

    def feed(self, data: bytes) -> list[Message | Refusal]:
        """Add received bytes; every message and refusal they complete, in stream order."""
        out: list[Message | Refusal] = []
        buf = self._buf
        buf.extend(data)
        while buf:
            if self._skipping:
                i = buf.find(_MAGIC)
                if i < 0:
                    drop = len(buf) - (1 if buf[-1:] == _MAGIC[:1] else 0)
                    del buf[:drop]
                    self.offset += drop
                    break
                del buf[:i]
                self.offset += i
                self._skipping = False
            if len(buf) < 2:
                break
            if buf[:2] != _MAGIC:
                found = int.from_bytes(buf[:2], "little")
                out.append(
                    Refusal(
                        "oculus_id",
                        f"oculusId at stream offset {self.offset}: 0x{found:04x}, expected 0x{OCULUS_ID:04x}; "
                        "resynchronising on the next 0x4f53",
                    )
                )
                self._skipping = True
                continue
            if len(buf) < HEADER_SIZE:
                break
            _oid, _src, _dst, msg_id, version, payload, _spare = _HEADER.unpack_from(buf, 0)
            if payload > self._max:
                out.append(
                    Refusal(
                        "payload_size",
                        f"payloadSize at stream offset {self.offset + 10}: {payload} bytes, more than the "
                        f"{self._max} a message may have; resynchronising on the next 0x4f53",
                    )
                )
                del buf[:2]
                self.offset += 2
                self._skipping = True
                continue
            size = HEADER_SIZE + payload
            if len(buf) < size:
                break
            message = bytes(buf[:size])
            del buf[:size]
            offset = self.offset
            self.offset += size
            need = (_BEARINGS2_AT if version == 2 else _BEARINGS_AT) - HEADER_SIZE
            if msg_id == SIMPLE_PING_RESULT and version in (0, 1, 2) and payload < need:
                out.append(
                    Refusal(
                        "payload_size",
                        f"payloadSize at stream offset {offset + 10}: {payload} bytes, too short for a "
                        f"SimplePingResult version {version} ({need} at least); message skipped",
                    )
                )
                continue
            out.append(Message(msg_id, offset, message))
        return out

    def end(self) -> Refusal | None:
        """The stream has ended: a refusal when it was cut in the middle of a message."""
        cut = None
        if self._buf and not self._skipping:
            cut = Refusal("truncated", f"stream cut at offset {self.offset}: {len(self._buf)} bytes of a message")
        self._buf.clear()
        self._skipping = False
        return cut


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


class OculusSonar:
    """The topside client of an Oculus sonar (see the module's docstring).

    ``host``/``port`` the sonar's data port; ``fire`` the first SimpleFire; ``clock()`` the
    session's monotonic clock [s]; ``vfov_rad`` the vertical aperture the frames carry (not in
    the message); ``status_port`` the UDP port of the status broadcast to listen on (``None``:
    none; 0: any free port, see :attr:`status_address`), bound on ``status_host``;
    ``fan_height_px`` the height of the frames' fan images (default: one pixel per range bin);
    ``max_payload_bytes`` the largest payloadSize believed; ``stall_timeout_s`` the silence
    after which a connection that should be pinging is dropped and dialled again (``None``:
    never); ``max_queued_frames`` the frames kept for :meth:`poll` (the oldest go first)."""

    def __init__(
        self,
        *,
        host: str,
        port: int = 52100,
        fire: FireSettings,
        clock: Callable[[], float],
        vfov_rad: float,
        reconnect_min_s: float = 0.2,
        reconnect_max_s: float = 2.0,
        status_port: int | None = None,
        status_host: str = "0.0.0.0",
        fan_height_px: int | None = None,
        connect_timeout_s: float = 2.0,
        max_payload_bytes: int = 16 << 20,
        stall_timeout_s: float | None = 5.0,
        max_queued_frames: int = 32,
    ):
        if not isinstance(host, str) or not host:
            raise ValueError(f"host: must be a host name or address, got {host!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ValueError(f"port: must be an integer 1..65535, got {port!r}")
        if status_port is not None and (
            isinstance(status_port, bool) or not isinstance(status_port, int) or not 0 <= status_port < 65536
        ):
            raise ValueError(f"status_port: must be None or an integer 0..65535, got {status_port!r}")
        if not isinstance(fire, FireSettings):
            raise ValueError(f"fire: expected FireSettings, got {type(fire).__name__}")
        if not callable(clock):
            raise ValueError("clock: must be a callable returning seconds")
        self._vfov_rad = _positive("vfov_rad", vfov_rad)
        if self._vfov_rad >= math.pi:
            raise ValueError(f"vfov_rad: must be < pi, got {vfov_rad!r}")
        self._min_s = _positive("reconnect_min_s", reconnect_min_s)
        self._max_s = _positive("reconnect_max_s", reconnect_max_s)
        if self._max_s < self._min_s:
            raise ValueError(f"reconnect_max_s: must be >= reconnect_min_s={self._min_s}, got {reconnect_max_s!r}")
        self._connect_timeout_s = _positive("connect_timeout_s", connect_timeout_s)
        self._stall_s = None if stall_timeout_s is None else _positive("stall_timeout_s", stall_timeout_s)
        if fan_height_px is not None and (not isinstance(fan_height_px, int) or fan_height_px < 2):
            raise ValueError(f"fan_height_px: must be None or an integer >= 2, got {fan_height_px!r}")
        if not isinstance(max_payload_bytes, int) or max_payload_bytes < 1024:
            raise ValueError(f"max_payload_bytes: must be an integer >= 1024, got {max_payload_bytes!r}")
        if not isinstance(max_queued_frames, int) or max_queued_frames < 1:
            raise ValueError(f"max_queued_frames: must be an integer >= 1, got {max_queued_frames!r}")
        self.host, self.port = host, port
        self.address = f"{host}:{port}"
        self._clock = clock
        self._fan_height_px = fan_height_px
        self._max_payload = max_payload_bytes
        self._max_frames = max_queued_frames
        self._status_port = status_port
        self._status_host = status_host
        self._status_sock: socket.socket | None = None
        self.status_address: tuple[str, int] | None = None
        self._arrivals: collections.deque[float] = collections.deque(maxlen=10000)

        self._lock = threading.Lock()
        self._fire = fire
        self._fire_pending = False
        self._queue: collections.deque[SonarFrame | VehicleEvent] = collections.deque()
        self._queued_frames = 0
        self._sink: BinaryIO | None = None
        self._sink_lock = threading.Lock()  # held while the thread writes, so record_raw(None) waits for it
        self._connected = False
        self._connections = 0
        self._connect_failures = 0
        self._pings = 0
        self._last_ping_s: float | None = None
        self._bad: dict[str, int] = {}
        self._other = 0
        self._dropped = 0
        self._bytes = 0
        self._part_number: int | None = None
        self._device_ip: str | None = None
        self._last_error = ""
        self._delay_s = self._min_s

        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._thread: threading.Thread | None = None
        self._closed = False
        # The stream's reader, touched only by the thread.
        self._reader = StreamReader(max_payload_bytes=max_payload_bytes)
        self._bad_events = 0

    # ---- the session loop's side ----

    def start(self) -> None:
        """Bind the status port (when asked) and start the link's thread."""
        if self._thread is not None or self._closed:
            raise RuntimeError("OculusSonar.start: already started (or closed)")
        if self._status_port is not None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((self._status_host, self._status_port))
                s.setblocking(False)
                self._status_sock = s
                host, port = s.getsockname()[:2]
                self.status_address = (str(host), int(port))
            except OSError as exc:
                s.close()
                self._event("sonar", f"status broadcast not heard: cannot bind UDP {self._status_port} ({exc})")
        self._thread = threading.Thread(target=self._run, name=f"oculus {self.address}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (joined), close every socket. The raw sink stays the caller's."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=self._connect_timeout_s + 5.0)
            if self._thread.is_alive():
                logger.warning("%s: the Oculus link's thread did not stop", self.address)
        for s in (self._status_sock, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        with self._sink_lock:
            self._sink = None

    def __enter__(self) -> OculusSonar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def poll(self) -> list[SonarFrame | VehicleEvent]:
        """Every frame and event since the last call, in arrival order."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
            self._queued_frames = 0
        return items

    def configure(self, fire: FireSettings) -> None:
        """Send ``fire`` to the sonar now (when connected) and after every reconnection."""
        if not isinstance(fire, FireSettings):
            raise ValueError(f"fire: expected FireSettings, got {type(fire).__name__}")
        with self._lock:
            self._fire = fire
            self._fire_pending = True
        self._wake()

    @property
    def arrivals_s(self) -> collections.deque[float]:
        """The clock times of the last 10000 good pings' arrivals (a copy taken under the
        link's lock: iterating the live deque while the thread appends would fail)."""
        with self._lock:
            return collections.deque(self._arrivals, maxlen=self._arrivals.maxlen)

    @property
    def fire(self) -> FireSettings:
        """The SimpleFire the link sends."""
        with self._lock:
            return self._fire

    def record_raw(self, sink: BinaryIO | None) -> None:
        """From now on append every good ping message, as received, to ``sink`` (``None``:
        stop). The result is the Oculus file format :func:`core.io.oculus.read_pings` reads.
        After this returns, the previous sink is written no more; closing it is the caller's."""
        if sink is not None and not callable(getattr(sink, "write", None)):
            raise ValueError(f"sink: expected a binary file or None, got {type(sink).__name__}")
        with self._sink_lock:
            self._sink = sink

    def status(self) -> SonarLinkStatus:
        """An immutable snapshot, safe from any thread."""
        now = self._clock()
        with self._lock:
            recent = [t for t in self._arrivals if t >= now - _RATE_WINDOW_S]
            span = recent[-1] - recent[0] if len(recent) >= 2 else 0.0
            return SonarLinkStatus(
                address=self.address,
                connected=self._connected,
                pings=self._pings,
                last_ping_s=self._last_ping_s,
                rate_hz=(len(recent) - 1) / span if span > 0 else 0.0,
                reconnects=max(0, self._connections - 1),
                bad=dict(self._bad),
                part_number=self._part_number,
                device_ip=self._device_ip,
                fire=self._fire,
                connect_failures=self._connect_failures,
                other_messages=self._other,
                dropped_frames=self._dropped,
                bytes_received=self._bytes,
                recording=self._sink is not None,
                last_error=self._last_error,
                retry_delay_s=self._delay_s,
            )

    # ---- the thread ----

    def _wake(self) -> None:
        with contextlib.suppress(OSError):  # the pipe is full (a wake-up is pending anyway) or closed
            self._wake_w.send(b"x")

    def _event(self, kind: str, detail: str) -> None:
        try:
            t = float(self._clock())
        except Exception:  # a clock that fails must not stop the link
            t = 0.0
        event = VehicleEvent(t if math.isfinite(t) else 0.0, kind, detail)
        with self._lock:
            self._queue.append(event)
        (logger.warning if kind == "bad_input" else logger.info)("%s: %s", self.address, detail)

    def _count(self, reason: str, detail: str) -> None:
        with self._lock:
            self._bad[reason] = self._bad.get(reason, 0) + 1
            self._last_error = detail
        self._bad_events += 1
        if self._bad_events <= _MAX_BAD_EVENTS:
            self._event("bad_input", f"{reason}: {detail}")
            if self._bad_events == _MAX_BAD_EVENTS:
                self._event("bad_input", "further bad input on this connection is counted, not reported")
        else:
            logger.debug("%s: %s: %s", self.address, reason, detail)

    def _wait(self, timeout_s: float, sock: socket.socket | None = None) -> bool:
        """Wait up to ``timeout_s`` for ``sock`` to be readable, a wake-up or the stop, serving
        the status socket meanwhile. True when ``sock`` is readable."""
        watch: list[socket.socket] = [self._wake_r]
        if sock is not None:
            watch.append(sock)
        if self._status_sock is not None:
            watch.append(self._status_sock)
        try:
            readable, _, _ = select.select(watch, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return False
        if self._wake_r in readable:
            try:
                while self._wake_r.recv(256):
                    pass
            except OSError:
                pass
        if self._status_sock is not None and self._status_sock in readable:
            self._read_status()
        return sock is not None and sock in readable

    def _read_status(self) -> None:
        assert self._status_sock is not None
        for _ in range(16):
            try:
                data, sender = self._status_sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                logger.debug("%s: status socket: %s", self.address, exc)
                return
            try:
                st = parse_status(data)
            except OculusError as exc:
                self._count("status", f"status datagram from {sender[0]}:{sender[1]}: {exc}")
                continue
            with self._lock:
                first = self._part_number is None
                changed = (self._part_number, self._device_ip) != (st.part_number, st.device_ip)
                self._part_number, self._device_ip = st.part_number, st.device_ip
            if first or changed:
                self._event("sonar", f"status: part number {st.part_number} at {st.device_ip}")

    def _backoff(self, *, reset: bool = False) -> float:
        """The wait before the next attempt; the one after it doubles (up to the maximum)."""
        with self._lock:
            if reset:
                self._delay_s = self._min_s
            delay = self._delay_s
            self._delay_s = min(2.0 * delay, self._max_s)
        return delay

    def _sleep(self, delay_s: float) -> None:
        """Wait ``delay_s`` (serving the status socket), or until the link stops."""
        deadline = time.monotonic() + delay_s
        while not self._stop.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            self._wait(remaining)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                sock = self._connect()
                if sock is None:
                    self._sleep(self._backoff())
                    continue
                delivered = self._session(sock)
                if not self._stop.is_set():
                    self._sleep(self._backoff(reset=delivered))
            except Exception as exc:  # nothing may kill the link's thread
                logger.exception("%s: the Oculus link failed", self.address)
                with self._lock:
                    self._connected = False
                    self._last_error = f"internal error: {exc!r}"
                self._event("sonar", f"internal error: {exc!r}; reconnecting")
                self._sleep(self._backoff())

    def _connect(self) -> socket.socket | None:
        """One attempt to open the stream (each address of the host in turn, IPv4 first),
        interruptible by close(). None on failure."""
        try:
            infos = socket.getaddrinfo(self.host, self.port, socket.AF_UNSPEC, socket.SOCK_STREAM)
        except OSError as exc:
            self._connect_failed(f"cannot resolve {self.address} ({exc})")
            return None
        infos.sort(key=lambda info: info[0] != socket.AF_INET)
        errors = []
        for family, kind, proto, _name, addr in infos:
            if self._stop.is_set():
                return None
            try:
                return self._dial(family, kind, proto, addr)
            except OSError as exc:
                errors.append(str(exc))
        self._connect_failed(f"cannot connect to {self.address} ({'; '.join(dict.fromkeys(errors))})")
        return None

    def _dial(self, family: int, kind: int, proto: int, addr: tuple[Any, ...]) -> socket.socket | None:
        sock = socket.socket(family, kind, proto)
        try:
            sock.setblocking(False)
            err = sock.connect_ex(addr)
            if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
                raise OSError(err, os.strerror(err))
            deadline = time.monotonic() + self._connect_timeout_s
            while err != 0:
                if self._stop.is_set():
                    sock.close()
                    return None
                _, writable, _ = select.select([self._wake_r], [sock], [], 0.1)
                if writable:
                    err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                    if err:
                        raise OSError(err, os.strerror(err))
                    break
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no answer within {self._connect_timeout_s:g} s")
            sock.setblocking(True)
            sock.settimeout(2.0)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        except BaseException:
            sock.close()
            raise
        return sock

    def _connect_failed(self, detail: str) -> None:
        with self._lock:
            self._connect_failures += 1
            first = self._last_error != detail
            self._last_error = detail
        if first:  # a failure repeating itself is counted, not reported again
            self._event("sonar", detail)
        else:
            logger.debug("%s: %s", self.address, detail)

    def _send_fire(self, sock: socket.socket) -> None:
        with self._lock:
            fire = self._fire
            self._fire_pending = False
        sock.sendall(encode_fire(fire))
        logger.info(
            "%s: SimpleFire v%d sent: mode %d, rate code %d, range %g, gain %g %%, flags 0x%02x",
            self.address,
            fire.version,
            fire.master_mode,
            fire.ping_rate,
            fire.range_m,
            fire.gain_pct,
            fire.flags,
        )

    def _session(self, sock: socket.socket) -> bool:
        """Read one connection until it drops or the link stops. True when it gave a ping."""
        self._reader = StreamReader(max_payload_bytes=self._max_payload)
        self._bad_events = 0
        pings_before = self._pings
        with self._lock:
            self._connected = True
            self._connections += 1
            self._last_error = ""
        self._event("sonar", f"connected to {self.address}")
        reason = "stopped"
        try:
            self._send_fire(sock)
            last_data = time.monotonic()
            while not self._stop.is_set():
                with self._lock:
                    pending = self._fire_pending
                    standby = self._fire.rate_hz == 0.0
                if pending:
                    self._send_fire(sock)
                    last_data = time.monotonic()
                if self._wait(0.25, sock):
                    data = sock.recv(1 << 20)
                    t = self._clock()
                    if not data:
                        reason = "the sonar closed the stream"
                        break
                    last_data = time.monotonic()
                    with self._lock:
                        self._bytes += len(data)
                    self._feed(data, t)
                elif self._stall_s is not None and not standby and time.monotonic() - last_data > self._stall_s:
                    reason = f"no data for {self._stall_s:g} s"
                    break
        except OSError as exc:
            reason = f"{exc.__class__.__name__}: {exc}"
        finally:
            sock.close()
            cut = self._reader.end()
            if cut is not None:
                self._count(cut.reason, cut.detail)
            with self._lock:
                self._connected = False
        if reason != "stopped":
            with self._lock:
                self._last_error = f"disconnected: {reason}"
            self._event("sonar", f"disconnected: {reason}")
        return self._pings > pings_before

    def _feed(self, data: bytes, t_s: float) -> None:
        """Add received bytes; handle every whole message and refusal they complete."""
        for item in self._reader.feed(data):
            if isinstance(item, Refusal):
                self._count(item.reason, item.detail)
            elif item.msg_id == SIMPLE_PING_RESULT:
                self._on_ping(item.data, item.offset, t_s)
            else:
                with self._lock:
                    self._other += 1

    def _on_ping(self, message: bytes, offset: int, t_s: float) -> None:
        try:
            ping = parse_ping(message, offset=offset)
            frame = ping_to_frame(ping, t_s=t_s, fan_height_px=self._fan_height_px, vfov_rad=self._vfov_rad)
        except OculusError as exc:
            self._count(_FIELD_REASONS.get(exc.field or "", "ping_fields"), f"{exc}; ping skipped")
            return
        except ValueError as exc:  # a geometry SonarSpec refuses (an aperture over 180 deg, ...)
            self._count("ping_fields", f"ping at stream offset {offset}: {exc}; ping skipped")
            return
        stopped = ""
        with self._sink_lock:
            if self._sink is not None:
                try:
                    self._sink.write(message)
                except (OSError, ValueError) as exc:
                    self._sink = None
                    stopped = f"raw recording stopped: {exc}"
        with self._lock:
            self._pings += 1
            self._last_ping_s = t_s
            self._arrivals.append(t_s)
            self._queue.append(frame)
            self._queued_frames += 1
            if self._queued_frames > self._max_frames:
                for i, item in enumerate(self._queue):
                    if isinstance(item, SonarFrame):
                        del self._queue[i]
                        break
                self._queued_frames -= 1
                self._dropped += 1
        if stopped:
            self._event("sonar", stopped)
