"""The command line as a user meets it: help, a short simulator run, clear errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from console.cli import main


def _tiltscan(*args, timeout=300):
    exe = Path(sys.executable).with_name("tiltscan")
    cmd = [str(exe), *args] if exe.exists() else [sys.executable, "-m", "console.cli", *args]
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, "PYTHONHASHSEED": "0"}
    )


def test_help_lists_the_subcommands():
    result = _tiltscan("--help")
    assert result.returncode == 0
    for word in ("sim", "scenario"):
        assert word in result.stdout


def test_sim_json_summary_and_images(tmp_path):
    out = tmp_path / "imgs"
    result = _tiltscan("sim", "--scenario", "pool", "--seconds", "1.0", "--out", str(out), "--json", "--images", "3")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    for key in ("frames", "rays_per_frame", "sonar_frame_ms", "physics_realtime_factor", "collisions"):
        assert key in summary
    assert summary["frames"] == 11 and summary["rays_per_frame"] == 512 * 16
    assert set(summary["sonar_frame_ms"]) == {"min", "median", "max"}
    assert summary["collisions"] == 0
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 3 and all(p.stat().st_size > 1000 for p in pngs)


def test_bad_scenario_exits_2_naming_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[world]\nsize_m = [10, 10, -5]\n[vehicle]\nstart_m = [0, 0, -1]\n[mission]\nhold = true\n")
    assert main(["sim", "--scenario", str(bad), "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "[world].size_m[2]" in err
    assert main(["sim", "--scenario", "nowhere", "--seconds", "1"]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_bad_arguments_exit_2():
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--scenario", "pool", "--seconds", "-3"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["sim"])
    assert exc.value.code == 2


def test_scenario_check_prints_the_scenario(capsys):
    assert main(["scenario", "check", "piers"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["obstacles"] == 3 and info["hold"] is True


def test_frontier_command_on_a_simulated_image(tmp_path):
    image = Path(__file__).resolve().parents[2] / "docs" / "images" / "pool_pillar_shadow.png"
    overlay = tmp_path / "overlay.png"
    result = _tiltscan("frontier", str(image), "--range-m", "10", "--hfov-deg", "70", "--out", str(overlay), "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["count"] == len(data["points"]) > 5
    # the pillar's face lies about 4.3 m ahead (pillar A at x = -0.5, sonar at x = -4.7)
    ahead = [p["x_m"] for p in data["points"] if abs(p["bearing_deg"]) < 30]
    assert min(abs(x - 4.3) for x in ahead) < 0.3
    assert overlay.stat().st_size > 1000
    bad = _tiltscan("frontier", str(tmp_path / "missing.png"), "--range-m", "10", "--hfov-deg", "70")
    assert bad.returncode == 2 and "missing.png" in bad.stderr


def test_verbose_and_log_file_before_or_after_the_command(tmp_path):
    log = tmp_path / "tiltscan.log"
    result = _tiltscan("scenario", "check", "pool", "--log-file", str(log))
    assert result.returncode == 0, result.stderr
    assert "DEBUG" in log.read_text() and "console.cli" in log.read_text()
    assert "DEBUG" not in result.stderr  # stderr stays at warnings without -v
    result = _tiltscan("-vv", "scenario", "check", "pool")
    assert result.returncode == 0 and "DEBUG" in result.stderr


def test_an_unwritable_log_file_is_a_usage_error_naming_it(tmp_path):
    result = _tiltscan("scenario", "list", "--log-file", str(tmp_path / "missing" / "x.log"))
    assert result.returncode == 2
    assert "--log-file" in result.stderr and "missing" in result.stderr


def test_fsync_needs_a_recording_and_a_live_session(tmp_path, capsys):
    assert main(["run", "--scenario", "pool", "--fsync"]) == 2
    assert "--fsync" in capsys.readouterr().err
    assert main(["console", "--replay", str(tmp_path / "x.mcap"), "--fsync"]) == 2
    assert "--fsync" in capsys.readouterr().err


def test_run_record_fsync_reports_what_closing_a_chunk_cost(tmp_path, capsys):
    path = tmp_path / "synced.mcap"
    args = ["run", "--scenario", "pool", "--max-sim-s", "2", "--budgets", "work", "--json", "--record", str(path)]
    assert main([*args, "--fsync"]) == 0
    rec = json.loads(capsys.readouterr().out)["recording"]
    close = rec["chunk_close"]
    assert close["fsync"] is True and close["chunks"] == rec["chunks"] >= 1
    assert 0.0 <= close["min_ms"] <= close["median_ms"] <= close["max_ms"]
    assert close["fsync_ms"]["median_ms"] >= 0.0  # the disk's share of it


@pytest.mark.slow  # replays the shared mid-session recording once more
def test_replay_of_a_recording_begun_mid_session_says_so_and_how_far_the_maps_agree(live_recording, capsys):
    assert main(["replay", str(live_recording.path)]) == 0
    out = capsys.readouterr().out
    assert f"started from the session's snapshot at {live_recording.start['t_s']:.1f} s" in out
    assert "Jaccard index of the point sets 0.99" in out or "equal to the recorded map bit for bit" in out
