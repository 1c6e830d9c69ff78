"""The emergency stop at the top of the control panel, kept in view while the panel scrolls.

The top of the panel, in this order (viser sorts a panel's elements by ``order``, the shared
``server.gui`` ones and each client's own together):

1. a shared style (:data:`STICKY_STYLE`) with an anchor, at :data:`STYLE_ORDER`;
2. the client's EMERGENCY STOP button (:class:`EmergencyStop`), at :data:`STOP_ORDER`: sticky
   at the top of the panel's scrolling area;
3. the shared pilot strip (:mod:`console.ui.readouts`: the e-stop's state and the readouts), at
   :data:`STRIP_ORDER`: sticky just below the button;
4. the client's Release button, at :data:`RELEASE_ORDER`, which scrolls with the rest.

How it stays in view: the button's wrapper is the element right after the anchor's, and the
strip's wrapper is the one holding ``[data-pilot-strip]``; both are made ``position: sticky``. The
panel's body clips its content with ``overflow: hidden``, which would make it their scroll
container (and nothing would stick); ``overflow: clip`` clips the same without being one (with
``min-width: 0``, which ``hidden`` implied for that grid item, so the panel keeps its width). The
selectors use only what the viser client renders (Mantine's ScrollArea viewport, a button's
wrapper ``div``), and the browser test checks the stop stays visible and clickable with the
panel scrolled to its end, so a viser that renders these differently fails the test rather
than the pilot.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = [
    "RELEASE_ORDER",
    "STICKY_STYLE",
    "STOP_HEIGHT_PX",
    "STOP_ORDER",
    "STRIP_ORDER",
    "STYLE_ORDER",
    "EmergencyStop",
    "add_sticky_style",
]

STYLE_ORDER = -40.0
STOP_ORDER = -39.0
STRIP_ORDER = -38.0
RELEASE_ORDER = -37.0
STOP_HEIGHT_PX = 48
"""The stop button's row [px] (a 36 px button and its padding): the strip sticks below it."""

STICKY_STYLE = f"""<style>
.mantine-ScrollArea-viewport div[style*="overflow: hidden"]:has([data-estop-anchor]) {{
  overflow: clip !important; min-width: 0 !important;
}}
div:has(> [data-estop-anchor]) + div {{
  position: sticky; top: 0; z-index: 30; height: {STOP_HEIGHT_PX}px; box-sizing: border-box;
  padding-top: 6px !important; padding-bottom: 6px !important; background: var(--mantine-color-body);
}}
div:has(> [data-pilot-strip]) {{
  position: sticky; top: {STOP_HEIGHT_PX}px; z-index: 30; box-shadow: 0 3px 4px -2px rgba(0, 0, 0, 0.6);
}}
</style><span data-estop-anchor hidden></span>"""
"""The style that keeps the stop and the strip in view (see the module docstring)."""


def add_sticky_style(gui):
    """Add :data:`STICKY_STYLE` to the shared panel (once per server), at :data:`STYLE_ORDER`."""
    return gui.add_html(STICKY_STYLE, order=STYLE_ORDER)


class EmergencyStop:
    """One client's stop and release buttons (``gui`` is the client's). ``on_stop`` and
    ``on_release`` are called from viser's threads on a click; :meth:`show` gives the state.
    ``live``: the stop acts on a live vehicle (neutral sticks, then disarm; releasing it does not
    engage autonomy again)."""

    def __init__(self, gui, *, on_stop: Callable[[], None], on_release: Callable[[], None], live: bool = False):
        self.stop = gui.add_button(
            "EMERGENCY STOP",
            color="red",
            hint="neutral sticks at once, then disarm (it stays at the top of this panel)"
            if live
            else "hold the vehicle where it is, at once (it stays at the top of this panel)",
            order=STOP_ORDER,
        )
        self.stop.on_click(lambda _event: on_stop())
        self.live = bool(live)
        self.release = gui.add_button(
            "Release stop",
            color="gray",
            hint="release the stop: autonomy stays off until engaged again"
            if live
            else "release the stop: the mission resumes",
            order=RELEASE_ORDER,
        )
        self.release.on_click(lambda _event: on_release())
        self.engaged: bool | None = None

    @property
    def handles(self) -> list:
        return [self.stop, self.release]

    def show(self, engaged: bool) -> None:
        """The stop engaged: the release is the action left (green, saying what it does)."""
        engaged = bool(engaged)
        if engaged == self.engaged:
            return
        self.engaged = engaged
        action = "then engage to resume" if self.live else "resume the mission"
        self.release.label = f"Release stop · {action}" if engaged else "Release stop"
        self.release.color = "green" if engaged else "gray"
