"""A session on a live vehicle (:class:`core.io.live.LiveVehicle`): what the loop reads of the
links for the views, and the rules of a live session.

The rules (the session and its commands apply them):

- The vehicle is opened once, by the caller, and handed to the session; the session closes it
  when it closes. A reset rebuilds only the Autonomy (map, mission, failsafes) and disengages
  autonomy; the links stay up.
- A live vehicle runs in real time: speeds other than 1, pause and single steps, and scenario
  switches are refused with :data:`REAL_TIME` (the scenario gives only the mission and the world
  box).
- The pilot's actions: arm, the flight mode and engaging autonomy are queued and applied by the
  loop (the console asks for a second click first); disarm, disengage and the e-stop act at once
  from the caller's thread (:class:`core.io.live.LiveVehicle` takes its own lock for them).
- The vehicle's events become alerts (:func:`console.session.alerts.vehicle_event_notice`).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["LINK_FIELDS", "REAL_TIME", "SONAR_FIELDS", "live_view"]

REAL_TIME = "a live vehicle runs in real time"
"""Why a live session refuses speeds, pause, steps and scenario switches."""

LINK_FIELDS = (
    "connected",
    "heartbeat_age_s",
    "armed",
    "mode",
    "system_status",
    "rates_hz",
    "received",
    "drops",
    "bad",
    "depth_m",
    "heading_deg",
    "battery_v",
    "battery_pct",
    "pilot_gain",
    "cam_tilt_deg",
    "last_ack",
)
"""What the live panel shows of :class:`core.io.mavlink_link.LinkStatus`."""

SONAR_FIELDS = ("connected", "pings", "last_ping_s", "rate_hz", "reconnects", "bad", "part_number", "device_ip")
"""What the live panel shows of :class:`core.io.oculus_link.SonarLinkStatus`."""


def _plain(value: Any) -> Any:
    """``value`` as plain data the views may keep (a dict or a sequence copied)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _fields(status: Any, names: tuple[str, ...]) -> dict[str, Any]:
    return {name: _plain(getattr(status, name, None)) for name in names}


def live_view(vehicle: Any, *, now_s: float | None = None) -> dict[str, Any]:
    """What the live panel shows, read from ``vehicle`` (a :class:`core.io.live.LiveVehicle`) by
    the loop thread: ``engaged``, ``reason`` (why autonomy is off), ``blockers`` (why it cannot be
    engaged now; empty when it can), ``link`` and ``sonar`` (the fields of :data:`LINK_FIELDS` and
    :data:`SONAR_FIELDS`, None where a status lacks one), ``sonar_age_s`` (since the last ping, on
    the vehicle's clock ``now_s``), ``commands`` and ``saturated``. A status that cannot be read
    gives ``{"error": ...}`` instead: the views show it, the loop goes on."""
    try:
        st = vehicle.status()
    except Exception as exc:  # a link that cannot say: shown, and the loop goes on
        return {"error": f"status: {type(exc).__name__}: {exc}"}
    try:
        blockers = [] if st.engaged else [str(b) for b in vehicle.engage_blockers()]
    except Exception as exc:
        blockers = [f"cannot tell ({type(exc).__name__}: {exc})"]
    sonar = _fields(st.sonar, SONAR_FIELDS)
    last_ping = sonar.get("last_ping_s")
    age = None
    if now_s is not None and isinstance(last_ping, (int, float)) and math.isfinite(last_ping):
        age = max(0.0, float(now_s) - float(last_ping))
    return {
        "engaged": bool(st.engaged),
        "reason": str(st.engage_reason),
        "blockers": blockers,
        "link": _fields(st.link, LINK_FIELDS),
        "sonar": sonar,
        "sonar_age_s": age,
        "commands": getattr(st, "commands", None),
        "saturated": getattr(st, "saturated", None),
    }
