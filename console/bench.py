"""``tiltscan bench console``: does the session loop keep real time with a big map and browsers?

The pool scenario runs at 1x with its map preloaded to ``points`` points (synthetic echoes on the
pool's walls and floor, put through the real map and its filters, and drawn as chunks). A real
browser (Debian's chromium) is client 1; its websocket frames are counted to give the bytes per
second the console sends one client. Phases: client 1 alone; clients 2 and 3 join; they leave.
For each phase: loop tick time min / median / max, ticks over the real-time budget, realtime factor.
"""

from __future__ import annotations

import shutil
import time

import numpy as np

from console.app import ConsoleApp
from console.browser import free_port, open_chromium
from console.session import Session
from console.session.autonomy_api import perception_map
from sim.scenario import load_scenario

__all__ = ["bench_console"]


def _preload(session: Session, points: int, seed: int = 0) -> float:
    """Add ``points`` echoes on the walls and the floor through the map; returns seconds taken."""
    sc = session.scenario
    sx, sy, _ = sc.world_size_m
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    batch = 20_000
    for _ in range(4 * points // batch + 1):  # the voxel cap and the filters drop some: add until the map holds enough
        if len(perception_map(session.autonomy).cloud()) >= points:
            break
        n = batch
        u = rng.uniform(-0.5, 0.5, (n, 2))
        side = rng.integers(0, 5, n)
        p = np.empty((n, 3))
        p[:, 2] = -sc.floor_depth_m * (0.5 + u[:, 1])
        for k, (ax, sign) in enumerate(((0, 1), (0, -1), (1, 1), (1, -1))):
            m = side == k
            p[m, ax] = sign * (sx if ax == 0 else sy) / 2
            p[m, 1 - ax] = u[m, 0] * (sy if ax == 0 else sx)
        m = side == 4
        p[m, 0], p[m, 1], p[m, 2] = u[m, 0] * sx, u[m, 1] * sy, -sc.floor_depth_m
        p += rng.normal(0.0, 0.03, p.shape)
        delta = perception_map(session.autonomy).add(p.astype(np.float32), t_s=0.0, intensity=np.full(n, 200, np.uint8))
        session.chunks.add(delta, t_s=0.0)
    session.chunks.rebuild(session.autonomy.cloud())
    session.autonomy.planner.reset_map(session.autonomy.cloud())
    return time.perf_counter() - t0


BROWSER_NICE = 10


def _renice_browsers(niceness: int = BROWSER_NICE) -> int:
    """Lower the CPU priority of every chromium process: in the field the browsers run on the
    pilots' and clients' own machines, not beside the loop; here they share its two cores.
    Returns how many processes were reniced."""
    import os

    count = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/comm", encoding="utf-8") as fh:
                name = fh.read().strip()
            if name.startswith("chrom"):
                os.setpriority(os.PRIO_PROCESS, int(entry), niceness)
                count += 1
        except (OSError, ValueError):
            continue  # gone, or not ours
    return count


def _pump(page, seconds: float) -> None:
    """Wait while letting Playwright deliver the websocket events (time.sleep would hold them)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        page.wait_for_timeout(200)


def bench_console(*, points: int = 200_000, alone_s: float = 15.0, joined_s: float = 10.0, left_s: float = 8.0) -> dict:
    if shutil.which("chromium") is None:  # say so before the preload, not after
        raise ValueError("bench console: needs Debian's chromium (apt-get install chromium)")
    session = Session(load_scenario("pool"), speed=0.0)
    preload_s = _preload(session, points)
    app = ConsoleApp(session, host="127.0.0.1", port=free_port(), passcode="bench-passcode")
    received: list[tuple[float, int]] = []
    phases: dict[str, tuple[float, float]] = {}
    try:
        app.start()
        session.commands.set_speed(1.0, role="pilot")
        with open_chromium() as browser:
            page = browser.new_page(viewport={"width": 1280, "height": 900})

            def on_ws(ws):
                ws.on("framereceived", lambda payload: received.append((time.perf_counter(), len(payload))))

            page.on("websocket", on_ws)
            _renice_browsers()
            t_join1 = time.perf_counter()
            page.goto(app.url)
            page.wait_for_selector("text=EMERGENCY STOP", timeout=60_000)
            _pump(page, 3.0)  # the backlog (the whole scene, with the preloaded cloud) arrives
            a0 = time.perf_counter()
            _pump(page, alone_s)
            phases["one_client"] = (a0, time.perf_counter())
            j0 = time.perf_counter()
            others = [browser.new_page(viewport={"width": 1280, "height": 900}) for _ in range(2)]
            _renice_browsers()  # the new pages' renderer processes
            for o in others:
                o.goto(app.url)
            _renice_browsers()
            for o in others:
                o.wait_for_selector("text=EMERGENCY STOP", timeout=60_000)
            _pump(page, joined_s)
            phases["three_clients_joining"] = (j0, time.perf_counter())
            l0 = time.perf_counter()
            for o in others:
                o.close()
            _pump(page, left_s)
            phases["after_two_left"] = (l0, time.perf_counter())
    finally:
        app.close()
    backlog = sum(n for t, n in received if t < phases["one_client"][0])
    a0, a1 = phases["one_client"]
    steady = sum(n for t, n in received if a0 <= t <= a1)
    result = {
        "points_in_map": len(session.autonomy.cloud()),
        "points_drawn": session.chunks.drawn_points,
        "preload_s": round(preload_s, 2),
        "budget_ms": round(1e3 * session.dt_s, 1),
        "initial_load_bytes": backlog,
        "initial_load_s": round(phases["one_client"][0] - t_join1, 2),
        "bytes_per_s_one_client": round(steady / (a1 - a0)),
        "bytes_per_s_one_client_all_phases": round(
            sum(n for t, n in received if t >= a0) / max(1e-9, received[-1][0] - a0)
        )
        if received
        else 0,
        "view_push_ms": {"median": round(float(np.median(app.push_ms)), 2), "max": round(float(np.max(app.push_ms)), 2)}
        if app.push_ms
        else None,
        "browser_niceness": BROWSER_NICE,
        "phases": {},
    }
    for name, (w0, w1) in phases.items():
        stats = session.tick_stats(since_wall_s=w0, until_wall_s=w1)
        stats["wall_s"] = round(w1 - w0, 2)
        stats["realtime_factor"] = round(stats["ticks"] * session.dt_s / (w1 - w0), 3)
        result["phases"][name] = stats
    return result
