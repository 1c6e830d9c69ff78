"""The session's loop: one thread drives a vehicle and the Autonomy, applies the commands queued
by the UIs, keeps the pace and publishes snapshots. See :mod:`console.session` for what crosses
threads and which collaborator does what; the loop owns them all and hands them what they need,
and what they have to say comes back to it as return values.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from console.chunks import ChunkBook
from console.session.alerts import Alert, AlertLog, Notice, RepeatFold, event_notice
from console.session.autonomy_api import (
    autonomy_view,
    current_mission,
    floor_below,
    follow_or_hold,
    inflated_layer,
    recording_snapshot,
    registration_in_force,
    registration_view,
    resume_from_snapshot,
    set_mission,
    start_autonomy,
    turn_in_place,
)
from console.session.commands import (
    ApplyConfig,
    ApplyOverrides,
    Arm,
    AttachRecorder,
    Command,
    CommandQueue,
    Commands,
    EmergencyStop,
    Engage,
    MeasureStructures,
    Reset,
    Seek,
    SetHeading,
    SetMission,
    SetSpeed,
    Settings,
    SetVehicleMode,
    Step,
    StopRecording,
    SwitchScenario,
)
from console.session.live import REAL_TIME, live_view
from console.session.pacing import Pacer, TickTimes, check_speed
from console.session.recording import RecordingControl
from console.session.replay import SEEK_SLICE_S, ReplayControl
from console.session.series import PlotSeries
from console.session.snapshot import FLOOR_RADIUS_M, InflatedLayer, RunView, Snapshot, build_snapshot
from console.session.structures import StructureFit
from console.workspace import Workspace
from core.config import Config
from core.geometry import quat_from_euler
from core.types import AutonomyEvent, ConfigChange, Mission, Odometry, SonarFrame, VehicleEvent
from core.vehicle import Vehicle

__all__ = ["Session"]

logger = logging.getLogger(__name__)

MAX_FAILED_TICKS = 5
"""Steps that may fail in a row before the loop pauses itself (each is reported)."""


def _default_vehicle(scenario: Any, config: Config, seed: int | None) -> Vehicle:
    from sim.simulator import Simulator

    return Simulator(scenario, config=config, seed=seed)


PENDING_GARBAGE_S = 60.0
"""How long [s] the loop stays unfrozen, collecting every few seconds, while release_garbage's
``pending`` check says something dropped is still held."""


class Session:
    """One vehicle, one Autonomy, one loop thread. See :mod:`console.session`.

    ``scenario``: a :class:`sim.scenario.Scenario` (the world, the start, the mission);
    ``config``: the starting config (default: the scenario's, with its mission tolerance);
    ``vehicle_factory(scenario, config, seed) -> Vehicle``: the source (default: the simulator);
    ``speed``: a real-time factor (0 = paused, ``math.inf`` = as fast as possible);
    ``view_rate_hz``: snapshots per second of wall time (at most);
    ``scenario_loader(name_or_path)``: loads a scenario for a switch (default
    :func:`sim.scenario.load_scenario`);
    ``replay``: a :class:`console.replay.ReplayInfo` to play instead (:meth:`from_recording`
    opens one);
    ``workspace``: the folder the pilot's files are read from and written to (a
    :class:`console.workspace.Workspace` or a folder name; default ``out``, made on the first
    write); ``allowed_scenarios``: scenario names or files the operator gave, which a switch may
    load from wherever they are (any other file must be in the workspace);
    ``live_vehicle``: a :class:`core.io.live.LiveVehicle` to drive instead of a simulator (opened
    by the caller, closed by :meth:`close`, never rebuilt; the scenario gives the mission and the
    world box; see :mod:`console.session.live` for the rules).

    The UIs give commands through :attr:`commands` (:class:`console.session.commands.Commands`).
    """

    def __init__(
        self,
        scenario: Any,
        *,
        config: Config | None = None,
        seed: int | None = None,
        vehicle_factory: Callable[..., Vehicle] | None = None,
        speed: float = 1.0,
        view_rate_hz: float = 10.0,
        chunk_book: ChunkBook | None = None,
        scenario_loader: Callable[[str], Any] | None = None,
        replay: Any = None,
        workspace: Workspace | str | os.PathLike[str] = "out",
        allowed_scenarios: tuple[str, ...] = (),
        live_vehicle: Any = None,
    ):
        if not 0.0 < float(view_rate_hz) <= 60.0:
            raise ValueError(f"view_rate_hz: must be in (0, 60], got {view_rate_hz}")
        check_speed(speed)
        if live_vehicle is not None:
            if replay is not None or vehicle_factory is not None:
                raise ValueError("live_vehicle: a live session takes no replay and no vehicle_factory")
            if speed != 1.0:
                raise ValueError(f"speed: {REAL_TIME}: only 1x, got {speed:g}x")
        self._live = live_vehicle
        self.replay = replay
        if replay is not None:
            scenario = replay.scenario if scenario is None else scenario
            config = replay.config if config is None else config
            vehicle_factory = vehicle_factory or (lambda _scenario, _config, _seed: replay.vehicle())
        self.seed = seed
        self._vehicle_factory = vehicle_factory or _default_vehicle
        self.view_rate_hz = float(view_rate_hz)
        self.chunks = chunk_book or ChunkBook()
        self.speed = float(speed)
        self._settings = Settings(scenario, (config or scenario.mission_config()).validate())
        self._replay = None if replay is None else ReplayControl(replay)
        self._rec = RecordingControl()
        self._fit = StructureFit()
        self._alerts = AlertLog()
        self._folds = RepeatFold()
        self._pacer = Pacer()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._refreeze_at: float | None = None  # monotonic [s]: when the loop next refreezes (release_garbage)
        self._refreeze_deadline = math.inf
        self._garbage_pending: Callable[[], bool] | None = None  # release_garbage's check (see there)
        self._unfrozen_since: float | None = None  # monotonic [s]: the loop stays unfrozen while pending
        self._commands = CommandQueue(self._wake)
        self.workspace = workspace if isinstance(workspace, Workspace) else Workspace(workspace)
        self.commands = Commands(
            self._settings,
            self._commands,
            recording=self._rec,
            replay=self._replay,
            scenario_loader=scenario_loader,
            workspace=self.workspace,
            allowed_scenarios=allowed_scenarios,
            live=live_vehicle,
        )
        self._thread: threading.Thread | None = None
        self._snapshot: Snapshot | None = None
        self._snapshot_cond = threading.Condition()
        self._seq = 0
        self._step_requests = 0
        self._ticks = TickTimes()
        # [ms] of each tick (the last 100 000) and when each ended (time.perf_counter): the loop
        # thread appends to these; another thread reads tick_stats() (a copy under a lock) instead
        self.tick_ms = self._ticks.ms
        self.tick_wall_s = self._ticks.wall_s
        self.errors: list[str] = []
        self._failed_ticks = 0
        self.scenario_generation = 0
        self.structures: dict | None = None  # the last structure measurement (the loop sets and clears it)
        self.structures_version = 0
        self._build()

    @classmethod
    def from_recording(cls, path: Any, *, ros_topics: Any = None, **kw: Any) -> Session:
        """A session playing ``path`` (a tiltscan recording or a ROS 2 bag); a file that cannot
        be played raises :class:`core.io.schemas.RecordingError` naming it."""
        from console.replay import open_replay

        return cls(None, replay=open_replay(path, ros_topics=ros_topics), **kw)

    # -- what the UIs read (any thread) --------------------------------------------------------

    @property
    def scenario(self) -> Any:
        return self._settings.scenario

    @property
    def live(self) -> Any:
        """The live vehicle this session drives (:class:`core.io.live.LiveVehicle`), or None."""
        return self._live

    @property
    def config(self) -> Config:
        """The config in force as the UIs see it (a command's change at once, before the loop applies it)."""
        return self._settings.config

    @property
    def config_version(self) -> int:
        return self._settings.config_version

    @property
    def waypoints_m(self) -> np.ndarray:
        """The mission's waypoints (K, 3) [m] in W, as the UIs see them."""
        return self._settings.waypoints_m

    @property
    def mission_version(self) -> int:
        return self._settings.mission_version

    @property
    def run_view(self) -> RunView:
        """What the loop keeps of the current run for the views (the last frame, its frontier, the
        plan, the path). Written by the loop thread only: other threads read snapshots instead."""
        return self._run_view

    @property
    def recorder(self) -> Any:
        """The recorder the loop writes to, or None."""
        return self._rec.recorder

    @property
    def last_recording(self) -> dict | None:
        """The status of the last recording closed (path, bytes, messages, seconds, complete)."""
        return self._rec.last

    @property
    def seeks_completed(self) -> int:
        """Replay: how many seeks reached their target."""
        return 0 if self._replay is None else self._replay.seeks_completed

    @property
    def measuring(self) -> bool:
        """A structure fit runs, or its result has not yet been taken by the loop."""
        return self._fit.pending

    @property
    def dt_s(self) -> float:
        return 1.0 / self.autonomy.config.mpc.rate_hz

    def alerts_since(self, cursor: int) -> tuple[list[Alert], int]:
        return self._alerts.since(cursor)

    @property
    def snapshot(self) -> Snapshot | None:
        return self._snapshot

    def wait_snapshot(self, after_seq: int, timeout_s: float) -> Snapshot | None:
        """The newest snapshot with ``seq > after_seq``, waiting up to ``timeout_s``; else None."""
        with self._snapshot_cond:
            self._snapshot_cond.wait_for(
                lambda: self._snapshot is not None and self._snapshot.seq > after_seq, timeout_s
            )
            snap = self._snapshot
        return snap if snap is not None and snap.seq > after_seq else None

    # -- construction ----------------------------------------------------------------------

    def _build(self) -> None:
        """A fresh vehicle and Autonomy on the current scenario and config (start or reset). A
        live vehicle is kept (its links stay up) and disengaged: only the Autonomy is new."""
        old = getattr(self, "vehicle", None)
        if old is not None:
            if self._rec.active:  # the run it records ends here
                self._close_recording("the session was reset", final_map=self.autonomy.cloud)
            if self._live is None:
                old.close()
            else:  # a new Autonomy must be engaged again by the pilot
                self._live.disengage("autonomy off: the session was reset by the pilot")
        st, replay = self._settings, self._replay
        if replay is not None:
            st.config = replay.start_config()
            st.config_version += 1
        if self._live is not None:
            self.vehicle: Vehicle = self._live
        else:
            self.vehicle = self._vehicle_factory(st.scenario, st.config, self.seed)
        self.autonomy, st.waypoints_m = start_autonomy(
            st.config, st.scenario, replaying=replay is not None, recorded=None if replay is None else replay.mission
        )
        if replay is not None:  # a recording begun in the middle of a session starts from its snapshot
            resume_from_snapshot(self.autonomy, replay.snapshot)
        st.mission_version += 1
        self.scenario_generation += 1
        if self.structures is not None:  # measured on the map just cleared
            self.structures = None
            self.structures_version += 1
        self.chunks.clear()
        if replay is not None and replay.snapshot is not None:
            self.chunks.rebuild(replay.snapshot.cloud)  # the map the recording starts with, as it was live
        self._run_view = RunView.starting_at(st.scenario.start_m)
        self._series = PlotSeries()
        self._ticks.restart_window()
        self._pacer.restart()
        self._last_publish_wall = -math.inf

    # -- applying the commands (loop thread) ---------------------------------------------------

    def apply_commands(self) -> None:
        """Apply the queued commands now, in the order they came. The loop thread does this at
        the start of every pass; call it yourself only on a session whose thread is not started
        (a test or a benchmark driving :meth:`tick`). A command that fails is reported (in
        :attr:`errors` and as an alert) and the next one applied."""
        self._apply_queued(closing=False)

    def _apply_queued(self, *, closing: bool) -> None:
        while (command := self._commands.take()) is not None:
            if closing and not command.on_close:
                continue
            try:
                self._apply(command)
            except Exception as exc:  # a command must not kill the loop; say what failed
                self.errors.append(f"{type(exc).__name__}: {exc}")
                logger.exception("command %s failed", type(command).__name__)
                self._alert(Notice("error", "Command failed", str(exc)))

    def _apply(self, command: Command) -> None:
        match command:
            case SetSpeed(speed=speed):
                self.speed = speed
                self._pacer.restart()
            case Step():
                self._step_requests += 1
            case ApplyConfig(config=config):
                self._apply_config(config)
            case ApplyOverrides(overrides=overrides) if self._replay is not None:
                self._replay.add_overrides(overrides)
                self._apply_config(self._replay.with_overrides(self.autonomy.config))
            case SetMission(waypoints_m=wps, keep_progress=keep):
                follow_or_hold(self.autonomy, wps, self.scenario.start_m, keep_progress=keep)
                self._mission_changed()
            case SetHeading(yaw_rad=yaw_rad):
                if turn_in_place(self.autonomy, yaw_rad):
                    self._mission_changed()
                else:
                    self._alert(Notice("warning", "Heading", "only while holding station: clear the waypoints first"))
            case Arm():
                self._live.arm(True)
                self._alert(Notice("info", "Arming", "asked the vehicle to arm"))
            case SetVehicleMode(name=name):
                self._live.set_mode(name)
                self._alert(Notice("info", "Vehicle mode", f"asked the vehicle for {name}"))
            case Engage():
                self._apply_engage()
            case EmergencyStop(engaged=engaged):
                self.autonomy.stop(engaged)
                detail = "engaged by the pilot" if engaged else "released by the pilot"
                self._rec.write(AutonomyEvent(self.vehicle.time_s, "emergency_stop", detail, active=engaged))
                if engaged:
                    body = "holding position" if self._live is None else "neutral sticks, autonomy off"
                else:
                    body = "the mission resumes" if self._live is None else "autonomy stays off: engage it again"
                self._alert(
                    Notice("error" if engaged else "info", "Emergency stop" if engaged else "Stop released", body)
                )
            case Reset():
                self._apply_reset()
            case SwitchScenario(scenario=scenario, config=config):
                self._settings.scenario = scenario
                self._settings.config = config
                self._settings.config_version += 1
                self._apply_reset()
            case MeasureStructures():
                self._apply_measure()
            case Seek(t_s=t_s) if self._replay is not None:
                self._replay.begin_seek(t_s, now_s=self.vehicle.time_s)
            case AttachRecorder(recorder=recorder, path=path):
                if self._rec.active:  # two toggles raced: the first one records, this one closes
                    self._alert(self._rec.refuse(recorder))
                else:
                    t = self.vehicle.time_s
                    self._alert(
                        self._rec.attach(
                            recorder,
                            path,
                            t_s=t,
                            config=self.config,
                            mission=current_mission(self.autonomy, t),
                            snapshot=recording_snapshot(self.autonomy, t),
                        )
                    )
                    self._start_raw_recording(path)
            case StopRecording():
                self._close_recording(None, final_map=self.autonomy.cloud)
            case _:
                raise TypeError(f"session: cannot apply {command!r}")

    def _close_recording(self, reason: str | None, **kw: Any) -> None:
        """Close the recording (its alert), and a live vehicle's raw streams beside it."""
        self._alert(self._rec.close(reason, **kw))
        if self._live is not None:
            try:
                self._live.stop_raw_recording()
            except Exception as exc:  # the MCAP is closed; say what happened to the raw files
                logger.exception("the raw streams did not close")
                self._alert(Notice("error", "Raw streams", f"did not close: {type(exc).__name__}: {exc}"))

    def _start_raw_recording(self, path: Any) -> None:
        """A live vehicle records its raw streams beside the recording: BASE.oculus (the sonar's
        messages, Oculus log format) and BASE.tlog (MAVLink both ways)."""
        if self._live is None or path is None or not self._rec.active:
            return
        try:
            paths = self._live.start_raw_recording(os.fspath(path).removesuffix(".mcap"))
        except Exception as exc:
            logger.exception("the raw streams did not start")
            self._alert(Notice("error", "Raw streams", f"not recorded: {type(exc).__name__}: {exc}"))
            return
        names = ", ".join(os.path.basename(p) for p in paths.values())
        self._alert(Notice("info", "Raw streams", f"recording {names} beside the MCAP"))

    def _apply_engage(self) -> None:
        from console.live_run import live_mpc_bounds
        from core.io.live import LiveError

        if self.autonomy.emergency_stop:
            self._alert(Notice("warning", "Engage refused", "the emergency stop is engaged: release it first"))
            return
        blockers = self._live.engage_blockers()
        if blockers:
            self._alert(Notice("warning", "Engage refused", "cannot engage autonomy: " + "; ".join(blockers)))
            return
        # the NMPC plans with the force the sticks can ask at the vehicle's pilot gain (as a live run)
        in_force = self._settings.config  # the UIs' config: the last applied, or still to be
        narrowed = live_mpc_bounds(in_force, self._live.force_limits())
        if narrowed.mpc != in_force.mpc:
            self._settings.config = narrowed
            self._settings.config_version += 1
            self._apply_config(narrowed)
            gain = self._live.mavlink.pilot_gain
            self._alert(
                Notice("info", "NMPC bounds", f"force bounds narrowed to the sticks' reach at pilot gain {gain:.2f}")
            )
        try:
            self._live.engage()
        except LiveError as exc:
            self._alert(Notice("warning", "Engage refused", str(exc)))

    def _apply_config(self, config: Config) -> None:
        old = self.autonomy.config
        self.autonomy.set_config(config)
        if config.odometry != old.odometry and hasattr(self.vehicle, "set_odometry"):
            self.vehicle.set_odometry(config.odometry)
        if self._live is not None:  # the sonar's fire settings, the link's timeouts and calibration
            self._live.set_config(config)
        self._rec.write_config(config, t_s=self.vehicle.time_s)

    def _mission_changed(self) -> None:
        if self._rec.active:
            self._rec.write(current_mission(self.autonomy, self.vehicle.time_s))

    def _apply_reset(self) -> None:
        if self._replay is not None:
            self._replay.cancel_seek()
        self._build()
        if self.replay is not None:
            what = "replay from the start"
        elif self._live is not None:
            what = "mission anew, autonomy off (engage it again)"
        else:
            what = "vehicle at its start"
        self._alert(Notice("info", "Reset", f"{self.scenario.name}: {what}, map cleared"))

    def _apply_measure(self) -> None:
        if self._fit.running:
            self._alert(Notice("warning", "Structures", "a measurement is still running"))
            return
        from core.perception.structures import seen_from_options
        from sim.scenario import truth_cylinders

        cloud = self.autonomy.cloud()  # a copy: the map goes on
        truth = truth_cylinders(self.scenario) if self.replay is None else []
        sonar = self.autonomy.config.sonar
        options = seen_from_options(  # each point as seen from its origin, where the map knows it
            cloud,
            beam_width_rad=math.radians(sonar.beam_width_deg),
            vfov_rad=math.radians(sonar.vfov_deg),
            hfov_rad=math.radians(sonar.hfov_deg),
        )
        self._alert(
            self._fit.start(
                cloud.points_m,
                t_s=self.vehicle.time_s,
                truth=truth,
                generation=self.scenario_generation,
                options=options,
            )
        )

    def _collect_structures(self) -> None:
        """Take the outcome of a fit that ended: a result for the map in force, and its alert."""
        for outcome in self._fit.collect():
            if outcome.result is not None:
                if outcome.generation != self.scenario_generation:  # a reset or a new scenario came in between
                    continue
                self.structures = outcome.result
                self.structures_version += 1
            self._alert(outcome.notice)

    def _on_recorded_control(self, message: Any) -> None:
        """Replay: a ConfigChange or Mission recorded during the run, at its place in the stream."""
        st = self._settings
        if isinstance(message, ConfigChange) and self._replay is not None:
            st.config = self._replay.recorded_config(message)
            st.config_version += 1
            self.autonomy.set_config(st.config)
        elif isinstance(message, Mission):
            set_mission(self.autonomy, message)
            wps = message.waypoints_m
            st.waypoints_m = np.zeros((0, 3)) if wps is None else np.array(wps, dtype=float)
            st.mission_version += 1

    def _alert(self, notice: Notice | None) -> None:
        if notice is not None:
            self._alerts.add(notice, t_s=self.vehicle.time_s)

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
        stuck = False
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():  # a tick that does not end: the file still gets closed, last
                stuck = True
                self.errors.append("close: the session loop did not stop within 10 s")
                logger.error("the session loop did not stop within 10 s; closing the recording regardless")
            self._thread = None
        self._apply_queued(closing=True)  # a recording started or stopped just before
        # the map ends the recording, unless a stuck tick may still be changing it
        self._close_recording("the console stopped", final_map=None if stuck else self.autonomy.cloud)
        self.vehicle.close()
        self._fit.close()
        gc.unfreeze()  # the loop froze the setup's objects; a closed session's may be collected

    def release_garbage(
        self, *, quiet_s: float = 2.0, within_s: float = 10.0, pending: Callable[[], bool] | None = None
    ) -> None:
        """Ask the loop to collect what became garbage among the objects it froze (any thread).

        The loop freezes every object alive when it starts (:func:`core.timing.freeze_long_lived`),
        and a frozen cycle is never collected. A console client's panel is such a cycle (its
        controls' callbacks refer to it), and it may have been alive at that moment. So whoever
        drops such objects calls this; once no call has come for ``quiet_s`` seconds (and at the
        latest ``within_s`` seconds after the first one) the loop unfreezes, collects and freezes
        again: one full collection, in the loop's thread, per burst of calls.

        ``pending`` (called in the loop's thread after that collection) says whether something
        dropped is still alive, because its last holder has not let go yet (viser tears a client
        down in its own threads, after the disconnect callback that called this). Freezing it then
        would keep it forever, so while ``pending()`` is true the loop stays unfrozen and collects
        again every ``quiet_s`` seconds, for at most :data:`PENDING_GARBAGE_S`."""
        now = time.monotonic()
        if pending is not None:
            self._garbage_pending = pending
        if self._refreeze_at is None:
            self._refreeze_deadline = now + within_s
        self._refreeze_at = min(now + quiet_s, self._refreeze_deadline)
        self._wake.set()

    def _refreeze_if_due(self, *, quiet_s: float = 2.0) -> None:
        at = self._refreeze_at
        now = time.monotonic()
        if at is None or now < at:
            return
        from core.timing import freeze_long_lived

        self._refreeze_at = None
        gc.unfreeze()
        gc.collect()
        pending = self._garbage_pending
        if self._unfrozen_since is None:
            self._unfrozen_since = now
        try:
            still = pending is not None and pending()
        except Exception:  # a check that fails counts as garbage still to come
            logger.exception("release_garbage's pending check failed")
            still = True
        if still and now - self._unfrozen_since < PENDING_GARBAGE_S:
            self._refreeze_at = now + quiet_s  # look again; meanwhile nothing is frozen
            self._refreeze_deadline = math.inf
            return
        self._garbage_pending = None
        self._unfrozen_since = None
        freeze_long_lived()

    def _run(self) -> None:
        from core.timing import freeze_long_lived

        freeze_long_lived()  # the scenario, the world, the preloaded map: not rescanned every few seconds
        while not self._stop.is_set():
            self._refreeze_if_due()
            self.apply_commands()
            if self._replay is not None and self._replay.seeking:
                self._seek_slice(self._replay)
                continue
            paused = self.speed == 0.0
            if self.vehicle.finished or (paused and self._step_requests == 0):
                self._collect_structures()
                self._publish(force=False)
                self._wake.wait(0.05)
                self._wake.clear()
                self._pacer.restart()
                continue
            if paused:
                self._step_requests -= 1
            if not self._guarded_tick():
                continue
            if paused:
                self._publish(force=True)
                continue
            self._publish(force=False)
            if math.isfinite(self.speed) and self._live is None:  # a live vehicle's step keeps real time itself
                self._pace()

    def _guarded_tick(self) -> bool:
        """:meth:`tick`, with a failure reported instead of ending the loop thread (the console's
        views, its e-stop and its recording must outlive a broken step). After
        :data:`MAX_FAILED_TICKS` failures in a row the loop pauses, saying why. False: it failed."""
        try:
            self.tick()
        except Exception as exc:
            self._failed_ticks += 1
            self.errors.append(f"tick: {type(exc).__name__}: {exc}")
            logger.exception("the loop's tick failed (%d in a row)", self._failed_ticks)
            if self._live is not None:  # the Autonomy's thrust cannot be trusted: neutral at once
                try:
                    self._live.disengage(f"autonomy off: the loop's step failed ({type(exc).__name__})")
                except Exception:
                    logger.exception("the live vehicle could not be disengaged")
            if self._failed_ticks >= MAX_FAILED_TICKS:
                if self._live is None:
                    self.speed = 0.0
                    title = "Loop paused"
                else:  # a live vehicle is not paused: its watchdogs and the pilot's actions go on
                    title = "Loop failing"
                self._alert(
                    Notice(
                        "error",
                        title,
                        f"{self._failed_ticks} steps failed in a row, the last with {type(exc).__name__}: {exc}",
                    )
                )
                self._failed_ticks = 0
            else:
                self._alert(Notice("error", "Step failed", f"{type(exc).__name__}: {exc}"))
            self._publish(force=True)
            self._wake.wait(0.2)
            self._wake.clear()
            return False
        self._failed_ticks = 0
        return True

    def _pace(self) -> None:
        target = self._pacer.deadline(time.perf_counter(), self.vehicle.time_s, self.speed)
        if target is None:  # far behind: paced from now on
            return
        while not self._stop.is_set():
            remaining = target - time.perf_counter()
            if remaining <= 0.0:
                return
            if self._wake.wait(remaining):
                self._wake.clear()
                if not self._commands.empty():
                    self.apply_commands()
                    if self._pacer.restarted:  # the speed changed (or a reset): pace from now
                        return

    def _seek_slice(self, replay: ReplayControl) -> None:
        """Run toward the seek target for one slice of wall time (the loop takes commands and
        publishes between slices)."""
        if replay.seek_goes_back(self.vehicle.time_s):  # the map is cumulative: start again
            self._build()

        def reached() -> bool:
            return replay.seek_reached(self.vehicle.time_s, finished=self.vehicle.finished)

        end = time.perf_counter() + SEEK_SLICE_S
        while not reached() and time.perf_counter() < end:
            self.tick()
        if reached():
            replay.seek_done()
            self.chunks.rebuild(self.autonomy.cloud())  # the map at the target, as one drawing
            self._pacer.restart()  # pace from here
            self._publish(force=True)
        else:
            self._publish(force=False)

    def tick(self) -> None:
        """One control period: the vehicle advances ``dt_s``, the Autonomy takes every message.
        Called by the loop thread (or directly, by tests and benchmarks, without the thread)."""
        from core.autonomy import step_closed_loop

        t_wall0 = time.perf_counter()
        cpu0 = time.thread_time()
        stages: dict[str, float] = {}
        self._collect_structures()
        dt = self.dt_s
        recording = self._rec.current
        controls = self._on_recorded_control if self._replay is not None else None
        run = self._run_view
        odometry_m = None  # the last odometry message's position, uncorrected
        for message, out in step_closed_loop(self.vehicle, self.autonomy, dt, recorder=recording, on_control=controls):
            run.on_step(message, out)
            for name, ms in out.timings_ms.items():
                stages[name] = stages.get(name, 0.0) + ms
            if isinstance(message, Odometry):
                odometry_m = message.pose.position_m
            if isinstance(message, VehicleEvent):  # a live vehicle's statustext, link, sonar, autonomy, ...
                self._alert(event_notice(message))
            if isinstance(message, SonarFrame):
                self.chunks.add(out.cloud_delta, t_s=message.t_s, removed=out.map_removed)
            if out.trajectory is not None:
                run.on_trajectory(out.trajectory, out.guides_m or ())
            for e in out.events:
                self._alert(self._folds.admit(e, event_notice(e)))
        t = self.vehicle.time_s
        if self.chunks.needs_rebuild() or (self._replay is not None and self.vehicle.finished):
            # at the end of a replay the drawn cloud is made the map exactly (the deltas drawn
            # include points the outlier filter removed later)
            self.chunks.rebuild(self.autonomy.cloud())
        else:
            self.chunks.flush(t_s=t)
        truth_fn = getattr(self.vehicle, "truth", None)
        truth = None if truth_fn is None else truth_fn().state
        a = self.autonomy
        if registration_in_force(a):
            if odometry_m is not None and a.state is not None:
                run.registered_at(odometry_m, a.state[0:3])
        elif run.corrected_path:
            run.registered_at(None, None)
        run.moved_to(truth[0:3] if truth is not None else (None if a.state is None else a.state[0:3]))
        if self._series.due(t):
            self._series.sample(
                t,
                thrust=a.last_thrust,
                estimate=a.state,
                trajectory=a.trajectory,
                hold_m=a.mission.hold_m,
                truth=truth,
                tilt_rad=run.tilt_rad,
            )
        self._ticks.add(t_wall0, time.perf_counter(), t, cpu_ms=1e3 * (time.thread_time() - cpu0), stages_ms=stages)
        if self._rec.failed:
            self._close_recording(None)

    # -- snapshots -------------------------------------------------------------------------------

    def publish(self) -> None:
        """Build a snapshot now and put it in the slot. The loop does this itself (at most
        ``view_rate_hz`` times a second); for a session driven by :meth:`tick` without its thread."""
        self._publish(force=True)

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
        """Vehicle seconds per wall second over the last 50 ticks."""
        return self._ticks.realtime_factor()

    def _make_snapshot(self, wall: float) -> Snapshot:
        self._seq += 1
        t = self.vehicle.time_s
        truth_fn = getattr(self.vehicle, "truth", None)
        truth = truth_fn() if truth_fn is not None else None
        world = getattr(self.vehicle, "world", None)
        if truth is not None and world is not None:
            self._run_view.clearance_m = world.clearance_m(truth.state[0:3], quat_from_euler(*truth.state[3:6]))
        st, replay = self._settings, self._replay
        shown = truth.state if truth is not None else self.autonomy.state
        floor_z = inflated = None
        if shown is not None:  # what the planner's map holds below and around the pose drawn
            floor_z = floor_below(self.autonomy, shown[0:3], radius_m=FLOOR_RADIUS_M)
            inflated = InflatedLayer(*inflated_layer(self.autonomy, float(shown[2])), z_m=float(shown[2]))
        return build_snapshot(
            seq=self._seq,
            wall_s=wall,
            t_s=t,
            speed=self.speed,
            realtime_factor=self.realtime_factor(),
            tick_ms=self._ticks.last_ms,
            sonar_spec=self.vehicle.sonar_spec,
            truth=truth,
            autonomy=autonomy_view(
                self.autonomy, frontier=self._run_view.frontier, prediction=self._run_view.prediction
            ),
            run=self._run_view,
            series=self._series.arrays(),
            waypoints_m=st.waypoints_m,
            mission_version=st.mission_version,
            points=self.chunks.drawn_points + self.chunks.pending_points,
            config=st.config,
            config_version=st.config_version,
            scenario_name=st.scenario.name,
            scenario_generation=self.scenario_generation,
            finished=bool(self.vehicle.finished),
            replay=None if replay is None else replay.status(),
            seek=None if replay is None else replay.seek_status(t),
            recording=self._rec.status(),
            last_recording=self._rec.last,
            structures=self.structures,
            structures_version=self.structures_version,
            floor_z_m=floor_z,
            inflated=inflated,
            live=None if self._live is None else live_view(self._live, now_s=t),
            registration=registration_view(self.autonomy),
        )

    def tick_stats(self, *, since_wall_s: float = -math.inf, until_wall_s: float = math.inf) -> dict:
        """min / median / max [ms] of the ticks that ended in the wall-time window, and how many
        took longer than one real-time period (dt / speed). Safe from any thread while the loop
        runs (the command line reads it on Ctrl-C)."""
        budget = 1e3 * self.dt_s / (self.speed if 0.0 < self.speed < math.inf else 1.0)
        return self._ticks.stats(budget_ms=budget, since_wall_s=since_wall_s, until_wall_s=until_wall_s)
