"""``tiltscan experiment avoidance``: the paper's Table 6, trials over odometry noise levels.

Each trial is one :func:`sim.runner.run_mission` with its own seed (the simulator's noise, the
odometry errors and everything random follow from it), run in parallel worker processes.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from core.config import Budgets

__all__ = ["run_avoidance", "table_markdown"]


def _trial(args: tuple) -> dict:
    scenario_ref, sigma, noise, estimator, budgets, seed, max_sim_s = args
    from sim.runner import run_mission
    from sim.scenario import load_scenario

    scenario = load_scenario(scenario_ref)
    result = run_mission(
        scenario, sigma_m=sigma, noise=noise, seed=seed, estimator=estimator, budgets=budgets, max_sim_s=max_sim_s
    )
    result.pop("timings_ms", None)
    return result


def _progress(done: int, total: int, started: float) -> None:
    width = 30
    filled = int(width * done / max(total, 1))
    elapsed = time.perf_counter() - started
    eta = elapsed / done * (total - done) if done else 0.0
    sys.stderr.write(
        f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} trials, {elapsed:.0f} s, eta {eta:.0f} s"
    )
    sys.stderr.flush()
    if done == total:
        sys.stderr.write("\n")


def run_avoidance(
    *,
    scenario: str = "pool",
    sigmas_m=(0.0, 0.25, 0.5),
    noise: str = "white",
    estimator: bool = True,
    budgets: Budgets = "wall",
    trials: int = 10,
    workers: int = 2,
    max_sim_s: float = 300.0,
    seed: int = 0,
    out: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Run ``trials`` missions per sigma; return the table rows and every trial's result.
    ``budgets`` "work" turns the planner's wall-time budgets off (see :func:`sim.runner.mission_config`):
    the table then depends on the seeds alone, on any machine and under any load."""
    from core.config import BUDGETS

    if budgets not in BUDGETS:
        raise ValueError(f"budgets: must be 'wall' or 'work', got {budgets!r}")
    jobs = [
        (scenario, float(s), noise, estimator, budgets, seed + k, max_sim_s) for s in sigmas_m for k in range(trials)
    ]
    results: list[dict] = []
    started = time.perf_counter()
    with (
        open(out, "w", encoding="utf-8") if out else contextlib.nullcontext() as sink,
        ProcessPoolExecutor(max_workers=max(1, workers)) as pool,
    ):
        futures = [pool.submit(_trial, job) for job in jobs]
        for i, future in enumerate(as_completed(futures), 1):
            result = future.result()
            results.append(result)
            if sink is not None:
                sink.write(json.dumps(result) + "\n")
                sink.flush()
            if progress:
                _progress(i, len(jobs), started)
    rows = []
    for s in sigmas_m:
        group = [r for r in results if abs(r["sigma_m"] - float(s)) < 1e-12]
        successes = [r for r in group if r["success"]]
        rows.append(
            {
                "sigma_m": float(s),
                "trials": len(group),
                "successes": len(successes),
                "success_rate": round(len(successes) / len(group), 3) if group else None,
                "mean_mission_time_s": round(float(np.mean([r["sim_time_s"] for r in successes])), 1)
                if successes
                else None,
                "collisions": int(sum(r["collisions"] for r in group)),
                "collided_trials": int(sum(r["collided"] for r in group)),
            }
        )
    return {
        "scenario": scenario,
        "noise": noise,
        "estimator": estimator,
        "budgets": budgets,
        "table": rows,
        "paper_success_rate": {"0.0": 1.0, "0.25": 0.6, "0.5": 0.3},
        "wall_time_s": round(time.perf_counter() - started, 1),
        "trials": sorted(results, key=lambda r: (r["sigma_m"], r["seed"])),
    }


def table_markdown(result: dict) -> str:
    """The paper's Table 6 as a Markdown table."""
    lines = [
        f"Avoidance on `{result['scenario']}`, {result['noise']} noise, "
        f"estimator {'on' if result['estimator'] else 'off'}, "
        f"planner budgets: {result.get('budgets', 'wall')}",
        "",
        "| sigma (m) | trials | successes | success rate | paper | mean mission time (s) | collisions |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in result["table"]:
        paper = result["paper_success_rate"].get(str(row["sigma_m"]), None)
        lines.append(
            f"| {row['sigma_m']} | {row['trials']} | {row['successes']} | {row['success_rate']:.0%} | "
            f"{'' if paper is None else f'{paper:.0%}'} | {row['mean_mission_time_s']} | {row['collisions']} |"
        )
    return "\n".join(lines)
