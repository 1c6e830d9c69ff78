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


# -- a live vehicle: the real links against the emulator, in a thread of this process ------------


class EmulatedLive:
    """The emulator (the simulator behind the emulated ArduSub and Oculus, embree casting) running
    in a thread here, and the real :func:`core.io.live.open_live_vehicle` links to it over
    loopback sockets (MAVLink to a free UDP port, the sonar's TCP server and its status broadcast
    on free ports). ``emulator``, ``vehicle`` (a :class:`core.io.live.LiveVehicle`)."""

    def __init__(self, scenario, config, *, position_estimate, serve_sonar, start, tmp_path):
        import threading

        from console.live_bench import free_udp_port
        from core.io.live import open_live_vehicle
        from sim.emulator.emulator import Emulator

        config = (config or scenario.mission_config()).set("raycast.backend", "embree")
        mavlink_port, status_port = free_udp_port(), free_udp_port()
        self.emulator = Emulator(
            scenario,
            config=config,
            mavlink_url=f"udpout:127.0.0.1:{mavlink_port}",
            oculus_port=0,
            status_port=status_port,
            position_estimate=position_estimate,
        )
        self.sonar_address = self.emulator.oculus_address
        if not serve_sonar:  # a sonar that is not there: its port refuses every connection
            self.emulator.oculus.close()
        self._thread = threading.Thread(target=self.emulator.run, name="emulator", daemon=True)
        self._thread.start()
        host, port = self.sonar_address
        try:
            self.vehicle = open_live_vehicle(
                f"mavlink:udpin:127.0.0.1:{mavlink_port}",
                f"oculus:{host}:{port}",
                config,
                sonar_status_port=status_port,
                sonar_status_host="127.0.0.1",
                start=start,
            )
        except Exception:
            self.stop_emulator()
            raise
        self._tlog = tmp_path / f"commands-{mavlink_port}.tlog"
        self._watching = False

    @property
    def link(self):
        return self.vehicle.mavlink

    def stop_emulator(self) -> None:
        """Stop the emulator's thread and close its sockets: the vehicle is gone."""
        self.emulator.stop.set()
        self._thread.join(timeout=20.0)
        self.emulator.close()
        assert not self._thread.is_alive(), "the emulator's thread did not stop"

    def wait(self, predicate, what: str, *, session=None, timeout_s: float = 30.0) -> None:
        """Wait for ``predicate()``; with ``session``, its loop's work goes on meanwhile
        (``apply_commands`` and ``tick``, as the loop thread would)."""
        from console.browser import wait_until

        def check():
            if session is not None:
                session.apply_commands()
                session.tick()
            return predicate()

        wait_until(check, timeout_s, what)

    def wait_heartbeat(self, what: str, predicate, **kw) -> None:
        """Wait for the vehicle's HEARTBEAT, as the link reads it, to satisfy ``predicate(status)``."""
        self.wait(lambda: self.link.status().connected and predicate(self.link.status()), what, **kw)

    def arm(self, **kw) -> None:
        """Arm by the real command (once the vehicle is on the link) and wait for the vehicle's
        HEARTBEAT to say armed."""
        self.wait_heartbeat("the vehicle's HEARTBEAT", lambda st: True, **kw)
        self.vehicle.arm(True)
        self.wait_heartbeat("the vehicle's HEARTBEAT armed", lambda st: st.armed, **kw)

    def ready(self, **kw) -> None:
        """Arm and wait until autonomy can be engaged (heartbeat, armed, position, pings)."""
        self.arm(**kw)
        self.wait(lambda: self.vehicle.engage_blockers() == [], "nothing to block engaging", **kw)

    def watch_commands(self) -> None:
        """From now on record what the link sends (its .tlog), for :meth:`commands`."""
        self._watching = True
        self.link.record_tlog(self._tlog)

    def commands(self) -> list:
        """The pilot's commands the link sent on the wire since :meth:`watch_commands`, read from
        its .tlog: ``("arm", bool)``, ``("mode", name)``, ``("mount", deg)``."""
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        from core.io.ardusub import mode_name

        assert self._watching, "watch_commands() first"
        self.link.record_tlog(None)  # flushed and closed; the next one appends
        data = self._tlog.read_bytes()
        self.link.record_tlog(self._tlog)
        parser = mavlink2.MAVLink(None)
        parser.robust_parsing = True
        out = []
        offset = 0
        while offset < len(data):  # each entry: 8 bytes of time, then one MAVLink 2 packet
            magic, payload = data[offset + 8], data[offset + 9]
            # MAVLink 2: header 10, payload, checksum 2, a signature of 13 if flagged; MAVLink 1: header 6
            signed = magic == 0xFD and data[offset + 10] & 1
            packet_len = (10 if magic == 0xFD else 6) + payload + 2 + (13 if signed else 0)
            for msg in parser.parse_buffer(data[offset + 8 : offset + 8 + packet_len]) or []:
                if msg.get_type() != "COMMAND_LONG" or msg.get_srcSystem() != self.vehicle.config.live.gcs_system_id:
                    continue
                if msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                    out.append(("arm", msg.param1 == 1.0))
                elif msg.command == mavlink2.MAV_CMD_DO_SET_MODE:
                    out.append(("mode", mode_name(int(msg.param2))))
                elif msg.command == mavlink2.MAV_CMD_DO_MOUNT_CONTROL:
                    out.append(("mount", msg.param1))
            offset += 8 + packet_len
        return out

    def close(self) -> None:
        try:
            self.vehicle.close()
        finally:
            self.stop_emulator()


@pytest.fixture
def emulated_live(tmp_path):
    """``emulated_live(scenario, config=None, *, position_estimate=True, serve_sonar=True,
    start=True) -> EmulatedLive``: the emulator in a thread and a live vehicle on it over the
    real links (``start`` False: the vehicle's links not started yet); closed after the test."""
    made = []

    def make(scenario, config=None, *, position_estimate=True, serve_sonar=True, start=True):
        live = EmulatedLive(
            scenario,
            config,
            position_estimate=position_estimate,
            serve_sonar=serve_sonar,
            start=start,
            tmp_path=tmp_path,
        )
        made.append(live)
        return live

    yield make
    for live in made:
        live.close()
