"""The planning stage: the replanning policy around the EGO planner, with one ``step()``.

:class:`Planner` owns the occupancy grid and the :class:`~core.planning.ego.EgoPlanner`. Each
``step(t_s, position_m=..., velocity_m_s=..., cloud=..., waypoints_m=...)`` takes what has
arrived since the last one (a cloud *delta*, the vehicle's odometry, the mission when it is set
or changes) and returns a :class:`core.types.PlannerOutput`: the trajectory to follow now, the
status and the events. The policy:

- **Waypoints in order.** The current waypoint is reached when the vehicle is within
  ``goal_tolerance_m`` of it; then the next one becomes current (event ``waypoint_reached``), after
  the last ``mission_complete`` (mode ``done``; the trajectory ends at rest on it). The mission's
  *progress* is the index of the current waypoint: the ones before it are reached.
- **A mission given or edited.** Passing ``waypoints_m`` with ``reached`` (default 0) that
  differ from the current waypoints or progress flies those waypoints from index ``reached``: the
  ones before it count as reached, the one at it is the current target (event ``mission``). A new
  mission passes 0; an edit in flight (a waypoint added, or one moved) passes the progress it had,
  so reached waypoints stay reached and the current target stays current, at its new place if it
  was the one moved. ``reached`` equal to the number of waypoints completes the mission at once.
  The leg then starts at the waypoint before the current one (its place in the new list), or at
  the vehicle for the first. The same waypoints with the same progress change nothing.
- **Local goal.** The global path is the leg from the previous waypoint (the vehicle's position
  when the mission started, for the first) to the current one. The local goal is the point
  ``planning_horizon_m`` ahead of the start's projection onto the leg, but not beyond the
  waypoint (the trajectory comes to rest on each waypoint, as EGO's waypoint mode does). When it
  lies in or within half a cell of an inflated cell it is moved back along the leg, a quarter cell
  at a time, to the first point clear of that ("clipped to known free space": the cloud only tells
  occupied from not-occupied, so free means not inflated). If the waypoint itself is inflated and
  the vehicle has come as close as that allows, the planner holds and says so.
- **When.** At ``replan_rate_hz``; at once for a new mission, a waypoint reached, a config change;
  and at once (``collision_replan``) when a cloud delta makes the rest of the current trajectory
  touch an inflated cell.
- **Start state.** The current trajectory's state (position, velocity, acceleration) at ``t_s``
  while odometry is within ``replan_start_tolerance_m`` of it, so consecutive trajectories join
  smoothly; otherwise odometry's position and velocity (velocity clipped to ``max_vel_m_s``) at
  zero acceleration.
- **Escape.** If the start lies inside the inflation (new points mapped next to the vehicle, or
  odometry noise) but not in an occupied cell, a short straight move to the nearest free cell
  within ``inflation_m + 2 resolution_m`` is issued (event ``escape``), provided it crosses no
  occupied cell; normal planning resumes from there.
- **Back-off.** If planning fails from a start in the near shell (free, but within
  ``astar_near_margin_m`` of the inflation: the curve's first control points are fixed by the
  start state, so it cannot turn away in time), a short straight move to the nearest cell clear
  of the shell is issued instead (event ``escape``, saying why), provided it stays out of the
  inflation. Without it a vehicle stopped beside an obstacle held there for ever.
- **Failure.** A failed replan keeps the current trajectory if it is still collision-free and the
  replan was not caused by a collision; otherwise the output is a stop-and-hold trajectory (at the
  current reference point while odometry is near it, else at the odometry position) carrying the
  reason (event ``hold``). A colliding trajectory is never returned. Holding, the planner keeps
  trying at ``replan_rate_hz``.

Yaw: the trajectory's own (direction of horizontal motion, the previous yaw while nearly
stationary); ``yaw_rad`` (from odometry) seeds it when there is no trajectory yet.

**States** (:class:`core.types.PlannerMode`, the status's ``mode``) and their transitions:

    IDLE     --mission-->            TRACKING, or HOLDING while the trajectory is a hold
    TRACKING --replan failed, hold-->  HOLDING      --replanned-->        TRACKING
    TRACKING, HOLDING --last waypoint reached-->    DONE (also at once, for a mission given with
                                                     every waypoint reached)
    DONE     --new mission-->        TRACKING or HOLDING, as from IDLE

A new mission also goes through the mission transition from TRACKING or HOLDING. Before any
mission the planner holds where the vehicle is ("no mission") without leaving IDLE, and once done
it may issue a hold (the end of the trajectory met a new obstacle) without leaving DONE.
"""

from __future__ import annotations

import collections
import logging
import math
import time

import numpy as np
import numpy.typing as npt

from core.config import PlannerConfig
from core.planning import bspline
from core.planning.astar import prepare_native
from core.planning.ego import EgoPlanner
from core.planning.occupancy import NEAR, Occupancy
from core.types import (
    Cloud,
    PlannerEvent,
    PlannerEventKind,
    PlannerMode,
    PlannerOutput,
    PlannerStatus,
    Trajectory,
    as_array,
)

__all__ = ["TRANSITIONS", "Planner"]

_log = logging.getLogger(__name__)

_MAP_FIELDS = (
    "map_size_m",
    "resolution_m",
    "inflation_m",
    "ground_height_m",
    "ceiling_z_m",
    "map_center_xy_m",
    "astar_near_margin_m",
)

_IDLE, _TRACKING, _HOLDING, _DONE = PlannerMode.IDLE, PlannerMode.TRACKING, PlannerMode.HOLDING, PlannerMode.DONE

TRANSITIONS: dict[PlannerMode, frozenset[PlannerMode]] = {
    _IDLE: frozenset({_TRACKING, _HOLDING}),  # a mission
    _TRACKING: frozenset({_TRACKING, _HOLDING, _DONE}),  # a new mission, a hold, the last waypoint
    _HOLDING: frozenset({_TRACKING, _HOLDING, _DONE}),  # a new mission, a replan, the last waypoint
    _DONE: frozenset({_TRACKING, _HOLDING}),  # a new mission
}
"""The planner's allowed state changes (see the module docstring)."""


def _vec(name: str, value: npt.ArrayLike) -> np.ndarray:
    """A finite 3-vector as a writable float64 array, or a ValueError naming ``name``."""
    return np.array(as_array(name, value, (3,)))


class Planner:
    """The planning stage (see the module docstring). ``Planner(config)`` with a
    :class:`core.config.PlannerConfig`."""

    def __init__(self, config: PlannerConfig):
        self.config = config
        # The compiled A* is built (or found in the cache) here, not at the first replan of a
        # running loop; without it the Python search runs, and this says why.
        self.native_error = prepare_native()
        if self.native_error is not None:
            _log.warning("A* runs its Python search loop (slower): %s", self.native_error)
        self.occupancy = Occupancy(config)
        self.ego = EgoPlanner(config, self.occupancy)
        self._trajectory: Trajectory | None = None
        self._waypoints: np.ndarray | None = None
        self._index = 0
        self._leg_start: np.ndarray | None = None
        self._mode = _IDLE
        self._last_attempt_s = -math.inf
        self._replan_requested = False
        self._guides: tuple[np.ndarray, ...] = ()
        self._last_replan_ms = 0.0
        self.replans = 0
        self.failures = 0
        self.replan_ms: collections.deque[float] = collections.deque(maxlen=100000)
        self.timings_ms = {"occupancy": 0.0, "check": 0.0, "replan": 0.0}

    # -- configuration and map -----------------------------------------------------------------

    @property
    def trajectory(self) -> Trajectory | None:
        return self._trajectory

    @property
    def mode(self) -> PlannerMode:
        return self._mode

    def set_config(self, config: PlannerConfig) -> None:
        """Apply new settings; a change of the map's geometry re-grids the occupied cells (at
        their centres). Replans at the next step."""
        old = self.config
        self.config = config
        if any(getattr(old, f) != getattr(config, f) for f in _MAP_FIELDS):
            centres = self.occupancy.occupied_centres()
            self.occupancy = Occupancy(config)
            self.occupancy.add(centres)
        self.ego.set_config(config, self.occupancy)
        self._replan_requested = True

    def reset_map(self, cloud: Cloud | npt.ArrayLike | None = None) -> None:
        """Make the map exactly a whole cloud's (the perception map rejects points over time;
        deltas only add), or forget it when ``cloud`` is None. ``cloud``: a :class:`Cloud` or its
        points alone, (N, 3) [m] in W. Only the cells that changed, and the blocks next to
        removed ones, are recomputed (:meth:`Occupancy.sync`). Replans at the next step."""
        if cloud is None:
            self.occupancy.clear()
        elif isinstance(cloud, Cloud):
            self.occupancy.sync(cloud.points_m)
        else:
            try:
                self.occupancy.sync(cloud)
            except ValueError as exc:
                raise ValueError(f"cloud: expected a Cloud or points (N, 3) [m]: {exc}") from None
        self._replan_requested = True

    def add_cloud(self, cloud: Cloud) -> int:
        """Add a cloud delta to the map between steps (while the vehicle holds station and
        nothing is planned); returns how many cells became occupied. The next step replans."""
        if not isinstance(cloud, Cloud):
            raise ValueError(f"cloud: expected Cloud, got {type(cloud).__name__}")
        added = self.occupancy.add(cloud.points_m) if len(cloud) else 0
        if added:
            self._replan_requested = True
        return added

    # -- the step ------------------------------------------------------------------------------

    def step(
        self,
        t_s: float,
        *,
        position_m: npt.ArrayLike,
        velocity_m_s: npt.ArrayLike,
        yaw_rad: float | None = None,
        cloud: Cloud | None = None,
        waypoints_m: npt.ArrayLike | None = None,
        reached: int = 0,
    ) -> PlannerOutput:
        """One planning step at ``t_s`` [s]: ``position_m`` (3,) and ``velocity_m_s`` (3,) in W
        (from odometry), optional ``yaw_rad``, the cloud *delta* since
        the last step (or None) and the mission's waypoints (K, 3) [m] when set or changed (None
        keeps the current ones), flown from index ``reached`` (0 .. K: the waypoints before it
        count as reached; see the module docstring). Waypoints must be finite and inside the
        planner's map. The output's ``guides_m`` are the A* guides of the latest EGO plan."""
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s: must be finite, got {t_s}")
        pos = _vec("position_m", position_m)
        vel = _vec("velocity_m_s", velocity_m_s)
        if yaw_rad is not None and not math.isfinite(float(yaw_rad)):
            raise ValueError(f"yaw_rad: must be finite, got {yaw_rad}")
        if cloud is not None and not isinstance(cloud, Cloud):
            raise ValueError(f"cloud: expected Cloud or None, got {type(cloud).__name__}")
        events: list[PlannerEvent] = []
        cfg = self.config

        t0 = time.perf_counter()
        new_cells = self.occupancy.add(cloud.points_m) if cloud is not None and len(cloud) else 0
        self.timings_ms["occupancy"] = 1e3 * (time.perf_counter() - t0)

        completed_now = False
        if waypoints_m is not None:
            wps = self._check_waypoints(waypoints_m)
            first = self._check_reached(reached, wps.shape[0])
            if (
                self._waypoints is None
                or wps.shape != self._waypoints.shape
                or not np.array_equal(wps, self._waypoints)
                or first != self._index
            ):
                self._waypoints = wps
                self._index = first
                self._leg_start = wps[first - 1].copy() if first > 0 else pos.copy()
                cur = self._trajectory
                self._enter(_HOLDING if cur is None or cur.is_hold else _TRACKING)
                self._replan_requested = True
                progress = f", from waypoint {first}" if first else ""
                events.append(PlannerEvent(t, "mission", f"{wps.shape[0]} waypoints{progress}"))
                if first == wps.shape[0]:
                    self._enter(_DONE)
                    completed_now = True
                    events.append(PlannerEvent(t, "mission_complete", f"{first} waypoints (all reached before)"))

        yaw_now = self._current_yaw(t, yaw_rad)
        if self._waypoints is None:
            self._set_hold(t, pos, yaw_now, "no mission", events, announce=False)
            return self._output(t, events)

        while self._mode is not _DONE and np.linalg.norm(pos - self._waypoints[self._index]) <= cfg.goal_tolerance_m:
            events.append(
                PlannerEvent(
                    t, "waypoint_reached", f"waypoint {self._index} {self._waypoints[self._index].round(2).tolist()}"
                )
            )
            self._leg_start = self._waypoints[self._index].copy()
            self._index += 1
            self._replan_requested = True
            if self._index == self._waypoints.shape[0]:
                self._enter(_DONE)
                events.append(PlannerEvent(t, "mission_complete", f"{self._index} waypoints"))

        t1 = time.perf_counter()
        collides = False
        if new_cells and self._trajectory is not None and not self._trajectory.is_hold:
            collides = self._blocked_from(self._trajectory, t)
        self.timings_ms["check"] = 1e3 * (time.perf_counter() - t1)

        if self._mode is _DONE:
            if collides or self._trajectory is None or completed_now:
                self._set_hold(
                    t,
                    pos,
                    yaw_now,
                    "mission complete; the end of the trajectory met a new obstacle"
                    if collides
                    else "mission complete",
                    events,
                )
            return self._output(t, events)

        period_over = t - self._last_attempt_s >= 1.0 / cfg.replan_rate_hz - 1e-9
        due = self._replan_requested or self._trajectory is None or period_over
        if collides or due:
            self._replan(t, pos, vel, yaw_now, collision=collides, events=events)
        return self._output(t, events)

    # -- internals -----------------------------------------------------------------------------

    def _enter(self, mode: PlannerMode) -> None:
        """Change state along one of :data:`TRANSITIONS` (anything else is a bug in this module)."""
        if mode not in TRANSITIONS[self._mode]:
            raise RuntimeError(f"planner: no transition from {self._mode.value} to {mode.value}")
        self._mode = mode

    def _follow(self, trajectory: Trajectory, *, hold: bool) -> None:
        """Follow ``trajectory`` from now on: a hold outside IDLE and DONE makes the planner HOLDING,
        a planned one TRACKING."""
        self._trajectory = trajectory
        if self._mode not in (_IDLE, _DONE):
            self._enter(_HOLDING if hold else _TRACKING)

    def _check_waypoints(self, waypoints_m: npt.ArrayLike | None) -> np.ndarray:
        try:
            wps = np.array(waypoints_m, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"waypoints_m: cannot convert to a float array ({exc})") from None
        if wps.ndim != 2 or wps.shape[1] != 3 or wps.shape[0] < 1:
            raise ValueError(f"waypoints_m: expected shape (K >= 1, 3), got {wps.shape}")
        for i, w in enumerate(wps):
            if not np.all(np.isfinite(w)):
                raise ValueError(f"waypoints_m[{i}]: must be finite, got {w.tolist()}")
        inside = self.occupancy.contains(wps)
        for k in np.flatnonzero(~inside):
            raise ValueError(
                f"waypoints_m[{k}]: {wps[k].tolist()} lies outside the planner's map "
                f"{self.occupancy.origin_m.tolist()} .. {self.occupancy.upper_m.tolist()}"
            )
        return wps

    @staticmethod
    def _check_reached(reached: object, count: int) -> int:
        if isinstance(reached, bool) or not isinstance(reached, (int, np.integer)) or not 0 <= reached <= count:
            raise ValueError(f"reached: must be an integer in 0..{count} (the waypoints given), got {reached!r}")
        return int(reached)

    def _current_yaw(self, t: float, yaw_rad: float | None) -> float:
        if self._trajectory is not None:
            return self._trajectory.yaw_at(t)
        return 0.0 if yaw_rad is None else float(yaw_rad)

    def _blocked_from(self, traj: Trajectory, t: float) -> bool:
        """The rest of ``traj`` from ``t`` may touch an inflated cell (see
        :meth:`EgoPlanner.curve_blocked`)."""
        tau = min(max(t - traj.t0_s, 0.0), traj.duration_s)
        return bool(self.ego.curve_blocked(np.asarray(traj.control_points_m), from_knots=tau / traj.dt_s).any())

    def _start_state(self, t: float, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cur = self._trajectory
        if cur is not None:
            p_ref, v_ref, _ = cur.sample(t)
            if np.linalg.norm(p_ref - pos) <= self.config.replan_start_tolerance_m:
                if cur.is_hold or t >= cur.t_end_s:
                    return p_ref, np.zeros(3), np.zeros(3)
                tau = min(max(t - cur.t0_s, 0.0), cur.duration_s)
                a_ref = bspline.evaluate(cur.control_points_m, cur.dt_s, [tau], derivative=2)[0]
                return p_ref, v_ref, a_ref
        return pos.copy(), vel.copy(), np.zeros(3)

    def _local_goal(self, start: np.ndarray) -> tuple[np.ndarray | None, str]:
        cfg = self.config
        a = self._leg_start
        assert a is not None and self._waypoints is not None  # set together with the waypoints
        b = self._waypoints[self._index]
        leg = b - a
        length = float(np.linalg.norm(leg))
        if length < 1e-9:
            s0, direction = 0.0, np.zeros(3)
        else:
            direction = leg / length
            s0 = min(max(float((start - a) @ direction), 0.0), length)
        s_goal = min(s0 + cfg.planning_horizon_m, length)
        step = self.occupancy.resolution_m / 4.0
        s = np.arange(s_goal, s0 - 1e-9, -step) if s_goal > s0 else np.array([s_goal])
        candidates = a + s[:, None] * direction
        free = self.ego.goal_clear(candidates)
        if not free.any():
            return None, f"no free point on the global path to waypoint {self._index} ahead of the vehicle"
        goal = candidates[int(np.argmax(free))]
        if not free[0]:
            near = np.linalg.norm(goal - start) <= cfg.goal_tolerance_m
            if near and s_goal >= length - 1e-9:
                return None, f"waypoint {self._index} {b.round(2).tolist()} lies inside an inflated obstacle"
        return goal, ""

    def _replan(
        self, t: float, pos: np.ndarray, vel: np.ndarray, yaw_now: float, *, collision: bool, events: list[PlannerEvent]
    ) -> None:
        self._last_attempt_s = t
        self._replan_requested = False
        t0 = time.perf_counter()
        p0, v0, a0 = self._start_state(t, pos, vel)
        ok, traj, reason, note = False, None, "", ""
        kind: PlannerEventKind = "replanned"
        keep_allowed = not collision
        planned = False
        if self.occupancy.inflated(p0[None])[0]:
            traj, reason = self._escape(t, p0, v0, a0, yaw_now)
            ok, kind = traj is not None, "escape"
        else:
            goal, reason = self._local_goal(p0)
            if goal is None:
                keep_allowed = False  # the mission itself is blocked: say so by holding
            else:
                result = self.ego.plan(
                    start_m=p0, goal_m=goal, start_velocity_m_s=v0, start_acceleration_m_s2=a0, t0_s=t, yaw0_rad=yaw_now
                )
                planned = True
                self._guides = result.guides_m
                ok, traj, reason = result.ok, result.trajectory, result.reason
                kind = "collision_replan" if collision else "replanned"
                if result.stats.get("start_velocity_scaled"):
                    note = f", start speed scaled by {1.0 / result.stats['time_ratio']:.2f} to meet the limits"
        if not ok and planned and self._backoff_allowed(p0):
            back, _back_reason = self._escape(t, p0, v0, a0, yaw_now, back_off=True)
            if back is not None:
                ok, traj, kind = True, back, "escape"
                note = f" (backing off from the inflation: {reason})"
        ms = 1e3 * (time.perf_counter() - t0)
        self._last_replan_ms = ms
        self.timings_ms["replan"] = ms
        self.replan_ms.append(ms)
        if ok:
            assert traj is not None
            self.replans += 1
            self._follow(traj, hold=False)
            events.append(
                PlannerEvent(t, kind, f"{ms:.1f} ms, {traj.duration_s:.1f} s to {traj.end_m.round(2).tolist()}{note}")
            )
            return
        self.failures += 1
        cur = self._trajectory
        keep = keep_allowed and cur is not None and not cur.is_hold and not self._blocked_from(cur, t)
        events.append(PlannerEvent(t, "failure", reason + ("; keeping the previous trajectory" if keep else "")))
        if not keep:
            self._set_hold(t, pos, yaw_now, reason, events)

    def _backoff_allowed(self, p0: np.ndarray) -> bool:
        """A failed plan from a start in the near shell (just outside the inflation, where the
        curve's fixed first control points leave it no room to turn) backs off first."""
        return bool(self.occupancy.classes(p0[None])[0] == NEAR)

    def _escape(
        self, t: float, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, yaw_now: float, *, back_off: bool = False
    ) -> tuple[Trajectory | None, str]:
        """A short straight move: out of the inflation to the nearest free cell, or (``back_off``)
        from the near shell to the nearest cell clear of it, never through an inflated cell."""
        occ = self.occupancy
        if occ.occupied(p0[None])[0]:
            return None, "the vehicle's position lies in an occupied cell"
        reach = (occ.near_margin_m if back_off else occ.inflation_m) + 2.0 * occ.resolution_m
        target = occ.nearest_free(p0, max_radius_m=reach, clear_of_near=back_off)
        if target is None:
            return None, "the vehicle lies deep inside the inflation: no free cell nearby to escape to"
        traj = self.ego.straight(
            start_m=p0, goal_m=target, start_velocity_m_s=v0, start_acceleration_m_s2=a0, t0_s=t, yaw0_rad=yaw_now
        )
        n = max(2, math.ceil(traj.duration_s * self.config.max_vel_m_s / (occ.resolution_m / 4.0)) + 1)
        pos, _, _ = traj.sample_many(np.linspace(traj.t0_s, traj.t_end_s, n))
        if (occ.inflated(pos) if back_off else occ.occupied(pos)).any():
            return None, "the escape from the inflation would cross an occupied cell"
        return traj, ""

    def _set_hold(
        self, t: float, pos: np.ndarray, yaw: float, reason: str, events: list[PlannerEvent], *, announce: bool = True
    ) -> None:
        cur = self._trajectory
        if cur is not None and cur.is_hold:
            if cur.hold_reason == reason:
                return
            point = cur.control_points_m[0]
        elif cur is not None and np.linalg.norm(cur.sample(t)[0] - pos) <= self.config.replan_start_tolerance_m:
            point = cur.sample(t)[0]
        else:
            point = pos
        self._follow(Trajectory.hold(point, t0_s=t, yaw_rad=yaw, reason=reason), hold=True)
        if announce:
            events.append(PlannerEvent(t, "hold", reason))

    def _output(self, t: float, events: list[PlannerEvent]) -> PlannerOutput:
        traj = self._trajectory
        assert traj is not None  # every step sets one before its output
        n = 0 if self._waypoints is None else int(self._waypoints.shape[0])
        status = PlannerStatus(
            t_s=t,
            mode=self._mode.value,
            waypoint_index=self._index,
            waypoint_count=n,
            local_goal_m=None if traj.is_hold else traj.end_m,
            replan_ms=self._last_replan_ms,
            replans=self.replans,
            failures=self.failures,
            reason=traj.hold_reason,
        )
        return PlannerOutput(traj, status, tuple(events), self._guides)
