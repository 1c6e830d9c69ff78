"""``tiltscan bench console``: does the session loop keep real time with a big map, browsers and
connection churn, and do clients that leave leave anything behind?

The pool scenario runs at 1x with its map preloaded to ``points`` points (synthetic echoes on the
pool's walls and floor, put through the real map and its filters, and drawn as chunks). A real
browser (Debian's chromium) is client 1; its websocket frames are counted to give the bytes per
second the console sends one client. Phases: one tab alone; more tabs join (``tabs`` in all);
back at one tab while a raw client (:class:`console.wsclient.RawClient`) connects and drops in a
loop (churn). For each phase: loop tick time min / median / p99 / max, ticks over the real-time
budget, realtime factor. Then ``cycles`` connect/drop cycles of raw clients (every third dropped
with a TCP reset), and what the console and viser still hold afterwards (panels, clients,
connections): all of it should be the one tab's.
"""

from __future__ import annotations

import logging
import math
import shutil
import threading
import time

import numpy as np

from console.app import ConsoleApp
from console.browser import free_port, open_chromium, wait_for_text, wait_until
from console.session import Session
from console.session.autonomy_api import perception_map
from sim.scenario import load_scenario

__all__ = ["bench_console"]

logger = logging.getLogger(__name__)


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


def _descendants(pid: int) -> set[int]:
    """The processes started (directly or not) by process ``pid``, from /proc."""
    import os

    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="utf-8") as fh:
                stat = fh.read()
        except OSError:
            continue  # gone
        ppid = int(stat.rpartition(")")[2].split()[1])
        children.setdefault(ppid, []).append(int(entry))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), ()):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _renice_browsers(niceness: int = BROWSER_NICE) -> int:
    """Lower the CPU priority of the chromium processes this benchmark started: in the field the
    browsers run on the pilots' and clients' own machines, not beside the loop; here they share
    its two cores. Returns how many processes were reniced."""
    import os

    count = 0
    for pid in _descendants(os.getpid()):
        try:
            with open(f"/proc/{pid}/comm", encoding="utf-8") as fh:
                name = fh.read().strip()
            if name.startswith("chrom"):
                os.setpriority(os.PRIO_PROCESS, pid, niceness)
                count += 1
        except (OSError, ValueError):
            continue  # gone
    return count


def _pump(page, seconds: float) -> None:
    """Wait while letting Playwright deliver the websocket events (time.sleep would hold them)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        page.wait_for_timeout(200)


def _connect_and_drop(url: str, i: int) -> None:
    """One raw client: connect, announce itself (the console builds its panel), then leave, every
    third one abruptly (a TCP reset, no close frame)."""
    from console.wsclient import RawClient

    client = RawClient(url)
    client.hello()
    client.close(abrupt=i % 3 == 0)


class _Churn:
    """A raw client connecting and dropping in a loop, in a thread, until stopped."""

    def __init__(self, url: str):
        self.url = url
        self.connections = 0
        self.failures = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-churn", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                _connect_and_drop(self.url, self.connections)
                self.connections += 1
            except (OSError, TimeoutError, ValueError) as exc:  # refused or reset: count it, go on
                logger.debug("churn connection failed: %s", exc)
                self.failures += 1
                self._stop.wait(0.05)

    def __enter__(self) -> _Churn:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=30.0)


def _left_behind(app: ConsoleApp) -> dict:
    """What the console and viser still hold per client: panels, viser's clients, connections."""
    ws = app.server._websock_server  # viser's websocket server: its per-connection tables
    return {
        "panels": len(app.panels()),
        "viser_clients": len(app.server.get_clients()),
        "connections": len(ws._live_connections),
        "connection_states": len(ws._client_state_from_id),
    }


def _settle(app: ConsoleApp, clients: int, timeout_s: float = 30.0) -> dict:
    """Wait (up to ``timeout_s``) until viser counts ``clients`` and the disconnect callbacks of
    the others have run; then what is left."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        state = _left_behind(app)
        if state["viser_clients"] == clients and state["panels"] <= clients:
            break
        time.sleep(0.25)
    time.sleep(1.0)  # the thread pool's last callbacks
    return _left_behind(app)


def bench_console(
    *,
    points: int = 200_000,
    alone_s: float = 15.0,
    tabs: int = 5,
    tabs_s: float = 15.0,
    churn_s: float = 15.0,
    cycles: int = 200,
) -> dict:
    """The console loop's ticks with a ``points``-point map: with one browser tab (``alone_s``),
    with ``tabs`` tabs (``tabs_s``, after they have loaded), back at one tab while a raw client
    connects and drops in a loop (``churn_s``); then ``cycles`` connect/drop cycles of raw clients
    (every third dropped abruptly) and what they left behind."""
    for name, value in (("points", points), ("tabs", tabs), ("cycles", cycles)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (1 if name == "tabs" else 0):
            raise ValueError(f"bench console: {name} must be a non-negative integer (tabs >= 1), got {value!r}")
    for name, value in (("alone_s", alone_s), ("tabs_s", tabs_s), ("churn_s", churn_s)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < math.inf:
            raise ValueError(f"bench console: {name} must be a finite number of seconds > 0, got {value!r}")
    if shutil.which("chromium") is None:  # say so before the preload, not after
        raise ValueError("bench console: needs Debian's chromium (apt-get install chromium)")
    session = Session(load_scenario("pool"), speed=0.0)
    preload_s = _preload(session, points)
    app = ConsoleApp(session, host="127.0.0.1", port=free_port(), passcode="bench-passcode")
    received: list[tuple[float, int]] = []
    phases: dict[str, tuple[float, float]] = {}
    churn_counts: dict[str, int] = {}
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
            wait_for_text(page, "EMERGENCY STOP")
            _pump(page, 3.0)  # the backlog (the whole scene, with the preloaded cloud) arrives
            a0 = time.perf_counter()
            _pump(page, alone_s)
            phases["one_tab"] = (a0, time.perf_counter())
            j0 = time.perf_counter()
            others = [browser.new_page(viewport={"width": 1280, "height": 900}) for _ in range(tabs - 1)]
            _renice_browsers()  # the new pages' renderer processes
            for k, o in enumerate(others, start=2):  # one at a time, in front: a page in the background
                # may not render, and its first frame sends the camera message that makes it a client;
                # joined once the console has built its panel (its page may take longer to draw it all)
                o.bring_to_front()
                o.goto(app.url)
                _renice_browsers()
                wait_until(lambda k=k: len(app.panels()) >= k, 300.0, f"tab {k}'s panel")
            page.bring_to_front()
            phases[f"{tabs}_tabs_joining"] = (j0, time.perf_counter())
            _pump(page, 3.0)
            t0 = time.perf_counter()
            _pump(page, tabs_s)
            phases[f"{tabs}_tabs"] = (t0, time.perf_counter())
            for o in others:
                o.close()
            _pump(page, 3.0)
            c0 = time.perf_counter()
            with _Churn(app.url) as churn:
                _pump(page, churn_s)
            phases["churn"] = (c0, time.perf_counter())
            churn_counts = {"connections": churn.connections, "failures": churn.failures}
            left_after_churn = _settle(app, 1)
            y0 = time.perf_counter()
            failures = 0
            for i in range(cycles):
                try:
                    _connect_and_drop(app.url, i)
                except (OSError, TimeoutError, ValueError):
                    failures += 1
            cycles_s = time.perf_counter() - y0
            left_after_cycles = _settle(app, 1)
            page.close()
            left_at_end = _settle(app, 0)
    finally:
        app.close()
    backlog = sum(n for t, n in received if t < phases["one_tab"][0])
    a0, a1 = phases["one_tab"]
    steady = sum(n for t, n in received if a0 <= t <= a1)
    result = {
        "points_in_map": len(session.autonomy.cloud()),
        "points_drawn": session.chunks.drawn_points,
        "preload_s": round(preload_s, 2),
        "budget_ms": round(1e3 * session.dt_s, 1),
        "initial_load_bytes": backlog,
        "initial_load_s": round(phases["one_tab"][0] - t_join1, 2),
        "bytes_per_s_one_tab": round(steady / (a1 - a0)),
        "view_push_ms": {"median": round(float(np.median(app.push_ms)), 2), "max": round(float(np.max(app.push_ms)), 2)}
        if app.push_ms
        else None,
        "browser_niceness": BROWSER_NICE,
        "phases": {},
        "churn": {
            **churn_counts,
            "per_s": round(churn_counts["connections"] / (phases["churn"][1] - phases["churn"][0]), 1),
        },
        "left_after_churn": left_after_churn,
        "cycles": {"count": cycles, "failed": failures, "wall_s": round(cycles_s, 2)},
        "left_after_cycles": left_after_cycles,
        "left_at_end": left_at_end,
        "view_errors": list(app.errors),
    }
    for name, (w0, w1) in phases.items():
        stats = session.tick_stats(since_wall_s=w0, until_wall_s=w1)
        stats["wall_s"] = round(w1 - w0, 2)
        stats["realtime_factor"] = round(stats["ticks"] * session.dt_s / (w1 - w0), 3)
        result["phases"][name] = stats
    return result
