"""The perception stage: sonar frames, poses and head angles in; the growing 3D cloud out.

Plain composition of the three steps of the paper's section 3.1: frontier extraction
(:mod:`core.perception.frontier`), optionally (``config.flare.enabled``) the beam-width flare
correction of its silhouette edges (:mod:`core.perception.flare`), synchronisation and projection into the world
(:mod:`core.perception.projection`), and the filtered map (:mod:`core.perception.mapping`).
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.config import Config
from core.perception.flare import refine_flanks
from core.perception.frontier import FrontierExtractor
from core.perception.mapping import Map
from core.perception.projection import Projector
from core.types import Cloud, FrontierPoints, Odometry, PerceptionResult, SonarFrame, TiltAngle

__all__ = ["Perception"]


class Perception:
    """The perception stage; one entry per message, each in time order.

    :meth:`on_sonar` returns a :class:`core.types.PerceptionResult`: the frame's frontier, its
    world points, the cloud delta (the points the map kept from it), or the reason the frame was
    dropped (no pose or tilt near its time), and the time each step took. :meth:`on_odometry`
    and :meth:`on_tilt` feed the projector's histories. A bad message raises ValueError naming its
    field, and the stage goes on with the next one. ``frames`` counts the frames taken.
    """

    def __init__(self, config: Config):
        self.config = config
        self.extractor = FrontierExtractor(config.frontier)
        self.projector = Projector(config.sync, config.pantilt, vfov_rad=math.radians(config.sonar.vfov_deg))
        self.map = Map(config.mapping)
        self.frames = 0

    def set_config(self, config: Config) -> None:
        """Apply new settings from the next message on; the map and histories are kept."""
        self.config = config
        if config.frontier != self.extractor.config:
            self.extractor = FrontierExtractor(config.frontier)
        self.projector.set_config(config.sync, config.pantilt)
        self.map.set_config(config.mapping)

    def on_odometry(self, odometry: Odometry) -> None:
        """A base pose to project frames with (raw odometry, or the pose source's output)."""
        self.projector.on_odometry(odometry)

    def on_tilt(self, tilt: TiltAngle) -> None:
        """A measured head angle."""
        self.projector.on_tilt(tilt)

    def on_sonar(self, frame: SonarFrame) -> PerceptionResult:
        """Frontier, projection and map for one frame."""
        if not isinstance(frame, SonarFrame):
            raise ValueError(f"frame: expected SonarFrame, got {type(frame).__name__}")
        self.frames += 1
        t0 = time.perf_counter()
        frontier: FrontierPoints = self.extractor.step(frame)
        flare = self.config.flare
        if flare.enabled:
            frontier, _ = refine_flanks(frontier, spec=frame.spec, config=flare, polar=frame.polar, fan=frame.image)
        t1 = time.perf_counter()
        projection = self.projector.on_frontier(frontier)
        t2 = time.perf_counter()
        timings = {"frontier": 1e3 * (t1 - t0), "projection": 1e3 * (t2 - t1)}
        world = projection.world_points_m
        if world is None:
            return PerceptionResult(frame.t_s, frontier, drop_reason=projection.drop_reason, timings_ms=timings)
        delta = self.map.add(
            world,
            t_s=frame.t_s,
            intensity=frontier.intensity,
            origins_m=projection.origins_m,
            bearing_rad=projection.bearing_rad,
        )
        timings["map"] = 1e3 * (time.perf_counter() - t2)
        return PerceptionResult(
            frame.t_s,
            frontier,
            world_points_m=world,
            cloud_delta=delta,
            removed=self.map.last_removed,
            timings_ms=timings,
        )

    def cloud(self) -> Cloud:
        """The whole filtered cloud."""
        return self.map.cloud()

    def kept_points_m(self) -> np.ndarray:
        """The whole filtered cloud's points alone, (N, 3) float32 [m] in W."""
        return self.map.kept_points_m()
