"""The console app on a real viser server, driven by raw websocket clients speaking viser's
protocol from several loopback addresses (no browser): the passcode attempts of each client and
each address are limited and logged with the address the socket came from."""

import logging

import pytest

from console.access import Access, AttemptLimits
from console.browser import free_port, wait_until
from console.session import Session
from sim.scenario import load_scenario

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
