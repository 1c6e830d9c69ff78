"""The emulated ROV: the simulator behind ArduSub's MAVLink and the Oculus network protocol, in
real time (``tiltscan emulate``).

One loop, one thread: every :data:`SERVICE_PERIOD_S` the simulator advances that much, the
emulated autopilot (:class:`sim.emulator.ardusub.ArduSubEmulator`) takes what the topside sent and
says what the thrusters and the mount do, and the emulated sonar
(:class:`sim.emulator.oculus_server.OculusServer`) sends the new frames; then the loop sleeps
until real time has caught up with the simulator. Nothing of the truth crosses the sockets: the
topside sees only what a real vehicle would send. The truth (collisions, the path, the waypoints
reached by the true pose, the control rate received) is this module's report, printed on exit and,
with a report file, rewritten every second so that a run on the topside can be scored against it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import statistics
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.config import Config
from core.geometry import quat_from_euler
from core.types import Odometry, SonarFrame, TiltCommand
from sim.emulator.ardusub import ArduSubEmulator
from sim.emulator.oculus_server import OculusServer
from sim.scenario import Scenario
from sim.simulator import Simulator

__all__ = ["SERVICE_PERIOD_S", "Emulator"]

logger = logging.getLogger(__name__)

SERVICE_PERIOD_S = 0.01
"""[s] the loop's period: physics, the MAVLink service and the sonar's service run this often."""


class Emulator:
    """The simulator as a vehicle on real sockets. ``mavlink_url``: where the autopilot's MAVLink
    goes (BlueOS sends to the topside with ``udpout:192.168.2.1:14550``); ``oculus_host`` /
    ``oculus_port`` (0: any free port): the sonar's TCP server; ``status_port``: its UDP status
    broadcast (None: none). ``position_estimate`` False: the autopilot has no DVL, so no
    LOCAL_POSITION_NED and no position modes. ``report_path``: a JSON file rewritten every second
    with :meth:`report`."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        config: Config | None = None,
        seed: int = 0,
        mavlink_url: str = "udpout:127.0.0.1:14550",
        oculus_host: str = "127.0.0.1",
        oculus_port: int = 52100,
        status_port: int | None = 52102,
        position_estimate: bool = True,
        report_path: str | os.PathLike[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if scenario.hold or not scenario.waypoints_m:
            raise ValueError(f"{scenario.source}: the emulator scores a mission with waypoints")
        self.scenario = scenario
        self.config = (config or scenario.mission_config()).validate()
        self.seed = int(seed)
        self.sim = Simulator(scenario, config=self.config, seed=self.seed)
        self._clock = clock
        try:
            self.ardusub = ArduSubEmulator(
                url=mavlink_url, config=self.config, position_estimate=position_estimate, clock=clock
            )
            self.oculus = OculusServer(
                host=oculus_host, port=oculus_port, spec=self.sim.sonar_spec, status_port=status_port
            )
        except Exception:
            self.sim.close()
            raise
        self.mavlink_url = mavlink_url
        self.report_path = None if report_path is None else Path(report_path)
        self._waypoints = np.array(scenario.waypoints_m, dtype=float)
        self.reached = 0
        self.reached_at_s: list[float] = []
        self.path_length_m = 0.0
        self.min_clearance_m = math.inf
        self.path: list[list[float]] = []  # [t_s, x, y, z] of the true pose at 2 Hz
        self._last_pos = np.array(scenario.start_m, dtype=float)
        self._odometry: Odometry | None = None
        self._next_path_s = 0.0
        self._next_clearance_s = 0.0
        self._next_report_s = 0.0
        self.lag_s: list[float] = []  # how far behind real time each service ended [s] (> 0: late)
        self.stop = threading.Event()

    @property
    def oculus_address(self) -> tuple[str, int]:
        return self.oculus.address

    def run(self, *, seconds: float | None = None) -> dict[str, Any]:
        """Run until :attr:`stop` is set or ``seconds`` of real time have passed; return the report."""
        if seconds is not None and not (math.isfinite(seconds) and seconds > 0.0):
            raise ValueError(f"seconds: must be finite and > 0, got {seconds}")
        start_wall = self._clock()
        try:
            while not self.stop.is_set():
                if seconds is not None and self.sim.time_s >= seconds:
                    break
                self.service()
                ahead = (start_wall + self.sim.time_s) - self._clock()
                self.lag_s.append(-ahead)
                if ahead > 0.0:
                    self.stop.wait(ahead)
        finally:
            self.write_report()
        return self.report()

    def service(self) -> None:
        """One period: physics, the autopilot, the sonar, the truth."""
        sim = self.sim
        frames: list[SonarFrame] = []
        for message in sim.step(SERVICE_PERIOD_S):
            if isinstance(message, Odometry):
                self._odometry = message
            elif isinstance(message, SonarFrame):
                frames.append(message)
        now = self._clock()
        out = self.ardusub.service(
            now,
            state=sim.dynamics.state,
            odometry=self._odometry,
            tilt_rad=sim.pantilt.angle_rad,
        )
        sim.command_thrust(out.thrust)
        if out.mount_target_rad is not None:
            head = sim.pantilt
            if head.mode != "hold" or head.target_rad != out.mount_target_rad:
                sim.command_tilt(
                    TiltCommand(
                        t_s=sim.time_s,
                        mode="hold",
                        min_rad=head.mech_min_rad,
                        max_rad=head.mech_max_rad,
                        rate_rad_s=head.max_rate_rad_s,
                        target_rad=out.mount_target_rad,
                    )
                )
        self.oculus.service(now, frames)
        self._score()
        if self.report_path is not None and sim.time_s >= self._next_report_s:
            self._next_report_s = sim.time_s + 1.0
            self.write_report()

    def _score(self) -> None:
        state = self.sim.dynamics.state  # the true state (the sonar's pose is not needed here)
        pos = state[0:3]
        self.path_length_m += float(np.linalg.norm(pos - self._last_pos))
        self._last_pos = pos.copy()
        t = self.sim.time_s
        while self.reached < len(self._waypoints) and np.linalg.norm(pos - self._waypoints[self.reached]) <= (
            self.scenario.tolerance_m
        ):
            self.reached += 1
            self.reached_at_s.append(round(t, 3))
        if t >= self._next_clearance_s:
            self._next_clearance_s = t + 0.2
            q = quat_from_euler(*state[3:6])
            self.min_clearance_m = min(self.min_clearance_m, self.sim.world.clearance_m(pos, q))
        if t >= self._next_path_s:
            self._next_path_s = t + 0.5
            self.path.append([round(t, 2), *(round(float(v), 3) for v in pos)])

    def report(self) -> dict[str, Any]:
        """The truth of the run so far (JSON-ready)."""
        arrivals = list(self.ardusub.manual_control_arrivals_s)
        gaps = np.diff(arrivals) if len(arrivals) > 1 else np.zeros(0)
        span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else 0.0
        lag = sorted(self.lag_s)
        return {
            "scenario": self.scenario.name,
            "seed": self.seed,
            "sigma_m": self.config.odometry.sigma_m,
            "noise": self.config.odometry.noise,
            "sim_time_s": round(self.sim.time_s, 3),
            "collisions": self.sim.collisions,
            "collided": self.sim.collisions > 0,
            "collisions_by_body": dict(self.sim.collisions_by_body),
            "waypoints_reached": self.reached,
            "waypoints_total": len(self._waypoints),
            "waypoints_reached_at_s": list(self.reached_at_s),
            "mission_complete": self.reached == len(self._waypoints),
            "path_length_m": round(self.path_length_m, 3),
            "min_clearance_m": round(self.min_clearance_m, 3) if math.isfinite(self.min_clearance_m) else None,
            "armed": self.ardusub.armed,
            "manual_control": {
                "received": len(arrivals),
                "rate_hz": round((len(arrivals) - 1) / span, 2) if span > 0 else 0.0,
                "gap_ms": _stats_ms(gaps),
            },
            "counts": dict(self.ardusub.counts),
            "log": list(self.ardusub.log),
            "pings_sent": self.oculus.pings_sent,
            "realtime_lag_ms": {"median": round(1e3 * statistics.median(lag), 2), "max": round(1e3 * lag[-1], 2)}
            if lag
            else None,
            "path": list(self.path),
        }

    def write_report(self) -> None:
        """Rewrite the report file (atomically: a reader never sees half of it)."""
        if self.report_path is None:
            return
        tmp = self.report_path.with_name(self.report_path.name + ".tmp")
        tmp.write_text(json.dumps(self.report()), encoding="utf-8")
        os.replace(tmp, self.report_path)

    def close(self) -> None:
        self.stop.set()
        for part in (self.oculus, self.ardusub, self.sim):
            try:
                part.close()
            except Exception:  # closing the rest matters more than one part's error
                logger.exception("emulator: closing %s failed", type(part).__name__)


def _stats_ms(gaps_s: np.ndarray) -> dict[str, float] | None:
    if not len(gaps_s):
        return None
    ms = 1e3 * np.asarray(gaps_s)
    return {
        "min": round(float(ms.min()), 2),
        "median": round(float(np.median(ms)), 2),
        "p99": round(float(np.percentile(ms, 99)), 2),
        "max": round(float(ms.max()), 2),
    }
