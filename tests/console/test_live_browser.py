"""The console in live mode, in a real browser (Debian's chromium driven by Playwright), against the
real emulator (``tiltscan emulate`` in a subprocess: ArduSub over MAVLink and an Oculus over TCP,
on loopback): the pilot arms, sets the mode, engages and disengages, each of the first three
confirmed by a second click. What the vehicle did is read from the raw MAVLink both ways (the
console's link records a .tlog): the vehicle's HEARTBEAT says armed, its SERVO_OUTPUT_RAW and our
MANUAL_CONTROL leave neutral while engaged and come back to it after."""

import contextlib
import queue
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("playwright.sync_api")
pytest.importorskip("core.io.mavlink_link")
pytest.importorskip("core.io.oculus_link")

from console.browser import free_port, open_chromium, wait_for_text, wait_until
from console.session import Session
from core.io.live_sources import open_live_vehicle
from sim.scenario import load_scenario

pytestmark = pytest.mark.slow

READY = re.compile(r"^tiltscan emulate: ready\b.*\boculus=(?P<host>[^\s:]+):(?P<port>\d+)")
ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED (common.xml)
ARM_DISARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM (common.xml)
NEUTRAL_PWM = 1500


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tiltscan() -> list[str]:
    exe = Path(sys.executable).with_name("tiltscan")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "console.cli"]


@contextlib.contextmanager
def _emulator(mavlink_port: int):
    """``tiltscan emulate`` sending MAVLink to 127.0.0.1:``mavlink_port`` with its Oculus on a
    free port: yields (host, port) of the Oculus from its ready line; stopped (SIGTERM, then
    killed) after."""
    proc = subprocess.Popen(
        [
            *_tiltscan(),
            "emulate",
            "--scenario",
            "pool",
            "--mavlink",
            f"udpout:127.0.0.1:{mavlink_port}",
            "--oculus-port",
            "0",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: queue.Queue[str | None] = queue.Queue()
    seen: list[str] = []

    def drain() -> None:  # the pipe is read to its end, so the emulator never blocks on it
        for line in proc.stderr:
            lines.put(line)
        lines.put(None)

    reader = threading.Thread(target=drain, name="emulator-stderr", daemon=True)
    reader.start()
    try:
        end = time.monotonic() + 120.0
        while True:
            try:
                line = lines.get(timeout=max(0.1, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"the emulator said nothing ready in 120 s: {''.join(seen)}") from None
            if line is None:
                raise AssertionError(f"the emulator ended ({proc.wait()}) before it was ready: {''.join(seen)}")
            seen.append(line)
            m = READY.match(line)
            if m:
                break
        yield m.group("host"), int(m.group("port"))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=20)
        reader.join(timeout=20)


def _tlog(path: Path) -> list:
    """Every message of the console's .tlog: (unix time [s], message) in order."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    try:
        while (msg := log.recv_match(blocking=False)) is not None:
            out.append((msg._timestamp, msg))
    finally:
        log.close()
    return out


def _of(messages, kind: str, *, sysid: int, since: float = 0.0) -> list:
    return [m for t, m in messages if t >= since and m.get_type() == kind and m.get_srcSystem() == sysid]


def _servos(msg) -> list[int]:
    return [getattr(msg, f"servo{i}_raw") for i in range(1, 7)]


def _sticks(msg) -> tuple[int, int, int, int]:
    return (msg.x, msg.y, msg.z, msg.r)


def _confirmed_click(page, label: str) -> float:
    """Click ``label``, see it ask for the confirmation, click again: the unix time of the second."""
    page.get_by_role("button", name=label, exact=True).click()
    asking = f"Click again to confirm: {label}"
    wait_for_text(page, asking, 30.0)
    t = time.time()
    page.get_by_role("button", name=asking, exact=True).click()
    return t


def test_arm_engage_and_disengage_in_live_mode_each_confirmed_by_a_second_click(tmp_path):
    scenario = load_scenario("pool")
    config = scenario.mission_config()
    vehicle_sysid = config.live.vehicle_system_id
    gcs_sysid = config.live.gcs_system_id
    mav_port = _free_udp_port()
    with _emulator(mav_port) as (oculus_host, oculus_port):
        vehicle = open_live_vehicle(
            f"mavlink:udpin:127.0.0.1:{mav_port}", f"oculus:{oculus_host}:{oculus_port}", config
        )
        tlog = tmp_path / "link.tlog"
        vehicle.mavlink.record_tlog(tlog)
        session = Session(scenario, live_vehicle=vehicle, workspace=tmp_path / "ws")
        from console.app import ConsoleApp

        try:
            app = ConsoleApp(session, host="127.0.0.1", port=free_port())
        except BaseException:
            session.close()
            raise
        app.start()
        try:
            with open_chromium() as browser:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(app.url)
                wait_for_text(page, "Live link", 120.0)
                wait_until(lambda: "link up" in app.live.content, 60.0, "the vehicle's heartbeat in the live panel")
                wait_for_text(page, "link up", 60.0)
                wait_until(lambda: vehicle.sonar.status().pings > 0, 60.0, "the emulated sonar's pings")
                assert not vehicle.mavlink.status().armed

                # Arm: the first click only asks (nothing goes to the vehicle), the second arms
                t_first = time.time()
                page.get_by_role("button", name="Arm", exact=True).click()
                wait_for_text(page, "Click again to confirm: Arm", 30.0)
                commands = _of(_tlog(tlog), "COMMAND_LONG", sysid=gcs_sysid, since=t_first)
                assert not [c for c in commands if c.command == ARM_DISARM]
                t_arm = time.time()
                page.get_by_role("button", name="Click again to confirm: Arm", exact=True).click()
                wait_until(lambda: vehicle.mavlink.status().armed, 20.0, "the vehicle armed")
                wait_until(lambda: page.get_by_text(re.compile(r"\bARMED\b")).count(), 30.0, "ARMED in the page")
                beats = _of(_tlog(tlog), "HEARTBEAT", sysid=vehicle_sysid, since=t_arm)
                assert any(b.base_mode & ARMED_FLAG for b in beats), "no armed HEARTBEAT from the vehicle"

                # the mode: MANUAL (the select's first choice here), confirmed
                _confirmed_click(page, "Set mode")
                wait_until(lambda: vehicle.mavlink.status().mode == "MANUAL", 20.0, "the vehicle in MANUAL")

                # Engage: confirmed; then the sticks leave neutral and so do the thrusters
                wait_until(lambda: not vehicle.engage_blockers(), 60.0, "nothing to keep autonomy from engaging")
                t_engage = _confirmed_click(page, "Engage autonomy")
                wait_until(lambda: vehicle.engaged, 20.0, "autonomy engaged")
                wait_for_text(page, "Autonomy ENGAGED", 30.0)

                def moving():
                    msgs = _tlog(tlog)
                    sent = [_sticks(m) for m in _of(msgs, "MANUAL_CONTROL", sysid=gcs_sysid, since=t_engage)]
                    pwm = [_servos(m) for m in _of(msgs, "SERVO_OUTPUT_RAW", sysid=vehicle_sysid, since=t_engage)]
                    return any(s != (0, 0, 500, 0) for s in sent) and any(
                        any(p != NEUTRAL_PWM for p in row) for row in pwm
                    )

                wait_until(moving, 30.0, "non-neutral sticks sent and the vehicle's thrusters off neutral")

                # Disengage: one click, at once; the sticks and the thrusters go back to neutral
                page.get_by_role("button", name="Disengage", exact=True).click()
                wait_until(lambda: not vehicle.engaged, 10.0, "autonomy disengaged")
                t_off = time.time()
                wait_for_text(page, "Autonomy off", 30.0)

                def neutral_again():
                    msgs = _tlog(tlog)
                    sent = [_sticks(m) for m in _of(msgs, "MANUAL_CONTROL", sysid=gcs_sysid, since=t_off)]
                    pwm = [_servos(m) for m in _of(msgs, "SERVO_OUTPUT_RAW", sysid=vehicle_sysid, since=t_off + 0.5)]
                    return (
                        len(sent) >= 10
                        and all(s == (0, 0, 500, 0) for s in sent)
                        and pwm
                        and all(all(p == NEUTRAL_PWM for p in row) for row in pwm[-3:])
                    )

                wait_until(neutral_again, 30.0, "neutral sticks sent and the vehicle's thrusters at neutral")
                assert vehicle.mavlink.status().armed  # disengaging does not disarm
                page.screenshot(path=str(tmp_path / "live.png"))
        finally:
            app.close()
