"""The alert history: the last alerts, newest first, with time, level and title, escaped."""

import re

import pytest

from console.browser import free_port
from console.session.alerts import Alert
from console.ui.alerts import AlertHistory, alerts_html


def _alert(seq, t, level="info", title="Reset", body="pool: vehicle at its start"):
    return Alert(seq, t, level, title, body)


def test_the_history_lists_the_newest_first_and_escapes_what_it_shows():
    alerts = [_alert(0, 1.0), _alert(1, 2.5, "error", "Emergency stop", "holding position")]
    page = alerts_html(reversed(alerts), total=2)
    assert re.findall(r'data-alert-level="(\w+)"', page) == ["error", "info"]
    assert page.index("2.5 s") < page.index("1.0 s") and "Emergency stop" in page and "2 alerts" in page
    hostile = alerts_html([_alert(0, 0.0, "warning", "<img src=x onerror=alert(1)>", "a & b")], total=1)
    assert "<img" not in hostile and "&lt;img" in hostile and "a &amp; b" in hostile
    assert "no alert yet" in alerts_html([], total=0)


def test_the_history_keeps_the_last_n_in_a_real_panel():
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        history = AlertHistory(server.gui, size=3)
        history.add([_alert(i, float(i), title=f"alert {i}") for i in range(5)])
        assert [a.title for a in history.recent] == ["alert 4", "alert 3", "alert 2"] and history.total == 5
        assert "5 alerts, the last 3 here" in history.html.content and "alert 1" not in history.html.content
        with pytest.raises(ValueError, match="size"):
            AlertHistory(server.gui, size=0)
    finally:
        server.stop()
