"""A recording (ours, or a ROS 2 bag) opened for the console: its time span, the configuration
and mission it starts with, and a stand-in scenario for the views.

A recording holds no scenario (``tiltscan run --record`` writes the config, the mission and the
vehicle's messages): the views get a world box around what the recording does hold (the
recorded poses and the mission's points, with a margin) and no true obstacles. The vehicle
itself is a fresh :class:`core.io.replay.ReplayVehicle` on every (re)start, with ``controls`` on,
so the configuration changes and missions recorded during the run are applied where they
happened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.config import Config
from core.io.reader import read_recording
from core.io.replay import ReplayVehicle, recording_kind
from core.io.rosbag import RosTopics
from core.io.scan import ScanReport
from core.io.schemas import RecordingError
from core.io.snapshot import StartSnapshot
from core.types import Mission, Odometry

__all__ = ["ReplayInfo", "open_replay"]

_MARGIN_M = 3.0  # around the recorded poses and waypoints, for the world box drawn


@dataclass(frozen=True)
class ReplayInfo:
    """What the console needs to know about a recording before it plays it."""

    path: Path
    kind: str  # "tiltscan" or "ros2"
    t0_s: float  # the first vehicle message
    t1_s: float  # the last vehicle message
    config: Config  # the recorded starting config (a ROS 2 bag: the defaults)
    mission: Mission | None
    scenario: object  # a sim.scenario.Scenario for the views, with no obstacles
    ros_topics: RosTopics | None = None
    snapshot: StartSnapshot | None = None  # a recording begun in the middle of a session starts from it

    @property
    def duration_s(self) -> float:
        return self.t1_s - self.t0_s

    def vehicle(self) -> ReplayVehicle:
        """A new vehicle playing the recording from its start."""
        return ReplayVehicle(self.path, ros_topics=self.ros_topics, controls=True)


def _positions_and_span(path: Path, kind: str, ros_topics, t_first: float) -> tuple[np.ndarray, float, float]:
    """The recorded positions (K, 3) and the first and last vehicle message times."""
    pos, t0, t1 = [], t_first, t_first
    if kind == "tiltscan":  # only the small topics: no sonar image is decoded for the index
        for rec in read_recording(
            path, topics=("/odometry", "/tilt", "/vehicle/events"), report=ScanReport(str(path), 0)
        ):
            t1 = max(t1, rec.value.t_s)
            if isinstance(rec.value, Odometry):
                pos.append(rec.value.pose.position_m)
    else:  # a bag's messages come decoded and in stamp order only through the vehicle
        v = ReplayVehicle(path, ros_topics=ros_topics, controls=False)
        while not v.finished:
            for m in v.step(3600.0):
                t1 = max(t1, m.t_s)
                if isinstance(m, Odometry):
                    pos.append(m.pose.position_m)
        v.close()
    return np.array(pos, dtype=float).reshape(-1, 3), t0, t1


def _scenario(name: str, source: str, config: Config, mission: Mission | None, positions: np.ndarray):
    from sim.scenario import Scenario

    pts = [positions]
    if mission is not None and mission.waypoints_m is not None:
        pts.append(np.asarray(mission.waypoints_m, dtype=float).reshape(-1, 3))
    if mission is not None and mission.hold_m is not None:
        pts.append(np.asarray(mission.hold_m, dtype=float).reshape(1, 3))
    p = np.vstack(pts) if sum(len(x) for x in pts) else np.zeros((1, 3))
    half = np.maximum(np.abs(p[:, 0:2]).max(axis=0) + _MARGIN_M, 5.0)  # the box is centred on the origin
    floor = max(float(-p[:, 2].min()) + _MARGIN_M, 5.0)
    if config.mapping.depth_filter:  # a recorded depth filter says where the floor was thought to be
        floor = max(floor, -config.mapping.depth_min_z_m)
    start = tuple(float(v) for v in p[0])
    waypoints = (
        ()
        if mission is None or mission.waypoints_m is None
        else tuple(tuple(float(v) for v in w) for w in mission.waypoints_m)
    )
    hold = mission is not None and mission.hold_m is not None
    return Scenario(
        name=name,
        source=source,
        world_size_m=(2.0 * float(half[0]), 2.0 * float(half[1]), floor),
        floor_depth_m=floor,
        walls=False,
        obstacles=(),
        start_m=start,
        start_yaw_deg=math.degrees(mission.hold_yaw_rad) if hold else 0.0,
        waypoints_m=waypoints,
        tolerance_m=config.planner.goal_tolerance_m,
        hold=hold,
        scan_headings_deg=(),
        description="a recording: the world box is drawn around the recorded poses; the true obstacles are unknown",
    )


def open_replay(path, *, ros_topics: RosTopics | None = None) -> ReplayInfo:
    """Check and index ``path``; raises :class:`core.io.schemas.RecordingError` naming the file
    (and the byte offset of any damage) when it cannot be played."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file or directory")
    kind = recording_kind(path)  # not MCAP, or neither ours nor a bag: an error naming the file
    probe = ReplayVehicle(path, ros_topics=ros_topics, controls=False)
    config, mission, snapshot, report = probe.config, probe.mission, probe.snapshot, probe.report
    empty = probe.finished  # nothing to give out at all
    t_first = probe.time_s + 1e-6  # a ReplayVehicle starts just before its first message
    probe.close()
    if empty:
        where = f" (the file is damaged at byte {report.error_offset}: {report.error})" if report.error else ""
        raise RecordingError(
            f"{path}: holds no sonar, odometry or tilt messages to play{where}", offset=report.error_offset
        )
    positions, t0, t1 = _positions_and_span(path, kind, ros_topics, t_first)
    config = (config or Config()).copy()
    name = path.name if path.is_dir() else path.stem
    return ReplayInfo(
        path=path,
        kind=kind,
        t0_s=float(t0),
        t1_s=float(max(t1, t0)),
        config=config,
        mission=mission,
        scenario=_scenario(f"replay {name}", str(path), config, mission, positions),
        ros_topics=ros_topics,
        snapshot=snapshot,
    )
