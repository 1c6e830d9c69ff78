"""The live panel and the pilot's vehicle controls, shown only on a live vehicle.

:func:`live_markdown` draws what the session read of the links (``Snapshot.live``,
:func:`console.session.live.live_view`): the MAVLink link (heartbeat age, message rates, drops,
bad input), the vehicle (armed, mode, depth, heading, battery, pilot gain, the mount's tilt), the
sonar's link (connected, ping rate, reconnects, bad input) and the autonomy (engaged, or why not).
Every value is formatted defensively: a missing, non-finite or mistyped one shows as "-" (a value
from the wire never breaks the view), and text from the vehicle is escaped and cut short.

:class:`VehicleControls` holds one client's pilot actions: Arm, Disarm, the flight mode (a select
of :data:`core.io.ardusub.MODES` and Set mode), Engage autonomy and Disengage. Arming, the mode and
engaging each need a second click: the first turns the button into "Click again to confirm" for
:data:`CONFIRM_S` seconds (:class:`Confirmation`), as a pilot's ground station does; disarm and
disengage act at once, as does the EMERGENCY STOP at the top of the panel.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from console.access import require_pilot

__all__ = [
    "CONFIRM_S",
    "CONFIRM_TEXT",
    "LIVE_ORDER",
    "ConfirmButton",
    "Confirmation",
    "VehicleControls",
    "live_markdown",
    "number",
    "text",
]

CONFIRM_S = 4.0
"""[s] how long a first click waits for the second that confirms it."""

CONFIRM_TEXT = "Click again to confirm"
LIVE_ORDER = -34.0
"""The live panel's place: below the role and the passcode, above the status."""

_MAX_TEXT = 80


def number(value: Any, fmt: str = ".1f", unit: str = "") -> str:
    """``value`` formatted with ``fmt`` (and `` unit``), or "-" when it is not a finite real
    number (None, NaN, inf, a bool, a string)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "-"
    try:
        if not math.isfinite(value):
            return "-"
        out = format(value, fmt)
    except (TypeError, ValueError, OverflowError):
        return "-"
    return f"{out} {unit}" if unit else out


def text(value: Any, *, limit: int = _MAX_TEXT) -> str:
    """``value`` as one line of escaped text (markdown and HTML characters), at most ``limit``
    characters; "-" for None, an empty string or a number that is not finite."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    s = " ".join(str(value).split())
    if not s:
        return "-"
    if len(s) > limit:
        s = s[: limit - 1] + "…"
    for ch in "\\`*_{}[]()#+!|~>":
        s = s.replace(ch, "\\" + ch)
    return s.replace("&", "&amp;").replace("<", "&lt;")


def _counts(value: Any) -> str:
    """A ``{reason: count}`` as "reason 3, other 1" ("none" when empty, "-" when not a dict)."""
    if not isinstance(value, dict):
        return "-"
    items = [(k, v) for k, v in value.items() if not isinstance(v, bool) and isinstance(v, int) and v > 0]
    if not items:
        return "none"
    return ", ".join(f"{text(k, limit=30)} {v}" for k, v in sorted(items, key=lambda kv: (-kv[1], str(kv[0]))))


def _rates(value: Any) -> str:
    if not isinstance(value, dict) or not value:
        return "-"
    shown = []
    for name in sorted(value, key=str):
        shown.append(f"{text(name, limit=30)} {number(value[name], '.1f')}")
    return ", ".join(shown) + " Hz"


def _flag(value: Any, yes: str, no: str) -> str:
    if value is True:
        return yes
    if value is False:
        return no
    return "-"


def live_markdown(live: Any) -> str:
    """The live panel's text for ``Snapshot.live`` (None: the links are not read yet)."""
    if not isinstance(live, dict):
        return "**Live link** · waiting for the first status"
    if "error" in live:
        return f"**Live link** · status unreadable: {text(live['error'], limit=200)}"
    link = live.get("link") if isinstance(live.get("link"), dict) else {}
    sonar = live.get("sonar") if isinstance(live.get("sonar"), dict) else {}
    lines = []
    if live.get("engaged") is True:
        lines.append("**Autonomy ENGAGED** · the Autonomy's thrust reaches the vehicle")
    else:
        reason = text(live.get("reason"), limit=120)
        blockers = live.get("blockers")
        why = (
            "; ".join(text(b, limit=120) for b in blockers)
            if isinstance(blockers, (list, tuple)) and blockers
            else "nothing: it can be engaged"
        )
        lines.append(f"**Autonomy off** · {reason} · engage blocked by: {why}")
    age = link.get("heartbeat_age_s")
    lines.append(
        f"**Vehicle** · {_flag(link.get('connected'), 'link up', 'LINK DOWN')} · heartbeat "
        f"{number(age, '.1f', 's ago') if age is not None else 'never'} · "
        f"{_flag(link.get('armed'), '**ARMED**', 'disarmed')} · mode {text(link.get('mode'))} · "
        f"state {text(link.get('system_status'))}"
    )
    battery = number(link.get("battery_v"), ".1f", "V")
    pct = link.get("battery_pct")
    if number(pct) != "-":
        battery += f" ({number(pct, '.0f', '%')})"
    lines.append(
        f"depth {number(link.get('depth_m'), '.2f', 'm')} · heading {number(link.get('heading_deg'), '.0f', '°')} · "
        f"battery {battery} · pilot gain {number(link.get('pilot_gain'), '.2f')} · "
        f"tilt {number(link.get('cam_tilt_deg'), '.0f', '°')}"
    )
    ack = link.get("last_ack")
    ack_text = (
        f"{text(ack[0], limit=40)} {text(ack[1], limit=30)}"
        if isinstance(ack, (list, tuple)) and len(ack) == 2
        else "-"
    )
    lines.append(
        f"MAVLink · {number(link.get('received'), 'd')} received · {number(link.get('drops'), 'd')} drops · "
        f"bad input: {_counts(link.get('bad'))} · last ack: {ack_text}"
    )
    lines.append(f"rates · {_rates(link.get('rates_hz'))}")
    part = sonar.get("part_number")
    device = (
        f" · part {number(part, 'd')} at {text(sonar.get('device_ip'), limit=40)}" if number(part, "d") != "-" else ""
    )
    lines.append(
        f"**Sonar** · {_flag(sonar.get('connected'), 'connected', 'NOT CONNECTED')} · "
        f"{number(sonar.get('rate_hz'), '.1f', 'pings/s')} · last ping "
        f"{number(live.get('sonar_age_s'), '.1f', 's ago')} · {number(sonar.get('pings'), 'd')} pings · "
        f"{number(sonar.get('reconnects'), 'd')} reconnects · bad input: {_counts(sonar.get('bad'))}{device}"
    )
    lines.append(
        f"thrust commands {number(live.get('commands'), 'd')} · saturated {number(live.get('saturated'), 'd')}"
    )
    return "  \n".join(lines)


class Confirmation:
    """A two-click confirmation: :meth:`press` is False on a first click (which starts a wait of
    ``window_s``) and True on a second click within it. ``clock()`` [s] is injectable for tests.
    Safe from any thread."""

    def __init__(self, *, window_s: float = CONFIRM_S, clock: Callable[[], float] = time.monotonic):
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f"window_s: must be finite and > 0, got {window_s}")
        self.window_s = float(window_s)
        self._clock = clock
        self._since: float | None = None
        self._lock = threading.Lock()

    def press(self) -> bool:
        """True: this click confirms the one before (the wait ends); False: it starts the wait."""
        now = self._clock()
        with self._lock:
            if self._since is not None and now - self._since <= self.window_s:
                self._since = None
                return True
            self._since = now
            return False

    def cancel(self) -> None:
        with self._lock:
            self._since = None

    @property
    def pending(self) -> bool:
        """A first click waits for its second."""
        with self._lock:
            return self._since is not None and self._clock() - self._since <= self.window_s

    def lapse(self) -> bool:
        """True once when a wait has run out (it is then cancelled)."""
        with self._lock:
            if self._since is not None and self._clock() - self._since > self.window_s:
                self._since = None
                return True
            return False


class ConfirmButton:
    """A viser button that acts on its second click (:class:`Confirmation`). ``act(role)`` runs
    on the confirming click; ``what`` names the action in the refusal an observer gets on the
    first click. :meth:`refresh` puts the label back once the wait has run out."""

    def __init__(
        self,
        gui: Any,
        label: str,
        *,
        what: str,
        act: Callable[[str], None],
        color: str | None = None,
        hint: str | None = None,
        window_s: float = CONFIRM_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.label = label
        self.color = color
        self.what = what
        self._act = act
        self.confirmation = Confirmation(window_s=window_s, clock=clock)
        self.handle = gui.add_button(label, color=color, hint=hint)

    @property
    def confirm_label(self) -> str:
        return f"{CONFIRM_TEXT}: {self.label}"

    def click(self, role: str) -> bool:
        """One click by a client of ``role``: an observer is refused (AccessError) before any
        wait starts; the first click of a pilot asks for the second; the second acts. True when
        it acted."""
        require_pilot(role, self.what)
        if self.confirmation.press():
            self._show(False)
            self._act(role)
            return True
        self._show(True)
        return False

    def refresh(self) -> None:
        """The publisher's tick: the label goes back once a first click's wait has run out."""
        if self.confirmation.lapse():
            self._show(False)

    def _show(self, asking: bool) -> None:
        self.handle.label = self.confirm_label if asking else self.label
        self.handle.color = "orange" if asking else self.color


class VehicleControls:
    """One client's live-vehicle actions (``gui`` is the client's). ``do(fn)`` runs ``fn(role)``
    with the client's role and shows a refusal (the client panel's ``_do``); ``commands`` is the
    session's :class:`console.session.commands.Commands`."""

    def __init__(
        self,
        gui: Any,
        *,
        commands: Any,
        do: Callable[[Callable[[str], Any]], bool],
        window_s: float = CONFIRM_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        from core.io.ardusub import MODES

        c = commands
        opts = {"window_s": window_s, "clock": clock}
        with gui.add_folder("Vehicle", order=LIVE_ORDER + 0.5, expand_by_default=True):
            self.arm = ConfirmButton(
                gui,
                "Arm",
                what="arm",
                act=lambda r: c.arm(True, role=r),
                color="yellow",
                hint="arm the vehicle's motors (click twice: the second click confirms)",
                **opts,
            )
            self.disarm = gui.add_button("Disarm", color="gray", hint="disarm at once (autonomy disengages first)")
            self.mode = gui.add_dropdown(
                "vehicle mode", tuple(MODES), initial_value="MANUAL", hint="ArduSub's flight mode to ask for"
            )
            self.set_mode = ConfirmButton(
                gui,
                "Set mode",
                what="vehicle mode",
                act=lambda r: c.set_vehicle_mode(self.mode.value, role=r),
                hint="ask the vehicle for the mode selected above (click twice: the second click confirms)",
                **opts,
            )
            self.engage = ConfirmButton(
                gui,
                "Engage autonomy",
                what="engage",
                act=lambda r: c.engage(role=r),
                color="green",
                hint="let the Autonomy drive the vehicle (armed, MANUAL / STABILIZE / ALT_HOLD, position and "
                "sonar needed; click twice: the second click confirms)",
                **opts,
            )
            self.disengage = gui.add_button(
                "Disengage", color="orange", hint="neutral sticks at once; autonomy stays off until engaged again"
            )
        self.confirmed = (self.arm, self.set_mode, self.engage)
        for b in self.confirmed:
            b.handle.on_click(lambda _e, b=b: do(b.click))
        self.disarm.on_click(lambda _e: do(lambda r: c.arm(False, role=r)))
        self.disengage.on_click(lambda _e: do(lambda r: c.disengage(role=r)))

    @property
    def handles(self) -> list:
        """Every control (the pilot's only)."""
        return [*(b.handle for b in self.confirmed), self.disarm, self.mode, self.disengage]

    def refresh(self) -> None:
        for b in self.confirmed:
            b.refresh()
