"""The pilot's screen in a real browser (Debian's chromium driven by Playwright), on the real
session: the emergency stop in view at 1000 and 700 px and while the panel scrolls, its state,
the readouts, the legend and the depth colour bar, the alert history, the plots' time axis read
back from uPlot against the sim time in the status, and the inflated-cells layer following a
change of the inflation made in the page.

One console (with a passcode, so that the first client is an observer) serves every test of this
module, in order."""

import math
import re

import pytest

pytest.importorskip("playwright.sync_api")

from console.browser import wait_until
from console.session import Session
from console.session.series import SERIES_WINDOW_S
from console.ui.readouts import NO_VALUE
from console.ui.scene import LEGEND
from sim.scenario import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.serial]
PASSCODE = "reef-pilot-7"
TIMEOUT_MS = 120_000  # two cores shared with other work: generous, and never a measured time


@pytest.fixture(scope="module")
def console(chromium_console, tmp_path_factory):
    session = Session(load_scenario("pool"), workspace=tmp_path_factory.mktemp("screen") / "ws")
    with chromium_console(session, passcode=PASSCODE) as (app, page):
        page.set_default_timeout(TIMEOUT_MS)
        page.wait_for_selector("text=EMERGENCY STOP", timeout=TIMEOUT_MS)
        yield app, page


def _sim_time(page) -> float:
    status = page.locator("text=/realtime \\d/").first.locator("xpath=ancestor::div[1]").inner_text()
    return float(re.search(r"sim (-?\d+\.\d) s", status).group(1))


def _stop_button(page):
    return page.locator("button", has_text="EMERGENCY STOP")


def _in_view_and_on_top(page, locator, height_px: int) -> bool:
    """The element lies wholly inside the viewport, and a click at its centre lands on it."""
    box = locator.bounding_box()
    if box is None or box["y"] < 0 or box["y"] + box["height"] > height_px:
        return False
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    return page.evaluate(
        "([x, y, text]) => { const e = document.elementFromPoint(x, y); const b = e && e.closest('button');"
        " return !!b && b.textContent.includes(text); }",
        [cx, cy, "EMERGENCY STOP"],
    )


def _scroll_panel_to_end(page) -> int:
    """Scroll the control panel to its end; returns how far it scrolled [px]."""
    return page.evaluate(
        "() => { let most = 0; for (const v of document.querySelectorAll('.mantine-ScrollArea-viewport')) {"
        " v.scrollTop = v.scrollHeight; most = Math.max(most, v.scrollTop); } return most; }"
    )


def _strip_box(page) -> dict:
    return page.evaluate(
        "() => { const r = document.querySelector('[data-pilot-strip]').getBoundingClientRect();"
        " return {top: r.top, bottom: r.bottom}; }"
    )


def _readouts(page) -> dict[str, str]:
    return page.evaluate(
        "() => Object.fromEntries([...document.querySelectorAll('[data-readout]')]"
        ".map(e => [e.dataset.readout, e.textContent]))"
    )


def _axes(page) -> list[dict]:
    """Every plot's x range and its x data's ends, read from the uPlot charts in the page."""
    return page.evaluate(
        "() => Object.values((window.__viserTestpoints || {}).uplots || {}).map(p => { const x = p.chart.data[0];"
        " return {min: p.chart.scales.x.min, max: p.chart.scales.x.max, n: x.length,"
        " first: x.length ? x[0] : null, last: x.length ? x[x.length - 1] : null}; })"
    )


def _axes_at(page, t_s: float) -> list[dict] | None:
    """The four plots' axes when each shows exactly [t - window, t] of the status's time ``t_s``
    (shown to 0.1 s) with its data inside, else None."""
    axes = _axes(page)
    if len(axes) != 4:
        return None
    for a in axes:
        if a["max"] is None or abs(a["max"] - t_s) > 0.051 or abs(a["max"] - a["min"] - SERIES_WINDOW_S) > 1e-6:
            return None
        if a["n"] and not (a["min"] - 1e-9 <= a["first"] and a["last"] <= a["max"] + 1e-9):
            return None
    return axes


def test_the_emergency_stop_is_in_view_at_1000_and_700_px_and_while_the_panel_scrolls(console):
    _app, page = console
    width = page.viewport_size["width"]
    try:
        for height in (1000, 700):  # the same page resized, as a pilot's window is
            page.set_viewport_size({"width": width, "height": height})
            stop = _stop_button(page)
            wait_until(lambda: _stop_button(page).count() == 1, 60, f"the stop at {height} px")
            assert stop.is_disabled()  # an observer's: shown, not usable
            wait_until(
                lambda h=height: _in_view_and_on_top(page, _stop_button(page), h), 30, f"the stop in view at {height}"
            )
            strip = _strip_box(page)
            assert strip["top"] >= stop.bounding_box()["y"] and strip["bottom"] <= height
            assert _scroll_panel_to_end(page) > 200  # the panel is much taller than the screen ...
            page.wait_for_timeout(300)
            assert _in_view_and_on_top(page, stop, height), f"the stop scrolled away at {height} px"  # ... it stays
            strip = _strip_box(page)
            box = stop.bounding_box()
            assert box["y"] + box["height"] <= strip["top"] + 1 and strip["bottom"] <= height  # and the strip below it
    finally:
        page.set_viewport_size({"width": width, "height": 1000})


def _unlock_pilot(page) -> None:
    if not _stop_button(page).is_disabled():
        return
    page.locator("input.mantine-TextInput-input").filter(
        has=page.locator("xpath=self::*[not(@value)] | self::*[@value='']")
    ).first.fill(PASSCODE)
    page.get_by_text("Unlock pilot").click()
    wait_until(lambda: not _stop_button(page).is_disabled(), 60, "the stop enabled for the pilot")


def test_the_stop_state_is_obvious_and_the_alert_history_lists_it(console):
    app, page = console
    _unlock_pilot(page)
    assert page.locator("[data-estop=released]").count() == 1 and page.locator("[data-estop=engaged]").count() == 0
    _stop_button(page).click()
    page.wait_for_selector("[data-estop=engaged]", timeout=TIMEOUT_MS)
    assert "E-STOP ENGAGED" in page.locator("[data-pilot-strip]").inner_text()
    page.wait_for_selector("button:has-text('Release stop · resume the mission')", timeout=TIMEOUT_MS)
    stop_alert = next(a for a in app.session.alerts_since(0)[0] if a.title == "Emergency stop")
    row = page.locator("[data-alert-history] tr", has_text="Emergency stop")
    wait_until(lambda: row.count() == 1, 30, "the stop in the alert history")
    assert row.get_attribute("data-alert-level") == "error" and f"{stop_alert.t_s:.1f} s" in row.inner_text()
    page.get_by_text("Release stop · resume the mission").click()
    page.wait_for_selector("[data-estop=released]", timeout=TIMEOUT_MS)
    wait_until(lambda: page.locator("[data-alert-history] tr", has_text="Stop released").count() == 1, 30, "release")
    history = page.locator("[data-alert-history] tr").all_inner_texts()
    released = next(i for i, h in enumerate(history) if "Stop released" in h)
    assert released < next(i for i, h in enumerate(history) if "Emergency stop" in h)  # newest first


def test_the_readouts_show_the_numbers_of_the_vehicle_drawn(console):
    app, page = console
    app.session.commands.set_speed(0.0, role="pilot")  # a still vehicle: the page must show this snapshot's values
    wait_until(lambda: app.session.snapshot.paused, 30, "the pause")

    def agree():
        snap = app.session.snapshot
        shown = _readouts(page)
        s = snap.vehicle_state
        want = {
            "depth_m": f"{-s[2]:.2f}",
            "heading_deg": f"{math.degrees(s[5]) % 360.0:.0f}",
            "speed_m_s": f"{math.sqrt(s[6] ** 2 + s[7] ** 2 + s[8] ** 2):.2f}",
        }
        return shown if all(shown.get(k) == v for k, v in want.items()) else None

    shown = wait_until(agree, 30, "the readouts of the paused vehicle")
    for key in ("depth_m", "heading_deg", "speed_m_s"):
        assert math.isfinite(float(shown[key]))
    assert shown["altitude_m"] == NO_VALUE  # the pool's depth filter keeps the floor out of the map
    label = page.locator("[data-readout=altitude_m]").locator("xpath=..").get_attribute("title")
    assert "median height" in label  # how it is found is said where it is read
    app.session.commands.set_speed(1.0, role="pilot")


def test_the_legend_and_the_depth_colour_bar_are_in_the_panel(console):
    _app, page = console
    keys = page.eval_on_selector_all("[data-legend]", "els => els.map(e => e.dataset.legend)")
    assert keys == [key for key, _, _ in LEGEND]
    bar = page.locator("[data-colour-bar]")
    assert bar.get_attribute("data-depth-min-m") == "0" and bar.get_attribute("data-depth-max-m") == "10"
    assert "10 m" in bar.inner_text() and "depth below the surface" in bar.inner_text()


def test_the_plots_axis_is_the_last_30_s_of_sim_time_also_after_a_reset(console):
    app, page = console
    s = app.session
    wait_until(lambda: _sim_time(page) > 5.0, 120, "5 s of sim time")
    # while it runs: the axis ends at the sim time (it is sent twice a second, the status ten times)
    axes = wait_until(lambda: (a := _axes(page)) and len(a) == 4 and a, 60, "four plots")
    t = _sim_time(page)
    assert all(t - 3.0 <= a["max"] <= t + 0.051 and abs(a["max"] - a["min"] - SERIES_WINDOW_S) < 1e-6 for a in axes)
    s.commands.set_speed(0.0, role="pilot")
    wait_until(lambda: _axes_at(page, _sim_time(page)), 60, "the axis at the paused sim time")
    s.commands.reset(role="pilot")  # paused: the new run waits at its start
    wait_until(lambda: _sim_time(page) < 1.0, 60, "the reset in the status")
    axes = wait_until(lambda: _axes_at(page, _sim_time(page)), 60, "the new run's window")
    assert all(a["max"] < 1.0 for a in axes)  # not the old run's times
    s.commands.set_speed(1.0, role="pilot")
    wait_until(lambda: _sim_time(page) > 3.0, 120, "3 s of the new run")
    s.commands.set_speed(0.0, role="pilot")
    axes = wait_until(lambda: _axes_at(page, _sim_time(page)), 60, "the axis 3 s into the new run")
    assert all(a["n"] > 10 and a["first"] < 1.0 for a in axes)  # the new run's samples, from its start
    s.commands.set_speed(1.0, role="pilot")


def test_a_change_of_the_inflation_in_the_page_shows_in_the_scene(console):
    app, page = console
    s = app.session
    _unlock_pilot(page)
    wait_until(lambda: app.scene.inflated_cells is not None and len(app.scene.inflated_cells) > 0, 60, "the layer")
    page.get_by_text("Planner", exact=True).first.click()  # open the folder
    field = page.locator("label", has_text="inflation").locator("xpath=ancestor::div[2]//input").last
    counts = {}
    s.commands.set_speed(0.0, role="pilot")  # (nearly) the same map for both: one tick between them
    for value in (1.0, 1.5):
        field.fill(f"{value}")
        field.press("Enter")
        wait_until(lambda v=value: s.config.planner.inflation_m == v, 60, f"inflation {value} in the session")
        s.commands.step_once(role="pilot")  # the planner applies it at its next step
        wait_until(lambda v=value: s.autonomy.planner.config.inflation_m == v, 60, f"inflation {value} in the planner")
        wait_until(
            lambda v=value: (
                app.session.snapshot.inflated.inflation_m == v
                and app.scene.inflated_cells is not None
                and len(app.scene.inflated_cells) == len(app.session.snapshot.inflated.points_m)
            ),
            60,
            f"the layer drawn at {value} m",
        )
        counts[value] = len(app.scene.inflated_cells)
    assert counts[1.5] > counts[1.0]
    toggle = page.get_by_label("inflated occupancy")  # in the View folder, open from the start
    toggle.scroll_into_view_if_needed()
    toggle.uncheck()
    wait_until(lambda: app.scene.inflated_cells is None, 30, "the layer hidden")
    toggle.check()
    wait_until(lambda: app.scene.inflated_cells is not None, 30, "the layer shown again")
    s.commands.set_speed(1.0, role="pilot")
