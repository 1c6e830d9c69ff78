"""The simulator's benchmarks: the sonar frame, the physics step and the closed loop.

- :func:`bench_sim`: the pool scenario stepped with no autonomy; each sonar frame's raycast time,
  beside the same pings cast against the world built from PyBullet primitives instead of triangle
  meshes (the alternative the simulator chose against), and the physics step's mean time; then the
  same pings again with each ray-cast backend (``raycast.backend``), alternately, on one world;
- :func:`bench_closed_loop`: the pool mission headless (:func:`sim.runner.run_mission`): its
  realtime factor.
"""

from __future__ import annotations

import time

from core.timing import timing_stats

__all__ = ["bench_closed_loop", "bench_sim"]


def bench_sim(*, quick: bool = False) -> dict:
    """Sonar frame and physics step times on the pool scenario (5 s of simulated time when ``quick``,
    else 20 s): ``{"sonar_frame", "rays_per_frame", "frames", "primitive_world_frame",
    "physics_step_ms", "physics_hz", "physics_realtime_factor", "backends"}``, the frame times as
    :func:`core.timing.timing_stats` dicts and ``physics_step_ms`` the mean over the run.
    ``backends``: per backend the whole ping and its raycast part (``ping``, ``raycast``), pinged
    alternately from the run's poses with the same seed, and ``embree_speedup`` (pybullet's median
    ping / embree's, and the same of the raycast part)."""
    from sim.scenario import load_scenario
    from sim.simulator import Simulator
    from sim.sonar import SonarRaycaster

    scenario = load_scenario("pool")
    config = scenario.config()
    seconds = 5.0 if quick else 20.0
    sim = Simulator(scenario, config=config, seed=0)
    poses = []
    try:
        steps = 0
        while sim.time_s < seconds:
            before = sim.frames
            sim.step(0.1)
            steps += 1
            if sim.frames > before:
                truth = sim.truth()
                poses.append((truth.sonar_position_m.copy(), truth.sonar_quat_wxyz.copy()))
        frame_ms = list(sim.sonar_ms)
        physics_steps = round(sim.time_s * config.sim.physics_hz)
        physics_ms = 1e3 * sim.physics_wall_s / max(physics_steps, 1)
        # The reference: the same pings cast against the primitive-shape copy of the world.
        world = sim.world
        primitives = SonarRaycaster(
            world.collision_client,
            spec=config.sonar.spec(),
            config=config.raycast,
            reflectivity={},
            default_reflectivity=config.raycast.reflectivity,
            fan_height_px=config.sonar.fan_height_px,
            seed=0,
            ignore_body_ids=(world.hull_id,),
        )
        ref_ms = []
        for position, quat in poses[: 20 if quick else 60]:
            t0 = time.perf_counter()
            primitives.ping(position, quat)
            ref_ms.append(1e3 * (time.perf_counter() - t0))
        backends = _bench_backends(world, config, poses)
    finally:
        sim.close()
    return {
        "sonar_frame": timing_stats(frame_ms),
        "rays_per_frame": int(sim.sonar.rays_per_ping),
        "frames": len(frame_ms),
        "primitive_world_frame": timing_stats(ref_ms),
        "physics_step_ms": round(physics_ms, 4),
        "physics_hz": config.sim.physics_hz,
        "physics_realtime_factor": round(sim.time_s / max(sim.physics_wall_s, 1e-9), 1),
        "backends": backends,
    }


def _bench_backends(world, config, poses) -> dict:
    """The same pings with each ray-cast backend on one world, alternately (a shared machine's
    load falls on both alike); each raycaster's first ping (noise banks, Embree's scene) untimed."""
    import dataclasses

    from sim.sonar import SonarRaycaster

    sonars = {
        backend: SonarRaycaster(
            world.client,
            spec=config.sonar.spec(),
            config=dataclasses.replace(config.raycast, backend=backend),
            reflectivity=world.reflectivity,
            default_reflectivity=config.raycast.reflectivity,
            fan_height_px=config.sonar.fan_height_px,
            seed=0,
            meshes=world.meshes,
        )
        for backend in ("pybullet", "embree")
    }
    times: dict[str, dict[str, list[float]]] = {b: {"ping": [], "raycast": []} for b in sonars}
    for sonar in sonars.values():
        sonar.ping(*poses[0])
    for position, quat in poses:
        for backend, sonar in sonars.items():
            sonar.ping(position, quat)
            times[backend]["ping"].append(sonar.last_ping_ms)
            times[backend]["raycast"].append(sonar.last_timing_ms["raycast"])
    out: dict = {b: {k: timing_stats(v) for k, v in t.items()} for b, t in times.items()}
    out["embree_speedup"] = {
        k: round(out["pybullet"][k]["median_ms"] / max(out["embree"][k]["median_ms"], 1e-9), 1)
        for k in ("ping", "raycast")
    }
    out["pings"] = len(poses)
    return out


def bench_closed_loop(*, quick: bool = False) -> dict:
    """The pool mission headless, seed 0 (stopped after 40 s of simulated time when ``quick``):
    ``{"success", "sim_time_s", "wall_time_s", "realtime_factor", "timings_ms"}``."""
    from sim.runner import run_mission
    from sim.scenario import load_scenario

    result = run_mission(load_scenario("pool"), seed=0, max_sim_s=40.0 if quick else 300.0)
    return {k: result[k] for k in ("success", "sim_time_s", "wall_time_s", "realtime_factor", "timings_ms")}
