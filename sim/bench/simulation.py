"""The simulator's benchmarks: the sonar frame, the physics step and the closed loop.

- :func:`bench_sim`: the pool scenario stepped with no autonomy; each sonar frame's raycast time,
  beside the same pings cast against the world built from PyBullet primitives instead of triangle
  meshes (the alternative the simulator chose against), and the physics step's mean time; then the
  same pings again with each ray-cast backend (``raycast.backend``), alternately, on one world;
- :func:`bench_closed_loop`: the pool mission headless (:func:`sim.runner.run_mission`) with each
  ray-cast backend: its realtime factor, and the wall time per stage per simulated second
  (:class:`StageProbe`).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from core.config import RAYCAST_BACKENDS
from core.timing import timing_stats

__all__ = ["LOOP_STAGES", "StageProbe", "bench_closed_loop", "bench_sim"]


def bench_sim(*, quick: bool = False) -> dict:
    """Sonar frame and physics step times on the pool scenario (5 s of simulated time when ``quick``,
    else 20 s): ``{"sonar_frame", "rays_per_frame", "frames", "primitive_world_frame",
    "physics_step_ms", "physics_hz", "physics_realtime_factor", "backends"}``, the frame times as
    :func:`core.timing.timing_stats` dicts and ``physics_step_ms`` the mean over the run.
    ``backends``: per backend the whole ping and its raycast part (``ping``, ``raycast``), pinged
    alternately from the run's poses with the same seed, ``embree_speedup`` (pybullet's median
    ping / embree's, and the same of the raycast part), and ``compiled`` (the embree pings' model
    and render against the numpy model's and ``cv2.remap``'s, alternated too)."""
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
        primitives = SonarRaycaster(  # PyBullet primitives: cast by pybullet, as the reference run below
            world.collision_client,
            spec=config.sonar.spec(),
            config=dataclasses.replace(config.raycast, backend="pybullet"),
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
    load falls on both alike); each raycaster's first ping (noise banks, Embree's scene) untimed.
    Beside them, alternated too, the embree pings with the numpy model and ``cv2.remap``'s render
    (``SonarRaycaster(native=False)``, the reference of the compiled ones): ``compiled`` holds
    both runs' model and render times and their ratio (numpy's median over the compiled one's)."""

    from sim.sonar import SonarRaycaster

    def sonar(backend: str, *, native: bool = True) -> SonarRaycaster:
        return SonarRaycaster(
            world.client,
            spec=config.sonar.spec(),
            config=dataclasses.replace(config.raycast, backend=backend),
            reflectivity=world.reflectivity,
            default_reflectivity=config.raycast.reflectivity,
            fan_height_px=config.sonar.fan_height_px,
            seed=0,
            meshes=world.meshes,
            native=native,
        )

    sonars = {"pybullet": sonar("pybullet"), "embree": sonar("embree"), "numpy": sonar("embree", native=False)}
    parts = ("ping", "raycast", "model", "render")
    times: dict[str, dict[str, list[float]]] = {b: {k: [] for k in parts} for b in sonars}
    for s in sonars.values():
        s.ping(*poses[0])
    for position, quat in poses:
        for backend, s in sonars.items():
            s.ping(position, quat)
            times[backend]["ping"].append(s.last_ping_ms)
            for k in parts[1:]:
                times[backend][k].append(s.last_timing_ms[k])
    stats = {b: {k: timing_stats(v) for k, v in t.items()} for b, t in times.items()}
    out: dict = {b: {k: stats[b][k] for k in ("ping", "raycast")} for b in ("pybullet", "embree")}
    out["embree_speedup"] = {
        k: round(out["pybullet"][k]["median_ms"] / max(out["embree"][k]["median_ms"], 1e-9), 1)
        for k in ("ping", "raycast")
    }
    out["compiled"] = {
        k: {
            "compiled": stats["embree"][k],
            "numpy": stats["numpy"][k],
            "speedup": round(stats["numpy"][k]["median_ms"] / max(stats["embree"][k]["median_ms"], 1e-9), 2),
        }
        for k in ("model", "render", "ping")
    }
    out["pings"] = len(poses)
    return out


LOOP_STAGES = (
    "sonar_raycast",
    "sonar_model",
    "sonar_render",
    "physics",
    "collision",
    "sensors",
    "scoring",
    "frontier",
    "projection",
    "map",
    "planner_map",
    "planner",
    "nmpc",
    "estimator",
)
"""The closed loop's stages, as :func:`bench_closed_loop` rows them: the sonar ping's ray cast,
acoustic model with its display mapping, and fan render; the vehicle's integration and head; the
hull collision checks; the odometry and head reports with the sonar pose; the runner's scoring
(truth, waypoints, clearance); perception's frontier, projection and map update; the planner's
map (the cloud deltas, rebuilds and occupancy grid); the rest of the planner step (checks and
replans); the NMPC; the estimator (the pose source). ``other`` is the total less all of them: the
per-message overhead."""

_SIM_STAGES = {
    "sonar_raycast": ("sonar_raycast",),
    "sonar_model": ("sonar_model",),
    "sonar_render": ("sonar_render",),
    "physics": ("physics",),
    "collision": ("collision",),
    "sensors": ("sensors", "sonar_pose"),
}
_AUTONOMY_STAGES = {
    "frontier": ("frontier",),
    "projection": ("projection",),
    "map": ("map",),
    "planner_map": ("map_delta", "planner_occupancy"),
    "nmpc": ("nmpc",),
    "estimator": ("estimator",),
}


class StageProbe:
    """``run_mission``'s ``on_tick``: wall time per stage and per simulated second [ms].

    Each control period's wall time (between two calls, less the probe's own) is split into the
    simulator's stages (``Simulator.stage_wall_s``, before and after), the Autonomy's
    (``StepOutput.timings_ms`` of the period's steps), the runner's scoring, and ``other``; the
    period is counted in the simulated second it ends in."""

    def __init__(self) -> None:
        self._last_wall: float | None = None
        self._last_sim: dict[str, float] = {}
        self.seconds: dict[int, dict[str, float]] = {}
        self.sim_time_s: dict[int, float] = {}

    def __call__(self, sim, autonomy, pairs, scoring_s: float) -> None:
        t_in = time.perf_counter()
        now = dict(sim.stage_wall_s)
        if self._last_wall is not None:
            period = 1e3 * (t_in - self._last_wall)
            row = dict.fromkeys(LOOP_STAGES, 0.0)
            for name, keys in _SIM_STAGES.items():
                row[name] = 1e3 * sum(now[k] - self._last_sim.get(k, 0.0) for k in keys)
            for _message, out in pairs:
                timings = out.timings_ms
                for name, keys in _AUTONOMY_STAGES.items():
                    row[name] += sum(timings.get(k, 0.0) for k in keys)
                row["planner"] += timings.get("planner", 0.0) - timings.get("planner_occupancy", 0.0)
            row["scoring"] = 1e3 * scoring_s
            second = max(0, math.ceil(sim.time_s - 1e-9) - 1)  # (t - dt, t] lies in second floor(t - dt)
            acc = self.seconds.setdefault(second, dict.fromkeys((*LOOP_STAGES, "total"), 0.0))
            for name, value in row.items():
                acc[name] += value
            acc["total"] += period
            self.sim_time_s[second] = sim.time_s - second
        self._last_sim = now
        self._last_wall = time.perf_counter()

    def rows(self) -> list[dict]:
        """One row per stage plus ``other`` and ``total``: min / median / max over the whole
        simulated seconds of the wall ms spent in that second, ``mean_ms``, and ``share`` of
        the total wall time. An unfinished last second is left out."""
        complete = [s for s, span in self.sim_time_s.items() if span >= 1.0 - 1e-6]
        if not complete:
            raise ValueError("the run is shorter than one simulated second: no rows")
        per = {name: [self.seconds[s][name] for s in complete] for name in (*LOOP_STAGES, "total")}
        per["other"] = [self.seconds[s]["total"] - sum(self.seconds[s][n] for n in LOOP_STAGES) for s in complete]
        total = sum(per["total"])
        rows = []
        for name in (*LOOP_STAGES, "other", "total"):
            v = np.asarray(per[name])
            rows.append(
                {
                    "stage": name,
                    "min_ms": round(float(v.min()), 3),
                    "median_ms": round(float(np.median(v)), 3),
                    "max_ms": round(float(v.max()), 3),
                    "mean_ms": round(float(v.mean()), 3),
                    "share": round(float(v.sum()) / total, 4) if total > 0 else 0.0,
                }
            )
        return rows


def bench_closed_loop(
    *, quick: bool = False, seed: int = 1, backends=RAYCAST_BACKENDS, max_sim_s: float | None = None
) -> dict:
    """The pool mission headless with ``budgets = "work"`` and seed ``seed`` (stopped after
    ``max_sim_s`` of simulated time: by default 40 s when ``quick``, else 300 s, time enough to
    finish), once per ray-cast backend in ``backends``, one after the
    other in this process: ``{"seed", "budgets", "backends": {backend: {"success",
    "sim_time_s", "wall_time_s", "realtime_factor", "timings_ms", "seconds", "stages"}},
    "embree_realtime_ratio"}`` (embree's realtime factor over pybullet's, when both ran), and at
    the top level the run of the configured default backend's keys (``success``, ...,
    ``timings_ms``, ``stages``). ``stages`` are :meth:`StageProbe.rows`: ms of wall time per
    simulated second, per stage."""
    from sim.runner import mission_config, run_mission
    from sim.scenario import load_scenario

    if max_sim_s is None:
        max_sim_s = 40.0 if quick else 300.0
    if not math.isfinite(max_sim_s) or max_sim_s < 1.0:
        raise ValueError(f"max_sim_s: must be finite and >= 1 s (one row's second), got {max_sim_s}")
    backends = tuple(backends)
    for backend in backends:
        if backend not in RAYCAST_BACKENDS:
            raise ValueError(f"backends: {backend!r} is not one of {', '.join(RAYCAST_BACKENDS)}")
    if not backends:
        raise ValueError("backends: give at least one ray-cast backend")
    scenario = load_scenario("pool")
    base = mission_config(scenario, budgets="work")
    runs: dict[str, dict] = {}
    for backend in backends:
        config = base.updated({"raycast": {"backend": backend}}, source="bench loop")
        probe = StageProbe()
        result = run_mission(scenario, seed=seed, max_sim_s=max_sim_s, config=config, on_tick=probe)
        run = {k: result[k] for k in ("success", "sim_time_s", "wall_time_s", "realtime_factor", "timings_ms")}
        run["seconds"] = len([s for s, span in probe.sim_time_s.items() if span >= 1.0 - 1e-6])
        run["stages"] = probe.rows()
        runs[backend] = run
    out: dict = {"seed": seed, "budgets": "work", "backends": runs}
    if "embree" in runs and "pybullet" in runs:
        out["embree_realtime_ratio"] = round(
            runs["embree"]["realtime_factor"] / max(runs["pybullet"]["realtime_factor"], 1e-9), 2
        )
    default = base.raycast.backend if base.raycast.backend in runs else backends[0]
    out.update(runs[default])
    out["backend"] = default
    return out


ELEVATION_SCENES = {
    # name: (sonar position in W [m], yaw [deg], tilt [deg], down from level) in the pool
    "floor, 9-21 deg from grazing": ((-8.0, -1.0, -8.0), 0.0, -15.0),
    "pillar on the floor": ((-4.0, -3.0, -8.0), 0.0, -12.0),
    "wall at 35 deg": ((5.0, 0.0, -4.0), 35.0, -5.0),
}
"""The pings of :func:`elevation_rays_study`: a grazing floor, a pillar with its shadow on the
floor, an oblique wall (the pool's bodies)."""


def elevation_rays_study(*, counts=(8, 16, 32, 64, 128), reference: int = 256, pings: int = 8) -> dict:
    """How the sonar image converges with ``raycast.elevation_rays``, on :data:`ELEVATION_SCENES`.

    Per scene and count: the clean image (no speckle, no background) against the clean image of
    ``reference`` rays (``image_err``: mean |grey difference| over the pixels lit in either;
    ``image_p99``: its 99th percentile), and the frontier of the clean fan against the
    reference's (``frontier_bins``: median |range difference| in range bins over the scan angles
    where both found a point, ``frontier_p95_bins``, ``frontier_missing``: angles where one found
    a point and the other not). Beside them, the speckle's own ping-to-ping variation at the
    reference count (``pings`` consecutive speckled pings with background, the same pose): the
    same image and frontier measures between consecutive pings."""
    from core.config import FrontierConfig
    from core.geometry import quat_from_euler, quat_multiply, tilt_quaternion
    from core.perception.frontier import FrontierExtractor
    from core.types import SonarFrame
    from sim.scenario import load_scenario
    from sim.sonar import SonarRaycaster
    from sim.world import World

    counts = tuple(int(c) for c in counts)
    if any(c < 1 for c in counts) or reference < max(counts):
        raise ValueError(f"counts: must be >= 1 and at most reference ({reference}), got {counts}")
    scenario = load_scenario("pool")
    config = scenario.config()
    spec = config.sonar.spec()
    world = World(scenario, config)
    extractor = FrontierExtractor(FrontierConfig())

    base = dataclasses.replace(config.raycast, backend="embree")
    clean_cfg = dataclasses.replace(base, speckle=False, background_level=0.0, background_std=0.0)

    def sonar(cfg, rays):
        return SonarRaycaster(
            world.client,
            spec=spec,
            config=dataclasses.replace(cfg, elevation_rays=rays),
            reflectivity=world.reflectivity,
            default_reflectivity=config.raycast.reflectivity,
            fan_height_px=config.sonar.fan_height_px,
            seed=0,
            meshes=world.meshes,
        )

    def frontier(polar, fan):
        points = extractor.step(SonarFrame(t_s=0.0, image=fan, spec=spec, polar=polar, frame_id=1))
        return dict(zip(np.round(np.degrees(points.bearing_rad), 3), points.range_m, strict=True))

    def compare(a, b):
        (pa, fa), (pb_, fb) = a, b
        lit = (pa > 0) | (pb_ > 0)
        diff = np.abs(pa.astype(np.int16) - pb_.astype(np.int16))[lit]
        ra, rb = frontier(pa, fa), frontier(pb_, fb)
        both = sorted(set(ra) & set(rb))
        bins = np.abs([ra[k] - rb[k] for k in both]) / spec.range_resolution_m if both else np.zeros(1)
        return {
            "image_err": round(float(diff.mean()) if diff.size else 0.0, 3),
            "image_p99": round(float(np.percentile(diff, 99)) if diff.size else 0.0, 1),
            "frontier_bins": round(float(np.median(bins)), 3),
            "frontier_p95_bins": round(float(np.percentile(bins, 95)), 2),
            "frontier_missing": len(set(ra) ^ set(rb)),
            "frontier_points": len(rb),
        }

    out: dict = {"counts": counts, "reference": reference, "scenes": {}}
    try:
        for name, (position, yaw_deg, tilt_deg) in ELEVATION_SCENES.items():
            quat = quat_multiply(
                quat_from_euler(0.0, 0.0, math.radians(yaw_deg)), tilt_quaternion(math.radians(tilt_deg))
            )
            ref = sonar(clean_cfg, reference).ping(position, quat)
            rows = {str(n): compare(sonar(clean_cfg, n).ping(position, quat), ref) for n in counts}
            noisy = sonar(base, reference)
            shots = [noisy.ping(position, quat) for _ in range(pings)]
            speckle = [compare(shots[i], shots[i + 1]) for i in range(pings - 1)]
            rows["speckle"] = {k: round(float(np.median([s[k] for s in speckle])), 3) for k in speckle[0]}
            out["scenes"][name] = rows
    finally:
        world.close()
    return out
