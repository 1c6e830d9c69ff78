"""MCAP recording: every message type round-trips, independent readers accept the file and its
CRCs, damage is reported with its offset, and a recording killed with SIGKILL stays readable."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.config import Config
from core.io.recording import (
    TOPICS,
    Recorder,
    RecordingError,
    check_recording,
    decode_cloud,
    encode_cloud,
    read_recording,
    scan,
)
from core.io.replay import ReplayVehicle
from core.types import (
    AutonomyEvent,
    Cloud,
    ConfigChange,
    Mission,
    MpcPrediction,
    Odometry,
    Pose,
    SonarFrame,
    SonarSpec,
    StageTimings,
    StepOutput,
    ThrustCommand,
    TiltAngle,
    TiltCommand,
    Trajectory,
    Twist,
    VehicleEvent,
)

REPO = Path(__file__).resolve().parents[3]


def _frame(t: float, rng, *, spec: SonarSpec, frame_id: int) -> SonarFrame:
    polar = rng.integers(0, 256, (spec.n_bins, spec.n_beams), dtype=np.uint8)
    fan = rng.integers(0, 256, (40, 50), dtype=np.uint8)
    return SonarFrame(t, fan, spec, polar=polar, frame_id=frame_id)


def _odom(t: float, rng) -> Odometry:
    q = rng.normal(size=4)
    return Odometry(t, Pose(rng.normal(size=3) * 7.0, q / np.linalg.norm(q)), Twist(rng.normal(size=3), rng.normal(size=3)))


def _all_messages(rng):
    """One of every message a recording holds, with awkward values (uneven bearings, 1/3)."""
    bearings = np.sort(rng.uniform(-0.6, 0.6, 16))
    spec = SonarSpec(range_max_m=7.3, hfov_rad=1.2, n_beams=16, n_bins=24, bearings_rad=bearings, range_min_m=0.1)
    cloud = Cloud(rng.normal(size=(50, 3)).astype(np.float32) * 9, rng.uniform(0, 100, 50), rng.integers(0, 256, 50, dtype=np.uint8))
    traj = Trajectory(rng.normal(size=(7, 3)), 0.37, 1.0 / 3.0, yaw0_rad=0.2, hold_reason="")
    hold = Trajectory.hold([1.0, 2.0, -3.0], t0_s=2.5, yaw_rad=-1.0, reason="no path: goal inside an obstacle")
    return spec, [
        ConfigChange(0.0, Config().set("frontier.threshold", 171)),
        Mission(0.0, waypoints_m=rng.normal(size=(5, 3))),
        _frame(0.1, rng, spec=spec, frame_id=1),
        _odom(1.0 / 3.0, rng),
        TiltAngle(0.4, -0.5235987755982988),
        VehicleEvent(0.5, "collision", "pillar_a"),
        ThrustCommand(0.6, rng.normal(size=4) * 50, rng.normal(size=6) * 30),
        TiltCommand(0.7, mode="hold", target_rad=-0.2),
        MpcPrediction(0.8, rng.normal(size=(101, 12))),
        StageTimings(0.8, {"perception": 1.25, "nmpc": 0.75}),
        AutonomyEvent(0.9, "sonar_timeout", "no sonar frame for 2.1 s", active=True),
        Mission(1.0, hold_m=[1.0, 2.0, -3.0], hold_yaw_rad=0.5),
        _frame(1.1, rng, spec=spec, frame_id=2),
    ], cloud, traj, hold


def _same(a, b) -> bool:
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, ConfigChange):
        return a.t_s == b.t_s and a.config.to_dict() == b.config.to_dict()
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, (Pose, Twist, SonarSpec)):
            if isinstance(x, SonarSpec):
                assert x == y
            else:
                assert _same(x, y)
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None, name
            assert x.dtype == y.dtype and np.array_equal(x, y), name
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y)
        else:
            assert x == y, (name, x, y)
    return True


@pytest.mark.parametrize("compression,threaded", [("zstd", True), ("lz4", False), ("none", True)])
def test_every_message_type_round_trips_exactly(tmp_path, compression, threaded):
    rng = np.random.default_rng(7)
    spec, messages, cloud, traj, hold = _all_messages(rng)
    path = tmp_path / "all.mcap"
    with Recorder(path, compression=compression, threaded=threaded, polar=True) as rec:
        for m in messages:
            rec.write(m)
        rec.write_step(StepOutput(t_s=1.2, cloud_delta=cloud, trajectory=traj, prediction=rng.normal(size=(3, 12)),
                                  thrust=ThrustCommand(1.2, np.ones(4), np.arange(6.0)), tilt=TiltCommand(1.2),
                                  events=[AutonomyEvent(1.2, "replanned", "periodic")], timings_ms={"planner": 3.5}))
        rec.write_step(StepOutput(t_s=1.3, trajectory=hold))
        rec.write_cloud(cloud, t_s=1.4, snapshot=True)
    got = list(read_recording(path, strict=True))
    values = [r.value for r in got]
    for original, back in zip(messages, values[: len(messages)]):
        assert _same(original, back)
    rest = values[len(messages):]
    kinds = [type(v).__name__ for v in rest]
    assert kinds == ["Cloud", "Trajectory", "MpcPrediction", "ThrustCommand", "TiltCommand", "AutonomyEvent",
                     "StageTimings", "Trajectory", "Cloud"]
    assert _same(rest[0], cloud) and _same(rest[-1], cloud)
    assert _same(rest[1], traj) and _same(rest[7], hold) and rest[7].is_hold
    assert got[-1].topic == "/map/cloud" and got[0].topic == "/config"
    report = check_recording(path)
    assert report["complete"] and report["error"] is None and report["compressions"] == {compression: report["chunks"]}
    assert set(report["messages_by_topic"]) == set(TOPICS)  # every topic was exercised


def test_independent_mcap_reader_validates_our_crcs_and_sees_foxglove_schemas(tmp_path):
    from mcap.reader import NonSeekingReader, make_reader

    rng = np.random.default_rng(1)
    _, messages, cloud, traj, _ = _all_messages(rng)
    path = tmp_path / "crc.mcap"
    with Recorder(path, chunk_bytes=2048) as rec:
        for m in messages * 3:
            rec.write(m)
        rec.write_step(StepOutput(t_s=2.0, cloud_delta=cloud, trajectory=traj))
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.chunk_count > 3
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        n = sum(1 for _ in reader.iter_messages())
    assert n == summary.statistics.message_count
    assert topics["/sonar/image"] == "foxglove.CompressedImage" and topics["/map/cloud_delta"] == "foxglove.PointCloud"
    assert topics["/tf"] == "foxglove.FrameTransform" and topics["/viz/trajectory"] == "foxglove.SceneUpdate"
    with open(path, "rb") as f:  # the streaming reader also checks the data-section CRC
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == n


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(0, 30), st.just(3)), elements=st.floats(-1e6, 1e6, width=32)),
       st.floats(-1e9, 1e9))
def test_cloud_encoding_is_lossless(points, t0):
    n = points.shape[0]
    cloud = Cloud(points, t0 + np.arange(n) / 3.0, (np.arange(n) * 37 % 256).astype(np.uint8))
    back = decode_cloud(encode_cloud(cloud, t_s=1.0))
    assert np.array_equal(back.points_m, cloud.points_m) and back.points_m.dtype == np.float32
    assert np.array_equal(back.t_s, cloud.t_s) and np.array_equal(back.intensity, cloud.intensity)


def _record_odometry(path, n: int, *, chunk_bytes: int = 4096) -> list[Odometry]:
    rng = np.random.default_rng(3)
    msgs = [_odom(0.05 * i, rng) for i in range(n)]
    with Recorder(path, chunk_bytes=chunk_bytes) as rec:
        for m in msgs:
            rec.write(m)
    return msgs


def test_corrupt_chunk_is_named_by_offset_and_the_rest_still_plays(tmp_path):
    path = tmp_path / "c.mcap"
    msgs = _record_odometry(path, 400)
    data = bytearray(path.read_bytes())
    # Find the second chunk record by walking the records, then flip bytes inside its payload.
    offsets = []
    pos = 8
    while pos < len(data):
        opcode = data[pos]
        length = int.from_bytes(data[pos + 1: pos + 9], "little")
        if opcode == 0x06:
            offsets.append(pos)
        if opcode == 0x02:
            break
        pos += 9 + length
    assert len(offsets) > 4
    bad = offsets[1]
    data[bad + 80: bad + 90] = bytes(10)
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


def test_truncated_file_names_the_offset_and_replay_plays_what_is_readable(tmp_path):
    path = tmp_path / "t.mcap"
    msgs = _record_odometry(path, 400)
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


def test_recorder_refuses_bad_options_and_foreign_messages(tmp_path):
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "a.mcap", compression="gzip")
    with pytest.raises(ValueError, match="flush_interval_s"):
        Recorder(tmp_path / "b.mcap", flush_interval_s=math.nan)
    with Recorder(tmp_path / "c.mcap") as rec:
        with pytest.raises(RecordingError, match="cannot record a str"):
            rec.write("hello")
    with pytest.raises(RecordingError, match="closed"):
        rec.write(TiltAngle(0.0, 0.0))


_KILL_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from core.io.recording import Recorder
    from core.types import Odometry, Pose, Twist, TiltAngle
    rec = Recorder(sys.argv[1], flush_interval_s=0.25)
    i = 0
    announced = False
    while True:
        t = 0.01 * i
        rec.write(Odometry(t, Pose(np.array([t, 0.0, -2.0])), Twist(np.zeros(3), np.zeros(3))))
        rec.write(TiltAngle(t, 0.001 * i))
        i += 1
        if rec.chunks_flushed >= 5 and not announced:
            print("ready", flush=True)
            announced = True
""")


def test_kill_9_during_recording_keeps_every_chunk_written(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(path)], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "ready", line
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    report = check_recording(path)
    assert not report["complete"]
    assert report["chunks"] >= 5 and report["bad_chunks"] == 0
    assert report["error_offset"] is not None and f"offset {report['error_offset']}" in report["error"]
    n = report["messages_by_topic"]["/odometry"]
    assert n >= 5 * 25 - 1  # five chunks of >= 0.25 s at 100 Hz
    vehicle = ReplayVehicle(path)
    played = []
    while not vehicle.finished:
        played += vehicle.step(1.0)
    odo = [m for m in played if isinstance(m, Odometry)]
    assert len(odo) == n
    assert [m.t_s for m in odo] == [0.01 * i for i in range(n)]  # nothing lost before the last chunk, in order
