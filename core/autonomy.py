"""Autonomy: the stages composed as DESIGN.md draws them, one ``step()`` per incoming message.

    Odometry  -> pose source (EKF or the paper's smoothing) -> control state, planner start, and
                 (estimator on) the poses perception projects with
    TiltAngle -> perception
    SonarFrame-> perception (frontier -> world -> map) -> cloud delta -> planner occupancy
    control tick (every accepted odometry at mpc.rate_hz): planner.step -> Trajectory ->
                 NMPC.step -> ThrustCommand

The object has no thread and no clock: callers feed messages in time order and read each step's
:class:`StepOutput`. The console, the headless runner, the experiments and the benchmarks all
drive this one object. Config changes given to :meth:`set_config` apply at the next step.

Failsafes, each an event with its reason when it trips and again when it clears:
``sonar_timeout`` (no frame for ``autonomy.sonar_timeout_s``: hold the current position),
``odometry_timeout`` (no accepted odometry for ``autonomy.odometry_timeout_s``: thrusters
neutral), ``planner_hold`` (the planner could not plan safely: it holds, and says why),
``mpc_hold`` (the NMPC failed ``mpc.max_failures`` times in a row and holds position).
A message that a stage refuses (a NaN, a wrong shape, a time going backwards) is counted in
``rejected`` with an event naming the reason, and the next message is processed as usual. An
odometry message the filter's gate refuses in part (an outlier, a jump) is not malformed: it is
counted in ``gated``, with a "gated" event naming the measurement groups, and control rides on
the filter's prediction through it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.config import Config
from core.control.estimator import finite_message, make_pose_source, state_from_odometry
from core.control.nmpc import Nmpc
from core.control.rov_model import allocate
from core.geometry import euler_to_matrix
from core.perception.pipeline import Perception
from core.planning.replan import Planner
from core.types import AutonomyEvent, Cloud, ConfigChange, Mission, Odometry, PlannerOutput, SonarFrame, ThrustCommand, TiltAngle, StepOutput, TiltCommand, Trajectory, VehicleEvent

__all__ = ["Autonomy", "AutonomyEvent", "StepOutput", "FAILSAFES", "exchange"]

FAILSAFES = ("sonar_timeout", "odometry_timeout", "planner_hold", "mpc_hold")


class Autonomy:
    """Perception, planning and control for one vehicle and one mission.

    ``waypoints_m`` (K, 3): a mission of waypoints taken in order; or ``hold_m`` (3,) with
    ``hold_yaw_rad``: station keeping there. ``set_mission`` changes it later.
    """

    def __init__(self, config: Config, *, waypoints_m=None, hold_m=None, hold_yaw_rad: float = 0.0):
        config.validate()
        self.config = config
        self._pending: Config | None = None
        self.pose_source = make_pose_source(config)
        self.perception = Perception(config)
        self.planner = Planner(config.planner)
        self.mpc = Nmpc(config.mpc, config.rov)
        self.waypoints_m: np.ndarray | None = None
        self.hold_m: np.ndarray | None = None
        self.hold_yaw_rad = float(hold_yaw_rad)
        self.set_mission(waypoints_m=waypoints_m, hold_m=hold_m, hold_yaw_rad=hold_yaw_rad)
        self.trajectory: Trajectory | None = None
        self.planner_output: PlannerOutput | None = None
        self.state: np.ndarray | None = None
        self.last_thrust: ThrustCommand | None = None
        self.active: dict[str, str] = {}
        self.rejected = 0  # messages refused as malformed (NaN, wrong shape, time going backwards)
        self.gated = 0  # good odometry messages some of whose measurements the filter's gate refused
        self.counts = {"sonar": 0, "odometry": 0, "tilt": 0, "control_ticks": 0}
        self.timings_ms: dict[str, list[float]] = {}
        self.emergency_stop = False
        self._cloud_parts: list[Cloud] = []
        self._last_sonar_t: float | None = None
        self._last_odom_t: float | None = None
        self._next_control_t = -math.inf
        self._next_rebuild_t = config.autonomy.map_rebuild_s
        self._t0: float | None = None
        self._tilt_sent = False
        self._waypoints_sent = False
        self._hold_here: np.ndarray | None = None
        self._last_arrival_t: float | None = None

    # -- configuration and mission --------------------------------------------------------------

    def set_config(self, config: Config) -> None:
        """Use ``config`` from the next step on (validated now, so a bad one is refused at once)."""
        config.validate()
        self._pending = config

    def _apply_pending(self) -> None:
        new, self._pending = self._pending, None
        old = self.config
        self.config = new
        self.perception.set_config(new)
        if new.planner != old.planner:
            self.planner.set_config(new.planner)
        if new.mpc != old.mpc or new.rov != old.rov:
            self.mpc = Nmpc(new.mpc, new.rov)
        if new.estimator != old.estimator or new.sync != old.sync:
            self.pose_source = make_pose_source(new)
        if new.pantilt != old.pantilt:
            self._tilt_sent = False

    def set_mission(self, *, waypoints_m=None, hold_m=None, hold_yaw_rad: float | None = None) -> None:
        if waypoints_m is not None and len(waypoints_m):
            wps = np.asarray(waypoints_m, dtype=np.float64)
            if wps.ndim != 2 or wps.shape[1] != 3 or not np.all(np.isfinite(wps)):
                raise ValueError(f"waypoints_m: expected finite (K, 3), got shape {wps.shape}")
            self.waypoints_m, self.hold_m = wps, None
        elif hold_m is not None:
            h = np.asarray(hold_m, dtype=np.float64)
            if h.shape != (3,) or not np.all(np.isfinite(h)):
                raise ValueError(f"hold_m: expected a finite (3,), got {hold_m!r}")
            self.waypoints_m, self.hold_m = None, h
        else:
            self.waypoints_m, self.hold_m = None, None
        if hold_yaw_rad is not None:
            self.hold_yaw_rad = float(hold_yaw_rad)
        self._waypoints_sent = False

    def stop(self, engaged: bool = True) -> None:
        """The pilot's emergency stop: hold the current position at once until released."""
        self.emergency_stop = bool(engaged)

    # -- the step ----------------------------------------------------------------------------

    def step(self, message) -> StepOutput:
        t = float(getattr(message, "t_s", math.nan))
        out = StepOutput(t_s=t)
        if self._pending is not None:
            self._apply_pending()
        if self._t0 is None and math.isfinite(t):
            self._t0 = t
        try:
            if isinstance(message, SonarFrame):
                self._on_sonar(message, out)
            elif isinstance(message, Odometry):
                self._on_odometry(message, out)
            elif isinstance(message, TiltAngle):
                self.counts["tilt"] += 1
                self.perception.step(message)
            elif isinstance(message, VehicleEvent):
                out.events.append(AutonomyEvent(t, "vehicle", f"{message.kind}: {message.detail}"))
            else:
                raise ValueError(f"message: Autonomy does not take {type(message).__name__}")
        except ValueError as exc:
            self.rejected += 1
            out.events.append(AutonomyEvent(t if math.isfinite(t) else -1.0, "rejected", str(exc)))
        if not self._tilt_sent and math.isfinite(t):
            out.tilt = self._tilt_command(t)
            self._tilt_sent = True
        if math.isfinite(t):
            self._check_timeouts(t, out)
        for name, value in out.timings_ms.items():
            self.timings_ms.setdefault(name, []).append(value)
        return out

    def _tilt_command(self, t: float) -> TiltCommand:
        p = self.config.pantilt
        return TiltCommand(
            t_s=t, mode=p.mode, min_rad=math.radians(p.sweep_min_deg), max_rad=math.radians(p.sweep_max_deg),
            rate_rad_s=math.radians(p.rate_deg_s), target_rad=math.radians(p.hold_deg),
        )

    def _on_sonar(self, frame: SonarFrame, out: StepOutput) -> None:
        self.counts["sonar"] += 1
        self._last_sonar_t = frame.t_s
        dropped_before = self.perception.projector.dropped_total
        t0 = time.perf_counter()
        delta = self.perception.step(frame)
        out.timings_ms["perception"] = 1e3 * (time.perf_counter() - t0)
        for k, v in self.perception.timings_ms.items():
            out.timings_ms[k] = v
        if self.perception.projector.dropped_total > dropped_before:
            out.events.append(AutonomyEvent(frame.t_s, "dropped_frame", self.perception.projector.last_drop_reason))
        if delta is not None and len(delta):
            out.cloud_delta = delta
            self._cloud_parts.append(delta)

    def _on_odometry(self, odom: Odometry, out: StepOutput) -> None:
        self.counts["odometry"] += 1
        arrived = (self._last_arrival_t is None or odom.t_s > self._last_arrival_t) and finite_message(odom)
        filtered = self.pose_source.step(odom)
        if filtered is None:
            reason = getattr(self.pose_source, "last_refusal", "") or "refused"
            if not arrived:  # non-finite or out of order: a bad message
                out.events.append(AutonomyEvent(odom.t_s, "rejected", f"odometry refused by the pose source: {reason}"))
                self.rejected += 1
                return
            # A good message that disagrees with the filter (a jump, an outlier): not an error.
            out.events.append(AutonomyEvent(odom.t_s, "gated", f"odometry measurements not fused: {reason}"))
            self.gated += 1
            # A finite, in-order message some of whose measurements the filter gated: the
            # odometry is alive, and control rides on the filter's prediction through the gate.
            estimate = getattr(self.pose_source, "estimate", None)
            filtered = estimate() if estimate is not None else None
            self._last_arrival_t = odom.t_s
            if filtered is None:
                return
        else:
            self._last_arrival_t = odom.t_s
        # Perception projects with the filter's poses when it is on, else with the raw odometry,
        # which it smooths itself (the paper's protocol).
        self.perception.step(filtered if self.config.estimator.enabled else odom)
        self._last_odom_t = odom.t_s
        self.state = state_from_odometry(filtered)
        if odom.t_s + 1e-9 >= self._next_control_t:
            self._next_control_t = max(self._next_control_t + 1.0 / self.config.mpc.rate_hz, odom.t_s)
            self._control_tick(odom.t_s, out)

    def _planner_step(self, t: float, out: StepOutput) -> None:
        s = self.state
        velocity_w = euler_to_matrix(s[3], s[4], s[5]) @ s[6:9]
        cloud = None
        if self._cloud_parts:
            parts, self._cloud_parts = self._cloud_parts, []
            cloud = Cloud(
                np.concatenate([c.points_m for c in parts]), np.concatenate([c.t_s for c in parts]),
                np.concatenate([c.intensity for c in parts]),
            )
        if t >= self._next_rebuild_t:
            self._next_rebuild_t = t + self.config.autonomy.map_rebuild_s
            self.planner.reset_map(self.perception.cloud())
            cloud = None
        waypoints = None
        if not self._waypoints_sent:
            waypoints = self.waypoints_m
            self._waypoints_sent = True
        t0 = time.perf_counter()
        result = self.planner.step(t, position_m=s[0:3], velocity_m_s=velocity_w, yaw_rad=float(s[5]), cloud=cloud,
                                   waypoints_m=waypoints)
        out.timings_ms["planner"] = 1e3 * (time.perf_counter() - t0)
        self.planner_output = result
        for e in result.events:
            out.events.append(AutonomyEvent(e.t_s, e.kind, e.detail))
        if result.trajectory is not self.trajectory:
            self.trajectory = result.trajectory
            out.trajectory = result.trajectory
        self._set_failsafe("planner_hold", result.status.mode == "holding" and self.waypoints_m is not None,
                           result.status.reason, t, out)

    def _control_tick(self, t: float, out: StepOutput) -> None:
        self.counts["control_ticks"] += 1
        s = self.state
        if self.hold_m is None and self.waypoints_m is not None:
            self._planner_step(t, out)
        holding = self.emergency_stop or "sonar_timeout" in self.active
        if holding:
            if self._hold_here is None:  # hold where the vehicle is when the hold begins
                self._hold_here = np.array([*s[0:3], s[5]])
            reference = self._hold_here
        else:
            self._hold_here = None
            if self.hold_m is not None:
                reference = np.array([*self.hold_m, self.hold_yaw_rad])
            elif self.trajectory is not None:
                times = t + self.mpc.dt_s * np.arange(self.mpc.N + 1)
                reference = self.trajectory.reference(times)
            else:
                reference = np.array([*s[0:3], s[5]])
        t0 = time.perf_counter()
        failures_before = self.mpc.failures
        command = self.mpc.step(t_s=t, state=s, reference=reference)
        out.timings_ms["nmpc"] = 1e3 * (time.perf_counter() - t0)
        if self.mpc.failures > failures_before:
            out.events.append(AutonomyEvent(t, "mpc_failure", self.mpc.last_error or "solver failure"))
        self._set_failsafe("mpc_hold", bool(self.mpc.holding), self.mpc.last_error or "consecutive solver failures", t, out)
        out.prediction = self.mpc.prediction
        if "odometry_timeout" in self.active:
            command = self._neutral(t)
        out.thrust = command
        self.last_thrust = command

    @staticmethod
    def _neutral(t: float) -> ThrustCommand:
        return ThrustCommand(t, np.zeros(4), allocate(np.zeros(4), thruster_max_n=1.0))

    def _check_timeouts(self, t: float, out: StepOutput) -> None:
        a = self.config.autonomy
        start = self._t0 if self._t0 is not None else t
        since_sonar = t - (self._last_sonar_t if self._last_sonar_t is not None else start)
        self._set_failsafe("sonar_timeout", since_sonar > a.sonar_timeout_s,
                           f"no sonar frame for {since_sonar:.1f} s (limit {a.sonar_timeout_s} s)", t, out)
        since_odom = t - (self._last_odom_t if self._last_odom_t is not None else start)
        tripped = since_odom > a.odometry_timeout_s
        self._set_failsafe("odometry_timeout", tripped, f"no odometry for {since_odom:.1f} s (limit {a.odometry_timeout_s} s)", t, out)
        if tripped and out.thrust is None:
            out.thrust = self._neutral(t)  # a stale pose must not keep driving the thrusters
            self.last_thrust = out.thrust

    def _set_failsafe(self, name: str, on: bool, reason: str, t: float, out: StepOutput) -> None:
        if on and name not in self.active:
            self.active[name] = reason
            out.events.append(AutonomyEvent(t, name, reason, active=True))
        elif not on and name in self.active:
            del self.active[name]
            out.events.append(AutonomyEvent(t, name, "cleared", active=False))

    # -- reporting ---------------------------------------------------------------------------

    def timing_summary(self) -> dict[str, dict[str, float]]:
        """Per stage: median and max [ms] over the run."""
        return {
            k: {"median": round(float(np.median(v)), 3), "max": round(float(np.max(v)), 3)}
            for k, v in self.timings_ms.items()
            if v
        }


def exchange(vehicle, autonomy: Autonomy, dt_s: float, *, recorder=None, on_control=None) -> list:
    """One control period of the closed loop: ``vehicle`` (any :class:`core.vehicle.Vehicle`)
    advances ``dt_s``, the Autonomy steps on each message in order, and its commands go back to
    the vehicle at once. Returns ``[(message, StepOutput), ...]``. A ``recorder`` (with
    ``write(message)`` and ``write_step(step_output)``) sees both. The headless runner, the
    experiments and the console all drive the loop through this one function. A recording played with ``controls`` also
    gives the ConfigChange and Mission messages recorded during the run: they go, in their
    place in the stream, to ``on_control(message)`` (dropped without one), not to the Autonomy."""
    pairs = []
    for message in vehicle.step(dt_s):
        if isinstance(message, (ConfigChange, Mission)):
            if on_control is not None:
                on_control(message)
            continue
        if recorder is not None:
            recorder.write(message)
        out = autonomy.step(message)
        if recorder is not None:
            recorder.write_step(out)
        if out.tilt is not None:
            vehicle.command_tilt(out.tilt)
        if out.thrust is not None:
            vehicle.command_thrust(out.thrust)
        pairs.append((message, out))
    return pairs
