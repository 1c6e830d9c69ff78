"""The console's session: one loop, in one thread, drives a vehicle and the Autonomy.

The session owns a :class:`core.vehicle.Vehicle` (the simulator, or later a recording or a live
vehicle) and one :class:`core.autonomy.Autonomy`, and exchanges messages between them with
:func:`core.autonomy.exchange`, the same call the headless runner makes. It runs at real time times
a speed factor (paused, single step, 1x, 2x, 5x, or as fast as possible).

What crosses threads, and how (the loop never waits for a browser):

- Commands (config changes, mission, e-stop, speed, reset) come from UI threads. Each is checked
  at once (a bad value raises ``ConfigError``/``ValueError`` to the caller naming the field; a
  caller without the pilot role gets ``AccessError``) and queued; the loop applies the queue at
  the start of its next tick, so the Autonomy is only ever touched by the loop thread.
- Views go out as a :class:`Snapshot`, built by the loop at most ``view_rate_hz`` times per
  second of wall time and left in one slot (:meth:`Session.wait_snapshot`); a slow reader just
  skips snapshots. Things that must not be skipped have their own logs with cursors: the cloud's
  chunks (:class:`ChunkBook`) and the alerts.

A recorder (any object with ``write(message)``, ``write_step(step_output)`` and
``write_config(config, *, t_s)``) can be attached with :meth:`Session.attach_recorder`; it sees
every message, every step output and every config and mission the loop applies.
:meth:`Session.start_recording` / :meth:`Session.stop_recording` are the console's record
toggle: an MCAP file (:class:`core.io.writer.Recorder`) opened by the caller and closed by the
loop thread, after the last message it got; a reset, a scenario switch or :meth:`close` closes
it too (a recording covers one run of one scenario).

With ``replay`` (a :class:`console.replay.ReplayInfo`, see :meth:`Session.from_recording`) the
vehicle is the recording: the Autonomy starts from the recorded config and mission and applies
the recorded changes where they happened, thrust goes nowhere, and :meth:`Session.seek` moves
in time. The map is cumulative, so a seek rebuilds it: backwards, the session starts again from
the recording's start; either way the loop then runs as fast as it can up to the target, in
short slices between which it takes commands and publishes its progress. What makes no sense on
a recording (waypoints, e-stop, scenario switch, the simulated vehicle's settings, recording)
is refused with a message; perception, planner and control parameters can be changed, stay in
force over recorded changes of the same fields, and a seek to the start re-runs with them.

Nothing here imports viser: the views live in ``console/ui``.
"""

from __future__ import annotations

import collections
import gc
import math
import multiprocessing
import queue
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from core.autonomy import FAILSAFES, Autonomy
from core.config import Config, ConfigError, save_config
from core.geometry import quat_from_euler, sonar_pose
from core.types import ConfigChange, Mission, SonarFrame, TiltAngle, VehicleEvent
from core.vehicle import Vehicle
from console.access import ROLES, require_pilot
from console.chunks import ChunkBook

__all__ = [
    "Snapshot",
    "Session",
    "SPEEDS",
    "REPLAY_FIXED",
]

# Speed choices shown in the console: 0 = paused, inf = as fast as the machine allows.
SPEEDS = {"pause": 0.0, "1x": 1.0, "2x": 2.0, "5x": 5.0, "max": math.inf}
SERIES_WINDOW_S = 30.0
SERIES_RATE_HZ = 10.0
# Config fields a replay cannot change: they act on the simulated vehicle or the head's motion,
# which a recording fixed ("section" for a whole section, "section.field" for one field).
REPLAY_FIXED = ("odometry", "sim", "raycast", "sonar", "pantilt.mode", "pantilt.sweep_min_deg", "pantilt.sweep_max_deg",
                "pantilt.rate_deg_s", "pantilt.hold_deg", "pantilt.max_rate_deg_s", "pantilt.mech_min_deg",
                "pantilt.mech_max_deg", "pantilt.report_rate_hz")
_SEEK_SLICE_S = 0.05  # wall time a seek runs between taking commands and publishing


def _changed_fields(old: Config, new: Config) -> list[str]:
    """The ``"section.field"`` paths whose values differ."""
    a, b = old.to_dict(), new.to_dict()
    return [f"{section}.{key}" for section in b for key in b[section] if a[section][key] != b[section][key]]


# --------------------------------------------------------------------------------------------
# What the views show.


@dataclass(frozen=True)
class Alert:
    """``level`` info / warning / error; shown as a notification on every client."""

    seq: int
    t_s: float
    level: str
    title: str
    body: str


@dataclass(frozen=True)
class Snapshot:
    """Everything the views draw, at one loop tick. Arrays are copies (the loop goes on)."""

    seq: int
    t_s: float
    wall_s: float
    speed: float
    paused: bool
    realtime_factor: float
    tick_ms: float
    fan_image: np.ndarray | None
    sonar_spec: Any
    frontier_px: np.ndarray  # (N, 2) pixel x, y of the last frame's frontier
    frontier_count: int
    tilt_rad: float
    vehicle_state: np.ndarray | None  # (12,) the pose drawn: truth when the vehicle knows it, else the estimate
    estimate_state: np.ndarray | None
    sonar_position_m: np.ndarray | None
    sonar_quat_wxyz: np.ndarray | None
    trajectory_id: int
    trajectory_m: np.ndarray | None  # (K, 3) samples of the planned B-spline
    trajectory_hold: str
    guides_m: tuple  # A* guide paths of the last plan, each (K, 3)
    prediction_m: np.ndarray | None  # (N + 1, 3) the MPC's predicted positions
    path_m: np.ndarray  # (K, 3) the travelled path (truth if known), decimated
    waypoints_m: np.ndarray  # (M, 3)
    mission_version: int
    waypoint_index: int
    planner_mode: str
    series: dict  # name -> np.ndarray, sampled at SERIES_RATE_HZ over SERIES_WINDOW_S
    timings_ms: dict
    points: int
    clearance_m: float | None
    failsafes: dict
    emergency_stop: bool
    collisions: int
    config: Config
    config_version: int
    scenario_name: str
    scenario_generation: int
    finished: bool
    replay: dict | None = None  # {"path", "kind", "t0_s", "t1_s"} when playing a recording
    seek: dict | None = None  # {"target_s", "progress"} while a seek runs
    recording: dict | None = None  # {"path", "bytes", "messages", "seconds"} while recording
    last_recording: dict | None = None  # the same, of the last recording closed, and "complete"
    structures: dict | None = None  # the last structure measurement (see Session.measure_structures)
    structures_version: int = 0


class _Recording:
    """The recorder attached to the loop, as the loop sees it: a write that fails (a full disk)
    marks it failed instead of raising into the loop, which then closes it and says why."""

    def __init__(self, recorder, *, path: Path | None, t_s: float):
        self.recorder = recorder
        self.path = path
        self.t0_s = float(t_s)
        self.t_s = float(t_s)
        self.error: str | None = None

    def _guard(self, fn, *args, **kw) -> None:
        if self.error is not None:
            return
        try:
            fn(*args, **kw)
        except Exception as exc:  # noqa: BLE001 - reported by the loop, which closes the file
            self.error = f"{type(exc).__name__}: {exc}"

    def write(self, message) -> None:
        self.t_s = max(self.t_s, float(getattr(message, "t_s", self.t_s)))
        self._guard(self.recorder.write, message)

    def write_step(self, out) -> None:
        self._guard(self.recorder.write_step, out)

    def write_config(self, config, *, t_s: float) -> None:
        self._guard(self.recorder.write_config, config, t_s=t_s)

    def status(self) -> dict:
        size = None
        if self.path is not None:
            try:
                size = self.path.stat().st_size
            except OSError:
                size = None
        return {"path": None if self.path is None else str(self.path), "bytes": size,
                "messages": getattr(self.recorder, "messages", None), "seconds": round(self.t_s - self.t0_s, 3)}

    def close(self) -> str | None:
        """Flush and close the file (recorders without ``close`` are left to their owner);
        returns what went wrong, if anything."""
        close = getattr(self.recorder, "close", None)
        if callable(close):
            try:
                close()
            except Exception as exc:  # noqa: BLE001
                self.error = self.error or f"{type(exc).__name__}: {exc}"
        return self.error


def _fit_structures(points: np.ndarray, truth: list) -> tuple[list, list, dict | None]:
    """Run in the session's fitting process: vertical cylinders in ``points`` (N, 3) [m], as rows
    for the views (each with the true diameter and error of the cylinder it matches, when
    ``truth`` lists the scenario's), the spacings [m] and the whole comparison (or None)."""
    from core.perception.structures import measure_structures
    from core.perception.survey import compare_with_truth

    fit = measure_structures(points, seed=0)
    versus = compare_with_truth(truth, fit.structures) if truth else None
    rows = [{"center_m": [round(float(v), 3) for v in st.center_m[:2]], "diameter_m": round(float(st.diameter_m), 3),
             "z_min_m": round(st.z_min_m, 2), "z_max_m": round(st.z_max_m, 2), "slices": st.slices,
             "true_diameter_m": None, "error_m": None} for st in fit.structures]
    for pier in [] if versus is None else versus["piers"]:  # each true cylinder, onto the fit matched to it
        if pier["structure_index"] is not None:
            rows[pier["structure_index"]].update(true_diameter_m=pier["true_diameter_m"], error_m=pier["error_m"])
    return rows, [round(float(v), 3) for v in fit.spacings_m], versus


def _default_vehicle(scenario, config: Config, seed: int | None) -> Vehicle:
    from sim.simulator import Simulator

    return Simulator(scenario, config=config, seed=seed)


class Session:
    """One vehicle, one Autonomy, one loop thread. See the module docstring.

    ``scenario``: a :class:`sim.scenario.Scenario` (the world, the start, the mission);
    ``config``: the starting config (default: the scenario's, with its mission tolerance);
    ``vehicle_factory(scenario, config, seed) -> Vehicle``: the source (default: the simulator);
    ``speed``: a real-time factor (0 = paused, ``math.inf`` = as fast as possible);
    ``view_rate_hz``: snapshots per second of wall time (at most);
    ``replay``: a :class:`console.replay.ReplayInfo` to play instead (see the module docstring;
    :meth:`from_recording` opens one).
    """

    def __init__(self, scenario, *, config: Config | None = None, seed: int | None = None,
                 vehicle_factory: Callable[..., Vehicle] | None = None, speed: float = 1.0,
                 view_rate_hz: float = 10.0, chunk_book: ChunkBook | None = None,
                 scenario_loader: Callable[[str], Any] | None = None, replay=None):
        if not 0.0 < float(view_rate_hz) <= 60.0:
            raise ValueError(f"view_rate_hz: must be in (0, 60], got {view_rate_hz}")
        self._check_speed(speed)
        self.replay = replay
        self._overrides: dict[str, Any] = {}  # replay: the fields the pilot changed, path -> value
        self._seek_target: float | None = None
        self._seek_from = 0.0
        self.seeks_completed = 0
        self._recording: _Recording | None = None
        self.last_recording: dict | None = None
        if replay is not None:
            scenario = replay.scenario if scenario is None else scenario
            config = replay.config if config is None else config
            vehicle_factory = vehicle_factory or (lambda _scenario, _config, _seed: replay.vehicle())
        self.scenario = scenario
        self.seed = seed
        self._vehicle_factory = vehicle_factory or _default_vehicle
        self._scenario_loader = scenario_loader
        self.view_rate_hz = float(view_rate_hz)
        self.chunks = chunk_book or ChunkBook()
        self.config = (config or self._mission_config(scenario)).validate()
        self.config_version = 0
        self.speed = float(speed)
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._snapshot: Snapshot | None = None
        self._snapshot_cond = threading.Condition()
        self._seq = 0
        self._alerts: list[Alert] = []
        self._alerts_lock = threading.Lock()
        self._step_requests = 0
        self.tick_ms: collections.deque = collections.deque(maxlen=100_000)
        self.tick_wall_s: collections.deque = collections.deque(maxlen=100_000)
        self.errors: list[str] = []
        self.scenario_generation = 0
        self.structures: dict | None = None
        self.structures_version = 0
        self._structures_lock = threading.Lock()  # the loop clears, the fitting thread sets
        self._measuring: threading.Thread | None = None  # waits for the fitting process
        self._fit_pool: ProcessPoolExecutor | None = None
        self._build()

    @classmethod
    def from_recording(cls, path, *, ros_topics=None, **kw) -> "Session":
        """A session playing ``path`` (a tiltscan recording or a ROS 2 bag); a file that cannot
        be played raises :class:`core.io.schemas.RecordingError` naming it."""
        from console.replay import open_replay

        return cls(None, replay=open_replay(path, ros_topics=ros_topics), **kw)

    @property
    def recorder(self):
        """The recorder the loop writes to, or None."""
        return None if self._recording is None else self._recording.recorder

    # -- construction ----------------------------------------------------------------------

    @staticmethod
    def _mission_config(scenario) -> Config:
        return scenario.config().updated({"planner": {"goal_tolerance_m": scenario.tolerance_m}}, source="scenario mission")

    @staticmethod
    def _check_speed(speed) -> None:
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or math.isnan(speed) or speed < 0.0:
            raise ValueError(f"speed: must be a number >= 0 (0 = paused, inf = as fast as possible), got {speed!r}")

    def _build(self) -> None:
        """A fresh vehicle and Autonomy on the current scenario and config (start or reset)."""
        old = getattr(self, "vehicle", None)
        if old is not None:
            if self._recording is not None:  # the run it records ends here
                self._close_recording("the session was reset")
            old.close()
        s = self.scenario
        if self.replay is not None:
            self.config = self._with_overrides(self.replay.config)
            self.config_version += 1
        self.vehicle: Vehicle = self._vehicle_factory(s, self.config, self.seed)
        if self.replay is not None:  # as core.io.replay.run_replay builds it
            m = self.replay.mission
            self.waypoints_m = np.zeros((0, 3)) if m is None or m.waypoints_m is None else np.array(m.waypoints_m, dtype=float)
            self.autonomy = Autonomy(self.config, waypoints_m=None if m is None else m.waypoints_m,
                                     hold_m=None if m is None else m.hold_m, hold_yaw_rad=0.0 if m is None else m.hold_yaw_rad)
        elif s.hold or not s.waypoints_m:
            hold = np.array(s.start_m, dtype=float)
            self.waypoints_m = np.zeros((0, 3))
            self.autonomy = Autonomy(self.config, hold_m=hold, hold_yaw_rad=math.radians(s.start_yaw_deg))
        else:
            self.waypoints_m = np.array(s.waypoints_m, dtype=float)
            self.autonomy = Autonomy(self.config, waypoints_m=self.waypoints_m)
        self.mission_version = getattr(self, "mission_version", -1) + 1
        self.scenario_generation += 1
        with self._structures_lock:
            if self.structures is not None:  # measured on the map just cleared
                self.structures = None
                self.structures_version += 1
        self.chunks.clear()
        self._path: list[np.ndarray] = [np.array(s.start_m, dtype=float)]
        self._series: dict[str, collections.deque] = {}
        self._next_series_t = 0.0
        self._last_frame: SonarFrame | None = None
        self._last_tilt_rad = 0.0
        self._timings: dict[str, float] = {}
        self._trajectory_id = 0
        self._trajectory_samples: np.ndarray | None = None
        self._guides: tuple = ()
        self._last_traj = None
        self._collisions = 0
        self._clearance: float | None = None
        self._rtf_window: collections.deque = collections.deque(maxlen=50)
        self._anchor: tuple[float, float] | None = None  # (wall, sim) the pacing counts from
        self._last_publish_wall = -math.inf

    # -- commands (any thread) -----------------------------------------------------------------

    def _queue(self, fn: Callable[[], None], *, on_close: bool = False) -> None:
        """``on_close``: still applied when the session closes with it in the queue (what
        opens or closes a file must not be dropped)."""
        self._commands.put((fn, on_close))
        self._wake.set()

    def set_speed(self, speed: float, *, role: str) -> None:
        """0 pauses, ``math.inf`` runs as fast as possible, else a real-time factor."""
        require_pilot(role, "speed")
        self._check_speed(speed)
        self._queue(lambda: self._apply_speed(float(speed)))

    def _apply_speed(self, speed: float) -> None:
        self.speed = speed
        self._anchor = None

    def step_once(self, *, role: str) -> None:
        """While paused: advance one control tick."""
        require_pilot(role, "step")
        self._queue(self._request_step)

    def _request_step(self) -> None:
        self._step_requests += 1

    def set_param(self, path: str, value, *, role: str) -> Config:
        """Change one config field (``"section.field"``, or ``"section.field[i]"`` for one element
        of a list field). Checked now (ConfigError naming the field), applied on the next step."""
        require_pilot(role, path)
        base = self.config
        section, _, key = str(path).partition(".")
        if key.endswith("]") and "[" in key:
            key, _, index = key[:-1].partition("[")
            Config.describe(f"{section}.{key}")  # unknown names fail here, by name
            current = list(getattr(getattr(base, section), key))
            try:
                i = int(index)
                current[i] = value
            except (ValueError, IndexError):
                raise ConfigError(f"{path}: index {index!r} is not in 0..{len(current) - 1}") from None
            value = current
        new = base.set(f"{section}.{key}", value)
        self.set_config(new, role=role)
        return new

    def set_config(self, config: Config, *, role: str) -> None:
        require_pilot(role, "config")
        config = config.copy()  # validated; the caller's object stays theirs
        if self.replay is not None:
            changed = _changed_fields(self.config, config)
            for path in changed:
                if path in REPLAY_FIXED or path.partition(".")[0] in REPLAY_FIXED:
                    raise ValueError(f"{path}: fixed by the recording in a replay (it sets the vehicle or the head's "
                                     f"motion, which the recording holds)")
            overrides = {path: getattr(getattr(config, path.partition(".")[0]), path.partition(".")[2]) for path in changed}
            self.config = config
            self.config_version += 1
            self._queue(lambda: self._apply_overrides(overrides))
            return
        self.config = config
        self.config_version += 1
        self._queue(lambda: self._apply_config(config))

    def _apply_config(self, config: Config) -> None:
        old = self.autonomy.config
        self.autonomy.set_config(config)
        if config.odometry != old.odometry and hasattr(self.vehicle, "set_odometry"):
            self.vehicle.set_odometry(config.odometry)
        if self._recording is not None:
            self._recording.write_config(config, t_s=self.vehicle.time_s)

    # -- replay: the recorded changes, the pilot's overrides, seeking ----------------------------

    def _with_overrides(self, config: Config) -> Config:
        if not self._overrides:
            return config.copy()
        data: dict[str, dict] = {}
        for path, value in self._overrides.items():
            section, _, key = path.partition(".")
            data.setdefault(section, {})[key] = value
        return config.updated(data, source="the pilot's changes")

    def _apply_overrides(self, overrides: dict) -> None:
        self._overrides.update(overrides)
        self._apply_config(self._with_overrides(self.autonomy.config))

    def _on_recorded_control(self, message) -> None:
        """A ConfigChange or Mission recorded during the run, at its place in the stream."""
        if isinstance(message, ConfigChange):
            config = self._with_overrides(message.config)
            self.config = config
            self.config_version += 1
            self.autonomy.set_config(config)
        elif isinstance(message, Mission):
            self.autonomy.set_mission(waypoints_m=message.waypoints_m, hold_m=message.hold_m, hold_yaw_rad=message.hold_yaw_rad)
            self.waypoints_m = np.zeros((0, 3)) if message.waypoints_m is None else np.array(message.waypoints_m, dtype=float)
            self.mission_version += 1

    def _refuse_in_replay(self, what: str) -> None:
        if self.replay is not None:
            raise ValueError(f"{what}: not available in a replay (the recording is played as it was; "
                             f"perception, planner and control parameters can be changed)")

    def seek(self, t_s: float, *, role: str) -> None:
        """Replay: go to recording time ``t_s`` (within the recording's span). The loop rebuilds
        the map up to there as fast as it can; :attr:`Snapshot.seek` shows its progress."""
        require_pilot(role, "seek")
        if self.replay is None:
            raise ValueError("seek: only a replay has a timeline (start the console with --replay FILE)")
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise ValueError(f"seek: the time must be a finite number [s], got {t_s!r}")
        t0, t1 = self.replay.t0_s, self.replay.t1_s
        if not t0 - 1e-6 <= t_s <= t1 + 1e-6:
            raise ValueError(f"seek: {t_s:.3f} s is outside the recording ({t0:.3f} .. {t1:.3f} s)")
        self._queue(lambda: self._apply_seek(float(t_s)))

    def _apply_seek(self, t_s: float) -> None:
        self._seek_target = t_s
        self._seek_from = self.vehicle.time_s if t_s >= self.vehicle.time_s else self.replay.t0_s

    def _seek_slice(self) -> None:
        """Run toward the seek target for one slice of wall time (the loop takes commands and
        publishes between slices)."""
        target = self._seek_target
        if target < self.vehicle.time_s - 1e-9:  # backwards: the map is cumulative, start again
            self._build()
        end = time.perf_counter() + _SEEK_SLICE_S
        while self.vehicle.time_s < target - 1e-9 and not self.vehicle.finished and time.perf_counter() < end:
            self.tick()
        if self.vehicle.time_s >= target - 1e-9 or self.vehicle.finished:
            self._seek_target = None
            self.seeks_completed += 1
            self.chunks.rebuild(self.autonomy.perception.cloud())  # the map at the target, as one drawing
            self._anchor = None  # pace from here
            self._publish(force=True)
        else:
            self._publish(force=False)

    # -- recording (the console's record toggle) -------------------------------------------------

    def default_recording_path(self) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = "".join(c if c.isalnum() or c in "-_" else "_" for c in self.scenario.name)
        return Path("out") / "recordings" / f"{name}-{stamp}.mcap"

    def start_recording(self, path=None, *, role: str, compression: str = "zstd") -> Path:
        """Record the live session to an MCAP file from now on (default
        :meth:`default_recording_path`). The file is opened here (a bad path fails here, naming
        it); the loop writes the config and the mission in force first, then every message."""
        require_pilot(role, "record")
        self._refuse_in_replay("record")
        if self._recording is not None:
            raise ValueError(f"record: already recording to {self._recording.path}")
        from core.io.writer import Recorder

        path = Path(path) if path not in (None, "") else self.default_recording_path()
        if path.suffix != ".mcap":
            raise ValueError(f"record: the file name must end in .mcap, got {str(path)!r}")
        if path.exists():
            raise ValueError(f"record: {path} exists already (choose another file name)")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"record: cannot create the folder {path.parent} ({exc})") from None
        recorder = Recorder(path, compression=compression)
        self._queue(lambda: self._apply_recorder(recorder, path), on_close=True)
        return path

    def stop_recording(self, *, role: str) -> None:
        """Stop recording: the loop closes the file after the last message it wrote."""
        require_pilot(role, "record")
        self._queue(lambda: self._close_recording(None), on_close=True)

    def attach_recorder(self, recorder) -> None:
        """Send every message, step output, applied config and mission to ``recorder`` from now on."""
        for name in ("write", "write_step", "write_config"):
            if not callable(getattr(recorder, name, None)):
                raise ValueError(f"recorder: needs a callable {name}()")
        self._queue(lambda: self._apply_recorder(recorder, getattr(recorder, "path", None)), on_close=True)

    def _apply_recorder(self, recorder, path) -> None:
        if self._recording is not None:  # two toggles raced: the first one records, this one closes
            _Recording(recorder, path=None, t_s=0.0).close()
            self._alert("warning", "Recording", f"already recording to {self._recording.path}")
            return
        t = self.vehicle.time_s
        rec = _Recording(recorder, path=None if path is None else Path(path), t_s=t)
        rec.write_config(self.config, t_s=t)
        a = self.autonomy
        rec.write(Mission(t, waypoints_m=a.waypoints_m, hold_m=a.hold_m, hold_yaw_rad=a.hold_yaw_rad))
        self._recording = rec
        if rec.path is not None:
            self._alert("info", "Recording", f"to {rec.path}")

    def _close_recording(self, why: str | None) -> None:
        rec, self._recording = self._recording, None
        if rec is None:
            return
        error = rec.close()
        status = rec.status()
        status["complete"] = error is None
        self.last_recording = status
        where = "" if rec.path is None else f"{rec.path}: "
        size = "" if status["bytes"] is None else f", {status['bytes'] / 1e6:.1f} MB"
        if error is not None:
            self._alert("error", "Recording failed", f"{where}{error}")
        else:
            self._alert("info", "Recording stopped" if why is None else f"Recording stopped ({why})",
                        f"{where}{status['seconds']:.1f} s{size}")

    def save_config(self, path, *, role: str) -> Path:
        """Write the current config as TOML (every field; ``load_config`` reads it back)."""
        require_pilot(role, "save config")
        path = Path(path)
        if path.suffix != ".toml":
            raise ValueError(f"save config: the file name must end in .toml, got {str(path)!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        save_config(self.config, path)
        return path

    def set_waypoints(self, waypoints_m, *, role: str) -> None:
        """Replace the mission (K, 3) [m] in W; an empty list holds where the vehicle is."""
        require_pilot(role, "mission")
        self._refuse_in_replay("mission")
        wps = np.asarray(waypoints_m, dtype=float).reshape(-1, 3) if len(waypoints_m) else np.zeros((0, 3))
        if not np.all(np.isfinite(wps)):
            raise ValueError("mission: waypoints must be finite numbers")
        self._check_in_water(wps)
        self.waypoints_m = wps
        self.mission_version += 1
        self._queue(lambda: self._apply_mission(wps))

    def add_waypoint(self, point_m, *, role: str) -> None:
        self.set_waypoints(np.vstack([self.waypoints_m, np.asarray(point_m, dtype=float).reshape(1, 3)]), role=role)

    def move_waypoint(self, index: int, point_m, *, role: str) -> None:
        if not 0 <= int(index) < len(self.waypoints_m):
            raise ValueError(f"mission: no waypoint {index} (the mission has {len(self.waypoints_m)})")
        wps = self.waypoints_m.copy()
        wps[int(index)] = np.asarray(point_m, dtype=float).reshape(3)
        self.set_waypoints(wps, role=role)

    def set_hold_heading(self, heading_deg: float, *, role: str) -> None:
        """Turn in place to ``heading_deg`` (yaw in W, degrees, counter-clockwise from +x) while
        holding station, e.g. to sweep each pier of a bridge in turn."""
        require_pilot(role, "heading")
        self._refuse_in_replay("heading")
        if isinstance(heading_deg, bool) or not isinstance(heading_deg, (int, float)) or not math.isfinite(heading_deg):
            raise ValueError(f"heading: must be a finite number of degrees, got {heading_deg!r}")
        self._queue(lambda: self._apply_heading(math.radians(float(heading_deg))))

    def _apply_heading(self, yaw_rad: float) -> None:
        a = self.autonomy
        if a.hold_m is None:
            self._alert("warning", "Heading", "only while holding station: clear the waypoints first")
            return
        a.set_mission(hold_m=a.hold_m, hold_yaw_rad=yaw_rad)
        if self._recording is not None:
            self._recording.write(Mission(self.vehicle.time_s, waypoints_m=a.waypoints_m, hold_m=a.hold_m, hold_yaw_rad=a.hold_yaw_rad))

    def _check_in_water(self, wps: np.ndarray) -> None:
        sx, sy, _ = self.scenario.world_size_m
        for i, (x, y, z) in enumerate(wps):
            if abs(x) > sx / 2 or abs(y) > sy / 2 or not -self.scenario.floor_depth_m <= z <= 0.0:
                raise ValueError(f"mission: waypoint {i} ({x:.2f}, {y:.2f}, {z:.2f}) lies outside the water")

    def _apply_mission(self, wps: np.ndarray) -> None:
        if len(wps):
            self.autonomy.set_mission(waypoints_m=wps)
        else:
            s = self.autonomy.state
            here = np.array(self.scenario.start_m, dtype=float) if s is None else s[0:3].copy()
            self.autonomy.set_mission(hold_m=here, hold_yaw_rad=0.0 if s is None else float(s[5]))
        if self._recording is not None:
            a = self.autonomy
            self._recording.write(Mission(self.vehicle.time_s, waypoints_m=a.waypoints_m, hold_m=a.hold_m, hold_yaw_rad=a.hold_yaw_rad))

    def emergency_stop(self, engaged: bool = True, *, role: str) -> None:
        """Hold the vehicle where it is, at once (the loop applies it before its next step)."""
        require_pilot(role, "emergency stop")
        self._refuse_in_replay("emergency stop")
        self._queue(lambda: self._apply_stop(bool(engaged)))

    def _apply_stop(self, engaged: bool) -> None:
        self.autonomy.stop(engaged)
        self._alert("error" if engaged else "info", "Emergency stop" if engaged else "Stop released",
                    "holding position" if engaged else "the mission resumes")

    def reset(self, *, role: str) -> None:
        """Start the scenario again (same config): vehicle at its start, map and mission anew."""
        require_pilot(role, "reset")
        self._queue(self._apply_reset)

    def switch_scenario(self, name_or_path: str, *, role: str) -> None:
        """Load another scenario (by name or file) and start it with its own config."""
        require_pilot(role, "scenario")
        self._refuse_in_replay("scenario")
        if self._scenario_loader is None:
            from sim.scenario import load_scenario

            self._scenario_loader = load_scenario
        scenario = self._scenario_loader(name_or_path)  # a bad name fails here, in the caller
        config = self._mission_config(scenario)

        def apply() -> None:
            self.scenario = scenario
            self.config = config
            self.config_version += 1
            self._apply_reset()

        self._queue(apply)

    def _apply_reset(self) -> None:
        self._seek_target = None
        self._build()
        what = "replay from the start" if self.replay is not None else "vehicle at its start"
        self._alert("info", "Reset", f"{self.scenario.name}: {what}, map cleared")

    # -- structure measurement ------------------------------------------------------------------

    def measure_structures(self, *, role: str) -> None:
        """Fit vertical cylinders (bridge piers) to the map as it is now: the paper's Table 2
        measurement (:func:`core.perception.structures.measure_structures`). The loop copies the
        cloud at its next tick and a child process fits it, so the loop goes on; the result
        comes as ``Snapshot.structures`` (with the errors against the scenario's true cylinders
        on a simulated session) and an alert. Any role may ask, since it changes nothing; one
        measurement at a time."""
        if role not in ROLES:
            raise ValueError(f"role: must be one of {ROLES}, got {role!r}")
        self._queue(self._apply_measure)

    def _apply_measure(self) -> None:
        if self._measuring is not None and self._measuring.is_alive():
            self._alert("warning", "Structures", "a measurement is still running")
            return
        from sim.scenario import truth_cylinders

        points = self.autonomy.perception.cloud().points_m  # a copy: the map goes on
        truth = truth_cylinders(self.scenario) if self.replay is None else []
        self._measuring = threading.Thread(target=self._measure, args=(points, self.vehicle.time_s, truth, self.scenario_generation),
                                           name="tiltscan-structures", daemon=True)
        self._measuring.start()

    def _measure(self, points: np.ndarray, t_s: float, truth: list, generation: int) -> None:
        t0 = time.perf_counter()
        try:  # in a child process: the fit is CPU-bound and would hold the loop's interpreter lock
            rows, spacings, versus = self._fit_process().submit(_fit_structures, points, truth).result()
        except Exception as exc:  # noqa: BLE001 - a bad cloud, or a child that died: say so, go on
            if isinstance(exc, BrokenProcessPool):  # the next fit starts a new child
                self._fit_pool.shutdown(wait=False, cancel_futures=True)
                self._fit_pool = None
            self._alert("error", "Structures", f"the fit failed: {type(exc).__name__}: {exc}")
            return
        result = {"t_s": t_s, "points": int(len(points)), "elapsed_s": round(time.perf_counter() - t0, 2),
                  "structures": rows, "spacings_m": spacings, "truth": versus}
        with self._structures_lock:
            if generation != self.scenario_generation:  # a reset or a new scenario came in between
                return
            self.structures = result
            self.structures_version += 1
        worst = "" if versus is None or versus["max_error_m"] is None else f"; max error against the truth {versus['max_error_m']:.3f} m"
        self._alert("info", "Structures", f"{len(rows)} found in {len(points)} points{worst}")

    def _fit_process(self) -> ProcessPoolExecutor:
        """One child process for the fits, started at the first (its imports take a second or two)."""
        if self._fit_pool is None:
            self._fit_pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        return self._fit_pool

    # -- alerts and snapshots (read from any thread) ------------------------------------------

    def _alert(self, level: str, title: str, body: str) -> None:
        with self._alerts_lock:
            self._alerts.append(Alert(len(self._alerts), self.vehicle.time_s, level, title, body))

    def alerts_since(self, cursor: int) -> tuple[list[Alert], int]:
        with self._alerts_lock:
            return self._alerts[cursor:], len(self._alerts)

    @property
    def snapshot(self) -> Snapshot | None:
        return self._snapshot

    def wait_snapshot(self, after_seq: int, timeout_s: float) -> Snapshot | None:
        """The newest snapshot with ``seq > after_seq``, waiting up to ``timeout_s``; else None."""
        with self._snapshot_cond:
            self._snapshot_cond.wait_for(lambda: self._snapshot is not None and self._snapshot.seq > after_seq, timeout_s)
            snap = self._snapshot
        return snap if snap is not None and snap.seq > after_seq else None

    # -- the loop --------------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("session: already started")
        self._thread = threading.Thread(target=self._run, name="tiltscan-session", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the loop, close a recording in progress (after the last message it got), close
        the vehicle."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():  # a tick that does not end: the file still gets closed, last
                self.errors.append("close: the session loop did not stop within 10 s")
            self._thread = None
        self._drain_commands(closing=True)  # a recording started or stopped just before
        self._close_recording("the console stopped")
        self.vehicle.close()
        if self._fit_pool is not None:
            self._fit_pool.shutdown(wait=False, cancel_futures=True)
            self._fit_pool = None
        gc.unfreeze()  # the loop froze the setup's objects; a closed session's may be collected

    @property
    def dt_s(self) -> float:
        return 1.0 / self.autonomy.config.mpc.rate_hz

    def _drain_commands(self, *, closing: bool = False) -> None:
        while True:
            try:
                fn, on_close = self._commands.get_nowait()
            except queue.Empty:
                return
            if closing and not on_close:
                continue
            try:
                fn()
            except Exception as exc:  # a command must not kill the loop; say what failed
                self.errors.append(f"{type(exc).__name__}: {exc}")
                self._alert("error", "Command failed", str(exc))

    def _run(self) -> None:
        from core.timing import freeze_long_lived

        freeze_long_lived()  # the scenario, the world, the preloaded map: not rescanned every few seconds
        while not self._stop.is_set():
            self._drain_commands()
            if self._seek_target is not None:
                self._seek_slice()
                continue
            paused = self.speed == 0.0
            if self.vehicle.finished or (paused and self._step_requests == 0):
                self._publish(force=False)
                self._wake.wait(0.05)
                self._wake.clear()
                self._anchor = None
                continue
            if paused:
                self._step_requests -= 1
            self.tick()
            if paused:
                self._publish(force=True)
                continue
            self._publish(force=False)
            if math.isfinite(self.speed):
                self._pace()

    def _pace(self) -> None:
        now = time.perf_counter()
        t = self.vehicle.time_s
        if self._anchor is None:
            self._anchor = (now, t)
        wall0, sim0 = self._anchor
        target = wall0 + (t - sim0) / self.speed
        if target < now - 0.5:  # far behind (a slow tick, a stall): do not race to catch up
            self._anchor = (now, t)
            return
        while not self._stop.is_set():
            remaining = target - time.perf_counter()
            if remaining <= 0.0:
                return
            if self._wake.wait(remaining):
                self._wake.clear()
                if not self._commands.empty():
                    self._drain_commands()
                    if self._anchor is None:  # the speed changed: pace from now
                        return

    def tick(self) -> None:
        """One control period: the vehicle advances ``dt_s``, the Autonomy takes every message.
        Called by the loop thread (or directly, by tests and benchmarks, without the thread)."""
        from core.autonomy import exchange

        t_wall0 = time.perf_counter()
        dt = self.dt_s
        map_ = self.autonomy.perception.map
        recording = self._recording
        controls = self._on_recorded_control if self.replay is not None else None
        for message, out in exchange(self.vehicle, self.autonomy, dt, recorder=recording, on_control=controls):
            if isinstance(message, SonarFrame):
                self._last_frame = message
                self.chunks.add(out.cloud_delta, t_s=message.t_s, removed=map_.last_removed)
            elif isinstance(message, TiltAngle):
                self._last_tilt_rad = message.angle_rad
            elif isinstance(message, VehicleEvent) and message.kind == "collision":
                self._collisions += 1
            for k, v in out.timings_ms.items():
                self._timings[k] = v
            if out.trajectory is not None:
                self._on_trajectory(out.trajectory)
            for e in out.events:
                self._on_event(e)
        t = self.vehicle.time_s
        if self.chunks.needs_rebuild() or (self.replay is not None and self.vehicle.finished):
            # at the end of a replay the drawn cloud is made the map exactly (the deltas drawn
            # include points the outlier filter removed later)
            self.chunks.rebuild(self.autonomy.perception.cloud())
        else:
            self.chunks.flush(t_s=t)
        truth = self._truth()
        pos = truth[0:3] if truth is not None else (None if self.autonomy.state is None else self.autonomy.state[0:3])
        if pos is not None and np.linalg.norm(pos - self._path[-1]) >= 0.1:
            self._path.append(np.array(pos, dtype=float))
        if t + 1e-9 >= self._next_series_t:
            self._next_series_t = t + 1.0 / SERIES_RATE_HZ
            self._sample_series(t, truth)
        wall = time.perf_counter()
        self.tick_ms.append(1e3 * (wall - t_wall0))
        self.tick_wall_s.append(wall)
        self._rtf_window.append((wall, t))
        if recording is not None and recording.error is not None:
            self._close_recording(None)

    def _truth(self) -> np.ndarray | None:
        truth = getattr(self.vehicle, "truth", None)
        return None if truth is None else truth().state

    def _on_trajectory(self, traj) -> None:
        self._trajectory_id += 1
        n = max(2, min(200, int(traj.duration_s / 0.1) + 1))
        pos, _, _ = traj.sample_many(np.linspace(traj.t0_s, traj.t_end_s, n))
        self._trajectory_samples = pos.astype(np.float32)
        guides = getattr(self.autonomy.planner.ego, "last_guides_m", ())
        self._guides = tuple(np.asarray(g, dtype=np.float32) for g in guides)
        self._last_traj = traj

    def _on_event(self, e) -> None:
        if e.kind in FAILSAFES:
            self._alert("error" if e.active else "info", f"{e.kind.replace('_', ' ')} {'on' if e.active else 'cleared'}", e.detail)
        elif e.kind == "vehicle" and "collision" in e.detail:
            self._alert("error", "Collision", e.detail)
        elif e.kind in ("failure", "mpc_failure"):
            self._alert("warning", e.kind.replace("_", " "), e.detail)
        elif e.kind in ("waypoint_reached", "mission_complete"):
            self._alert("info", e.kind.replace("_", " "), e.detail)

    def _sample_series(self, t: float, truth) -> None:
        maxlen = int(SERIES_WINDOW_S * SERIES_RATE_HZ)
        s = self._series
        if not s:
            for name in ("t", *(f"thrust{i}" for i in range(6)), *(f"u{i}" for i in range(4)),
                         "x", "y", "z", "ref_x", "ref_y", "ref_z", "tilt_deg"):
                s[name] = collections.deque(maxlen=maxlen)
        thrust = self.autonomy.last_thrust
        est = self.autonomy.state
        traj = self.autonomy.trajectory
        ref = traj.sample(t)[0] if traj is not None else (np.full(3, np.nan) if est is None else est[0:3])
        if self.autonomy.hold_m is not None:
            ref = self.autonomy.hold_m
        shown = truth if truth is not None else est
        s["t"].append(t)
        for i in range(6):
            s[f"thrust{i}"].append(np.nan if thrust is None else float(thrust.thrusts_n[i]))
        for i in range(4):
            s[f"u{i}"].append(np.nan if thrust is None else float(thrust.u[i]))
        for i, k in enumerate("xyz"):
            s[k].append(np.nan if shown is None else float(shown[i]))
            s[f"ref_{k}"].append(float(ref[i]))
        s["tilt_deg"].append(math.degrees(self._last_tilt_rad))

    def _publish(self, *, force: bool) -> None:
        now = time.perf_counter()
        if not force and now - self._last_publish_wall < 1.0 / self.view_rate_hz:
            return
        self._last_publish_wall = now
        snap = self._make_snapshot(now)
        with self._snapshot_cond:
            self._snapshot = snap
            self._snapshot_cond.notify_all()

    def realtime_factor(self) -> float:
        w = self._rtf_window
        if len(w) < 2 or w[-1][0] <= w[0][0]:
            return 0.0
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])

    def _make_snapshot(self, wall: float) -> Snapshot:
        self._seq += 1
        a = self.autonomy
        t = self.vehicle.time_s
        truth_fn = getattr(self.vehicle, "truth", None)
        truth = truth_fn() if truth_fn is not None else None
        shown = truth.state if truth is not None else (None if a.state is None else a.state.copy())
        if truth is not None:
            sonar_p, sonar_q = truth.sonar_position_m, truth.sonar_quat_wxyz
            tilt = truth.tilt_rad
            world = getattr(self.vehicle, "world", None)
            if world is not None:
                self._clearance = world.clearance_m(truth.state[0:3], quat_from_euler(*truth.state[3:6]))
        elif shown is not None:
            c = a.config.pantilt
            sonar_p, sonar_q = sonar_pose(shown[0:3], quat_from_euler(*shown[3:6]), self._last_tilt_rad,
                                          mount_m=c.mount_m, offset_m=c.offset_m)
            tilt = self._last_tilt_rad
        else:
            sonar_p = sonar_q = None
            tilt = self._last_tilt_rad
        frontier = a.perception.last_frontier
        frontier_px = np.zeros((0, 2)) if frontier is None else np.array(frontier.pixels_xy)
        status = a.planner_output.status if a.planner_output is not None else None
        prediction = None if a.mpc.prediction is None else np.array(a.mpc.prediction[:, 0:3], dtype=np.float32)
        series = {k: np.array(v, dtype=float) for k, v in self._series.items()}
        tick = self.tick_ms[-1] if self.tick_ms else 0.0
        return Snapshot(
            seq=self._seq, t_s=t, wall_s=wall, speed=self.speed, paused=self.speed == 0.0,
            realtime_factor=self.realtime_factor(), tick_ms=tick,
            fan_image=None if self._last_frame is None else self._last_frame.image,
            sonar_spec=self.vehicle.sonar_spec, frontier_px=frontier_px, frontier_count=len(frontier_px),
            tilt_rad=float(tilt), vehicle_state=None if shown is None else np.array(shown),
            estimate_state=None if a.state is None else a.state.copy(),
            sonar_position_m=None if sonar_p is None else np.array(sonar_p),
            sonar_quat_wxyz=None if sonar_q is None else np.array(sonar_q),
            trajectory_id=self._trajectory_id, trajectory_m=self._trajectory_samples,
            trajectory_hold="" if self._last_traj is None else self._last_traj.hold_reason,
            guides_m=self._guides, prediction_m=prediction, path_m=np.array(self._path, dtype=np.float32),
            waypoints_m=self.waypoints_m.copy(), mission_version=self.mission_version,
            waypoint_index=0 if status is None else status.waypoint_index,
            planner_mode="holding station" if a.hold_m is not None else ("idle" if status is None else status.mode),
            series=series, timings_ms=dict(self._timings), points=self.chunks.drawn_points + self.chunks.pending_points,
            clearance_m=self._clearance, failsafes=dict(a.active), emergency_stop=a.emergency_stop,
            collisions=self._collisions, config=self.config, config_version=self.config_version,
            scenario_name=self.scenario.name, scenario_generation=self.scenario_generation,
            finished=bool(self.vehicle.finished),
            replay=None if self.replay is None else {"path": str(self.replay.path), "kind": self.replay.kind,
                                                     "t0_s": self.replay.t0_s, "t1_s": self.replay.t1_s},
            seek=None if self._seek_target is None else {"target_s": self._seek_target, "progress": self._seek_progress()},
            recording=None if self._recording is None else self._recording.status(),
            last_recording=self.last_recording,
            structures=self.structures, structures_version=self.structures_version,
        )

    def _seek_progress(self) -> float:
        span = self._seek_target - self._seek_from
        return 1.0 if span <= 0.0 else float(min(1.0, max(0.0, (self.vehicle.time_s - self._seek_from) / span)))

    # -- measurements ---------------------------------------------------------------------------

    def tick_stats(self, *, since_wall_s: float = -math.inf, until_wall_s: float = math.inf) -> dict:
        """min / median / max [ms] of the ticks that ended in the wall-time window, and how many
        took longer than one real-time period (dt / speed)."""
        ms = np.array([m for m, w in zip(self.tick_ms, self.tick_wall_s) if since_wall_s <= w <= until_wall_s])
        if ms.size == 0:
            return {"ticks": 0}
        budget = 1e3 * self.dt_s / (self.speed if 0.0 < self.speed < math.inf else 1.0)
        return {"ticks": int(ms.size), "min_ms": round(float(ms.min()), 3), "median_ms": round(float(np.median(ms)), 3),
                "max_ms": round(float(ms.max()), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3),
                "budget_ms": round(budget, 3), "over_budget": int((ms > budget).sum())}
