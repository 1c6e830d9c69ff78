"""The command line as a user meets it: help, a short simulator run, clear errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from console.cli import build_parser, console_scenario_choices, main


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


def test_console_refuses_a_bad_passcode_before_starting_naming_where_it_came_from(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("TILTSCAN_PASSCODE", raising=False)
    assert main(["console", "--passcode", "reef", "--port", "0", "--seconds", "1"]) == 2
    assert "--passcode: the passcode has 4 characters; at least 8 are needed" in capsys.readouterr().err
    missing = tmp_path / "passcode.txt"
    assert main(["console", "--passcode-file", str(missing), "--port", "0", "--seconds", "1"]) == 2
    assert f"--passcode-file {missing}: cannot read it" in capsys.readouterr().err
    missing.write_text("\n")
    assert main(["console", "--passcode-file", str(missing), "--port", "0", "--seconds", "1"]) == 2
    assert "the first line is empty" in capsys.readouterr().err
    monkeypatch.setenv("TILTSCAN_PASSCODE", "   ")
    assert main(["console", "--port", "0", "--seconds", "1"]) == 2
    assert "TILTSCAN_PASSCODE: the passcode is blank" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["console", "--passcode", "reef-pilot-7", "--passcode-file", str(missing)])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_console_takes_the_passcode_from_the_environment_and_warns_about_one_on_the_command_line(capsys, monkeypatch):
    monkeypatch.setenv("TILTSCAN_PASSCODE", "reef-pilot-7")
    assert main(["console", "--port", "0", "--seconds", "0.5"]) == 0
    out = capsys.readouterr()
    assert "pilot role needs the passcode" in out.out and "visible to every user" not in out.err
    monkeypatch.delenv("TILTSCAN_PASSCODE")
    assert main(["console", "--passcode", "reef-pilot-7", "--port", "0", "--seconds", "0.5"]) == 0
    out = capsys.readouterr()
    assert "pilot role needs the passcode" in out.out
    assert "WARNING" in out.err and "visible to every user of this machine" in out.err and "--passcode-file" in out.err
    assert "reef-pilot-7" not in out.err


def test_console_workspace_is_made_and_a_file_in_the_way_is_refused(tmp_path, capsys):
    ws = tmp_path / "new" / "ws"
    assert main(["console", "--workspace", str(ws), "--port", "0", "--seconds", "1"]) == 0
    assert ws.is_dir()
    assert f"the pilot's files are read and written in {ws}" in capsys.readouterr().out
    (tmp_path / "file").write_text("")
    assert main(["console", "--workspace", str(tmp_path / "file"), "--port", "0", "--seconds", "1"]) == 2
    assert f"workspace {tmp_path / 'file'}: is not a folder" in capsys.readouterr().err
    assert build_parser().parse_args(["console"]).workspace == "out"


def test_console_lists_the_workspaces_scenario_files(tmp_path):
    from console.workspace import Workspace
    from sim.scenario import list_scenarios

    ws = Workspace(tmp_path)
    (tmp_path / "scenarios" / "deep").mkdir(parents=True)
    (tmp_path / "scenarios" / "mine.toml").write_text("")
    (tmp_path / "scenarios" / "deep" / "b.toml").write_text("")
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "c.toml").write_text("")  # a config, not offered as a scenario
    choices = console_scenario_choices("piers", ws)
    assert choices == (
        "piers",
        *[n for n in list_scenarios() if n != "piers"],
        "scenarios/deep/b.toml",
        "scenarios/mine.toml",
    )
