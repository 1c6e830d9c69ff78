"""Reading MCAP front to back: damage is reported with its offset, the readable part still
plays, and a file that is not MCAP is refused clearly."""

from __future__ import annotations

import numpy as np
import pytest

from core.io.reader import check_recording, read_recording
from core.io.replay import ReplayVehicle
from core.io.scan import Opcode, scan
from core.io.schemas import RecordingError
from core.io.writer import Recorder
from core.types import Odometry


def _record_odometry(path, n: int, random_odometry, *, chunk_bytes: int = 4096) -> list[Odometry]:
    rng = np.random.default_rng(3)
    msgs = [random_odometry(0.05 * i, rng) for i in range(n)]
    with Recorder(path, chunk_bytes=chunk_bytes) as rec:
        for m in msgs:
            rec.write(m)
    return msgs


def _record_offsets(data: bytes, opcode: int) -> list[int]:
    """The offsets of the top-level records with ``opcode``, walking the records to the footer."""
    offsets = []
    pos = 8
    while pos < len(data):
        op = data[pos]
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        if op == opcode:
            offsets.append(pos)
        if op == Opcode.FOOTER:
            break
        pos += 9 + length
    return offsets


def test_corrupt_chunk_is_named_by_offset_and_the_rest_still_plays(tmp_path, random_odometry):
    path = tmp_path / "c.mcap"
    msgs = _record_odometry(path, 400, random_odometry)
    data = bytearray(path.read_bytes())
    # Find the second chunk record by walking the records, then flip bytes inside its payload.
    offsets = _record_offsets(bytes(data), Opcode.CHUNK)
    assert len(offsets) > 4
    bad = offsets[1]
    data[bad + 80 : bad + 90] = bytes(10)
    path.write_bytes(bytes(data))
    report = check_recording(path)
    assert not report["complete"] and report["bad_chunks"] == 1
    assert report["error_offset"] == bad and f"offset {bad}" in report["error"]
    got = [r.value for r in read_recording(path)]
    assert 0 < len(got) < len(msgs)  # the damaged chunk is skipped, the chunks after it play
    assert got[-1].t_s == msgs[-1].t_s
    with pytest.raises(RecordingError, match=f"offset {bad}") as exc:
        list(read_recording(path, strict=True))
    assert exc.value.offset == bad


def test_a_record_with_an_invalid_opcode_ends_the_scan_naming_its_offset(tmp_path, random_odometry):
    path = tmp_path / "op.mcap"
    _record_odometry(path, 400, random_odometry)
    data = bytearray(path.read_bytes())
    third = _record_offsets(bytes(data), Opcode.CHUNK)[2]
    data[third] = 0x90  # a private opcode, which no tiltscan or ROS 2 file holds
    path.write_bytes(bytes(data))
    report = check_recording(path)
    assert not report["complete"] and report["bad_chunks"] == 0 and report["chunks"] == 2
    assert report["error_offset"] == third
    assert report["error"] == f"corrupt record at offset {third} (opcode 0x90: invalid opcode 0x90)"
    assert report["readable_bytes"] == third


def test_truncated_file_names_the_offset_and_replay_plays_what_is_readable(tmp_path, random_odometry):
    path = tmp_path / "t.mcap"
    msgs = _record_odometry(path, 400, random_odometry)
    size = path.stat().st_size
    path.write_bytes(path.read_bytes()[: size // 2])
    report = check_recording(path)
    assert not report["complete"]
    assert "truncated record at offset" in report["error"] and 8 < report["error_offset"] < size // 2
    vehicle = ReplayVehicle(path)
    played = []
    while not vehicle.finished:
        played += vehicle.step(0.5)
    assert 0 < len(played) < len(msgs)
    assert [m.t_s for m in played] == [m.t_s for m in msgs[: len(played)]]
    assert vehicle.report.error_offset == report["error_offset"]


def test_not_an_mcap_file_is_refused_clearly(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"PNG not really" * 10)
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(scan(path))
    with pytest.raises(RecordingError, match="not an MCAP file"):
        ReplayVehicle(path)


def test_damage_is_logged_as_it_is_found(tmp_path, random_odometry, caplog):
    path = tmp_path / "l.mcap"
    _record_odometry(path, 400, random_odometry)
    path.write_bytes(path.read_bytes()[:-100])
    with caplog.at_level("INFO", logger="core.io.scan"):
        report = check_recording(path)
    logged = [r.getMessage() for r in caplog.records if r.name == "core.io.scan"]
    assert logged == [f"{path}: damage at offset {report['error_offset']}: {report['error']}"]
