"""The speed table, the pacing of the session's loop (real time times a speed factor) and the
measure of its ticks.

Kept free of the project's heavy imports (and of numpy), so that the command line can offer the
speeds (``tiltscan console --speed``) without loading the Autonomy.
"""

from __future__ import annotations

import collections
import math
import threading

__all__ = ["DEFAULT_SPEED", "SPEEDS", "Pacer", "TickTimes", "check_speed", "speed_of_choice"]

# Speed choices shown in the console and offered by the command line: 0 = paused, inf = as fast
# as the machine allows.
SPEEDS: dict[str, float] = {"pause": 0.0, "1x": 1.0, "2x": 2.0, "5x": 5.0, "max": math.inf}
DEFAULT_SPEED = "1x"

_FAR_BEHIND_S = 0.5  # wall time behind the pace after which the loop starts pacing from now


def check_speed(speed: object) -> float:
    """``speed`` as a float, or ValueError: a real-time factor >= 0 (0 = paused, inf = as fast as
    possible)."""
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or math.isnan(speed) or speed < 0.0:
        raise ValueError(f"speed: must be a number >= 0 (0 = paused, inf = as fast as possible), got {speed!r}")
    return float(speed)


def speed_of_choice(name: object) -> float:
    """The real-time factor of a speed choice's name (a key of :data:`SPEEDS`), or ValueError."""
    if not isinstance(name, str) or name not in SPEEDS:
        raise ValueError(f"speed: must be one of {list(SPEEDS)}, got {name!r}")
    return SPEEDS[name]


class Pacer:
    """Where the loop should be in wall time for the vehicle time it has reached: it counts from
    an anchor (wall time, vehicle time) taken at the first tick after :meth:`restart`."""

    def __init__(self) -> None:
        self._anchor: tuple[float, float] | None = None

    def restart(self) -> None:
        """Pace from the next tick on (after a speed change, a pause, a reset or a seek)."""
        self._anchor = None

    @property
    def restarted(self) -> bool:
        """True until the next :meth:`deadline` takes a new anchor."""
        return self._anchor is None

    def deadline(self, now_wall_s: float, t_s: float, speed: float) -> float | None:
        """The wall time [s, ``time.perf_counter``] at which vehicle time ``t_s`` is due at
        ``speed`` (finite, > 0); None when the loop is far behind it (a slow tick, a stall): it
        then paces from now rather than racing to catch up."""
        if self._anchor is None:
            self._anchor = (now_wall_s, t_s)
        wall0, sim0 = self._anchor
        target = wall0 + (t_s - sim0) / speed
        if target < now_wall_s - _FAR_BEHIND_S:
            self._anchor = (now_wall_s, t_s)
            return None
        return target


class TickTimes:
    """How long the loop's ticks take [ms] and when they ended (wall time, ``time.perf_counter``),
    and the realtime factor of the last 50 ticks.

    The loop thread adds; any thread may ask for :meth:`stats` or :meth:`copy` while it does
    (the command line reads them on Ctrl-C, the benchmark between phases): both read a copy taken
    under a lock, since iterating a deque that another thread appends to raises RuntimeError."""

    def __init__(self, maxlen: int = 100_000, *, detail_maxlen: int = 4_000):
        self._lock = threading.Lock()
        self.ms: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.wall_s: collections.deque[float] = collections.deque(maxlen=maxlen)
        # (end wall time, ms, thread CPU ms, stages [ms]) of the last ``detail_maxlen`` ticks
        self._detail: collections.deque[tuple[float, float, float | None, dict[str, float]]] = collections.deque(
            maxlen=detail_maxlen
        )
        self._window: collections.deque[tuple[float, float]] = collections.deque(maxlen=50)  # (wall, vehicle time)

    def restart_window(self) -> None:
        """A new run: the realtime factor counts from its first tick."""
        self._window.clear()

    def add(
        self,
        wall0_s: float,
        wall_s: float,
        t_s: float,
        *,
        cpu_ms: float | None = None,
        stages_ms: dict[str, float] | None = None,
    ) -> None:
        """A tick that began at ``wall0_s``, ended at ``wall_s`` and reached vehicle time ``t_s``;
        ``cpu_ms`` the loop thread's CPU time in it (below the wall time: it waited, for a core
        or for the interpreter) and ``stages_ms`` where its time went (the Autonomy's stages)."""
        ms = 1e3 * (wall_s - wall0_s)
        with self._lock:
            self.ms.append(ms)
            self.wall_s.append(wall_s)
            self._detail.append((wall_s, ms, cpu_ms, stages_ms or {}))
        self._window.append((wall_s, t_s))

    def copy(self) -> tuple[list[float], list[float]]:
        """The tick times [ms] and their end times [s], a consistent copy (any thread)."""
        with self._lock:
            return list(self.ms), list(self.wall_s)

    @property
    def last_ms(self) -> float:
        return self.ms[-1] if self.ms else 0.0

    def realtime_factor(self) -> float:
        w = self._window
        if len(w) < 2 or w[-1][0] <= w[0][0]:
            return 0.0
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])

    def stats(self, *, budget_ms: float, since_wall_s: float = -math.inf, until_wall_s: float = math.inf) -> dict:
        """min / median / max / p99 [ms] of the ticks that ended in the wall-time window, and how
        many took longer than ``budget_ms``."""
        import numpy as np  # here: the command line imports this module for the speed table

        all_ms, all_wall_s = self.copy()
        ms = np.array([m for m, w in zip(all_ms, all_wall_s, strict=True) if since_wall_s <= w <= until_wall_s])
        if ms.size == 0:
            return {"ticks": 0}
        return {
            "ticks": int(ms.size),
            "min_ms": round(float(ms.min()), 3),
            "median_ms": round(float(np.median(ms)), 3),
            "max_ms": round(float(ms.max()), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3),
            "budget_ms": round(budget_ms, 3),
            "over_budget": int((ms > budget_ms).sum()),
            "slowest": self._slowest(since_wall_s, until_wall_s),
        }

    def _slowest(self, since_wall_s: float, until_wall_s: float, count: int = 5) -> list[dict]:
        """The ``count`` slowest ticks of the window among the last ones kept in detail: each
        one's ``ms``, ``cpu_ms`` (the loop thread's CPU time) and ``stages_ms`` (those of at
        least 1 ms)."""
        with self._lock:
            detail = [d for d in self._detail if since_wall_s <= d[0] <= until_wall_s]
        detail.sort(key=lambda d: d[1], reverse=True)
        return [
            {
                "ms": round(ms, 1),
                "cpu_ms": None if cpu is None else round(cpu, 1),
                "stages_ms": {k: round(v, 1) for k, v in sorted(stages.items(), key=lambda kv: -kv[1]) if v >= 1.0},
            }
            for _, ms, cpu, stages in detail[:count]
        ]
