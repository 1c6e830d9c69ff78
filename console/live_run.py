"""``tiltscan run --vehicle mavlink:URL --sonar oculus:HOST[:PORT]``: a scenario's mission flown
through a live link, headless.

The run does what a pilot does at the console, in order: wait for the vehicle's heartbeat, its
position estimate and the sonar's pings; arm; put the vehicle in MANUAL; engage autonomy; then
the same closed loop as the simulator's runs (:func:`core.autonomy.step_closed_loop`) on the live
vehicle in real time, until the Autonomy has reached every waypoint (by its own estimate), the time
limit, or a lost link (autonomy is then off, and a headless run does not engage it again). At the
end it disengages and disarms.

A live vehicle knows no truth. Against the emulator, ``truth_report`` (the file ``tiltscan emulate
--report`` rewrites every second) gives it: success is then every waypoint reached by the *true*
pose with no collision, as in the simulator's runs.

The NMPC's force bounds are narrowed to what the sticks can ask at the vehicle's pilot gain
(``[live] full_stick_force`` times the gain), so the optimiser plans with the force it will get.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from core.autonomy import Autonomy, step_closed_loop
from core.config import Config
from core.io.live import ENGAGE_MODES, LiveVehicle, open_live_vehicle
from core.types import Mission, SonarFrame

__all__ = ["POLL_S", "live_mpc_bounds", "run_live_mission"]

POLL_S = 0.01
"""[s] how often a live run takes what the links received."""

logger = logging.getLogger(__name__)


def live_mpc_bounds(config: Config, force_limits: np.ndarray) -> Config:
    """``config`` with ``mpc.u_min``/``u_max`` narrowed to +-``force_limits`` (4,) (what the
    sticks can ask); bounds already narrower stay."""
    lim = np.asarray(force_limits, dtype=float)
    u_min = [max(lo, -float(m)) for lo, m in zip(config.mpc.u_min, lim, strict=True)]
    u_max = [min(hi, float(m)) for hi, m in zip(config.mpc.u_max, lim, strict=True)]
    return config.updated({"mpc": {"u_min": u_min, "u_max": u_max}}, source="live link (the sticks' reach)")


def _stats_ms(values_s: list[float]) -> dict[str, float] | None:
    if not values_s:
        return None
    ms = 1e3 * np.asarray(values_s)
    return {
        "n": len(values_s),
        "min": round(float(ms.min()), 2),
        "median": round(float(np.median(ms)), 2),
        "p99": round(float(np.percentile(ms, 99)), 2),
        "max": round(float(ms.max()), 2),
    }


def _wait(live: LiveVehicle, what: str, ready, *, timeout_s: float, dt_s: float, retry=None, retry_s: float = 2.0):
    """Step the vehicle (its messages are dropped: the Autonomy has not started) until
    ``ready()``; ``retry()`` is called at once and every ``retry_s``. TimeoutError names what."""
    deadline = time.monotonic() + timeout_s
    next_retry = 0.0
    while not ready():
        if time.monotonic() > deadline:
            raise TimeoutError(f"live run: {what} not within {timeout_s:.0f} s ({'; '.join(live.engage_blockers())})")
        if retry is not None and time.monotonic() >= next_retry:
            next_retry = time.monotonic() + retry_s
            retry()
        live.step(dt_s)


def run_live_mission(
    scenario: Any,
    *,
    vehicle: str,
    sonar: str,
    config: Config,
    max_s: float = 300.0,
    connect_timeout_s: float = 60.0,
    truth_report: str | Path | None = None,
    recorder: Any = None,
    latencies_out: list[float] | None = None,
) -> dict[str, Any]:
    """Fly ``scenario``'s mission through the live link; return the run JSON (see the module).
    ``latencies_out`` gets every ping's latency to the MANUAL_CONTROL that followed it [s]."""
    if scenario.hold or not scenario.waypoints_m:
        raise ValueError(f"{scenario.source}: a live run needs waypoints (this mission holds station)")
    if not (math.isfinite(max_s) and max_s > 0.0):
        raise ValueError(f"max_s: must be finite and > 0, got {max_s}")
    # the loop takes what arrived every POLL_S, not every control period: a ping waits at most
    # this long to be taken (the control ticks still come with the odometry, at mpc.rate_hz)
    dt = min(POLL_S, 1.0 / config.mpc.rate_hz)
    live = open_live_vehicle(vehicle, sonar, config, sonar_status_port=config.live.oculus_status_port or None)
    events: list[str] = []
    outcome = "time limit"
    wall0 = time.monotonic()
    pings: list[float] = []  # arrival [s, live clock] of each ping the Autonomy took
    latency_s: list[float] = []
    try:
        link = live.mavlink
        _wait(
            live,
            "the vehicle's heartbeat, position and the sonar's pings",
            lambda: not [w for w in live.engage_blockers() if "disarmed" not in w and "is in" not in w],
            timeout_s=connect_timeout_s,
            dt_s=dt,
        )
        _wait(live, "arming", lambda: link.status().armed, timeout_s=20.0, dt_s=dt, retry=lambda: live.arm(True))
        _wait(
            live,
            "MANUAL mode",
            lambda: link.status().mode in ENGAGE_MODES,
            timeout_s=20.0,
            dt_s=dt,
            retry=lambda: live.set_mode("MANUAL"),
        )
        config = live_mpc_bounds(config, live.force_limits())
        if recorder is not None:  # the raw streams beside the recording: BASE.oculus, BASE.tlog
            base = Path(recorder.path)
            live.start_raw_recording(base.with_suffix(""))
        waypoints = np.array(scenario.waypoints_m, dtype=float)
        autonomy = Autonomy(config, mission=Mission(live.time_s, waypoints_m=waypoints))
        if recorder is not None:
            recorder.write_config(config, t_s=live.time_s)
            recorder.write(autonomy.mission)
        live.engage()
        t_engaged = live.time_s
        commands_seen = 0
        waiting: list[float] = []
        ping_command: list[tuple[float, float]] = []  # (ping arrival, clock of the command after it)
        next_truth_s = live.time_s
        while True:
            if live.time_s - t_engaged > max_s:
                break
            pairs = step_closed_loop(live, autonomy, dt, recorder=recorder)
            for message, out in pairs:
                if isinstance(message, SonarFrame):
                    pings.append(message.t_s)
                    waiting.append(message.t_s)
                if out.thrust is not None:
                    commanded = live.command_clock[commands_seen] if commands_seen < len(live.command_clock) else None
                    commands_seen += 1
                    if commanded is not None:
                        ping_command.extend((a, commanded) for a in waiting)
                        waiting = []
                for e in out.events:
                    if e.kind == "vehicle" or e.active is not None:
                        events.append(f"{e.t_s - t_engaged:.2f}s {e.kind}: {e.detail}")
            if truth_report is None:
                if autonomy.mission_progress >= len(waypoints):
                    outcome = "mission complete"
                    break
            elif live.time_s >= next_truth_s:  # the emulator's truth decides, as in the simulator's runs
                next_truth_s = live.time_s + 1.0
                if _read_truth(truth_report).get("mission_complete"):
                    outcome = "mission complete"
                    break
            if not live.engaged:
                outcome = f"autonomy off: {live.status().engage_reason}"
                break
        flown_s = live.time_s - t_engaged
        time.sleep(0.1)  # the link's thread sends the last command
        sent = sorted(t for t, _ in link.manual_control_sent())
        for arrival, commanded in ping_command:  # the first MANUAL_CONTROL out after the command
            i = bisect.bisect_left(sent, commanded)
            if i < len(sent):
                latency_s.append(sent[i] - arrival)
        reached = autonomy.mission_progress
        status = live.status()
        cloud_points = len(autonomy.cloud())
        if recorder is not None:
            recorder.write_cloud(autonomy.cloud(), t_s=live.time_s, snapshot=True)
    finally:
        try:
            live.disengage("the run ended")
            live.arm(False)
            time.sleep(0.3)  # the disarm goes out before the link closes
        finally:
            live.close()
    if latencies_out is not None:
        latencies_out.extend(latency_s)
    result: dict[str, Any] = {
        "scenario": scenario.name,
        "vehicle": vehicle,
        "sonar": sonar,
        "outcome": outcome,
        "waypoints_reached_by_estimate": int(reached),
        "waypoints_total": len(waypoints),
        "flown_s": round(flown_s, 3),
        "wall_time_s": round(time.monotonic() - wall0, 3),
        "cloud_points": cloud_points,
        "pings": len(pings),
        "thrust_commands": status.commands,
        "saturated_commands": status.saturated,
        "mpc_bounds": {"u_min": config.mpc.u_min, "u_max": config.mpc.u_max},
        "ping_to_manual_control_ms": _stats_ms(latency_s),
        "link": _plain(status.link),
        "sonar_link": _plain(status.sonar),
        "events": events,
        "raw_recordings": dict(live.raw_paths),
        "mpc_failures": autonomy.counts["mpc_failures"],
        "rejected_messages": autonomy.rejected,
    }
    if truth_report is not None:
        time.sleep(1.2)  # the emulator rewrites its report every second
        truth = _read_truth(truth_report)
        truth.pop("path", None)
        result["truth"] = truth
        result["success"] = bool(truth["mission_complete"] and truth["collisions"] == 0)
        result["collisions"] = truth["collisions"]
        result["waypoints_reached"] = truth["waypoints_reached"]
    else:
        result["success"] = outcome == "mission complete"
    return result


def _read_truth(path: str | Path) -> dict[str, Any]:
    """The emulator's report (``tiltscan emulate --report``); {} until it has written one."""
    try:
        return dict(json.loads(Path(path).read_text(encoding="utf-8")))
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _plain(status: Any) -> Any:
    """A status dataclass as JSON-ready data."""
    import dataclasses

    if dataclasses.is_dataclass(status) and not isinstance(status, type):
        return {k: _plain(v) for k, v in dataclasses.asdict(status).items()}
    if isinstance(status, dict):
        return {str(k): _plain(v) for k, v in status.items()}
    if isinstance(status, (list, tuple)):
        return [_plain(v) for v in status]
    if isinstance(status, float):
        return round(status, 4) if math.isfinite(status) else None
    return status if isinstance(status, (int, str, bool, type(None))) else str(status)
