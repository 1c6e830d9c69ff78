"""The pilot's strip at the top of the control panel, shared by every client: the emergency
stop's state (engaged or released, and any failsafe in force) and the readouts a dive needs,
depth, heading, speed and altitude above the floor, of the pose the scene draws.

The strip is HTML (``gui.add_html``); each value carries a ``data-readout`` attribute (and the
state a ``data-estop`` one) so that a test, or a screen reader, can find it by name.
"""

from __future__ import annotations

import html
import math

from console.session import Snapshot
from console.session.snapshot import FLOOR_RADIUS_M

__all__ = ["NO_VALUE", "readout_values", "readouts_html"]

NO_VALUE = "\u2014"
"""What a readout shows when there is no value (no pose yet, no floor seen below)."""

_READOUTS = (  # key, label, unit, digits, what it is (the label's tooltip)
    ("depth_m", "depth", "m", 2, "below the surface (z = 0), of the vehicle drawn in the scene"),
    (
        "heading_deg",
        "heading",
        "deg",
        0,
        "yaw, counter-clockwise from +x, 0 .. 360 (the convention of the hold heading control)",
    ),
    ("speed_m_s", "speed", "m/s", 2, "speed through the water: the length of the velocity"),
    (
        "altitude_m",
        "altitude",
        "m",
        2,
        f"above the floor the sonar has mapped below the vehicle: the median height of the highest "
        f"mapped cell of the planner's grid in the columns within {FLOOR_RADIUS_M:g} m of it "
        f"({NO_VALUE} while the map has seen nothing there)",
    ),
)


def readout_values(snap: Snapshot) -> dict[str, float | None]:
    """The readouts of a snapshot's pose drawn (truth when the vehicle knows it, else the
    estimate): ``depth_m`` [m] below the surface, ``heading_deg`` [deg] (yaw, counter-clockwise
    from +x, in [0, 360)), ``speed_m_s`` [m/s] (the length of the velocity), ``altitude_m`` [m]
    above the floor the map has seen below (:attr:`Snapshot.altitude_m`); None where unknown."""
    s = snap.vehicle_state
    if s is None:
        return {"depth_m": None, "heading_deg": None, "speed_m_s": None, "altitude_m": None}
    heading = math.degrees(float(s[5])) % 360.0
    return {
        "depth_m": -float(s[2]),
        "heading_deg": 0.0 if heading >= 359.5 else heading,  # shown as 0, never as 360
        "speed_m_s": math.sqrt(float(s[6]) ** 2 + float(s[7]) ** 2 + float(s[8]) ** 2),
        "altitude_m": snap.altitude_m,
    }


def _number(value: float | None, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return NO_VALUE
    if abs(value) < 0.5 * 10.0**-digits:
        value = 0.0  # never "-0.00"
    return f"{value:.{digits}f}"


def _banner(snap: Snapshot) -> str:
    live = snap.live if isinstance(snap.live, dict) else None  # a live vehicle: autonomy may be off
    engaged = live is not None and live.get("engaged") is True
    if snap.emergency_stop:
        what = "holding position · release to resume" if live is None else "neutral sticks · release, then engage"
        state = (
            '<div data-estop="engaged" style="background:#e03131;color:#fff;font-weight:700;'
            'text-align:center;border-radius:4px;padding:4px 6px;margin-bottom:4px;letter-spacing:0.03em">'
            f"E-STOP ENGAGED · {what}</div>"
        )
    elif live is None or engaged:
        runs = "the mission runs" if live is None else "autonomy engaged: the mission runs"
        state = (
            '<div data-estop="released" style="color:#8ce99a;font-size:0.8em;text-align:center;'
            f'margin-bottom:2px">e-stop released · {runs}</div>'
        )
    else:
        state = (
            '<div data-estop="released" data-autonomy="off" style="color:#ffd43b;font-size:0.8em;'
            'text-align:center;margin-bottom:2px">e-stop released · autonomy off: neutral sticks</div>'
        )
    if snap.failsafes:
        names = ", ".join(html.escape(name.replace("_", " ")) for name in snap.failsafes)
        state += (
            '<div data-failsafes style="background:#e8590c;color:#fff;font-weight:600;text-align:center;'
            f'border-radius:4px;padding:2px 6px;margin-bottom:4px">FAILSAFE · {names}</div>'
        )
    return state


def readouts_html(snap: Snapshot | None) -> str:
    """The strip: the e-stop's state, any failsafe in force, then depth, heading, speed and
    altitude (``NO_VALUE`` where unknown). ``None``: before the first snapshot."""
    values = (
        dict.fromkeys(("depth_m", "heading_deg", "speed_m_s", "altitude_m")) if snap is None else readout_values(snap)
    )
    cells = []
    for key, label, unit, digits, what in _READOUTS:
        cells.append(
            f'<div title="{html.escape(what, quote=True)}">'
            f'<div style="font-size:0.72em;opacity:0.75">{label} [{unit}]</div>'
            f'<div data-readout="{key}" style="font-size:1.3em;font-weight:600;font-variant-numeric:tabular-nums">'
            f"{_number(values[key], digits)}</div></div>"
        )
    banner = "" if snap is None else _banner(snap)
    return (
        '<div data-pilot-strip style="padding:2px 10px 6px;background:var(--mantine-color-body)">'
        f"{banner}"
        '<div style="display:grid;grid-template-columns:repeat(4,1fr);gap:4px;text-align:center">'
        f"{''.join(cells)}</div></div>"
    )
