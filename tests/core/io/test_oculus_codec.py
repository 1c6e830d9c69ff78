"""The Oculus messages the live link speaks: SimpleFire (versions 1 and 2), SimplePingResult
(encoded in versions 1 and 2, parsed back), the UDP status broadcast; their layouts against
Oculus.h's packed structs, their round trips (hypothesis) and the errors that name a field and
its byte offset."""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.config import Config
from core.io.oculus import (
    FLAG_16BIT,
    FLAG_512_BEAMS,
    FLAG_GAIN_PER_ROW,
    FLAG_RANGE_METRES,
    FLAG_SIMPLE_RETURN,
    OCULUS_ID,
    PING_RATES,
    SIMPLE_FIRE,
    SIMPLE_PING_RESULT,
    STATUS_MESSAGE_SIZE,
    FireSettings,
    OculusError,
    encode_fire,
    encode_ping,
    encode_status,
    parse_fire,
    parse_ping,
    parse_status,
    ping_spec,
    ping_to_frame,
    read_pings,
)

REPO = Path(__file__).resolve().parents[3]


def _real_ping_bytes() -> bytes:
    root = Path(os.environ.get("TILTSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))
    path = root / "oculus" / "one_ping_8bit.raw"
    if not path.is_file():
        pytest.skip(f"the real Oculus pings are not at {path.parent} (set TILTSCAN_SHARED_DATA)")
    return path.read_bytes()


def test_constants_are_oculus_h_values():
    assert OCULUS_ID == 0x4F53 and SIMPLE_FIRE == 0x15 and SIMPLE_PING_RESULT == 0x23
    assert PING_RATES == {0: 10.0, 1: 15.0, 2: 40.0, 3: 5.0, 4: 2.0, 5: 0.0}
    assert (FLAG_RANGE_METRES, FLAG_16BIT, FLAG_GAIN_PER_ROW, FLAG_SIMPLE_RETURN, FLAG_512_BEAMS) == (1, 2, 4, 8, 0x40)
    # sizeof(OculusStatusMsg): header 16 + 4+2+2+4 + 6x4 + 3x4 + 6 + 9x8
    assert STATUS_MESSAGE_SIZE == 142


def test_simple_fire_layouts_are_the_packed_structs():
    fire = FireSettings(
        master_mode=2, ping_rate=3, network_speed=100, gamma=200, flags=0x49, range_m=7.5, gain_pct=42.0,
        sound_speed_m_s=1480.0, salinity_ppt=35.0,
    )  # fmt: skip
    v1 = encode_fire(fire, src=7, dst=9)
    assert len(v1) == 53  # sizeof(OculusSimpleFireMessage)
    assert struct.unpack_from("<HHHHHIH", v1) == (0x4F53, 7, 9, 0x15, 1, 37, 0)
    assert struct.unpack_from("<BBBBBdddd", v1, 16) == (2, 3, 100, 200, 0x49, 7.5, 42.0, 1480.0, 35.0)
    v2 = encode_fire(fire, version=2)
    assert len(v2) == 89  # sizeof(OculusSimpleFireMessage2): + extFlags + reserved[8]
    assert struct.unpack_from("<HHHHHIH", v2)[3:6] == (0x15, 2, 73) and v2[16:53] == v1[16:53]
    assert struct.unpack_from("<I", v2, 53)[0] == 0 and v2[57:] == bytes(32)
    assert parse_fire(v1) == fire and parse_fire(v2) == FireSettings(**{**fire.__dict__, "ext_flags": 0})
    with_ext = FireSettings(ext_flags=0x200)
    assert with_ext.version == 2 and len(encode_fire(with_ext)) == 89 and parse_fire(encode_fire(with_ext)) == with_ext
    with pytest.raises(ValueError, match="version: 1 has no extFlags"):
        encode_fire(with_ext, version=1)


_fires = st.builds(
    FireSettings,
    master_mode=st.sampled_from([1, 2]),
    ping_rate=st.sampled_from(sorted(PING_RATES)),
    network_speed=st.integers(0, 255),
    gamma=st.integers(0, 255),
    flags=st.integers(0, 255).map(lambda f: f | FLAG_RANGE_METRES),
    range_m=st.floats(0.1, 1000.0),
    gain_pct=st.floats(0.0, 100.0),
    sound_speed_m_s=st.one_of(st.just(0.0), st.floats(1000.0, 2000.0)),
    salinity_ppt=st.floats(0.0, 60.0),
    ext_flags=st.one_of(st.none(), st.integers(0, 2**32 - 1)),
)


@given(fire=_fires, src=st.integers(0, 0xFFFF), dst=st.integers(0, 0xFFFF))
def test_fire_round_trips(fire, src, dst):
    assert parse_fire(encode_fire(fire, src=src, dst=dst)) == fire


def test_fire_settings_are_checked_naming_the_field():
    for kwargs, field in (
        ({"master_mode": 0}, "master_mode"),
        ({"ping_rate": 6}, "ping_rate"),
        ({"gamma": 256}, "gamma"),
        ({"flags": -1}, "flags"),
        ({"range_m": 0.0}, "range_m"),
        ({"range_m": math.nan}, "range_m"),
        ({"range_m": 150.0, "flags": 0}, "range_m"),  # a percent demand over 100 %
        ({"gain_pct": 101.0}, "gain_pct"),
        ({"sound_speed_m_s": 500.0}, "sound_speed_m_s"),
        ({"salinity_ppt": -1.0}, "salinity_ppt"),
        ({"ext_flags": 2**32}, "ext_flags"),
    ):
        with pytest.raises(ValueError, match=f"FireSettings.{field}"):
            FireSettings(**kwargs)
    assert FireSettings(range_m=50.0, flags=0, master_mode=2).range_metres() == pytest.approx(20.0)


def test_fire_from_config():
    config = Config().set("sonar.range_m", 6.0).set("live.oculus_master_mode", 2).set("live.oculus_gain_pct", 30.0)
    config = config.set("live.oculus_ping_rate", 1).set("live.oculus_gamma", 255)
    fire = FireSettings.from_config(config)
    assert (fire.range_m, fire.master_mode, fire.gain_pct, fire.ping_rate, fire.gamma) == (6.0, 2, 30.0, 1, 255)
    assert fire.flags == FLAG_RANGE_METRES | FLAG_SIMPLE_RETURN | FLAG_512_BEAMS  # 512 beams by default
    assert fire.ext_flags is None and fire.rate_hz == 15.0
    assert not FireSettings.from_config(Config().set("sonar.n_beams", 256)).flags & FLAG_512_BEAMS


def test_damaged_fire_is_refused_naming_field_and_offset():
    good = bytearray(encode_fire(FireSettings()))
    for at, value, match in (
        (0, b"\x00\x00", "oculusId at offset 100"),
        (6, b"\x23\x00", "msgId at offset 106"),
        (8, b"\x03\x00", "msgVersion at offset 108"),
        (10, b"\x30\x00\x00\x00", "payloadSize at offset 110"),
        (16, b"\x07", "masterMode at offset 116"),
        (17, b"\x09", "pingRate at offset 117"),
        (29, struct.pack("<d", 300.0), "gainPercent at offset 129"),
    ):
        bad = bytearray(good)
        bad[at : at + len(value)] = value
        with pytest.raises(OculusError, match=match) as exc:
            parse_fire(bytes(bad), offset=100)
        assert exc.value.offset == 100 + at
    with pytest.raises(OculusError, match="payloadSize"):
        parse_fire(bytes(good[:40]))


def _image(rng, n_ranges, n_beams):
    return rng.integers(0, 256, (n_ranges, n_beams), dtype=np.uint8)


def _bearings(rng, n_beams, hfov_rad):
    steps = rng.uniform(0.5, 1.5, n_beams - 1)
    b = np.concatenate([[0.0], np.cumsum(steps)])
    return (b / b[-1] - 0.5) * hfov_rad


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n_ranges=st.integers(2, 90),
    n_beams=st.integers(2, 70),
    version=st.sampled_from([1, 2]),
    wide=st.booleans(),
    gains=st.booleans(),
    pad=st.integers(0, 40),
    fire=_fires,
    res=st.floats(1e-3, 0.5),
    start_s=st.floats(0.0, 1e5),
    attitude=st.tuples(st.floats(-180, 180), st.floats(-90, 90), st.floats(-180, 180)),
)
def test_ping_round_trips_in_the_projects_order(
    seed, n_ranges, n_beams, version, wide, gains, pad, fire, res, start_s, attitude
):
    rng = np.random.default_rng(seed)
    image = _image(rng, n_ranges, n_beams)
    hfov = min(2.5, 0.01 * n_beams)  # at least 0.5 x 0.01 rad between beams: distinct in 0.01 deg
    bearings = _bearings(rng, n_beams, hfov)
    flags = (fire.flags | FLAG_16BIT) if wide else (fire.flags & ~FLAG_16BIT)
    fire = FireSettings(**{**fire.__dict__, "flags": flags})
    message = encode_ping(
        image_u8=image,
        bearings_rad=bearings,
        range_resolution_m=res,
        fire=fire,
        ping_id=seed,
        ping_start_time_s=start_s,
        frequency_hz=1.2e6,
        sound_speed_m_s=1487.5,
        version=version,
        heading_deg=attitude[0],
        pitch_deg=attitude[1],
        roll_deg=attitude[2],
        gain_per_row=gains,
        image_offset=(202 if version == 2 else 122) + 2 * n_beams + pad,
    )
    ping = parse_ping(message)
    assert ping.msg_version == version and ping.ping_id == seed and ping.n_ranges == n_ranges
    assert ping.range_resolution_m == res and ping.frequency_hz == 1.2e6 and ping.speed_of_sound_m_s == 1487.5
    assert ping.master_mode == fire.master_mode and ping.range_demand == fire.range_m
    assert ping.gain_percent == fire.gain_pct and ping.ping_rate == fire.ping_rate
    assert bool(ping.flags & FLAG_GAIN_PER_ROW) == gains and (ping.gains is not None) == gains
    assert ping.image.dtype == (np.uint16 if wide else np.uint8)
    frame = ping_to_frame(ping, t_s=2.0, fan_height_px=16)
    assert np.array_equal(frame.polar, image)
    assert np.allclose(frame.spec.bearings_rad, bearings, atol=math.radians(0.005) + 1e-12)
    if version == 2:
        assert (ping.heading_deg, ping.pitch_deg, ping.roll_deg) == attitude
        assert ping.ping_start_time_s == start_s and ping.ext_flags == (fire.ext_flags or 0)
    else:
        assert ping.heading_deg is None and ping.ping_start_time_s is None
        assert ping.ping_start_time == round(start_s * 1e6) & 0xFFFFFFFF


def test_version_2_layout_is_the_packed_struct():
    rng = np.random.default_rng(3)
    image = _image(rng, 5, 4)
    message = encode_ping(
        image_u8=image, bearings_rad=np.radians([-20.0, -5.0, 5.0, 20.0]), range_resolution_m=0.25,
        fire=FireSettings(), ping_id=77, ping_start_time_s=12.5, frequency_hz=750e3, sound_speed_m_s=1500.0,
        version=2, heading_deg=10.0, pitch_deg=-3.0, roll_deg=1.5,
    )  # fmt: skip
    # OculusSimplePingResult2: fire 2 (89) then pingId, status, frequency, temperature, pressure,
    # heading, pitch, roll, speedOfSoundUsed, pingStartTime, dataSize, rangeResolution, nRanges,
    # nBeams, spare0..3, imageOffset, imageSize, messageSize; the bearings at 202.
    assert struct.unpack_from("<I", message, 89)[0] == 77
    assert struct.unpack_from("<ddd", message, 121) == (10.0, -3.0, 1.5)
    assert struct.unpack_from("<dd", message, 145) == (1500.0, 12.5)
    assert struct.unpack_from("<BdHH", message, 161) == (0, 0.25, 5, 4)
    assert struct.unpack_from("<III", message, 190) == (210, 20, 230) and len(message) == 230
    assert struct.unpack_from("<4h", message, 202) == (-2000, -500, 500, 2000)
    assert message[210:] == image[:, ::-1].tobytes()  # the sonar's column order


def test_version_2_gains_deduced_from_the_image_size():
    """oculus_driver (OculusMessage.h) does not trust version 2's gain flag; nor does the parser."""
    image = np.arange(12, dtype=np.uint8).reshape(3, 4)
    kwargs = {
        "image_u8": image, "bearings_rad": np.radians([-20.0, -5.0, 5.0, 20.0]), "range_resolution_m": 0.25,
        "fire": FireSettings(), "ping_id": 1, "ping_start_time_s": 0.0, "frequency_hz": 750e3,
        "sound_speed_m_s": 1500.0, "version": 2, "gain_per_row": True,
    }  # fmt: skip
    message = bytearray(encode_ping(**kwargs))
    message[20] &= ~FLAG_GAIN_PER_ROW  # the flag lost, the gains still there
    ping = parse_ping(bytes(message))
    assert ping.gains is not None and np.array_equal(ping.image[:, ::-1], image)


def test_the_real_ping_encodes_back_to_its_own_bytes():
    data = _real_ping_bytes()
    ping = parse_ping(data)
    spec = ping_spec(ping)
    fire = FireSettings(master_mode=ping.master_mode, flags=ping.flags, range_m=ping.range_demand, gain_pct=50.0)
    again = encode_ping(
        image_u8=np.ascontiguousarray(ping.image[:, ::-1]),
        bearings_rad=spec.bearings_rad,
        range_resolution_m=ping.range_resolution_m,
        fire=fire,
        ping_id=ping.ping_id,
        ping_start_time_s=0.0,
        frequency_hz=ping.frequency_hz,
        sound_speed_m_s=ping.speed_of_sound_m_s,
        image_offset=ping.image_offset,
    )
    assert len(again) == len(data)
    assert again[122 : 122 + 512] == data[122 : 122 + 512]  # the bearing table, to the bit
    assert again[2048:] == data[2048:]  # the image block
    assert again[:2] == data[:2] and again[6:8] == data[6:8] and again[10:14] == data[10:14]  # id, msgId, payload
    assert again[16] == data[16] and again[19:37] == data[19:37]  # masterMode; gamma, flags, range, gain
    for fmt, at in (("<d", 98), ("<HHIII", 106), ("<d", 61), ("<d", 85), ("<I", 53)):
        assert struct.unpack_from(fmt, again, at) == struct.unpack_from(fmt, data, at)
    assert parse_ping(again).image_crc32 == read_pings(_real_ping_path())[0].image_crc32


def _real_ping_path() -> Path:
    return (
        Path(os.environ.get("TILTSCAN_SHARED_DATA", REPO.parent / "shared" / "data")) / "oculus" / "one_ping_8bit.raw"
    )


def test_encode_ping_refuses_what_the_message_cannot_carry():
    kwargs = {
        "image_u8": np.zeros((4, 3), np.uint8), "bearings_rad": np.radians([-10.0, 0.0, 10.0]),
        "range_resolution_m": 0.1, "fire": FireSettings(), "ping_id": 1, "ping_start_time_s": 0.0,
        "frequency_hz": 750e3, "sound_speed_m_s": 1500.0,
    }  # fmt: skip
    encode_ping(**kwargs)
    for change, match in (
        ({"image_u8": np.zeros((4, 3), np.float32)}, "image_u8"),
        ({"bearings_rad": np.radians([-10.0, 0.001, 0.002])}, "same 0.01 deg"),
        ({"bearings_rad": np.radians([10.0, 0.0, -10.0])}, "ascending"),
        ({"bearings_rad": np.radians([-400.0, 0.0, 10.0])}, "int16"),
        ({"range_resolution_m": 0.0}, "range_resolution_m"),
        ({"ping_id": -1}, "ping_id"),
        ({"sound_speed_m_s": math.inf}, "sound_speed_m_s"),
        ({"version": 3}, "version"),
        ({"image_offset": 100}, "image_offset"),
    ):
        with pytest.raises(ValueError, match=match):
            encode_ping(**{**kwargs, **change})


def test_damaged_version_2_ping_names_its_fields():
    message = encode_ping(
        image_u8=np.zeros((4, 3), np.uint8), bearings_rad=np.radians([-10.0, 0.0, 10.0]), range_resolution_m=0.1,
        fire=FireSettings(), ping_id=1, ping_start_time_s=0.0, frequency_hz=750e3, sound_speed_m_s=1500.0, version=2,
    )  # fmt: skip
    for at, value, match in (
        (194, struct.pack("<I", 13), "imageSize at offset 1194"),
        (198, struct.pack("<I", 5), "messageSize at offset 1198"),
        (162, struct.pack("<d", -1.0), "rangeResolution at offset 1162"),
        (161, b"\x03", "dataSize at offset 1161"),
        (202, struct.pack("<h", 2000), "bearings at offset 1202"),
    ):
        bad = bytearray(message)
        bad[at : at + len(value)] = value
        with pytest.raises(OculusError, match=match) as exc:
            parse_ping(bytes(bad), offset=1000)
        assert exc.value.offset == 1000 + at
    with pytest.raises(OculusError, match="needs at least 202"):
        parse_ping(message[:16] + message[16:150])


def test_status_layout_and_round_trip():
    message = encode_status(
        part_number=1032, device_ip="192.168.2.3", ip_mask="255.255.255.0", connected_ip="192.168.2.1",
        device_id=4242, mac="00:1a:2b:3c:4d:5e", firmware=(1, 2, 3, 4, 5, 6),
        temperatures_c=(20.5, 21.0, 0, 0, 0, 0, 0, 0), pressure_bar=1.25,
    )  # fmt: skip
    assert len(message) == 142
    assert struct.unpack_from("<HHHHHIH", message)[0] == 0x4F53 and struct.unpack_from("<I", message, 10)[0] == 126
    assert struct.unpack_from("<IHHI", message, 16) == (4242, 1, 1032, 3)
    assert message[52:56] == bytes([192, 168, 2, 3])  # network order, as liboculus's ntohl reads it
    assert message[64:70] == bytes([0x00, 0x1A, 0x2B, 0x3C, 0x4D, 0x5E])
    assert struct.unpack_from("<d", message, 134)[0] == 1.25
    status = parse_status(message)
    assert (status.device_ip, status.part_number, status.connected_ip, status.mac) == (
        "192.168.2.3",
        1032,
        "192.168.2.1",
        "00:1a:2b:3c:4d:5e",
    )
    assert status.firmware == (1, 2, 3, 4, 5, 6) and status.temperatures_c[:2] == (20.5, 21.0)
    with pytest.raises(OculusError, match="141 bytes"):
        parse_status(message[:-1])
    with pytest.raises(OculusError, match="oculusId at offset 0"):
        parse_status(b"\x00\x00" + message[2:])
    with pytest.raises(ValueError, match="device_ip"):
        encode_status(device_ip="192.168.2")


@given(
    ip=st.tuples(*[st.integers(0, 255)] * 4).map(lambda t: ".".join(map(str, t))),
    part=st.integers(0, 0xFFFF),
    device_id=st.integers(0, 2**32 - 1),
    status=st.integers(0, 2**32 - 1),
)
def test_status_round_trips(ip, part, device_id, status):
    got = parse_status(encode_status(device_ip=ip, part_number=part, device_id=device_id, status=status))
    assert (got.device_ip, got.part_number, got.device_id, got.status) == (ip, part, device_id, status)


def _small_ping(version: int, gains: bool) -> bytes:
    return encode_ping(
        image_u8=np.arange(15, dtype=np.uint8).reshape(5, 3),
        bearings_rad=np.radians([-10.0, 0.0, 10.0]),
        range_resolution_m=0.1,
        fire=FireSettings(),
        ping_id=1,
        ping_start_time_s=1.0,
        frequency_hz=750e3,
        sound_speed_m_s=1500.0,
        version=version,
        gain_per_row=gains,
    )


@given(
    version=st.sampled_from([1, 2]),
    gains=st.booleans(),
    edits=st.lists(st.tuples(st.integers(0, 300), st.integers(0, 255)), min_size=1, max_size=8),
    cut=st.one_of(st.none(), st.integers(0, 300)),
)
def test_a_damaged_message_is_an_oculus_error_or_a_ping_never_a_crash(version, gains, edits, cut):
    message = bytearray(_small_ping(version, gains))
    for at, value in edits:
        if at < len(message):
            message[at] = value
    if cut is not None:
        del message[cut:]
    for parse in (parse_ping, parse_fire, parse_status):
        try:
            parse(bytes(message))
        except OculusError as exc:
            assert (exc.field and " at offset " in str(exc)) or "bytes" in str(exc)
