"""What the console refuses at viser's edge, before viser, a control or a view acts on it.

viser (1.x) trusts its clients: on a ``GuiUpdateMessage`` it sets any attribute the message
names on the input's internal state (``assert hasattr`` is the only check), converts the value
to the type of the current one (``int(True)`` is 1, ``int("200")`` is 200), and a dropdown takes
any string. Any message a handler cannot digest ends in a traceback. :class:`Edge`, installed on
the :class:`viser.ViserServer` once its GUI and scene exist, puts a guard in front of every
message handler, for the server's GUI and for each client's:

- a GUI update may only set the ``value`` of an input that exists, and the value must already
  have the input's type (:func:`gui_value_refusal`): a bool for a checkbox, an integer (not a
  bool) for an integer control, a finite number for a float one, a string from the options for
  a dropdown, a string of at most :data:`MAX_TEXT_CHARS` for a text field. Anything else is
  refused: one log line, and a notification to the client naming the control;
- a handler that still raises on what a client sent is logged as one line (the traceback at
  debug level); the connection goes on;
- a message that cannot be decoded at all ends its connection, as viser does, logged as one line.

It also bounds the connections: at most ``max_clients`` websocket connections at once (browser
tabs and raw clients alike; a connection holds its slot from its opening to its closing). One
more is refused as it opens, before viser sends it the scene: it is closed with code 1002 and a
reason that viser's page shows ("Connection rejected: ..."); the page then retries every second
while it has the focus, and gets in once a slot is free.

This module is the one place that reaches into viser's internals (pinned by
``tests/console/test_edge.py``): the handler tables ``_incoming_handlers`` of the websocket
server and of each client connection, the per-GUI input table ``_gui_input_handle_from_uuid``,
the server's ``_live_connections`` and its connection callbacks.
"""

from __future__ import annotations

import functools
import inspect
import logging
import math
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["DEFAULT_MAX_CLIENTS", "MAX_TEXT_CHARS", "Edge", "check_max_clients", "gui_value_refusal"]

logger = logging.getLogger(__name__)

DEFAULT_MAX_CLIENTS = 8
"""Connections served at once by default: a pilot, a few observers, a spare tab."""

MAX_TEXT_CHARS = 4096
"""The longest text a text field takes from a client (a passcode, a file name)."""

REFUSED_CLOSE_CODE = 1002
"""The close code viser's page reports with its reason ("Connection rejected: <reason>")."""

_GUARDED = "_tiltscan_guarded"


def check_max_clients(max_clients: object) -> int:
    """``max_clients`` as an int >= 1, or ValueError naming it."""
    if isinstance(max_clients, bool) or not isinstance(max_clients, int) or max_clients < 1:
        raise ValueError(f"max_clients: must be an integer >= 1, got {max_clients!r}")
    return max_clients


def _is_integer(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _short(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _element_refusal(current: object, value: object) -> str | None:
    """Why ``value`` cannot replace ``current`` (a scalar value of an input), or None."""
    if isinstance(current, bool):
        return None if isinstance(value, bool) else f"expected true or false, got {_short(value)}"
    if isinstance(current, int):
        return None if _is_integer(value) else f"expected an integer, got {_short(value)}"
    if isinstance(current, float):
        return None if _is_number(value) else f"expected a finite number, got {_short(value)}"
    if isinstance(current, str):
        if not isinstance(value, str):
            return f"expected a string, got {_short(value)}"
        if len(value) > MAX_TEXT_CHARS:
            return f"expected at most {MAX_TEXT_CHARS} characters, got {len(value)}"
        return None
    return f"this control takes no value from a client (it holds {type(current).__name__})"


def gui_value_refusal(state: Any, updates: object) -> str | None:
    """Why a client's update ``updates`` (the ``updates`` of a ``GuiUpdateMessage``) of the
    input whose viser state is ``state`` is refused, or None when it may go on: only
    ``{"value": v}``, with ``v`` of the input's type as it came (see the module's docstring)."""
    if not isinstance(updates, dict) or not updates:
        return f"expected the control's new value, got {_short(updates)}"
    names = [k for k in updates if k != "value"]
    if names:
        return f"a client may only set the value, not {_short(names[0])}"
    value = updates["value"]
    current = state.value
    if getattr(state, "is_button", False):
        return None if value is True else f"a button takes a click (true), got {_short(value)}"
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(current):
            return f"expected {len(current)} values, got {_short(value)}"
        for c, v in zip(current, value, strict=True):
            reason = _element_refusal(c, v)
            if reason is not None:
                return reason
        return None
    reason = _element_refusal(current, value)
    if reason is not None:
        return reason
    options = getattr(state.props, "options", None)
    if options is not None and value not in options:
        return f"must be one of {list(options)}, got {_short(value)}"
    return None


def _label(state: Any) -> str:
    label = getattr(state.props, "label", None)
    return str(label) if label else "a control"


class Edge:
    """The guards of one console's viser server (see the module's docstring).
    ``on_refused(client_id, title, body)`` tells a client what was refused (the console shows it
    as a notification); it is called in viser's event loop and must not block."""

    def __init__(
        self,
        server: Any,
        *,
        max_clients: int = DEFAULT_MAX_CLIENTS,
        on_refused: Callable[[int, str, str], None] | None = None,
    ):
        from viser import _messages

        self.max_clients = check_max_clients(max_clients)
        self._server = server
        self._ws = server._websock_server
        self._update_message = _messages.GuiUpdateMessage
        self._on_refused = on_refused
        self._lock = threading.Lock()
        self._admitted: set[int] = set()
        self.refused_connections = 0
        self.refused_messages = 0
        self.failed_messages = 0
        self._guard_handlers(self._ws, server.gui, shared=True)
        self._ws.on_client_connect(self._on_open)
        self._ws.on_client_disconnect(self._on_close)
        _quiet_handler_failures()

    # -- connections -------------------------------------------------------------------------

    def admitted(self, client_id: int) -> bool:
        """True while the connection ``client_id`` holds one of the slots."""
        with self._lock:
            return client_id in self._admitted

    @property
    def connections(self) -> int:
        """Connections holding a slot now."""
        with self._lock:
            return len(self._admitted)

    async def _on_open(self, conn: Any) -> None:
        # viser's own connect callbacks ran first (they build the client's GUI and scene and
        # register its handlers); nothing has been sent to the connection yet.
        with self._lock:
            full = len(self._admitted) >= self.max_clients
            if not full:
                self._admitted.add(conn.client_id)
        if full:
            self.refused_connections += 1
            connection = self._ws._live_connections.get(conn.client_id)
            address = getattr(connection, "remote_address", None)
            reason = f"tiltscan console full: it serves at most {self.max_clients} connection(s) at once; retrying"
            logger.warning(
                "refused connection %s from %s: %d connections already (--max-clients %d)",
                conn.client_id,
                address,
                self.max_clients,
                self.max_clients,
            )
            if connection is not None:
                await connection.close(REFUSED_CLOSE_CODE, reason)
            return
        client_gui = _client_gui(conn)
        self._guard_handlers(conn, client_gui)

    async def _on_close(self, conn: Any) -> None:
        with self._lock:
            self._admitted.discard(conn.client_id)

    # -- messages ----------------------------------------------------------------------------

    def _guard_handlers(self, interface: Any, gui: Any, *, shared: bool = False) -> None:
        """Put a guard in front of every handler ``interface`` (the websocket server, or one
        client's connection) has registered; the GUI updates are type-checked against ``gui``'s
        inputs. ``shared``: the server's GUI, which sees every client's updates too (a message
        that is not for one of its inputs is the client GUI's to refuse, once)."""
        for message_cls, callbacks in interface._incoming_handlers.items():
            for i, cb in enumerate(callbacks):
                if getattr(cb, _GUARDED, False):
                    continue
                check = None
                if message_cls is self._update_message and gui is not None:
                    check = self._gui_check(gui, shared=shared)
                callbacks[i] = self._guarded(message_cls.__name__, cb, check)

    def _gui_check(self, gui: Any, *, shared: bool) -> Callable[[int, Any], bool]:
        def check(client_id: int, message: Any) -> bool:
            uuid = message.uuid
            if not isinstance(uuid, str):
                if not shared:
                    self._refuse(client_id, "a control", f"expected a control's id, got {_short(uuid)}")
                return False
            handle = gui._gui_input_handle_from_uuid.get(uuid)
            if handle is None:
                return True  # not one of this GUI's inputs: viser ignores it
            state = handle._impl
            reason = gui_value_refusal(state, message.updates)
            if reason is not None:
                self._refuse(client_id, _label(state), reason)
                return False
            return True

        return check

    def _refuse(self, client_id: int, what: str, reason: str) -> None:
        self.refused_messages += 1
        logger.warning("refused a GUI update from client %s: %s: %s", client_id, what, reason)
        if self._on_refused is not None:
            self._on_refused(client_id, "Refused", f"{what}: {reason}")

    def _failed(self, client_id: int, name: str, exc: BaseException) -> None:
        self.failed_messages += 1
        logger.warning("dropped a %s from client %s: %s: %s", name, client_id, type(exc).__name__, exc)
        logger.debug("the %s's handler failed", name, exc_info=exc)

    def _guarded(self, name: str, cb: Callable, check: Callable[[int, Any], bool] | None) -> Callable:
        if inspect.iscoroutinefunction(cb):

            @functools.wraps(cb)
            async def guarded_async(client_id: int, message: Any) -> None:
                try:
                    if check is None or check(client_id, message):
                        await cb(client_id, message)
                except Exception as exc:
                    self._failed(client_id, name, exc)

            setattr(guarded_async, _GUARDED, True)
            return guarded_async

        @functools.wraps(cb)
        def guarded(client_id: int, message: Any) -> None:
            try:
                if check is None or check(client_id, message):
                    cb(client_id, message)
            except Exception as exc:
                self._failed(client_id, name, exc)

        setattr(guarded, _GUARDED, True)
        return guarded


def _client_gui(conn: Any) -> Any:
    """The client GuiApi viser built for the connection ``conn`` (the owner of the GUI update
    handler it registered there), or None."""
    from viser import _messages

    for cb in conn._incoming_handlers.get(_messages.GuiUpdateMessage, ()):
        owner = getattr(cb, "__self__", None)
        if owner is not None and hasattr(owner, "_gui_input_handle_from_uuid"):
            return owner
    return None


class _UndecodableMessage(logging.Filter):
    """websockets logs a connection whose handler raised ("connection handler failed") with a
    traceback; in viser that is a frame that could not be decoded (a text frame, bad msgpack,
    an unknown message type). One line instead, at warning level: the connection is closed."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() == "connection handler failed" and record.exc_info:
            exc = record.exc_info[1]
            record.msg = "closed a connection that sent a message viser cannot decode: %s: %s"
            record.args = (type(exc).__name__, exc)
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info = record.exc_text = None
        return True


_FILTER = _UndecodableMessage()


def _quiet_handler_failures() -> None:
    server_log = logging.getLogger("websockets.server")
    if _FILTER not in server_log.filters:
        server_log.addFilter(_FILTER)
