"""The console's front door: the socket it listens on, the transport (plain HTTP, or TLS) and
which requests reach viser at all (the Host and Origin checks).

viser serves the page and its websocket on one port, through one call of websockets'
``websockets.asyncio.server.serve`` made in viser's server thread while ``ViserServer.__init__``
waits for it. viser itself accepts any ``Origin`` and any ``Host`` (a page of another site open
in the pilot's browser could connect as pilot; DNS rebinding could too), and on a busy port it
silently tries the next one. :meth:`Gateway.serving` wraps that one ``serve`` call while the
console builds its ViserServer, so that:

- viser serves on the socket bound here (:func:`bind`): a busy port is a :class:`GatewayError`
  naming it, and ``--port 0`` takes any free port;
- with ``--tls-cert`` and ``--tls-key`` the page and the websocket are HTTPS and WSS;
- every request (the page's files and the websocket upgrade) first passes :meth:`Gateway.refusal`,
  before viser's own request handler; a refused request gets a 403 and is logged with the
  peer's address, and never reaches a viser client handler, let alone the session;
- the page may not be framed by another site (``frame-ancestors``): a site cannot overlay the
  console it embeds and steer the pilot's clicks.

What is allowed:

- ``Host``: the ``--host`` name, a loopback name or address (``localhost``, ``127.0.0.1``,
  ``[::1]``), the address the connection came in on (so on a ``0.0.0.0`` bind the pilot types
  the machine's LAN address), and the host of each ``--allow-origin``; with the console's port
  (or, for an ``--allow-origin``, that origin's own port: a reverse proxy in front). Any other
  name, such as a DNS-rebinding attacker's, is refused.
- ``Origin``, when present (browsers always send it on a websocket): the console's own page,
  by any of the names above (its scheme and port: ``http://localhost:8080`` and
  ``http://127.0.0.1:8080`` are both this console), and each ``--allow-origin``. ``Origin:
  null`` (sandboxed frames, files) is refused. A request without ``Origin`` does not come from a
  web page (a script, a raw client) and is let in: the passcode guards the pilot role.

Coupling to viser: :meth:`Gateway.serving` replaces ``websockets.asyncio.server.serve`` for the
duration of one ``ViserServer(...)`` call (under a lock), and takes only the call whose handler
is defined in ``viser.infra._infra``; it raises if viser did not call it, so an upgrade that
serves another way stops the console from starting rather than running it unguarded.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import http
import inspect
import ipaddress
import logging
import os
import socket
import ssl
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from console.access import is_loopback

__all__ = ["Gateway", "GatewayError", "bind", "check_transport", "parse_origin"]

logger = logging.getLogger(__name__)

_LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
_WILDCARDS = frozenset({"", "0.0.0.0", "::"})
_PATCH_LOCK = threading.Lock()  # one ViserServer is built through a gateway at a time
_MAX_COUNTED = 1024  # (address, kind) pairs whose refusals are counted for the log
_VISER_MODULE = "viser.infra._infra"  # where viser's websocket handler lives (viser 1.1)


class GatewayError(ValueError):
    """A front-door option that cannot work: a busy port, a host that cannot be bound, a TLS
    file that cannot be read, an origin that is not one. The message names the option."""


# -- options ------------------------------------------------------------------------------------


def _default_port(scheme: str) -> int:
    return 443 if scheme == "https" else 80


def _norm_host(name: str) -> str:
    """A host name or address as compared: lower case, no trailing dot, IPv6 without brackets,
    an IPv4-mapped IPv6 address as its IPv4."""
    name = name.strip().lower().rstrip(".")
    if name.startswith("[") and name.endswith("]"):
        name = name[1:-1]
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        return name
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return str(ip.ipv4_mapped)
    return str(ip)


def _netloc(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def parse_origin(text: str, *, what: str = "--allow-origin") -> str:
    """``text`` as a normalised origin ``scheme://host:port`` (http or https, the port made
    explicit); GatewayError naming ``what`` for anything else (a path, a user, a wildcard)."""
    if not isinstance(text, str) or not text.strip():
        raise GatewayError(f"{what}: expected an origin such as http://rov-console.local:8080, got {text!r}")
    try:
        parts = urlsplit(text.strip())
        port = parts.port
    except ValueError as exc:
        raise GatewayError(f"{what}: {text!r} is not an origin ({exc})") from None
    if (
        parts.scheme not in ("http", "https")
        or not parts.hostname
        or parts.username is not None
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
        or "*" in parts.netloc
    ):
        raise GatewayError(
            f"{what}: {text!r} is not an origin: give scheme://host[:port], e.g. http://rov-console.local:8080"
        )
    host = _norm_host(parts.hostname)
    return f"{parts.scheme}://{_netloc(host, port if port is not None else _default_port(parts.scheme))}"


def _split_host_header(value: str) -> tuple[str, int | None] | None:
    """(host, port or None when absent) of a ``Host`` header, or None when it is not one."""
    value = value.strip()
    if not value or any(c in value for c in "/@?#\\ "):
        return None
    try:
        parts = urlsplit(f"http://{value}")
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname:
        return None
    return _norm_host(parts.hostname), port


def check_transport(*, host: str, passcode: bool, tls: bool, insecure: bool) -> None:
    """Refuse to send a passcode in clear text across a network: a passcode on a host that is
    not loopback needs TLS (``--tls-cert``/``--tls-key``), or ``--insecure`` to accept the risk,
    which is then logged as a warning."""
    if not passcode or tls or is_loopback(host):
        return
    if not insecure:
        raise GatewayError(
            f"--host {host!r} is not a loopback address: the passcode would cross the network in clear "
            "text (plain HTTP). Give --tls-cert and --tls-key to serve HTTPS, or --insecure to accept that"
        )
    logger.warning(
        "INSECURE: serving plain HTTP on %s (--insecure): the passcode and every command cross the network "
        "in clear text; anyone on the network can read them",
        host,
    )


def _tls_context(cert: str | os.PathLike, key: str | os.PathLike) -> ssl.SSLContext:
    for option, path in (("--tls-cert", cert), ("--tls-key", key)):
        try:
            Path(path).read_bytes()
        except OSError as exc:
            raise GatewayError(f"{option}: cannot read {path}: {exc.strerror or exc}") from None

    def no_passphrase() -> str:
        raise GatewayError(f"--tls-key: {key} is encrypted: give a key file without a passphrase")

    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(cert, key, password=no_passphrase)
    except ssl.SSLError as exc:
        raise GatewayError(
            f"--tls-cert {cert} / --tls-key {key}: not a PEM certificate and its matching private key "
            f"({exc.reason or exc})"
        ) from None
    return context


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host``:``port`` (port 0: any free port). ``host`` may be an
    address, a name (its first IPv4 address is bound, else its first), ``0.0.0.0`` (every IPv4
    interface) or ``::`` (every interface, IPv4 too where the system allows). GatewayError
    naming the port when it is in use, naming the host when it cannot be bound there."""
    if not isinstance(host, str):
        raise GatewayError(f"--host: expected a string, got {type(host).__name__}")
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise GatewayError(f"--port: must be an integer in 0..65535, got {port!r}")
    wanted = "0.0.0.0" if host == "" else host.strip("[]")
    try:
        infos = socket.getaddrinfo(wanted, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise GatewayError(
            f"--host {host!r}: not an address of this machine nor a name it resolves ({exc.strerror})"
        ) from None
    family, _, _, _, address = next((i for i in infos if i[0] == socket.AF_INET), infos[0])
    dualstack = family == socket.AF_INET6 and _norm_host(wanted) == "::" and socket.has_dualstack_ipv6()
    try:
        return socket.create_server(address, family=family, dualstack_ipv6=dualstack)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise GatewayError(
                f"--port {port}: already in use on {host} (another console or server has it): "
                "stop it, choose another --port, or give --port 0 for any free port"
            ) from None
        raise GatewayError(f"--host {host!r} --port {port}: cannot listen there: {exc.strerror or exc}") from None


# -- the gateway ------------------------------------------------------------------------------


class Gateway:
    """The console's listening socket, its TLS context and its Host/Origin policy.

    ``host``/``port``: where to listen (``port`` 0: any free port; :attr:`port` is the real one);
    ``tls_cert``/``tls_key``: PEM files, both or neither; ``allow_origins``: origins
    (``scheme://host[:port]``) let in besides the console's own. Binds at once: a busy port
    raises :class:`GatewayError` here."""

    def __init__(
        self,
        *,
        host: str,
        port: int,
        tls_cert: str | os.PathLike | None = None,
        tls_key: str | os.PathLike | None = None,
        allow_origins: Iterable[str] = (),
    ):
        if (tls_cert is None) != (tls_key is None):
            given = "--tls-cert" if tls_cert is not None else "--tls-key"
            raise GatewayError(f"--tls-cert and --tls-key: give both or neither (got only {given})")
        if isinstance(allow_origins, str):
            raise GatewayError("allow_origins: expected a list of origins, got one string")
        self.allow_origins: tuple[str, ...] = tuple(dict.fromkeys(parse_origin(o) for o in allow_origins))
        self.ssl: ssl.SSLContext | None = None if tls_cert is None else _tls_context(tls_cert, tls_key)  # type: ignore[arg-type]
        self.host = host
        self._sock: socket.socket | None = bind(host, port)
        self.port: int = self._sock.getsockname()[1]
        bound = _norm_host(host) if host else "0.0.0.0"
        self._names = set(_LOOPBACK_NAMES)
        if bound not in _WILDCARDS:
            self._names.add(bound)
        # (scheme, host, port) of each --allow-origin: its host:port is a Host too (a reverse
        # proxy in front, which forwards the Host the browser sent it)
        self._allowed: list[tuple[str, str, int]] = []
        for origin in self.allow_origins:
            scheme, _, hostport = origin.partition("://")
            name, _, port_text = hostport.rpartition(":")
            self._allowed.append((scheme, _norm_host(name), int(port_text)))
            self._names.add(_norm_host(name))
        self._served = False
        self._lock = threading.Lock()
        self.refusals = 0
        self._refused_by: collections.Counter[tuple[str, str]] = collections.Counter()

    @property
    def scheme(self) -> str:
        """``https`` with TLS, else ``http``."""
        return "http" if self.ssl is None else "https"

    @property
    def tls(self) -> bool:
        return self.ssl is not None

    def close(self) -> None:
        """Close the socket if viser never took it (viser's own stop closes it otherwise)."""
        if self._sock is not None and not self._served:
            self._sock.close()
        self._sock = None

    # -- the checks ------------------------------------------------------------------------------

    def refusal(self, request_headers: Any, *, local_address: str | None = None) -> str | None:
        """Why a request with these headers is refused, or None when it may go on.
        ``local_address``: the address the connection came in on (allowed as a ``Host``)."""
        hosts = request_headers.get_all("Host")
        if len(hosts) != 1:
            return "no Host header" if not hosts else "more than one Host header"
        parsed = _split_host_header(hosts[0])
        if parsed is None:
            return f"Host {hosts[0]!r} is not a host"
        name, given_port = parsed
        port = _default_port(self.scheme) if given_port is None else given_port
        local = None if local_address is None else _norm_host(local_address)
        direct = port == self.port and (name in self._names or name == local)
        proxied = any(
            name == h and (given_port == p or (given_port is None and p == _default_port(sch)))
            for sch, h, p in self._allowed
        )
        if not (direct or proxied):
            return f"Host {hosts[0]!r} is not this console's (DNS rebinding?)"
        origins = request_headers.get_all("Origin")
        if not origins:
            return None
        if len(origins) != 1:
            return "more than one Origin header"
        if origins[0].strip() == "null":
            return "Origin 'null' (a sandboxed frame or a file) is not allowed"
        try:
            origin = parse_origin(origins[0], what="Origin")
        except GatewayError:
            return f"Origin {origins[0]!r} is not an origin"
        if origin in self.allow_origins:
            return None
        scheme, _, hostport = origin.partition("://")
        origin_name, _, origin_port = hostport.rpartition(":")
        origin_name = _norm_host(origin_name)
        # this console's own page, by any of its names (the same origin, or localhost vs 127.0.0.1)
        if (
            scheme == self.scheme
            and int(origin_port) == self.port
            and (origin_name in self._names or origin_name == local)
        ):
            return None
        return f"Origin {origins[0]!r} is not allowed (same origin, --host or --allow-origin only)"

    def _refuse(self, connection: Any, request: Any, reason: str) -> Any:
        peer = connection.remote_address
        peer_text = _netloc(str(peer[0]), peer[1]) if isinstance(peer, tuple) and len(peer) >= 2 else str(peer)
        upgrade = (request.headers.get("Upgrade") or "").lower() == "websocket"
        what = "websocket" if upgrade else "request for"
        # the first refusal of each kind (Host, Origin, ...) from an address is a warning; the
        # repeats (a page that retries) are logged at info level with their count, so the terminal
        # is not flooded; the counts are kept for a bounded number of addresses
        key = (peer_text.rpartition(":")[0], reason.split(" ", 1)[0])
        with self._lock:
            self.refusals += 1
            if key not in self._refused_by and len(self._refused_by) >= _MAX_COUNTED:
                self._refused_by.clear()
            self._refused_by[key] += 1
            count = self._refused_by[key]
        logger.log(
            logging.WARNING if count == 1 else logging.INFO,
            "refused a %s %r from %s: %s%s",
            what,
            request.path,
            peer_text,
            reason,
            "" if count == 1 else f" ({count} times of this kind from this address)",
        )
        return connection.respond(http.HTTPStatus.FORBIDDEN, "Forbidden: this console refuses the request.\n")

    def _harden(self, response: Any) -> Any:
        """The page may be framed only by itself and by the allowed origins."""
        if response is not None and hasattr(response, "headers"):
            ancestors = " ".join(("'self'", *self.allow_origins))
            response.headers["Content-Security-Policy"] = f"frame-ancestors {ancestors}"
            if not self.allow_origins:
                response.headers["X-Frame-Options"] = "SAMEORIGIN"
            response.headers["X-Content-Type-Options"] = "nosniff"
        return response

    def _process_request(self, inner: Any) -> Any:
        def process_request(connection: Any, request: Any) -> Any:
            local = connection.local_address
            reason = self.refusal(request.headers, local_address=None if not local else str(local[0]))
            if reason is not None:
                return self._refuse(connection, request, reason)
            response = None if inner is None else inner(connection, request)
            if inspect.isawaitable(response):

                async def hardened() -> Any:
                    return self._harden(await response)

                return hardened()
            return self._harden(response)

        return process_request

    # -- viser's serve call ------------------------------------------------------------------------

    @contextlib.contextmanager
    def serving(self) -> Iterator[None]:
        """For the block, viser's ``websockets.asyncio.server.serve`` call serves through this
        gateway (its socket, its TLS, its checks). Build the ViserServer inside the block; it
        raises RuntimeError if viser did not serve through it (an upgrade that changed how viser
        serves: the console must not run unguarded)."""
        import websockets.asyncio.server as ws_server

        if self._sock is None:
            raise RuntimeError("gateway: closed")
        with _PATCH_LOCK:
            real_serve = ws_server.serve

            def serve(handler: Any, host: Any = None, port: Any = None, **kwargs: Any) -> Any:
                if getattr(handler, "__module__", None) != _VISER_MODULE:
                    return real_serve(handler, host, port, **kwargs)  # not viser's: not ours to guard
                # viser's call, and any retry it makes: always this socket, never one of its own
                self._served = True
                kwargs.pop("sock", None)
                kwargs["process_request"] = self._process_request(kwargs.get("process_request"))
                if self.ssl is not None:
                    kwargs["ssl"] = self.ssl
                return real_serve(handler, sock=self._sock, **kwargs)

            ws_server.serve = serve  # type: ignore[assignment]
            try:
                yield
            finally:
                ws_server.serve = real_serve  # type: ignore[assignment]
        if not self._served:
            self.close()
            import viser

            raise RuntimeError(
                f"viser {viser.__version__} did not serve through console.gateway (it no longer calls "
                "websockets.asyncio.server.serve from its server thread): the Origin and Host checks and "
                "TLS would not be in force, so the console does not start. See docs/architecture.md"
            )
