"""``tiltscan bench live``: the live path against the emulator, in real time.

What it measures, each beside its reference from the same run:

- **missions**: the pool mission flown through the live link (``tiltscan emulate`` in a child
  process, :func:`console.live_run.run_live_mission` here) at each odometry noise and seed:
  success by the true pose, collisions, time flown. Reference: the same mission, seed and
  ray-cast backend flown headless on the simulator in this process (:func:`sim.runner.run_mission`).
- **latency**: from a ping's arrival on the socket to the first MANUAL_CONTROL sent with a command
  computed after the Autonomy took it; min / median / p99 / max over every ping of every mission.
  Reference: the control period (``1 / mpc.rate_hz``), the budget the loop works in.
- **control rate**: the MANUAL_CONTROL rate the emulated vehicle received (its own count) and the
  largest gap. Reference: 20 Hz, the issue's floor.
- **link loss and reconnection**: the emulator frozen (SIGSTOP: nothing closed, nothing more
  sent, as a cut tether) and killed (SIGKILL, then started again on the same ports) while
  autonomy is engaged. Loss: from the signal to autonomy off (``link_loss_s`` is the frozen one,
  which only the watchdogs can tell). Reconnection: from the emulator ready or continued to both
  links back. References: the targets, 2.5 s and 5 s.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from console.live_run import run_live_mission
from core.io.live import open_live_vehicle
from sim.emulator.process import EmulatorProcess, start_emulator
from sim.runner import mission_config, run_mission
from sim.scenario import load_scenario

__all__ = ["bench_live", "free_udp_port"]

LOSS_TARGET_S = 2.5
RECONNECT_TARGET_S = 5.0
RATE_FLOOR_HZ = 20.0


def _cpu_name() -> str:
    """The CPU's model name (Linux), else the machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that the system has just given out (and taken back)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stats(values: list[float], *, scale: float = 1.0, digits: int = 2) -> dict[str, Any] | None:
    if not values:
        return None
    a = scale * np.asarray(values, dtype=float)
    return {
        "n": len(values),
        "min": round(float(a.min()), digits),
        "median": round(float(np.median(a)), digits),
        "p99": round(float(np.percentile(a, 99)), digits),
        "max": round(float(a.max()), digits),
    }


def fly_live(
    *,
    scenario: str = "pool",
    seed: int = 0,
    sigma_m: float = 0.0,
    max_s: float = 240.0,
    workdir: Path,
    latencies_out: list[float] | None = None,
) -> dict[str, Any]:
    """One live mission against a fresh emulator; the run JSON with the emulator's truth."""
    port = free_udp_port()
    report = workdir / f"truth-{scenario}-{seed}-{sigma_m}.json"
    emu = start_emulator(
        mavlink_url=f"udpout:127.0.0.1:{port}", scenario=scenario, seed=seed, sigma_m=sigma_m, report_path=report
    )
    try:
        sc = load_scenario(scenario, seed=seed)
        config = mission_config(sc)
        result = run_live_mission(
            sc,
            vehicle=f"mavlink:udpin:127.0.0.1:{port}",
            sonar=emu.sonar_address,
            config=config,
            max_s=max_s,
            truth_report=report,
            latencies_out=latencies_out,
        )
    finally:
        final = emu.stop()
    result["emulator"] = {k: final.get(k) for k in ("manual_control", "counts", "collisions", "sim_time_s")}
    return result


def link_loss_trials(*, trials: int = 3, workdir: Path) -> dict[str, Any]:
    """The vehicle lost while engaged, two ways, ``trials`` times each; the delays [s].

    ``killed``: SIGKILL, then a new emulator on the same ports (its system closes the sockets, so
    the sonar's TCP stream ends at once). ``frozen``: SIGSTOP, then SIGCONT: nothing is closed and
    nothing more arrives, as when a tether is cut; only the watchdogs can tell (the sonar's
    timeout, the heartbeat's). Loss: from the signal to autonomy off; back: from the emulator
    ready (or continued) to both links back."""
    import signal

    port = free_udp_port()
    url = f"udpout:127.0.0.1:{port}"
    sc = load_scenario("pool")
    config = mission_config(sc)
    emu: EmulatorProcess = start_emulator(mavlink_url=url, report_path=workdir / "loss.json")
    oculus_port = emu.oculus[1]
    live = open_live_vehicle(f"mavlink:udpin:127.0.0.1:{port}", emu.sonar_address, config)
    out: dict[str, list[float]] = {"killed_loss_s": [], "killed_back_s": [], "frozen_loss_s": [], "frozen_back_s": []}
    dt = 0.01

    def links_back() -> bool:
        s = live.status()
        age = s.link.heartbeat_age_s
        return (
            age is not None
            and age < 1.0
            and s.sonar.connected
            and s.sonar.last_ping_s is not None
            and live.time_s - s.sonar.last_ping_s < 0.5
        )

    try:
        for _ in range(trials):
            for way in ("killed", "frozen"):
                _step_until(live, lambda: not live.engage_blockers() or _arm_and_mode(live), 60.0, dt)
                live.engage()
                t_lost = time.monotonic()
                if way == "killed":
                    emu.kill()
                else:
                    emu.proc.send_signal(signal.SIGSTOP)
                _step_until(live, lambda: not live.engaged, 30.0, dt)
                out[f"{way}_loss_s"].append(time.monotonic() - t_lost)
                if way == "killed":
                    emu = start_emulator(mavlink_url=url, oculus_port=oculus_port, report_path=workdir / "loss.json")
                else:
                    emu.proc.send_signal(signal.SIGCONT)
                t_ready = time.monotonic()
                _step_until(live, links_back, 30.0, dt)
                out[f"{way}_back_s"].append(time.monotonic() - t_ready)
                if live.engaged:
                    raise AssertionError("autonomy came back by itself after a lost vehicle")
    finally:
        live.close()
        with contextlib.suppress(OSError):
            emu.proc.send_signal(signal.SIGCONT)
        emu.stop()
    return out


def _arm_and_mode(live) -> bool:
    """Arm and ask MANUAL while waiting (False: keep waiting)."""
    s = live.status().link
    if s.heartbeat_age_s is not None:
        if not s.armed:
            live.arm(True)
        elif s.mode != "MANUAL":
            live.set_mode("MANUAL")
    return False


def _step_until(live, done, timeout_s: float, dt_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    next_try = 0.0
    while not done():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench live: waited {timeout_s:.0f} s ({'; '.join(live.engage_blockers())})")
        live.step(dt_s)
        if time.monotonic() > next_try:
            next_try = time.monotonic() + 1.0


def bench_live(
    *, seeds: int = 5, sigmas: tuple[float, ...] = (0.0, 0.25), loss_trials: int = 3, max_s: float = 240.0
) -> dict[str, Any]:
    """The live benchmark (see the module docstring); about (2 + 1.2 x missions) minutes."""
    if seeds < 1:
        raise ValueError(f"seeds: must be >= 1, got {seeds}")
    cpu = _cpu_name()
    with tempfile.TemporaryDirectory(prefix="tiltscan-bench-live-") as tmp:
        workdir = Path(tmp)
        missions = []
        latency: list[float] = []
        rates: list[float] = []
        gaps: list[float] = []
        for sigma in sigmas:
            for seed in range(seeds):
                r = fly_live(seed=seed, sigma_m=sigma, max_s=max_s, workdir=workdir, latencies_out=latency)
                sc = load_scenario("pool", seed=seed)
                ref_config = mission_config(sc, sigma_m=sigma).set("raycast.backend", "embree")  # as the emulator
                ref = run_mission(sc, seed=seed, config=ref_config)
                lat = r["ping_to_manual_control_ms"] or {}
                mc = r["emulator"]["manual_control"] or {}
                rates.append(mc.get("rate_hz", 0.0))
                if mc.get("gap_ms"):
                    gaps.append(mc["gap_ms"]["max"])
                missions.append(
                    {
                        "sigma_m": sigma,
                        "seed": seed,
                        "success": r["success"],
                        "collisions": r.get("collisions"),
                        "outcome": r["outcome"],
                        "flown_s": r["flown_s"],
                        "latency_ms": lat,
                        "reference_sim": {
                            "success": ref["success"],
                            "collisions": ref["collisions"],
                            "sim_time_s": ref["sim_time_s"],
                        },
                    }
                )
        loss = link_loss_trials(trials=loss_trials, workdir=workdir)
    by_sigma = {}
    for sigma in sigmas:
        rows = [m for m in missions if m["sigma_m"] == sigma]
        by_sigma[str(sigma)] = {
            "live_success": sum(m["success"] for m in rows),
            "live_collisions": sum(m["collisions"] or 0 for m in rows),
            "reference_sim_success": sum(m["reference_sim"]["success"] for m in rows),
            "runs": len(rows),
        }
    medians = [m["latency_ms"].get("median") for m in missions if m["latency_ms"]]
    budget_ms = 1e3 / mission_config(load_scenario("pool")).mpc.rate_hz
    lat_med = float(np.median(medians)) if medians else math.nan
    loss_stats = _stats(loss["frozen_loss_s"], digits=3)
    back_stats = _stats(loss["frozen_back_s"] + loss["killed_back_s"], digits=3)
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "missions": missions,
        "success": by_sigma,
        "latency_ms": _stats(latency, scale=1e3),
        "latency_ms_median_of_runs": _stats([m for m in medians if m is not None]),
        "latency_reference_ms": budget_ms,
        "latency_ratio": round(budget_ms / lat_med, 2) if medians and lat_med > 0 else None,
        "control_rate_hz": _stats(rates),
        "control_rate_reference_hz": RATE_FLOOR_HZ,
        "control_rate_ratio": round(min(rates) / RATE_FLOOR_HZ, 2) if rates else None,
        "control_gap_max_ms": _stats(gaps),
        "link_loss_s": loss_stats,
        "link_loss_killed_s": _stats(loss["killed_loss_s"], digits=3),
        "reconnect_killed_s": _stats(loss["killed_back_s"], digits=3),
        "reconnect_frozen_s": _stats(loss["frozen_back_s"], digits=3),
        "link_loss_reference_s": LOSS_TARGET_S,
        "link_loss_ratio": round(LOSS_TARGET_S / loss_stats["median"], 2) if loss_stats else None,
        "reconnect_s": back_stats,
        "reconnect_reference_s": RECONNECT_TARGET_S,
        "reconnect_ratio": round(RECONNECT_TARGET_S / back_stats["median"], 2) if back_stats else None,
    }
