"""The console's session on a recording (replay, seek, what is refused), without a browser: a
real recording made here by the real runner, the real ReplayVehicle."""

import math

import pytest

from console.browser import wait_until
from console.session import Session
from core.io.replay import cloud_digest, run_replay

pytestmark = pytest.mark.slow  # a recorded mission, then replays of it: tens of seconds


@pytest.fixture(scope="module")
def recording(pool_recording):
    return pool_recording


@pytest.fixture(scope="module")
def headless(recording):
    return run_replay(recording, structures=False)


def _replay_session(path, **kw):
    s = Session.from_recording(path, speed=kw.pop("speed", 0.0), **kw)
    s.start()
    return s


def _seek(s: Session, t_s: float) -> None:
    done = s.seeks_completed
    s.commands.seek(t_s, role="pilot")
    wait_until(lambda: s.seeks_completed > done and s.snapshot.seek is None, 120, f"the seek to {t_s} s")
    assert s.vehicle.time_s == pytest.approx(t_s, abs=0.051)  # within one control tick past it


def _wait_end(s: Session, timeout_s: float):
    """The snapshot published after the last tick (``vehicle.finished`` turns true within the
    tick, before the Autonomy has taken the last messages)."""
    return wait_until(
        lambda: s.snapshot if s.snapshot is not None and s.snapshot.finished else None,
        timeout_s,
        "the end of the recording",
    )


def _digest(s: Session) -> str:
    return cloud_digest(s.autonomy.cloud())


def test_the_console_replays_the_recording_to_the_same_map_bit_for_bit(recording, headless):
    assert headless["cloud_matches_recording"] is True
    s = _replay_session(recording, speed=math.inf)
    try:
        snap = _wait_end(s, 120)
        assert _digest(s) == headless["cloud_sha256"] == cloud_digest(s.vehicle.recorded_cloud)
        assert snap.replay["t1_s"] == s.replay.t1_s and snap.vehicle_state is not None  # drawn from the estimate
        assert snap.points == len(s.autonomy.cloud())
        assert s.vehicle.commands_ignored > 0 and s.errors == []
    finally:
        s.close()


def test_seeking_forward_and_back_rebuilds_the_same_map(recording, headless):
    s = _replay_session(recording)
    try:
        t0 = s.replay.t0_s
        _seek(s, t0 + 6.0)
        at6 = _digest(s)
        points6 = len(s.autonomy.cloud())
        assert 0 < points6 < headless["cloud_points"]
        _seek(s, t0 + 12.0)
        assert len(s.autonomy.cloud()) > points6
        _seek(s, t0 + 6.0)  # backwards: the session starts again from the recording's start
        assert _digest(s) == at6
        assert s.snapshot.t_s == pytest.approx(t0 + 6.0, abs=0.06)
        s.commands.seek(s.replay.t1_s, role="pilot")
        wait_until(lambda: s.vehicle.finished or s.vehicle.time_s >= s.replay.t1_s - 1e-6, 120, "the end")
        s.commands.set_speed(math.inf, role="pilot")
        _wait_end(s, 60)
        assert _digest(s) == headless["cloud_sha256"]
        with pytest.raises(ValueError, match="outside the recording"):
            s.commands.seek(s.replay.t1_s + 5.0, role="pilot")
        with pytest.raises(ValueError, match="finite"):
            s.commands.seek(math.nan, role="pilot")
    finally:
        s.close()


def test_a_seek_shows_its_progress_and_a_newer_seek_replaces_it(recording):
    s = _replay_session(recording)
    try:
        t0 = s.replay.t0_s
        s.commands.seek(t0 + 14.0, role="pilot")
        snap = wait_until(
            lambda: s.snapshot if s.snapshot is not None and s.snapshot.seek is not None else None,
            30,
            "a seek in progress",
        )
        assert snap.seek["target_s"] == pytest.approx(t0 + 14.0) and 0.0 <= snap.seek["progress"] < 1.0
        s.commands.seek(t0 + 2.0, role="pilot")  # while the first runs
        wait_until(lambda: s.seeks_completed == 1, 60, "the second seek")
        assert s.vehicle.time_s == pytest.approx(t0 + 2.0, abs=0.051)
        assert s.speed == 0.0  # a seek keeps the pause
    finally:
        s.close()


def test_live_actions_are_refused_and_perception_can_be_tuned_and_rerun(recording, headless):
    s = _replay_session(recording)
    try:
        for call, what in (
            (lambda: s.commands.emergency_stop(True, role="pilot"), "emergency stop"),
            (lambda: s.commands.set_waypoints([[0.0, 0.0, -2.0]], role="pilot"), "mission"),
            (lambda: s.commands.add_waypoint([0.0, 0.0, -2.0], role="pilot"), "mission"),
            (lambda: s.commands.switch_scenario("piers", role="pilot"), "scenario"),
            (lambda: s.commands.start_recording(role="pilot"), "record"),
        ):
            with pytest.raises(ValueError, match=f"{what}: not available in a replay"):
                call()
        for path, value in (("odometry.sigma_m", 0.3), ("pantilt.sweep_min_deg", -20.0)):
            with pytest.raises(ValueError, match=f"{path}: fixed by the recording"):
                s.commands.set_param(path, value, role="pilot")
        with pytest.raises(PermissionError):
            s.commands.seek(1.0, role="observer")
        s.commands.set_param("frontier.threshold", 230, role="pilot")
        _seek(s, s.replay.t0_s)  # re-run from the start with it
        assert s.autonomy.config.frontier.threshold == 230 == s.config.frontier.threshold
        s.commands.set_speed(math.inf, role="pilot")
        _wait_end(s, 120)
        assert s.autonomy.config.frontier.threshold == 230
        assert 0 < len(s.autonomy.cloud()) < headless["cloud_points"]  # a higher I_th keeps fewer echoes
        s.commands.reset(role="pilot")  # allowed: the replay from the start, the tuning kept
        wait_until(lambda: s.vehicle.time_s < 1.0, 30, "the replay to start again")
        assert s.autonomy.config.frontier.threshold == 230
    finally:
        s.close()


def test_a_ros2_bag_plays_in_the_session(tmp_path, recording):
    from core.io.reader import read_recording
    from core.io.rosbag import export_ros2_bag

    bag = tmp_path / "bag"
    messages = (r.value for r in read_recording(recording, topics=("/sonar/frame", "/odometry", "/tilt")))
    export_ros2_bag(messages, bag, sonar_as="image")
    s = _replay_session(bag)
    try:
        assert s.replay.kind == "ros2" and s.replay.mission is None
        assert s.replay.duration_s == pytest.approx(15.0, abs=0.1)
        _seek(s, s.replay.t0_s + 5.0)
        assert len(s.autonomy.cloud()) > 0 and s.errors == []
    finally:
        s.close()


def test_a_recording_begun_mid_session_replays_from_its_snapshot(live_recording):
    """The console's replay of a recording started mid-session: the map, the stop and the failsafe
    in force are there at the start (and again after a seek back), and the map it rebuilds is the
    live one (the measure of tests/core/io/test_replay.py)."""
    from core.io.replay import cloud_agreement

    start, end = live_recording.start, live_recording.end
    s = Session.from_recording(live_recording.path, speed=0.0)
    try:
        s.publish()
        snap = s.snapshot
        assert snap.emergency_stop is True and set(snap.failsafes) == set(start["failsafes"]) == {"sonar_timeout"}
        assert snap.points == len(start["cloud"])  # the views draw the map the recording starts with
        assert cloud_agreement(s.autonomy.cloud(), start["cloud"])["jaccard"] >= 0.99
        while not s.vehicle.finished:
            s.tick()
        agreement = cloud_agreement(end["cloud"], s.autonomy.cloud())
        assert agreement["jaccard"] >= 0.99, agreement
        assert s.autonomy.emergency_stop is True  # the release is recorded as an event, not replayed
        s.commands.seek(s.replay.t0_s, role="pilot")
        s.start()
        wait_until(lambda: s.seeks_completed == 1, 60, "the seek back to the start")
        assert s.autonomy.emergency_stop is True and "sonar_timeout" in s.autonomy.active
        assert len(s.autonomy.cloud()) < len(end["cloud"])
    finally:
        s.close()
