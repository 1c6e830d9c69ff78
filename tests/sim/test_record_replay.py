"""A recorded closed-loop run replays to the same map, bit for bit, through the commands a pilot
uses: ``tiltscan run --record``, ``tiltscan recording check``, ``tiltscan replay``."""

from __future__ import annotations

import json

import pytest

from console.cli import main


@pytest.mark.slow
def test_recorded_run_replays_to_the_same_cloud_bit_for_bit(tmp_path, capsys):
    path = tmp_path / "pool.mcap"
    assert main(["run", "--scenario", "pool", "--max-sim-s", "12", "--record", str(path), "--json"]) == 0
    run = json.loads(capsys.readouterr().out)
    assert run["recording"]["messages"] > 500 and run["cloud_points"] > 100

    assert main(["recording", "check", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["complete"] and report["bad_messages"] == 0
    assert report["messages_by_topic"]["/sonar/image"] == report["messages_by_topic"]["/sonar/frame"] > 100
    assert report["messages_by_topic"]["/map/cloud"] == 1

    assert main(["replay", str(path), "--json"]) == 0
    replay = json.loads(capsys.readouterr().out)
    assert replay["kind"] == "tiltscan" and replay["frames"] == report["messages_by_topic"]["/sonar/frame"]
    assert replay["cloud_points"] == run["cloud_points"] == replay["recorded_cloud_points"]
    assert replay["cloud_matches_recording"] is True
    assert replay["rejected_messages"] == 0 and replay["file_error"] is None

    # Cut the file: check says where, exits 1; replay still plays the readable part.
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["recording", "check", str(cut)]) == 1
    text = capsys.readouterr().out
    assert "INCOMPLETE" in text and "truncated record at offset" in text
    assert main(["replay", str(cut), "--json"]) == 0
    part = json.loads(capsys.readouterr().out)
    assert 0 < part["frames"] < replay["frames"] and part["file_error_offset"] is not None
    assert part["cloud_matches_recording"] is None  # the final snapshot was in the lost part


def test_replay_and_check_refuse_a_file_that_is_not_mcap(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x00" * 64)
    assert main(["recording", "check", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert main(["replay", str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
