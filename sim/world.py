"""The PyBullet world of a scenario: floor, walls, obstacles and the ROV's hull, in DIRECT mode.

PyBullet is used for geometry only: ray casts for the sonar and closest-point queries for hull
collisions and clearance. The vehicle's motion is integrated by :mod:`sim.dynamics` (Fossen's
model), and the hull body is moved kinematically to the integrated pose before each query.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from core.config import Config
from sim.scenario import Obstacle, Scenario

__all__ = ["World", "Contact"]

_WALL_THICKNESS_M = 0.4
_FLOOR_THICKNESS_M = 0.5


def _xyzw(q_wxyz) -> list[float]:
    w, x, y, z = (float(v) for v in q_wxyz)
    return [x, y, z, w]


def _yaw_quat_xyzw(yaw_deg: float) -> list[float]:
    h = math.radians(yaw_deg) / 2.0
    return [0.0, 0.0, math.sin(h), math.cos(h)]


@dataclass(frozen=True)
class Contact:
    """The hull touching (or penetrating) a body: ``depth_m`` > 0 is penetration."""

    body: str
    depth_m: float


class World:
    """Builds and owns one PyBullet DIRECT client holding the scenario's static geometry.

    Attributes: ``client`` (PyBullet client id), ``reflectivity`` (body id -> sonar reflectivity),
    ``names`` (body id -> readable name), ``hull_id`` (the ROV's box, invisible to the sonar).
    """

    def __init__(self, scenario: Scenario, config: Config):
        self.scenario = scenario
        self.client = pb.connect(pb.DIRECT)
        self.reflectivity: dict[int, float] = {}
        self.names: dict[int, str] = {}
        rc = config.raycast
        sx, sy, _ = scenario.world_size_m
        floor_z = -scenario.floor_depth_m
        margin = 2.0 * _WALL_THICKNESS_M
        self._add_box(
            "floor",
            [0.0, 0.0, floor_z - _FLOOR_THICKNESS_M / 2.0],
            [sx + margin, sy + margin, _FLOOR_THICKNESS_M],
            0.0,
            rc.floor_reflectivity,
        )
        if scenario.walls:
            top = scenario.wall_top_z_m
            height = top - floor_z
            zc = floor_z + height / 2.0
            t = _WALL_THICKNESS_M
            self._add_box("wall +x", [sx / 2 + t / 2, 0.0, zc], [t, sy + 2 * t, height], 0.0, rc.wall_reflectivity)
            self._add_box("wall -x", [-sx / 2 - t / 2, 0.0, zc], [t, sy + 2 * t, height], 0.0, rc.wall_reflectivity)
            self._add_box("wall +y", [0.0, sy / 2 + t / 2, zc], [sx, t, height], 0.0, rc.wall_reflectivity)
            self._add_box("wall -y", [0.0, -sy / 2 - t / 2, zc], [sx, t, height], 0.0, rc.wall_reflectivity)
        for i, obstacle in enumerate(scenario.obstacles):
            self._add_obstacle(obstacle, obstacle.name or f"obstacle {i}", rc.reflectivity)
        self.obstacle_ids = tuple(self.names)
        r = config.rov
        hull_shape = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=[r.length_m / 2, r.width_m / 2, r.height_m / 2], physicsClientId=self.client
        )
        self.hull_id = pb.createMultiBody(0.0, hull_shape, basePosition=list(scenario.start_m), physicsClientId=self.client)

    # -- construction ------------------------------------------------------------------------

    def _register(self, body: int, name: str, reflectivity: float) -> None:
        self.reflectivity[body] = float(reflectivity)
        self.names[body] = name

    def _add_box(self, name: str, center, size, yaw_deg: float, reflectivity: float) -> int:
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[s / 2.0 for s in size], physicsClientId=self.client)
        body = pb.createMultiBody(
            0.0, shape, basePosition=list(center), baseOrientation=_yaw_quat_xyzw(yaw_deg), physicsClientId=self.client
        )
        self._register(body, name, reflectivity)
        return body

    def _add_obstacle(self, o: Obstacle, name: str, default_reflectivity: float) -> int:
        refl = default_reflectivity if o.reflectivity is None else o.reflectivity
        if o.kind == "box":
            return self._add_box(name, o.center_m, o.size_m, o.yaw_deg, refl)
        if o.kind == "cylinder":
            shape = pb.createCollisionShape(
                pb.GEOM_CYLINDER, radius=o.radius_m, height=o.height_m, physicsClientId=self.client
            )
        else:
            shape = pb.createCollisionShape(
                pb.GEOM_MESH,
                fileName=o.file,
                meshScale=[o.scale] * 3,
                flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
                physicsClientId=self.client,
            )
            if shape < 0:
                raise ValueError(f"{self.scenario.source}: obstacle {name!r}: PyBullet could not load mesh {o.file!r}")
        body = pb.createMultiBody(
            0.0, shape, basePosition=list(o.center_m), baseOrientation=_yaw_quat_xyzw(o.yaw_deg), physicsClientId=self.client
        )
        self._register(body, name, refl)
        return body

    # -- queries -----------------------------------------------------------------------------

    def place_hull(self, position_m, quaternion_wxyz) -> None:
        pb.resetBasePositionAndOrientation(
            self.hull_id, [float(v) for v in position_m], _xyzw(quaternion_wxyz), physicsClientId=self.client
        )

    def contacts(self, position_m, quaternion_wxyz) -> list[Contact]:
        """Bodies the hull touches at this pose (floor, walls and obstacles)."""
        self.place_hull(position_m, quaternion_wxyz)
        out = []
        for body in self.obstacle_ids:
            points = pb.getClosestPoints(self.hull_id, body, 0.0, physicsClientId=self.client)
            if points:
                out.append(Contact(self.names[body], float(-min(p[8] for p in points))))
        return out

    def clearance_m(self, position_m, quaternion_wxyz, *, max_distance_m: float = 20.0, include_floor: bool = False) -> float:
        """Distance from the hull to the nearest obstacle or wall (negative when penetrating);
        ``max_distance_m`` when nothing is nearer."""
        self.place_hull(position_m, quaternion_wxyz)
        best = max_distance_m
        for body in self.obstacle_ids:
            if not include_floor and self.names[body] == "floor":
                continue
            points = pb.getClosestPoints(self.hull_id, body, max_distance_m, physicsClientId=self.client)
            if points:
                best = min(best, min(p[8] for p in points))
        return float(best)

    def obstacle_boxes(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(name, aabb_min, aabb_max) of every body but the hull: for plots and views."""
        out = []
        for body in self.obstacle_ids:
            lo, hi = pb.getAABB(body, physicsClientId=self.client)
            out.append((self.names[body], np.array(lo), np.array(hi)))
        return out

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
