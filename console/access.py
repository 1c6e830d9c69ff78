"""Who may change things in the console: the observer and pilot roles, and the passcode that
unlocks the pilot's. Without a passcode, which is allowed only on a loopback host, every client is
a pilot.

The passcode is checked once, at start-up (:func:`check_passcode`): at least
:data:`MIN_PASSCODE_CHARS` characters, not blank, no space at either end and no control character
(what a pilot cannot see or type in the field). It is used as given: nothing is stripped from it,
except the line end of a passcode file's first line. An attempt has its own leading and trailing
whitespace stripped (a pasted newline does not cost a failure) and is compared in constant time,
length included (both sides are hashed first).

Wrong attempts are limited per client and per peer address (:class:`AttemptLimits`). After the
k-th failure on a client or an address, its next attempt is not even compared before
``first_wait_s * 2**(k - 1)`` seconds have passed (at most ``max_wait_s``); after
``client_lockout_after`` failures of one client, or ``address_lockout_after`` of one address,
nothing from it is compared for ``lockout_s``. Failures are forgotten ``lockout_s`` after the last
one. The right passcode clears its client's failures, not its address's (a guesser sharing the
pilot's address gains nothing from the pilot's unlock). An IPv6 address counts as its /64 network
(one host usually holds a whole /64). Behind a reverse proxy every client has the proxy's
address: the address limit then holds for all of them together.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import ipaddress
import logging
import math
import os
import stat
import threading
import time
import unicodedata
from collections.abc import Callable, Mapping
from pathlib import Path

__all__ = [
    "MAX_PASSCODE_CHARS",
    "MIN_PASSCODE_CHARS",
    "PASSCODE_ENV",
    "ROLES",
    "Access",
    "AccessError",
    "AttemptLimits",
    "Unlock",
    "address_key",
    "check_passcode",
    "is_loopback",
    "peer_address",
    "read_passcode_file",
    "require_pilot",
    "resolve_passcode",
]

logger = logging.getLogger(__name__)

ROLES = ("observer", "pilot")
PASSCODE_ENV = "TILTSCAN_PASSCODE"
MIN_PASSCODE_CHARS = 8
MAX_PASSCODE_CHARS = 256
_FILE_HEAD_BYTES = 4096  # a passcode file's first line is read from this many bytes at most
UNKNOWN_ADDRESS = "unknown"


class AccessError(PermissionError):
    """A command that needs the pilot role came from an observer."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# -- the passcode and where it comes from ---------------------------------------------------------


def check_passcode(passcode: str, *, source: str = "passcode") -> str:
    """``passcode`` if a pilot can use it, else ValueError naming ``source`` (the option, file or
    variable it came from) and what is wrong. The passcode itself is never in the message."""
    if not isinstance(passcode, str):
        raise ValueError(f"{source}: expected a string, got {type(passcode).__name__}")
    if not passcode.strip():
        raise ValueError(f"{source}: the passcode is blank; give one of at least {MIN_PASSCODE_CHARS} characters")
    if passcode != passcode.strip():
        raise ValueError(f"{source}: the passcode starts or ends with whitespace, which a pilot cannot see; remove it")
    if any(unicodedata.category(c) == "Cc" for c in passcode):
        raise ValueError(
            f"{source}: the passcode holds a control character (a tab or a line break?), "
            "which cannot be typed in the passcode field"
        )
    n = len(unicodedata.normalize("NFC", passcode))
    if n < MIN_PASSCODE_CHARS:
        raise ValueError(f"{source}: the passcode has {n} characters; at least {MIN_PASSCODE_CHARS} are needed")
    if n > MAX_PASSCODE_CHARS:
        raise ValueError(f"{source}: the passcode has {n} characters; at most {MAX_PASSCODE_CHARS} are allowed")
    return passcode


def read_passcode_file(path: str | Path) -> str:
    """The first line of the UTF-8 text file ``path``, without its line end (``\\n`` or ``\\r\\n``);
    the lines after it are ignored. ValueError naming the file when it cannot be read or its first
    line is empty. A file that other users may read or write is used, with a warning: secret
    stores (Docker, Kubernetes) often mount theirs so, and refusing them would push the passcode
    back onto the command line."""
    p = Path(path)
    where = f"--passcode-file {p}"
    try:
        with open(p, "rb") as fh:
            mode = os.fstat(fh.fileno()).st_mode
            head = fh.read(_FILE_HEAD_BYTES)
    except OSError as exc:
        raise ValueError(f"{where}: cannot read it: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(mode):
        raise ValueError(f"{where}: not a regular file")
    line, newline, _ = head.partition(b"\n")
    if not newline and len(head) == _FILE_HEAD_BYTES:
        raise ValueError(f"{where}: the first line is longer than {_FILE_HEAD_BYTES} bytes; is it the right file?")
    try:
        text = line.decode("utf-8-sig").removesuffix("\r")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{where}: the first line is not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    if not text:
        raise ValueError(f"{where}: the first line is empty; write the passcode on it")
    if os.name == "posix" and mode & 0o077:
        logger.warning(
            "%s: other users of this machine may read or change the passcode (mode %04o); `chmod 600 %s`",
            where,
            stat.S_IMODE(mode),
            p,
        )
    return text


def resolve_passcode(
    *,
    passcode: str | None = None,
    passcode_file: str | Path | None = None,
    environ: Mapping[str, str] | None = None,
) -> tuple[str | None, str]:
    """The console's passcode and where it came from, checked (:func:`check_passcode`):
    ``passcode_file`` (``--passcode-file``), else ``passcode`` (``--passcode``, with a warning:
    a command line is visible in ``ps`` to every user of the machine), else the variable
    :data:`PASSCODE_ENV` of ``environ`` (``os.environ`` by default; set but blank is an error,
    not "no passcode"), else ``(None, "none")``."""
    if passcode is not None and passcode_file is not None:
        raise ValueError("--passcode, --passcode-file: give one of them, not both")
    if passcode_file is not None:
        source = f"--passcode-file {passcode_file}"
        return check_passcode(read_passcode_file(passcode_file), source=source), source
    if passcode is not None:
        check_passcode(passcode, source="--passcode")
        logger.warning(
            "--passcode: a passcode on the command line is visible to every user of this machine (ps, "
            "/proc/PID/cmdline) and stays in the shell's history; prefer --passcode-file FILE or %s",
            PASSCODE_ENV,
        )
        return passcode, "--passcode"
    env = os.environ if environ is None else environ
    if PASSCODE_ENV in env:
        return check_passcode(env[PASSCODE_ENV], source=PASSCODE_ENV), PASSCODE_ENV
    return None, "none"


# -- who is asking --------------------------------------------------------------------------------


def peer_address(server, client_id: int) -> str:
    """The IP address a viser client connected from (an IPv4-mapped IPv6 address as IPv4), or
    ``"unknown"``. viser (1.1) keeps each live client's websocket connection by client id in its
    server; the connection is in place before the connect callbacks run."""
    connections = getattr(getattr(server, "_websock_server", None), "_live_connections", None)
    connection = connections.get(client_id) if isinstance(connections, dict) else None
    remote = getattr(connection, "remote_address", None)
    if not isinstance(remote, tuple) or not remote or not isinstance(remote[0], str):
        logger.debug("client %s: no peer address (%r)", client_id, remote)
        return UNKNOWN_ADDRESS
    host = remote[0]
    try:
        ip = ipaddress.ip_address(host.partition("%")[0])
    except ValueError:
        return host
    mapped = getattr(ip, "ipv4_mapped", None)
    return str(mapped) if mapped is not None else host


def address_key(address: str) -> str:
    """What the attempt limit counts an address as: an IPv6 address as its /64 network, an
    IPv4-mapped one as IPv4, anything else (including "unknown") as itself."""
    try:
        ip = ipaddress.ip_address(address.partition("%")[0])
    except ValueError:
        return address
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


# -- the attempt limit ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AttemptLimits:
    """How wrong passcodes slow the next attempt (see the module's docstring). The defaults allow
    10 wrong passcodes from one address in any 15 minutes, the first 5 of them within 15 s."""

    first_wait_s: float = 1.0
    """wait after a first failure [s]; each further failure doubles it"""
    max_wait_s: float = 60.0
    """the longest wait between two attempts short of a lockout [s]"""
    client_lockout_after: int = 5
    """failures of one client that lock it out"""
    address_lockout_after: int = 10
    """failures from one address that lock it out (several tabs and pilots may share one)"""
    lockout_s: float = 900.0
    """how long a lockout lasts, and how long a failure is remembered [s]"""

    def __post_init__(self) -> None:
        for name in ("first_wait_s", "max_wait_s", "lockout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("client_lockout_after", "address_lockout_after"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if self.first_wait_s > self.max_wait_s:
            raise ValueError(f"first_wait_s: must be <= max_wait_s ({self.max_wait_s}), got {self.first_wait_s}")
        if self.max_wait_s > self.lockout_s:
            raise ValueError(f"max_wait_s: must be <= lockout_s ({self.lockout_s}), got {self.max_wait_s}")

    def wait_after_s(self, failures: int) -> float:
        """The wait before the next attempt after ``failures`` (>= 1) failures short of a lockout [s]."""
        return min(self.first_wait_s * 2.0 ** min(failures - 1, 1023), self.max_wait_s)


def _duration_text(seconds: float) -> str:
    if seconds >= 120.0:
        return f"{math.ceil(seconds / 60.0)} min"
    return f"{max(1, math.ceil(seconds))} s"


@dataclasses.dataclass(frozen=True)
class Unlock:
    """What a passcode attempt gave: the role, whether the passcode was compared at all (not
    during a wait or a lockout), and how long until the next attempt will be [s]."""

    role: str
    compared: bool
    retry_after_s: float = 0.0
    locked: bool = False

    @property
    def message(self) -> str:
        """What to tell the pilot."""
        if self.role == "pilot":
            return "controls unlocked"
        wait = _duration_text(self.retry_after_s)
        if self.compared:
            if self.locked:
                return f"still an observer; too many wrong passcodes: locked out for {wait}"
            return f"still an observer; the next attempt is checked in {wait}"
        if self.locked:
            return f"too many wrong passcodes: locked out, try again in {wait} (this attempt was not checked)"
        return f"wait {wait} before the next attempt (this one was not checked)"


@dataclasses.dataclass
class _Failures:
    count: int
    last_s: float


def _digest(text: str) -> bytes:
    return hashlib.sha256(unicodedata.normalize("NFC", text).encode("utf-8")).digest()


class Access:
    """Who may change things. With a passcode, clients start as observers and become pilots by
    giving it, within the attempt limits; without one (allowed only on a loopback host) every
    client is a pilot. Thread-safe: viser runs each client's callbacks on its own threads."""

    def __init__(
        self,
        *,
        host: str,
        passcode: str | None,
        limits: AttemptLimits | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if passcode is not None:
            check_passcode(passcode)
        elif not is_loopback(host):
            raise ValueError(
                f"--passcode: required when --host {host!r} is not a loopback address "
                f"(give --passcode-file FILE or set {PASSCODE_ENV})"
            )
        if limits is None:
            limits = AttemptLimits()
        if not isinstance(limits, AttemptLimits):
            raise ValueError(f"limits: expected AttemptLimits, got {type(limits).__name__}")
        if not callable(clock):
            raise ValueError(f"clock: expected a function returning seconds, got {clock!r}")
        self.host = host
        self.limits = limits
        self._digest = None if passcode is None else _digest(passcode)
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: dict[tuple[str, object], _Failures] = {}
        self._prune_above = 1024
        self._comparisons = 0

    @property
    def needs_passcode(self) -> bool:
        return self._digest is not None

    @property
    def comparisons(self) -> int:
        """How many attempts were compared with the passcode so far."""
        return self._comparisons

    def initial_role(self) -> str:
        return "observer" if self.needs_passcode else "pilot"

    def unlock(self, attempt: str, *, client: int | str, address: str) -> Unlock:
        """The role ``attempt`` earns for viser client ``client`` connected from ``address`` (see
        :func:`peer_address`): "pilot" for the right passcode, else "observer". During a wait or a
        lockout the attempt is refused without being compared. Each failure is logged (warning)
        with the address and the client, a lockout once when it begins."""
        if not isinstance(attempt, str):
            raise ValueError(f"attempt: expected a string, got {type(attempt).__name__}")
        if isinstance(client, bool) or not isinstance(client, int | str):
            raise ValueError(f"client: expected a client id (int or str), got {client!r}")
        if not isinstance(address, str):
            raise ValueError(f"address: expected a string, got {type(address).__name__}")
        if self._digest is None:
            return Unlock("pilot", compared=False)
        keys = (("client", client), ("address", address_key(address)))
        with self._lock:
            now = float(self._clock())
            self._prune(now)
            wait_s, locked = self._wait(keys, now)
            if wait_s > 0.0:
                logger.debug(
                    "passcode attempt from %s (client %s) not checked: %.1f s to wait", address, client, wait_s
                )
                return Unlock("observer", compared=False, retry_after_s=wait_s, locked=locked)
            self._comparisons += 1
            if hmac.compare_digest(_digest(attempt.strip()), self._digest):
                self._failures.pop(keys[0], None)
                logger.info("pilot role unlocked by client %s from %s", client, address)
                return Unlock("pilot", compared=True)
            counts = []
            for key in keys:
                old = self._live(key, now)
                record = _Failures(1 if old is None else old.count + 1, now)
                self._failures[key] = record
                counts.append(record.count)
            logger.warning(
                "wrong passcode from %s (client %s): failure %d of this client, %d of this address",
                address,
                client,
                *counts,
            )
            limits = (self.limits.client_lockout_after, self.limits.address_lockout_after)
            for (kind, value), count, limit in zip(keys, counts, limits, strict=True):
                if count == limit:
                    logger.warning(
                        "passcode attempts of %s %s locked out for %.0f s after %d wrong passcodes",
                        kind,
                        value,
                        self.limits.lockout_s,
                        count,
                    )
            wait_s, locked = self._wait(keys, now)
            return Unlock("observer", compared=True, retry_after_s=wait_s, locked=locked)

    def wait_s(self, *, client: int | str, address: str) -> float:
        """How long until an attempt of ``client`` from ``address`` would be compared [s] (0: now)."""
        with self._lock:
            return self._wait((("client", client), ("address", address_key(address))), float(self._clock()))[0]

    def _wait(self, keys, now: float) -> tuple[float, bool]:
        """The longest wait of ``keys`` at ``now`` [s], and whether a lockout is part of it."""
        lim = self.limits
        longest, locked = 0.0, False
        for key, limit in zip(keys, (lim.client_lockout_after, lim.address_lockout_after), strict=True):
            record = self._live(key, now)
            if record is None:
                continue
            if record.count >= limit:
                wait = record.last_s + lim.lockout_s - now
                locked = locked or wait > 0.0
            else:
                wait = record.last_s + lim.wait_after_s(record.count) - now
            longest = max(longest, wait)
        return longest, locked

    def _live(self, key, now: float) -> _Failures | None:
        """The failures of ``key`` still remembered at ``now``."""
        record = self._failures.get(key)
        if record is not None and now - record.last_s >= self.limits.lockout_s:
            del self._failures[key]
            return None
        return record

    def _prune(self, now: float) -> None:
        """Forget failures older than the lockout, once the book has grown (bounded memory when
        many clients or addresses fail)."""
        if len(self._failures) <= self._prune_above:
            return
        for key in [k for k, r in self._failures.items() if now - r.last_s >= self.limits.lockout_s]:
            del self._failures[key]
        self._prune_above = max(1024, 2 * len(self._failures))


def require_pilot(role: str, what: str) -> None:
    if role not in ROLES:
        raise ValueError(f"role: must be one of {ROLES}, got {role!r}")
    if role != "pilot":
        raise AccessError(f"{what}: needs the pilot role (unlock it with the passcode)")
