"""The console app on a real viser server, with real websocket clients (raw ones speaking
viser's protocol, from several loopback addresses, and chromium): per-client state is freed on
every disconnect, the client limit, each view behind its own error boundary, display values and
mistyped control values refused with the control named; the passcode attempts of each client and
each address are limited and logged with the address the socket came from."""

import dataclasses
import gc
import logging
import math

import pytest

from console.access import Access, AttemptLimits
from console.app import ClientPanel, ConsoleApp, check_view_setting
from console.browser import free_port, wait_for_text, wait_until
from console.session import Session
from console.wsclient import RawClient
from sim.scenario import load_scenario


@pytest.fixture(scope="module")
def pool():
    return load_scenario("pool")


def _held_by_viser(app):
    ws = app.server._websock_server
    return {
        "clients": len(app.server.get_clients()),
        "connections": len(ws._live_connections),
        "connection_states": len(ws._client_state_from_id),
        "broadcast_cursors": len(ws._broadcast_buffer.generator_cursors),
        "slots": app.edge.connections,
    }


def _live_panels():
    gc.collect()
    return ClientPanel.alive()


def _connected(app, client_count=1):
    wait_until(lambda: len(app.panels()) == client_count, 60.0, f"{client_count} panel(s)")
    return app.panels()


@pytest.mark.parametrize("cycles", [pytest.param(20, id="20"), pytest.param(200, id="200", marks=pytest.mark.slow)])
def test_connect_drop_cycles_leave_no_panel_no_viser_state_and_no_publisher_work(serve_console, pool, cycles):
    with serve_console(pool) as app:
        for i in range(cycles):
            client = RawClient(app.url)
            if i % 4 != 3:  # most announce themselves (a panel is built); some never do
                client.hello()
            client.close(abrupt=i % 3 == 0)  # every third: a TCP reset while its panel is being built
        wait_until(lambda: not any(_held_by_viser(app).values()), 60.0, "viser to drop every client and connection")
        wait_until(lambda: not app.panels() and not _live_panels(), 60.0, "every panel to be freed")
        # the publisher goes on, with no one to serve: a config change syncs no panel
        pushes = app.pushes
        app.session.commands.set_param("frontier.threshold", 201, role="pilot")
        wait_until(lambda: app.pushes > pushes + 5, 30.0, "the publisher to go on")
        assert app.errors == [] and app.session.errors == []
        assert _live_panels() == []
        # and a client that comes now is served as the first one was
        with RawClient(app.url) as client:
            client.hello()
            _connected(app)
            assert app.panels()[0].controls["frontier.threshold"].value == 201


def test_a_panel_alive_when_the_loop_froze_the_heap_is_still_freed_when_its_client_leaves(serve_console, pool):
    # the loop takes every object alive at its start out of the cyclic collector, and a panel is a
    # cycle: one built before the loop starts must be collected anyway once its client has gone
    with serve_console(pool, start=False) as app:
        client = RawClient(app.url)
        client.hello()
        _connected(app)
        app.start()
        wait_until(lambda: gc.get_freeze_count() > 0, 30.0, "the loop to freeze the heap")
        client.close()
        wait_until(lambda: not app.panels() and not _live_panels(), 30.0, "the frozen panel to be freed")


def test_a_client_over_the_limit_is_refused_with_the_reason_and_gets_in_once_a_slot_is_free(serve_console, pool):
    with serve_console(pool, start=False, max_clients=2) as app:
        first, second = RawClient(app.url), RawClient(app.url)
        for c in (first, second):
            c.hello()
        _connected(app, 2)
        third = RawClient(app.url, read=True)
        assert third.closed.wait(20.0), "the connection over the limit must be closed"
        assert (
            third.close_code == 1002 and "full" in third.close_reason and "at most 2 connection" in third.close_reason
        )
        assert not [m for m in third.messages if m["type"] != "ReplayDoneMessage"]  # refused before the scene
        assert len(app.panels()) == 2 and app.edge.refused_connections == 1
        first.close()
        wait_until(lambda: app.edge.connections == 1, 20.0, "the slot to be free")
        with RawClient(app.url) as fourth:
            fourth.hello()
            _connected(app, 2)
        second.close()


@pytest.mark.slow
def test_a_refused_browser_shows_that_the_console_is_full_then_joins_when_a_slot_frees(serve_console, pool):
    from console.browser import open_chromium

    with serve_console(pool, max_clients=1) as app:
        holder = RawClient(app.url)
        holder.hello()
        _connected(app)
        with open_chromium() as browser:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(app.url)
            wait_for_text(page, "tiltscan console full")
            assert page.locator("text=EMERGENCY STOP").count() == 0
            assert app.edge.refused_connections >= 1 and len(app.panels()) == 1
            held = app.panels()[0].client.client_id
            holder.close()
            wait_until(lambda: [p.client.client_id != held for p in app.panels()] == [True], 60.0, "the page's panel")
            wait_for_text(page, "EMERGENCY STOP")


def test_a_failing_view_shows_its_error_once_and_the_others_keep_updating(serve_console, pool):
    def broken(snap, now_s):
        raise RuntimeError("this view cannot draw")

    with serve_console(pool) as app:
        app.views.insert(0, ("broken", broken))  # first: the others come after it
        with RawClient(app.url, read=True) as client:
            client.hello()
            _connected(app)
            status_uuid = app.status._impl.uuid
            sonar_uuid = app.sonar._impl.uuid

            def updates_of(uuid):
                return [m for m in client.of_type("GuiUpdateMessage") if m["uuid"] == uuid]

            start = len(updates_of(status_uuid)), len(updates_of(sonar_uuid))
            wait_until(
                lambda: len(updates_of(status_uuid)) > start[0] + 10 and len(updates_of(sonar_uuid)) > start[1] + 5,
                60.0,
                "the status and the sonar to go on updating",
            )
            assert app.failing == {"broken": "RuntimeError: this view cannot draw"}
            assert app.errors == ["broken: RuntimeError: this view cannot draw"]
            assert "broken view failed" in app.view_errors.content and app.view_errors.visible
            shown = [n for n in client.notifications() if "broken" in n[0]]
            assert shown == [
                ("The broken view failed", "RuntimeError: this view cannot draw (the other views keep updating)")
            ]
            assert app.session.vehicle.time_s > 0.5 and app.points_sent >= 0


def test_a_view_that_recovers_clears_its_error_line(serve_console, pool):
    calls = []

    def flaky(snap, now_s):
        calls.append(now_s)
        if len(calls) < 5:
            raise ValueError("not yet")

    with serve_console(pool) as app:
        app.views.append(("flaky", flaky))
        wait_until(lambda: len(calls) > 10, 30.0, "the flaky view to be drawn again")
        assert app.failing == {} and not app.view_errors.visible
        assert app.errors == ["flaky: ValueError: not yet"]


@pytest.mark.parametrize(
    ("name", "value", "named"),
    [
        ("gain", 0.0, "display gain"),
        ("gain", math.nan, "display gain"),
        ("gain", True, "display gain"),
        ("contrast", -1.0, "display contrast"),
        ("contrast", math.inf, "display contrast"),
        ("palette", "rainbow", "sonar palette"),
        ("palette", 3, "sonar palette"),
        ("truth", 1, "true obstacles"),
        ("lod_radius_m", -1.0, "display lod_radius_m"),
        ("lod_radius_m", math.inf, "display lod_radius_m"),
        ("lod_voxel_m", 0.0, "display lod_voxel_m"),
        ("lod_voxel_m", "0.2", "display lod_voxel_m"),
        ("zoom", 2.0, "view"),
    ],
)
def test_bad_display_values_are_refused_naming_the_setting(name, value, named):
    with pytest.raises(ValueError, match=named):
        check_view_setting(name, value)


def test_display_values_in_range_are_taken():
    assert check_view_setting("gain", 2) == 2.0
    assert check_view_setting("contrast", 0.3) == 0.3
    assert check_view_setting("palette", "viridis") == "viridis"
    assert check_view_setting("truth", False) is False
    assert check_view_setting("lod_radius_m", 8) == 8.0
    assert check_view_setting("lod_voxel_m", 0.4) == 0.4


def test_a_publish_times_each_view_and_writes_the_cloud_line_after_the_cloud(pool):
    import time

    session = Session(pool)
    app = ConsoleApp(session, host="127.0.0.1", port=free_port())
    try:
        session.publish()
        app.publish(session.snapshot, time.perf_counter())
        assert set(app.view_ms) == {name for name, _ in app.views}
        assert all(len(ms) == 1 and ms[0] >= 0.0 for ms in app.view_ms.values())
        assert f'data-cloud-serial="{app.scene.cloud_serial}" data-cloud-complete="1"' in app.cloud_line.content
    finally:
        app.close()


def test_every_panels_level_of_detail_sliders_follow_the_setting_in_force(serve_console, pool):
    import math

    with serve_console(pool) as app, RawClient(app.url) as client:
        client.hello()
        (panel,) = _connected(app)
        app.set_view("lod_radius_m", 7.5)
        app.set_view("lod_voxel_m", 0.4)
        wait_until(lambda: (panel.lod_radius.value, panel.lod_voxel.value) == (7.5, 0.4), 30.0, "the sliders")
        app.scene.set_lod(dataclasses.replace(app.scene.lod_settings, full_radius_m=math.inf))
        app.resync_view()
        wait_until(lambda: panel.lod_radius.value == 50.0, 30.0, "the radius slider at its end")  # inf: whole


def test_the_level_of_detail_is_set_from_the_view_settings(pool):
    from console.lod import LodSettings

    app = ConsoleApp(Session(pool), host="127.0.0.1", port=free_port(), lod=LodSettings(full_radius_m=4.0))
    try:
        assert app.scene.lod_settings == LodSettings(full_radius_m=4.0)
        app.set_view("lod_radius_m", 7.5)
        app.set_view("lod_voxel_m", 0.5)
        assert app.scene.lod_settings == LodSettings(full_radius_m=7.5, voxel_m=0.5)
        with pytest.raises(ValueError, match="display lod_voxel_m: must be in"):
            app.set_view("lod_voxel_m", 5.0)
        assert app.scene.lod_settings.voxel_m == 0.5
        with pytest.raises(ValueError, match=r"lod: expected console\.lod\.LodSettings"):
            ConsoleApp(Session(pool), host="127.0.0.1", port=free_port(), lod={"full_radius_m": 1.0})
    finally:
        app.close()


def test_the_interpreters_switch_interval_is_short_while_a_console_runs_and_given_back_after(pool):
    import sys

    from console.app import GIL_SWITCH_INTERVAL_S

    outer = sys.getswitchinterval()
    sys.setswitchinterval(0.005)  # Python's default, whatever an earlier test left
    try:
        app = ConsoleApp(Session(pool, speed=0.0), host="127.0.0.1", port=free_port())
        try:
            app.start()
            assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_INTERVAL_S)
        finally:
            app.close()
        assert sys.getswitchinterval() == pytest.approx(0.005)
    finally:
        sys.setswitchinterval(outer)


def test_a_panel_build_that_fails_for_a_client_that_left_is_dropped_and_for_one_still_here_raises(pool, monkeypatch):
    import types

    import console.app as app_module

    class Failing:
        def __init__(self, app, client):
            raise RuntimeError("invalid state")  # as viser's sender wake-up fails during a teardown

    app = ConsoleApp(Session(pool, speed=0.0), host="127.0.0.1", port=free_port())
    try:
        monkeypatch.setattr(app_module, "ClientPanel", Failing)
        client = types.SimpleNamespace(client_id=987654)  # admitted at the door, unknown to viser: gone
        with app.edge._lock:
            app.edge._admitted.add(client.client_id)
        app._on_connect(client)  # no error: the client left
        assert app.panels() == []
        monkeypatch.setattr(app, "connected", lambda c: True)  # the same failure for a client still here
        with pytest.raises(RuntimeError, match="invalid state"):
            app._on_connect(client)
    finally:
        app.close()


def _send_value(client, handle, value):
    from viser import _messages

    client.send(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))


def test_a_bad_display_value_from_a_pilot_is_refused_and_the_views_keep_drawing(serve_console, pool):
    with serve_console(pool) as app, RawClient(app.url, read=True) as client:
        client.hello()
        (panel,) = _connected(app)
        for handle, value, named in (
            (panel.gain, 0.0, "display gain"),
            (panel.gain, 50.0, "display gain"),
            (panel.contrast, 0.01, "display contrast"),
            (panel.palette, "rainbow", "sonar palette"),
        ):
            before = dict(app.view)
            _send_value(client, handle, value)
            wait_until(
                lambda named=named: any(named in title + body for title, body in client.notifications()),
                20.0,
                f"a refusal naming {named}",
            )
            assert app.view == before
        frames = app.pushes
        wait_until(lambda: app.pushes > frames + 10, 30.0, "the publisher to go on")
        assert app.errors == [] and app.failing == {}
        assert (panel.gain.value, panel.palette.value) == (1.0, "copper")  # shows what is in force


def test_mistyped_control_values_are_refused_naming_the_control_and_nothing_changes(serve_console, pool):
    with serve_console(pool, speed=0.0, start=False) as app:
        s = app.session
        with RawClient(app.url, read=True) as client:
            client.hello()
            (panel,) = _connected(app)
            threshold = panel.controls["frontier.threshold"]
            detector = panel.controls["frontier.method"]
            depth_filter = panel.controls["mapping.depth_filter"]
            before = s.config.to_dict()
            cases = [
                (threshold, {"value": True}, "threshold I_th [grey level]: expected an integer, got True"),
                (threshold, {"value": "200"}, "threshold I_th [grey level]: expected an integer, got '200'"),
                (threshold, {"value": 200.5}, "threshold I_th [grey level]: expected an integer, got 200.5"),
                (panel.controls["planner.inflation_m"], {"value": math.nan}, "expected a finite number, got nan"),
                (panel.controls["planner.inflation_m"], {"value": [1.0]}, "expected a finite number"),
                (depth_filter, {"value": 1}, "depth filter: expected true or false, got 1"),
                (detector, {"value": "bogus"}, "detector: must be one of"),
                (panel.speed, {"value": "bogus"}, "speed: must be one of"),
                (panel.speed, {"value": None}, "speed: expected a string, got None"),
                (panel.estop, {"value": "yes"}, "a button takes a click (true)"),
                (threshold, {"disabled": False}, "a client may only set the value, not 'disabled'"),
                (threshold, {"update_cb": []}, "a client may only set the value, not 'update_cb'"),
                (threshold, {}, "expected the control's new value"),
                (panel.save_path, {"value": "x" * 5000}, "config file: expected at most 4096 characters"),
            ]
            from viser import _messages

            for handle, updates, expected in cases:
                client.send(_messages.GuiUpdateMessage(handle._impl.uuid, updates))
                wait_until(
                    lambda expected=expected: any(expected in body for _, body in client.notifications()),
                    20.0,
                    f"the refusal {expected!r}",
                )
            assert s.config.to_dict() == before and s._commands.empty()
            assert threshold.value == before["frontier"]["threshold"] and isinstance(threshold.value, int)
            assert panel.speed.value == "pause" and s.speed == 0.0
            assert threshold._impl.update_cb  # its callback is still there
            assert not threshold.disabled
            # a well-typed value still goes through, and the session checks its range
            _send_value(client, threshold, 300)
            wait_until(
                lambda: any("frontier.threshold: must be <= 255" in b for _, b in client.notifications()),
                20.0,
                "the session's range check",
            )
            _send_value(client, threshold, 201)
            wait_until(lambda: s.config.frontier.threshold == 201, 20.0, "the threshold to be taken")
            assert app.edge.refused_messages == len(cases) and app.edge.failed_messages == 0


def test_a_frame_viser_cannot_decode_closes_its_connection_with_one_log_line(serve_console, pool, caplog):
    import msgspec

    with serve_console(pool, start=False) as app:
        with RawClient(app.url) as other:
            other.hello()
            _connected(app)
            for frame in ("text, not msgpack", b"\xc1\xff", msgspec.msgpack.encode({"type": "NoSuchMessage"})):
                bad = RawClient(app.url)
                bad.ws.send(frame)
                assert bad.closed.wait(20.0)
            wait_until(lambda: app.edge.connections == 1, 20.0, "the bad connections to be gone")
            assert len(app.panels()) == 1  # the other client is still served
        lines = [r for r in caplog.records if "cannot decode" in r.getMessage()]
        assert len(lines) == 3 and all(r.exc_info is None and r.levelname == "WARNING" for r in lines)
        assert not [r for r in caplog.records if r.exc_info is not None]


PASSCODE = "reef-pilot-7"


class Clock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def app():
    from console.app import ConsoleApp

    app = ConsoleApp(Session(load_scenario("pool")), host="127.0.0.1", port=free_port(), passcode=PASSCODE)
    try:
        yield app
    finally:
        app.close()


def _panel(app, known: set):
    def new():
        fresh = [p for p in app.panels() if p.client.client_id not in known]
        return fresh[0] if fresh else None

    panel = wait_until(new, 20, "the client's panel")
    known.add(panel.client.client_id)
    return panel


def _try(send, panel, attempt: str) -> None:
    """Type ``attempt`` in the client's passcode field and press "Unlock pilot", as the page does."""
    from viser import _messages

    send(_messages.GuiUpdateMessage(panel.passcode._impl.uuid, {"value": attempt}))
    wait_until(lambda: panel.passcode.value == attempt, 10, "the typed passcode on the server")
    send(_messages.GuiUpdateMessage(panel.unlock._impl.uuid, {"value": True}))
    wait_until(lambda: panel.passcode.value == "", 10, "the attempt to be handled")


def test_passcode_attempts_are_limited_per_client_and_per_address_through_the_server(app, viser_client, caplog):
    clock = Clock()
    app.access = Access(
        host="127.0.0.1",
        passcode=PASSCODE,
        limits=AttemptLimits(first_wait_s=1.0, client_lockout_after=3, address_lockout_after=4, lockout_s=600.0),
        clock=clock,
    )
    known: set = set()
    with caplog.at_level(logging.INFO, logger="console.access"):
        with viser_client(app.port, source="127.0.0.2") as send:
            a = _panel(app, known)
            assert a.address == "127.0.0.2" and a.role == "observer"
            _try(send, a, "wrong-guess")
            assert app.access.comparisons == 1 and a.role == "observer"
            _try(send, a, PASSCODE)  # within the wait: refused without being compared
            assert app.access.comparisons == 1 and a.role == "observer"
        # a reconnect is a new client, from the same address: the address's wait holds
        with viser_client(app.port, source="127.0.0.2") as send:
            b = _panel(app, known)
            assert b.client.client_id != a.client.client_id and b.address == "127.0.0.2"
            _try(send, b, PASSCODE)
            assert app.access.comparisons == 1 and b.role == "observer"
            with viser_client(app.port, source="127.0.0.3") as send_c:  # the pilot, elsewhere
                c = _panel(app, known)
                _try(send_c, c, PASSCODE)
                assert app.access.comparisons == 2 and c.role == "pilot"
            for guess in range(3):  # the address's failures go on counting over clients
                clock.t += 120.0
                _try(send, b, f"wrong-guess-{guess}")
            assert app.access.comparisons == 5
            clock.t += 120.0
            _try(send, b, PASSCODE)  # 4 failures from 127.0.0.2: locked out
            assert app.access.comparisons == 5 and b.role == "observer"
            clock.t += 600.0 - 120.0
            _try(send, b, PASSCODE)
            assert app.access.comparisons == 6 and b.role == "pilot"
    failures = [r.getMessage() for r in caplog.records if r.getMessage().startswith("wrong passcode")]
    assert len(failures) == 4 and all(r.levelno == logging.WARNING for r in caplog.records if "wrong" in r.msg)
    assert (
        failures[0]
        == f"wrong passcode from 127.0.0.2 (client {a.client.client_id}): failure 1 of this client, 1 of this address"
    )
    assert failures[-1].endswith(f"(client {b.client.client_id}): failure 3 of this client, 4 of this address")
    lockouts = [r.getMessage() for r in caplog.records if "locked out" in r.getMessage()]
    assert lockouts == [  # each once, when it began
        f"passcode attempts of client {b.client.client_id} locked out for 600 s after 3 wrong passcodes",
        "passcode attempts of address 127.0.0.2 locked out for 600 s after 4 wrong passcodes",
    ]


# -- a live vehicle: the live panel and the pilot's actions, clicked over the real websocket ----------


@pytest.fixture
def live_console(pool, emulated_live, tmp_path):
    """``live_console(passcode=None) -> (app, live)``: a console of a live session (the real
    LiveVehicle and links on the emulated vehicle, :class:`tests.console.conftest.EmulatedLive`),
    its loop and publisher running; closed after the test."""
    made = []

    def make(passcode=None):
        live = emulated_live(pool, pool.mission_config())
        session = Session(pool, live_vehicle=live.vehicle, workspace=tmp_path / f"ws{len(made)}")
        app = ConsoleApp(session, host="127.0.0.1", port=free_port(), passcode=passcode)
        made.append(app)
        app.start()
        return app, live

    yield make
    for app in made:
        app.close()


def _click(client, handle):
    from viser import _messages

    client.send(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": True}))


def test_the_live_panel_shows_the_links_and_arming_takes_a_second_click(live_console):
    app, live = live_console()
    s, ardusub = app.session, live.emulator.ardusub
    assert app.live is not None and ("live", app._show_live) in app.views
    wait_until(lambda: "**Vehicle** · link up" in app.live.content, 30.0, "the live panel")
    wait_until(
        lambda: (
            "part 1032 at 127.0.0.1" in app.live.content
            and "engage blocked by: the vehicle is disarmed" in app.live.content
        ),
        30.0,
        "the sonar's status and the position estimate on the panel",
    )
    live.watch_commands()
    with RawClient(app.url, read=True) as client:
        client.hello()
        (panel,) = _connected(app)
        arm = panel.vehicle.arm
        assert all(not h.disabled for h in panel.vehicle.handles)
        assert panel.speed.disabled and panel.step.disabled and panel.switch.disabled  # real time only
        _click(client, arm.handle)
        wait_until(lambda: arm.handle.label == "Click again to confirm: Arm", 20.0, "the button to ask again")
        assert ("arm", True) not in live.commands() and not ardusub.armed
        _click(client, arm.handle)
        wait_until(lambda: ardusub.armed, 20.0, "the vehicle to arm")
        assert ("arm", True) in live.commands()
        assert arm.handle.label == "Arm"
        wait_until(lambda: "**ARMED**" in app.live.content, 20.0, "the panel to show the vehicle armed")
        # the mode: a select, then Set mode twice
        from viser import _messages

        client.send(_messages.GuiUpdateMessage(panel.vehicle.mode._impl.uuid, {"value": "ALT_HOLD"}))
        wait_until(lambda: panel.vehicle.mode.value == "ALT_HOLD", 20.0, "the mode selected")
        _click(client, panel.vehicle.set_mode.handle)
        _click(client, panel.vehicle.set_mode.handle)
        wait_until(lambda: live.link.status().mode == "ALT_HOLD", 20.0, "the vehicle's HEARTBEAT in ALT_HOLD")
        assert ("mode", "ALT_HOLD") in live.commands()
        # engage twice, disengage once
        _click(client, panel.vehicle.engage.handle)
        wait_until(lambda: panel.vehicle.engage.handle.label.startswith("Click again"), 20.0, "engage to ask again")
        assert not s.vehicle.engaged
        _click(client, panel.vehicle.engage.handle)
        wait_until(lambda: s.vehicle.engaged, 20.0, "autonomy engaged")
        wait_until(lambda: "**Autonomy ENGAGED**" in app.live.content, 20.0, "the panel to show it engaged")
        _click(client, panel.vehicle.disengage)
        wait_until(lambda: not s.vehicle.engaged, 20.0, "autonomy disengaged at one click")
        # a first click that is not confirmed lapses: the button says its name again
        _click(client, arm.handle)
        wait_until(lambda: arm.handle.label.startswith("Click again"), 20.0, "arm to ask again")
        wait_until(lambda: arm.handle.label == "Arm", 30.0, "the unconfirmed click to lapse")
        # the e-stop acts at once: neutral, then the disarm
        assert live.link.status().armed  # still armed: disengaging does not disarm
        _click(client, panel.vehicle.engage.handle)
        _click(client, panel.vehicle.engage.handle)
        wait_until(lambda: s.vehicle.engaged, 20.0, "autonomy engaged again")
        n = len(live.commands())
        _click(client, panel.estop)
        wait_until(lambda: not s.vehicle.engaged, 20.0, "the e-stop to disengage")
        wait_until(lambda: not ardusub.armed, 20.0, "the e-stop to disarm the vehicle")
        assert ("arm", False) in live.commands()[n:]
        wait_until(
            lambda: any(t.startswith("Autonomy off") and "e-stop" in b for t, b in client.notifications()),
            20.0,
            "the e-stop's alert",
        )
        wait_until(
            lambda: panel.release.label == "Release stop · then engage to resume",
            20.0,
            "the release saying what it does",
        )
        _click(client, panel.release)
        wait_until(lambda: not s.autonomy.emergency_stop, 20.0, "the stop released")
        assert not s.vehicle.engaged  # releasing does not engage


def test_an_observer_cannot_arm_engage_disengage_or_change_the_mode_even_over_the_raw_channel(live_console):
    app, live = live_console(passcode=PASSCODE)
    s = app.session
    live.ready()
    s.vehicle.engage()
    live.watch_commands()
    with RawClient(app.url, read=True) as client:
        client.hello()
        (panel,) = _connected(app)
        assert panel.role == "observer" and all(h.disabled for h in panel.vehicle.handles)
        v = panel.vehicle
        for handle, what in (
            (v.arm.handle, "arm"),
            (v.arm.handle, "arm"),
            (v.set_mode.handle, "vehicle mode"),
            (v.set_mode.handle, "vehicle mode"),
            (v.engage.handle, "engage"),
            (v.engage.handle, "engage"),
            (v.disengage, "disengage"),
            (v.disarm, "disarm"),
        ):
            seen = len(client.notifications())
            _click(client, handle)
            wait_until(
                lambda what=what, seen=seen: any(
                    f"{what}: needs the pilot role" in body for _, body in client.notifications()[seen:]
                ),
                20.0,
                f"the refusal of {what}",
            )
        assert v.arm.handle.label == "Arm" and v.engage.handle.label == "Engage autonomy"  # no wait started
        assert not [c for c in live.commands() if c[0] != "mount"] and s.vehicle.engaged and s._commands.empty()
