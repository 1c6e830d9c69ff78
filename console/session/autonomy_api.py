"""What the console's session asks of the Autonomy beyond its step outputs and its config: making
one, giving it a mission, the mission in force, the last frontier, the planner's guide paths,
the map, and the state the views draw. Each is one function here, so that a change of the
Autonomy's interface is made in one place for the whole session.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.autonomy import Autonomy
from core.config import Config, PanTiltConfig
from core.types import Mission

__all__ = [
    "AutonomyView",
    "autonomy_view",
    "current_mission",
    "follow_or_hold",
    "last_frontier",
    "last_guides_m",
    "perception_map",
    "set_mission",
    "start_autonomy",
    "turn_in_place",
]


def start_autonomy(config: Config, scenario: Any, *, replaying: bool = False,
                   recorded: Mission | None = None) -> tuple[Autonomy, np.ndarray]:
    """The Autonomy a run starts with, and the waypoints (K, 3) [m] the views show: in a replay the
    recorded mission (``recorded``; None, a ROS 2 bag: none), as :func:`core.replay.run_replay`
    builds it; else the scenario's waypoints, or station keeping at its start."""
    if replaying:
        m = recorded
        wps = np.zeros((0, 3)) if m is None or m.waypoints_m is None else np.array(m.waypoints_m, dtype=float)
        if m is None:
            return Autonomy(config, waypoints_m=None, hold_m=None, hold_yaw_rad=0.0), wps
        return Autonomy(config, waypoints_m=m.waypoints_m, hold_m=m.hold_m, hold_yaw_rad=m.hold_yaw_rad), wps
    if scenario.hold or not scenario.waypoints_m:
        hold = np.array(scenario.start_m, dtype=float)
        return Autonomy(config, hold_m=hold, hold_yaw_rad=math.radians(scenario.start_yaw_deg)), np.zeros((0, 3))
    wps = np.array(scenario.waypoints_m, dtype=float)
    return Autonomy(config, waypoints_m=wps), wps


def set_mission(autonomy: Autonomy, *, waypoints_m: Any = None, hold_m: Any = None,
                hold_yaw_rad: float | None = None) -> None:
    """Give ``autonomy`` a new mission (waypoints, or a station to hold with its heading)."""
    autonomy.set_mission(waypoints_m=waypoints_m, hold_m=hold_m, hold_yaw_rad=hold_yaw_rad)


def follow_or_hold(autonomy: Autonomy, waypoints_m: np.ndarray, start_m: Any) -> None:
    """The pilot's mission: follow ``waypoints_m``, or with none hold station where the vehicle
    is (at ``start_m`` before it has a pose), facing where it faces."""
    if len(waypoints_m):
        set_mission(autonomy, waypoints_m=waypoints_m)
    else:
        s = autonomy.state
        here = np.array(start_m, dtype=float) if s is None else s[0:3].copy()
        set_mission(autonomy, hold_m=here, hold_yaw_rad=0.0 if s is None else float(s[5]))


def turn_in_place(autonomy: Autonomy, yaw_rad: float) -> bool:
    """Hold the same station facing ``yaw_rad``; False (nothing done) unless holding station."""
    if autonomy.hold_m is None:
        return False
    set_mission(autonomy, hold_m=autonomy.hold_m, hold_yaw_rad=yaw_rad)
    return True


def current_mission(autonomy: Autonomy, t_s: float) -> Mission:
    """The mission ``autonomy`` has at vehicle time ``t_s``, as the message a recording holds."""
    return Mission(t_s, waypoints_m=autonomy.waypoints_m, hold_m=autonomy.hold_m, hold_yaw_rad=autonomy.hold_yaw_rad)


def perception_map(autonomy: Autonomy) -> Any:
    """The voxel map perception builds (``last_removed``: the points its filter removed at the
    last frame; ``add`` and ``cloud`` for a preloaded map)."""
    return autonomy.perception.map


def last_frontier(autonomy: Autonomy) -> Any:
    """The frontier extracted from the last sonar frame, or None before the first."""
    return autonomy.perception.last_frontier


def last_guides_m(autonomy: Autonomy) -> tuple:
    """The A* guide paths of the planner's last plan, each (K, 3) [m] in W."""
    return tuple(getattr(autonomy.planner.ego, "last_guides_m", ()))


@dataclass(frozen=True)
class AutonomyView:
    """What the views draw of the Autonomy at one tick (arrays are copies)."""

    state: np.ndarray | None  # (12,) the estimate
    pantilt: PanTiltConfig
    frontier_px: np.ndarray  # (N, 2) pixel x, y of the last frame's frontier
    waypoint_index: int
    planner_mode: str
    prediction_m: np.ndarray | None  # (N + 1, 3) the MPC's predicted positions
    failsafes: dict
    emergency_stop: bool


def autonomy_view(autonomy: Autonomy) -> AutonomyView:
    a = autonomy
    frontier = last_frontier(a)
    status = a.planner_output.status if a.planner_output is not None else None
    return AutonomyView(
        state=None if a.state is None else a.state.copy(),
        pantilt=a.config.pantilt,
        frontier_px=np.zeros((0, 2)) if frontier is None else np.array(frontier.pixels_xy),
        waypoint_index=0 if status is None else status.waypoint_index,
        planner_mode="holding station" if a.hold_m is not None else ("idle" if status is None else status.mode),
        prediction_m=None if a.mpc.prediction is None else np.array(a.mpc.prediction[:, 0:3], dtype=np.float32),
        failsafes=dict(a.active),
        emergency_stop=a.emergency_stop,
    )
