"""Oculus log files (.oculus): the real pings written with their arrival times and read back."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.io.oculus import OculusError, iter_stream, parse_ping
from core.io.oculus_log import FILE_MAGIC, ITEM_MAGIC, OculusLogWriter, is_oculus_log, read_oculus_log
from tests.core.io.test_oculus import KNOWN_CRCS, _oculus_dir


def _real_messages() -> list[bytes]:
    data = (_oculus_dir() / "three_pings_8bit.raw").read_bytes()
    messages, offset = [], 0
    while offset < len(data):
        size = 16 + struct.unpack_from("<I", data, offset + 10)[0]
        messages.append(data[offset : offset + size])
        offset += size
    return messages


def test_the_real_pings_survive_a_log_with_their_times(tmp_path):
    messages = _real_messages()
    path = tmp_path / "dive.oculus"
    with OculusLogWriter(path, created_s=1_700_000_000.0) as log:
        for i, m in enumerate(messages):
            log.write(m, time_s=1_700_000_000.0 + 0.1 * i)
    raw = path.read_bytes()
    assert struct.unpack_from("<II", raw) == (FILE_MAGIC, 48) and raw[8:14] == b"Oculus"
    assert struct.unpack_from("<II", raw, 48) == (ITEM_MAGIC, 40)
    assert is_oculus_log(path)
    records = list(read_oculus_log(path))
    assert [r.payload for r in records] == messages
    assert [round(r.time_s - 1_700_000_000.0, 6) for r in records] == [0.0, 0.1, 0.2]
    assert [parse_ping(r.payload).image_crc32 for r in records] == list(KNOWN_CRCS)


def test_a_log_cut_short_by_a_crash_gives_what_was_whole(tmp_path):
    messages = _real_messages()
    path = tmp_path / "cut.oculus"
    with OculusLogWriter(path) as log:
        for m in messages:
            log.write(m)
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) - 1000])
    assert [r.payload for r in read_oculus_log(path)] == messages[:2]


def test_damage_is_named_with_its_offset(tmp_path):
    path = tmp_path / "bad.oculus"
    with OculusLogWriter(path) as log:
        log.write(b"x" * 100)
        log.write(b"y" * 100)
    data = bytearray(path.read_bytes())
    second = 48 + 40 + 100
    data[second : second + 4] = b"\0\0\0\0"
    path.write_bytes(bytes(data))
    with pytest.raises(OculusError, match=f"offset {second}: bad item magic"):
        list(read_oculus_log(path))
    (tmp_path / "not.oculus").write_bytes(b"\x53\x4f" + b"\0" * 100)
    assert not is_oculus_log(tmp_path / "not.oculus")
    with pytest.raises(OculusError, match="offset 0: not an Oculus log"):
        list(read_oculus_log(tmp_path / "not.oculus"))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.binary(max_size=300), st.floats(0, 2e9)), max_size=8), st.integers(0, 20))
def test_any_messages_come_back_in_order_and_other_types_are_skipped(tmp_path_factory, items, other):
    path = tmp_path_factory.mktemp("log") / "any.oculus"
    with OculusLogWriter(path) as log:
        for payload, t in items:
            log.write(payload, time_s=t)
            log.write(b"settings" * other, record_type=1)
    back = list(read_oculus_log(path))
    assert [(r.payload, r.time_s) for r in back] == items
    assert len(list(read_oculus_log(path, types=(1,)))) == len(items)


def test_the_stream_reader_and_the_log_agree(tmp_path):
    messages = _real_messages()
    path = tmp_path / "dive.oculus"
    with OculusLogWriter(path) as log:
        for m in messages:
            log.write(m)
    raw = tmp_path / "dive.raw"
    raw.write_bytes(b"".join(messages))
    with open(raw, "rb") as f:
        from_stream = [p.image_crc32 for p in iter_stream(f.read)]
    assert from_stream == [parse_ping(r.payload).image_crc32 for r in read_oculus_log(path)]


def test_tiltscan_frontier_reads_a_log(tmp_path):
    from console.frontier_cmd import run_frontier_command

    messages = _real_messages()
    path = tmp_path / "dive.oculus"
    with OculusLogWriter(path) as log:
        log.write(b"\x53\x4f" + b"\0" * 30)  # not a ping: skipped
        for m in messages:
            log.write(m)
    result = run_frontier_command(path, ping=2)
    assert result["oculus"]["pings"] == 3 and result["oculus"]["ping_id"] == 415325
    assert result["count"] > 0
