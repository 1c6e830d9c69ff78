"""Settings for the whole suite, and the one real recording of a console session that the
recording and replay tests of core.io and of the console share.

Hypothesis's per-example deadline is a wall-clock assert: on a loaded 2-core machine a correct
example can take longer than 200 ms. No test here asserts a wall-clock time, so the deadline is
off for every property test (speed is measured by ``tiltscan bench``)."""

from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings

from core.types import SonarFrame


@pytest.fixture(autouse=True)
def _restore_logging():
    """A test that runs a command (``console.cli.main``) sets the root logger up for it, with a
    handler on the stderr that test captured: put the handlers and levels back afterwards, so no
    later test logs into a closed stream."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    noisy = {name: logging.getLogger(name).level for name in ("websockets", "asyncio", "matplotlib", "PIL")}
    yield
    for handler in list(root.handlers):
        if handler not in handlers:
            root.removeHandler(handler)
            handler.close()
    for handler in handlers:
        if handler not in root.handlers:
            root.addHandler(handler)
    root.setLevel(level)
    for name, lvl in noisy.items():
        logging.getLogger(name).setLevel(lvl)


settings.register_profile("tiltscan", deadline=None)
settings.load_profile("tiltscan")


# -- a real recording of a console session -----------------------------------------------------


class SonarOutage:
    """The simulator with its sonar silent from ``t0_s`` to ``t1_s`` (a lost sonar link): a real
    vehicle whose outage trips the autonomy's ``sonar_timeout`` failsafe."""

    def __init__(self, vehicle, *, t0_s: float, t1_s: float):
        self._vehicle = vehicle
        self._t0_s, self._t1_s = t0_s, t1_s

    def step(self, dt_s):
        return [
            m for m in self._vehicle.step(dt_s) if not (isinstance(m, SonarFrame) and self._t0_s <= m.t_s < self._t1_s)
        ]

    def __getattr__(self, name):  # time_s, sonar_spec, commands, truth, world, close ...
        return getattr(self._vehicle, name)


@dataclass(frozen=True)
class LiveRecording:
    """A console session recorded from the middle on (see :func:`live_recording`)."""

    path: Path
    start: dict  # at the recording's start: t_s, cloud, emergency_stop, failsafes, waypoint_index
    end: dict  # when it stopped: t_s, cloud


OUTAGE_S, ESTOP_S, RECORD_FROM_S, ESTOP_RELEASE_S, RECORD_UNTIL_S = (4.0, 5.4), 4.2, 5.0, 6.0, 10.0


@pytest.fixture(scope="session")
def live_recording(tmp_path_factory) -> LiveRecording:
    """A pool session run for 5 s (the sonar silent from 4.0 to 5.4 s, which trips
    ``sonar_timeout``; the emergency stop engaged at 4.2 s), then recorded from the console's
    record command until 10 s (the stop released at 6 s)."""
    from console.session import Session
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario("pool")
    config = scenario.mission_config().set("autonomy.sonar_timeout_s", 0.5)

    def vehicle(sc, cfg, seed):
        return SonarOutage(Simulator(sc, config=cfg, seed=seed), t0_s=OUTAGE_S[0], t1_s=OUTAGE_S[1])

    workspace = tmp_path_factory.mktemp("live")
    s = Session(scenario, config=config, vehicle_factory=vehicle, speed=0.0, workspace=workspace)
    path = workspace / "mid-session.mcap"

    def run_until(t_s: float) -> None:
        while s.vehicle.time_s < t_s:
            s.apply_commands()
            s.tick()

    try:
        run_until(ESTOP_S)
        s.commands.emergency_stop(True, role="pilot")
        run_until(RECORD_FROM_S)
        s.commands.start_recording(path.name, role="pilot")
        s.apply_commands()
        a = s.autonomy
        assert s.recorder is not None and a.emergency_stop and "sonar_timeout" in a.active
        status = a.planner_output.status if a.planner_output is not None else None
        start = {
            "t_s": s.vehicle.time_s,
            "cloud": a.cloud(),
            "emergency_stop": a.emergency_stop,
            "failsafes": dict(a.active),
            "sensor_times": a.sensor_times,
            "waypoint_index": None if status is None else status.waypoint_index,
        }
        run_until(ESTOP_RELEASE_S)
        s.commands.emergency_stop(False, role="pilot")
        run_until(RECORD_UNTIL_S)
        s.commands.stop_recording(role="pilot")
        s.apply_commands()
        assert s.last_recording is not None and s.last_recording["complete"], s.last_recording
        end = {"t_s": s.vehicle.time_s, "cloud": s.autonomy.cloud()}
    finally:
        s.close()
    return LiveRecording(path, start, end)
