"""``tiltscan sim``: run the simulator with the head sweeping and no autonomy.

The vehicle gets no thrust (it drifts up slowly on its net buoyancy); the head sweeps as
configured. A sample of the fan images is written as PNG and a summary is returned.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2

from core.timing import timing_stats
from core.types import SonarFrame, VehicleEvent
from sim.scenario import Scenario
from sim.simulator import Simulator

__all__ = ["run_open_loop", "stats_ms"]


def stats_ms(values: list[float]) -> dict[str, float]:
    """min / median / max of a list of milliseconds (zeros when empty), keys without the unit."""
    if not values:
        return {"min": 0.0, "median": 0.0, "max": 0.0}
    s = timing_stats(values)
    return {"min": s["min_ms"], "median": s["median_ms"], "max": s["max_ms"]}


def run_open_loop(
    scenario: Scenario,
    *,
    seconds: float,
    out_dir: str | Path | None,
    max_images: int = 12,
    seed: int | None = None,
    step_s: float = 0.1,
) -> dict:
    """Simulate ``seconds`` of sim time; write up to ``max_images`` evenly spaced fan images into
    ``out_dir`` (None: none); return the summary dict printed by ``tiltscan sim --json``."""
    if not seconds > 0.0 or not math.isfinite(seconds):
        raise ValueError(f"seconds: must be > 0, got {seconds}")
    sim = Simulator(scenario, seed=seed)
    config = sim.config
    expected_frames = max(1, int(seconds * config.sonar.frame_rate_hz))
    every = max(1, expected_frames // max(1, max_images))
    out_path = Path(out_dir) if out_dir is not None else None
    if out_path is not None:
        out_path.mkdir(parents=True, exist_ok=True)
    images: list[str] = []
    events: list[str] = []
    tilts: list[float] = []
    odometry = 0
    wall0 = time.perf_counter()
    try:
        while sim.time_s < seconds - 1e-9:
            for message in sim.step(min(step_s, seconds - sim.time_s)):
                if isinstance(message, SonarFrame):
                    if out_path is not None and (message.frame_id - 1) % every == 0 and len(images) < max_images:
                        tilt_deg = math.degrees(tilts[-1]) if tilts else 0.0
                        name = f"fan_{message.frame_id:05d}_t{message.t_s:07.2f}s_tilt{tilt_deg:+06.1f}.png"
                        cv2.imwrite(str(out_path / name), message.image)
                        images.append(str(out_path / name))
                elif isinstance(message, VehicleEvent):
                    events.append(f"{message.t_s:.2f}s {message.kind}: {message.detail}")
                elif type(message).__name__ == "TiltAngle":
                    tilts.append(message.angle_rad)
                else:
                    odometry += 1
        wall_s = time.perf_counter() - wall0
        truth = sim.truth()
    finally:
        sim.close()
    physics_s = max(sim.physics_wall_s, 1e-9)
    return {
        "scenario": scenario.name,
        "sim_time_s": round(sim.time_s, 6),
        "wall_time_s": round(wall_s, 3),
        "realtime_factor": round(sim.time_s / max(wall_s, 1e-9), 2),
        "frames": sim.frames,
        "rays_per_frame": int(sim.sonar.rays_per_ping),
        "sonar_frame_ms": stats_ms(sim.sonar_ms),
        "physics_realtime_factor": round(sim.time_s / physics_s, 1),
        "physics_hz": config.sim.physics_hz,
        "odometry_messages": odometry,
        "tilt_deg": {"min": round(math.degrees(min(tilts)), 2), "max": round(math.degrees(max(tilts)), 2)}
        if tilts
        else None,
        "collisions": sim.collisions,
        "collision_events": events,
        "final_position_m": [round(float(v), 4) for v in truth.state[0:3]],
        "images": images,
        "out_dir": str(out_path) if out_path is not None else None,
    }
