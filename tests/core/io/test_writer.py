"""The recorder: independent readers accept its files and their CRCs and see Foxglove's
schemas, bad options and foreign messages are refused, a recording killed with SIGKILL stays
readable, and with fsync every closed chunk is forced to the disk."""

from __future__ import annotations

import math
import os
import signal
import stat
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
from core.types import Odometry, Pose, StepOutput, TiltAngle, Twist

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


def _write_odometry(rec: Recorder, n: int, *, t0: float = 0.0) -> None:
    for i in range(n):
        t = t0 + 0.01 * i
        rec.write(Odometry(t, Pose(np.array([t, 0.0, -2.0])), Twist(np.zeros(3), np.zeros(3))))


class _FsyncCounter:
    """os.fsync as it is, counting the calls on one file and on folders (instrumentation: the
    real os.fsync runs)."""

    def __init__(self, path: Path):
        self.path = path
        self.file = 0
        self.folders = 0
        self._fsync = os.fsync

    def __call__(self, fd: int) -> None:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            self.folders += 1
        elif self.path.exists() and os.path.samestat(st, self.path.stat()):
            self.file += 1
        self._fsync(fd)


@pytest.mark.parametrize("threaded", [True, False])
def test_fsync_forces_every_closed_chunk_and_the_folder_to_the_disk(tmp_path, monkeypatch, threaded):
    path = tmp_path / "synced.mcap"
    counter = _FsyncCounter(path)
    monkeypatch.setattr(os, "fsync", counter)
    with Recorder(path, flush_interval_s=0.25, fsync=True, threaded=threaded) as rec:
        _write_odometry(rec, 200)  # 2 s at 100 Hz: 0.25 s chunks
        rec.flush()
        chunks = rec.chunks_flushed
        assert chunks >= 7
        assert counter.file == chunks == rec.fsyncs  # one per closed chunk, each after it was written
        assert counter.folders == 1  # the new file's name, once
        stats = rec.chunk_close_stats()
        assert stats["chunks"] == chunks and stats["fsync"] is True
        assert 0.0 <= stats["min_ms"] <= stats["median_ms"] <= stats["max_ms"]
        assert 0.0 <= stats["fsync_ms"]["min_ms"] <= stats["fsync_ms"]["max_ms"] <= stats["max_ms"]
    assert counter.file == chunks + 1  # and the summary at close
    assert check_recording(path)["complete"]


def test_without_fsync_nothing_is_synced_and_the_toggle_acts_on_a_recording_in_progress(tmp_path, monkeypatch):
    path = tmp_path / "toggled.mcap"
    counter = _FsyncCounter(path)
    monkeypatch.setattr(os, "fsync", counter)
    with Recorder(path, flush_interval_s=0.25) as rec:
        _write_odometry(rec, 100)
        rec.flush()
        assert counter.file == counter.folders == 0 and rec.chunks_flushed >= 3
        assert rec.chunk_close_stats()["fsync_ms"] is None
        before = rec.chunks_flushed
        rec.fsync = True  # the console's toggle, while recording
        _write_odometry(rec, 100, t0=1.0)
        rec.flush()
        assert counter.file == rec.chunks_flushed - before >= 3 and counter.folders == 1
    with pytest.raises(ValueError, match="fsync"):
        Recorder(tmp_path / "bad.mcap", fsync=1)


_KILL_FSYNC_SCRIPT = textwrap.dedent("""
    import sys, time, numpy as np
    from core.io.writer import Recorder
    from core.types import Odometry, Pose, Twist, TiltAngle
    rec = Recorder(sys.argv[1], flush_interval_s=0.25, fsync=True, threaded=False)
    i = 0
    while rec.chunks_flushed < 5:
        t = 0.01 * i
        rec.write(Odometry(t, Pose(np.array([t, 0.0, -2.0])), Twist(np.zeros(3), np.zeros(3))))
        rec.write(TiltAngle(t, 0.001 * i))
        i += 1
    # a chunk has just been closed and synced: every odometry message so far is in a closed chunk
    print("closed", rec.chunks_flushed, rec.fsyncs, i, flush=True)
    time.sleep(600)
""")


def test_kill_9_right_after_a_synced_chunk_closed_reads_back_every_closed_chunk(tmp_path):
    path = tmp_path / "killed-synced.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_FSYNC_SCRIPT, str(path)], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline().split()
        assert line[:1] == ["closed"], line
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    chunks, fsyncs, odometry = (int(v) for v in line[1:])
    assert chunks == 5 and fsyncs == chunks
    report = check_recording(path)
    assert not report["complete"] and report["chunks"] == chunks and report["bad_chunks"] == 0
    assert report["messages_by_topic"]["/odometry"] == odometry  # every closed chunk, whole
    played = []
    vehicle = ReplayVehicle(path)
    while not vehicle.finished:
        played += vehicle.step(1.0)
    assert [m.t_s for m in played if isinstance(m, Odometry)] == [0.01 * i for i in range(odometry)]
