"""The alerts the console shows on every client, and the log the loop keeps of them.

A collaborator of the loop that has something to say returns a :class:`Notice`; the loop
records it in its :class:`AlertLog` with the vehicle time, and the views read the log with a
cursor (no alert is skipped, unlike snapshots).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

from core.autonomy import FAILSAFES

__all__ = ["Alert", "AlertLog", "Notice", "event_notice"]


@dataclass(frozen=True)
class Notice:
    """What an alert says, before the loop has recorded it: ``level`` info / warning / error."""

    level: str
    title: str
    body: str


@dataclass(frozen=True)
class Alert:
    """``level`` info / warning / error; shown as a notification on every client."""

    seq: int
    t_s: float
    level: str
    title: str
    body: str


class AlertLog:
    """Alerts in the order they were recorded, read from any thread with a cursor."""

    def __init__(self) -> None:
        self._alerts: list[Alert] = []
        self._lock = threading.Lock()

    def add(self, notice: Notice, *, t_s: float) -> Alert:
        with self._lock:
            alert = Alert(len(self._alerts), t_s, notice.level, notice.title, notice.body)
            self._alerts.append(alert)
        return alert

    def since(self, cursor: int) -> tuple[list[Alert], int]:
        """The alerts from ``cursor`` on, and the cursor to pass next time."""
        with self._lock:
            return self._alerts[cursor:], len(self._alerts)


def event_notice(event: Any) -> Notice | None:
    """The alert for an :class:`core.types.AutonomyEvent` the console shows (a failsafe on or
    cleared, a collision, a planner or MPC failure, a waypoint reached), else None."""
    e = event
    if e.kind in FAILSAFES:
        title = f"{e.kind.replace('_', ' ')} {'on' if e.active else 'cleared'}"
        return Notice("error" if e.active else "info", title, e.detail)
    if e.kind == "vehicle" and "collision" in e.detail:
        return Notice("error", "Collision", e.detail)
    if e.kind in ("failure", "mpc_failure"):
        return Notice("warning", e.kind.replace("_", " "), e.detail)
    if e.kind in ("waypoint_reached", "mission_complete"):
        return Notice("info", e.kind.replace("_", " "), e.detail)
    return None
