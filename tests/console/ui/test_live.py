"""The live panel's text and the two-click confirmation of the pilot's actions."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from console.ui.live import CONFIRM_S, Confirmation, live_markdown, number, text

LIVE = {
    "engaged": False,
    "reason": "not engaged",
    "blockers": ["the vehicle is disarmed", "no sonar pings"],
    "link": {
        "connected": True,
        "heartbeat_age_s": 0.42,
        "armed": False,
        "mode": "MANUAL",
        "system_status": "STANDBY",
        "rates_hz": {"HEARTBEAT": 1.0, "ATTITUDE": 19.96},
        "received": 1200,
        "drops": 3,
        "bad": {"foreign_system": 2, "non_finite": 0},
        "depth_m": 2.345,
        "heading_deg": 271.4,
        "battery_v": 15.83,
        "battery_pct": 76.0,
        "pilot_gain": 0.5,
        "cam_tilt_deg": -12.0,
        "last_ack": ["MAV_CMD_COMPONENT_ARM_DISARM", "MAV_RESULT_ACCEPTED"],
    },
    "sonar": {
        "connected": True,
        "pings": 321,
        "last_ping_s": 10.0,
        "rate_hz": 9.87,
        "reconnects": 1,
        "bad": {"wrong_id": 4},
        "part_number": 1032,
        "device_ip": "192.168.2.10",
    },
    "sonar_age_s": 0.08,
    "commands": 55,
    "saturated": 2,
}


def test_the_panel_shows_the_link_the_vehicle_the_sonar_and_why_autonomy_is_off():
    md = live_markdown(LIVE)
    for shown in (
        "**Autonomy off** · not engaged · engage blocked by: the vehicle is disarmed; no sonar pings",
        "link up · heartbeat 0.4 s ago · disarmed · mode MANUAL · state STANDBY",
        "depth 2.35 m · heading 271 ° · battery 15.8 V (76 %) · pilot gain 0.50 · tilt -12 °",
        "1200 received · 3 drops · bad input: foreign\\_system 2 · last ack: MAV\\_CMD\\_COMPONENT\\_ARM\\_DISARM "
        "MAV\\_RESULT\\_ACCEPTED",
        "rates · ATTITUDE 20.0, HEARTBEAT 1.0 Hz",
        "**Sonar** · connected · 9.9 pings/s · last ping 0.1 s ago · 321 pings · 1 reconnects · bad input: "
        "wrong\\_id 4 · part 1032 at 192.168.2.10",
        "thrust commands 55 · saturated 2",
    ):
        assert shown in md
    engaged = live_markdown({**LIVE, "engaged": True, "blockers": [], "link": {**LIVE["link"], "armed": True}})
    assert "**Autonomy ENGAGED**" in engaged and "**ARMED**" in engaged


def test_missing_and_non_finite_values_show_as_a_dash():
    link = dict.fromkeys(LIVE["link"], math.nan)
    link.update(connected=None, armed="yes", mode=None, rates_hz={"ATTITUDE": math.inf}, bad="lots", last_ack=7)
    md = live_markdown({"engaged": None, "link": link, "sonar": {"rate_hz": -math.inf, "pings": True}})
    assert "nan" not in md.lower() and "inf" not in md.lower() and "True" not in md
    assert "depth - · heading - · battery - · pilot gain - · tilt -" in md
    assert "- · heartbeat - · - · mode - · state -" in md
    assert "rates · ATTITUDE - Hz" in md
    assert "**Sonar** · - · - · last ping - · - pings · - reconnects · bad input: -" in md
    assert live_markdown(None) == "**Live link** · waiting for the first status"
    assert (
        live_markdown({"error": "status: RuntimeError: gone"})
        == "**Live link** · status unreadable: status: RuntimeError: gone"
    )


def test_a_heartbeat_never_seen_says_so():
    md = live_markdown({**LIVE, "link": {**LIVE["link"], "heartbeat_age_s": None, "connected": False}})
    assert "LINK DOWN · heartbeat never" in md


json_like = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=20,
)


@given(
    st.dictionaries(
        st.sampled_from(["engaged", "reason", "blockers", "link", "sonar", "sonar_age_s", "commands", "saturated"]),
        json_like,
    ),
    st.dictionaries(st.sampled_from(list(LIVE["link"])), json_like),
    st.dictionaries(st.sampled_from(list(LIVE["sonar"])), json_like),
)
def test_any_values_at_all_give_text_and_never_raise(top, link, sonar):
    for live in (top, {**top, "link": link, "sonar": sonar}):
        md = live_markdown(live)
        assert isinstance(md, str) and md


def test_text_from_the_vehicle_is_escaped_and_cut_short():
    assert text("<img src=x onerror=alert(1)>") == "&lt;img src=x onerror=alert\\(1\\)\\>"
    assert text("**bold** [link](http://x)") == "\\*\\*bold\\*\\* \\[link\\]\\(http://x\\)"
    assert text("line\nbreak\ttab") == "line break tab"
    assert len(text("x" * 500)) == 80 and text("x" * 500).endswith("…")
    assert text(None) == text("") == text("   ") == "-"


@pytest.mark.parametrize("bad", [None, math.nan, math.inf, -math.inf, True, "3.0", [1.0], object()])
def test_numbers_that_are_not_finite_reals_show_as_a_dash(bad):
    assert number(bad, ".2f", "m") == "-"


def test_numbers():
    assert number(2.345, ".2f", "m") == "2.35 m" and number(3, "d") == "3" and number(3.5, "d") == "-"


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_a_confirmation_needs_a_second_click_within_its_window():
    clock = _Clock()
    c = Confirmation(clock=clock)
    assert c.window_s == CONFIRM_S
    assert not c.press() and c.pending  # the first click asks
    clock.t += CONFIRM_S - 0.01
    assert c.press() and not c.pending  # the second confirms, and the wait is over
    assert not c.press()  # a third click is a new first one
    clock.t += CONFIRM_S + 0.01
    assert not c.pending and c.lapse() and not c.lapse()  # ran out: once
    assert not c.press()  # a click after the window starts again
    c.cancel()
    assert not c.pending and not c.press()


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_a_confirmation_window_must_be_finite_and_positive(bad):
    with pytest.raises(ValueError, match="window_s: must be finite and > 0"):
        Confirmation(window_s=bad)
