"""``tiltscan experiment piers``: the paper's Table 2 measurement in the simulator.

The ROV holds station (the Autonomy with a hold mission: the NMPC on a fixed setpoint) while the
head sweeps. Between sweeps it turns in place to each of the scenario's ``scan_headings_deg``, or,
when it gives none, to as few headings as show every pier in range whole inside the fan
(:func:`scan_headings_rad`). A scenario may list further ``scan_stations_m``: the ROV moves to
each at 0.3 m/s and scans again there. The perception stage builds and filters the cloud;
vertical cylinders are then fitted to it and compared with the scenario's true cylinders
(:func:`sim.scenario.truth_cylinders`), matched by nearest centre
(:func:`core.perception.survey.compare_with_truth`). From one station the fit is weighted by
range and incidence from it, and a second fit to the map's points before its statistical filter
adds the piers the first did not find (:func:`core.perception.structures.add_unmatched`).

Works for any scenario with vertical cylinders: any count, diameters and spacings. Random layouts
(:func:`run_random_layouts`) are scanned from a station abeam of every pier (:func:`pier_layout`),
as a campaign (:mod:`sim.experiments.campaign`): on worker processes or on Ray, resumable.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from core.autonomy import Autonomy, step_closed_loop
from core.config import Config
from core.geometry import wrap_angle
from core.perception.structures import add_unmatched, fit_vertical_cylinders, seen_from_options
from core.perception.survey import compare_with_truth
from core.perception.sweep_graph import smooth_history
from core.types import Cloud, Mission
from sim.experiments.campaign import (
    Executor,
    apply_overrides,
    check_registration_settings,
    flat_overrides,
    run_campaign,
    sorted_by,
)
from sim.runner import registration_summary
from sim.scenario import Scenario, ScenarioError, truth_cylinders
from sim.simulator import Simulator

__all__ = ["layout_trials", "pier_layout", "run_piers", "run_random_layouts", "scan_headings_rad"]


def _sweep_period_s(config: Config) -> float:
    p = config.pantilt
    rate = min(p.rate_deg_s, p.max_rate_deg_s)
    return 2.0 * (p.sweep_max_deg - p.sweep_min_deg) / rate


def scan_headings_rad(
    scenario: Scenario, station_m, *, hfov_deg: float, range_m: float, margin_deg: float = 4.0
) -> list[float]:
    """The headings to scan from at one station: the scenario's own, or else as few as will show
    every cylinder within range whole. Each cylinder covers the bearings of its silhouette,
    centre bearing +- asin(radius / distance), widened by ``margin_deg`` on each side (the beam
    width smears an echo a little past its edge, and a fit on an arc cut by the fan's edge is
    biased). Cylinders are taken in order of bearing and grouped while their widened silhouettes
    together fit inside the aperture ``hfov_deg``; each heading aims at the middle of its group's
    span. A cylinder too close to fit whole is aimed at on its own."""
    if scenario.scan_headings_deg:
        return [math.radians(h) for h in scenario.scan_headings_deg]
    sx, sy = station_m[0], station_m[1]
    margin = math.radians(margin_deg)
    spans = []
    for o in scenario.obstacles:
        if o.kind != "cylinder":
            continue
        dist = math.hypot(o.center_m[0] - sx, o.center_m[1] - sy)
        if dist - o.radius_m >= 0.9 * range_m or dist <= o.radius_m:
            continue
        bearing = math.atan2(o.center_m[1] - sy, o.center_m[0] - sx)
        half = math.asin(o.radius_m / dist) + margin
        spans.append((bearing - half, bearing + half))
    if not spans:
        return [math.radians(scenario.start_yaw_deg)]
    spans.sort()
    aperture = math.radians(hfov_deg)
    groups = [list(spans[0])]
    for lo, hi in spans[1:]:
        if max(hi, groups[-1][1]) - groups[-1][0] <= aperture:
            groups[-1][1] = max(hi, groups[-1][1])
        else:
            groups.append([lo, hi])
    return [0.5 * (lo + hi) for lo, hi in groups]


STATION_MODES = ("abeam", "one")
"""Where :func:`pier_layout` scans from: a station abeam of every pier, or one station only."""

ONE_STATION_STANDOFF_M = 4.5
"""The single station's distance off the piers' line (``stations="one"``) [m]."""


def pier_layout(
    *,
    n_piers: int,
    diameters_m,
    spacings_m,
    standoff_m: float | None = None,
    depth_m: float = 8.0,
    name: str = "layout",
    stations: str = "abeam",
) -> dict:
    """A scenario (as a dict for :func:`sim.scenario.parse_scenario`) of ``n_piers`` round piers on
    the line y = 0 (centred on x = 0) and where to scan them from.

    ``stations="abeam"`` (default; ``standoff_m`` default 5.5): a scan station ``standoff_m`` off
    the line abeam of every pier, as an ROV pilot works along a bridge: each pier is then seen
    face-on from its own station and obliquely from its neighbours', so the arcs of several views
    join into one much wider than any single view gives (a fit to one view's arc is sensitive to
    the small outward smear of the echo at the arc's ends, which the beam width causes).
    ``stations="one"`` (``standoff_m`` default :data:`ONE_STATION_STANDOFF_M`): one station
    ``standoff_m`` off the line at x = 0, turning in place to see every pier (the paper's Table 2,
    or a pilot whom the current or the access keeps in one place)."""
    if stations not in STATION_MODES:
        raise ValueError(f"stations: expected one of {', '.join(STATION_MODES)}, got {stations!r}")
    if standoff_m is None:
        standoff_m = 5.5 if stations == "abeam" else ONE_STATION_STANDOFF_M
    diameters_m = list(diameters_m)
    spacings_m = list(spacings_m)
    if len(diameters_m) != n_piers or len(spacings_m) != n_piers - 1:
        raise ValueError(f"diameters_m, spacings_m: need {n_piers} diameters and {n_piers - 1} spacings")
    xs = np.concatenate([[0.0], np.cumsum(spacings_m)])
    xs -= 0.5 * (xs[0] + xs[-1])
    station_xs = [float(x) for x in xs] if stations == "abeam" else [0.0]
    stations_m = [[x, -standoff_m, -3.0] for x in station_xs]
    half_x = float(abs(xs).max() + 10.0)
    return {
        "name": name,
        "world": {
            "size_m": [2 * half_x, 2 * (standoff_m + 10.0), depth_m + 1.0],
            "floor_depth_m": depth_m,
            "walls": False,
        },
        "obstacle": [
            {
                "name": f"pier {i + 1}",
                "kind": "cylinder",
                "center_m": [float(x), 0.0, -depth_m + (depth_m + 1.0) / 2],
                "radius_m": float(d) / 2.0,
                "height_m": depth_m + 1.0,
            }
            for i, (x, d) in enumerate(zip(xs, diameters_m, strict=True))
        ],
        "vehicle": {"start_m": stations_m[0], "start_yaw_deg": 90.0},
        "mission": {"hold": True, "scan_stations_m": stations_m[1:]},
        "sync": {"elevation_model": "nearest_horizontal"},
    }


def pier_field(
    *, diameters_m, centers_m, depth_m: float = 8.0, name: str = "field", station_m=(0.0, 0.0, -3.0)
) -> dict:
    """A scenario (a dict for :func:`sim.scenario.parse_scenario`) of round piers at
    ``centers_m`` (N, 2) [m] in plan view around one scan station ``station_m``, which turns in
    place to each group of them (:func:`scan_headings_rad`), starting towards the first: a pier
    field (a jetty, the piers of two spans meeting) measured from the one place the current or
    the access leaves a pilot."""
    diameters = [float(d) for d in diameters_m]
    centers = np.asarray(centers_m, dtype=float).reshape(-1, 2)
    if len(diameters) != len(centers) or not diameters:
        raise ValueError(
            f"diameters_m, centers_m: need as many diameters as centres, got {len(diameters)}, {len(centers)}"
        )
    station = [float(v) for v in station_m]
    half = float(np.abs(centers - np.array(station[:2])).max() + 10.0)
    first = centers[0] - np.array(station[:2])
    return {
        "name": name,
        "world": {"size_m": [2 * half, 2 * half, depth_m + 1.0], "floor_depth_m": depth_m, "walls": False},
        "obstacle": [
            {
                "name": f"pier {i + 1}",
                "kind": "cylinder",
                "center_m": [float(c[0]), float(c[1]), -depth_m + (depth_m + 1.0) / 2],
                "radius_m": d / 2.0,
                "height_m": depth_m + 1.0,
            }
            for i, (c, d) in enumerate(zip(centers, diameters, strict=True))
        ],
        "vehicle": {"start_m": station, "start_yaw_deg": math.degrees(math.atan2(first[1], first[0]))},
        "mission": {"hold": True},
        "sync": {"elevation_model": "nearest_horizontal"},
        # seen from one place, a pier's arc is short and its flanks' flare counts: corrected
        "flare": {"enabled": True},
    }


def _draw_field(rng: np.random.Generator, *, range_m: float, margin_deg: float = 4.0, tries: int = 200):
    """One pier field for one station at the origin (:func:`layout_trials`), or None: 2-5 piers of
    1-3 m, each at 4-9 m from its nearest earlier one (and at least 4 m, and 1 m of water, from
    every other), the edges of its silhouette within 0.85 ``range_m`` and its near face 2 m or
    more away, and its silhouette, widened by ``margin_deg`` on each side, clear of the others'
    (every pier seen whole, none behind another)."""
    n = int(rng.integers(2, 6))
    diameters = rng.uniform(1.0, 3.0, n)
    centers: list[np.ndarray] = []
    spans: list[tuple[float, float]] = []
    margin = math.radians(margin_deg)
    for d in diameters:
        r = d / 2.0
        far = math.sqrt((0.85 * range_m) ** 2 + r * r)
        for _ in range(tries):
            dist = rng.uniform(r + 2.0, far)
            bearing = rng.uniform(-math.pi, math.pi)
            c = dist * np.array([math.cos(bearing), math.sin(bearing)])
            gaps = [float(np.hypot(*(c - o))) for o in centers]
            if centers and not 4.0 <= min(gaps) <= 9.0:
                continue
            if any(g < max(4.0, r + 0.5 * dj + 1.0) for g, dj in zip(gaps, diameters, strict=False)):
                continue
            half = math.asin(r / dist) + margin
            if any(abs(math.remainder(bearing - mid, 2 * math.pi)) < half + w for mid, w in spans):
                continue
            centers.append(c)
            spans.append((bearing, half))
            break
        else:
            return None
    return diameters, np.array(centers)


def _fit_options(cloud: Cloud, config: Config, seed: int | None, one_station: bool) -> dict[str, Any]:
    """The pier fit's options for a map's ``cloud``: from one station, each point weighted by range
    and incidence as seen from where the sonar was when it saw it (the map's origins), and its
    elevation from there and its bearing in the fan giving how far apart the tilted beam's rays
    point (the cone's spread; :func:`core.perception.structures.seen_from_options`)."""
    options: dict[str, Any] = {
        "seed": 0 if seed is None else seed,
        "beam_width_rad": math.radians(config.sonar.beam_width_deg),
    }
    if one_station:
        options.update(
            seen_from_options(
                cloud,
                beam_width_rad=math.radians(config.sonar.beam_width_deg),
                vfov_rad=math.radians(config.sonar.vfov_deg),
                hfov_rad=math.radians(config.sonar.hfov_deg),
            )
        )
    return options


def _measure(cloud: Cloud, stored: Cloud | None, config: Config, seed: int | None) -> list:
    """The piers fitted to a map's ``cloud``; from one station (``stored``: the map's points
    before its statistical filter) a second fit to those adds the piers the first did not find:
    the filter has one threshold for the whole cloud, so it can thin a far pier's sparse points
    away beside near, dense ones."""
    one_station = stored is not None
    structures = fit_vertical_cylinders(cloud.points_m, **_fit_options(cloud, config, seed, one_station))
    if stored is not None:
        more = fit_vertical_cylinders(stored.points_m, **_fit_options(stored, config, seed, one_station))
        structures = add_unmatched(structures, more)
    return structures


def run_piers(
    scenario: Scenario, *, seed: int | None = None, config: Config | None = None, settle_tolerance_deg: float = 3.0
) -> dict:
    """Run the station-keeping scan and the cylinder fit; return the summary dict."""
    truth = truth_cylinders(scenario)
    if not truth:
        raise ScenarioError(f"{scenario.source}: the piers experiment needs at least one vertical cylinder obstacle")
    config = config or scenario.config()
    wall0 = time.perf_counter()
    sim = Simulator(scenario, config=config, seed=seed)
    heading = math.radians(scenario.start_yaw_deg)
    autonomy = Autonomy(config, mission=Mission(0.0, hold_m=scenario.start_m, hold_yaw_rad=heading))
    stations = [np.array(scenario.start_m, dtype=float)] + [np.array(s, dtype=float) for s in scenario.scan_stations_m]
    control_dt = 1.0 / config.mpc.rate_hz
    sweep_s = _sweep_period_s(config)
    history = autonomy.registration.keep_history() if config.registration.enabled else None

    def tick(station, yaw: float) -> None:
        autonomy.set_mission(Mission(sim.time_s, hold_m=station, hold_yaw_rad=yaw))
        step_closed_loop(sim, autonomy, control_dt)

    try:
        for i, station in enumerate(stations):
            if i > 0:  # transit to the next station at a walking pace of 0.3 m/s, then scan
                state = autonomy.state
                start = state[0:3].copy() if state is not None else stations[i - 1]
                legs = max(1, int(np.linalg.norm(station - start) / (0.3 * control_dt)))
                for k in range(1, legs + 1):
                    tick(start + (station - start) * k / legs, heading)
            headings = scan_headings_rad(
                scenario, station, hfov_deg=config.sonar.hfov_deg, range_m=config.sonar.range_m
            )
            for heading in headings:
                settled_at = None
                t_heading = sim.time_s
                while True:
                    tick(station, heading)
                    state = autonomy.state
                    if state is not None and settled_at is None:
                        yaw_error = abs(float(wrap_angle(state[5] - heading)))
                        if yaw_error < math.radians(settle_tolerance_deg) and abs(state[11]) < 0.05:
                            settled_at = sim.time_s
                    if settled_at is not None and sim.time_s - settled_at >= sweep_s:
                        break
                    if sim.time_s - t_heading > 60.0 + sweep_s:
                        break  # could not settle: go on with what the map has
        perception = autonomy.perception
        one_station = len(stations) == 1
        cloud = perception.cloud()
        stored = perception.map.stored() if one_station else None
        as_laid = None
        if history is not None:
            # the map re-laid with the poses the whole run gives (the pose graph over its sweeps)
            track = smooth_history(history, config=config.registration)
            as_laid = _measure(cloud, stored, config, seed)
            cloud = track.reproject(cloud)
            stored = None if stored is None else track.reproject(stored)
        structures = _measure(cloud, stored, config, seed)
        sim_time = sim.time_s
        collisions = sim.collisions
        dropped = perception.projector.dropped_total
        final_truth = sim.truth().state
    finally:
        sim.close()

    laid: dict[str, Any] = {}
    if as_laid is not None:
        before = compare_with_truth(truth, as_laid)
        laid = {"as_laid": {"max_error_m": before["max_error_m"], "all_found": before["all_found"]}}
    return {
        "scenario": scenario.name,
        **compare_with_truth(truth, structures),
        **laid,
        "cloud_points": len(cloud),
        "map_counts": perception.map.counts,
        "frames": perception.frames,
        "dropped_frames": dropped,
        "collisions": collisions,
        "sim_time_s": round(sim_time, 3),
        "wall_time_s": round(time.perf_counter() - wall0, 3),
        "noise": config.odometry.noise,
        "final_position_error_m": None
        if autonomy.state is None
        else round(float(np.hypot(*(autonomy.state[0:2] - final_truth[0:2]))), 4),
        "registration": registration_summary(autonomy),
        "paper_max_error_m": 0.203,
    }


def _layout(trial: dict) -> dict:
    """One random layout (in a campaign's worker): :func:`pier_layout` of the trial's piers,
    measured by :func:`run_piers` with the trial's seed and config overrides (``set``)."""
    from sim.scenario import parse_scenario

    k = trial["layout"]
    if "centers_m" in trial:
        data = pier_field(diameters_m=trial["diameters_m"], centers_m=trial["centers_m"], name=f"layout {k}")
    else:
        data = pier_layout(
            n_piers=trial["piers"], diameters_m=trial["diameters_m"], spacings_m=trial["spacings_m"], name=f"layout {k}"
        )
    scenario = parse_scenario(data, source=f"layout-{k}")
    config = scenario.config()
    if "noise" in trial:
        config = config.updated({"odometry": {"noise": trial["noise"]}}, source="--noise")
    if "registration" in trial:
        config = config.updated({"registration": {"enabled": trial["registration"]}}, source="--registration")
    config = apply_overrides(config, trial["set"])
    result = run_piers(scenario, seed=trial["seed"], config=config)
    extra = {}
    if "noise" in trial or "registration" in trial:
        extra = {
            "noise": result["noise"],
            "registration_enabled": config.registration.enabled,
            "final_position_error_m": result["final_position_error_m"],
            "registration": result["registration"],
        }
    return {
        "layout": k,
        "piers": trial["piers"],
        "diameters_m": [round(float(d), 3) for d in trial["diameters_m"]],
        **(
            {"centers_m": [[round(float(v), 3) for v in c] for c in trial["centers_m"]]}
            if "centers_m" in trial
            else {"spacings_m": [round(float(v), 3) for v in trial["spacings_m"]]}
        ),
        "stations": 1 + len(scenario.scan_stations_m),
        "pier_errors": [
            {
                "true_diameter_m": p["true_diameter_m"],
                "error_m": p["error_m"],
                "sigma_m": p["est_diameter_sigma_m"],
                "center_error_m": p["center_error_m"],
                "center_sigma_m": p["est_center_sigma_m"],
            }
            for p in result["piers"]
        ],
        "max_error_m": result["max_error_m"],
        "all_found": result["all_found"],
        "extra_structures": result["extra_structures"],
        "cloud_points": result["cloud_points"],
        "sim_time_s": result["sim_time_s"],
        **({"as_laid": result["as_laid"]} if "as_laid" in result else {}),
        **extra,
    }


def layout_trials(
    *,
    count: int,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    noise: str | None = None,
    registration: Sequence[bool] | None = None,
    stations: str = "abeam",
    range_m: float = 10.0,
) -> list[dict]:
    """The random layouts' trials: layout k (2-5 piers, diameters 1-3 m, spacings 4-9 m) drawn
    k-th from the generator of ``seed`` (``layouts_seed``), measured with seed ``seed + k``.
    ``noise`` (an odometry noise model) and ``registration`` (True: on) go into the trials only
    when given; with ``registration`` every layout is measured once per value, same seed.

    ``stations="one"`` (then in the trials as ``stations``, with ``centers_m`` in place of
    ``spacings_m``): piers on one line 4-9 m apart cannot all be within a 10 m sonar's range of one
    place when there are four or five of them, so each layout is a pier field around one station
    (:func:`pier_field`, drawn by :func:`_draw_field`: the same counts, diameters and
    neighbour distances, every pier within range and seen whole; a draw that does not fit is
    drawn again)."""
    if stations not in STATION_MODES:
        raise ValueError(f"stations: expected one of {', '.join(STATION_MODES)}, got {stations!r}")
    rng = np.random.default_rng(seed)
    trials = []
    settings: dict = {} if noise is None else {"noise": noise}
    if stations != "abeam":
        settings["stations"] = stations
    for k in range(count):
        if stations == "one":
            field = None
            while field is None:
                field = _draw_field(rng, range_m=range_m)
            diameters, centers = field
            trials.append(
                {
                    "experiment": "piers",
                    "layouts_seed": seed,
                    "layout": k,
                    "piers": len(diameters),
                    "diameters_m": [float(d) for d in diameters],
                    "centers_m": [[float(v) for v in c] for c in centers],
                    **settings,
                    "set": flat_overrides(overrides),
                    "seed": seed + k,
                }
            )
            continue
        n = int(rng.integers(2, 6))
        diameters = rng.uniform(1.0, 3.0, n)
        spacings = rng.uniform(4.0, 9.0, n - 1)
        trials.append(
            {
                "experiment": "piers",
                "layouts_seed": seed,
                "layout": k,
                "piers": n,
                "diameters_m": [float(d) for d in diameters],
                "spacings_m": [float(v) for v in spacings],
                **settings,
                "set": flat_overrides(overrides),
                "seed": seed + k,
            }
        )
    if registration is None:
        return trials
    return [{**t, "registration": bool(r)} for r in registration for t in trials]


def run_random_layouts(
    *,
    count: int,
    seed: int = 0,
    workers: int | None = 1,
    executor: Executor = "process",
    address: str | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
    overrides: Mapping[str, Any] | None = None,
    noise: str | None = None,
    registration: Sequence[bool] | None = None,
    stations: str = "abeam",
) -> dict:
    """``count`` random layouts (:func:`layout_trials`), each measured by :func:`run_piers`, as
    a campaign (:func:`sim.experiments.campaign.run_campaign`: ``executor``, ``workers``,
    ``address``, ``out``, ``resume``); returns every layout's result and the min / median / max
    over the layouts of each one's worst error, beside the target. A crashed layout is listed
    in ``crashed``; the min and max then stay unset, as for a layout with a pier not found.

    ``noise``: the odometry noise model of every layout (default: the layout's, white with sigma 0).
    ``registration`` (e.g. ``(True, False)``): every layout measured once per value, same seed,
    and the summary given per value in ``rows`` (each as above, with its ``registration``: "on"
    or "off", and the final position error's min / median / max over the layouts). With
    registration on, the map is measured re-laid by the pose graph over its sweeps
    (:mod:`core.perception.sweep_graph`); ``as_laid_max_error_m`` gives the min / median / max
    of the worst errors measured on the same maps as laid."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count: must be an integer >= 1, got {count!r}")
    base = Config() if noise is None else Config().updated({"odometry": {"noise": noise}}, source="noise")
    apply_overrides(base, overrides)  # a bad override fails here, before any worker starts
    registration = check_registration_settings(registration, overrides=overrides)
    campaign = run_campaign(
        f"{__name__}:_layout",
        layout_trials(
            count=count,
            seed=seed,
            overrides=overrides,
            noise=noise,
            registration=registration,
            stations=stations,
            range_m=base.sonar.range_m,
        ),
        describe=_describe_layout,
        executor=executor,
        workers=workers,
        address=address,
        out=out,
        resume=resume,
        progress=progress,
    )
    if registration is None:
        summary = _layouts_summary(campaign.results, campaign.crashed, count)
        crashed = summary.pop("crashed")
        return {
            **summary,
            "stations": stations,
            "target_max_error_m": 0.15 if stations == "abeam" else 0.10,
            "paper_max_error_m": 0.203,
            "set": flat_overrides(overrides),
            **campaign.report(),
            "crashed": crashed,
        }
    rows = []
    for enabled in registration:
        row = _layouts_summary(
            [(t, r) for t, r in campaign.results if t["registration"] == enabled],
            [(t, f) for t, f in campaign.crashed if t["registration"] == enabled],
            count,
        )
        finals = [la["final_position_error_m"] for la in row["layouts"] if la["final_position_error_m"] is not None]
        row["final_position_error_m"] = (
            {"min": min(finals), "median": round(float(np.median(finals)), 4), "max": max(finals)} if finals else None
        )
        laid = _as_laid_summary(row["layouts"], count)
        if laid is not None:
            row["as_laid_max_error_m"] = laid
        rows.append({"registration": "on" if enabled else "off", **row})
    return {
        "noise": noise,
        "registration": ["on" if r else "off" for r in registration],
        "rows": rows,
        "target_max_error_m": 0.10,  # piers measured under odometry noise, registration on (re-laid map)
        "paper_max_error_m": 0.203,
        "set": flat_overrides(overrides),
        **campaign.report(),
    }


def _describe_layout(trial: dict) -> str:
    setting = "" if "registration" not in trial else f", registration {'on' if trial['registration'] else 'off'}"
    return f"layout {trial['layout']} (seed {trial['seed']}, {trial['piers']} piers{setting})"


def _as_laid_summary(layouts: list[dict], count: int) -> dict | None:
    """The min / median / max over ``layouts`` of each one's worst error on its map as laid
    (``as_laid``: registration on, before the pose graph re-laid the map), None without any; the
    min and max stay unset unless all ``count`` layouts have one with every pier found."""
    laid = [la["as_laid"]["max_error_m"] for la in layouts if "as_laid" in la]
    if not laid:
        return None
    known = [v for v in laid if v is not None]
    complete = len(laid) == count and len(known) == count
    return {
        "min": min(known) if complete else None,
        "median": round(float(np.median(known)), 4) if known else None,
        "max": max(known) if complete else None,
    }


def _layouts_summary(results, crashes, count: int) -> dict:
    """The layouts' results in order, and the min / median / max of each one's worst error."""
    layouts = [r for _, r in sorted_by(results, "layout")]
    crashed = [
        {"layout": t["layout"], "seed": t["seed"], "error": f.error, "traceback": f.traceback}
        for t, f in sorted_by(crashes, "layout")
    ]
    errors = [layout["max_error_m"] for layout in layouts if layout["max_error_m"] is not None]
    complete = bool(errors) and len(errors) == count
    piers = [p for layout in layouts for p in layout.get("pier_errors", []) if p["error_m"] is not None]
    return {
        "layouts": layouts,
        "all_found": len(layouts) == count and all(layout["all_found"] for layout in layouts),
        "piers_found": f"{len(piers)} of {sum(layout['piers'] for layout in layouts)}",
        "median_pier_error_m": round(float(np.median([p["error_m"] for p in piers])), 4) if piers else None,
        "coverage_2sigma": _coverage(piers, "error_m", "sigma_m"),
        "center_coverage_2sigma": _coverage(piers, "center_error_m", "center_sigma_m"),
        "min_max_error_m": min(errors) if complete else None,
        "median_max_error_m": round(float(np.median(errors)), 4) if errors else None,
        "max_error_m": max(errors) if complete else None,
        "crashed": crashed,
    }


def _coverage(piers: list[dict], error: str, sigma: str) -> float | None:
    """The fraction of ``piers`` whose ``error`` is within twice their ``sigma`` (an unknown
    sigma counts as not covering)."""
    if not piers:
        return None
    inside = sum(p[sigma] is not None and p[error] <= 2.0 * p[sigma] for p in piers)
    return round(inside / len(piers), 3)
