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


# -- a live vehicle over stand-in links --------------------------------------------------------


class StandInMavlink:
    """What :class:`core.io.live.LiveVehicle` uses of :class:`core.io.mavlink_link.MavlinkLink`,
    with no socket: it keeps the sticks and commands it is given, answers an arm or a mode as a
    vehicle's heartbeat would, and gives the events a test queues (``events``). ``state`` holds
    the status fields (those the console reads), changed by the test."""

    def __init__(self):
        import threading

        self.lock = threading.Lock()
        self.state = {
            "connected": True,
            "heartbeat_age_s": 0.2,
            "armed": False,
            "mode": "MANUAL",
            "system_status": "STANDBY",
            "rates_hz": {"HEARTBEAT": 1.0, "ATTITUDE": 20.0},
            "received": 120,
            "sent": 300,
            "drops": 2,
            "bad": {"foreign_system": 1},
            "depth_m": 1.25,
            "heading_deg": 90.0,
            "battery_v": 15.8,
            "battery_pct": 80.0,
            "pilot_gain": 0.5,
            "cam_tilt_deg": -10.0,
            "last_ack": None,
            "statustext": (),
            "position_ok": True,
            "position_estimate": True,
        }
        self.sticks: list = []  # every send_sticks, as given (None = neutral)
        self.tlog = None  # the path record_tlog was given last
        self.commands: list = []  # ("arm", bool) / ("mode", name) / ("mount", deg)
        self.events: list = []  # VehicleEvents the next poll() gives
        self.started = self.closed = False

    @property
    def pilot_gain(self) -> float:
        return self.state["pilot_gain"]

    def start(self):
        self.started = True

    def close(self):
        self.closed = True

    def poll(self):
        with self.lock:
            out, self.events = self.events, []
        return out

    def send_sticks(self, sticks, *, hold_s=None):
        with self.lock:
            self.sticks.append(sticks)

    def arm(self, armed):
        with self.lock:
            self.commands.append(("arm", armed))
            self.state["armed"] = armed

    def set_mode(self, name):
        with self.lock:
            self.commands.append(("mode", name))
            self.state["mode"] = name

    def mount_pitch(self, deg):
        with self.lock:
            self.commands.append(("mount", deg))

    def record_tlog(self, path):
        self.tlog = path

    def status(self):
        from types import SimpleNamespace

        with self.lock:
            return SimpleNamespace(**self.state)


class StandInSonar:
    """What LiveVehicle uses of :class:`core.io.oculus_link.OculusSonar`: pinging (its last ping
    is always now) unless a test sets ``pinging`` False."""

    def __init__(self, clock):
        self.clock = clock
        self.pinging = True
        self.raw = None  # the sink record_raw was given last
        self.started = self.closed = False

    def record_raw(self, sink):
        self.raw = sink

    def start(self):
        self.started = True

    def close(self):
        self.closed = True

    def poll(self):
        return []

    def status(self):
        from types import SimpleNamespace

        return SimpleNamespace(
            connected=self.pinging,
            pings=42,
            last_ping_s=self.clock() if self.pinging else None,
            rate_hz=10.0 if self.pinging else 0.0,
            reconnects=1,
            bad={"wrong_id": 3},
            part_number=1032,
            device_ip="192.168.2.10",
        )


@pytest.fixture
def stand_in_live():
    """``stand_in_live(config=None) -> LiveVehicle`` over :class:`StandInMavlink` and
    :class:`StandInSonar` (``vehicle.mavlink``, ``vehicle.sonar``); closed after the test."""
    import time

    from core.config import Config
    from core.io.live import LiveVehicle

    made = []
    epoch = time.monotonic()

    def clock():
        return time.monotonic() - epoch

    def make(config=None):
        v = LiveVehicle(mavlink=StandInMavlink(), sonar=StandInSonar(clock), config=config or Config(), clock=clock)
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()
