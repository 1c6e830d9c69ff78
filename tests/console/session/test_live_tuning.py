"""The console's tuning on a live vehicle: the sonar's fire settings reach the sonar (a new
SimpleFire), over the real links to the emulator running in this process."""

import threading

import pytest

from console.browser import wait_until
from console.live_bench import free_udp_port
from console.session import Session
from console.ui.controls import LIVE_TUNABLES, TUNABLES, control_spec
from core.io.live import open_live_vehicle
from sim.emulator.emulator import Emulator


@pytest.fixture
def live_session(pool_scenario, tmp_path):
    port = free_udp_port()
    config = pool_scenario.mission_config().set("raycast.backend", "embree")
    emu = Emulator(
        pool_scenario, config=config, mavlink_url=f"udpout:127.0.0.1:{port}", oculus_port=0, status_port=None
    )
    thread = threading.Thread(target=emu.run, name="emulator", daemon=True)
    thread.start()
    host, oport = emu.oculus_address
    vehicle = open_live_vehicle(f"mavlink:udpin:127.0.0.1:{port}", f"oculus:{host}:{oport}", config)
    s = Session(pool_scenario, config=config, live_vehicle=vehicle, workspace=tmp_path / "ws")
    yield s, emu
    s.close()
    emu.stop.set()
    thread.join(timeout=20.0)
    emu.close()


def test_the_sonars_settings_are_tunables_of_their_own(pool_scenario):
    config = pool_scenario.mission_config()
    paths = {t.path for t in LIVE_TUNABLES}
    assert paths == {"sonar.range_m", "live.oculus_gain_pct", "live.oculus_master_mode", "live.oculus_ping_rate"}
    assert not paths & {t.path for t in TUNABLES}  # not on a simulated session: its sonar is the scenario's
    for t in LIVE_TUNABLES:
        spec = control_spec(config, t)
        assert spec["folder"] == "Sonar (live)" and spec["hint"].startswith(t.path)


def test_a_new_range_and_gain_from_the_console_fire_the_sonar_again(live_session):
    s, emu = live_session

    def ticking(predicate):
        def go():
            s.apply_commands()
            s.tick()
            return predicate()

        return go

    wait_until(ticking(lambda: emu.oculus.fired is not None), 30.0, "the sonar fired by the console")
    assert emu.oculus.fired.range_m == s.config.sonar.range_m
    s.commands.set_config(s.config.set("sonar.range_m", 7.5).set("live.oculus_gain_pct", 70.0), role="pilot")
    wait_until(ticking(lambda: emu.oculus.fired.range_m == 7.5), 20.0, "the new range fired")
    assert emu.oculus.fired.gain_pct == 70.0
    wait_until(
        ticking(lambda: s.run_view.last_frame is not None and abs(s.run_view.last_frame.spec.range_max_m - 7.5) < 1e-6),
        20.0,
        "a ping at the new range in the views",
    )
