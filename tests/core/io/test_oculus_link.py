"""OculusSonar, the topside's Oculus link, against a sonar stand-in on a real loopback socket
that sends the bytes each test scripts (good pings, garbage, damaged headers) and records the
SimpleFire messages it is sent."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import queue
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from core.io.oculus import (
    FLAG_16BIT,
    FireSettings,
    encode_fire,
    encode_ping,
    encode_status,
    parse_fire,
    read_pings,
)
from core.io.oculus_link import Message, OculusSonar, Refusal, SonarLinkStatus, StreamReader
from core.types import SonarFrame, VehicleEvent

TIMEOUT_S = 20.0
BEARINGS = np.radians(np.linspace(-30.0, 30.0, 16))


def _ping(ping_id: int, *, version: int = 1, n_ranges: int = 24, fire: FireSettings | None = None) -> bytes:
    rng = np.random.default_rng(ping_id)
    image = rng.integers(0, 200, (n_ranges, 16), dtype=np.uint8)
    return encode_ping(
        image_u8=image,
        bearings_rad=BEARINGS,
        range_resolution_m=0.1,
        fire=fire or FireSettings(range_m=2.4),
        ping_id=ping_id,
        ping_start_time_s=0.1 * ping_id,
        frequency_hz=750e3,
        sound_speed_m_s=1500.0,
        version=version,
    )


def _image_of(ping_id: int, n_ranges: int = 24) -> np.ndarray:
    return np.random.default_rng(ping_id).integers(0, 200, (n_ranges, 16), dtype=np.uint8)


class RawSonar:
    """A TCP server on 127.0.0.1 that sends what the test queues, one connection at a time,
    and keeps every byte it receives per connection. ``drop()`` closes the current connection."""

    def __init__(self, port: int = 0):
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind(("127.0.0.1", port))
        self._server.listen(2)
        self._server.settimeout(0.05)
        self.port = self._server.getsockname()[1]
        self.received: list[bytearray] = []
        self._lock = threading.Lock()
        self._out: queue.Queue[bytes | None] = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            with self._lock:
                self.received.append(bytearray())
            conn.settimeout(0.02)
            with conn:
                while not self._stop.is_set():
                    try:
                        item = self._out.get_nowait()
                    except queue.Empty:
                        pass
                    else:
                        if item is None:
                            break
                        conn.sendall(item)
                    try:
                        data = conn.recv(65536)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    with self._lock:
                        self.received[-1].extend(data)
        self._server.close()

    def send(self, data: bytes) -> None:
        self._out.put(data)

    def drop(self) -> None:
        self._out.put(None)

    def fires(self, connection: int) -> list[FireSettings]:
        with self._lock:
            data = bytes(self.received[connection]) if connection < len(self.received) else b""
        fires, at = [], 0
        while at + 16 <= len(data):
            size = 16 + struct.unpack_from("<I", data, at + 10)[0]
            if at + size > len(data):
                break
            fires.append(parse_fire(data[at : at + size]))
            at += size
        return fires

    @property
    def connections(self) -> int:
        with self._lock:
            return len(self.received)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()


class Clock:
    """A clock the test sets: every stamp the link makes is a value the test chose."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


class Collector:
    """Everything the link's poll() gave, accumulated."""

    def __init__(self, link: OculusSonar):
        self.link = link
        self.frames: list[SonarFrame] = []
        self.events: list[VehicleEvent] = []

    def drain(self) -> None:
        for item in self.link.poll():
            (self.frames if isinstance(item, SonarFrame) else self.events).append(item)

    def until(self, what: str, cond) -> None:
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            self.drain()
            if cond():
                return
            time.sleep(0.01)
        raise AssertionError(
            f"timed out waiting for {what}; status {self.link.status()}; events {[e.detail for e in self.events]}"
        )

    def details(self, kind: str) -> list[str]:
        return [e.detail for e in self.events if e.kind == kind]


@contextlib.contextmanager
def _link(port: int, *, clock=None, **kwargs):
    link = OculusSonar(
        host="127.0.0.1",
        port=port,
        fire=kwargs.pop("fire", FireSettings(range_m=2.4)),
        clock=clock or Clock(),
        vfov_rad=math.radians(12.0),
        reconnect_min_s=kwargs.pop("reconnect_min_s", 0.05),
        reconnect_max_s=kwargs.pop("reconnect_max_s", 0.2),
        **kwargs,
    )
    before = threading.active_count()
    link.start()
    try:
        yield link, Collector(link)
    finally:
        link.close()
        assert link._thread is not None and not link._thread.is_alive()
        assert threading.active_count() <= before


@pytest.fixture
def sonar():
    s = RawSonar()
    yield s
    s.close()


def test_pings_arrive_as_frames_stamped_by_the_clock(sonar):
    clock = Clock(100.0)
    fire = FireSettings(range_m=2.4, gain_pct=40.0, ping_rate=3)
    with _link(sonar.port, clock=clock, fire=fire) as (link, got):
        got.until("the connection", lambda: link.status().connected)
        got.until("the fire", lambda: sonar.fires(0) == [fire])
        assert got.details("sonar") == [f"connected to 127.0.0.1:{sonar.port}"]
        for i, (t, version) in enumerate(((100.5, 1), (100.6, 2), (100.7, 1))):
            clock.t = t
            sonar.send(_ping(10 + i, version=version))
            got.until(f"ping {i}", lambda i=i: len(got.frames) == i + 1)
        assert [f.t_s for f in got.frames] == [100.5, 100.6, 100.7]  # the clock at arrival
        assert [f.frame_id for f in got.frames] == [10, 11, 12]
        for i, frame in enumerate(got.frames):
            assert np.array_equal(frame.polar, _image_of(10 + i))
            assert np.allclose(frame.spec.bearings_rad, BEARINGS, atol=math.radians(0.005))
            assert frame.spec.range_max_m == pytest.approx(2.4) and frame.spec.vfov_rad == pytest.approx(0.2094395)
        status = link.status()
        assert isinstance(status, SonarLinkStatus) and status.connected and status.pings == 3
        assert status.last_ping_s == 100.7 and list(link.arrivals_s) == [100.5, 100.6, 100.7]
        assert status.rate_hz == pytest.approx(10.0) and status.bad == {} and status.reconnects == 0
        with pytest.raises(dataclasses.FrozenInstanceError):
            status.pings = 0  # type: ignore[misc]


def test_configure_sends_the_fire_now_and_after_every_reconnection(sonar):
    first, second = FireSettings(range_m=2.4), FireSettings(range_m=5.0, master_mode=2, ext_flags=0)
    with _link(sonar.port, fire=first) as (link, got):
        got.until("the first fire", lambda: sonar.fires(0) == [first])
        link.configure(second)
        got.until("the second fire", lambda: sonar.fires(0) == [first, second])
        with sonar._lock:
            sent = bytes(sonar.received[0])
        assert sent == encode_fire(first) + encode_fire(second) and len(sent) == 53 + 89  # v1, then v2 (extFlags)
        sonar.drop()
        got.until("the reconnection", lambda: sonar.connections == 2 and link.status().connected)
        got.until("the fire again", lambda: sonar.fires(1) == [second])
        status = link.status()
        assert status.reconnects == 1 and status.fire == second
        details = got.details("sonar")
        assert details[0].startswith("connected") and details[-1].startswith("connected")
        assert any(d.startswith("disconnected: the sonar closed the stream") for d in details)
    with pytest.raises(ValueError, match="fire"):
        link.configure("range 5")  # type: ignore[arg-type]


def test_reconnects_with_a_doubling_wait_while_nothing_listens():
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens on port now
    with _link(port, reconnect_min_s=0.02, reconnect_max_s=0.16) as (link, got):
        got.until("failed attempts", lambda: link.status().connect_failures >= 5)
        status = link.status()
        assert not status.connected and status.retry_delay_s == 0.16  # 0.02 doubled up to the maximum
        assert "cannot connect to 127.0.0.1" in status.last_error
        failures = [d for d in got.details("sonar") if d.startswith("cannot connect")]
        assert len(failures) == 1  # reported once, then counted
        sonar = RawSonar(port)
        try:
            got.until("the connection", lambda: link.status().connected)
            sonar.send(_ping(1))
            got.until("a ping", lambda: len(got.frames) == 1)
            sonar.drop()
            got.until("the drop", lambda: link.status().reconnects == 1 and link.status().connected)
            assert link.status().retry_delay_s == pytest.approx(0.04)  # reset by the ping, doubled once
        finally:
            sonar.close()


def test_a_host_name_is_dialled_on_each_of_its_addresses(sonar):
    """localhost may resolve to ::1 first; the sonar stand-in listens on 127.0.0.1 only."""
    link = OculusSonar(host="localhost", port=sonar.port, fire=FireSettings(), clock=Clock(), vfov_rad=0.2)
    link.start()
    try:
        got = Collector(link)
        got.until("the connection", lambda: link.status().connected)
        assert got.details("sonar") == [f"connected to localhost:{sonar.port}"]
    finally:
        link.close()


def test_every_bad_input_is_counted_and_reported_with_its_offset(sonar):
    good = [_ping(i) for i in range(6)]
    garbage = bytes(range(100, 137))  # no 0x4f53 in it
    assert b"SO" not in garbage
    oversized = struct.pack("<HHHHHIH", 0x4F53, 0, 0, 0x23, 1, 0xFFFFFFFF, 0)
    bad_image = bytearray(_ping(50))
    bad_image[114:118] = struct.pack("<I", struct.unpack_from("<I", bad_image, 114)[0] - 16)  # one row short
    short = struct.pack("<HHHHHIH", 0x4F53, 0, 0, 0x23, 1, 50, 0) + bytes(50)  # too short for a ping
    dummy = struct.pack("<HHHHHIH", 0x4F53, 0, 0, 0xFF, 0, 0, 0)  # messageDummy: not bad, not a ping
    stream = [good[0], garbage, good[1], oversized, good[2], bytes(bad_image), good[3], short, dummy, good[4]]
    offsets = np.cumsum([0] + [len(part) for part in stream])
    with _link(sonar.port) as (link, got):
        got.until("the connection", lambda: link.status().connected)
        sonar.send(b"".join(stream))
        got.until("five pings", lambda: len(got.frames) == 5)
        assert [f.frame_id for f in got.frames] == [0, 1, 2, 3, 4]
        status = link.status()
        assert status.bad == {"oculus_id": 1, "payload_size": 2, "image_size": 1} and status.other_messages == 1
        bad = got.details("bad_input")
        assert len(bad) == 4
        assert bad[0].startswith(f"oculus_id: oculusId at stream offset {offsets[1]}: 0x6564, expected 0x4f53")
        assert bad[1].startswith(f"payload_size: payloadSize at stream offset {offsets[3] + 10}: 4294967295 bytes")
        assert bad[2].startswith(f"image_size: imageSize at offset {offsets[5] + 114}: ")
        assert bad[3].startswith(f"payload_size: payloadSize at stream offset {offsets[7] + 10}: 50 bytes, too short")
        # A cut in the middle of a message: counted when the stream drops.
        sonar.send(good[5][:300])
        sonar.drop()
        got.until("the cut", lambda: link.status().bad.get("truncated") == 1)
        assert got.details("bad_input")[-1] == f"truncated: stream cut at offset {offsets[-1]}: 300 bytes of a message"
        got.until("the reconnection", lambda: link.status().connected and link.status().reconnects == 1)
        sonar.send(good[5])
        got.until("the ping after", lambda: len(got.frames) == 6)


def test_raw_recording_holds_the_good_pings_as_received(sonar, tmp_path):
    path = tmp_path / "raw.oculus"
    with _link(sonar.port) as (link, got), open(path, "wb") as sink:
        got.until("the connection", lambda: link.status().connected)
        sonar.send(_ping(1))
        got.until("ping 1", lambda: len(got.frames) == 1)
        link.record_raw(sink)
        assert link.status().recording
        sonar.send(_ping(2) + b"garbage!" + _ping(3, version=2))
        got.until("pings 2 and 3", lambda: len(got.frames) == 3)
        link.record_raw(None)
        sonar.send(_ping(4))
        got.until("ping 4", lambda: len(got.frames) == 4)
    data = path.read_bytes()
    with _link(sonar.port) as (link, got):
        broken = open(path, "ab")  # noqa: SIM115 (closed below, before the link writes to it)
        link.record_raw(broken)
        broken.close()
        sonar.send(_ping(5) + _ping(6))
        got.until("pings 5 and 6", lambda: len(got.frames) == 2)
        assert "raw recording stopped: write to closed file" in got.details("sonar")
        assert not link.status().recording
    assert data == _ping(2) + _ping(3, version=2)
    assert [p.ping_id for p in read_pings(path)] == [2, 3]
    buf = io.BytesIO()
    with pytest.raises(ValueError, match="sink"):
        link.record_raw("file.raw")  # type: ignore[arg-type]
    link.record_raw(buf)  # after close: harmless


def test_status_broadcast_gives_part_number_and_address(sonar):
    with _link(sonar.port, status_port=0, status_host="127.0.0.1") as (link, got):
        assert link.status_address is not None
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            out.sendto(encode_status(part_number=1032, device_ip="192.168.2.3"), link.status_address)
            got.until("the status", lambda: link.status().part_number == 1032)
            assert link.status().device_ip == "192.168.2.3"
            assert "status: part number 1032 at 192.168.2.3" in got.details("sonar")
            out.sendto(b"\x53\x4f" + bytes(20), link.status_address)
            got.until("the bad status", lambda: link.status().bad.get("status") == 1)
            assert "142" in got.details("bad_input")[-1]
        finally:
            out.close()


def test_a_silent_stream_is_dropped_and_dialled_again(sonar):
    with _link(sonar.port, stall_timeout_s=0.3) as (link, got):
        got.until("the stall", lambda: link.status().reconnects >= 1)
        assert any(d == "disconnected: no data for 0.3 s" for d in got.details("sonar"))
    standby = FireSettings(ping_rate=5)
    with _link(sonar.port, stall_timeout_s=0.2, fire=standby) as (link, got):
        got.until("the standby fire", lambda: standby in sonar.fires(sonar.connections - 1))
        time.sleep(0.5)  # longer than the stall timeout; a sonar in standby is silent by right
        assert link.status().connected and link.status().reconnects == 0


def test_frames_not_polled_are_bounded(sonar):
    with _link(sonar.port, max_queued_frames=2) as (link, got):
        got.until("the connection", lambda: link.status().connected)
        sonar.send(b"".join(_ping(i) for i in range(5)))
        deadline = time.monotonic() + TIMEOUT_S
        while link.status().pings < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        frames = [item for item in link.poll() if isinstance(item, SonarFrame)]
        assert [f.frame_id for f in frames] == [3, 4] and link.status().dropped_frames == 3


def test_sixteen_bit_pings_become_eight_bit_frames(sonar):
    fire = FireSettings(range_m=2.4, flags=0x01 | 0x08 | FLAG_16BIT)
    with _link(sonar.port, fire=fire) as (link, got):
        got.until("the connection", lambda: link.status().connected)
        sonar.send(_ping(7, fire=fire))
        got.until("the ping", lambda: len(got.frames) == 1)
        assert np.array_equal(got.frames[0].polar, _image_of(7))


def test_options_are_checked():
    kwargs = {"host": "127.0.0.1", "fire": FireSettings(), "clock": time.monotonic, "vfov_rad": 0.2}
    for change, match in (
        ({"port": 0}, "port"),
        ({"port": 70000}, "port"),
        ({"host": ""}, "host"),
        ({"fire": None}, "fire"),
        ({"clock": 3.0}, "clock"),
        ({"vfov_rad": math.nan}, "vfov_rad"),
        ({"reconnect_min_s": 0.0}, "reconnect_min_s"),
        ({"reconnect_min_s": 3.0, "reconnect_max_s": 2.0}, "reconnect_max_s"),
        ({"status_port": -1}, "status_port"),
        ({"stall_timeout_s": -1.0}, "stall_timeout_s"),
    ):
        with pytest.raises(ValueError, match=match):
            OculusSonar(**{**kwargs, **change})
    link = OculusSonar(**kwargs)
    link.close()  # never started: nothing to join
    with pytest.raises(RuntimeError, match="closed"):
        link.start()


_PINGS = [_ping(i, version=1 + i % 2, n_ranges=2 + i) for i in range(8)]


@given(
    segments=st.lists(st.one_of(st.integers(0, 7), st.binary(min_size=1, max_size=60)), min_size=1, max_size=12),
    cuts=st.lists(st.integers(1, 3000), max_size=30),
)
def test_stream_reader_finds_every_good_message_however_the_stream_is_split(segments, cuts):
    """Good pings among runs of garbage (no 0x4f53 in them), the stream split anywhere: every
    ping comes out whole at its offset, and each run of garbage is refused once."""
    parts = [_PINGS[seg] if isinstance(seg, int) else seg for seg in segments]
    expected, runs, at = [], [], 0
    for seg, part in zip(segments, parts, strict=True):
        if isinstance(seg, int):
            expected.append((at, part))
        elif runs and runs[-1][1] == at:  # garbage right after garbage: one run
            runs[-1] = (runs[-1][0] + part, at + len(part))
        else:
            runs.append((part, at + len(part)))
        at += len(part)
    assume(all(b"SO" not in run for run, _ in runs))
    stream = b"".join(parts)
    # A last run of one byte is too short to be judged (a header starts with two): the stream's end tells.
    judged = len(runs) - (1 if runs and runs[-1][1] == len(stream) and len(runs[-1][0]) == 1 else 0)
    reader = StreamReader()
    got: list[Message | Refusal] = []
    pos = 0
    for cut in [*sorted(set(cuts)), len(stream)]:
        if pos < cut <= len(stream):
            got.extend(reader.feed(stream[pos:cut]))
            pos = cut
    assert [(m.offset, m.data) for m in got if isinstance(m, Message)] == expected
    refusals = [r for r in got if isinstance(r, Refusal)]
    assert len(refusals) == judged and all(r.reason == "oculus_id" for r in refusals)
    for refusal, (run, end_at) in zip(refusals, runs, strict=False):
        assert f"oculusId at stream offset {end_at - len(run)}:" in refusal.detail
    end = reader.end()
    assert (end is not None) == (judged < len(runs))


def test_stream_reader_refuses_an_oversized_payload_and_resynchronises():
    reader = StreamReader(max_payload_bytes=1024)
    header = struct.pack("<HHHHHIH", 0x4F53, 0, 0, 0x23, 1, 5000, 0)
    out = reader.feed(header + _PINGS[0])
    assert [type(x) for x in out] == [Refusal, Message]
    assert out[0].reason == "payload_size" and "at stream offset 10: 5000 bytes" in out[0].detail
    assert out[1].offset == 16 and out[1].data == _PINGS[0]
    assert reader.feed(_PINGS[1][:50]) == [] and reader.end().detail == (
        f"stream cut at offset {16 + len(_PINGS[0])}: 50 bytes of a message"
    )
    with pytest.raises(ValueError, match="max_payload_bytes"):
        StreamReader(max_payload_bytes=3)
