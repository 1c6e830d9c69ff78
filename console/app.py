"""``tiltscan console``: the session and its views in the browser (viser).

Threads: the session's loop (steps the vehicle and the Autonomy); one publisher thread here,
which takes the newest snapshot and pushes the views (viser only queues messages; its own event
loop sends them, so neither thread waits for a browser); viser's threads run the controls'
callbacks, which only check and queue commands on the session.

Shared by every client (``server.gui`` / ``server.scene``): the status, the sonar fan, the plots
and the scene. Per client (``client.gui``): the controls, disabled for observers; the pilot role
is unlocked with the passcode, and every command is checked again in the session by role.
On a replay session the controls add a timeline (the time, play/pause, a seek slider over the
recording's span) and the ones that act on a live vehicle are disabled; on a live session a
"Record" toggle records it to an MCAP file.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

from console.access import Access, AccessError
from console.session import DEFAULT_SPEED, SPEEDS, Session
from console.session.replay import replay_fixed
from console.ui.alerts import AlertHistory
from console.ui.controls import TUNABLES, config_value, control_spec
from console.ui.estop import STRIP_ORDER, EmergencyStop, add_sticky_style
from console.ui.legend import legend_html
from console.ui.panels import Plots, status_markdown, structures_markdown
from console.ui.readouts import readouts_html
from console.ui.scene import SceneView
from console.ui.sonar import PALETTES, render_fan
from core.config import ConfigError

__all__ = ["ConsoleApp"]

logger = logging.getLogger(__name__)

_PLOT_PERIOD_S = 0.5  # plots re-send their whole window: 2 Hz is plenty for a 30 s window
_INFLATION_PERIOD_S = 1.0  # the inflated-cells layer follows the map and the depth at 1 Hz
_TIMELINE_PERIOD_S = 0.25  # the seek slider follows the replay's time at 4 Hz
_SLIDER_HANDS_OFF_S = 1.5  # ... but not while (or just after) the client moves it


def _fixed_in_replay(path: str) -> bool:
    return replay_fixed(path.partition("[")[0])


class ClientPanel:
    """One client's controls and role."""

    def __init__(self, app: ConsoleApp, client):
        self.app = app
        self.client = client
        self.role = app.access.initial_role()
        self.controls: dict[str, object] = {}
        self.pilot_only: list = []
        self.live_only: list = []  # disabled on a replay, whatever the role
        self._touched_slider = -math.inf
        self._play_speed = 1.0
        gui = client.gui
        s = app.session
        self.role_md = gui.add_markdown(self._role_text(), order=-36)
        if app.access.needs_passcode:
            with gui.add_folder("Pilot", order=-35):
                self.passcode = gui.add_text("passcode", "", hint="the console's passcode unlocks the pilot role")
                self.unlock = gui.add_button("Unlock pilot", icon=None)
                self.unlock.on_click(lambda e: self._unlock())
        self.stop = EmergencyStop(
            gui,
            on_stop=lambda: self._do(lambda r: s.commands.emergency_stop(True, role=r)),
            on_release=lambda: self._do(lambda r: s.commands.emergency_stop(False, role=r)),
        )
        self.estop, self.release = self.stop.handles
        self.stop.show(s.snapshot is not None and s.snapshot.emergency_stop)  # the publisher keeps it so
        current = next((k for k, v in SPEEDS.items() if v == s.speed), DEFAULT_SPEED)
        self.speed = gui.add_dropdown(
            "speed",
            tuple(SPEEDS),
            initial_value=current,
            order=14,
            hint="pause, 1x, 2x, 5x real time, or as fast as the machine allows",
        )
        self.speed.on_update(self._on_speed)
        self.step = gui.add_button("Step (one control tick)", order=15)
        self.step.on_click(
            lambda e: self._do(lambda r: (s.commands.set_speed(0.0, role=r), s.commands.step_once(role=r)))
        )
        self.pilot_only += [self.estop, self.release, self.speed, self.step]
        self.live_only += [self.estop, self.release]
        self.timeline = self.play = self.time_md = None
        if s.replay is not None:
            r = s.replay
            with gui.add_folder("Replay", order=9, expand_by_default=True):
                self.time_md = gui.add_markdown(self._time_text(s.vehicle.time_s, None))
                self.play = gui.add_button("Play / pause", hint="pause, or play at the speed chosen below (1x if none)")
                self.play.on_click(lambda e: self._do(self._toggle_play))
                self.timeline = gui.add_slider(
                    "time [s]",
                    0.0,
                    max(round(r.duration_s, 1), 0.1),
                    0.1,
                    0.0,
                    hint=f"seek in {r.path.name}: the map is rebuilt up to there as fast as possible",
                )
                self.timeline.on_update(self._on_seek)
            self.pilot_only += [self.play, self.timeline]
        else:
            with gui.add_folder("Recording", order=16, expand_by_default=False):
                self.record_path = gui.add_text(
                    "recording file", "", hint="an .mcap file; empty: out/recordings/<scenario>-<time>.mcap"
                )
                self.record = gui.add_checkbox(
                    "Record", s.recorder is not None, hint="record this session to the file (MCAP) until unticked"
                )
                self.record.on_update(self._on_record)
            self.pilot_only += [self.record_path, self.record]
        folders = {}
        for t in TUNABLES:
            spec = control_spec(s.config, t)
            if spec["folder"] not in folders:
                folders[spec["folder"]] = gui.add_folder(
                    spec["folder"], order=20 + len(folders), expand_by_default=spec["folder"] == "Perception"
                )
            with folders[spec["folder"]]:
                self.controls[t.path] = self._make_control(gui, spec)
            if _fixed_in_replay(t.path):
                self.live_only.append(self.controls[t.path])
        with gui.add_folder("View", order=40):
            self.palette = gui.add_dropdown("sonar palette", PALETTES, initial_value=app.view["palette"])
            self.gain = gui.add_slider("display gain", 0.2, 5.0, 0.1, app.view["gain"])
            self.contrast = gui.add_slider("display contrast (gamma)", 0.3, 3.0, 0.05, app.view["contrast"])
            self.truth = gui.add_checkbox("true obstacles", app.scene.show_truth)
            self.inflated = gui.add_checkbox(
                "inflated occupancy",
                app.scene.show_inflated,
                hint="the planner's inflated cells at the vehicle's depth: where it keeps out of "
                "(planner.inflation_m from the obstacles the map holds)",
            )
            for name, h in (("palette", self.palette), ("gain", self.gain), ("contrast", self.contrast)):
                h.on_update(lambda e, name=name, h=h: self._on_view(e, name, h.value))
            self.truth.on_update(lambda e: self._on_view(e, "truth", self.truth.value))
            self.inflated.on_update(lambda e: self._on_view(e, "inflated", self.inflated.value))
            self.pilot_only += [self.palette, self.gain, self.contrast, self.truth, self.inflated]
        with gui.add_folder("Mission", order=41, expand_by_default=False):
            self.click_mode = gui.add_dropdown(
                "click in 3D",
                ("off", "add waypoint", "move nearest"),
                initial_value="off",
                hint="a click in the scene adds a waypoint, or moves the nearest, at the depth below",
            )
            self.click_depth = gui.add_number(
                "click depth z [m]", -4.0, min=-s.scenario.floor_depth_m, max=0.0, step=0.1
            )
            self.clear = gui.add_button("Clear waypoints (hold here)")
            self.clear.on_click(lambda e: self._do(lambda r: s.commands.set_waypoints([], role=r)))
            start_heading = s.scenario.start_yaw_deg
            self.heading = gui.add_number(
                "hold heading [deg]",
                start_heading,
                min=-180.0,
                max=360.0,
                step=1.0,
                hint="while holding station: turn in place to this yaw (counter-clockwise from +x)",
            )
            self.heading.on_update(self._on_heading)
            self.pilot_only += [self.click_mode, self.click_depth, self.clear, self.heading]
            self.live_only += [self.click_mode, self.click_depth, self.clear, self.heading]
        with gui.add_folder("Scenario", order=42, expand_by_default=False):
            self.scenario = gui.add_dropdown("scenario", app.scenario_choices, initial_value=app.scenario_choices[0])
            self.switch = gui.add_button("Load scenario")
            self.switch.on_click(lambda e: self._do(lambda r: s.commands.switch_scenario(self.scenario.value, role=r)))
            self.reset = gui.add_button("Reset")
            self.reset.on_click(lambda e: self._do(lambda r: s.commands.reset(role=r)))
            self.save_path = gui.add_text("config file", "out/console_config.toml")
            self.save = gui.add_button("Save config")
            self.save.on_click(
                lambda e: self._do(lambda r: self._saved(s.commands.save_config(self.save_path.value, role=r)))
            )
            self.pilot_only += [self.scenario, self.switch, self.reset, self.save_path, self.save]
            self.live_only += [self.scenario, self.switch]
        with gui.add_folder("Structures", order=43, expand_by_default=True):
            self.measure = gui.add_button(
                "Measure piers",
                hint="fit vertical cylinders to the map as it is now (the paper's Table 2); "
                "the fits are drawn in the scene",
            )
            self.measure.on_click(lambda e: self._do(lambda r: s.commands.measure_structures(role=r)))
            self.structures_md = gui.add_markdown(structures_markdown(s.structures))
        self.pilot_only += list(self.controls.values())
        self._apply_role()

    def _make_control(self, gui, spec):
        kind, label, hint, value = spec["kind"], spec["label"], spec["hint"], spec["value"]
        if kind == "checkbox":
            h = gui.add_checkbox(label, value, hint=hint)
        elif kind == "dropdown":
            h = gui.add_dropdown(label, spec["choices"], initial_value=value, hint=hint)
        elif kind == "slider":
            h = gui.add_slider(label, spec["lo"], spec["hi"], spec["step"], value, hint=hint)
        else:
            h = gui.add_number(label, value, min=spec["lo"], max=spec["hi"], step=spec["step"], hint=hint)
        h.on_update(lambda e, path=spec["path"], h=h: self._on_param(e, path, h))
        return h

    # -- role ------------------------------------------------------------------------------------

    def _role_text(self) -> str:
        return (
            f"**{self.role}** · {'controls unlocked' if self.role == 'pilot' else 'watching: controls are read-only'}"
        )

    def _apply_role(self) -> None:
        replay = self.app.session.replay is not None
        for h in self.pilot_only:
            h.disabled = self.role != "pilot" or (replay and any(h is x for x in self.live_only))
        self.role_md.content = self._role_text()

    def _unlock(self) -> None:
        self.role = self.app.access.unlock(self.passcode.value)
        self.passcode.value = ""
        self._apply_role()
        if self.role == "pilot":
            self.client.add_notification("Pilot", "controls unlocked", auto_close_seconds=3.0, color="green")
        else:
            self.client.add_notification("Wrong passcode", "still an observer", auto_close_seconds=4.0, color="red")

    # -- callbacks (viser's threads) -------------------------------------------------------------

    def _do(self, fn) -> bool:
        try:
            fn(self.role)
            return True
        except AccessError as exc:
            self.client.add_notification("Not allowed", str(exc), auto_close_seconds=4.0, color="red")
        except (ConfigError, ValueError, OSError) as exc:
            self.client.add_notification("Refused", str(exc), auto_close_seconds=6.0, color="red")
        return False

    def _saved(self, path: Path) -> None:
        self.client.add_notification("Config saved", str(path), auto_close_seconds=4.0, color="green")

    def _on_param(self, event, path: str, handle) -> None:
        if event.client is None:  # our own sync from the session's config: nothing to apply
            return
        if not self._do(lambda r: self.app.session.commands.set_param(path, handle.value, role=r)):
            handle.value = config_value(self.app.session.config, path)  # show what is in force

    def _time_text(self, t_s: float, seek) -> str:
        r = self.app.session.replay
        now = max(0.0, t_s - r.t0_s)
        text = f"**{now:.1f} s** of {r.duration_s:.1f} s"
        if seek is not None:
            text += f" · seeking to {seek['target_s'] - r.t0_s:.1f} s ({100.0 * seek['progress']:.0f} %)"
        return text

    def show_time(self, snap) -> None:
        """The replay's time in the timeline (the publisher calls this a few times a second)."""
        if self.timeline is None:
            return
        self.time_md.content = self._time_text(snap.t_s, snap.seek)
        if snap.seek is None and time.monotonic() - self._touched_slider > _SLIDER_HANDS_OFF_S:
            value = round(min(max(snap.t_s - snap.replay["t0_s"], 0.0), self.timeline.max), 1)
            if abs(self.timeline.value - value) >= 0.05:
                self.timeline.value = value

    def _on_seek(self, event) -> None:
        if event.client is None:  # our own follow of the replay's time
            return
        self._touched_slider = time.monotonic()
        s = self.app.session
        self._do(lambda r: s.commands.seek(min(s.replay.t0_s + float(self.timeline.value), s.replay.t1_s), role=r))

    def _toggle_play(self, role: str) -> None:
        s = self.app.session
        if s.speed == 0.0:
            chosen = SPEEDS.get(self.speed.value, 0.0)
            s.commands.set_speed(chosen if chosen > 0.0 else self._play_speed, role=role)
        else:
            self._play_speed = s.speed
            s.commands.set_speed(0.0, role=role)

    def _on_record(self, event) -> None:
        if event.client is None:  # our own sync from the session's state
            return
        s = self.app.session
        if self.record.value:
            if self._do(
                lambda r: self._recording_to(s.commands.start_recording(self.record_path.value.strip() or None, role=r))
            ):
                return
            self.record.value = False  # refused: show that nothing records
        else:
            self._do(lambda r: s.commands.stop_recording(role=r))

    def _recording_to(self, path: Path) -> None:
        self.client.add_notification("Recording", f"to {path}", auto_close_seconds=4.0, color="green")

    def sync_recording(self, recording: bool) -> None:
        if self.app.session.replay is None and self.record.value != recording:
            self.record.value = recording

    def _on_heading(self, event) -> None:
        if event.client is None:
            return
        self._do(lambda r: self.app.session.commands.set_hold_heading(float(self.heading.value), role=r))

    def _on_speed(self, event) -> None:
        if event.client is None:
            return
        s = self.app.session
        self._do(lambda r: s.commands.set_speed(SPEEDS[self.speed.value], role=r))

    def _on_view(self, event, name: str, value) -> None:
        if event.client is None:
            return
        if self.role != "pilot":
            self.client.add_notification(
                "Not allowed", "view settings: needs the pilot role", auto_close_seconds=4.0, color="red"
            )
            return
        self.app.set_view(name, value)

    def on_click(self, event) -> None:
        mode = self.click_mode.value
        if mode == "off" or event.ray_origin is None:
            return
        o, d = np.array(event.ray_origin), np.array(event.ray_direction)
        z = float(self.click_depth.value)
        if abs(d[2]) < 1e-6 or (z - o[2]) / d[2] <= 0.0:
            self.client.add_notification(
                "Click", "the ray does not meet the plane at that depth", auto_close_seconds=3.0
            )
            return
        p = o + d * (z - o[2]) / d[2]
        s = self.app.session
        if mode == "add waypoint":
            self._do(lambda r: s.commands.add_waypoint(p, role=r))
        else:
            wps = s.waypoints_m
            if not len(wps):
                self._do(lambda r: s.commands.add_waypoint(p, role=r))
            else:
                i = int(np.argmin(np.linalg.norm(wps[:, :2] - p[:2], axis=1)))
                self._do(lambda r: s.commands.move_waypoint(i, p, role=r))

    def show_structures(self, structures: dict | None) -> None:
        self.structures_md.content = structures_markdown(structures)

    def sync(self, config, view) -> None:
        """Show the config in force (every client's controls follow any pilot's change)."""
        for path, h in self.controls.items():
            value = config_value(config, path)
            if h.value != value:
                h.value = value
        for name, h in (("palette", self.palette), ("gain", self.gain), ("contrast", self.contrast)):
            if h.value != view[name]:
                h.value = view[name]
        speed = next((k for k, v in SPEEDS.items() if v == self.app.session.speed), None)
        if speed is not None and self.speed.value != speed:
            self.speed.value = speed
        if self.truth.value != self.app.scene.show_truth:
            self.truth.value = self.app.scene.show_truth
        if self.inflated.value != self.app.scene.show_inflated:
            self.inflated.value = self.app.scene.show_inflated


GIL_SWITCH_INTERVAL_S = 0.001


class ConsoleApp:
    """The viser server, the shared views, one :class:`ClientPanel` per client and the publisher."""

    def __init__(
        self,
        session: Session,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        passcode: str | None = None,
        scenario_choices: tuple[str, ...] | None = None,
    ):
        import viser

        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: must be an integer in 0..65535, got {port!r}")
        self.access = Access(host=host, passcode=passcode)  # refuses a public host without a passcode
        self.session = session
        if scenario_choices is None:
            from sim.scenario import list_scenarios

            names = list_scenarios()
            scenario_choices = tuple(
                dict.fromkeys([session.scenario.name, *names] if session.scenario.name in names else names)
            )
        self.scenario_choices = tuple(scenario_choices)
        self.view = {"palette": "copper", "gain": 1.0, "contrast": 1.0}
        self._view_version = 0
        self.server = viser.ViserServer(host=host, port=port, label="tiltscan", verbose=False)
        self.host, self.port = host, self.server.get_port()
        self.server.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=True)
        gui = self.server.gui
        # the top of the panel: the e-stop (each client's, kept in view) and the pilot's strip
        # (its state and the readouts), then the status (console.ui.estop)
        add_sticky_style(gui)
        self.readouts = gui.add_html(readouts_html(None), order=STRIP_ORDER)
        self.status = gui.add_markdown("connecting to the session...", order=0)
        with gui.add_folder("Alerts", order=0.5, expand_by_default=True):
            self.alert_history = AlertHistory(gui)
        self.sonar = gui.add_image(
            np.zeros((64, 64, 3), np.uint8), label="sonar", format="jpeg", jpeg_quality=70, order=1
        )
        with gui.add_folder("Plots", order=2, expand_by_default=True):
            self.plots = Plots(gui)
        with gui.add_folder("Legend", order=3, expand_by_default=True):
            self.legend = gui.add_html(legend_html(session.scenario.floor_depth_m))
        sx, sy, _ = session.scenario.world_size_m
        self.server.initial_camera.position = (-0.55 * sx, -0.9 * sy, 0.6 * max(sx, sy))
        self.server.initial_camera.look_at = (0.0, 0.0, -session.scenario.floor_depth_m / 2)
        self.scene = SceneView(self.server)
        self.scene.build_world(session.scenario, session.config)
        self._panels: dict[int, ClientPanel] = {}
        self._lock = threading.Lock()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.server.scene.on_click()(self._on_click)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.pushes = 0
        self.push_ms: list[float] = []
        self.points_sent = 0
        self.errors: list[str] = []

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # -- clients ---------------------------------------------------------------------------------

    def _on_connect(self, client) -> None:
        panel = ClientPanel(self, client)
        with self._lock:
            self._panels[client.client_id] = panel

    def _on_disconnect(self, client) -> None:
        with self._lock:
            self._panels.pop(client.client_id, None)

    def panels(self) -> list[ClientPanel]:
        with self._lock:
            return list(self._panels.values())

    def _on_click(self, event) -> None:
        with self._lock:
            panel = self._panels.get(event.client_id)
        if panel is not None:
            panel.on_click(event)

    def set_view(self, name: str, value) -> None:
        if name == "truth":
            self.scene.set_truth_visible(bool(value))
        elif name == "inflated":
            self.scene.set_inflation_visible(bool(value))
        else:
            self.view[name] = value
        self._view_version += 1

    # -- publishing -----------------------------------------------------------------------------

    def start(self) -> None:
        # The loop, this module's publisher and viser's server threads share one interpreter: a
        # 1 ms GIL switch interval (Python's default is 5 ms) gives the loop thread the lock back
        # sooner after a view thread took it, which cut the slowest loop ticks by about a third
        # with a 200k-point map and a browser on the same two cores.
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self.session.start()
        self._thread = threading.Thread(target=self._publish_loop, name="tiltscan-views", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.session.close()
        self.server.stop()

    def _publish_loop(self) -> None:
        seq = 0
        last_plot = last_inflation = -math.inf
        last_frame = None
        alert_cursor = 0
        config_version = -1
        view_version = -1
        speed = None
        last_timeline = -math.inf
        recording = None
        seeking = False
        structures_version = 0
        scenario_generation = self.session.scenario_generation
        while not self._stop.is_set():
            snap = self.session.wait_snapshot(seq, 0.25)
            if snap is None:
                continue
            seq = snap.seq
            t0 = time.perf_counter()
            try:
                if snap.scenario_generation != scenario_generation:
                    scenario_generation = snap.scenario_generation
                    self.scene.build_world(self.session.scenario, snap.config)
                    last_frame = None
                    for p in self.panels():
                        p.heading.value = self.session.scenario.start_yaw_deg
                    self.legend.content = legend_html(self.session.scenario.floor_depth_m)
                    last_inflation = -math.inf
                self.status.content = status_markdown(snap)
                self.readouts.content = readouts_html(snap)
                if snap.fan_image is not None and (
                    snap.fan_image is not last_frame or self._view_version != view_version
                ):
                    last_frame = snap.fan_image
                    self.sonar.image = render_fan(
                        snap.fan_image,
                        snap.sonar_spec,
                        frontier_px=snap.frontier_px,
                        palette=self.view["palette"],
                        gain=self.view["gain"],
                        contrast=self.view["contrast"],
                    )
                self.points_sent += self.scene.update(snap, self.session.chunks)
                if t0 - last_plot >= _PLOT_PERIOD_S:
                    last_plot = t0
                    self.plots.update(snap)
                if t0 - last_inflation >= _INFLATION_PERIOD_S:
                    last_inflation = t0
                    self.scene.show_inflation(snap.inflated)
                alerts, alert_cursor = self.session.alerts_since(alert_cursor)
                self.alert_history.add(alerts)
                panels = self.panels()
                for p in panels:  # each client's buttons say the state (nothing is sent unless it changed)
                    p.stop.show(snap.emergency_stop)
                for a in alerts[-5:]:
                    color = {"error": "red", "warning": "yellow"}.get(a.level, "blue")
                    for p in panels:
                        p.client.add_notification(
                            f"{a.title} ({a.t_s:.1f} s)", a.body, auto_close_seconds=6.0, color=color
                        )
                if snap.replay is not None and (
                    t0 - last_timeline >= _TIMELINE_PERIOD_S or (snap.seek is None and seeking)
                ):
                    last_timeline = t0
                    for p in panels:
                        p.show_time(snap)
                seeking = snap.seek is not None
                if snap.structures_version != structures_version:
                    structures_version = snap.structures_version
                    self.scene.draw_structures(snap.structures)
                    for p in panels:
                        p.show_structures(snap.structures)
                if (snap.recording is not None) != recording:
                    recording = snap.recording is not None
                    for p in panels:
                        p.sync_recording(recording)
                if (snap.config_version, self._view_version, snap.speed) != (config_version, view_version, speed):
                    config_version, view_version, speed = snap.config_version, self._view_version, snap.speed
                    for p in panels:
                        p.sync(self.session.config, self.view)
            except Exception as exc:  # a view that fails must not stop the others; say so once per kind
                msg = f"{type(exc).__name__}: {exc}"
                if msg not in self.errors:
                    self.errors.append(msg)
                    logger.exception("a view failed (later failures of this kind are counted, not logged)")
            self.pushes += 1
            self.push_ms.append(1e3 * (time.perf_counter() - t0))
