"""Replay control for the console's session: what the pilot may change on a recording (their
overrides stay in force over the recorded changes of the same fields), and where a seek stands.

A :class:`ReplayControl` answers what to do; the loop does it: it asks whether a seek must start
the recording again (:meth:`ReplayControl.seek_goes_back`), ticks toward the target, and tells the
control when the target is reached (:meth:`ReplayControl.seek_done`).
"""

from __future__ import annotations

import math
from typing import Any, cast

from core.config import Config
from core.io.snapshot import StartSnapshot
from core.types import ConfigChange, Mission

__all__ = ["REPLAY_FIXED", "SEEK_SLICE_S", "ReplayControl", "changed_fields", "replay_fixed"]

# Config fields a replay cannot change: they act on the simulated vehicle or the head's motion,
# which a recording fixed ("section" for a whole section, "section.field" for one field).
REPLAY_FIXED = (
    "odometry",
    "sim",
    "raycast",
    "sonar",
    "pantilt.mode",
    "pantilt.sweep_min_deg",
    "pantilt.sweep_max_deg",
    "pantilt.rate_deg_s",
    "pantilt.hold_deg",
    "pantilt.max_rate_deg_s",
    "pantilt.mech_min_deg",
    "pantilt.mech_max_deg",
    "pantilt.report_rate_hz",
)
SEEK_SLICE_S = 0.05  # wall time a seek runs between taking commands and publishing


def changed_fields(old: Config, new: Config) -> list[str]:
    """The ``"section.field"`` paths whose values differ."""
    a, b = old.to_dict(), new.to_dict()
    return [f"{section}.{key}" for section in b for key in b[section] if a[section][key] != b[section][key]]


def replay_fixed(path: str) -> bool:
    """``path`` (``"section.field"``) is fixed by the recording in a replay."""
    return path in REPLAY_FIXED or path.partition(".")[0] in REPLAY_FIXED


class ReplayControl:
    """One recording played by the session (``info``: a :class:`console.replay.ReplayInfo`): the
    pilot's overrides and the seek in progress. :meth:`overrides_for` and :meth:`check_seek` are
    called in the caller's thread and change nothing; the rest by the loop thread."""

    def __init__(self, info: Any):
        self.info = info
        self._overrides: dict[str, Any] = {}  # the fields the pilot changed, path -> value
        self.seek_target: float | None = None
        self._seek_from = 0.0
        self.seeks_completed = 0

    @property
    def mission(self) -> Mission | None:
        """The mission the recording starts with (None: a ROS 2 bag)."""
        return self.info.mission

    @property
    def snapshot(self) -> StartSnapshot | None:
        """The session's state the recording starts from (:mod:`core.io.snapshot`; None: it
        started with its session, or a ROS 2 bag): a (re)start of the replay begins there."""
        return getattr(self.info, "snapshot", None)

    def status(self) -> dict:
        """``{"path", "kind", "t0_s", "t1_s"}`` for the views."""
        r = self.info
        return {"path": str(r.path), "kind": r.kind, "t0_s": r.t0_s, "t1_s": r.t1_s}

    # -- the pilot's changes ------------------------------------------------------------------

    def overrides_for(self, current: Config, new: Config) -> dict[str, Any]:
        """The fields ``new`` changes from ``current``, path -> value; ValueError naming the first
        one the recording fixes."""
        changed = changed_fields(current, new)
        for path in changed:
            if replay_fixed(path):
                raise ValueError(
                    f"{path}: fixed by the recording in a replay (it sets the vehicle or the head's "
                    f"motion, which the recording holds)"
                )
        return {path: getattr(getattr(new, path.partition(".")[0]), path.partition(".")[2]) for path in changed}

    def add_overrides(self, overrides: dict[str, Any]) -> None:
        self._overrides.update(overrides)

    def with_overrides(self, config: Config) -> Config:
        """``config`` (the recorded one, or the one in force) with the pilot's changes over it."""
        if not self._overrides:
            return config.copy()
        data: dict[str, dict] = {}
        for path, value in self._overrides.items():
            section, _, key = path.partition(".")
            data.setdefault(section, {})[key] = value
        return config.updated(data, source="the pilot's changes")

    def recorded_config(self, change: ConfigChange) -> Config:
        """The config to apply for a change recorded during the run: the recorded one, with the
        pilot's changes over it."""
        return self.with_overrides(cast(Config, change.config))

    def start_config(self) -> Config:
        """The config a (re)start of the replay runs with."""
        return self.with_overrides(self.info.config)

    # -- seeking ------------------------------------------------------------------------------

    def check_seek(self, t_s: object) -> float:
        """``t_s`` as a recording time to seek to, or ValueError."""
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise ValueError(f"seek: the time must be a finite number [s], got {t_s!r}")
        t0, t1 = self.info.t0_s, self.info.t1_s
        if not t0 - 1e-6 <= t_s <= t1 + 1e-6:
            raise ValueError(f"seek: {t_s:.3f} s is outside the recording ({t0:.3f} .. {t1:.3f} s)")
        return float(t_s)

    @property
    def seeking(self) -> bool:
        return self.seek_target is not None

    def begin_seek(self, t_s: float, *, now_s: float) -> None:
        """Seek to ``t_s`` from vehicle time ``now_s`` (replaces a seek in progress)."""
        self.seek_target = t_s
        self._seek_from = now_s if t_s >= now_s else self.info.t0_s

    def cancel_seek(self) -> None:
        self.seek_target = None

    def seek_goes_back(self, now_s: float) -> bool:
        """The target lies before ``now_s``: the map is cumulative, so the replay starts again."""
        return self.seek_target is not None and self.seek_target < now_s - 1e-9

    def seek_reached(self, now_s: float, *, finished: bool) -> bool:
        """The target is reached at ``now_s`` (or the recording ended)."""
        return self.seek_target is None or now_s >= self.seek_target - 1e-9 or finished

    def seek_done(self) -> None:
        self.seek_target = None
        self.seeks_completed += 1

    def seek_status(self, now_s: float) -> dict | None:
        """``{"target_s", "progress"}`` while a seek runs, else None."""
        if self.seek_target is None:
            return None
        span = self.seek_target - self._seek_from
        progress = 1.0 if span <= 0.0 else float(min(1.0, max(0.0, (now_s - self._seek_from) / span)))
        return {"target_s": self.seek_target, "progress": progress}
