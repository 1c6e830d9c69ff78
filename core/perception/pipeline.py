"""The perception stage: sonar frames, poses and head angles in; the growing 3D cloud out.

Plain composition of the three steps of the paper's section 3.1, each with its own ``step()``:
frontier extraction (:mod:`core.perception.frontier`), synchronisation and projection into the
world (:mod:`core.perception.projection`), and the filtered map (:mod:`core.perception.mapping`).
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.config import Config
from core.perception.frontier import FrontierExtractor
from core.perception.mapping import Map
from core.perception.projection import Projector
from core.types import Cloud, FrontierPoints, Odometry, SonarFrame, TiltAngle

__all__ = ["Perception"]


class Perception:
    """``step(message)`` takes SonarFrame, Odometry and TiltAngle messages in time order.

    For a SonarFrame it returns the cloud delta (the points the map kept from this frame) or None
    when the frame was dropped (no pose or tilt near its time; see ``projector.dropped``); other
    messages return None. ``last_frontier`` and ``last_world_points`` hold the latest frame's
    frontier and its projection, ``timings_ms`` the latest per-step times.
    """

    def __init__(self, config: Config):
        self.config = config
        self.extractor = FrontierExtractor(config.frontier)
        self.projector = Projector(config.sync, config.pantilt, vfov_rad=math.radians(config.sonar.vfov_deg))
        self.map = Map(config.mapping)
        self.last_frontier: FrontierPoints | None = None
        self.last_world_points: np.ndarray | None = None
        self.frames = 0
        self.timings_ms = {"frontier": 0.0, "projection": 0.0, "map": 0.0}

    def set_config(self, config: Config) -> None:
        """Apply new settings from the next message on; the map and histories are kept."""
        self.config = config
        if config.frontier != self.extractor.config:
            self.extractor = FrontierExtractor(config.frontier)
        self.projector.set_config(config.sync, config.pantilt)
        self.map.set_config(config.mapping)

    def step(self, message) -> Cloud | None:
        if isinstance(message, (Odometry, TiltAngle)):
            self.projector.step(message)
            return None
        if not isinstance(message, SonarFrame):
            return None
        self.frames += 1
        t0 = time.perf_counter()
        frontier = self.extractor.step(message)
        t1 = time.perf_counter()
        self.last_frontier = frontier
        world = self.projector.step(frontier)
        t2 = time.perf_counter()
        self.timings_ms["frontier"] = 1e3 * (t1 - t0)
        self.timings_ms["projection"] = 1e3 * (t2 - t1)
        if world is None:
            self.last_world_points = None
            return None
        self.last_world_points = world
        delta = self.map.add(world, t_s=message.t_s, intensity=frontier.intensity)
        self.timings_ms["map"] = 1e3 * (time.perf_counter() - t2)
        return delta

    def cloud(self) -> Cloud:
        """The whole filtered cloud."""
        return self.map.cloud()
