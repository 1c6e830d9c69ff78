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

Every message a client sends passes :mod:`console.edge` first (a value of its input's type, or a
refusal naming the control), and at most ``max_clients`` connections are served. A client's
panel is freed when it leaves, however it leaves. The publisher draws each of its views
(:attr:`ConsoleApp.views`) behind its own error boundary.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import io
import logging
import math
import sys
import threading
import time
import warnings
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from console.access import Access, AccessError, peer_address
from console.edge import DEFAULT_MAX_CLIENTS, Edge
from console.gateway import Gateway, check_transport
from console.lod import LodSettings
from console.session import DEFAULT_SPEED, SPEEDS, Session
from console.session.pacing import speed_of_choice
from console.session.replay import replay_fixed
from console.ui.alerts import ALERT_TOASTS, AlertHistory, AlertToasts
from console.ui.controls import LIVE_TUNABLES, TUNABLES, config_value, control_spec
from console.ui.estop import STRIP_ORDER, EmergencyStop, add_sticky_style
from console.ui.legend import cloud_html, legend_html
from console.ui.live import CONFIRM_S, LIVE_ORDER, VehicleControls, live_markdown
from console.ui.panels import Plots, registration_markdown, status_markdown, structures_markdown
from console.ui.readouts import readouts_html
from console.ui.scene import SceneView
from console.ui.sonar import PALETTES, render_fan
from console.workspace import WorkspaceFileExists
from core.config import ConfigError

__all__ = ["VIEW_RANGES", "ConsoleApp", "check_view_setting"]

logger = logging.getLogger(__name__)

_PLOT_PERIOD_S = 0.5  # plots re-send their whole window: 2 Hz is plenty for a 30 s window
_INFLATION_PERIOD_S = 1.0  # the inflated-cells layer follows the map and the depth at 1 Hz
_TIMELINE_PERIOD_S = 0.25  # the seek slider follows the replay's time at 4 Hz
_SLIDER_HANDS_OFF_S = 1.5  # ... but not while (or just after) the client moves it
TUNABLES_PATHS = tuple(t.path for t in TUNABLES + LIVE_TUNABLES)


VIEW_RANGES: dict[str, tuple[float, float]] = {
    "gain": (0.2, 5.0),
    "contrast": (0.3, 3.0),
    "lod_radius_m": (0.0, 50.0),
    "lod_voxel_m": (0.05, 2.0),
}
"""The display settings' ranges (their sliders' ends): the sonar's gain and its contrast (gamma);
the cloud's level of detail: full detail within ``lod_radius_m`` [m] of the vehicle, one point
per voxel of ``lod_voxel_m`` [m] beyond (:class:`console.lod.LodSettings`)."""


def check_view_setting(name: object, value: object):
    """``value`` for the display setting ``name`` (palette, gain, contrast, lod_radius_m,
    lod_voxel_m, truth, inflated), or ValueError naming it: a palette of
    :data:`console.ui.sonar.PALETTES`, a gain, a contrast and the cloud's level of detail as
    finite numbers in :data:`VIEW_RANGES`, the true obstacles' toggle as true or false."""
    if name == "palette":
        if not isinstance(value, str) or value not in PALETTES:
            raise ValueError(f"sonar palette: must be one of {list(PALETTES)}, got {value!r}")
        return value
    if name in VIEW_RANGES:
        lo, hi = VIEW_RANGES[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"display {name}: must be a finite number, got {value!r}")
        if not lo <= value <= hi:
            raise ValueError(f"display {name}: must be in {lo} .. {hi}, got {value}")
        return float(value)
    if name in ("truth", "inflated"):
        if not isinstance(value, bool):
            label = "true obstacles" if name == "truth" else "inflated occupancy"
            raise ValueError(f"{label}: must be true or false, got {value!r}")
        return value
    raise ValueError(
        f"view: unknown setting {name!r} (known: palette, gain, contrast, lod_radius_m, lod_voxel_m, truth, inflated)"
    )


class ClientGone(Exception):
    """The client left while its panel was being built."""


def _fixed_in_replay(path: str) -> bool:
    return replay_fixed(path.partition("[")[0])


def _masked_input_style(handle) -> str:
    """A style rule that shows the characters of ``handle``'s text field as discs (viser's text
    field has no password mode). viser labels the field with ``<label for=UUID>`` three levels
    below the row that holds it and its input; only that row's input is masked."""
    return f'<style>*:has(> * > * > label[for="{handle._impl.uuid}"]) input {{ -webkit-text-security: disc; }}</style>'


class ClientPanel:
    """One client's controls and role."""

    _alive: ClassVar[weakref.WeakSet[ClientPanel]] = weakref.WeakSet()

    @classmethod
    def alive(cls) -> list[ClientPanel]:
        """Every panel not yet freed (a leak check; cheaper and safer than scanning the heap with
        ``gc.get_objects()``, whose strong references can break C code running in another thread)."""
        return list(cls._alive)

    def __init__(self, app: ConsoleApp, client):
        ClientPanel._alive.add(self)
        self.app = app
        self.client = client
        self.toasts = AlertToasts(client)  # the session's alerts, a few at a time
        self.role = app.access.initial_role()
        self.controls: dict[str, object] = {}
        self.pilot_only: list = []
        self.live_only: list = []  # disabled on a replay, whatever the role
        self.sim_only: list = []  # disabled on a live vehicle (it runs in real time), whatever the role
        self._touched_slider = -math.inf
        self._play_speed = 1.0
        gui = client.gui
        s = app.session
        self.role_md = gui.add_markdown(self._role_text(), order=-36)
        self.address = peer_address(app.server, client.client_id)
        if app.access.needs_passcode:
            with gui.add_folder("Pilot", order=-35):
                self.passcode = gui.add_text("passcode", "", hint="the console's passcode unlocks the pilot role")
                self.passcode_mask = gui.add_html(_masked_input_style(self.passcode))
                self.unlock = gui.add_button("Unlock pilot", icon=None)
                self.unlock.on_click(lambda e: self._unlock())
        self.stop = EmergencyStop(
            gui,
            on_stop=lambda: self._do(lambda r: s.commands.emergency_stop(True, role=r)),
            on_release=lambda: self._do(lambda r: s.commands.emergency_stop(False, role=r)),
            live=s.live is not None,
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
        self.sim_only += [self.speed, self.step]
        self.vehicle = None
        if s.live is not None:  # the pilot's actions on the live vehicle (console.ui.live)
            self.vehicle = VehicleControls(gui, commands=s.commands, do=self._do, window_s=app.confirm_s)
            self.pilot_only += self.vehicle.handles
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
                    "recording file",
                    "",
                    hint=f"an .mcap file in the workspace {s.workspace.root}; empty: recordings/<scenario>-<time>.mcap",
                )
                self.record_overwrite = gui.add_checkbox(
                    "overwrite recording", False, hint="replace the recording file if it exists (this once)"
                )
                self.record = gui.add_checkbox(
                    "Record", s.recorder is not None, hint="record this session to the file (MCAP) until unticked"
                )
                self.record.on_update(self._on_record)
                self.record_fsync = gui.add_checkbox(
                    "fsync each chunk",
                    s.commands.recording_fsync,
                    hint="force each closed chunk (about one a second) to the disk: a power cut loses only the last",
                )
                self.record_fsync.on_update(
                    lambda e: self._do(lambda r: s.commands.set_recording_fsync(self.record_fsync.value, role=r))
                )
            self.pilot_only += [self.record_path, self.record_overwrite, self.record, self.record_fsync]
        folders = {}
        for t in TUNABLES + (LIVE_TUNABLES if s.live is not None else ()):
            spec = control_spec(s.config, t)
            if spec["folder"] not in folders:
                folders[spec["folder"]] = gui.add_folder(
                    spec["folder"], order=20 + len(folders), expand_by_default=spec["folder"] == "Perception"
                )
            with folders[spec["folder"]]:
                self.controls[t.path] = self._make_control(gui, spec)
            if _fixed_in_replay(t.path):
                self.live_only.append(self.controls[t.path])
        with folders["Registration"]:  # the last registration, under its controls
            shown = app.registration_text
            self.registration_md = gui.add_markdown(
                registration_markdown(None if s.snapshot is None else s.snapshot.registration)
                if shown is None
                else shown
            )
        with gui.add_folder("View", order=40):
            self.palette = gui.add_dropdown("sonar palette", PALETTES, initial_value=app.view["palette"])
            self.gain = gui.add_slider("display gain", *VIEW_RANGES["gain"], 0.1, app.view["gain"])
            self.contrast = gui.add_slider(
                "display contrast (gamma)", *VIEW_RANGES["contrast"], 0.05, app.view["contrast"]
            )
            lod = app.scene.lod_settings
            self.lod_radius = gui.add_slider(
                "full detail within [m]",
                *VIEW_RANGES["lod_radius_m"],
                0.5,
                min(lod.full_radius_m, VIEW_RANGES["lod_radius_m"][1]),
                hint="the cloud is drawn whole within this distance of the vehicle, thinned beyond",
            )
            self.lod_voxel = gui.add_slider(
                "thinned cloud voxel [m]",
                *VIEW_RANGES["lod_voxel_m"],
                0.05,
                min(max(lod.voxel_m, VIEW_RANGES["lod_voxel_m"][0]), VIEW_RANGES["lod_voxel_m"][1]),
                hint="beyond the full-detail radius, one point of the map per voxel of this edge",
            )
            self.truth = gui.add_checkbox("true obstacles", app.scene.show_truth)
            self.inflated = gui.add_checkbox(
                "inflated occupancy",
                app.scene.show_inflated,
                hint="the planner's inflated cells at the vehicle's depth: where it keeps out of "
                "(planner.inflation_m from the obstacles the map holds)",
            )
            for name, h in (
                ("palette", self.palette),
                ("gain", self.gain),
                ("contrast", self.contrast),
                ("lod_radius_m", self.lod_radius),
                ("lod_voxel_m", self.lod_voxel),
            ):
                h.on_update(lambda e, name=name, h=h: self._on_view(e, name, h.value))
            self.truth.on_update(lambda e: self._on_view(e, "truth", self.truth.value))
            self.inflated.on_update(lambda e: self._on_view(e, "inflated", self.inflated.value))
            self.pilot_only += [
                self.palette,
                self.gain,
                self.contrast,
                self.lod_radius,
                self.lod_voxel,
                self.truth,
                self.inflated,
            ]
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
            start_heading = float(s.scenario.start_yaw_deg)  # a float control: it takes 45.5 as well as 45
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
            self.save_path = gui.add_text(
                "config file", "configs/console_config.toml", hint=f"a .toml file in the workspace {s.workspace.root}"
            )
            self.save_overwrite = gui.add_checkbox(
                "overwrite config", False, hint="replace the config file if it exists (this once)"
            )
            self.save = gui.add_button("Save config")
            self.save.on_click(
                lambda e: self._do(
                    lambda r: self._saved(
                        s.commands.save_config(self.save_path.value, role=r, overwrite=self.save_overwrite.value)
                    ),
                    confirm="tick 'overwrite config' and click Save config again to replace it",
                )
            )
            self.pilot_only += [self.scenario, self.switch, self.reset, self.save_path, self.save_overwrite, self.save]
            self.live_only += [self.scenario, self.switch]
            self.sim_only += [self.scenario, self.switch]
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
        if not self.app.connected(self.client):  # left meanwhile: stop building what nobody sees
            raise ClientGone(self.client.client_id)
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
        live = self.app.session.live is not None
        for h in self.pilot_only:
            h.disabled = (
                self.role != "pilot"
                or (replay and any(h is x for x in self.live_only))
                or (live and any(h is x for x in self.sim_only))
            )
        self.role_md.content = self._role_text()

    def _unlock(self) -> None:
        result = self.app.access.unlock(self.passcode.value, client=self.client.client_id, address=self.address)
        if result.compared:  # a refused attempt (a wait, a lockout) changes nothing
            self.role = result.role
        self._apply_role()
        self.passcode.value = ""
        if result.role == "pilot":
            self.client.add_notification("Pilot", result.message, auto_close_seconds=3.0, color="green")
        else:
            title = "Wrong passcode" if result.compared else "Not checked"
            self.client.add_notification(title, result.message, auto_close_seconds=6.0, color="red")

    # -- callbacks (viser's threads) -------------------------------------------------------------

    def _do(self, fn, *, confirm: str = "") -> bool:
        """``confirm``: how the pilot confirms replacing a file that exists (a command that writes one)."""
        try:
            fn(self.role)
            return True
        except AccessError as exc:
            self.client.add_notification("Not allowed", str(exc), auto_close_seconds=4.0, color="red")
        except WorkspaceFileExists as exc:
            self.client.add_notification(
                "File exists",
                f"{exc.name} exists already in the workspace: {confirm}",
                auto_close_seconds=10.0,
                color="yellow",
            )
        except (ConfigError, ValueError, OSError) as exc:
            self.client.add_notification("Refused", str(exc), auto_close_seconds=6.0, color="red")
        except Exception as exc:  # a bug, not a refusal: the log has the traceback, the pilot a message
            logger.exception("a control's command failed")
            self.client.add_notification("Failed", f"{type(exc).__name__}: {exc}", auto_close_seconds=8.0, color="red")
        return False

    def _saved(self, path: Path) -> None:
        self.save_overwrite.value = False  # a confirmation holds for one save
        self.client.add_notification("Config saved", str(path), auto_close_seconds=6.0, color="green")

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
            chosen = speed_of_choice(self.speed.value)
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
                lambda r: self._recording_to(
                    s.commands.start_recording(
                        self.record_path.value.strip() or None, role=r, overwrite=self.record_overwrite.value
                    )
                ),
                confirm="tick 'overwrite recording' and tick Record again to replace it",
            ):
                return
            self.record.value = False  # refused: show that nothing records
        else:
            self._do(lambda r: s.commands.stop_recording(role=r))

    def _recording_to(self, path: Path) -> None:
        self.record_overwrite.value = False  # a confirmation holds for one recording
        self.client.add_notification("Recording", f"to {path}", auto_close_seconds=4.0, color="green")

    def sync_recording(self, recording: bool) -> None:
        if self.app.session.replay is None and self.record.value != recording:
            self.record.value = recording

    def _on_heading(self, event) -> None:
        if event.client is None:
            return
        self._do(lambda r: self.app.session.commands.set_hold_heading(self.heading.value, role=r))

    def _on_speed(self, event) -> None:
        if event.client is None:
            return
        s = self.app.session
        self._do(lambda r: s.commands.set_speed(speed_of_choice(self.speed.value), role=r))

    def _on_view(self, event, name: str, value) -> None:
        if event.client is None:
            return
        if self.role != "pilot":
            self.client.add_notification(
                "Not allowed", "view settings: needs the pilot role", auto_close_seconds=4.0, color="red"
            )
            return
        if not self._do(lambda r: self.app.set_view(name, value)):
            self.app.resync_view()  # show what is in force

    def on_click(self, event) -> None:
        mode = self.click_mode.value
        if mode == "off" or event.ray_origin is None:
            return
        if not all(_is_ray(v) for v in (event.ray_origin, event.ray_direction)):
            self.client.add_notification(
                "Refused", "click: the ray must be 3 finite numbers each way", auto_close_seconds=4.0, color="red"
            )
            return
        o, d = np.array(event.ray_origin, dtype=float), np.array(event.ray_direction, dtype=float)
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

    def show_registration(self, text: str) -> None:
        if self.registration_md.content != text:
            self.registration_md.content = text

    def show_structures(self, structures: dict | None) -> None:
        self.structures_md.content = structures_markdown(structures)

    def sync(self, values: dict, view: dict, speed: str | None, truth: bool) -> None:
        """Show what is in force (every client's controls follow any pilot's change): ``values``
        the tunables' values by path, ``view`` the display settings, ``speed`` the speed's
        name (None: not one of the choices), ``truth`` the true obstacles' toggle. Computed once
        for every panel; a control is written only where it differs."""
        for path, h in self.controls.items():
            value = values[path]
            if h.value != value:
                h.value = value
        for name, h in (("palette", self.palette), ("gain", self.gain), ("contrast", self.contrast)):
            if h.value != view[name]:
                h.value = view[name]
        if speed is not None and self.speed.value != speed:
            self.speed.value = speed
        lod = self.app.scene.lod_settings
        for h, name, value in (
            (self.lod_radius, "lod_radius_m", lod.full_radius_m),
            (self.lod_voxel, "lod_voxel_m", lod.voxel_m),
        ):
            lo, hi = VIEW_RANGES[name]
            value = min(max(value, lo), hi)  # beyond the slider (inf: full detail everywhere): its end
            if h.value != value:
                h.value = value
        if self.truth.value != truth:
            self.truth.value = truth
        if self.inflated.value != self.app.scene.show_inflated:
            self.inflated.value = self.app.scene.show_inflated


def _is_ray(v) -> bool:
    return (
        isinstance(v, (list, tuple))
        and len(v) == 3
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    )


@dataclass
class _Published:
    """What the publisher has drawn so far (each view's cursor or version)."""

    last_plot: float = -math.inf
    last_inflation: float = -math.inf
    last_frame: object = None
    sonar_view_version: int = -1
    sonar_generation: int = -1
    scene_generation: int = -1
    alert_cursor: int = 0
    last_timeline: float = -math.inf
    seeking: bool = False
    structures_version: int = 0
    sync_generation: int = -1
    recording: bool | None = None
    synced: tuple = ()
    cloud_serial: int = -1


GIL_SWITCH_INTERVAL_S = 0.0001
"""The interpreter's switch interval while a console runs [s] (Python's default: 5 ms). Every time
the loop thread lets go of the interpreter lock (numpy's larger operations, each compiled kernel)
a busy view or server thread takes it, and the loop waits up to this long to get it back, tens of
times a tick: with one CPU-bound Python thread beside a session, the tick's median was 345 ms at
5 ms, 77 ms at 1 ms, 28.5 ms at 0.2 ms and 22 ms at 0.1 ms, against 12 ms alone."""


class ConsoleApp:
    """The viser server, the shared views, one :class:`ClientPanel` per client and the publisher.

    viser serves through a :class:`console.gateway.Gateway`: on the socket it binds (``port`` 0:
    any free port, :attr:`port` the real one; a busy port raises GatewayError naming it), with
    TLS when ``tls_cert`` and ``tls_key`` are given, and behind its Host and Origin checks
    (``allow_origins``: other origins let in). A passcode on a host that is not loopback needs
    TLS, or ``insecure=True``. ``confirm_s``: on a live vehicle, how long a first click on Arm,
    Set mode or Engage waits for the second that confirms it (:data:`console.ui.live.CONFIRM_S`).
    ``lod``: the cloud's level of detail in the 3D view (:class:`console.lod.LodSettings`; the
    View folder changes its radius and voxel)."""

    def __init__(
        self,
        session: Session,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        passcode: str | None = None,
        scenario_choices: tuple[str, ...] | None = None,
        tls_cert: str | Path | None = None,
        tls_key: str | Path | None = None,
        insecure: bool = False,
        allow_origins: tuple[str, ...] = (),
        max_clients: int = DEFAULT_MAX_CLIENTS,
        confirm_s: float = CONFIRM_S,
        lod: LodSettings | None = None,
    ):
        import viser
        import viser._messages as viser_messages

        from console.edge import check_max_clients

        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: must be an integer in 0..65535, got {port!r}")
        if not isinstance(insecure, bool):
            raise ValueError(f"insecure: expected a bool, got {insecure!r}")
        if lod is not None and not isinstance(lod, LodSettings):
            raise ValueError(f"lod: expected console.lod.LodSettings, got {type(lod).__name__}")
        check_max_clients(max_clients)
        if isinstance(confirm_s, bool) or not isinstance(confirm_s, (int, float)) or not 0.0 < confirm_s < math.inf:
            raise ValueError(f"confirm_s: must be a finite number of seconds > 0, got {confirm_s!r}")
        self.confirm_s = float(confirm_s)
        self.access = Access(host=host, passcode=passcode)  # refuses a public host without a passcode
        check_transport(host=host, passcode=self.access.needs_passcode, tls=tls_cert is not None, insecure=insecure)
        # the socket (a busy port is an error here), TLS, and the Host / Origin checks before viser
        self.gateway = Gateway(host=host, port=port, tls_cert=tls_cert, tls_key=tls_key, allow_origins=allow_origins)
        # A client that leaves while its panel is built gets a few writes before the panel stops
        # (ClientGone); viser warns of each kind once. Expected here, and nothing leaks.
        warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection", module=r"viser\.")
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
        server = None
        try:
            # viser prints a banner with http:// and ws:// URLs whatever the transport: the command
            # line prints the console's own URL instead
            with self.gateway.serving(), contextlib.redirect_stdout(io.StringIO()) as banner:
                server = viser.ViserServer(host=host, port=self.gateway.port, label="tiltscan", verbose=False)
            logger.debug("viser started: %s", " ".join(banner.getvalue().split()))
            if server.get_port() != self.gateway.port:
                raise RuntimeError(f"viser serves on port {server.get_port()}, not the gateway's {self.gateway.port}")
        except BaseException:
            if server is not None:
                server.stop()
            self.gateway.close()
            raise
        self.server = server
        self.host, self.port = host, self.server.get_port()
        # viser lets any client ask for a public share link (a tunnel through viser's servers,
        # around every check here): never for this console
        self.share_refusals = 0
        self.server._websock_server.unregister_handler(viser_messages.ShareUrlRequest)
        self.server._websock_server.register_handler(viser_messages.ShareUrlRequest, self._refuse_share)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=True)
        gui = self.server.gui
        # the top of the panel: the e-stop (each client's, kept in view) and the pilot's strip
        # (its state and the readouts), then the status (console.ui.estop)
        add_sticky_style(gui)
        self.readouts = gui.add_html(readouts_html(None), order=STRIP_ORDER)
        self.status = gui.add_markdown("connecting to the session...", order=0)
        self.live = None
        if session.live is not None:  # the live link's panel (console.ui.live), only on a live vehicle
            with gui.add_folder("Live link", order=LIVE_ORDER, expand_by_default=True):
                self.live = gui.add_markdown(live_markdown(None))
        self.view_errors = gui.add_markdown("", order=0.5, visible=False)  # a view that fails says so here
        with gui.add_folder("Alerts", order=0.5, expand_by_default=True):
            self.alert_history = AlertHistory(gui)
        self.sonar = gui.add_image(
            np.zeros((64, 64, 3), np.uint8), label="sonar", format="jpeg", jpeg_quality=70, order=1
        )
        with gui.add_folder("Plots", order=2, expand_by_default=True):
            self.plots = Plots(gui)
        with gui.add_folder("Legend", order=3, expand_by_default=True):
            self.legend = gui.add_html(legend_html(session.scenario.floor_depth_m))
            self.cloud_line = gui.add_html(cloud_html(None))
        sx, sy, _ = session.scenario.world_size_m
        self.server.initial_camera.position = (-0.55 * sx, -0.9 * sy, 0.6 * max(sx, sy))
        self.server.initial_camera.look_at = (0.0, 0.0, -session.scenario.floor_depth_m / 2)
        self.scene = SceneView(self.server, lod=lod)
        self.scene.build_world(session.scenario, session.config)
        self._panels: dict[int, ClientPanel] = {}
        self._lock = threading.Lock()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.server.scene.on_click()(self._on_click)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._switch_interval_before: float | None = None  # the interpreter's, while this console runs
        self.pushes = 0
        self.push_ms: collections.deque[float] = collections.deque(maxlen=100_000)
        self.view_ms: dict[str, collections.deque[float]] = {}  # [ms] of each view's draws (the last 10 000)
        self.points_sent = 0
        self.errors: list[str] = []  # each view's failure, once per kind
        self.failing: dict[str, str] = {}  # view -> its error, while it fails
        generation = session.scenario_generation  # the world above is this scenario's
        self._published = _Published(scene_generation=generation, sync_generation=generation)
        self._panels_version = 0  # counts the panels stored: a new one is synced with the others
        self.registration_text: str | None = None  # the registration readout last shown (None: not yet)
        self.views: list[tuple[str, Callable]] = [
            ("status", self._show_status),
            ("readouts", self._show_readouts),
            ("sonar", self._show_sonar),
            ("scene", self._show_scene),
            ("plots", self._show_plots),
            ("inflation", self._show_inflation),
            ("alerts", self._show_alerts),
            ("timeline", self._show_timeline),
            ("structures", self._show_structures),
            ("registration", self._show_registration),
            ("sync", self._show_sync),
        ]
        """(name, draw(snapshot, now_s)) in drawing order; each behind its own error boundary."""
        if self.live is not None:
            self.views.insert(2, ("live", self._show_live))
        # last: the guards wrap every handler viser and the views above have registered
        self.edge = Edge(self.server, max_clients=max_clients, on_refused=self._notify)

    @property
    def url(self) -> str:
        """Where to open the console: https with TLS; a wildcard bind (``0.0.0.0``, ``::``) gives
        the loopback address (from another machine, use this machine's address instead)."""
        host = {"": "127.0.0.1", "0.0.0.0": "127.0.0.1", "::": "::1"}.get(self.host, self.host)
        return f"{self.gateway.scheme}://{f'[{host}]' if ':' in host else host}:{self.port}"

    def _refuse_share(self, client_id, message) -> None:
        self.share_refusals += 1
        logger.warning("refused client %s's request for a public share link", client_id)

    # -- clients ---------------------------------------------------------------------------------

    def connected(self, client) -> bool:
        """True while viser counts ``client`` as connected."""
        return client.client_id in self.server.get_clients()

    def _on_connect(self, client) -> None:
        # viser's thread pool runs this and the disconnect callback: a client that leaves while
        # its panel is being built may have its disconnect run first. viser takes it out of its
        # clients before it runs the disconnect callbacks, so a panel is kept only if its client
        # is still connected when it is stored (under the lock the disconnect takes).
        if not self.edge.admitted(client.client_id):
            return  # refused at the door (over the limit)
        try:
            panel = ClientPanel(self, client)
        except ClientGone:
            self.session.release_garbage(pending=self._dropped_panels_alive)
            return
        except Exception:
            # viser wakes its per-client sender from this thread (an asyncio.Event set outside its
            # loop), which can fail while the client's connection is being torn down. For a client
            # that left, that is the same as ClientGone; for one still here, a bug to report.
            if self.connected(client):
                raise
            logger.debug("client %s left while its panel was built", client.client_id, exc_info=True)
            self.session.release_garbage(pending=self._dropped_panels_alive)
            return
        with self._lock:
            if self.connected(client):
                self._panels[client.client_id] = panel
                self._panels_version += 1
                return
        self.session.release_garbage(pending=self._dropped_panels_alive)

    def _on_disconnect(self, client) -> None:
        # A panel is a reference cycle (its controls' callbacks refer to it), and the session loop
        # may have frozen it out of the collector: the loop is asked to collect it.
        with self._lock:
            self._panels.pop(client.client_id, None)
        self.session.release_garbage(pending=self._dropped_panels_alive)

    def _dropped_panels_alive(self) -> bool:
        """True while a panel of this console that it no longer holds is still alive (the session
        loop's check before it freezes the heap again): viser may still be tearing its client down,
        or a panel is being built for a client that is leaving."""
        try:
            alive = [p for p in ClientPanel.alive() if p.app is self]
        except RuntimeError:  # the set changed while it was read (a panel built meanwhile)
            return True
        with self._lock:
            held = {id(p) for p in self._panels.values()}
        return any(id(p) not in held for p in alive)

    def _notify(self, client_id: int, title: str, body: str) -> None:
        """A notification to one client, if still connected (any thread)."""
        client = self.server.get_clients().get(client_id)
        if client is not None:
            client.add_notification(title, body, auto_close_seconds=6.0, color="red")

    def panels(self) -> list[ClientPanel]:
        with self._lock:
            return list(self._panels.values())

    def _on_click(self, event) -> None:
        with self._lock:
            panel = self._panels.get(event.client_id)
        if panel is not None:
            panel.on_click(event)

    def set_view(self, name: str, value) -> None:
        """Change a display setting for every client; ValueError naming it when the value is
        refused (:func:`check_view_setting`), before any view sees it."""
        value = check_view_setting(name, value)
        if name in ("lod_radius_m", "lod_voxel_m"):
            field = "full_radius_m" if name == "lod_radius_m" else "voxel_m"
            self.scene.set_lod(dataclasses.replace(self.scene.lod_settings, **{field: value}))
        elif name == "truth":
            self.scene.set_truth_visible(value)
        elif name == "inflated":
            self.scene.set_inflation_visible(value)
        else:
            self.view[name] = value
        self._view_version += 1

    def resync_view(self) -> None:
        """Show the display settings in force again on every client's controls (after a refusal)."""
        self._view_version += 1

    # -- publishing -----------------------------------------------------------------------------

    def start(self) -> None:
        # The loop, this module's publisher and viser's server threads share one interpreter: a
        # short switch interval gives the loop thread the lock back soon after a view or server
        # thread took it (GIL_SWITCH_INTERVAL_S); the process's own value comes back at close()
        if self._switch_interval_before is None:
            self._switch_interval_before = sys.getswitchinterval()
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
        if self._switch_interval_before is not None:
            sys.setswitchinterval(self._switch_interval_before)
            self._switch_interval_before = None

    def _publish_loop(self) -> None:
        seq = 0
        while not self._stop.is_set():
            snap = self.session.wait_snapshot(seq, 0.25)
            if snap is None:
                continue
            seq = snap.seq
            t0 = time.perf_counter()
            try:
                self.publish(snap, t0)
            except Exception:  # publish() bounds each view; this is a bug in the bounds themselves
                logger.exception("the publisher failed; it goes on with the next snapshot")
            self.pushes += 1
            self.push_ms.append(1e3 * (time.perf_counter() - t0))

    def publish(self, snap, now_s: float) -> None:
        """Draw every view from ``snap`` (``now_s``: ``time.perf_counter``), each behind its own
        error boundary: a view that raises shows its error (the shared ``view_errors`` line, a
        notification to each client when it starts failing, the log once per kind of error) and
        the others go on; once it draws again, its line goes."""
        changed = False
        for name, draw in self.views:
            t0 = time.perf_counter()
            try:
                draw(snap, now_s)
            except Exception as exc:
                msg = f"{type(exc).__name__}: {exc}"
                if self.failing.get(name) == msg:
                    continue
                newly = name not in self.failing
                self.failing[name] = msg
                changed = True
                if f"{name}: {msg}" not in self.errors:
                    self.errors.append(f"{name}: {msg}")
                    logger.exception("the %s view failed (the others go on; shown once)", name)
                if not newly:  # still failing, another way: the error line says so, no new notification
                    continue
                for p in self.panels():
                    try:
                        p.client.add_notification(
                            f"The {name} view failed",
                            f"{msg} (the other views keep updating)",
                            auto_close_seconds=10.0,
                            color="red",
                        )
                    except Exception:  # a client leaving meanwhile: the others are still told
                        logger.debug("could not tell client %s", p.client.client_id, exc_info=True)
            else:
                if self.failing.pop(name, None) is not None:
                    changed = True
            finally:
                self.view_ms.setdefault(name, collections.deque(maxlen=10_000)).append(1e3 * (time.perf_counter() - t0))
        if changed:
            self.view_errors.content = "  \n".join(
                f"**{name} view failed** · {msg}" for name, msg in self.failing.items()
            )
            self.view_errors.visible = bool(self.failing)

    # -- the views (the publisher's thread) ------------------------------------------------------

    def _show_status(self, snap, now_s: float) -> None:
        self.status.content = status_markdown(snap)

    def _show_readouts(self, snap, now_s: float) -> None:
        """The pilot's strip (depth, heading, speed, altitude) and each client's stop buttons,
        which say the stop's state (nothing is sent unless it changed)."""
        self.readouts.content = readouts_html(snap)
        for p in self.panels():
            p.stop.show(snap.emergency_stop)

    def _show_live(self, snap, now_s: float) -> None:
        """The live link's panel, and each client's confirmations that have run out."""
        content = live_markdown(snap.live)
        if self.live.content != content:
            self.live.content = content
        for p in self.panels():
            if p.vehicle is not None:
                p.vehicle.refresh()

    def _show_sonar(self, snap, now_s: float) -> None:
        pub = self._published
        if snap.scenario_generation != pub.sonar_generation:
            pub.sonar_generation, pub.last_frame = snap.scenario_generation, None
        if snap.fan_image is not None and (
            snap.fan_image is not pub.last_frame or self._view_version != pub.sonar_view_version
        ):
            pub.last_frame, pub.sonar_view_version = snap.fan_image, self._view_version
            self.sonar.image = render_fan(
                snap.fan_image,
                snap.sonar_spec,
                frontier_px=snap.frontier_px,
                palette=self.view["palette"],
                gain=self.view["gain"],
                contrast=self.view["contrast"],
            )

    def _show_scene(self, snap, now_s: float) -> None:
        pub = self._published
        if snap.scenario_generation != pub.scene_generation:
            pub.scene_generation = snap.scenario_generation
            self.scene.build_world(self.session.scenario, snap.config)
            self.legend.content = legend_html(self.session.scenario.floor_depth_m)
            pub.last_inflation = -math.inf
        self.points_sent += self.scene.update(snap, self.session.chunks)
        serial = self.scene.cloud_serial
        if serial != self._published.cloud_serial:  # after the cloud's nodes: a page that shows it has them
            self._published.cloud_serial = serial
            self.cloud_line.content = cloud_html(self.scene)

    def _show_plots(self, snap, now_s: float) -> None:
        if now_s - self._published.last_plot >= _PLOT_PERIOD_S:
            self._published.last_plot = now_s
            self.plots.update(snap)

    def _show_inflation(self, snap, now_s: float) -> None:
        if now_s - self._published.last_inflation >= _INFLATION_PERIOD_S:
            self._published.last_inflation = now_s
            self.scene.show_inflation(snap.inflated)

    def _show_alerts(self, snap, now_s: float) -> None:
        alerts, self._published.alert_cursor = self.session.alerts_since(self._published.alert_cursor)
        if not alerts:
            return
        self.alert_history.add(alerts)
        panels = self.panels()
        for a in alerts[-ALERT_TOASTS:]:  # a burst: its newest (all are in the history)
            color = {"error": "red", "warning": "yellow"}.get(a.level, "blue")
            for p in panels:
                p.toasts.show(f"{a.title} ({a.t_s:.1f} s)", a.body, auto_close_s=6.0, color=color)

    def _show_timeline(self, snap, now_s: float) -> None:
        pub = self._published
        if snap.replay is not None and (
            now_s - pub.last_timeline >= _TIMELINE_PERIOD_S or (snap.seek is None and pub.seeking)
        ):
            pub.last_timeline = now_s
            for p in self.panels():
                p.show_time(snap)
        pub.seeking = snap.seek is not None

    def _show_structures(self, snap, now_s: float) -> None:
        if snap.structures_version != self._published.structures_version:
            self.scene.draw_structures(snap.structures)
            for p in self.panels():
                p.show_structures(snap.structures)
            self._published.structures_version = snap.structures_version  # drawn: not before

    def _show_registration(self, snap, now_s: float) -> None:
        """The last registration's readout, in every client's Registration folder (sent when it changed)."""
        text = registration_markdown(snap.registration)
        self.registration_text = text
        for p in self.panels():  # a panel built meanwhile may show an older one
            p.show_registration(text)

    def _show_sync(self, snap, now_s: float) -> None:
        """Every client's controls follow what is in force: the config, the display settings,
        the speed, the recording toggle, and the hold heading after a scenario switch."""
        pub = self._published
        panels = self.panels()
        if snap.scenario_generation != pub.sync_generation:
            pub.sync_generation = snap.scenario_generation
            for p in panels:
                p.heading.value = float(self.session.scenario.start_yaw_deg)
        if (snap.recording is not None) != pub.recording:
            pub.recording = snap.recording is not None
            for p in panels:
                p.sync_recording(pub.recording)
        key = (snap.config_version, self._view_version, snap.speed, self._panels_version)
        if key != pub.synced:
            pub.synced = key
            config = self.session.config
            values = {path: config_value(config, path) for path in TUNABLES_PATHS}
            speed = next((k for k, v in SPEEDS.items() if v == self.session.speed), None)
            truth = self.scene.show_truth
            for p in panels:
                p.sync(values, self.view, speed, truth)
