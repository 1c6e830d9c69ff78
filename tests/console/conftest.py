"""Shared by the console's tests: one real recording of the pool mission, made once per run by
the real runner (15 s simulated), for the replay tests with and without a browser; and the way
the browser tests serve a session's console and open it in Debian's chromium."""

import contextlib
import shutil

import pytest

from core.io.writer import Recorder
from sim.runner import run_mission
from sim.scenario import load_scenario


@pytest.fixture(scope="session")
def pool_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "pool.mcap"
    rec = Recorder(path)
    try:
        run_mission(load_scenario("pool"), max_sim_s=15.0, recorder=rec)
    finally:
        rec.close()
    return path


@pytest.fixture(scope="session")
def chromium_console():
    """``with chromium_console(session, passcode=...) as (app, page)``: the session's console
    served on a free loopback port and opened in one chromium page (1600 x 1000); closed after."""

    @contextlib.contextmanager
    def serve(session, *, passcode: str | None = None):
        from console.app import ConsoleApp
        from console.browser import free_port, open_chromium

        if shutil.which("chromium") is None:
            pytest.fail("chromium is not installed (make test installs it: apt-get install chromium)")
        app = ConsoleApp(session, host="127.0.0.1", port=free_port(), passcode=passcode)
        app.start()
        try:
            with open_chromium() as browser:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(app.url)
                yield app, page
        finally:
            app.close()

    return serve


@pytest.fixture(scope="session")
def viser_client():
    """``with viser_client(port, source="127.0.0.2") as send``: a raw websocket client speaking
    viser's protocol to a server on loopback ``port``, from the loopback address ``source``; it
    sends the first camera message, after which viser counts it as connected. ``send(message)``
    sends one of viser's messages (``viser._messages``)."""

    @contextlib.contextmanager
    def connect(port: int, *, source: str = "127.0.0.1"):
        import socket

        import msgspec.msgpack
        import viser
        from viser import _messages
        from websockets.sync.client import connect as ws_connect

        sock = socket.create_connection(("127.0.0.1", port), source_address=(source, 0), timeout=10)
        with ws_connect(
            f"ws://127.0.0.1:{port}",
            sock=sock,
            origin=f"http://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            open_timeout=10,
            max_queue=None,
            max_size=None,
        ) as ws:

            def send(message) -> None:
                ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

            send(
                _messages.ViewerCameraMessage(
                    wxyz=(1.0, 0.0, 0.0, 0.0),
                    position=(0.0, 0.0, 5.0),
                    fov=1.0,
                    near=0.01,
                    far=100.0,
                    image_height=600,
                    image_width=800,
                    look_at=(0.0, 0.0, 0.0),
                    up_direction=(0.0, 0.0, 1.0),
                )
            )
            yield send

    return connect


@pytest.fixture(scope="session")
def serve_console():
    """``with serve_console(scenario, speed=1.0, start=True, **options) as app``: a ConsoleApp of
    a fresh session on a free loopback port (no passcode: every client is a pilot), for raw
    websocket clients (:class:`console.wsclient.RawClient`). ``start``: the loop and the
    publisher run; else only viser serves it and the test drives the session. Closed after."""

    @contextlib.contextmanager
    def serve(scenario, *, speed: float = 1.0, start: bool = True, **options):
        from console.app import ConsoleApp
        from console.browser import free_port
        from console.session import Session

        session = Session(scenario, speed=speed)
        try:
            app = ConsoleApp(session, host="127.0.0.1", port=free_port(), **options)
        except Exception:
            session.close()
            raise
        if start:
            app.start()
        try:
            yield app
        finally:
            app.close()

    return serve
