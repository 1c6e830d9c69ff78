"""The pilot's strip: the e-stop's state and the depth, heading, speed and altitude readouts."""

import dataclasses
import math
import re

import numpy as np

from console.ui.readouts import NO_VALUE, readout_values, readouts_html


def _state(x=0.0, y=0.0, z=-3.25, yaw_deg=0.0, v=(0.0, 0.0, 0.0)):
    s = np.zeros(12)
    s[0:3] = (x, y, z)
    s[5] = math.radians(yaw_deg)
    s[6:9] = v
    return s


def _shown(page: str) -> dict[str, str]:
    return dict(re.findall(r'data-readout="(\w+)"[^>]*>([^<]*)<', page))


def test_the_readouts_are_those_of_the_pose_drawn(snapshot):
    snap = dataclasses.replace(snapshot, vehicle_state=_state(z=-3.25, yaw_deg=-90.0, v=(0.3, -0.4, 0.0)))
    values = readout_values(snap)
    assert values["depth_m"] == 3.25 and values["speed_m_s"] == 0.5
    assert math.isclose(values["heading_deg"], 270.0)  # counter-clockwise from +x, in 0 .. 360
    assert values["altitude_m"] is None  # the pool's floor is not in the map at its first tick
    assert _shown(readouts_html(snap)) == {
        "depth_m": "3.25",
        "heading_deg": "270",
        "speed_m_s": "0.50",
        "altitude_m": NO_VALUE,
    }
    seen = dataclasses.replace(snap, floor_z_m=-9.0)
    assert readout_values(seen)["altitude_m"] == 9.0 - 3.25
    assert _shown(readouts_html(seen))["altitude_m"] == "5.75"
    # a heading a hair below 360 reads 0, never 360; a speck of depth never reads -0.00
    near = dataclasses.replace(snap, vehicle_state=_state(z=0.001, yaw_deg=359.8))
    assert _shown(readouts_html(near))["heading_deg"] == "0" and _shown(readouts_html(near))["depth_m"] == "0.00"
    # before a pose, and before the first snapshot: no value, not a made-up zero
    assert set(_shown(readouts_html(dataclasses.replace(snap, vehicle_state=None))).values()) == {NO_VALUE}
    assert set(_shown(readouts_html(None)).values()) == {NO_VALUE}


def test_the_strip_says_whether_the_stop_is_engaged_and_names_the_failsafes(snapshot):
    released = readouts_html(dataclasses.replace(snapshot, emergency_stop=False, failsafes={}))
    assert 'data-estop="released"' in released and "ENGAGED" not in released and "FAILSAFE" not in released
    engaged = readouts_html(
        dataclasses.replace(snapshot, emergency_stop=True, failsafes={"sonar_timeout": "no sonar frame for 2.1 s"})
    )
    assert 'data-estop="engaged"' in engaged and "E-STOP ENGAGED" in engaged
    assert "FAILSAFE · sonar timeout" in engaged
    # how the altitude is found is said where the pilot reads it (the label's tooltip)
    assert "median height of the highest mapped cell" in released


def test_on_a_live_vehicle_the_strip_says_whether_autonomy_drives_it(snapshot):
    off = dataclasses.replace(snapshot, live={"engaged": False}, emergency_stop=False)
    assert "e-stop released · autonomy off: neutral sticks" in readouts_html(off)
    assert "the mission runs" not in readouts_html(off)
    on = dataclasses.replace(snapshot, live={"engaged": True}, emergency_stop=False)
    assert "e-stop released · autonomy engaged: the mission runs" in readouts_html(on)
    stopped = dataclasses.replace(snapshot, live={"engaged": False}, emergency_stop=True)
    assert "E-STOP ENGAGED · neutral sticks · release, then engage" in readouts_html(stopped)
    unreadable = dataclasses.replace(snapshot, live={"error": "status: gone"}, emergency_stop=False)
    assert "autonomy off: neutral sticks" in readouts_html(unreadable)
    assert "e-stop released · the mission runs" in readouts_html(dataclasses.replace(snapshot, live=None))
