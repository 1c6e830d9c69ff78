"""Who may change things in the console: the observer and pilot roles, and the passcode that
unlocks the pilot's (compared in constant time). Without a passcode, which is allowed only on a
loopback host, every client is a pilot."""

from __future__ import annotations

import hmac
import ipaddress

__all__ = ["PASSCODE_ENV", "ROLES", "Access", "AccessError", "is_loopback", "require_pilot"]

ROLES = ("observer", "pilot")
PASSCODE_ENV = "TILTSCAN_PASSCODE"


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


class Access:
    """Who may change things. With a passcode, clients start as observers and become pilots by
    giving it; without one (allowed only on a loopback host) every client is a pilot."""

    def __init__(self, *, host: str, passcode: str | None):
        if passcode is not None and not isinstance(passcode, str):
            raise ValueError(f"passcode: expected a string, got {type(passcode).__name__}")
        passcode = passcode or None
        if passcode is None and not is_loopback(host):
            raise ValueError(
                f"--passcode: required when --host {host!r} is not a loopback address "
                f"(give --passcode or set {PASSCODE_ENV})"
            )
        self.host = host
        self._passcode = passcode

    @property
    def needs_passcode(self) -> bool:
        return self._passcode is not None

    def initial_role(self) -> str:
        return "observer" if self.needs_passcode else "pilot"

    def unlock(self, attempt: str) -> str:
        """The role ``attempt`` earns: "pilot" for the right passcode, else "observer"."""
        if not self.needs_passcode:
            return "pilot"
        ok = hmac.compare_digest(str(attempt).encode(), self._passcode.encode())
        return "pilot" if ok else "observer"


def require_pilot(role: str, what: str) -> None:
    if role not in ROLES:
        raise ValueError(f"role: must be one of {ROLES}, got {role!r}")
    if role != "pilot":
        raise AccessError(f"{what}: needs the pilot role (unlock it with the passcode)")
