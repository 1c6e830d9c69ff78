"""Autonomy: the stages composed as docs/architecture.md draws them, one ``step()`` per incoming message.

    Odometry  -> pose source (EKF or the paper's smoothing) -> control state, planner start, and
                 (estimator on) the poses perception projects with
    TiltAngle -> perception
    SonarFrame-> perception (frontier -> world -> map) -> cloud delta -> planner occupancy
    control tick (every accepted odometry at mpc.rate_hz): planner.step -> Trajectory ->
                 NMPC.step -> ThrustCommand

Each stage has one entry per message and returns a frozen result (:mod:`core.types`):
``PoseSource.on_odometry`` a PoseResult, ``Perception.on_sonar`` a PerceptionResult,
``Planner.step`` a PlannerOutput, ``Nmpc.step`` an NmpcResult. The Autonomy composes them into
the step's :class:`StepOutput` and reads nothing else of its stages.

The object has no thread and no clock: callers feed messages in time order and read each step's
:class:`StepOutput`. The console, the headless runner, the experiments and the benchmarks all
drive this one object. It flies one :class:`core.types.Mission` (:attr:`Autonomy.mission`,
changed with :meth:`Autonomy.set_mission`; a mission's ``reached`` waypoints count as reached, so
an edit in flight keeps its progress, :attr:`Autonomy.mission_progress`). While it holds station
(no planning), the planner's map still takes the cloud deltas at each control tick. Config
changes given to :meth:`set_config` apply at the next step.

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
from collections.abc import Callable, Mapping
from typing import Literal, Protocol, get_args

import numpy as np

from core.config import Config
from core.control.estimator import PoseSource, finite_message, make_pose_source, state_from_odometry, world_velocity
from core.control.nmpc import Nmpc
from core.control.rov_model import allocate
from core.perception.pipeline import Perception
from core.perception.registration import ScanRegistration
from core.planning.replan import Planner
from core.types import (
    AutonomyEvent,
    Cloud,
    ConfigChange,
    Message,
    Mission,
    Odometry,
    PlannerMode,
    PlannerOutput,
    SensorMessage,
    SonarFrame,
    StepOutput,
    ThrustCommand,
    TiltAngle,
    TiltCommand,
    Trajectory,
    VehicleEvent,
)
from core.vehicle import Vehicle

__all__ = ["FAILSAFES", "Autonomy", "AutonomyEvent", "Failsafe", "StepOutput", "StepRecorder", "step_closed_loop"]

Failsafe = Literal["sonar_timeout", "odometry_timeout", "planner_hold", "mpc_hold"]
FAILSAFES: tuple[Failsafe, ...] = get_args(Failsafe)


class Autonomy:
    """Perception, planning and control for one vehicle and one mission.

    ``mission`` (a :class:`core.types.Mission`): waypoints taken in order, or station keeping at
    ``hold_m`` with ``hold_yaw_rad``, or neither (None: no mission). ``set_mission`` changes it
    later; :attr:`mission` is the one in force.
    """

    def __init__(self, config: Config, *, mission: Mission | None = None):
        config.validate()
        self.config = config
        self._pending: Config | None = None
        self.pose_source: PoseSource = make_pose_source(config)
        self.perception = Perception(config)
        self.registration = ScanRegistration(config.registration)
        self.planner = Planner(config.planner)
        self.mpc = Nmpc(config.mpc, config.rov)
        self._mission = Mission(0.0)
        self._waypoints_sent = False
        self.set_mission(Mission(0.0) if mission is None else mission)
        self.trajectory: Trajectory | None = None
        self.planner_output: PlannerOutput | None = None
        self.state: np.ndarray | None = None
        self.last_thrust: ThrustCommand | None = None
        self.active: dict[str, str] = {}
        self.rejected = 0  # messages refused as malformed (NaN, wrong shape, time going backwards)
        self.gated = 0  # good odometry messages some of whose measurements the filter's gate refused
        # messages taken, control ticks, and NMPC ticks whose solve failed (over the whole run:
        # a config change that rebuilds the NMPC does not reset it)
        self.counts = {"sonar": 0, "odometry": 0, "tilt": 0, "control_ticks": 0, "mpc_failures": 0}
        self.timings_ms: dict[str, list[float]] = {}
        self.emergency_stop = False
        self._cloud_parts: list[Cloud] = []
        self._last_sonar_t: float | None = None
        self._last_odom_t: float | None = None
        self._next_control_t = -math.inf
        self._next_rebuild_t = config.autonomy.map_rebuild_s
        self._t0: float | None = None
        self._tilt_sent = False
        self._hold_here: np.ndarray | None = None
        self._last_arrival_t: float | None = None

    # -- configuration and mission --------------------------------------------------------------

    def set_config(self, config: Config) -> None:
        """Use ``config`` from the next step on (validated now, so a bad one is refused at once)."""
        config.validate()
        self._pending = config

    def _apply_pending(self) -> None:
        new, self._pending = self._pending, None
        assert new is not None
        old = self.config
        self.config = new
        self.perception.set_config(new)
        self.registration.set_config(new.registration)
        if new.planner != old.planner:
            self.planner.set_config(new.planner)
        if new.mpc != old.mpc or new.rov != old.rov:
            self.mpc = Nmpc(new.mpc, new.rov)
        if new.estimator != old.estimator or new.sync != old.sync:
            self.pose_source = make_pose_source(new)
        if new.pantilt != old.pantilt:
            self._tilt_sent = False

    @property
    def mission(self) -> Mission:
        """The mission in force (one with neither waypoints nor a hold point is no mission)."""
        return self._mission

    def set_mission(self, mission: Mission) -> None:
        """Fly ``mission`` from the next control tick on; an empty list of waypoints is no mission."""
        if not isinstance(mission, Mission):
            raise ValueError(f"mission: expected a Mission, got {type(mission).__name__}")
        if mission.waypoints_m is not None and len(mission.waypoints_m) == 0:
            mission = Mission(mission.t_s, hold_yaw_rad=mission.hold_yaw_rad)
        self._mission = mission
        self._waypoints_sent = False

    @property
    def mission_progress(self) -> int:
        """The index of the current waypoint of the mission in force (the ones before it are
        reached): the planner's, or the mission's ``reached`` until the planner has taken it; 0
        without waypoints."""
        m = self._mission
        if m.waypoints_m is None:
            return 0
        if not self._waypoints_sent or self.planner_output is None:
            return m.reached
        return self.planner_output.status.waypoint_index

    def stop(self, engaged: bool = True) -> None:
        """The pilot's emergency stop: hold the current position at once until released."""
        self.emergency_stop = bool(engaged)

    @property
    def sensor_times(self) -> dict[str, float | None]:
        """What the timeouts run on [s]: the first message's time (``first_s``), the last sonar
        frame's (``sonar_s``) and the last accepted odometry's (``odometry_s``); None: none yet."""
        return {"first_s": self._t0, "sonar_s": self._last_sonar_t, "odometry_s": self._last_odom_t}

    def resume(
        self, *, emergency_stop: bool, failsafes: Mapping[str, str], sensor_times: Mapping[str, float | None]
    ) -> None:
        """Go on from the state another Autonomy had (a recording started in the middle of a
        session, :mod:`core.io.snapshot`): the pilot's stop, the failsafes in force with their
        reasons, and :attr:`sensor_times`, so that the timeouts trip and clear when they did.
        Call it before the first step; an unknown failsafe raises ValueError naming it."""
        unknown = sorted(set(failsafes) - set(FAILSAFES))
        if unknown:
            raise ValueError(f"failsafes: unknown {unknown} (known: {FAILSAFES})")
        times = {key: sensor_times.get(key) for key in ("first_s", "sonar_s", "odometry_s")}
        for key, value in times.items():
            if value is not None and not math.isfinite(value):
                raise ValueError(f"sensor_times.{key}: must be finite or None, got {value}")
        self.stop(emergency_stop)
        self.active = {str(k): str(v) for k, v in failsafes.items()}
        self._t0, self._last_sonar_t, self._last_odom_t = times["first_s"], times["sonar_s"], times["odometry_s"]
        self._last_arrival_t = times["odometry_s"]

    # -- the step ----------------------------------------------------------------------------

    def step(self, message: SensorMessage) -> StepOutput:
        """Take one message (anything else is refused and counted in ``rejected``)."""
        t = float(getattr(message, "t_s", math.nan))
        out = StepOutput(t_s=t)
        if self._pending is not None:
            self._apply_pending()
        if self._t0 is None and math.isfinite(t):
            self._t0 = t
        try:
            match message:
                case SonarFrame():
                    self._on_sonar(message, out)
                case Odometry():
                    self._on_odometry(message, out)
                case TiltAngle():
                    self._on_tilt(message, out)
                case VehicleEvent():
                    self._on_vehicle_event(message, out)
                case _:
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
            t_s=t,
            mode=p.mode,
            min_rad=math.radians(p.sweep_min_deg),
            max_rad=math.radians(p.sweep_max_deg),
            rate_rad_s=math.radians(p.rate_deg_s),
            target_rad=math.radians(p.hold_deg),
        )

    def _on_tilt(self, tilt: TiltAngle, out: StepOutput) -> None:
        self.counts["tilt"] += 1
        self.perception.on_tilt(tilt)
        if self.config.registration.enabled:
            ended = self.registration.on_tilt(tilt.t_s, tilt.angle_rad)
            if ended and self.state is not None:
                self._register(tilt.t_s, out)

    def _register(self, t: float, out: StepOutput) -> None:
        """Register the sweep that just ended against the map (scan-to-map registration)."""
        assert self.state is not None
        t0 = time.perf_counter()
        result = self.registration.on_sweep_end(t, pivot_m=self.state[0:3])
        out.timings_ms["registration"] = 1e3 * (time.perf_counter() - t0)
        out.registration = result
        if result.status == "refused":
            out.events.append(AutonomyEvent(t, "registration_refused", result.reason))
        elif result.status == "degenerate":  # counted as such: the geometry constrains none of x, y, heading
            out.events.append(AutonomyEvent(t, "registration_degenerate", "not corrected along x, y, heading"))
        elif result.status == "accepted" and len(result.constrained) < 3:  # corrected, but not along all
            free = [d for d in ("x", "y", "heading") if d not in result.constrained]
            out.events.append(
                AutonomyEvent(
                    t,
                    "registration_partial",
                    f"corrected along {', '.join(result.constrained)}; not along {', '.join(free)}",
                )
            )

    def _on_vehicle_event(self, event: VehicleEvent, out: StepOutput) -> None:
        out.events.append(AutonomyEvent(event.t_s, "vehicle", f"{event.kind}: {event.detail}"))

    def _on_sonar(self, frame: SonarFrame, out: StepOutput) -> None:
        self.counts["sonar"] += 1
        self._last_sonar_t = frame.t_s
        t0 = time.perf_counter()
        result = self.perception.on_sonar(frame)
        out.timings_ms["perception"] = 1e3 * (time.perf_counter() - t0)
        out.timings_ms.update(result.timings_ms)
        out.frontier = result.frontier
        out.map_removed = result.removed
        if result.dropped:
            out.events.append(AutonomyEvent(frame.t_s, "dropped_frame", result.drop_reason))
        delta = result.cloud_delta
        if delta is not None and len(delta):
            out.cloud_delta = delta
            self._cloud_parts.append(delta)
        if self.config.registration.enabled and result.world_points_m is not None:
            self.registration.on_points(result.world_points_m, t_s=frame.t_s)
            if delta is not None:
                self.registration.on_kept(delta.points_m)

    def _on_odometry(self, odom: Odometry, out: StepOutput) -> None:
        self.counts["odometry"] += 1
        arrived = (self._last_arrival_t is None or odom.t_s > self._last_arrival_t) and finite_message(odom)
        if arrived and self.registration.active:
            odom = self.registration.correction.apply(odom)  # into the map's frame
        t0 = time.perf_counter()
        result = self.pose_source.on_odometry(odom)
        out.timings_ms["estimator"] = 1e3 * (time.perf_counter() - t0)
        filtered = result.odometry
        if filtered is None:
            reason = result.refusal or "refused"
            if not arrived:  # non-finite or out of order: a bad message
                out.events.append(AutonomyEvent(odom.t_s, "rejected", f"odometry refused by the pose source: {reason}"))
                self.rejected += 1
                return
            # A good message that disagrees with the filter (a jump, an outlier): not an error.
            out.events.append(AutonomyEvent(odom.t_s, "gated", f"odometry measurements not fused: {reason}"))
            self.gated += 1
            # A finite, in-order message some of whose measurements the filter gated: the
            # odometry is alive, and control rides on the filter's prediction through the gate.
            filtered = result.estimate
            self._last_arrival_t = odom.t_s
            if filtered is None:
                return
        else:
            self._last_arrival_t = odom.t_s
        # Perception projects with the filter's poses when it is on, else with the raw odometry,
        # which it smooths itself (the paper's protocol).
        self.perception.on_odometry(filtered if self.config.estimator.enabled else odom)
        self._last_odom_t = odom.t_s
        self.state = state_from_odometry(filtered)
        if self.config.registration.enabled:
            self.registration.on_position(self.state[0:3], t_s=odom.t_s, yaw_rad=float(self.state[5]))
        if odom.t_s + 1e-9 >= self._next_control_t:
            self._next_control_t = max(self._next_control_t + 1.0 / self.config.mpc.rate_hz, odom.t_s)
            self._control_tick(odom.t_s, out)

    def _map_delta(self, t: float) -> Cloud | None:
        """What the planner's map has not yet taken: the cloud deltas since the last control tick,
        or (every ``autonomy.map_rebuild_s``) none, the map being rebuilt from perception's."""
        cloud = None
        if self._cloud_parts:
            parts, self._cloud_parts = self._cloud_parts, []
            cloud = Cloud.concatenate(parts)
        if t >= self._next_rebuild_t:
            self._next_rebuild_t = t + self.config.autonomy.map_rebuild_s
            self.planner.reset_map(self.perception.kept_points_m())
            cloud = None
        return cloud

    def _planner_step(self, t: float, s: np.ndarray, out: StepOutput) -> None:
        t0 = time.perf_counter()
        cloud = self._map_delta(t)
        out.timings_ms["map_delta"] = 1e3 * (time.perf_counter() - t0)
        waypoints = None
        if not self._waypoints_sent:
            waypoints = self._mission.waypoints_m
            self._waypoints_sent = True
        t0 = time.perf_counter()
        result = self.planner.step(
            t,
            position_m=s[0:3],
            velocity_m_s=world_velocity(s),
            yaw_rad=float(s[5]),
            cloud=cloud,
            waypoints_m=waypoints,
            reached=self._mission.reached,
        )
        out.timings_ms["planner"] = 1e3 * (time.perf_counter() - t0)
        out.timings_ms["planner_occupancy"] = self.planner.timings_ms["occupancy"]  # a part of "planner"
        self.planner_output = result
        for e in result.events:
            out.events.append(AutonomyEvent(e.t_s, e.kind, e.detail))
        if result.trajectory is not self.trajectory:
            self.trajectory = result.trajectory
            out.trajectory = result.trajectory
            out.guides_m = result.guides_m
        holding = result.status.mode == PlannerMode.HOLDING.value
        self._set_failsafe(
            "planner_hold", holding and self._mission.waypoints_m is not None, result.status.reason, t, out
        )

    def _control_tick(self, t: float, out: StepOutput) -> None:
        self.counts["control_ticks"] += 1
        s = self.state
        assert s is not None
        mission = self._mission
        if mission.hold_m is None and mission.waypoints_m is not None:
            self._planner_step(t, s, out)
        else:  # not planning: the planner's map still follows the cloud (the views read it)
            cloud = self._map_delta(t)
            if cloud is not None:
                self.planner.add_cloud(cloud)
        holding = self.emergency_stop or "sonar_timeout" in self.active
        if holding:
            if self._hold_here is None:  # hold where the vehicle is when the hold begins
                self._hold_here = np.array([*s[0:3], s[5]])
            reference = self._hold_here
        else:
            self._hold_here = None
            if mission.hold_m is not None:
                reference = np.array([*mission.hold_m, mission.hold_yaw_rad])
            elif self.trajectory is not None:
                reference = self.trajectory.reference(self.mpc.horizon_times(t))
            else:
                reference = np.array([*s[0:3], s[5]])
        t0 = time.perf_counter()
        result = self.mpc.step(t_s=t, state=s, reference=reference)
        out.timings_ms["nmpc"] = 1e3 * (time.perf_counter() - t0)
        if result.failed:
            self.counts["mpc_failures"] += 1
            out.events.append(AutonomyEvent(t, "mpc_failure", result.error or "solver failure"))
        self._set_failsafe("mpc_hold", result.holding, result.error or "consecutive solver failures", t, out)
        out.prediction = result.prediction
        command = result.command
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
        self._set_failsafe(
            "sonar_timeout",
            since_sonar > a.sonar_timeout_s,
            f"no sonar frame for {since_sonar:.1f} s (limit {a.sonar_timeout_s} s)",
            t,
            out,
        )
        since_odom = t - (self._last_odom_t if self._last_odom_t is not None else start)
        tripped = since_odom > a.odometry_timeout_s
        self._set_failsafe(
            "odometry_timeout", tripped, f"no odometry for {since_odom:.1f} s (limit {a.odometry_timeout_s} s)", t, out
        )
        if tripped and out.thrust is None:
            out.thrust = self._neutral(t)  # a stale pose must not keep driving the thrusters
            self.last_thrust = out.thrust

    def _set_failsafe(self, name: Failsafe, on: bool, reason: str, t: float, out: StepOutput) -> None:
        if on and name not in self.active:
            self.active[name] = reason
            out.events.append(AutonomyEvent(t, name, reason, active=True))
        elif not on and name in self.active:
            del self.active[name]
            out.events.append(AutonomyEvent(t, name, "cleared", active=False))

    # -- reporting ---------------------------------------------------------------------------

    def cloud(self) -> Cloud:
        """The whole filtered map, as perception holds it now (a copy)."""
        return self.perception.cloud()

    def timing_summary(self) -> dict[str, dict[str, float]]:
        """Per stage: median and max [ms] over the run."""
        return {
            k: {"median": round(float(np.median(v)), 3), "max": round(float(np.max(v)), 3)}
            for k, v in self.timings_ms.items()
            if v
        }


class StepRecorder(Protocol):
    """What :func:`step_closed_loop` hands every message and every step's output to (the MCAP
    recorder of :mod:`core.io.writer`, or the console's guarded copy of it)."""

    def write(self, message: Message) -> None: ...

    def write_step(self, out: StepOutput) -> None: ...


def step_closed_loop(
    vehicle: Vehicle,
    autonomy: Autonomy,
    dt_s: float,
    *,
    recorder: StepRecorder | None = None,
    on_control: Callable[[ConfigChange | Mission], None] | None = None,
) -> list[tuple[SensorMessage, StepOutput]]:
    """One control period of the closed loop: ``vehicle`` advances ``dt_s`` [s], the Autonomy
    steps on each of its messages in order, and each step's tilt and thrust commands go back to
    the vehicle at once, before the next message. Returns ``[(message, StepOutput), ...]``.

    A ``recorder`` sees each message, then its step's output. The headless runner, the
    experiments and the console all drive the loop through this one function. A recording played
    with ``controls`` also gives the ConfigChange and Mission messages recorded during the run:
    they go, in their place in the stream, to ``on_control(message)`` (dropped without one), not
    to the Autonomy and not to the recorder."""
    pairs: list[tuple[SensorMessage, StepOutput]] = []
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
