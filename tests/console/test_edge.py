"""viser's edge: what a client may set (the type of each input's value, nothing but the value),
fuzzed through a real ViserServer's incoming-message handlers; the connection limit's check;
the viser internals the guards rely on."""

import asyncio
import dataclasses
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from console.browser import free_port, wait_until
from console.edge import MAX_TEXT_CHARS, Edge, check_max_clients, gui_value_refusal
from console.session.commands import ApplyConfig, AttachRecorder, EmergencyStop, SetHeading, SetMission, SetSpeed
from console.session.pacing import SPEEDS
from console.wsclient import RawClient
from core.config import SECTIONS, Config
from sim.scenario import load_scenario


@pytest.fixture(scope="module")
def viser_inputs():
    """A bare viser server with one input of each kind the console uses, and two it does not."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    gui = server.gui
    inputs = {
        "checkbox": gui.add_checkbox("a checkbox", False),
        "int": gui.add_slider("an int slider", 0, 255, 1, 180),
        "float": gui.add_number("a number", 0.5, min=0.0, max=2.0),
        "dropdown": gui.add_dropdown("a dropdown", ("one", "two"), initial_value="one"),
        "text": gui.add_text("a text", ""),
        "button": gui.add_button("a button"),
        "vector": gui.add_vector3("a vector", (0.0, 0.0, 0.0)),
    }
    yield {k: h._impl for k, h in inputs.items()}
    server.stop()


def test_the_client_limit_is_an_integer_of_at_least_one():
    assert check_max_clients(3) == 3
    for bad in (0, -1, 2.0, True, "8", None):
        with pytest.raises(ValueError, match="max_clients"):
            check_max_clients(bad)


@pytest.mark.parametrize(
    ("kind", "value"),
    [
        ("checkbox", True),
        ("int", 0),
        ("int", 300),  # out of range is the session's to refuse, with the field's bounds
        ("float", 1),
        ("float", 1.5),
        ("dropdown", "two"),
        ("text", "out/a.toml"),
        ("button", True),
        ("vector", [1.0, 2, 3.0]),
    ],
)
def test_a_value_of_the_inputs_type_passes(viser_inputs, kind, value):
    assert gui_value_refusal(viser_inputs[kind], {"value": value}) is None


@pytest.mark.parametrize(
    ("kind", "updates", "reason"),
    [
        ("checkbox", {"value": 1}, "expected true or false, got 1"),
        ("checkbox", {"value": "true"}, "expected true or false"),
        ("int", {"value": True}, "expected an integer, got True"),
        ("int", {"value": "200"}, "expected an integer, got '200'"),
        ("int", {"value": 200.0}, "expected an integer, got 200.0"),
        ("float", {"value": math.nan}, "expected a finite number, got nan"),
        ("float", {"value": -math.inf}, "expected a finite number"),
        ("float", {"value": False}, "expected a finite number, got False"),
        ("float", {"value": {"x": 1}}, "expected a finite number"),
        ("dropdown", {"value": "three"}, "must be one of ['one', 'two'], got 'three'"),
        ("dropdown", {"value": 1}, "expected a string, got 1"),
        ("text", {"value": "x" * (MAX_TEXT_CHARS + 1)}, f"expected at most {MAX_TEXT_CHARS} characters"),
        ("text", {"value": b"bytes"}, "expected a string"),
        ("button", {"value": False}, "a button takes a click (true), got False"),
        ("vector", {"value": [1.0, 2.0]}, "expected 3 values"),
        ("vector", {"value": [1.0, "2", 3.0]}, "expected a finite number, got '2'"),
        ("int", {"disabled": True}, "a client may only set the value, not 'disabled'"),
        ("int", {"value": 1, "visible": False}, "a client may only set the value, not 'visible'"),
        ("int", {}, "expected the control's new value"),
        ("int", [1], "expected the control's new value"),
    ],
)
def test_anything_else_is_refused_with_the_reason(viser_inputs, kind, updates, reason):
    assert reason in gui_value_refusal(viser_inputs[kind], updates)


# -- the fuzz -------------------------------------------------------------------------------

_ANY = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)
_PROPS = st.sampled_from(
    ["value", "disabled", "visible", "label", "hint", "removed", "update_cb", "sync_cb", "props", "is_button", "uuid"]
) | st.text(max_size=8)


def _typed(state):
    """Values of the input's own type (most pass; the session's checks see them)."""
    current = state.value
    if state.is_button or isinstance(current, bool):
        return st.booleans()
    if isinstance(current, int):
        return st.integers(min_value=-10, max_value=300)
    if isinstance(current, float):
        return st.floats(min_value=-1e3, max_value=1e3) | st.integers(min_value=-100, max_value=100)
    options = getattr(state.props, "options", None)
    return st.sampled_from(options) if options else st.text(max_size=12)


def _fits(state, updates) -> bool:
    """The test's own statement of what may pass: ``{"value": v}`` with ``v`` of the input's type."""
    if not isinstance(updates, dict) or set(updates) != {"value"}:
        return False
    v, current = updates["value"], state.value
    if state.is_button:
        return v is True
    if isinstance(current, bool):
        return type(v) is bool
    if isinstance(current, int):
        return type(v) is int
    if isinstance(current, float):
        return type(v) in (int, float) and math.isfinite(v)
    if isinstance(current, str):
        options = getattr(state.props, "options", None)
        return type(v) is str and len(v) <= MAX_TEXT_CHARS and (options is None or v in options)
    return False


def _assert_typed(config: Config) -> None:
    """Every field has its default's type (int not bool, finite floats) and the config validates."""
    default = Config()
    for section in SECTIONS:
        for f in dataclasses.fields(SECTIONS[section]):
            v, d = getattr(getattr(config, section), f.name), getattr(getattr(default, section), f.name)
            where = f"{section}.{f.name}"
            if isinstance(d, list):
                assert all(type(x) is float and math.isfinite(x) for x in v), where
            elif isinstance(d, float):
                assert type(v) is float and math.isfinite(v), where
            else:
                assert type(v) is type(d), where
    Config.from_dict(config.to_dict())  # bounds and cross-field rules, without touching config


def _pool_idle(executor, timeout_s: float = 60.0) -> None:
    """Wait until viser's thread pool has run every callback it was given (its idle workers are
    all of them)."""

    def idle():
        return executor._work_queue.empty() and executor._idle_semaphore._value >= len(executor._threads)

    wait_until(idle, timeout_s, "viser's thread pool to run its callbacks", poll_s=0.002)


def test_fuzzed_gui_updates_never_escape_and_leave_the_session_valid_and_typed(
    serve_console, tmp_path, monkeypatch, capfd
):
    from viser._messages import GuiUpdateMessage

    monkeypatch.chdir(tmp_path)  # a fuzzed "Save config" or "Record" writes here
    with serve_console(load_scenario("pool"), speed=0.0, start=False) as app, RawClient(app.url) as raw:
        raw.hello()
        wait_until(lambda: len(app.panels()) == 1, 60.0, "the panel")
        session, server = app.session, app.server
        (panel,) = app.panels()
        client = server.get_clients()[panel.client.client_id]
        interfaces = (server._websock_server, client._websock_connection)  # what viser hands each message to
        states = {uuid: h._impl for uuid, h in client.gui._gui_input_handle_from_uuid.items()}
        internals = {
            u: (s.props, tuple(s.update_cb), s.sync_cb, s.gui_api, s.is_button, s.removed) for u, s in states.items()
        }
        uuids = sorted(states)
        passed = refused = 0

        @settings(max_examples=400, suppress_health_check=list(HealthCheck), database=None)
        @given(data=st.data())
        def feed(data):
            nonlocal passed, refused
            target = data.draw(st.sampled_from(["input"] * 6 + ["text", "anything"]), label="target")
            uuid = data.draw(
                {"input": st.sampled_from(uuids), "text": st.text(max_size=8), "anything": _ANY}[target], label="uuid"
            )
            state = states.get(uuid) if isinstance(uuid, str) else None
            shapes = {
                "props": st.dictionaries(_PROPS, _ANY, max_size=3),
                "anything": _ANY,
                "any value": st.fixed_dictionaries({"value": _ANY}),
            }
            if state is not None:
                shapes["typed value"] = st.fixed_dictionaries({"value": _typed(state)})
            shape = data.draw(st.sampled_from(sorted(shapes) + ["typed value"] * 2 * (state is not None)))
            updates = data.draw(shapes[shape], label="updates")
            _pool_idle(server._thread_executor)  # the callbacks of the last example have run
            before = state.value if state is not None else None
            message = GuiUpdateMessage(uuid, updates)
            for interface in interfaces:  # as viser's connection handler does, on viser's event loop
                future = asyncio.run_coroutine_threadsafe(
                    interface._handle_incoming_message(client.client_id, message), server._event_loop
                )
                future.result(timeout=30.0)  # anything escaping the handlers is raised here
            if state is not None:
                if _fits(state, updates):
                    passed += 1
                else:  # refused before viser converted or stored it: no callback, no session command
                    refused += 1
                    assert state.value == before and type(state.value) is type(before)

        feed()
        _pool_idle(server._thread_executor)
        assert passed > 50 and refused > 100  # both paths were exercised
        for u, s in states.items():  # nothing but values changed on the inputs
            assert (s.props, tuple(s.update_cb), s.sync_cb, s.gui_api, s.is_button, s.removed) == internals[u]
        _assert_typed(session.config)
        while (command := session._commands.take()) is not None:  # what reached the loop's queue
            if isinstance(command, ApplyConfig):
                _assert_typed(command.config)
            elif isinstance(command, SetSpeed):
                assert command.speed in SPEEDS.values()
            elif isinstance(command, EmergencyStop):
                assert type(command.engaged) is bool
            elif isinstance(command, SetHeading):
                assert type(command.yaw_rad) is float and math.isfinite(command.yaw_rad)
            elif isinstance(command, SetMission):
                assert command.waypoints_m.dtype == float and bool(math.isfinite(command.waypoints_m.sum()))
            elif isinstance(command, AttachRecorder):
                command.recorder.close()
        assert app.edge.failed_messages == 0 and app.edge.refused_messages >= refused
    out = capfd.readouterr()
    assert "Traceback" not in out.err and "Traceback" not in out.out


def test_every_handler_viser_registered_is_guarded(serve_console):
    """Pins the viser internals the guards use: the handler tables of the websocket server and
    of each client connection, each GUI's table of inputs."""
    with serve_console(load_scenario("pool"), speed=0.0, start=False) as app, RawClient(app.url) as raw:
        raw.hello()
        wait_until(lambda: len(app.panels()) == 1, 60.0, "the panel")
        (panel,) = app.panels()
        client = app.server.get_clients()[panel.client.client_id]
        for interface in (app.server._websock_server, client._websock_connection):
            callbacks = [cb for cbs in interface._incoming_handlers.values() for cb in cbs]
            assert callbacks and all(getattr(cb, "_tiltscan_guarded", False) for cb in callbacks)
        assert panel.controls["frontier.threshold"]._impl.uuid in client.gui._gui_input_handle_from_uuid
        assert isinstance(app.edge, Edge) and app.edge.admitted(client.client_id)
