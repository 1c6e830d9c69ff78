"""The console's front door on a real viser server and real sockets: the Host and Origin checks
(raw websocket clients, forged headers, a page of another origin in chromium), the listening
socket (a busy port, ``port=0``), TLS (a trustme CA; HTTPS and WSS, in Python and in chromium)
and the clear-text passcode rule.

The refusals are asserted on the console viser really serves: if a viser upgrade stopped serving
through :class:`console.gateway.Gateway`, the forged-Origin tests here fail (and the console
refuses to start, which the first test pins)."""

from __future__ import annotations

import contextlib
import http.client
import http.server
import logging
import re
import socket
import ssl
import threading
import urllib.request

import msgspec
import pytest
import viser
import viser._messages as vm
from websockets.datastructures import Headers
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from console.app import ConsoleApp
from console.browser import wait_until
from console.gateway import Gateway, GatewayError, bind, check_transport, parse_origin
from console.session import Session
from sim.scenario import load_scenario

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def pool():
    return load_scenario("pool")


@contextlib.contextmanager
def _console(pool, **kw):
    session = Session(pool, speed=0.0)
    try:
        app = ConsoleApp(session, host=kw.pop("host", "127.0.0.1"), port=kw.pop("port", 0), **kw)
    except BaseException:
        session.close()
        raise
    try:
        yield app
    finally:
        app.close()


@pytest.fixture(scope="module")
def console(pool):
    """One loopback console without a passcode (every client a pilot): what a page of another
    site would most like to reach."""
    with _console(pool) as app:
        yield app


def _ws_url(app) -> str:
    return app.url.replace("http", "ws", 1)


def _camera_message() -> bytes:
    """What viser's own page sends first: a client becomes a viser client (and gets its panel)
    on its first camera message."""
    msg = vm.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, 0.0, 5.0),
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=600,
        image_width=800,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(msg.as_serializable_dict())


def _refused(fn) -> int:
    """The HTTP status of a websocket handshake that must fail."""
    with pytest.raises(InvalidStatus) as info:
        fn().close()
    return info.value.response.status_code


def _get(app, *, host: str | None = None, origin: str | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
    try:
        conn.putrequest("GET", "/", skip_host=host is not None)
        if host is not None:
            conn.putheader("Host", host)
        if origin is not None:
            conn.putheader("Origin", origin)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


# -- the policy, on real header objects ------------------------------------------------------


def test_origins_are_normalised_and_anything_else_is_refused_naming_the_option():
    assert parse_origin("HTTP://Rov-Console.local:8080/") == "http://rov-console.local:8080"
    assert parse_origin("https://console.example") == "https://console.example:443"
    assert parse_origin("http://[::1]:9000") == "http://[::1]:9000"
    for bad in ("rov.local:8080", "ftp://x", "http://*.example", "http://x/path", "http://u@x", "", "http://x:99999"):
        with pytest.raises(GatewayError, match="--allow-origin"):
            parse_origin(bad)


def test_host_and_origin_policy_on_a_loopback_console():
    gate = Gateway(host="127.0.0.1", port=0)
    try:
        p = gate.port

        def refusal(host, origin=None, local="127.0.0.1"):
            h = Headers()
            if host is not None:
                h["Host"] = host
            if origin is not None:
                h["Origin"] = origin
            return gate.refusal(h, local_address=local)

        for name in ("127.0.0.1", "localhost", "LOCALHOST.", "[::1]"):  # the names a pilot types
            assert refusal(f"{name}:{p}") is None
            assert refusal(f"{name}:{p}", f"http://{name}:{p}") is None  # the page's own origin
        assert refusal(f"localhost:{p}", f"http://127.0.0.1:{p}") is None  # the --host origin
        assert "DNS rebinding" in refusal(f"evil.example:{p}")
        assert "DNS rebinding" in refusal(f"127.0.0.1:{p + 1}")  # another port of this machine
        assert "DNS rebinding" in refusal("127.0.0.1")  # no port: 80, not the console's
        assert "no Host" in refusal(None)
        assert "is not allowed" in refusal(f"127.0.0.1:{p}", "http://evil.example")
        assert "is not allowed" in refusal(f"127.0.0.1:{p}", f"https://127.0.0.1:{p}")  # another scheme
        assert "is not allowed" in refusal(f"127.0.0.1:{p}", f"http://127.0.0.1:{p + 1}")  # another port
        assert "null" in refusal(f"127.0.0.1:{p}", "null")
        two = Headers([("Host", f"127.0.0.1:{p}"), ("Origin", f"http://127.0.0.1:{p}"), ("Origin", "http://e.x")])
        assert "more than one Origin" in gate.refusal(two)
    finally:
        gate.close()


def test_a_wildcard_bind_takes_the_address_the_pilot_typed_and_the_allowed_origins():
    gate = Gateway(host="0.0.0.0", port=0, allow_origins=["http://rov-console.local:8080", "https://proxy.example"])
    try:
        p = gate.port

        def refusal(host, origin=None, local="192.168.1.20"):
            h = Headers([("Host", host)] + ([("Origin", origin)] if origin else []))
            return gate.refusal(h, local_address=local)

        assert refusal(f"192.168.1.20:{p}", f"http://192.168.1.20:{p}") is None  # the LAN address it came in on
        assert refusal(f"192.168.1.21:{p}") is not None  # an address it did not come in on
        assert refusal(f"192.168.1.20:{p}", local="::ffff:192.168.1.20") is None  # dual-stack socket
        assert refusal(f"127.0.0.1:{p}", local="127.0.0.1") is None
        assert refusal(f"0.0.0.0:{p}", local="127.0.0.1") is not None  # the bind address is not a place
        assert refusal(f"rov-console.local:{p}", f"http://rov-console.local:{p}") is None  # a listed name
        assert refusal("rov-console.local:8080", "http://rov-console.local:8080") is None  # ... via its port
        assert refusal("proxy.example", "https://proxy.example") is None  # a reverse proxy in front (http Host)
        assert refusal(f"192.168.1.20:{p}", "http://rov-console.local:8080") is None  # a listed page elsewhere
        assert refusal(f"192.168.1.20:{p}", "http://evil.example:8080") is not None
        assert refusal(f"evil.example:{p}") is not None
    finally:
        gate.close()


# -- the socket --------------------------------------------------------------------------------


def test_a_busy_port_is_an_error_naming_it_and_port_0_takes_a_free_one(pool):
    with socket.create_server(("127.0.0.1", 0)) as occupant:
        busy = occupant.getsockname()[1]
        with pytest.raises(GatewayError, match=rf"--port {busy}: already in use"):
            bind("127.0.0.1", busy)
        session = Session(pool, speed=0.0)
        try:
            with pytest.raises(GatewayError, match=rf"--port {busy}: already in use"):
                ConsoleApp(session, host="127.0.0.1", port=busy)
        finally:
            session.close()
    with pytest.raises(GatewayError, match=re.escape("--host '203.0.113.7' --port 0: cannot listen there")):
        bind("203.0.113.7", 0)  # a documentation address: not this machine's
    with _console(pool, port=0) as app:
        assert app.port > 0 and app.url == f"http://127.0.0.1:{app.port}"
        assert _get(app)[0] == 200


def test_the_console_does_not_start_if_viser_does_not_serve_through_the_gateway(pool, monkeypatch):
    # what a viser upgrade would do that served from elsewhere than the one serve() call wrapped
    monkeypatch.setattr("console.gateway._VISER_MODULE", "viser.somewhere_else")
    session = Session(pool, speed=0.0)
    try:
        with pytest.raises(RuntimeError, match=r"did not serve through console\.gateway"):
            ConsoleApp(session, host="127.0.0.1", port=0)
    finally:
        session.close()


# -- Host and Origin, on the real server -------------------------------------------------------------


def test_a_forged_origin_is_refused_before_the_session_sees_anything(console, caplog):
    app = console
    version, refusals = app.session.config_version, app.gateway.refusals
    with caplog.at_level(logging.INFO, logger="console.gateway"):
        for origin in ("http://evil.example", "http://evil.example:8080"):  # a page that retries
            status = _refused(lambda origin=origin: connect(_ws_url(app), origin=origin, subprotocols=[SUBPROTOCOL]))
            assert status == 403
    assert app.gateway.refusals == refusals + 2
    first, again = [r for r in caplog.records if "refused a websocket" in r.message]
    assert first.levelno == logging.WARNING and "Origin 'http://evil.example'" in first.message
    assert "from 127.0.0.1:" in first.message  # the peer's address
    assert again.levelno == logging.INFO and "2 times" in again.message  # a warning once, then counted
    assert app.panels() == [] and app.session.config_version == version


def test_the_consoles_own_origin_or_none_is_accepted_and_becomes_a_client(console):
    app = console
    for origin in (app.url, f"http://localhost:{app.port}", None):
        n = len(app.panels())
        with connect(_ws_url(app), origin=origin, subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
            ws.send(_camera_message())
            wait_until(lambda n=n: len(app.panels()) == n + 1, 30, f"a panel for the client of origin {origin}")
        wait_until(lambda n=n: len(app.panels()) == n, 30, "the panel freed on disconnect")


def test_a_forged_host_is_refused_for_the_page_and_the_websocket(console):
    # DNS rebinding: evil.example resolved to this machine, so the browser sends its name as Host
    app = console
    status, _, body = _get(app, host=f"evil.example:{app.port}")
    assert status == 403 and b"viser" not in body
    sock = socket.create_connection(("127.0.0.1", app.port), timeout=10)
    assert (
        _refused(
            lambda: connect(
                f"ws://evil.example:{app.port}",
                sock=sock,
                origin=f"http://evil.example:{app.port}",
                subprotocols=[SUBPROTOCOL],
            )
        )
        == 403
    )
    assert app.panels() == []
    status, _, body = _get(app)
    assert status == 200 and len(body) > 1000  # the real page, for the real name


def test_the_page_may_be_framed_only_by_itself(console):
    status, headers, _ = _get(console)
    assert status == 200
    assert headers["Content-Security-Policy"] == "frame-ancestors 'self'"
    assert headers["X-Frame-Options"] == "SAMEORIGIN"


def test_an_allowed_origin_gets_in_and_others_still_do_not(pool):
    with _console(pool, allow_origins=("http://dashboard.example:3000",)) as app:
        with connect(_ws_url(app), origin="http://dashboard.example:3000", subprotocols=[SUBPROTOCOL]) as ws:
            ws.send(_camera_message())
            wait_until(lambda: len(app.panels()) == 1, 30, "the allowed origin's client")
        assert _refused(lambda: connect(_ws_url(app), origin="http://dashboard.example:3001")) == 403
        # its name reaches the console directly too (the pilot typed it; it resolves to this machine)
        sock = socket.create_connection(("127.0.0.1", app.port), timeout=10)
        with connect(
            f"ws://dashboard.example:{app.port}",
            sock=sock,
            origin=f"http://dashboard.example:{app.port}",
            subprotocols=[SUBPROTOCOL],
        ):
            pass
        assert _get(app)[1]["Content-Security-Policy"] == "frame-ancestors 'self' http://dashboard.example:3000"


def test_no_client_can_open_a_public_share_link(console):
    app = console
    with connect(_ws_url(app), subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        ws.send(_camera_message())
        ws.send(msgspec.msgpack.encode(vm.ShareUrlRequest().as_serializable_dict()))
        wait_until(lambda: app.share_refusals >= 1, 30, "the share request refused")
    assert app.server._share_tunnel is None


# -- transport ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tls_files(tmp_path_factory):
    trustme = pytest.importorskip("trustme")
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    d = tmp_path_factory.mktemp("tls")
    cert_file, key_file = d / "console.crt", d / "console.key"
    cert_file.write_bytes(b"".join(pem.bytes() for pem in cert.cert_chain_pems))
    cert.private_key_pem.write_to_path(str(key_file))
    client = ssl.create_default_context()
    ca.configure_trust(client)
    return cert_file, key_file, client


# Serial: websockets' asyncio server over TLS, beside CPU-bound work on the other core, now and
# then leaves a connection's upgrade request unread until its 10 s opening timeout (then closes it:
# "did not receive a valid HTTP response"). Measured without the console, a bare websockets TLS
# server and client: 4 of 300 connections with three CPU-bound processes beside them, 0 of 400 in
# another such run (docs/architecture.md, Pitfalls). A browser reconnects; this test connects once.
@pytest.mark.serial
def test_tls_serves_https_and_wss_and_plain_http_fails(pool, tls_files):
    cert, key, client = tls_files
    with _console(pool, tls_cert=cert, tls_key=key) as app:
        assert app.url == f"https://127.0.0.1:{app.port}" and app.gateway.tls
        with urllib.request.urlopen(app.url, context=client, timeout=10) as r:  # verified against the CA
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        # TLS handshakes on a loaded 2-core machine can take longer than websockets' 10 s default
        with connect(_ws_url(app), ssl=client, origin=app.url, subprotocols=[SUBPROTOCOL], open_timeout=60) as ws:
            ws.send(_camera_message())
            wait_until(lambda: len(app.panels()) == 1, 30, "a client over WSS")
        wait_until(lambda: not app.panels(), 30, "the WSS client's panel to be freed")
        with pytest.raises((http.client.HTTPException, OSError)):
            urllib.request.urlopen(f"http://127.0.0.1:{app.port}", timeout=10).read()
        # the http origin of the same host and port is not this console's
        http_origin = f"http://127.0.0.1:{app.port}"
        assert _refused(lambda: connect(_ws_url(app), ssl=client, origin=http_origin, open_timeout=60)) == 403


def test_bad_tls_files_are_errors_naming_the_file(tmp_path, tls_files):
    cert, key, _ = tls_files
    with pytest.raises(GatewayError, match=re.escape(f"--tls-cert: cannot read {tmp_path / 'missing.crt'}")):
        Gateway(host="127.0.0.1", port=0, tls_cert=tmp_path / "missing.crt", tls_key=key)
    with pytest.raises(GatewayError, match=re.escape(f"--tls-key: cannot read {tmp_path}")):
        Gateway(host="127.0.0.1", port=0, tls_cert=cert, tls_key=tmp_path)  # a folder
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    with pytest.raises(GatewayError, match=re.escape(f"--tls-cert {junk} / --tls-key {key}: not a PEM certificate")):
        Gateway(host="127.0.0.1", port=0, tls_cert=junk, tls_key=key)
    with pytest.raises(GatewayError, match="give both or neither"):
        Gateway(host="127.0.0.1", port=0, tls_cert=cert)


def test_a_passcode_off_loopback_needs_tls_or_insecure(pool, tls_files, caplog):
    with pytest.raises(GatewayError, match=r"clear text.*--tls-cert and --tls-key.*--insecure"):
        check_transport(host="0.0.0.0", passcode=True, tls=False, insecure=False)
    check_transport(host="127.0.0.1", passcode=True, tls=False, insecure=False)  # loopback: fine
    check_transport(host="::1", passcode=True, tls=False, insecure=False)
    cert, key, _ = tls_files
    session = Session(pool, speed=0.0)
    try:
        with pytest.raises(GatewayError, match="clear text"):
            ConsoleApp(session, host="0.0.0.0", port=0, passcode="reef-pilot-4417")
    finally:
        session.close()
    with _console(pool, host="0.0.0.0", passcode="reef-pilot-4417", tls_cert=cert, tls_key=key) as app:
        assert app.url == f"https://127.0.0.1:{app.port}"
    with (
        caplog.at_level(logging.WARNING, logger="console.gateway"),
        _console(pool, host="0.0.0.0", passcode="reef-pilot-4417", insecure=True) as app,
    ):
        assert app.url.startswith("http://")
    assert any("INSECURE" in r.message and "clear text" in r.message for r in caplog.records)


# -- in a real browser -------------------------------------------------------------------------


class _OtherSite:
    """A page of another origin (a plain http.server on another port) that tries to open the
    console's websocket and to frame the console, and reports what happened in its DOM."""

    def __init__(self, console_port: int):
        page = f"""<!doctype html><html><body>
<div id="ws">pending</div>
<script>
const ws = new WebSocket("ws://127.0.0.1:{console_port}", ["{SUBPROTOCOL}"]);
ws.onopen = () => {{ document.getElementById("ws").textContent = "open"; }};
ws.onclose = (e) => {{ document.getElementById("ws").textContent = "closed " + e.code; }};
</script>
<iframe id="frame" width="800" height="600" src="http://127.0.0.1:{console_port}/"></iframe>
</body></html>""".encode()

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(page)))
                self.end_headers()
                self.wfile.write(page)

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


@pytest.mark.slow
def test_a_page_of_another_origin_is_refused_and_the_consoles_own_page_connects(pool):
    pytest.importorskip("playwright.sync_api")
    from console.browser import open_chromium

    with _console(pool) as app, _OtherSite(app.port) as other:
        app.start()
        version = app.session.config_version
        with open_chromium() as browser:
            evil = browser.new_page()
            evil.goto(other.url)
            wait_until(lambda: evil.inner_text("#ws").startswith("closed"), 30, "the other page's websocket to end")
            assert evil.inner_text("#ws") != "open"
            frame = evil.frame_locator("#frame")
            # the console inside the other site's frame is blocked: never loaded, never a client
            wait_until(lambda: len(evil.frames) == 2 and evil.frames[1].url != "", 30, "the frame to settle")
            assert frame.locator("text=EMERGENCY STOP").count() == 0
            assert app.gateway.refusals >= 1 and app.panels() == []
            own = browser.new_page(viewport={"width": 1600, "height": 1000})
            own.goto(app.url)
            own.wait_for_selector("text=EMERGENCY STOP", timeout=60_000)
            wait_until(lambda: len(app.panels()) == 1, 30, "the console's own page as a client")
            assert frame.locator("text=EMERGENCY STOP").count() == 0
            assert len(app.panels()) == 1 and app.session.config_version == version


@pytest.mark.slow
@pytest.mark.serial
def test_chromium_loads_the_https_console_and_its_websocket_connects(pool, tls_files):
    pytest.importorskip("playwright.sync_api")
    from console.browser import open_chromium

    cert, key, _ = tls_files
    with _console(pool, tls_cert=cert, tls_key=key) as app:
        app.start()
        with open_chromium() as browser:
            context = browser.new_context(ignore_https_errors=True, viewport={"width": 1600, "height": 1000})
            page = context.new_page()
            response = page.goto(app.url)
            assert response is not None and response.ok and page.url.startswith("https://")
            page.wait_for_selector("text=failsafe:", timeout=60_000)  # the status, pushed over WSS
            wait_until(lambda: len(app.panels()) == 1, 30, "the https page as a client")
            assert page.evaluate("location.protocol") == "https:"
