"""OculusServer, the emulator's sonar, over real loopback sockets: against the topside's
OculusSonar (frames at the fired range and gain, the status broadcast, reconnection after the
server restarts on the same port) and against raw clients (the fired rate, version, sample size,
row gains and beam count; garbage dropped; the status period)."""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import threading
import time

import numpy as np
import pytest

from core.io.oculus import (
    FLAG_16BIT,
    FLAG_512_BEAMS,
    FLAG_GAIN_PER_ROW,
    FLAG_RANGE_METRES,
    FLAG_SIMPLE_RETURN,
    FireSettings,
    encode_fire,
    iter_stream,
    parse_status,
    ping_to_frame,
)
from core.io.oculus_link import OculusSonar
from core.types import SonarFrame, SonarSpec
from sim.emulator.oculus_server import OculusServer

TIMEOUT_S = 20.0
SPEC = SonarSpec(range_max_m=10.0, hfov_rad=math.radians(60.0), n_beams=64, n_bins=100)


def _polar(frame_id: int, spec: SonarSpec = SPEC) -> np.ndarray:
    rng = np.random.default_rng(frame_id)
    return rng.integers(0, 120, (spec.n_bins, spec.n_beams), dtype=np.uint8)


def _frame(frame_id: int, t_s: float, spec: SonarSpec = SPEC, *, polar: bool = True) -> SonarFrame:
    return SonarFrame(
        t_s, np.zeros((4, 4), np.uint8), spec, polar=_polar(frame_id, spec) if polar else None, frame_id=frame_id
    )


def _wait(what: str, cond, *, service=None) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        if service is not None:
            service()
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


class Pump:
    """The emulator's loop in miniature: a thread that makes a frame every ``period_s`` and
    calls ``server.service`` every few milliseconds; stopped and joined by ``close()``."""

    def __init__(self, server: OculusServer, *, period_s: float = 0.05):
        self.server = server
        self.period_s = period_s
        self.frames: list[SonarFrame] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_s = time.monotonic()
        n = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_s:
                n += 1
                self.frames = [*self.frames[-3:], _frame(n, now)]
                next_s += self.period_s
            self.server.service(now, self.frames)
            time.sleep(0.003)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        assert not self._thread.is_alive()


@contextlib.contextmanager
def _served(**kwargs):
    server = OculusServer(port=kwargs.pop("port", 0), spec=SPEC, **kwargs)
    pump = Pump(server)
    try:
        yield server, pump
    finally:
        pump.close()
        server.close()


@contextlib.contextmanager
def _topside(port: int, fire: FireSettings, **kwargs):
    link = OculusSonar(
        host="127.0.0.1",
        port=port,
        fire=fire,
        clock=time.monotonic,
        vfov_rad=math.radians(12.0),
        reconnect_min_s=0.05,
        reconnect_max_s=0.2,
        **kwargs,
    )
    link.start()
    try:
        yield link
    finally:
        link.close()


def _expected(frame_id: int, *, range_m: float, gain_pct: float) -> np.ndarray:
    n = round(range_m / SPEC.range_resolution_m)
    image = np.zeros((n, SPEC.n_beams))
    rows = min(n, SPEC.n_bins)
    image[:rows] = _polar(frame_id)[:rows]
    return np.clip(np.round(image * gain_pct / 50.0), 0, 255).astype(np.uint8)


def _free_udp_port() -> int:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    return port


def _frames_at(link: OculusSonar, n_bins: int) -> SonarFrame:
    """The first frame with ``n_bins`` range bins (frames fired before a change may be in flight)."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        for item in link.poll():
            if isinstance(item, SonarFrame) and item.spec.n_bins == n_bins:
                return item
        time.sleep(0.005)
    raise AssertionError(f"no frame of {n_bins} bins; status {link.status()}")


def test_frames_arrive_at_the_fired_range_and_gain_with_the_status():
    status_port = _free_udp_port()
    near = FireSettings(range_m=5.0, gain_pct=100.0, ping_rate=2)
    with (
        _served(status_port=status_port, status_hz=20.0) as (server, _pump),
        _topside(server.address[1], near, status_port=status_port, status_host="127.0.0.1") as link,
    ):
        frame = _frames_at(link, 50)  # 5 m at the simulated 0.1 m per bin: cropped
        assert server.fired == near and frame.spec.range_max_m == pytest.approx(5.0)
        assert np.array_equal(frame.polar, _expected(frame.frame_id, range_m=5.0, gain_pct=100.0))  # gain x 2
        assert np.allclose(frame.spec.bearings_rad, SPEC.bearings_rad, atol=math.radians(0.005))
        far = FireSettings(range_m=15.0, gain_pct=25.0, ping_rate=2, ext_flags=0)  # and as version 2
        link.configure(far)
        frame = _frames_at(link, 150)  # 15 m: zero-padded beyond the simulated 10 m
        assert server.fired == far and frame.spec.range_max_m == pytest.approx(15.0)
        assert np.array_equal(frame.polar, _expected(frame.frame_id, range_m=15.0, gain_pct=25.0))
        assert not frame.polar[100:].any()
        _wait("the status", lambda: link.status().part_number == 1032)
        status = link.status()
        assert status.device_ip == "127.0.0.1" and status.bad == {} and server.status_sent >= 1


def test_the_link_reconnects_when_the_server_restarts_on_the_same_port():
    fire = FireSettings(range_m=4.0, ping_rate=2)
    server = OculusServer(port=0, spec=SPEC, status_port=None)
    port = server.address[1]
    pump = Pump(server)
    with _topside(port, fire) as link:
        try:
            _frames_at(link, 40)
        finally:
            pump.close()
            server.close()
        _wait("the drop", lambda: not link.status().connected)
        with _served(port=port, status_port=None) as (again, _pump):
            _wait("the reconnection", lambda: link.status().connected and link.status().reconnects == 1)
            frame = _frames_at(link, 40)
            assert again.fired == fire  # fired again after the reconnection
            assert np.array_equal(frame.polar, _expected(frame.frame_id, range_m=4.0, gain_pct=50.0))


class RawClient:
    """A topside made of a bare socket: sends bytes, reads whole messages."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S)
        self.file = self.sock.makefile("rb")

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def pings(self, n: int):
        it = iter_stream(self.file.read)
        return [next(it) for _ in range(n)]

    def close(self) -> None:
        self.file.close()
        self.sock.close()


@contextlib.contextmanager
def _raw(port: int):
    client = RawClient(port)
    try:
        yield client
    finally:
        client.close()


def _fired(server: OculusServer, fire: FireSettings, now_s: float = 0.0) -> None:
    _wait("the fire", lambda: server.fired == fire, service=lambda: server.service(now_s, []))


def test_no_more_pings_than_the_fired_rate():
    """The emulator's clock is the now_s it is given: 20 Hz of frames over 4 s against 5 Hz."""
    spec = SonarSpec(range_max_m=10.0, hfov_rad=math.radians(60.0), n_beams=64, n_bins=100)
    with OculusServer(port=0, spec=spec, status_port=None) as server, _raw(server.address[1]) as client:
        fire = FireSettings(range_m=2.0, ping_rate=3)  # 5 Hz
        client.send(encode_fire(fire))
        _fired(server, fire)
        for i in range(80):
            t = 0.05 * i + 0.003 * math.sin(i)  # jittered frame times
            server.service(t, [_frame(i + 1, t)])
        assert 19 <= server.pings_sent <= 21  # 4 s at 5 Hz (+1 for the first, at once)
        pings = client.pings(server.pings_sent)
        gaps = np.diff([p.ping_id for p in pings])
        assert gaps.min() >= 3 and sum(gaps) <= 80  # never two of the 20 Hz frames closer than 3 apart
        standby = FireSettings(range_m=2.0, ping_rate=5)
        client.send(encode_fire(standby))
        _fired(server, standby, now_s=4.0)
        sent = server.pings_sent
        for i in range(80, 101):
            server.service(0.05 * i, [_frame(i + 1, 0.05 * i)])
        assert server.pings_sent == sent  # standby: no pings, a messageDummy a second
        for _ in range(2):
            head = client.file.read(16)
            assert struct.unpack("<HHHHHIH", head) == (0x4F53, 0, 0, 0xFF, 0, 0, 0)


def test_pings_follow_the_fired_version_samples_gains_and_beams():
    spec = SonarSpec(range_max_m=10.0, hfov_rad=math.radians(60.0), n_beams=512, n_bins=50)
    with OculusServer(port=0, spec=spec, status_port=None) as server, _raw(server.address[1]) as client:
        now = 0.0
        for fire, version, wide, gains, beams in (
            (FireSettings(range_m=5.0, flags=FLAG_RANGE_METRES | FLAG_512_BEAMS), 1, False, False, 512),
            (FireSettings(range_m=5.0, flags=FLAG_RANGE_METRES | FLAG_512_BEAMS, ext_flags=0), 2, False, False, 512),
            (FireSettings(range_m=5.0, flags=FLAG_RANGE_METRES | FLAG_16BIT | FLAG_GAIN_PER_ROW), 1, True, True, 256),
            (FireSettings(range_m=25.0, flags=FLAG_SIMPLE_RETURN, master_mode=2), 1, False, False, 256),  # 25 % of 40 m
        ):
            client.send(encode_fire(fire))
            _fired(server, fire, now)
            now += 1.0
            frame = _frame(int(now), now, spec)
            server.service(now, [frame])
            (ping,) = client.pings(1)
            assert ping.msg_version == version and ping.ping_id == int(now) and ping.n_beams == beams
            assert ping.image.dtype == (np.uint16 if wide else np.uint8) and (ping.gains is not None) == gains
            assert ping.range_m == pytest.approx(fire.range_metres())
            assert ping.frequency_hz == (1.2e6 if fire.master_mode == 2 else 750e3)
            assert ping.speed_of_sound_m_s == 1500.0  # the fire leaves it to the sonar: the simulated one
            got = ping_to_frame(ping, t_s=now).polar
            keep = np.unique(np.round(np.linspace(0, 511, 256)).astype(int)) if beams == 256 else np.arange(512)
            rows = min(got.shape[0], spec.n_bins)
            assert np.array_equal(got[:rows], frame.polar[:rows, keep]) and not got[rows:].any()


def test_garbage_drops_the_client_and_the_server_goes_on(caplog):
    caplog.set_level(logging.INFO, logger="sim.emulator.oculus_server")
    with OculusServer(port=0, spec=SPEC, status_port=None) as server:
        port = server.address[1]
        with _raw(port) as good, _raw(port) as bad, _raw(port) as worse:
            _wait("three clients", lambda: server.clients == 3, service=lambda: server.service(0.0, []))
            fire = FireSettings(range_m=3.0)
            good.send(encode_fire(fire))
            bad.send(b"GET / HTTP/1.1\r\n\r\n")
            wrong = bytearray(encode_fire(fire))
            wrong[16] = 7  # masterMode 7
            worse.send(bytes(wrong))
            _wait("the drops", lambda: server.clients == 1, service=lambda: server.service(0.0, []))
            assert server.clients_dropped == 2 and server.fired == fire
            text = caplog.text
            assert "oculusId at offset 0: 0x4547, expected 0x4f53" in text
            assert "SimpleFire refused: masterMode at offset 16" in text
            server.service(1.0, [_frame(5, 1.0, polar=False)])  # no polar image: skipped, logged
            server.service(2.0, [_frame(6, 2.0)])
            (ping,) = good.pings(1)
            assert ping.ping_id == 6 and server.pings_sent == 1
            assert "without its polar image" in caplog.text
            assert bad.sock.recv(10) == b""  # closed by the server


def test_status_broadcast_period_and_content():
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(TIMEOUT_S)
    try:
        port = listener.getsockname()[1]
        with OculusServer(port=0, spec=SPEC, status_port=port, status_hz=1.0, part_number=2419) as server:
            for i in range(31):
                server.service(0.1 * i, [])  # 3 s of the emulator's clock
            assert server.status_sent == 4  # at 0, 1, 2 and 3 s
            for _ in range(4):
                status = parse_status(listener.recv(4096))
                assert status.part_number == 2419 and status.device_ip == "127.0.0.1"
                assert status.connected_ip == "0.0.0.0" and status.status == 3
    finally:
        listener.close()


def test_options_are_checked():
    for change, match in (
        ({"spec": None}, "spec"),
        ({"port": -1}, "port"),
        ({"status_port": 0}, "status_port"),
        ({"part_number": 70000}, "part_number"),
        ({"status_hz": 0.0}, "status_hz"),
        ({"device_ip": "sonar"}, "device_ip"),
    ):
        with pytest.raises(ValueError, match=match):
            OculusServer(**{"port": 0, "spec": SPEC, "status_port": None, **change})
    with OculusServer(port=0, spec=SPEC, status_port=None) as server:
        server.service(math.nan, [])  # refused inside, logged, never raised
        assert server.pings_sent == 0
