"""The real Oculus pings (see the data folder's README for what is known of them): sizes,
bearings, CRCs, from a file and from a real TCP socket; each becomes a SonarFrame whose fan is
drawn through the uneven bearing table, and the frontier runs on it."""

from __future__ import annotations

import math
import os
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from core.io.oculus import OculusError, TcpPingReader, is_oculus_file, parse_ping, ping_to_frame, read_pings

REPO = Path(__file__).resolve().parents[3]
KNOWN_CRCS = (0xEC5844C2, 0xB220BC46, 0xB82BE4EE)
KNOWN_IDS = (415323, 415324, 415325)


def _oculus_dir() -> Path:
    root = Path(os.environ.get("TILTSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))
    d = root / "oculus"
    if not (d / "three_pings_8bit.raw").is_file():
        pytest.skip(f"the real Oculus pings are not at {d} (set TILTSCAN_SHARED_DATA)")
    return d


def _check(ping, i: int) -> None:
    assert ping.ping_id == KNOWN_IDS[i] and ping.image_crc32 == KNOWN_CRCS[i]
    assert (
        (ping.n_ranges, ping.n_beams) == (703, 256) and ping.image.shape == (703, 256) and ping.image.dtype == np.uint8
    )
    assert ping.image_offset == 2048 and ping.image_size == 179968 and ping.flags == 0x19 and ping.gains is None
    assert ping.bearings_deg[0] == -30.0 and ping.bearings_deg[-1] == 30.0
    steps = np.diff(ping.bearings_deg)
    assert 0.21 < steps.min() < 0.23 and 0.25 < steps.max() < 0.27  # uneven, as the sonar's table is
    assert (
        ping.frequency_hz == pytest.approx(2.0989e6, rel=1e-4)
        and ping.range_demand == 2.0
        and ping.gain_percent == 50.0
    )
    assert ping.speed_of_sound_m_s == pytest.approx(1490.66, abs=0.01)
    assert ping.range_resolution_m == pytest.approx(0.0028422, rel=1e-4)
    assert ping.image.max() <= 254 and abs(ping.image.mean() - 55.9) < 0.5
    brightest_row = int(np.argmax(ping.image.mean(axis=1)))
    assert brightest_row * ping.range_resolution_m == pytest.approx(0.99, abs=0.02)


def test_real_pings_parse_with_the_right_sizes_bearings_and_crcs():
    d = _oculus_dir()
    one = read_pings(d / "one_ping_8bit.raw")
    three = read_pings(d / "three_pings_8bit.raw")
    assert len(one) == 1 and len(three) == 3
    for i, p in enumerate(three):
        _check(p, i)
        assert p.offset == i * 182016
    assert one[0].image_bytes == three[0].image_bytes
    assert is_oculus_file(d / "one_ping_8bit.raw")


def test_ping_becomes_a_frame_through_the_uneven_bearing_table():
    ping = read_pings(_oculus_dir() / "one_ping_8bit.raw")[0]
    frame = ping_to_frame(ping, t_s=1.5)
    spec = frame.spec
    # Port-positive ascending bearings: the sonar's table negated and reversed, unevenness kept.
    assert np.allclose(spec.bearings_rad, -np.deg2rad(ping.bearings_deg[::-1]))
    assert not np.allclose(np.diff(spec.bearings_rad), np.diff(spec.bearings_rad).mean(), rtol=0.02)
    assert spec.n_bins == 703 and spec.n_beams == 256 and spec.range_max_m == pytest.approx(703 * 0.0028422, rel=1e-4)
    assert spec.hfov_rad == pytest.approx(math.radians(60.0))
    assert np.array_equal(frame.polar, ping.image[:, ::-1])
    h, w = frame.image.shape
    assert h == 703 and frame.image[h - 1, 0] == 0 and frame.image[0, 0] == 0  # outside the fan
    # One bright beam lands where the real table puts it, not where an even spread would.
    from dataclasses import replace

    col = int(np.argmax(np.abs(ping.bearings_deg - np.linspace(-30.0, 30.0, 256))))  # most uneven beam
    bright = replace(ping, image=np.where(np.arange(256)[None, :] == col, 255, 0).astype(np.uint8).repeat(703, 0))
    lit = ping_to_frame(bright, t_s=0.0).image
    row = h - 1 - 600  # 600 px (1.7 m) from the apex
    xs = np.nonzero(lit[row] > 100)[0]
    assert xs.size > 0
    bearing_seen = math.atan2(w / 2.0 - xs.mean(), 600.0)
    true_b = -math.radians(ping.bearings_deg[col])
    even_b = -math.radians(float(np.linspace(-30.0, 30.0, 256)[col]))
    assert abs(bearing_seen - true_b) < 0.15 * abs(true_b - even_b)
    from core.config import FrontierConfig
    from core.perception.frontier import FrontierExtractor

    points = FrontierExtractor(FrontierConfig()).extract(
        frame.image, range_max_m=spec.range_max_m, hfov_rad=spec.hfov_rad
    )
    assert len(points) > 20 and np.all(points.range_m < spec.range_max_m)


def _serve(data: bytes, pieces: int):
    """A real TCP server on localhost that sends ``data`` in ``pieces`` writes, then closes."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)

    def run():
        conn, _ = server.accept()
        with conn:
            step = max(1, len(data) // pieces)
            for i in range(0, len(data), step):
                conn.sendall(data[i : i + step])
        server.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return server.getsockname()[1], thread


def test_tcp_stream_of_the_real_bytes_gives_the_same_pings():
    data = (_oculus_dir() / "three_pings_8bit.raw").read_bytes()
    port, thread = _serve(data, pieces=37)  # split mid-message, as TCP may deliver it
    with TcpPingReader("127.0.0.1", port, timeout_s=10.0) as reader:
        pings = list(reader)
    thread.join(timeout=10)
    assert [p.ping_id for p in pings] == list(KNOWN_IDS)
    for i, p in enumerate(pings):
        _check(p, i)


def test_tcp_stream_cut_mid_ping_names_the_offset():
    data = (_oculus_dir() / "three_pings_8bit.raw").read_bytes()
    port, thread = _serve(data[: 182016 + 1000], pieces=3)
    got = []
    with (
        TcpPingReader("127.0.0.1", port, timeout_s=10.0) as reader,
        pytest.raises(OculusError, match="at offset 182016: stream ended") as exc,
    ):
        for p in reader:
            got.append(p)
    thread.join(timeout=10)
    assert len(got) == 1 and exc.value.offset == 182016


def test_damaged_messages_are_refused_naming_field_and_offset(tmp_path):
    data = bytearray((_oculus_dir() / "one_ping_8bit.raw").read_bytes())
    bad = bytearray(data)
    bad[106:108] = (700).to_bytes(2, "little")  # nRanges no longer matches imageSize
    with pytest.raises(OculusError, match="imageSize at offset 114"):
        parse_ping(bytes(bad))
    bad = bytearray(data)
    bad[0] = 0
    path = tmp_path / "bad.raw"
    path.write_bytes(bytes(data) + bytes(bad))
    with pytest.raises(OculusError, match="oculusId at offset 182016") as exc:
        read_pings(path)
    assert exc.value.offset == 182016
    with pytest.raises(OculusError, match="stream ended after"):
        read_pings_from = tmp_path / "short.raw"
        read_pings_from.write_bytes(bytes(data[:5000]))
        read_pings(read_pings_from)
