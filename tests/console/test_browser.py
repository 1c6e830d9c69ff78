"""The console in a real browser (Debian's chromium driven by Playwright), on the real session.

One console and one browser serve every test of this module, in order: connect, the views
update, the masked passcode field, observer vs pilot, the threshold slider, e-stop, the record
and fsync toggles, measuring piers; screenshots are taken on the way
(``TILTSCAN_UPDATE_SCREENSHOT=1`` writes them to the README's ``docs/images/console*.png``)."""

import math
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("playwright.sync_api")

from console.access import Access
from console.browser import wait_until
from console.session import Session
from sim.scenario import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.serial]
# The README's screenshot is refreshed only on request, so a test run leaves the tree as it was.
UPDATE_SCREENSHOT = os.environ.get("TILTSCAN_UPDATE_SCREENSHOT") == "1"
README_SCREENSHOT = Path(__file__).resolve().parents[2] / "docs" / "images" / "console.png"


PASSCODE = "reef-pilot-7"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    return tmp_path_factory.mktemp("browser") / "ws"


@pytest.fixture(scope="module")
def console(chromium_console, workspace):
    with chromium_console(Session(load_scenario("pool"), workspace=workspace), passcode=PASSCODE) as served:
        yield served


class _Clock:
    """Seconds that only move when a test moves them (for the wait after a wrong passcode)."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _passcode_field(page):
    return page.locator("label", has_text=re.compile("^passcode$")).locator("xpath=ancestor::div[2]//input")


def _status(page) -> str:
    return page.locator("text=failsafe:").first.locator("xpath=ancestor::div[1]").inner_text()


def _number(status: str, word: str) -> int:
    after = status.split(word, 1)[1].split()
    return int(after[0])


def _sonar_src(page) -> str:
    srcs = page.eval_on_selector_all(
        "img", "els => els.map(e => e.src).filter(s => s.startsWith('blob:') || s.startsWith('data:image/jpeg'))"
    )
    return srcs[0] if srcs else ""


def _pilot(page) -> None:
    """Unlock the pilot's controls on ``page`` unless they already are (an earlier test of the
    module may have done it), so that each test also runs alone."""
    strip = page.get_by_text(re.compile("controls unlocked|watching: controls are read-only")).first
    strip.wait_for(timeout=60_000)
    if "controls unlocked" in strip.inner_text():
        return
    _passcode_field(page).fill(PASSCODE)
    page.get_by_text("Unlock pilot").click()
    wait_until(lambda: "controls unlocked" in strip.inner_text(), 15, "the pilot's controls unlocked")


def test_the_page_connects_and_shows_the_observer_role(console):
    app, page = console
    page.wait_for_selector("text=EMERGENCY STOP", timeout=60_000)
    page.wait_for_selector(
        "text=watching: controls are read-only", timeout=30_000
    )  # the pilot strip is redrawn with each publish: on a loaded machine it may take a while
    assert len(app.panels()) == 1


def test_the_sonar_image_and_the_cloud_appear_and_update(console, tmp_path):
    app, page = console
    first = wait_until(lambda: _sonar_src(page), 30, "the sonar image")
    wait_until(lambda: _sonar_src(page) not in ("", first), 10, "a new sonar image")
    points0 = wait_until(lambda: _number(_status(page), "points") or None, 30, "cloud points in the status")
    drawn0 = app.scene.points_drawn
    wait_until(lambda: _number(_status(page), "points") > points0, 20, "the cloud to grow")
    assert drawn0 > 0
    wait_until(lambda: app.scene.points_drawn > drawn0, 20, "new cloud chunks drawn in the scene")
    _close_notifications(page)  # chromium's software-WebGL notice
    page.wait_for_timeout(500)
    shot = README_SCREENSHOT if UPDATE_SCREENSHOT else tmp_path / "console.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000


def test_the_passcode_field_shows_discs_not_the_characters(console):
    app, page = console
    field = _passcode_field(page)
    masks = page.eval_on_selector_all("input", "els => els.map(e => getComputedStyle(e).webkitTextSecurity)")
    assert field.evaluate("e => getComputedStyle(e).webkitTextSecurity") == "disc"
    assert masks.count("disc") == 1 and len(masks) > 10  # that field only: the others show their values

    def shot(text: str) -> tuple[dict, bytes]:
        field.fill(text)
        page.wait_for_timeout(300)  # a frame or two with the new text
        box = field.bounding_box()
        return box, page.screenshot(clip=box)

    def shots() -> tuple[bytes, bytes]:
        """The field with two different texts of one length, at the same place on the page (the
        status above it may wrap to another line count while the page updates: then again)."""
        for _ in range(5):
            (box1, wide), (box2, narrow) = shot("MWMWMWMWMWMW"), shot("il.il.il.il.")
            if box1 == box2:
                return wide, narrow
        raise AssertionError("the passcode field kept moving")

    wide, narrow = shots()
    assert wide == narrow  # twelve discs either way: what is typed does not show
    field.evaluate("e => e.style.setProperty('-webkit-text-security', 'none')")
    wide, narrow = shots()
    assert wide != narrow  # the same check sees the text once the mask is off
    field.evaluate("e => e.style.removeProperty('-webkit-text-security')")
    field.fill("")
    wait_until(lambda: all(p.passcode.value == "" for p in app.panels()), 10, "the field cleared on the server")


def test_an_observer_cannot_change_a_parameter_and_a_pilot_can(console):
    app, page = console
    clock = _Clock()
    app.access = Access(host="127.0.0.1", passcode=PASSCODE, clock=clock)  # the same rules, a stepped clock
    slider = page.locator("[role=slider]").first
    assert slider.get_attribute("aria-valuemax") == "255"  # the threshold I_th, first of the tuning
    assert slider.get_attribute("aria-disabled") == "true"
    slider.focus()
    page.keyboard.press("End")
    time.sleep(1.0)
    assert app.session.config.frontier.threshold == 180
    _passcode_field(page).fill("wrong-guess")
    page.get_by_text("Unlock pilot").click()
    page.wait_for_selector("text=Wrong passcode", timeout=10_000)
    assert slider.get_attribute("aria-disabled") == "true"
    _passcode_field(page).fill(PASSCODE)  # at once: within the wait, so not even compared
    page.get_by_text("Unlock pilot").click()
    page.wait_for_selector("text=wait 1 s before the next attempt", timeout=10_000)
    assert slider.get_attribute("aria-disabled") == "true" and app.access.comparisons == 1
    clock.t += 1.0
    _passcode_field(page).fill(PASSCODE)
    page.get_by_text("Unlock pilot").click()
    page.wait_for_selector("text=controls unlocked", timeout=10_000)
    wait_until(lambda: slider.get_attribute("aria-disabled") == "false", 10, "the slider to be enabled")


def test_moving_the_threshold_slider_changes_the_frontier_count(console):
    app, page = console
    _pilot(page)
    counts = []
    for _ in range(10):
        counts.append(_number(_status(page), "frontier"))
        time.sleep(0.3)
    assert max(counts) > 5, counts  # the pool's walls and pillars give frontier points at I_th 180
    slider = page.locator("[role=slider]").first
    slider.focus()
    page.keyboard.press("End")
    wait_until(lambda: app.session.config.frontier.threshold == 255, 10, "threshold 255 in the session")
    wait_until(lambda: app.session.autonomy.config.frontier.threshold == 255, 10, "threshold 255 in the autonomy")

    def fallen():
        count = _number(_status(page), "frontier")
        return (count,) if count < min(counts) else None  # a tuple, so that a count of 0 is truthy

    (after,) = wait_until(fallen, 15, "the frontier count to fall below what it was at I_th 180")
    assert after < min(counts) <= max(counts)
    page.keyboard.press("Home")
    wait_until(lambda: app.session.config.frontier.threshold == 0, 10, "threshold 0")
    # back to the default for the following tests: at 0 the nearest grey is an echo, the map
    # closes around the vehicle and every replan fails
    app.session.commands.set_param("frontier.threshold", 180, role="pilot")
    wait_until(lambda: slider.get_attribute("aria-valuenow") == "180", 10, "the slider back at 180")


def test_emergency_stop_holds_the_vehicle(console):
    app, page = console
    page.get_by_text("EMERGENCY STOP").click()
    wait_until(lambda: app.session.autonomy.emergency_stop, 5, "the stop to reach the autonomy")
    wait_until(lambda: "E-STOP" in _status(page), 10, "E-STOP in the status")
    # the MPC brakes the vehicle to the point where the stop began, and keeps it there
    wait_until(lambda: float(np.linalg.norm(app.session.vehicle.truth().state[6:9])) < 0.05, 20, "the vehicle to stop")
    p0 = app.session.vehicle.truth().state[0:3].copy()
    t0 = app.session.vehicle.time_s
    wait_until(lambda: app.session.vehicle.time_s > t0 + 3.0, 15, "3 s of sim time")
    moved = float(np.linalg.norm(app.session.vehicle.truth().state[0:3] - p0))
    assert moved < 0.25, moved
    assert math.isfinite(app.session.tick_stats()["max_ms"])


def test_the_record_toggle_records_the_session_to_a_file(console, workspace):
    from core.io.reader import check_recording

    app, page = console
    _pilot(page)
    path = workspace / "recordings" / "from_the_browser.mcap"
    page.get_by_text("Recording", exact=True).first.click()  # open the folder
    field = page.locator("label", has_text="recording file").locator("xpath=ancestor::div[2]//input")
    field.fill("recordings/from_the_browser.mcap")
    wait_until(lambda: page.get_by_label("Record", exact=True).is_visible(), 10, "the Record toggle")
    page.get_by_label("Record", exact=True).check()
    wait_until(lambda: f"REC {path}" in _status(page), 20, "REC and the file in the status")
    t0 = app.session.vehicle.time_s
    wait_until(lambda: app.session.vehicle.time_s > t0 + 2.0, 20, "2 s of recorded time")
    page.get_by_label("Record", exact=True).uncheck()
    wait_until(lambda: "last recording" in _status(page), 20, "the recording to be closed")
    report = check_recording(path)
    assert report["complete"] and report["messages_by_topic"]["/sonar/frame"] > 0


def _close_notifications(page) -> None:
    """Close every notification on screen by its close button (clicked in the page, all at once:
    a button that leaves meanwhile, closed or auto-closed, is not waited on)."""
    page.eval_on_selector_all(".mantine-Notification-closeButton", "els => els.forEach((e) => e.click())")


def _notification(page, title: str) -> str:
    """The text of the newest notification titled ``title`` (waited for), which is then closed."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    note = page.locator(".mantine-Notification-root", has_text=title).last
    try:
        note.wait_for(timeout=10_000)
    except PlaywrightTimeout:
        shown = [t.replace("\n", " | ") for t in page.locator(".mantine-Notification-root").all_inner_texts()]
        raise AssertionError(f"no {title!r} notification within 10 s; on screen: {shown}") from None
    text = note.inner_text()

    def closed() -> bool:
        # Close what is on screen, then take the pointer off the notifications: a hovered one
        # pauses its auto-close, and one queued behind the on-screen limit shows only when a
        # place frees, so a single round of clicks is not always enough.
        _close_notifications(page)
        page.mouse.move(1, 1)
        return page.locator(".mantine-Notification-root", has_text=title).count() == 0

    wait_until(closed, 20, f"{title!r} closed", poll_s=0.5)
    return text


def test_save_config_stays_in_the_workspace_and_asks_before_replacing(console, workspace):
    from console.ui.alerts import ALERT_TOASTS
    from core.config import load_config

    app, page = console
    _pilot(page)
    s = app.session
    # a burst of alerts first (a heading is refused while a mission is flown): the page shows
    # only the newest few, so the answers to the pilot's clicks below are not queued behind them
    s.commands.set_waypoints([s.scenario.waypoints_m[-1]], role="pilot")
    cursor = s.alerts_since(0)[1]
    for _ in range(3 * ALERT_TOASTS):
        s.commands.set_hold_heading(90.0, role="pilot")
    wait_until(lambda: sum(a.title == "Heading" for a in s.alerts_since(cursor)[0]) == 3 * ALERT_TOASTS, 20, "alerts")
    headings = page.locator(".mantine-Notification-root", has_text="Heading (")
    wait_until(lambda: headings.count() >= 2, 10, "the burst on the page")
    page.wait_for_timeout(1000)  # the whole burst has reached the page
    assert headings.count() <= ALERT_TOASTS
    field = page.locator("label", has_text="config file").locator("xpath=ancestor::div[2]//input")
    if not field.is_visible():  # open the folder (a rerun finds it open, and its file saved)
        page.get_by_text("Scenario", exact=True).first.click()
    (workspace / "configs" / "mine.toml").unlink(missing_ok=True)
    save = page.get_by_role("button", name="Save config")
    outside = workspace.parent / "x.toml"
    field.fill("../x.toml")
    field.press("Tab")
    wait_until(lambda: any(p.save_path.value == "../x.toml" for p in app.panels()), 10, "the name in the panel")
    save.click()
    text = _notification(page, "Refused")
    assert "'../x.toml' is outside the workspace" in text and str(workspace) in text
    assert not outside.exists()

    field.fill("configs/mine.toml")
    field.press("Tab")
    wait_until(lambda: any(p.save_path.value == "configs/mine.toml" for p in app.panels()), 10, "the name")
    save.click()
    assert "configs/mine.toml" in _notification(page, "Config saved")
    saved = workspace / "configs" / "mine.toml"
    first = saved.read_text()
    assert load_config(saved) == app.session.config
    saved.write_text(first + "# the pilot's own notes\n")
    save.click()  # again: the file exists now
    text = _notification(page, "File exists")
    assert "configs/mine.toml exists already" in text and "tick 'overwrite config'" in text
    assert saved.read_text().endswith("# the pilot's own notes\n")  # untouched
    page.get_by_label("overwrite config", exact=True).check()
    wait_until(lambda: any(p.save_overwrite.value for p in app.panels()), 10, "the confirmation in the panel")
    save.click()
    _notification(page, "Config saved")
    assert saved.read_text() == first  # replaced
    wait_until(lambda: not page.get_by_label("overwrite config", exact=True).is_checked(), 10, "the box unticked")
    assert sorted(p.name for p in workspace.parent.iterdir()) == ["ws"]
    page.get_by_text("Scenario", exact=True).first.click()  # fold it again


def test_the_fsync_toggle_sets_whether_recordings_sync_each_chunk(console):
    app, page = console
    _pilot(page)
    toggle = page.get_by_label("fsync each chunk", exact=True)
    if not toggle.is_visible():
        page.get_by_text("Recording", exact=True).first.click()  # open the folder
    wait_until(toggle.is_visible, 10, "the fsync toggle")
    assert app.session.commands.recording_fsync is False
    toggle.check()
    wait_until(lambda: app.session.commands.recording_fsync is True, 10, "fsync on in the session")
    toggle.uncheck()
    wait_until(lambda: app.session.commands.recording_fsync is False, 10, "fsync off again")


def test_measure_piers_fits_and_draws_the_cylinders(console, tmp_path):
    app, page = console
    _pilot(page)
    s = app.session
    generation = s.scenario_generation
    s.commands.switch_scenario("piers", role="pilot")  # the set-up, through the session; the feature, through the page
    # the new vehicle in place (the name changes before it is built, while the old one still runs)
    wait_until(lambda: s.scenario_generation > generation and s.scenario.name == "piers", 10, "the piers scenario")
    s.commands.set_speed(math.inf, role="pilot")
    wait_until(lambda: s.vehicle.time_s > 12.0, 60, "12 s of sim time (more than one sweep)")
    s.commands.set_speed(1.0, role="pilot")
    page.get_by_role("button", name="Measure piers").click()
    wait_until(lambda: s.structures is not None, 30, "the measurement")
    found = s.structures["structures"]
    assert found and any(st["error_m"] is not None and st["error_m"] < 0.1 for st in found), found
    wait_until(lambda: page.get_by_text("true [m]").count() > 0, 15, "the table of fits in the panel")
    wait_until(
        lambda: len(app.scene._groups["structures"]) == 2 * len(found),
        15,
        "a cylinder and a label per fit in the scene",
    )

    # turn in place to pier III (39.4 deg from the station), sweep it, measure again: two piers
    page.get_by_text("Mission", exact=True).first.click()  # open the folder
    field = page.locator("label", has_text="hold heading").locator("xpath=ancestor::div[2]//input")
    field.fill("39")
    field.press("Tab")
    wait_until(
        lambda: abs(math.degrees(s.autonomy.mission.hold_yaw_rad) - 39.0) < 1e-6, 10, "the heading in the autonomy"
    )
    t0 = s.vehicle.time_s
    s.commands.set_speed(math.inf, role="pilot")
    wait_until(lambda: s.vehicle.time_s > t0 + 15.0, 60, "15 s more of sim time")
    s.commands.set_speed(1.0, role="pilot")
    version = s.structures_version
    page.get_by_role("button", name="Measure piers").click()
    wait_until(lambda: s.structures_version > version, 30, "the second measurement")
    found = s.structures["structures"]
    assert len(found) == 2 and all(st["error_m"] < 0.1 for st in found), found
    wait_until(lambda: page.get_by_text("spacings [m]").count() > 0, 15, "the spacing in the panel")
    wait_until(lambda: len(app.scene._groups["structures"]) == 4, 15, "both fits in the scene")

    for panel in app.panels():  # a view of the measured piers, for the README
        panel.client.camera.position = (-3.0, -13.0, 2.5)
        panel.client.camera.look_at = (3.5, 0.0, -4.0)
    page.get_by_text("Mission", exact=True).first.click()  # fold what this and earlier tests opened
    page.get_by_text("Recording", exact=True).first.click()
    page.get_by_text("Perception", exact=True).first.click()
    _close_notifications(page)  # a clear view for the screenshot
    toasts = page.locator(".mantine-Notification-root")
    wait_until(lambda: toasts.count() == 0 or _close_notifications(page), 15, "no notifications on screen")
    page.get_by_text("spacings [m]").first.scroll_into_view_if_needed()
    page.wait_for_timeout(1000)
    shot = README_SCREENSHOT.with_name("console_piers.png") if UPDATE_SCREENSHOT else tmp_path / "console_piers.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000
