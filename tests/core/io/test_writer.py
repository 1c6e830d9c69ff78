"""The recorder: independent readers accept its files and their CRCs and see Foxglove's
schemas, bad options and foreign messages are refused, and a recording killed with SIGKILL stays
readable."""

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

from core.io.reader import check_recording
from core.io.replay import ReplayVehicle
from core.io.schemas import RecordingError
from core.io.writer import Recorder
from core.types import Odometry, StepOutput, TiltAngle

REPO = Path(__file__).resolve().parents[3]


def test_independent_mcap_reader_validates_our_crcs_and_sees_foxglove_schemas(tmp_path, all_messages):
    from mcap.reader import NonSeekingReader, make_reader

    rng = np.random.default_rng(1)
    _, messages, cloud, traj, _ = all_messages(rng)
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


def test_recorder_refuses_bad_options_and_foreign_messages(tmp_path):
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "a.mcap", compression="gzip")
    with pytest.raises(ValueError, match="flush_interval_s"):
        Recorder(tmp_path / "b.mcap", flush_interval_s=math.nan)
    with Recorder(tmp_path / "c.mcap") as rec, pytest.raises(RecordingError, match="cannot record a str"):
        rec.write("hello")
    with pytest.raises(RecordingError, match="closed"):
        rec.write(TiltAngle(0.0, 0.0))


_KILL_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from core.io.writer import Recorder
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
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_SCRIPT, str(path)], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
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
