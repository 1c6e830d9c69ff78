"""The live path end to end: ``tiltscan emulate`` in a child process, the topside here, real
sockets on loopback (MAVLink over UDP, the Oculus protocol over TCP)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil

from console.frontier_cmd import run_frontier_command
from console.live_bench import free_udp_port
from console.live_run import live_mpc_bounds, run_live_mission
from core.io.live import open_live_vehicle, parse_sonar_address, parse_vehicle_address
from core.io.reader import check_recording
from core.io.replay import run_replay
from sim.emulator.process import start_emulator
from sim.runner import mission_config
from sim.scenario import SCENARIO_DIR, load_scenario

pytestmark = [pytest.mark.timeout(600), pytest.mark.serial]


def _step_until(live, done, timeout_s, what, dt=0.05):
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, f"waited {timeout_s} s for {what} ({live.engage_blockers()})"
        live.step(dt)


def _ready_to_engage(live):
    s = live.status().link
    if s.heartbeat_age_s is not None and s.position_ok:
        if not s.armed:
            live.arm(True)
        elif s.mode != "MANUAL":
            live.set_mode("MANUAL")
    return not live.engage_blockers()


@pytest.fixture
def emulator(tmp_path):
    port = free_udp_port()
    emu = start_emulator(mavlink_url=f"udpout:127.0.0.1:{port}", report_path=tmp_path / "truth.json")
    emu.topside_port = port
    yield emu
    if emu.alive():
        emu.stop()


def test_addresses_are_checked_with_the_form_they_need():
    assert parse_vehicle_address("mavlink:udpin:0.0.0.0:14550") == "udpin:0.0.0.0:14550"
    assert parse_sonar_address("oculus:192.168.2.10") == ("192.168.2.10", 52100)
    assert parse_sonar_address("oculus:127.0.0.1:5000") == ("127.0.0.1", 5000)
    with pytest.raises(ValueError, match="--vehicle: expected mavlink:URL"):
        parse_vehicle_address("udpin:0.0.0.0:14550")
    with pytest.raises(ValueError, match="--vehicle: expected mavlink:udpin"):
        parse_vehicle_address("mavlink:serial:/dev/ttyACM0")
    with pytest.raises(ValueError, match="--sonar: expected oculus:HOST"):
        parse_sonar_address("oculus:host:99999")


def test_the_nmpc_bounds_shrink_to_what_the_sticks_can_ask():
    config = mission_config(load_scenario("pool"))
    narrowed = live_mpc_bounds(config, [170.0, 50.0, 120.0, 70.0])
    assert narrowed.mpc.u_max == [min(a, b) for a, b in zip(config.mpc.u_max, [170.0, 50.0, 120.0, 70.0], strict=True)]
    assert narrowed.mpc.u_min == [max(a, -b) for a, b in zip(config.mpc.u_min, [170.0, 50.0, 120.0, 70.0], strict=True)]


def _first_leg_scenario(tmp_path):
    """The pool scenario with its mission cut to the first leg: 16 m at 2 m depth, pillar A standing
    on the straight line (the headless golden tests fly all four legs; here it is the same avoidance
    in a third of the real time)."""
    text = SCENARIO_DIR.joinpath("pool.toml").read_text(encoding="utf-8")
    head, _, rest = text.partition("waypoints_m = [")
    _, _, tail = rest.partition("]\n]\n")
    path = tmp_path / "pool_first_leg.toml"
    path.write_text(head + "waypoints_m = [[8.0, -3.0, -2.0]]\n" + tail, encoding="utf-8")
    scenario = load_scenario(path)
    assert scenario.waypoints_m == ((8.0, -3.0, -2.0),) and len(scenario.obstacles) == 2
    return path, scenario


@pytest.mark.slow
def test_the_pool_missions_first_leg_past_pillar_a_flies_through_the_live_link(tmp_path):
    path, scenario = _first_leg_scenario(tmp_path)
    port = free_udp_port()
    url = f"udpout:127.0.0.1:{port}"
    emulator = start_emulator(mavlink_url=url, scenario=str(path), report_path=tmp_path / "truth.json")
    latencies: list[float] = []
    try:
        result = run_live_mission(
            scenario,
            vehicle=f"mavlink:udpin:127.0.0.1:{port}",
            sonar=emulator.sonar_address,
            config=mission_config(scenario),
            max_s=120.0,
            truth_report=emulator.report_path,
            latencies_out=latencies,
        )
    finally:
        truth = emulator.stop()
    assert result["outcome"] == "mission complete", result["events"]
    assert result["success"] and result["collisions"] == 0
    assert truth["mission_complete"] and truth["collisions"] == 0
    assert result["pings"] > 100 and latencies and all(x > 0 for x in latencies)
    # the vehicle got MANUAL_CONTROL all the time, and was disarmed at the end
    assert truth["manual_control"]["rate_hz"] >= 20.0
    assert not truth["armed"]
    assert truth["counts"].get("foreign_sysid", 0) == 0


@pytest.mark.slow
def test_a_killed_vehicle_disengages_autonomy_and_reconnects_when_it_is_back(emulator, tmp_path):
    config = mission_config(load_scenario("pool"))
    live = open_live_vehicle(f"mavlink:udpin:127.0.0.1:{emulator.topside_port}", emulator.sonar_address, config)
    try:
        _step_until(live, lambda: _ready_to_engage(live), 60, "the vehicle ready to engage")
        live.engage()
        assert live.engaged
        emulator.kill()
        t_kill = live.time_s
        _step_until(live, lambda: not live.engaged, 20, "autonomy to disengage")
        off = [e for e in live.events if e.kind == "autonomy" and "lost" in e.detail]
        assert off and off[-1].t_s > t_kill
        # the same vehicle comes back on the same ports
        again = start_emulator(
            mavlink_url=emulator.mavlink_url, oculus_port=emulator.oculus[1], report_path=tmp_path / "again.json"
        )
        try:
            _step_until(
                live,
                lambda: (
                    live.status().link.heartbeat_age_s is not None
                    and live.status().link.heartbeat_age_s < 1.0
                    and live.status().sonar.connected
                    and live.status().sonar.pings > 0
                    and live.time_s - live.status().sonar.last_ping_s < 0.5
                ),
                30,
                "both links back",
            )
            assert not live.engaged  # autonomy stays off until the pilot engages it again
            kinds = [(e.kind, e.detail) for e in live.events]
            assert ("link", "vehicle heartbeat back") in kinds
        finally:
            again.stop()
    finally:
        live.close()


@pytest.mark.slow
def test_a_topside_that_dies_mid_mission_leaves_the_vehicle_neutral_then_disarmed(emulator, tmp_path):
    """``tiltscan run`` killed with SIGKILL while engaged: no goodbye. The emulated ArduSub's
    pilot-input failsafe (FS_PILOT_TIMEOUT 3 s) puts the sticks neutral, then disarms."""
    args = [
        sys.executable,
        "-m",
        "console.cli",
        "run",
        "--scenario",
        "pool",
        "--vehicle",
        f"mavlink:udpin:127.0.0.1:{emulator.topside_port}",
        "--sonar",
        emulator.sonar_address,
        "--truth-report",
        str(emulator.report_path),
        "--json",
    ]
    topside = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while True:  # flying: armed, and the sticks moving the vehicle
            assert topside.poll() is None, topside.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "the topside did not start flying"
            r = emulator.report()
            if r.get("armed") and r["path_length_m"] > 0.5:
                break
            time.sleep(0.5)
    finally:
        topside.kill()
        topside.wait()
    t_kill = time.monotonic()
    while True:
        r = emulator.report()
        if not r["armed"]:
            break
        assert time.monotonic() - t_kill < 30, "the vehicle stayed armed with no pilot"
        time.sleep(0.5)
    log = "\n".join(r["log"])
    assert "pilot input" in log.lower(), log
    assert r["counts"]["manual_control"] > 0


@pytest.mark.slow
def test_tiltscan_run_live_prints_the_run_json(emulator, tmp_path):
    """The command a pilot types; a short time limit: the JSON is there, scored by the truth."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "console.cli",
            "run",
            "--scenario",
            "pool",
            "--vehicle",
            f"mavlink:udpin:127.0.0.1:{emulator.topside_port}",
            "--sonar",
            emulator.sonar_address,
            "--truth-report",
            str(emulator.report_path),
            "--max-sim-s",
            "8",
            "--record",
            str(tmp_path / "live.mcap"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    result = json.loads(out.stdout)
    assert out.returncode == 1 and not result["success"]  # 8 s is not enough for the mission
    assert result["outcome"] == "time limit" and result["flown_s"] >= 8.0
    assert result["truth"]["collisions"] == 0 and result["thrust_commands"] > 50
    assert result["link"]["heartbeat_age_s"] is not None and result["sonar_link"]["pings"] > 50
    # the recording, and beside it the raw streams in the vehicle's own formats
    report = check_recording(tmp_path / "live.mcap")
    assert report["complete"] and report["messages_by_topic"]["/sonar/frame"] > 50
    assert result["raw_recordings"] == {"oculus": str(tmp_path / "live.oculus"), "tlog": str(tmp_path / "live.tlog")}
    frontier = run_frontier_command(tmp_path / "live.oculus", ping=10)
    assert frontier["oculus"]["pings"] > 50 and frontier["count"] > 0
    tlog = mavutil.mavlink_connection(str(tmp_path / "live.tlog"))
    types = set()
    while (m := tlog.recv_match()) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "MANUAL_CONTROL"} <= types
    # the raw streams alone make a recording again, which replays through the pipeline
    imported = tmp_path / "from_raw.mcap"
    command = ["recording", "import", str(tmp_path / "live.oculus"), "--out", str(imported), "--json"]
    done = subprocess.run([sys.executable, "-m", "console.cli", *command], capture_output=True, text=True, timeout=120)
    counts = json.loads(done.stdout)["messages"]
    assert counts["sonar"] == frontier["oculus"]["pings"] and counts["odometry"] > 100 and counts["tilt"] > 50
    # every ping received while recording; the MCAP has those the Autonomy took (not the last
    # one or two, still in flight when the run ended)
    assert 0 <= counts["sonar"] - report["messages_by_topic"]["/sonar/frame"] <= 10
    replayed = run_replay(imported, structures=False)
    assert replayed["frames"] == counts["sonar"] and replayed["odometry"] == counts["odometry"]
    assert replayed["cloud_points"] > 0 and replayed["rejected_messages"] == 0


@pytest.mark.slow
def test_without_a_position_estimate_autonomy_is_refused_and_says_why(tmp_path):
    """A vehicle with no DVL: attitude and depth come, LOCAL_POSITION_NED does not. The link says
    so, and engaging is refused with that reason (the vehicle's position modes are refused too)."""
    from core.io.live import LiveError

    port = free_udp_port()
    emu = start_emulator(
        mavlink_url=f"udpout:127.0.0.1:{port}", report_path=tmp_path / "truth.json", extra_args=["--no-position"]
    )
    config = mission_config(load_scenario("pool"))
    live = open_live_vehicle(f"mavlink:udpin:127.0.0.1:{port}", emu.sonar_address, config)
    try:
        seen = []

        def said_no_position():
            seen.extend(live.step(0.05))
            return any(getattr(m, "kind", "") == "no_position" for m in seen)

        deadline = time.monotonic() + 60
        while not said_no_position():
            assert time.monotonic() < deadline, "no no_position event"
        s = live.status().link
        assert s.depth_m is not None and s.heading_deg is not None and not s.position_ok
        assert not any(type(m).__name__ == "Odometry" for m in seen)
        with pytest.raises(LiveError, match="no position estimate"):
            live.engage()
        live.set_mode("POSHOLD")  # a position mode: the vehicle refuses it
        deadline = time.monotonic() + 20
        while not any(getattr(m, "kind", "") == "refused" for m in seen):
            assert time.monotonic() < deadline, "no refusal of POSHOLD"
            seen.extend(live.step(0.05))
    finally:
        live.close()
        emu.stop()


def test_addresses_name_what_pymavlink_and_the_sonar_can_open():
    assert parse_sonar_address("oculus:[fe80::1]:5000") == ("fe80::1", 5000)
    assert parse_sonar_address("oculus:[fe80::1]") == ("fe80::1", 52100)
    with pytest.raises(ValueError, match="an IPv6 address goes in brackets"):
        parse_sonar_address("oculus:fe80::1")
    with pytest.raises(ValueError, match=r"port must be in 1\.\.65535 for udpout"):
        parse_vehicle_address("mavlink:udpout:127.0.0.1:0")
    with pytest.raises(ValueError, match="IPv4 addresses and names only"):
        parse_vehicle_address("mavlink:udpin:[::1]:14550")
    assert parse_vehicle_address("mavlink:udpin:0.0.0.0:0") == "udpin:0.0.0.0:0"  # listen on any free port


@pytest.mark.slow
def test_a_change_of_the_sonars_range_and_gain_fires_the_sonar_again(emulator):
    """The console's tuning reaches the sonar: a new range goes out as a SimpleFire, and the pings
    that come back span it."""
    config = mission_config(load_scenario("pool"))
    live = open_live_vehicle(f"mavlink:udpin:127.0.0.1:{emulator.topside_port}", emulator.sonar_address, config)
    try:
        frames = []

        def ranges():
            frames.extend(m for m in live.step(0.05) if type(m).__name__ == "SonarFrame")
            return {round(f.spec.range_max_m, 2) for f in frames}

        deadline = time.monotonic() + 60
        while config.sonar.range_m not in ranges():
            assert time.monotonic() < deadline, "no ping at the configured range"
        live.set_config(config.set("sonar.range_m", 6.0).set("live.oculus_gain_pct", 80.0))
        assert live.status().sonar.fire.range_m == 6.0 and live.status().sonar.fire.gain_pct == 80.0
        deadline = time.monotonic() + 30
        while 6.0 not in ranges():
            assert time.monotonic() < deadline, "no ping at the new range"
    finally:
        live.close()
