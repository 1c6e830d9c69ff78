"""The console's record toggle on a live session: a complete, replayable file, closed by a reset
or by closing the console, and the file names refused."""

import pytest

from console.browser import wait_until
from console.session import Session
from core.io.reader import check_recording
from core.io.replay import run_replay
from sim.scenario import load_scenario

pytestmark = pytest.mark.slow  # a live session at 5x for several seconds of recorded time


def test_the_record_toggle_writes_a_complete_replayable_file(tmp_path):
    s = Session(load_scenario("pool"), speed=5.0, workspace=tmp_path)
    s.start()
    try:
        path = s.commands.start_recording("rec/live.mcap", role="pilot")
        assert path == tmp_path / "rec" / "live.mcap"
        wait_until(lambda: s.snapshot is not None and s.snapshot.recording is not None, 30, "the recording to start")
        with pytest.raises(ValueError, match="already recording"):
            s.commands.start_recording("other.mcap", role="pilot")
        t_start = s.vehicle.time_s
        wait_until(lambda: s.vehicle.time_s > t_start + 4.0, 60, "4 s of recorded time")
        snap = s.snapshot
        assert snap.recording["path"] == str(path) and snap.recording["bytes"] > 0
        s.commands.stop_recording(role="pilot")
        wait_until(lambda: s.last_recording is not None, 30, "the file to be closed")
        assert s.last_recording["complete"] and s.recorder is None
    finally:
        s.close()
    report = check_recording(path)
    assert report["complete"] and report["bad_chunks"] == 0
    topics = report["messages_by_topic"]
    assert topics["/sonar/frame"] >= 10 and topics["/odometry"] >= 40 and topics["/command/thrust"] >= 40
    assert topics["/config"] == 1 and topics["/mission"] == 1
    replayed = run_replay(path, structures=False)
    assert replayed["frames"] == topics["/sonar/frame"] and replayed["cloud_points"] > 0
    assert replayed["file_complete"] is True


def test_a_reset_or_closing_the_console_closes_the_recording(tmp_path):
    s = Session(load_scenario("pool"), speed=5.0, workspace=tmp_path)
    s.start()
    first = s.commands.start_recording("a.mcap", role="pilot")
    wait_until(lambda: s.recorder is not None and s.vehicle.time_s > 1.0, 60, "recording")
    s.commands.reset(role="pilot")
    wait_until(lambda: s.last_recording is not None and s.recorder is None, 30, "the reset to close the file")
    assert s.last_recording["path"] == str(first)
    second = s.commands.start_recording("b.mcap", role="pilot")
    wait_until(lambda: s.recorder is not None, 30, "the second recording")
    s.close()  # with the recording on
    for path in (first, second):
        report = check_recording(path)
        assert report["complete"], report
        assert report["messages_by_topic"].get("/odometry", 0) > 0
    with pytest.raises(ValueError, match=r"must end in \.mcap"):
        s.commands.start_recording("c.txt", role="pilot")
    with pytest.raises(ValueError, match="exists already"):
        s.commands.start_recording("a.mcap", role="pilot")
    with pytest.raises(PermissionError):
        s.commands.start_recording("d.mcap", role="observer")
