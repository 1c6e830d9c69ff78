"""``tiltscan emulate`` in a child process, for the tests and the live benchmark: started, waited
for until its sockets are up, read (its report file), stopped or killed.

The emulator says it is ready on its standard error with one line::

    tiltscan emulate: ready mavlink=udpout:127.0.0.1:14550 oculus=127.0.0.1:52100 status=52102

:func:`start_emulator` waits for that line (the sonar's port may have been 0: the line has the
one the system gave) and keeps reading the rest of the standard error into :attr:`stderr_lines`,
so the pipe never fills.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["READY_PREFIX", "EmulatorProcess", "start_emulator"]

READY_PREFIX = "tiltscan emulate: ready"
_READY = re.compile(r"mavlink=(\S+) oculus=(\S+):(\d+)")


@dataclass
class EmulatorProcess:
    """A running ``tiltscan emulate``: ``oculus`` (host, port) of its sonar, its MAVLink URL and
    the report file it rewrites every second."""

    proc: subprocess.Popen[str]
    mavlink_url: str
    oculus: tuple[str, int]
    report_path: Path
    args: list[str]
    stderr_lines: list[str] = field(default_factory=list)
    stdout: str = ""

    @property
    def sonar_address(self) -> str:
        """``oculus:HOST:PORT``, as ``--sonar`` takes it."""
        return f"oculus:{self.oculus[0]}:{self.oculus[1]}"

    def report(self) -> dict[str, Any]:
        """The emulator's last report (the truth so far)."""
        return dict(json.loads(self.report_path.read_text(encoding="utf-8")))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, *, timeout_s: float = 20.0) -> dict[str, Any]:
        """SIGTERM, wait, and return the final report (its ``--json`` output)."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        self.stdout = out or ""
        try:
            return dict(json.loads(self.stdout))
        except json.JSONDecodeError:
            return self.report()

    def kill(self) -> None:
        """SIGKILL: the vehicle vanishes at once (no goodbye on any socket)."""
        if self.alive():
            self.proc.kill()
        self.proc.wait(timeout=10)


def start_emulator(
    *,
    mavlink_url: str,
    scenario: str = "pool",
    oculus_port: int = 0,
    status_port: int | None = None,
    seed: int = 0,
    sigma_m: float | None = None,
    extra_args: Sequence[str] = (),
    report_path: str | os.PathLike[str] | None = None,
    timeout_s: float = 120.0,
) -> EmulatorProcess:
    """Start ``tiltscan emulate`` (this interpreter, ``-m console.cli``) and wait until it is
    ready; raise RuntimeError with its standard error if it exits or is not ready in time."""
    if report_path is None:
        fd, name = tempfile.mkstemp(prefix="tiltscan-emulator-", suffix=".json")
        os.close(fd)
        report_path = name
    args = [
        sys.executable,
        "-m",
        "console.cli",
        "emulate",
        "--scenario",
        scenario,
        "--mavlink",
        mavlink_url,
        "--oculus-port",
        str(oculus_port),
        "--status-port",
        str(0 if status_port is None else status_port),
        "--seed",
        str(seed),
        "--report",
        str(report_path),
        "--json",
        *(["--sigma", str(sigma_m)] if sigma_m is not None else []),
        *extra_args,
    ]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    lines: list[str] = []
    ready: list[str] = []
    got = threading.Event()

    def drain() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            if line.startswith(READY_PREFIX) and not ready:
                ready.append(line)
                got.set()
        got.set()

    threading.Thread(target=drain, name="emulator-stderr", daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not ready and time.monotonic() < deadline and proc.poll() is None:
        got.wait(0.2)
    if not ready:
        proc.kill()
        proc.wait(timeout=10)
        tail = "\n".join(lines[-30:])
        raise RuntimeError(f"tiltscan emulate did not get ready (exit {proc.returncode}):\n{tail}")
    m = _READY.search(ready[0])
    if m is None:
        proc.kill()
        raise RuntimeError(f"tiltscan emulate: cannot read its ready line {ready[0]!r}")
    return EmulatorProcess(
        proc=proc,
        mavlink_url=m.group(1),
        oculus=(m.group(2), int(m.group(3))),
        report_path=Path(report_path),
        args=args,
        stderr_lines=lines,
    )
