"""Perception on the simulator's own frames: what the sonar sees comes back where it is."""

import math

import numpy as np
import pytest

from core.geometry import quat_from_euler, sonar_pose
from core.perception.pipeline import Perception
from core.perception.projection import nearest_horizontal_elevation
from core.types import Odometry, SonarFrame, TiltAngle
from sim.scenario import parse_scenario
from sim.simulator import Simulator

WALL_X = 6.0


def _scenario(tilt_deg: float, elevation_model: str):
    return parse_scenario(
        {
            "name": "wall",
            "world": {"size_m": [30.0, 30.0, 12.0], "floor_depth_m": 12.0, "walls": False},
            "obstacle": [{"kind": "box", "center_m": [WALL_X + 0.5, 0.0, -5.0], "size_m": [1.0, 12.0, 10.0]}],
            "vehicle": {"start_m": [0.0, 0.0, -5.0]},
            "mission": {"hold": True},
            "pantilt": {"mode": "hold", "hold_deg": tilt_deg, "sweep_min_deg": tilt_deg - 1, "sweep_max_deg": tilt_deg},
            "rov": {"net_buoyancy_kg": 0.0},
            "sync": {"elevation_model": elevation_model},
        },
        source="wall.toml",
    )


def _frame_points(tilt_deg: float, model: str):
    scenario = _scenario(tilt_deg, model)
    config = scenario.config()
    perception = Perception(config)
    world = None
    with Simulator(scenario, config=config) as sim:
        for message in sim.step(0.6):
            if isinstance(message, SonarFrame):
                world = perception.on_sonar(message).world_points_m  # the latest frame's (None if dropped)
            elif isinstance(message, Odometry):
                perception.on_odometry(message)
            elif isinstance(message, TiltAngle):
                perception.on_tilt(message)
        truth = sim.truth()
    assert world is not None and len(world) > 20
    return world, truth, config


@pytest.mark.parametrize("tilt_deg", [0.0, -20.0])
def test_beam_centre_points_lie_within_the_aperture_of_the_true_wall(tilt_deg):
    points, truth, config = _frame_points(tilt_deg, "beam_centre")
    sonar = truth.sonar_position_m
    d = points - sonar
    r = np.linalg.norm(d, axis=1)
    half = math.radians(config.sonar.vfov_deg) / 2
    tilt = math.radians(tilt_deg)
    bearing = np.arctan2(d[:, 1], np.hypot(d[:, 0], d[:, 2]))
    # The wall's true distance along this bearing must be reachable at some elevation in the aperture.
    dist = WALL_X - sonar[0]
    lo = r * np.cos(bearing) * min(math.cos(tilt - half), math.cos(tilt + half))
    hi = r * np.cos(bearing) * (1.0 if abs(tilt) <= half else max(math.cos(tilt - half), math.cos(tilt + half)))
    # Range tolerance: the threshold crossing sits on the echo's rising edge, up to ~3 fan pixels
    # before the surface (pulse blur and speckle), so allow 4 pixels.
    res = config.sonar.range_m / config.sonar.fan_height_px
    assert np.all(lo <= dist + 4 * res) and np.all(hi >= dist - 4 * res)


def test_nearest_horizontal_recovers_a_vertical_wall_exactly():
    points, _truth, config = _frame_points(-25.0, "nearest_horizontal")
    # Per point, speckle on the echo's rising edge moves the threshold crossing by a few fan
    # pixels either way (1 px = 0.02 m here); the wall itself comes back unbiased.
    error = np.abs(points[:, 0] - WALL_X)
    assert np.median(error) < 0.02
    assert np.percentile(error, 90) < 0.06 and error.max() < 5 * config.sonar.range_m / config.sonar.fan_height_px
    # and the paper's beam-centre model puts the same wall about 5 % nearer
    centre, _, _ = _frame_points(-25.0, "beam_centre")
    assert np.median(centre[:, 0]) < WALL_X - 0.2


def test_nearest_horizontal_elevation():
    level = quat_from_euler(0.0, 0.0, 0.3)
    vfov = math.radians(12.0)
    _, q = sonar_pose([0, 0, 0], level, math.radians(-30.0), mount_m=[0, 0, 0])
    assert math.degrees(nearest_horizontal_elevation(q, vfov_rad=vfov)) == pytest.approx(6.0)
    _, q = sonar_pose([0, 0, 0], level, math.radians(-3.0), mount_m=[0, 0, 0])
    assert math.degrees(nearest_horizontal_elevation(q, vfov_rad=vfov)) == pytest.approx(3.0)
    _, q = sonar_pose([0, 0, 0], level, math.radians(20.0), mount_m=[0, 0, 0])
    assert math.degrees(nearest_horizontal_elevation(q, vfov_rad=vfov)) == pytest.approx(-6.0)
