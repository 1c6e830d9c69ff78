"""The console's record toggle: the recorder the loop writes to, guarded so that a write that
fails (a full disk) does not raise into the loop, and the file checks made when it is asked for
(the file is in the session's workspace, :mod:`console.workspace`).
A recording starts with the config, the mission and the session's start snapshot
(:mod:`core.io.snapshot`: it may start in the middle of a session) and, closed cleanly, ends with
the map as it is; ``fsync`` makes each closed chunk go to the disk.

The loop owns a :class:`RecordingControl` and hands it what it writes; what the control has to
say (started, stopped, failed) comes back as a :class:`console.session.alerts.Notice` for the
loop to record.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from console.session.alerts import Notice
from console.workspace import Workspace, WorkspaceError, WorkspaceFileExists
from core.config import Config
from core.io.snapshot import StartSnapshot
from core.types import Cloud, Mission

__all__ = ["GuardedRecorder", "RecordingControl", "check_recorder", "default_recording_name", "recording_file"]

logger = logging.getLogger(__name__)


def default_recording_name(scenario_name: str) -> str:
    """``recordings/<scenario>-<date>-<time>.mcap``, a name in the workspace."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = "".join(c if c.isalnum() or c in "-_" else "_" for c in scenario_name)
    return f"recordings/{name}-{stamp}.mcap"


def recording_file(path: Any, scenario_name: str, *, workspace: Workspace, overwrite: bool = False) -> Path:
    """The file a recording is to be written to, inside ``workspace``: ``path`` (a name relative
    to it), or :func:`default_recording_name`; checked (a ``.mcap`` file, not an existing one
    unless ``overwrite``), its folder made and the file created. A
    :class:`console.workspace.WorkspaceError` (a ValueError) names what is wrong."""
    if path not in (None, ""):
        return workspace.writing(path, kind="recording", overwrite=overwrite, what="record")
    stem = default_recording_name(scenario_name).removesuffix(".mcap")
    for n in range(1, 100):  # two recordings started in the same second: -2, -3, ...
        try:
            return workspace.writing(f"{stem}.mcap" if n == 1 else f"{stem}-{n}.mcap", kind="recording", what="record")
        except WorkspaceFileExists:
            continue
    raise WorkspaceError(f"record: {stem}.mcap and 98 more names like it exist already; give a file name")


def check_recorder(recorder: Any) -> None:
    """ValueError unless ``recorder`` has ``write``, ``write_step`` and ``write_config``."""
    for name in ("write", "write_step", "write_config"):
        if not callable(getattr(recorder, name, None)):
            raise ValueError(f"recorder: needs a callable {name}()")


class GuardedRecorder:
    """The recorder attached to the loop, as the loop sees it: a write that fails (a full disk)
    marks it failed instead of raising into the loop, which then closes it and says why."""

    def __init__(self, recorder: Any, *, path: Path | None, t_s: float):
        self.recorder = recorder
        self.path = path
        self.t0_s = float(t_s)
        self.t_s = float(t_s)
        self.error: str | None = None

    def _guard(self, fn: Any, *args: Any, **kw: Any) -> None:
        if self.error is not None:
            return
        try:
            fn(*args, **kw)
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            logger.exception("the recording failed; it stops here and the session goes on")

    def write(self, message: Any) -> None:
        self.t_s = max(self.t_s, float(getattr(message, "t_s", self.t_s)))
        self._guard(self.recorder.write, message)

    def write_step(self, out: Any) -> None:
        self._guard(self.recorder.write_step, out)

    def write_config(self, config: Config, *, t_s: float) -> None:
        self._guard(self.recorder.write_config, config, t_s=t_s)

    def write_optional(self, name: str, *args: Any, **kw: Any) -> None:
        """``recorder.<name>(...)`` when the recorder has it (``write_snapshot``, ``write_cloud``:
        a recorder given by a caller may have neither)."""
        fn = getattr(self.recorder, name, None)
        if callable(fn):
            self._guard(fn, *args, **kw)

    def status(self) -> dict:
        size = None
        if self.path is not None:
            try:
                size = self.path.stat().st_size
            except OSError:
                size = None
        return {
            "path": None if self.path is None else str(self.path),
            "bytes": size,
            "messages": getattr(self.recorder, "messages", None),
            "seconds": round(self.t_s - self.t0_s, 3),
            "fsync": getattr(self.recorder, "fsync", None),
        }

    def close(self) -> str | None:
        """Flush and close the file (recorders without ``close`` are left to their owner);
        returns what went wrong, if anything."""
        close = getattr(self.recorder, "close", None)
        if callable(close):
            try:
                close()
            except Exception as exc:
                self.error = self.error or f"{type(exc).__name__}: {exc}"
                logger.exception("closing the recording failed")
        return self.error


class RecordingControl:
    """The recording in progress (at most one) and the status of the last one closed. Used by the
    loop thread; :attr:`active`, :attr:`path` and :attr:`recorder` may be read from any thread."""

    def __init__(self) -> None:
        self.current: GuardedRecorder | None = None  # what the loop passes to step_closed_loop
        self.last: dict | None = None  # status() of the last recording closed, with "complete"
        self.fsync = False  # recordings force each closed chunk to the disk

    def set_fsync(self, on: bool) -> None:
        """fsync each closed chunk, from now on: the recordings started next and the one in
        progress (the recorder reads its ``fsync`` at each chunk)."""
        self.fsync = bool(on)
        recorder = self.recorder
        if recorder is not None and hasattr(recorder, "fsync"):
            recorder.fsync = self.fsync

    @property
    def active(self) -> bool:
        return self.current is not None

    @property
    def path(self) -> Path | None:
        rec = self.current
        return None if rec is None else rec.path

    @property
    def recorder(self) -> Any:
        """The recorder written to, or None."""
        rec = self.current
        return None if rec is None else rec.recorder

    @property
    def failed(self) -> bool:
        """The recording in progress had a write fail: close it."""
        rec = self.current
        return rec is not None and rec.error is not None

    def status(self) -> dict | None:
        """``{"path", "bytes", "messages", "seconds"}`` of the recording in progress, or None."""
        rec = self.current
        return None if rec is None else rec.status()

    def refuse(self, recorder: Any) -> Notice:
        """A second recorder while one records (two toggles raced): it is closed unused."""
        GuardedRecorder(recorder, path=None, t_s=0.0).close()
        return Notice("warning", "Recording", f"already recording to {self.path}")

    def attach(
        self,
        recorder: Any,
        path: Any,
        *,
        t_s: float,
        config: Config,
        mission: Mission,
        snapshot: StartSnapshot | None = None,
    ) -> Notice | None:
        """Record to ``recorder`` from vehicle time ``t_s`` on, starting with the config and the
        mission in force and ``snapshot``, the session's state now (map, e-stop, failsafes,
        mission progress: :mod:`core.io.snapshot`). Only while none records (see :meth:`refuse`)."""
        if self.current is not None:
            raise RuntimeError("recording: one is in progress already")
        rec = GuardedRecorder(recorder, path=None if path is None else Path(path), t_s=t_s)
        rec.write_config(config, t_s=t_s)
        rec.write(mission)
        if snapshot is not None:
            rec.write_optional("write_snapshot", snapshot)
        self.current = rec
        return None if rec.path is None else Notice("info", "Recording", f"to {rec.path}")

    def write(self, message: Any) -> None:
        if self.current is not None:
            self.current.write(message)

    def write_config(self, config: Config, *, t_s: float) -> None:
        if self.current is not None:
            self.current.write_config(config, t_s=t_s)

    def close(self, why: str | None, *, final_map: Callable[[], Cloud] | None = None) -> Notice | None:
        """Close the recording in progress, if any (``why``: the reason, when not the pilot's
        toggle), ending it with the map as it is (``final_map()``, on /map/cloud) unless a write
        failed; the notice says how it ended."""
        rec, self.current = self.current, None
        if rec is None:
            return None
        if final_map is not None and rec.error is None:
            rec.write_optional("write_cloud", final_map(), t_s=rec.t_s, snapshot=True)
        error = rec.close()
        status = rec.status()
        status["complete"] = error is None
        self.last = status
        where = "" if rec.path is None else f"{rec.path}: "
        size = "" if status["bytes"] is None else f", {status['bytes'] / 1e6:.1f} MB"
        if error is not None:
            return Notice("error", "Recording failed", f"{where}{error}")
        return Notice(
            "info",
            "Recording stopped" if why is None else f"Recording stopped ({why})",
            f"{where}{status['seconds']:.1f} s{size}",
        )
