"""A recording opened for the console (its span, config, mission and stand-in world), and files
that cannot be played: a real recording made here by the real runner."""

import numpy as np
import pytest

from console.cli import main
from console.replay import open_replay
from core.io.schemas import RecordingError
from sim.scenario import load_scenario

pytestmark = pytest.mark.slow  # the recording is a 15 s mission flown first


@pytest.fixture(scope="module")
def recording(pool_recording):
    return pool_recording


def test_open_replay_gives_the_span_the_recorded_config_and_a_world_without_obstacles(recording):
    info = open_replay(recording)
    assert info.kind == "tiltscan"
    assert info.t0_s == pytest.approx(0.0, abs=0.06) and info.t1_s == pytest.approx(15.0, abs=0.06)
    assert (
        info.config.to_dict()
        == load_scenario("pool")
        .config()
        .updated({"planner": {"goal_tolerance_m": load_scenario("pool").tolerance_m}})
        .to_dict()
    )
    assert info.scenario.obstacles == ()
    assert np.allclose(info.scenario.waypoints_m, load_scenario("pool").waypoints_m)
    sx, sy, _ = info.scenario.world_size_m
    assert all(abs(x) <= sx / 2 and abs(y) <= sy / 2 for x, y, _ in info.scenario.waypoints_m)


def test_a_file_that_cannot_be_played_is_refused_naming_it(tmp_path, recording, capsys):
    missing = tmp_path / "nope.mcap"
    with pytest.raises(RecordingError, match=r"nope\.mcap: no such file"):
        open_replay(missing)
    text = tmp_path / "text.mcap"
    text.write_text("not a recording")
    with pytest.raises(RecordingError, match=r"text\.mcap: not an MCAP file"):
        open_replay(text)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[:3000])
    damaged = r"cut\.mcap: holds no sonar, odometry or tilt messages.*damaged at byte \d+"
    with pytest.raises(RecordingError, match=damaged):
        open_replay(cut)
    for bad in (missing, text, cut):
        assert main(["console", "--replay", str(bad), "--port", "0", "--seconds", "1"]) == 2
        assert str(bad) in capsys.readouterr().err
