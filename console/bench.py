"""``tiltscan bench console``: does the session loop keep real time with a big map, browsers and
connection churn, how soon does a newcomer see the whole map, and do clients that leave leave
anything behind?

The pool scenario runs at 1x with its map preloaded to ``points`` points (synthetic echoes on the
pool's walls and floor, put through the real map and its filters, and drawn as chunks). A real
browser (Debian's chromium) is client 1; its websocket frames are counted to give the bytes per
second the console sends one client. Phases: the console serving no tab (the loop's own ticks);
``tabs`` raw websocket clients in a child process, which take every frame and draw nothing (the
console's cost of its clients without their rendering on this machine); one tab alone; more
tabs join (``tabs`` in all); back at one tab while a raw client
(:class:`console.wsclient.RawClient`) connects and drops in a loop (churn). For each phase: loop
tick time min / median / p99 / max, ticks over the real-time budget, realtime factor, and
(steady phases) the CPU seconds per second of the loop thread, the publisher, the rest of the
console and the browsers, which the machine's other load does not change. With ``reference``,
the tabs phase is measured again with the cloud at
full detail everywhere (the view before its level of detail), in the same run. Then
``newcomers`` new tabs, one at a time, each timed from ``page.goto`` to the page showing the
complete cloud (the Legend's cloud line, :func:`console.ui.legend.cloud_html`, at the scene's
serial of the moment of the goto or later, with nothing left to draw), with the websocket bytes
of the scene's replay to that tab; at the level of detail and (``reference``) at full detail,
alternately, then (``reference``) on a second console with an empty map: the page's own start;
the same number of newcomers is timed first, before any other tab is open (``lod_alone``: no
other page drawing on this machine, as when the pilots' browsers are on their own machines).
Then ``cycles`` connect/drop cycles of raw clients (every third dropped with a TCP reset), and
what the console and viser still hold afterwards (panels, clients, connections): all of it
should be the one tab's. The references are in the result beside each figure: the loop's
budget (one control period, 50 ms), the 2 s target of a first complete view.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import shutil
import threading
import time

import numpy as np

from console.app import ConsoleApp
from console.browser import free_port, open_chromium, wait_for_text, wait_until
from console.lod import LodSettings
from console.session import Session
from console.session.autonomy_api import perception_map
from sim.scenario import load_scenario

__all__ = ["CLOUD_STATE_JS", "FIRST_VIEW_TARGET_S", "bench_console", "first_complete_view", "preload_map"]

logger = logging.getLogger(__name__)

FIRST_VIEW_TARGET_S = 2.0
"""A newcomer's first complete view: at most this long from the page's load [s]."""

CLOUD_STATE_JS = """() => {
  const e = document.querySelector('[data-cloud-serial]');
  return e ? [Number(e.getAttribute('data-cloud-serial')), e.getAttribute('data-cloud-complete')] : null;
}"""
"""For ``page.evaluate``: ``[serial, "1" or "0"]`` of the cloud line the page shows (None before it)."""


def preload_map(session: Session, points: int, seed: int = 0) -> float:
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


def _browser_processes() -> dict[int, str]:
    """``{pid: "chromium" | "driver"}``: this process's chromium descendants and Playwright's
    driver (the node process between this process and chromium, which carries every page event
    and websocket frame the benchmark listens to: harness, not console)."""
    import os

    found: dict[int, str] = {}
    for pid in _descendants(os.getpid()):
        try:
            with open(f"/proc/{pid}/comm", encoding="utf-8") as fh:
                comm = fh.read()
        except OSError:
            continue  # gone
        if comm.startswith("chrom"):
            found[pid] = "chromium"
        elif comm.startswith("node"):
            found[pid] = "driver"
    return found


def _browser_threads() -> list[int]:
    """The thread ids (/proc/PID/task) of :func:`_browser_processes`."""
    import os

    tids: list[int] = []
    for pid in _browser_processes():
        try:
            tids.extend(int(t) for t in os.listdir(f"/proc/{pid}/task"))
        except (OSError, ValueError):
            continue  # gone
    return tids


def _own_autogroup() -> str | None:
    """This process's scheduling autogroup (``/autogroup-N``), or None without autogroups."""
    try:
        with open("/proc/self/autogroup", encoding="utf-8") as fh:
            return fh.read().split()[0]
    except (OSError, IndexError):
        return None


def _renice_browsers(niceness: int = BROWSER_NICE) -> int:
    """Lower the CPU priority of every thread of the chromium processes this benchmark started (and
    of Playwright's driver, :func:`_browser_processes`): in
    the field the browsers run on the pilots' and clients' own machines, not beside the loop; here
    they share its two cores. On Linux a nice value belongs to a thread (``setpriority`` on a pid
    changes its main thread only), and chromium run as root raises its own display and compositor
    threads (nice -8, above the loop's 0), so each thread is set. A thread starts with its
    creator's value, so threads made afterwards by a reniced one are reniced too; the phases
    renice again as they go (:func:`_pump`) for the rest.

    A thread's nice value only weighs against threads of its own scheduling autogroup (one per
    session, ``sched_autogroup_enabled``), and Playwright starts chromium in a session of its own:
    its group competes with the console's as an equal whatever its threads' values. So the
    browsers' autogroup is set to ``niceness`` too (``/proc/PID/autogroup``; never this process's
    own group). Returns how many threads and groups were changed."""
    import os

    changed = 0
    for tid in _browser_threads():
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) != niceness:
                os.setpriority(os.PRIO_PROCESS, tid, niceness)
                changed += 1
        except OSError:
            continue  # gone
    own = _own_autogroup()
    for pid, (group, nice) in _browser_autogroups().items():
        if group == own or nice == niceness:
            continue
        try:
            with open(f"/proc/{pid}/autogroup", "w", encoding="utf-8") as fh:
                fh.write(str(niceness))
            changed += 1
        except OSError:
            continue  # gone, or autogroups off
    return changed


def _browser_autogroups() -> dict[int, tuple[str, int]]:
    """``{pid: (autogroup, its nice value)}`` of this process's chromium descendants (empty
    without autogroups)."""
    found: dict[int, tuple[str, int]] = {}
    for pid, kind in _browser_processes().items():
        if kind != "chromium":
            continue
        try:
            with open(f"/proc/{pid}/autogroup", encoding="utf-8") as fh:
                group, _, nice = fh.read().split()
            found[pid] = (group, int(nice))
        except (OSError, ValueError):
            continue  # gone, or no autogroups
    return found


def browser_autogroups_by_nice() -> dict[str, int]:
    """Each scheduling autogroup of this process's chromium processes with its nice value
    (``{"/autogroup-N": nice}``; empty without autogroups)."""
    return dict(sorted(set(_browser_autogroups().values())))


def browser_threads_by_nice() -> dict[int, int]:
    """How many threads of this process's chromium descendants and Playwright's driver run at
    each nice value."""
    import os

    counts: dict[int, int] = {}
    for tid in _browser_threads():
        try:
            nice = os.getpriority(os.PRIO_PROCESS, tid)
        except OSError:
            continue  # gone
        counts[nice] = counts.get(nice, 0) + 1
    return dict(sorted(counts.items()))


def _pump(page, seconds: float) -> None:
    """Wait while letting Playwright deliver the websocket events (time.sleep would hold them);
    the browsers' threads are reniced once a second (:func:`_renice_browsers`)."""
    end = time.perf_counter() + seconds
    last = -math.inf
    while (now := time.perf_counter()) < end:
        if now - last >= 1.0:
            _renice_browsers()
            last = now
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


class _RawClients:
    """``count`` raw viser clients (:class:`console.wsclient.RawClient`: frames taken and dropped,
    each counted as a client once it has sent its camera message) held open by a child process
    for the duration of the block: clients whose decoding and drawing cost this process nothing,
    as browsers on other machines."""

    def __init__(self, url: str, count: int):
        self._code = (
            "import sys\n"
            "from console.wsclient import RawClient\n"
            f"clients = [RawClient({url!r}) for _ in range({int(count)})]\n"
            "for c in clients:\n    c.hello()\n"
            "sys.stdin.read()\n"  # until the parent closes the pipe
        )
        self._proc = None

    def __enter__(self) -> _RawClients:
        import subprocess
        import sys

        self._proc = subprocess.Popen([sys.executable, "-c", self._code], stdin=subprocess.PIPE)
        return self

    def __exit__(self, *exc) -> None:
        assert self._proc is not None
        self._proc.stdin.close()
        try:
            self._proc.wait(timeout=30.0)
        except Exception:
            self._proc.kill()
            self._proc.wait()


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


def _cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) used so far by the session's loop thread, the publisher
    thread, the rest of this process (viser's event loop and thread pool, Playwright's client),
    the chromium processes this benchmark started and Playwright's driver (node): where the
    machine's time goes, whatever else runs on it (from /proc)."""
    import os

    tick = os.sysconf("SC_CLK_TCK")

    def cpu(path: str) -> float:
        try:
            with open(path, encoding="utf-8") as fh:
                fields = fh.read().rpartition(")")[2].split()
        except OSError:
            return 0.0  # gone
        return (int(fields[11]) + int(fields[12])) / tick

    threads = {t.name: t.native_id for t in threading.enumerate()}
    loop = cpu(f"/proc/self/task/{threads['tiltscan-session']}/stat") if "tiltscan-session" in threads else 0.0
    views = cpu(f"/proc/self/task/{threads['tiltscan-views']}/stat") if "tiltscan-views" in threads else 0.0
    total = sum(os.times()[:2])
    by_kind = {"chromium": 0.0, "driver": 0.0}
    for pid, kind in _browser_processes().items():
        by_kind[kind] += cpu(f"/proc/{pid}/stat")
    return {
        "loop": loop,
        "views": views,
        "rest_of_console": total - loop - views,
        "browsers": by_kind["chromium"],
        "browser_driver": by_kind["driver"],
    }


def _spread(values) -> dict:
    a = np.asarray(values, dtype=float)
    return {"min": round(float(a.min()), 3), "median": round(float(np.median(a)), 3), "max": round(float(a.max()), 3)}


def _set_lod(app: ConsoleApp, lod: LodSettings, timeout_s: float = 300.0) -> None:
    """Put ``lod`` in force and wait until the publisher has drawn the whole cloud with it."""
    app.scene.set_lod(lod)
    wait_until(
        lambda: app.scene.lod.settings == lod and app.scene._lod_wanted is None and app.scene.cloud_complete,
        timeout_s,
        "the cloud drawn at the new level of detail",
    )


def first_complete_view(browser, app: ConsoleApp, *, timeout_s: float = 300.0) -> dict:
    """Open the console in a new tab of ``browser`` and time it from ``page.goto`` until the page
    shows the cloud complete as drawn then or later (its Legend's cloud line: serial and
    ``data-cloud-complete``): ``s``; ``loaded_s``: until the page's load event. Polls the page
    every 50 ms (Playwright's own waits follow animation frames, rare on a software-rendered
    page). ``backlog_bytes``: the websocket bytes of viser's replay of the scene and the panels
    to this newcomer (up to its end-of-replay message), which is what its first complete view
    needs (Playwright hands the frames over late, so they are counted after the wait, not timed)."""
    from console.wsclient import decode_frame

    page = browser.new_page(viewport={"width": 1280, "height": 900})
    frames: list[bytes | str] = []

    def on_ws(ws):
        ws.on("framereceived", frames.append)

    page.on("websocket", on_ws)
    try:
        page.bring_to_front()
        serial0 = app.scene.cloud_serial
        t0 = time.perf_counter()
        page.goto(app.url)
        loaded_s = time.perf_counter() - t0
        _renice_browsers()
        while True:
            state = page.evaluate(CLOUD_STATE_JS)
            if state is not None and state[0] >= serial0 and state[1] == "1":
                break
            if time.perf_counter() - t0 > timeout_s:
                raise AssertionError(f"timed out after {timeout_s} s waiting for the complete cloud in a new tab")
            page.wait_for_timeout(50)
        elapsed_s = time.perf_counter() - t0
        result = {"s": elapsed_s, "loaded_s": loaded_s, "points_drawn": app.scene.points_drawn}
        result["points_mapped"] = app.scene.points_mapped
        end = time.perf_counter() + 30.0
        backlog = None
        while backlog is None and time.perf_counter() < end:
            page.wait_for_timeout(250)  # the frames Playwright has not handed over yet
            total = 0
            for payload in list(frames):
                total += len(payload)
                if isinstance(payload, bytes) and any(
                    m.get("type") == "ReplayDoneMessage" for m in decode_frame(payload)
                ):
                    backlog = total
                    break
        result["backlog_bytes"] = backlog
        return result
    finally:
        page.close()


def _per_second(received: list[tuple[float, int]], t0: float, t1: float) -> list[int]:
    """Bytes received in each whole second of [t0, t1]."""
    edges = np.arange(t0, t1 + 1e-9, 1.0)
    if len(edges) < 2:
        return [sum(n for t, n in received if t0 <= t <= t1)]
    times = np.array([t for t, _ in received])
    sizes = np.array([n for _, n in received])
    counts, _ = np.histogram(times, bins=edges, weights=sizes) if len(times) else (np.zeros(len(edges) - 1), None)
    return [int(c) for c in counts]


def bench_console(
    *,
    points: int = 200_000,
    alone_s: float = 15.0,
    tabs: int = 3,
    tabs_s: float = 15.0,
    churn_s: float = 15.0,
    cycles: int = 200,
    newcomers: int = 3,
    lod: LodSettings | None = None,
    reference: bool = True,
) -> dict:
    """The console loop's ticks with a ``points``-point map: with one browser tab (``alone_s``),
    with ``tabs`` tabs (``tabs_s``, after they have loaded; with ``reference``, again at full
    detail), ``newcomers`` first complete views of a new tab (at ``lod``, the console's default
    when None, and with ``reference`` at full detail), back at one tab while a raw client
    connects and drops in a loop (``churn_s``); then ``cycles`` connect/drop cycles of raw clients
    (every third dropped abruptly) and what they left behind."""
    for name, value in (("points", points), ("tabs", tabs), ("cycles", cycles), ("newcomers", newcomers)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (1 if name == "tabs" else 0):
            raise ValueError(f"bench console: {name} must be a non-negative integer (tabs >= 1), got {value!r}")
    if lod is not None and not isinstance(lod, LodSettings):
        raise ValueError(f"bench console: lod must be a console.lod.LodSettings, got {type(lod).__name__}")
    if not isinstance(reference, bool):
        raise ValueError(f"bench console: reference must be true or false, got {reference!r}")
    for name, value in (("alone_s", alone_s), ("tabs_s", tabs_s), ("churn_s", churn_s)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < math.inf:
            raise ValueError(f"bench console: {name} must be a finite number of seconds > 0, got {value!r}")
    if shutil.which("chromium") is None:  # say so before the preload, not after
        raise ValueError("bench console: needs Debian's chromium (apt-get install chromium)")
    session = Session(load_scenario("pool"), speed=0.0)
    preload_s = preload_map(session, points)
    app = ConsoleApp(session, host="127.0.0.1", port=free_port(), passcode="bench-passcode", lod=lod)
    lod_in_force = app.scene.lod_settings
    full_detail = dataclasses.replace(lod_in_force, full_radius_m=math.inf)
    received: list[tuple[float, int]] = []
    phases: dict[str, tuple[float, float]] = {}
    churn_counts: dict[str, int] = {}
    first_views: dict[str, list[dict]] = {"lod_alone": [], "lod": [], "full_detail": [], "empty_map": []}
    cpu: dict[str, tuple[dict, dict]] = {}
    try:
        app.start()
        session.commands.set_speed(1.0, role="pilot")
        # the preloaded map's first drawing (binned and sent within each publish's budget) is
        # not the steady loop: the phases start once it is drawn
        wait_until(lambda: app.scene.cloud_complete and app.scene.points_drawn > 0, 300.0, "the preloaded map drawn")
        time.sleep(2.0)
        n0, c = time.perf_counter(), _cpu_s()
        time.sleep(alone_s)  # the console serving no one: the loop's own ticks, as a reference
        phases["no_tab"] = (n0, time.perf_counter())
        cpu["no_tab"] = (c, _cpu_s())
        # The same number of clients without their rendering: raw websocket clients in another
        # process, which take every frame and draw nothing (browsers on other machines, as at sea)
        with _RawClients(app.url, tabs):
            wait_until(lambda: len(app.panels()) >= tabs, 120.0, f"{tabs} raw clients' panels")
            time.sleep(3.0)  # their backlogs
            r0, c = time.perf_counter(), _cpu_s()
            time.sleep(tabs_s)
            phases[f"{tabs}_raw_clients"] = (r0, time.perf_counter())
            cpu[f"{tabs}_raw_clients"] = (c, _cpu_s())
        _settle(app, 0)
        with open_chromium() as browser:
            for _ in range(newcomers):  # a newcomer with no other tab drawing on this machine
                first_views["lod_alone"].append(first_complete_view(browser, app))
                time.sleep(1.0)
            page = browser.new_page(viewport={"width": 1280, "height": 900})

            def on_ws(ws):
                ws.on("framereceived", lambda payload: received.append((time.perf_counter(), len(payload))))

            page.on("websocket", on_ws)
            _renice_browsers()
            t_join1 = time.perf_counter()
            page.goto(app.url)
            wait_for_text(page, "EMERGENCY STOP")
            _pump(page, 3.0)  # the backlog (the whole scene, with the preloaded cloud) arrives
            a0, c = time.perf_counter(), _cpu_s()
            _pump(page, alone_s)
            phases["one_tab"] = (a0, time.perf_counter())
            cpu["one_tab"] = (c, _cpu_s())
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
            t0, c = time.perf_counter(), _cpu_s()
            _pump(page, tabs_s)
            phases[f"{tabs}_tabs"] = (t0, time.perf_counter())
            cpu[f"{tabs}_tabs"] = (c, _cpu_s())
            threads_nice = browser_threads_by_nice()
            groups_nice = browser_autogroups_by_nice()
            if reference:  # the same tabs with the cloud at full detail everywhere
                _set_lod(app, full_detail)
                _pump(page, 3.0)
                t0, c = time.perf_counter(), _cpu_s()
                _pump(page, tabs_s)
                phases[f"{tabs}_tabs_full_detail"] = (t0, time.perf_counter())
                cpu[f"{tabs}_tabs_full_detail"] = (c, _cpu_s())
                _set_lod(app, lod_in_force)
            for o in others:
                o.close()
            _pump(page, 3.0)
            for _ in range(newcomers):  # alternately, so the machine's load weighs on both alike
                for mode, settings in (("lod", lod_in_force), ("full_detail", full_detail)):
                    if mode == "full_detail" and not reference:
                        continue
                    _set_lod(app, settings)
                    _pump(page, 2.0)
                    first_views[mode].append(first_complete_view(browser, app))
                    _pump(page, 1.0)
            _set_lod(app, lod_in_force)
            if reference and newcomers:  # the page's own start, without a map, on an empty console
                empty = ConsoleApp(Session(load_scenario("pool"), speed=0.0), host="127.0.0.1", port=free_port())
                try:
                    empty.start()
                    for _ in range(newcomers):
                        first_views["empty_map"].append(first_complete_view(browser, empty))
                finally:
                    empty.close()
            _pump(page, 2.0)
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
        "bytes_per_s_one_tab_each_s": _spread(_per_second(received, a0, a1)),
        "lod": {
            "full_radius_m": lod_in_force.full_radius_m,
            "voxel_m": lod_in_force.voxel_m,
            "tile_m": lod_in_force.tile_m,
            "max_points_per_publish": lod_in_force.max_points_per_publish,
        },
        "view_push_ms": {"median": round(float(np.median(app.push_ms)), 2), "max": round(float(np.max(app.push_ms)), 2)}
        if app.push_ms
        else None,
        "view_ms": {
            name: {"median": round(float(np.median(ms)), 2), "max": round(float(np.max(ms)), 2)}
            for name, ms in sorted(app.view_ms.items())
            if ms
        },
        "browser_niceness": BROWSER_NICE,
        "browser_threads_by_nice": {str(k): v for k, v in threads_nice.items()},
        "browser_autogroups_by_nice": groups_nice,
        "console_autogroup": _own_autogroup(),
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
        if name in cpu:  # CPU seconds per wall second, by who used them
            c0, c1 = cpu[name]
            stats["cpu_per_s"] = {k: round((c1[k] - c0[k]) / (w1 - w0), 3) for k in c0}
        result["phases"][name] = stats
    views = {}
    for mode, runs in first_views.items():
        if runs:
            views[mode] = {
                "s": _spread([r["s"] for r in runs]),
                **{
                    k: _spread([r[k] for r in runs])
                    for k in ("loaded_s", "backlog_bytes")
                    if all(r[k] is not None for r in runs)
                },
                "points_drawn": _spread([r["points_drawn"] for r in runs]),
                "points_mapped": _spread([r["points_mapped"] for r in runs]),
            }
    if views:
        views["target_s"] = FIRST_VIEW_TARGET_S
        if "full_detail" in views and "lod" in views:
            ratios = {"s": round(views["full_detail"]["s"]["median"] / views["lod"]["s"]["median"], 2)}
            if "backlog_bytes" in views["full_detail"] and "backlog_bytes" in views["lod"]:
                ratios["backlog_bytes"] = round(
                    views["full_detail"]["backlog_bytes"]["median"] / views["lod"]["backlog_bytes"]["median"], 2
                )
            views["full_detail_over_lod"] = ratios
    result["first_complete_view"] = views
    tabs_phase = result["phases"].get(f"{tabs}_tabs", {})
    row = {
        "lod_p99_ms": tabs_phase.get("p99_ms"),
        "budget_ms": result["budget_ms"],
        "no_tab_p99_ms": result["phases"].get("no_tab", {}).get("p99_ms"),
    }
    raw = result["phases"].get(f"{tabs}_raw_clients")
    if raw is not None:
        row["raw_clients_p99_ms"] = raw["p99_ms"]
    full = result["phases"].get(f"{tabs}_tabs_full_detail")
    if full is not None and full.get("p99_ms") and tabs_phase.get("p99_ms"):
        row["full_detail_p99_ms"] = full["p99_ms"]
        row["full_detail_over_lod"] = round(full["p99_ms"] / tabs_phase["p99_ms"], 2)
    result[f"tick_p99_{tabs}_tabs"] = row
    return result
