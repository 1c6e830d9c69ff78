"""The alert history, shared by every client: the last alerts of the session, newest first,
each with its sim time, level and title (and its text), beside the notifications that pop up
and close after a few seconds. Rows carry ``data-alert-level`` for tests and styling."""

from __future__ import annotations

import collections
import html
from collections.abc import Iterable

from console.session import Alert

__all__ = ["LEVEL_COLOURS", "AlertHistory", "alerts_html"]

LEVEL_COLOURS = {"error": "#e03131", "warning": "#f08c00", "info": "#1c7ed6"}
"""The badge colour of each alert level (the notifications use the same: red, yellow, blue)."""


def alerts_html(alerts: Iterable[Alert], *, total: int) -> str:
    """The history table of ``alerts`` (newest first), ``total`` the number of alerts so far."""
    rows = []
    for a in alerts:
        colour = LEVEL_COLOURS.get(a.level, "#868e96")
        rows.append(
            f'<tr data-alert-level="{html.escape(a.level, quote=True)}" style="vertical-align:top">'
            f'<td style="white-space:nowrap;font-variant-numeric:tabular-nums;padding:1px 6px 1px 0">{a.t_s:.1f} s</td>'
            f'<td style="padding:1px 6px 1px 0"><span style="background:{colour};color:#fff;border-radius:3px;'
            f'padding:0 4px;font-size:0.85em">{html.escape(a.level)}</span></td>'
            f'<td style="padding:1px 0"><b>{html.escape(a.title)}</b>'
            f'<span style="opacity:0.75"> {html.escape(a.body)}</span></td></tr>'
        )
    if not rows:
        body = '<div style="opacity:0.7">no alert yet</div>'
    else:
        body = (
            '<div style="max-height:11em;overflow-y:auto"><table style="border-collapse:collapse;width:100%">'
            f"{''.join(rows)}</table></div>"
        )
    shown = len(rows)
    caption = f"{total} alert{'s' if total != 1 else ''}" + (f", the last {shown} here" if shown < total else "")
    return (
        f'<div data-alert-history style="font-size:0.82em;padding:0 10px 6px">'
        f'<div style="opacity:0.7;margin-bottom:2px">{caption}</div>{body}</div>'
    )


class AlertHistory:
    """The last ``size`` alerts in one HTML element of ``gui`` (the shared panel), at ``order``."""

    def __init__(self, gui, *, size: int = 50, order: float | None = None):
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"size: must be an integer >= 1, got {size!r}")
        self._recent: collections.deque[Alert] = collections.deque(maxlen=size)
        self.total = 0
        self.html = gui.add_html(alerts_html((), total=0), order=order)

    @property
    def recent(self) -> list[Alert]:
        """The alerts shown, newest first."""
        return list(reversed(self._recent))

    def add(self, alerts: Iterable[Alert]) -> None:
        """Add new alerts (oldest first, as the session's log gives them) and redraw."""
        new = list(alerts)
        if not new:
            return
        self._recent.extend(new)
        self.total += len(new)
        self.html.content = alerts_html(self.recent, total=self.total)
