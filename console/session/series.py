"""The plot series: thrusts, controls, position against the reference and the tilt, sampled at
``SERIES_RATE_HZ`` of vehicle time over the last ``SERIES_WINDOW_S``."""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

__all__ = ["SERIES_NAMES", "SERIES_RATE_HZ", "SERIES_WINDOW_S", "PlotSeries"]

SERIES_WINDOW_S = 30.0
SERIES_RATE_HZ = 10.0
SERIES_NAMES = (
    "t",
    *(f"thrust{i}" for i in range(6)),
    *(f"u{i}" for i in range(4)),
    "x",
    "y",
    "z",
    "ref_x",
    "ref_y",
    "ref_z",
    "tilt_deg",
)


class PlotSeries:
    """The series of one run (loop thread only; a reset starts new ones)."""

    def __init__(self) -> None:
        self._series: dict[str, collections.deque] = {}
        self._next_t = 0.0

    def due(self, t_s: float) -> bool:
        """True when a sample is due at vehicle time ``t_s``; the next one is then due a period later."""
        if t_s + 1e-9 < self._next_t:
            return False
        self._next_t = t_s + 1.0 / SERIES_RATE_HZ
        return True

    def sample(
        self,
        t_s: float,
        *,
        thrust: Any,
        estimate: np.ndarray | None,
        trajectory: Any,
        hold_m: np.ndarray | None,
        truth: np.ndarray | None,
        tilt_rad: float,
    ) -> None:
        """One sample: ``thrust`` the last ThrustCommand (or None), ``estimate`` and ``truth`` the
        (12,) states (the truth is drawn when known), the reference is the station held, else the
        planned trajectory at ``t_s``, else the estimate."""
        s = self._series
        if not s:
            maxlen = int(SERIES_WINDOW_S * SERIES_RATE_HZ)
            for name in SERIES_NAMES:
                s[name] = collections.deque(maxlen=maxlen)
        if trajectory is not None:
            ref = trajectory.sample(t_s)[0]
        else:
            ref = np.full(3, np.nan) if estimate is None else estimate[0:3]
        if hold_m is not None:
            ref = hold_m
        shown = truth if truth is not None else estimate
        s["t"].append(t_s)
        for i in range(6):
            s[f"thrust{i}"].append(np.nan if thrust is None else float(thrust.thrusts_n[i]))
        for i in range(4):
            s[f"u{i}"].append(np.nan if thrust is None else float(thrust.u[i]))
        for i, k in enumerate("xyz"):
            s[k].append(np.nan if shown is None else float(shown[i]))
            s[f"ref_{k}"].append(float(ref[i]))
        s["tilt_deg"].append(math.degrees(tilt_rad))

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the series, by name (empty before the first sample)."""
        return {k: np.array(v, dtype=float) for k, v in self._series.items()}
