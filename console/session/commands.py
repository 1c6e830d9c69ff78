"""The session's commands: checked in the caller's thread, applied by the loop.

Every command a UI gives the session goes through :class:`Commands` (``session.commands``): it
checks the caller's role and the arguments at once (a bad value raises ``ConfigError`` /
``ValueError`` naming the field, a caller without the pilot role gets ``AccessError``), then
puts one of the command values below in the :class:`CommandQueue`; the loop applies the queue at
the start of its next tick (:meth:`console.session.Session.apply_commands`). Nothing here touches
the loop, the vehicle or the Autonomy: the loop hands :class:`Commands` what it needs (the queue,
the :class:`Settings` in force, the replay and recording controls, the workspace).

Files: every file a command reads or writes is named relative to the session's workspace
(:class:`console.workspace.Workspace`) and must stay inside it; nothing existing is replaced
without ``overwrite=True``. A refusal is a :class:`console.workspace.WorkspaceError` (a
``ValueError``) naming the file and the workspace.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from console.access import ROLES, require_pilot
from console.session.live import REAL_TIME
from console.session.pacing import check_speed
from console.session.recording import RecordingControl, check_recorder, recording_file
from console.session.replay import ReplayControl
from console.workspace import Workspace
from core.config import Config, ConfigError, save_config

__all__ = [
    "ApplyConfig",
    "ApplyOverrides",
    "Arm",
    "AttachRecorder",
    "Command",
    "CommandQueue",
    "Commands",
    "EmergencyStop",
    "Engage",
    "MeasureStructures",
    "Reset",
    "Seek",
    "SetHeading",
    "SetMission",
    "SetSpeed",
    "SetVehicleMode",
    "Settings",
    "Step",
    "StopRecording",
    "SwitchScenario",
    "check_field_value",
    "check_heading",
    "check_role",
    "check_waypoints",
    "config_with_param",
    "refuse_in_replay",
    "refuse_when_live",
]


@dataclass(frozen=True)
class Command:
    """A queued command. ``on_close``: still applied when the session closes with it in the
    queue (what opens or closes a file must not be dropped)."""

    on_close: ClassVar[bool] = False


@dataclass(frozen=True)
class SetSpeed(Command):
    speed: float


@dataclass(frozen=True)
class Step(Command):
    """While paused: one control tick."""


@dataclass(frozen=True)
class ApplyConfig(Command):
    config: Config


@dataclass(frozen=True)
class ApplyOverrides(Command):
    """Replay: the fields the pilot changed, path -> value."""

    overrides: dict


@dataclass(frozen=True)
class SetMission(Command):
    """Waypoints (K, 3) [m] in W; none: hold where the vehicle is. ``keep_progress``: an edit of
    the mission in force (a waypoint added or moved): the waypoints it had reached stay reached
    and its current target stays current; else a new mission, from the first waypoint."""

    waypoints_m: np.ndarray
    keep_progress: bool = False


@dataclass(frozen=True)
class SetHeading(Command):
    yaw_rad: float


@dataclass(frozen=True)
class EmergencyStop(Command):
    engaged: bool


@dataclass(frozen=True)
class Reset(Command):
    pass


@dataclass(frozen=True)
class SwitchScenario(Command):
    scenario: Any
    config: Config


@dataclass(frozen=True)
class MeasureStructures(Command):
    pass


@dataclass(frozen=True)
class Seek(Command):
    t_s: float


@dataclass(frozen=True)
class Arm(Command):
    """A live vehicle: ask it to arm (disarming acts at once, not through the queue)."""


@dataclass(frozen=True)
class SetVehicleMode(Command):
    """A live vehicle: ask it for a flight mode (a name of :data:`core.io.ardusub.MODES`)."""

    name: str


@dataclass(frozen=True)
class Engage(Command):
    """A live vehicle: let the Autonomy's thrust reach it (refused with the reasons otherwise)."""


@dataclass(frozen=True)
class AttachRecorder(Command):
    recorder: Any
    path: Path | None
    on_close: ClassVar[bool] = True


@dataclass(frozen=True)
class StopRecording(Command):
    on_close: ClassVar[bool] = True


# -- checks ----------------------------------------------------------------------------------


def check_role(role: str) -> None:
    """ValueError unless ``role`` is one of :data:`console.access.ROLES` (for what any role may ask)."""
    if role not in ROLES:
        raise ValueError(f"role: must be one of {ROLES}, got {role!r}")


def _is_integer(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _field_kind(config: Config, path: str) -> type:
    """The type of the field (or list element) ``path`` names, as the validated ``config`` holds
    it: bool, int, float, str or list; ConfigError naming an unknown field."""
    section, _, key = str(path).partition(".")
    element = key.endswith("]") and "[" in key
    if element:
        key = key.partition("[")[0]
    Config.describe(f"{section}.{key}")  # unknown names fail here, by name
    value = getattr(getattr(config, section), key)
    if element:
        return float  # list fields hold numbers
    return type(value)


def check_field_value(config: Config, path: str, value: Any) -> Any:
    """``value`` as a plain Python value of the field's type, or ConfigError naming ``path``
    unless it has that type before anything converts it: a bool for a bool, an integer (not a
    bool) for an int, a finite number (not a bool) for a float, a string for a string
    (:meth:`Config.set` then checks the choices and bounds), a list of finite numbers for a
    list. A control's value reaches the session as its client sent it, so ``True`` is not an
    integer threshold and ``"200"`` is not a number; numpy scalars count as numbers."""
    kind = _field_kind(config, path)
    if kind is bool:
        ok, expected = isinstance(value, (bool, np.bool_)), "true or false"
    elif kind is int:
        ok, expected = _is_integer(value), "an integer"
    elif kind is float:
        ok, expected = _is_real(value) and math.isfinite(value), "a finite number"
    elif kind is str:
        ok, expected = isinstance(value, str), "a string"
    else:
        ok = isinstance(value, (list, tuple)) and all(_is_real(v) and math.isfinite(v) for v in value)
        expected = "a list of finite numbers"
    if not ok:
        raise ConfigError(f"{path}: expected {expected}, got {value!r}")
    if isinstance(value, (list, tuple)):
        return [v.item() if isinstance(v, np.generic) else v for v in value]
    return value.item() if isinstance(value, np.generic) else value


def config_with_param(config: Config, path: str, value: Any) -> Config:
    """``config`` with one field changed (``"section.field"``, or ``"section.field[i]"`` for one
    element of a list field); ConfigError naming the field."""
    section, _, key = str(path).partition(".")
    if key.endswith("]") and "[" in key:
        key, _, index = key[:-1].partition("[")
        Config.describe(f"{section}.{key}")  # unknown names fail here, by name
        current = list(getattr(getattr(config, section), key))
        try:
            i = int(index)
            current[i] = value
        except (ValueError, IndexError):
            raise ConfigError(f"{path}: index {index!r} is not in 0..{len(current) - 1}") from None
        value = current
    return config.set(f"{section}.{key}", value)


def check_waypoints(waypoints_m: Any, scenario: Any) -> np.ndarray:
    """``waypoints_m`` as a (K, 3) array [m] in W, every point finite and in the scenario's
    water; ValueError naming the first that is not."""
    wps = _points_m("mission", waypoints_m)
    if not np.all(np.isfinite(wps)):
        raise ValueError("mission: waypoints must be finite numbers")
    sx, sy, _ = scenario.world_size_m
    for i, (x, y, z) in enumerate(wps):
        if abs(x) > sx / 2 or abs(y) > sy / 2 or not -scenario.floor_depth_m <= z <= 0.0:
            raise ValueError(f"mission: waypoint {i} ({x:.2f}, {y:.2f}, {z:.2f}) lies outside the water")
    return wps


def _points_m(what: str, points: Any) -> np.ndarray:
    """``points`` as a (K, 3) float array, or ValueError naming ``what``: each coordinate must
    be a number already (a string or a bool is refused, not converted)."""
    if isinstance(points, np.ndarray):
        if points.dtype.kind not in "iuf":
            raise ValueError(f"{what}: points must be numbers, got an array of {points.dtype}")
        arr = points.astype(float)
    else:
        if not isinstance(points, (list, tuple)):
            raise ValueError(f"{what}: expected a list of (x, y, z) points [m], got {points!r}")
        rows = [p.tolist() if isinstance(p, np.ndarray) else p for p in points]
        if not all(isinstance(p, (list, tuple)) and len(p) == 3 and all(_is_real(v) for v in p) for p in rows):
            raise ValueError(f"{what}: each point must be 3 numbers (x, y, z) [m], got {points!r}")
        arr = np.asarray(rows, dtype=float)
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.size % 3:
        raise ValueError(f"{what}: each point must be 3 numbers (x, y, z) [m], got shape {arr.shape}")
    return arr.reshape(-1, 3)


def check_heading(heading_deg: object) -> float:
    """``heading_deg`` (yaw in W, degrees) in radians, or ValueError."""
    if not _is_real(heading_deg) or not math.isfinite(heading_deg):
        raise ValueError(f"heading: must be a finite number of degrees, got {heading_deg!r}")
    return math.radians(float(heading_deg))


def refuse_in_replay(replaying: bool, what: str) -> None:
    """ValueError when ``what`` is asked of a replay (it acts on a live vehicle)."""
    if replaying:
        raise ValueError(
            f"{what}: not available in a replay (the recording is played as it was; "
            f"perception, planner and control parameters can be changed)"
        )


def refuse_when_live(live: bool, what: str) -> None:
    """ValueError when ``what`` is asked of a live vehicle (it runs in real time)."""
    if live:
        raise ValueError(f"{what}: not available: {REAL_TIME} (1x; no pause, steps or scenario switch)")


def _require_live(live: Any, replaying: bool, what: str) -> Any:
    if live is None:
        where = "a replay plays a recording" if replaying else "the simulated vehicle is driven by the console itself"
        raise ValueError(f"{what}: only on a live vehicle (tiltscan console --vehicle ... --sonar ...); {where}")
    return live


# -- the queue, the settings, the commands ---------------------------------------------------


class CommandQueue:
    """Commands from any thread to the loop; :meth:`put` wakes the loop's ``wake`` event."""

    def __init__(self, wake: threading.Event):
        self._queue: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self._wake = wake

    def put(self, command: Command) -> None:
        self._queue.put(command)
        self._wake.set()

    def take(self) -> Command | None:
        """The oldest command, or None when the queue is empty."""
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None

    def empty(self) -> bool:
        return self._queue.empty()


@dataclass
class Settings:
    """The scenario, config and mission in force as the UIs see them. A command sets them at once,
    in the caller's thread (the next command builds on them), before the loop applies it; the
    loop sets them on a reset, a scenario switch and a change recorded in a replay. The versions
    count the changes (the views redraw on a new one)."""

    scenario: Any
    config: Config
    config_version: int = 0
    waypoints_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K, 3) [m] in W
    mission_version: int = -1


class Commands:
    """The role-checked commands of one session, for any thread (the UIs'). ``settings``,
    ``commands``, ``recording`` and ``replay`` (None: a live session) are the loop's, handed
    over; ``scenario_loader(name_or_path)`` loads a scenario for :meth:`switch_scenario`
    (default :func:`sim.scenario.load_scenario`); ``workspace``: where the pilot's files are read
    and written; ``allowed_scenarios``: names or files the operator gave (the command line's
    ``--scenario``), loaded as they are wherever they lie. ``live``: the session's live vehicle
    (:class:`core.io.live.LiveVehicle`), or None: its disarm, disengage and e-stop are called at
    once from the caller's thread (they are thread-safe and must not wait for the loop); arming,
    the mode and engaging are queued. See :mod:`console.session.live`."""

    def __init__(
        self,
        settings: Settings,
        commands: CommandQueue,
        *,
        recording: RecordingControl,
        replay: ReplayControl | None = None,
        scenario_loader: Callable[[str], Any] | None = None,
        workspace: Workspace,
        allowed_scenarios: tuple[str, ...] = (),
        live: Any = None,
    ):
        if not isinstance(workspace, Workspace):
            raise ValueError(f"workspace: must be a console.workspace.Workspace, got {workspace!r}")
        self._settings = settings
        self._queue = commands
        self._recording = recording
        self._replay = replay
        self._scenario_loader = scenario_loader
        self.workspace = workspace
        self._allowed_scenarios = tuple(str(s) for s in allowed_scenarios)
        self._live = live

    @property
    def live(self) -> bool:
        """The session drives a live vehicle."""
        return self._live is not None

    def set_speed(self, speed: float, *, role: str) -> None:
        """0 pauses, ``math.inf`` runs as fast as possible, else a real-time factor."""
        require_pilot(role, "speed")
        speed = check_speed(speed)
        if self._live is not None and speed != 1.0:
            raise ValueError(f"speed: {REAL_TIME}: only 1x, got {speed:g}x")
        self._queue.put(SetSpeed(speed))

    def step_once(self, *, role: str) -> None:
        """While paused: advance one control tick."""
        require_pilot(role, "step")
        refuse_when_live(self._live is not None, "step")
        self._queue.put(Step())

    def set_param(self, path: str, value: Any, *, role: str) -> Config:
        """Change one config field (``"section.field"``, or ``"section.field[i]"`` for one element
        of a list field). Checked now (ConfigError naming the field), applied on the next step."""
        require_pilot(role, path)
        value = check_field_value(self._settings.config, path, value)
        new = config_with_param(self._settings.config, path, value)
        self.set_config(new, role=role)
        return new

    def set_config(self, config: Config, *, role: str) -> None:
        """Use ``config`` from the next step on. In a replay only the fields a recording does not
        fix may differ (:data:`console.session.replay.REPLAY_FIXED`); they stay in force."""
        require_pilot(role, "config")
        if not isinstance(config, Config):
            raise ValueError(f"config: expected a Config, got {type(config).__name__}")
        config = config.copy()  # validated; the caller's object stays theirs
        command: Command
        if self._replay is not None:
            command = ApplyOverrides(self._replay.overrides_for(self._settings.config, config))
        else:
            command = ApplyConfig(config)
        self._settings.config = config
        self._settings.config_version += 1
        self._queue.put(command)

    def save_config(self, path: Any, *, role: str, overwrite: bool = False) -> Path:
        """Write the current config as TOML (every field; ``load_config`` reads it back) to
        ``path``, a ``.toml`` name in the workspace. An existing file is replaced only with
        ``overwrite=True`` (else :class:`console.workspace.WorkspaceFileExists`). Returns the
        file written (absolute)."""
        require_pilot(role, "save config")
        config = self._settings.config.validate()
        target = self.workspace.writing(path, kind="config", overwrite=overwrite, what="save config")
        try:
            save_config(config, target)
        except OSError as exc:
            self.workspace.discard(target)  # the empty file made for it, if the write failed at once
            raise ValueError(
                f"save config: cannot write {self.workspace.relative(target)!r} ({exc.strerror or exc})"
            ) from None
        return target

    def set_waypoints(self, waypoints_m: Any, *, role: str, keep_progress: bool = False) -> None:
        """Replace the mission (K, 3) [m] in W, flown from its first waypoint; an empty list holds
        where the vehicle is. ``keep_progress``: the list is an edit of the mission in force (what
        :meth:`add_waypoint` and :meth:`move_waypoint` give), which keeps its progress."""
        require_pilot(role, "mission")
        refuse_in_replay(self._replay is not None, "mission")
        wps = check_waypoints(waypoints_m, self._settings.scenario)
        self._settings.waypoints_m = wps
        self._settings.mission_version += 1
        self._queue.put(SetMission(wps, keep_progress=bool(keep_progress)))

    def add_waypoint(self, point_m: Any, *, role: str) -> None:
        """Add a waypoint [m] in W after the last one; the mission keeps its progress (the
        waypoints reached stay reached, the current target stays current; a mission that was
        complete goes on to the new waypoint)."""
        wps = self._settings.waypoints_m
        self.set_waypoints(np.vstack([wps, _points_m("mission", [point_m])]), role=role, keep_progress=len(wps) > 0)

    def move_waypoint(self, index: int, point_m: Any, *, role: str) -> None:
        """Move waypoint ``index`` to ``point_m`` [m] in W; the mission keeps its progress (a
        reached waypoint stays reached; the current target, moved, is still the target)."""
        wps = self._settings.waypoints_m
        if not _is_integer(index):
            raise ValueError(f"mission: a waypoint's index must be an integer, got {index!r}")
        if not 0 <= int(index) < len(wps):
            raise ValueError(f"mission: no waypoint {index} (the mission has {len(wps)})")
        wps = wps.copy()
        wps[int(index)] = _points_m("mission", [point_m])[0]
        self.set_waypoints(wps, role=role, keep_progress=True)

    def set_hold_heading(self, heading_deg: float, *, role: str) -> None:
        """Turn in place to ``heading_deg`` (yaw in W, degrees, counter-clockwise from +x) while
        holding station, e.g. to sweep each pier of a bridge in turn."""
        require_pilot(role, "heading")
        refuse_in_replay(self._replay is not None, "heading")
        self._queue.put(SetHeading(check_heading(heading_deg)))

    def emergency_stop(self, engaged: bool = True, *, role: str) -> None:
        """Hold the vehicle where it is, at once (the loop applies it before its next step)."""
        require_pilot(role, "emergency stop")
        refuse_in_replay(self._replay is not None, "emergency stop")
        if not isinstance(engaged, (bool, np.bool_)):
            raise ValueError(f"emergency stop: engaged must be true or false, got {engaged!r}")
        try:
            if engaged and self._live is not None:  # neutral at once (then disarm): never behind the queue
                self._live.estop()
        finally:  # the Autonomy holds too, whatever the vehicle said
            self._queue.put(EmergencyStop(bool(engaged)))

    # -- a live vehicle's pilot actions -----------------------------------------------------------

    def arm(self, armed: bool, *, role: str) -> None:
        """A live vehicle: arm (queued; the vehicle answers with a COMMAND_ACK, a refusal comes
        as an alert) or disarm (at once: autonomy disengages, then the vehicle is told)."""
        require_pilot(role, "arm" if armed is True else "disarm")
        live = _require_live(self._live, self._replay is not None, "arm")
        if not isinstance(armed, (bool, np.bool_)):
            raise ValueError(f"arm: armed must be true or false, got {armed!r}")
        if armed:
            self._queue.put(Arm())
        else:
            live.arm(False)

    def set_vehicle_mode(self, name: str, *, role: str) -> None:
        """A live vehicle: ask it for the flight mode ``name`` (:data:`core.io.ardusub.MODES`)."""
        from core.io.ardusub import MODES

        require_pilot(role, "vehicle mode")
        _require_live(self._live, self._replay is not None, "vehicle mode")
        if not isinstance(name, str) or name not in MODES:
            raise ValueError(f"vehicle mode: must be one of {', '.join(MODES)}, got {name!r}")
        self._queue.put(SetVehicleMode(name))

    def engage(self, *, role: str) -> None:
        """A live vehicle: engage autonomy (the loop checks the vehicle and the e-stop, and says
        why in an alert when it cannot)."""
        require_pilot(role, "engage")
        _require_live(self._live, self._replay is not None, "engage")
        self._queue.put(Engage())

    def disengage(self, *, role: str) -> None:
        """A live vehicle: disengage autonomy at once (neutral sticks; engage again to resume)."""
        require_pilot(role, "disengage")
        _require_live(self._live, self._replay is not None, "disengage").disengage("disengaged by the pilot")

    def reset(self, *, role: str) -> None:
        """Start the scenario again (same config): vehicle at its start, map and mission anew."""
        require_pilot(role, "reset")
        self._queue.put(Reset())

    def switch_scenario(self, name_or_path: str, *, role: str) -> None:
        """Load another scenario and start it with its own config: a shipped one by name
        (:func:`sim.scenario.list_scenarios`), one the operator allowed, or a ``.toml`` file in
        the workspace (any other file is refused, in the same words whether it exists or not)."""
        require_pilot(role, "scenario")
        refuse_in_replay(self._replay is not None, "scenario")
        refuse_when_live(self._live is not None, "scenario")
        if not isinstance(name_or_path, str) or not name_or_path.strip():
            raise ValueError(f"scenario: expected a scenario name or file, got {name_or_path!r}")
        from sim.scenario import list_scenarios, load_scenario

        if self._scenario_loader is None:
            self._scenario_loader = load_scenario
        shipped = list_scenarios()
        if isinstance(name_or_path, str) and (name_or_path in shipped or name_or_path in self._allowed_scenarios):
            source = name_or_path
        elif isinstance(name_or_path, str) and "/" not in name_or_path and not name_or_path.endswith(".toml"):
            raise ValueError(
                f"scenario: unknown scenario {name_or_path[:80]!r}: not one of {', '.join(shipped)}, "
                f"and not a .toml file in the workspace {self.workspace.root}"
            )
        else:
            source = str(self.workspace.reading(name_or_path, kind="scenario", what="scenario"))
        scenario = self._scenario_loader(source)  # a bad file fails here, in the caller
        self._queue.put(SwitchScenario(scenario, scenario.mission_config()))

    def seek(self, t_s: float, *, role: str) -> None:
        """Replay: go to recording time ``t_s`` (within the recording's span). The loop rebuilds
        the map up to there as fast as it can; ``Snapshot.seek`` shows its progress."""
        require_pilot(role, "seek")
        if self._replay is None:
            raise ValueError("seek: only a replay has a timeline (start the console with --replay FILE)")
        self._queue.put(Seek(self._replay.check_seek(t_s)))

    def start_recording(
        self,
        path: Any = None,
        *,
        role: str,
        compression: str = "zstd",
        overwrite: bool = False,
        fsync: bool | None = None,
    ) -> Path:
        """Record the live session to an MCAP file from now on: ``path``, a ``.mcap`` name in the
        workspace (default :func:`console.session.recording.default_recording_name`); an
        existing file is replaced only with ``overwrite=True``. The file is opened here (a bad
        name fails here, naming it); the loop writes the config, the mission and a snapshot of the
        session (map, e-stop, failsafes) first, then every message. ``fsync`` (None: the session's
        setting, :meth:`set_recording_fsync`) forces each closed chunk to the disk. Returns the
        file (absolute)."""
        require_pilot(role, "record")
        refuse_in_replay(self._replay is not None, "record")
        if self._recording.active:
            raise ValueError(f"record: already recording to {self._recording.path}")
        from core.io.writer import Recorder

        path = recording_file(path, self._settings.scenario.name, workspace=self.workspace, overwrite=overwrite)
        try:
            recorder = Recorder(path, compression=compression, fsync=self._recording.fsync if fsync is None else fsync)
        except Exception:
            self.workspace.discard(path)
            raise
        self._queue.put(AttachRecorder(recorder, path))
        return path

    @property
    def recording_fsync(self) -> bool:
        """Recordings force each closed chunk to the disk (:meth:`set_recording_fsync`)."""
        return self._recording.fsync

    def set_recording_fsync(self, on: bool, *, role: str) -> None:
        """Force each closed chunk of a recording to the disk (``os.fsync``), so that a power cut
        loses at most the chunk in progress: for the recordings started from now on and the one
        in progress."""
        require_pilot(role, "record fsync")
        if not isinstance(on, bool):
            raise ValueError(f"record fsync: must be True or False, got {on!r}")
        self._recording.set_fsync(on)

    def stop_recording(self, *, role: str) -> None:
        """Stop recording: the loop closes the file after the last message it wrote."""
        require_pilot(role, "record")
        self._queue.put(StopRecording())

    def attach_recorder(self, recorder: Any) -> None:
        """Send every message, step output, applied config and mission to ``recorder`` from now on."""
        check_recorder(recorder)
        self._queue.put(AttachRecorder(recorder, getattr(recorder, "path", None)))

    def measure_structures(self, *, role: str) -> None:
        """Fit vertical cylinders (bridge piers) to the map as it is now: the paper's Table 2
        measurement (:func:`core.perception.structures.measure_structures`). The loop copies the
        cloud at its next tick and a child process fits it, so the loop goes on; the result
        comes as ``Snapshot.structures`` (with the errors against the scenario's true cylinders
        on a simulated session) and an alert. Any role may ask, since it changes nothing; one
        measurement at a time (``Session.measuring``)."""
        check_role(role)
        self._queue.put(MeasureStructures())
