"""The console in live mode, in a real browser (Debian's chromium driven by Playwright), against the
real emulator (``tiltscan emulate`` in a subprocess: ArduSub over MAVLink and an Oculus over TCP,
on loopback): the pilot arms, sets the mode, engages and disengages, each of the first three
confirmed by a second click. What the vehicle did is read from the raw MAVLink both ways (the
console's link records a .tlog): the vehicle's HEARTBEAT says armed, its SERVO_OUTPUT_RAW and our
MANUAL_CONTROL leave neutral while engaged and come back to it after."""

import re
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

pytest.importorskip("playwright.sync_api")

from console.browser import free_port, open_chromium, wait_for_text, wait_until
from console.live_bench import free_udp_port
from console.session import Session
from core.io.live import open_live_vehicle
from sim.emulator.process import start_emulator
from sim.scenario import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.serial]

ARMED_FLAG = mav.MAV_MODE_FLAG_SAFETY_ARMED
ARM_DISARM = mav.MAV_CMD_COMPONENT_ARM_DISARM
NEUTRAL_PWM = 1500
CONFIRM_WAIT_S = 20.0


@pytest.fixture
def emulator(tmp_path):
    """``tiltscan emulate`` sending MAVLink to a free loopback port (``.topside_port``) with its
    Oculus on another; stopped after."""
    port = free_udp_port()
    emu = start_emulator(mavlink_url=f"udpout:127.0.0.1:{port}", report_path=tmp_path / "truth.json")
    emu.topside_port = port
    yield emu
    if emu.alive():
        emu.stop()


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


def test_arm_engage_and_disengage_in_live_mode_each_confirmed_by_a_second_click(emulator, tmp_path):
    scenario = load_scenario("pool")
    config = scenario.mission_config()
    vehicle_sysid = config.live.vehicle_system_id
    gcs_sysid = config.live.gcs_system_id
    vehicle = open_live_vehicle(f"mavlink:udpin:127.0.0.1:{emulator.topside_port}", emulator.sonar_address, config)
    tlog = tmp_path / "link.tlog"
    vehicle.mavlink.record_tlog(tlog)
    session = Session(scenario, live_vehicle=vehicle, workspace=tmp_path / "ws")
    from console.app import ConsoleApp

    try:
        # a click's round trip takes seconds on this loaded 2-core machine (the loop, the emulator and
        # a software-rendered page share it): a longer wait for the confirming click than a pilot's
        app = ConsoleApp(session, host="127.0.0.1", port=free_port(), confirm_s=CONFIRM_WAIT_S)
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
                return any(s != (0, 0, 500, 0) for s in sent) and any(any(p != NEUTRAL_PWM for p in row) for row in pwm)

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
