"""The console's session: one loop, in one thread, drives a vehicle and the Autonomy.

The session owns a :class:`core.vehicle.Vehicle` (the simulator, a recording or a live
vehicle) and one :class:`core.autonomy.Autonomy`, and exchanges messages between them with
:func:`core.autonomy.step_closed_loop`, the same call the headless runner makes. It runs at real time times
a speed factor (paused, single step, 1x, 2x, 5x, or as fast as possible: :data:`SPEEDS`,
:data:`DEFAULT_SPEED` to start with).

What crosses threads, and how (the loop never waits for a browser):

- Commands (config changes, mission, e-stop, speed, reset) come from UI threads through
  ``session.commands``. Each is checked at once (a bad value raises ``ConfigError`` /
  ``ValueError`` to the caller naming the field; a caller without the pilot role gets
  ``AccessError``) and queued as a value; the loop applies the queue at the start of its next
  tick (:meth:`Session.apply_commands`), so the Autonomy is only ever touched by the loop thread.
- Views go out as a :class:`Snapshot`, built by the loop at most ``view_rate_hz`` times per
  second of wall time and left in one slot (:meth:`Session.wait_snapshot`); a slow reader just
  skips snapshots. Things that must not be skipped have their own logs with cursors: the cloud's
  chunks (:class:`console.chunks.ChunkBook`) and the alerts (:meth:`Session.alerts_since`).

The modules, each a collaborator the loop owns and hands what it needs; none calls back into the
loop, and what one has to say (an alert is a :class:`~console.session.alerts.Notice`) comes back
as a return value:

- ``loop``: :class:`Session`: the thread, pacing, the tick, applying the commands, publishing.
- ``commands``: the role-checked commands (:class:`~console.session.commands.Commands`), the
  command values they queue and the settings (scenario, config, mission) the UIs see.
- ``pacing``: the speed table (one source for the console and the command line) and the pace.
- ``replay``: with ``replay`` (a :class:`console.replay.ReplayInfo`, see
  :meth:`Session.from_recording`) the vehicle is the recording: the Autonomy starts from the
  recorded config and mission and applies the recorded changes where they happened, thrust goes
  nowhere, and ``commands.seek`` moves in time. The map is cumulative, so a seek rebuilds it:
  backwards, the session starts again from the recording's start; either way the loop then runs
  as fast as it can up to the target, in short slices between which it takes commands and
  publishes its progress. What makes no sense on a recording (waypoints, e-stop, scenario switch,
  the simulated vehicle's settings, recording) is refused with a message; perception, planner and
  control parameters can be changed, stay in force over recorded changes of the same fields, and
  a seek to the start re-runs with them.
- ``recording``: the record toggle. A recorder (any object with ``write(message)``,
  ``write_step(step_output)`` and ``write_config(config, *, t_s)``) can be attached with
  ``commands.attach_recorder``; it sees every message, every step output and every config and
  mission the loop applies. ``commands.start_recording`` / ``stop_recording`` open an MCAP file
  in the session's workspace (:class:`core.io.writer.Recorder`) in the caller's thread and have
  the loop close it, after the last message it got; a reset, a scenario switch or
  :meth:`Session.close` closes it too (a recording covers one run of one scenario).
- ``structures``: the structure fit (bridge piers), in a spawned child process.
- ``series``, ``snapshot``, ``alerts``: what the views draw and the alerts they show.
- ``autonomy_api``: what the session reads of the Autonomy beyond its step outputs, in one place.
- ``live``: with ``live_vehicle`` (a :class:`core.io.live.LiveVehicle`) the session drives a real
  ROV: kept over resets, in real time only, the pilot's arm / mode / engage / disengage and the
  e-stop on the vehicle, its events as alerts, its links' status in ``Snapshot.live``.

Every file a command names (a config saved, a recording, a scenario loaded) is in the session's
workspace (:class:`console.workspace.Workspace`, ``Session(workspace=...)``) or refused.

Nothing here imports viser: the views live in ``console/ui``. This package's top level imports
only the speed table: :class:`Session` and the rest load on first use, so that the command line
starts without loading the Autonomy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from console.session.pacing import DEFAULT_SPEED, SPEEDS

if TYPE_CHECKING:
    from console.session.alerts import Alert
    from console.session.commands import Commands
    from console.session.loop import Session
    from console.session.replay import REPLAY_FIXED
    from console.session.snapshot import Snapshot

__all__ = ["DEFAULT_SPEED", "REPLAY_FIXED", "SPEEDS", "Alert", "Commands", "Session", "Snapshot"]

_WHERE = {
    "Session": "loop",
    "Snapshot": "snapshot",
    "Alert": "alerts",
    "Commands": "commands",
    "REPLAY_FIXED": "replay",
}  # name -> the module that defines it


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
