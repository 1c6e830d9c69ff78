"""``tiltscan experiment piers``: the paper's Table 2 measurement in the simulator.

The ROV holds station (the NMPC on a fixed setpoint) while the head sweeps; between sweeps it
turns in place to each of the scenario's ``scan_headings_deg`` so that every pier falls inside the
fan. The perception stage builds and filters the cloud; vertical cylinders are then fitted to it
and compared with the scenario's true cylinders, matched by nearest centre.

Works for any scenario with vertical cylinders: any count, diameters and spacings.
"""

from __future__ import annotations

import math
import time

import numpy as np

from core.config import Config
from core.control.nmpc import Nmpc
from core.geometry import quat_to_euler, wrap_angle
from core.perception.pipeline import Perception
from core.perception.structures import fit_vertical_cylinders
from core.types import Odometry, SonarFrame, TiltAngle
from sim.scenario import Scenario, ScenarioError
from sim.simulator import Simulator

__all__ = ["run_piers", "state_from_odometry"]


def state_from_odometry(odometry: Odometry) -> np.ndarray:
    """The 12-state the controller sees: pose from the odometry, body velocity from its twist."""
    eta = np.concatenate([odometry.pose.position_m, quat_to_euler(odometry.pose.quaternion_wxyz)])
    return np.concatenate([eta, odometry.twist.linear_m_s, odometry.twist.angular_rad_s])


def _sweep_period_s(config: Config) -> float:
    p = config.pantilt
    rate = min(p.rate_deg_s, p.max_rate_deg_s)
    return 2.0 * (p.sweep_max_deg - p.sweep_min_deg) / rate


def _match(truth: list[dict], estimates: list) -> list[tuple[dict, object | None]]:
    """Greedy nearest-centre matching of true cylinders to fitted ones (each used once)."""
    pairs = []
    used: set[int] = set()
    order = sorted(
        ((np.hypot(*(np.array(t["center_m"][:2]) - np.array(e.center_m[:2]))), i, j) for i, t in enumerate(truth) for j, e in enumerate(estimates)),
    )
    assigned: dict[int, int] = {}
    for dist, i, j in order:
        if i in assigned or j in used or dist > truth[i]["radius_m"] + 1.0:
            continue
        assigned[i] = j
        used.add(j)
    for i, t in enumerate(truth):
        pairs.append((t, estimates[assigned[i]] if i in assigned else None))
    return pairs


def run_piers(scenario: Scenario, *, seed: int | None = None, config: Config | None = None, settle_tolerance_deg: float = 3.0) -> dict:
    """Run the station-keeping scan and the cylinder fit; return the summary dict."""
    truth = [
        {"name": o.name or f"cylinder {i}", "center_m": o.center_m, "radius_m": o.radius_m}
        for i, o in enumerate(scenario.obstacles)
        if o.kind == "cylinder"
    ]
    if not truth:
        raise ScenarioError(f"{scenario.source}: the piers experiment needs at least one vertical cylinder obstacle")
    config = config or scenario.config()
    wall0 = time.perf_counter()
    sim = Simulator(scenario, config=config, seed=seed)
    perception = Perception(config)
    mpc = Nmpc(config.mpc, config.rov)
    headings = [math.radians(h) for h in (scenario.scan_headings_deg or (scenario.start_yaw_deg,))]
    station = np.array(scenario.start_m, dtype=float)
    control_dt = 1.0 / config.mpc.rate_hz
    sweep_s = _sweep_period_s(config)
    state = None
    try:
        for heading in headings:
            reference = np.array([*station, heading])
            settled_at = None
            t_heading = sim.time_s
            while True:
                for message in sim.step(control_dt):
                    if isinstance(message, (SonarFrame, TiltAngle, Odometry)):
                        perception.step(message)
                    if isinstance(message, Odometry):
                        state = state_from_odometry(message)
                if state is not None:
                    command = mpc.step(t_s=sim.time_s, state=state, reference=reference)
                    sim.command_thrust(command)
                    yaw_error = abs(float(wrap_angle(state[5] - heading)))
                    if settled_at is None and yaw_error < math.radians(settle_tolerance_deg) and abs(state[11]) < 0.05:
                        settled_at = sim.time_s
                if settled_at is not None and sim.time_s - settled_at >= sweep_s:
                    break
                if sim.time_s - t_heading > 60.0 + sweep_s:
                    break  # could not settle: go on with what the map has
        cloud = perception.cloud()
        structures = fit_vertical_cylinders(cloud.points_m, seed=0 if seed is None else seed)
        sim_time = sim.time_s
        collisions = sim.collisions
        dropped = perception.projector.dropped_total
    finally:
        sim.close()

    pairs = _match(truth, structures)
    piers = []
    errors = []
    for t, e in pairs:
        row = {
            "name": t["name"],
            "true_center_m": [round(float(v), 4) for v in t["center_m"][:2]],
            "true_diameter_m": round(2.0 * t["radius_m"], 4),
            "est_center_m": None if e is None else [round(float(v), 4) for v in e.center_m[:2]],
            "est_diameter_m": None if e is None else round(float(e.diameter_m), 4),
            "error_m": None if e is None else round(abs(float(e.diameter_m) - 2.0 * t["radius_m"]), 4),
        }
        if e is not None:
            errors.append(row["error_m"])
        piers.append(row)
    # Spacings between neighbours along the line the true centres lie on.
    centres = np.array([t["center_m"][:2] for t, _ in pairs], dtype=float)
    axis = np.array([1.0, 0.0])
    if len(centres) > 1:
        _, _, vt = np.linalg.svd(centres - centres.mean(axis=0))
        axis = vt[0]
    order = np.argsort(centres @ axis)
    spacings = []
    for a, b in zip(order[:-1], order[1:]):
        (ta, ea), (tb, eb) = pairs[a], pairs[b]
        true_m = float(np.hypot(*(np.array(ta["center_m"][:2]) - np.array(tb["center_m"][:2]))))
        est_m = None
        if ea is not None and eb is not None:
            est_m = float(np.hypot(*(np.array(ea.center_m[:2]) - np.array(eb.center_m[:2]))))
            errors.append(abs(est_m - true_m))
        spacings.append(
            {
                "between": [ta["name"], tb["name"]],
                "true_m": round(true_m, 4),
                "est_m": None if est_m is None else round(est_m, 4),
                "error_m": None if est_m is None else round(abs(est_m - true_m), 4),
            }
        )
    matched = sum(e is not None for _, e in pairs)
    return {
        "scenario": scenario.name,
        "piers": piers,
        "spacings": spacings,
        "max_error_m": round(max(errors), 4) if errors and matched == len(pairs) else None,
        "all_found": matched == len(pairs),
        "extra_structures": len(structures) - matched,
        "cloud_points": len(cloud),
        "map_counts": perception.map.counts,
        "frames": perception.frames,
        "dropped_frames": dropped,
        "collisions": collisions,
        "sim_time_s": round(sim_time, 3),
        "wall_time_s": round(time.perf_counter() - wall0, 3),
        "paper_max_error_m": 0.203,
    }
