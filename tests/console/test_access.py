"""The console's roles: who is a pilot, what unlocks the role, how wrong passcodes are slowed and
logged, where the passcode comes from, and which address a real viser client has."""

import logging
import re
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from console.access import (
    MIN_PASSCODE_CHARS,
    PASSCODE_ENV,
    Access,
    AttemptLimits,
    Unlock,
    address_key,
    check_passcode,
    is_loopback,
    peer_address,
    read_passcode_file,
    resolve_passcode,
)

PASSCODE = "reef-pilot-7"
HOME = "192.168.1.20"


class Clock:
    """Seconds that only move when a test moves them."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def _access(clock=None, **limits) -> Access:
    return Access(host="0.0.0.0", passcode=PASSCODE, limits=AttemptLimits(**limits), clock=clock or Clock())


def test_a_public_host_needs_a_passcode():
    with pytest.raises(ValueError, match="--passcode"):
        Access(host="0.0.0.0", passcode=None)
    assert Access(host="0.0.0.0", passcode=PASSCODE).initial_role() == "observer"
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("192.168.1.4")


def test_the_passcode_unlocks_the_pilot_role_and_nothing_else_does():
    clock = Clock()
    a = Access(host="127.0.0.1", passcode=PASSCODE, clock=clock)
    assert a.initial_role() == "observer"
    assert a.unlock(PASSCODE, client=1, address=HOME).role == "pilot"
    assert a.unlock("Reef-pilot-7", client=1, address=HOME).role == "observer"
    clock.t += 3600.0
    assert a.unlock("", client=1, address=HOME).role == "observer"
    clock.t += 3600.0
    assert a.unlock(f" {PASSCODE}\n", client=1, address=HOME).role == "pilot"  # a pasted line end costs nothing
    assert Access(host="127.0.0.1", passcode=None).initial_role() == "pilot"
    assert Access(host="127.0.0.1", passcode=None).unlock("", client=1, address=HOME).role == "pilot"


@pytest.mark.parametrize(
    ("passcode", "words"),
    [
        ("", "blank"),
        (" ", "blank"),
        ("\t \n", "blank"),
        ("reef", "4 characters; at least 8"),
        ("seven77", "7 characters; at least 8"),
        (" reef-pilot-7", "whitespace"),
        ("reef-pilot-7 ", "whitespace"),
        ("reef\tpilot7", "control character"),
        ("reef\npilot7", "control character"),
        ("x" * 257, "at most 256"),
    ],
)
def test_blank_short_and_untypeable_passcodes_are_refused_at_start_up(passcode, words):
    with pytest.raises(ValueError, match=words):
        Access(host="127.0.0.1", passcode=passcode)
    with pytest.raises(ValueError, match=f"^TILTSCAN_PASSCODE: .*{words}"):
        check_passcode(passcode, source=PASSCODE_ENV)
    assert check_passcode("a b c d e") == "a b c d e"  # inner spaces are characters like any other
    decomposed = "e\u0301" * (MIN_PASSCODE_CHARS - 1)  # 14 code points, 7 characters as the pilot sees them
    with pytest.raises(ValueError, match="7 characters"):
        check_passcode(decomposed)


def test_a_passcode_file_gives_its_first_line(tmp_path, caplog):
    f = tmp_path / "passcode"
    f.write_bytes(PASSCODE.encode() + b"\r\nsecond line\n")
    f.chmod(0o600)
    with caplog.at_level(logging.WARNING, logger="console.access"):
        assert read_passcode_file(f) == PASSCODE
        f.write_bytes(b"\xef\xbb\xbf" + PASSCODE.encode())  # a BOM from a Windows editor, no line end
        assert read_passcode_file(f) == PASSCODE
        assert resolve_passcode(passcode_file=f, environ={PASSCODE_ENV: "other-passcode"}) == (
            PASSCODE,
            f"--passcode-file {f}",
        )
    assert caplog.records == []  # mode 600: nothing to say


def test_a_passcode_file_others_can_read_is_used_with_a_warning(tmp_path, caplog):
    f = tmp_path / "passcode"
    f.write_text(PASSCODE + "\n")
    f.chmod(0o644)
    with caplog.at_level(logging.WARNING, logger="console.access"):
        assert read_passcode_file(f) == PASSCODE
    (record,) = caplog.records
    assert record.levelno == logging.WARNING
    assert str(f) in record.getMessage() and "0644" in record.getMessage() and "chmod 600" in record.getMessage()
    assert PASSCODE not in record.getMessage()


def test_a_missing_empty_or_odd_passcode_file_is_an_error_naming_it(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(ValueError, match=re.escape(f"--passcode-file {missing}: cannot read it: No such file")):
        read_passcode_file(missing)
    empty = tmp_path / "empty"
    empty.write_text("")
    with pytest.raises(ValueError, match=r"empty.*first line is empty"):
        read_passcode_file(empty)
    empty.write_text("\nreef-pilot-7\n")
    with pytest.raises(ValueError, match="first line is empty"):
        read_passcode_file(empty)
    with pytest.raises(ValueError, match=r"not a regular file|cannot read it"):
        read_passcode_file(tmp_path)
    binary = tmp_path / "binary"
    binary.write_bytes(b"\xff\xfe\x00reef\n")
    with pytest.raises(ValueError, match="binary: the first line is not UTF-8"):
        read_passcode_file(binary)
    huge = tmp_path / "huge"
    huge.write_bytes(b"x" * 10_000)
    with pytest.raises(ValueError, match="huge: the first line is longer than 4096 bytes"):
        read_passcode_file(huge)
    short = tmp_path / "short"
    short.write_text("reef\n")
    with pytest.raises(ValueError, match=re.escape(f"--passcode-file {short}: the passcode has 4 characters")):
        resolve_passcode(passcode_file=short)


def test_where_the_passcode_comes_from(tmp_path, caplog):
    f = tmp_path / "passcode"
    f.write_text(PASSCODE)
    f.chmod(0o600)
    with pytest.raises(ValueError, match="--passcode, --passcode-file: give one"):
        resolve_passcode(passcode=PASSCODE, passcode_file=f)
    assert resolve_passcode(environ={PASSCODE_ENV: PASSCODE}) == (PASSCODE, PASSCODE_ENV)
    assert resolve_passcode(environ={}) == (None, "none")
    with pytest.raises(ValueError, match=r"^TILTSCAN_PASSCODE: the passcode is blank"):
        resolve_passcode(environ={PASSCODE_ENV: ""})  # set but empty is a mistake, not "no passcode"
    with caplog.at_level(logging.WARNING, logger="console.access"):
        assert resolve_passcode(environ={}, passcode_file=f) == (PASSCODE, f"--passcode-file {f}")
        assert caplog.records == []
        assert resolve_passcode(passcode=PASSCODE, environ={PASSCODE_ENV: "other-passcode"}) == (
            PASSCODE,
            "--passcode",
        )
    (record,) = caplog.records
    assert record.levelno == logging.WARNING and "visible to every user" in record.getMessage()
    assert "--passcode-file" in record.getMessage() and PASSCODE_ENV in record.getMessage()
    with pytest.raises(ValueError, match=r"^--passcode: the passcode is blank"):
        resolve_passcode(passcode=" ")


# -- the attempt limit ----------------------------------------------------------------------------


def test_each_failure_doubles_the_wait_before_the_next_attempt_is_compared():
    clock = Clock()
    a = _access(clock, first_wait_s=1.0, max_wait_s=8.0, client_lockout_after=6, address_lockout_after=6)
    waits = []
    for _ in range(5):
        r = a.unlock("wrong-guess", client=1, address=HOME)
        assert r.compared and r.role == "observer" and not r.locked
        waits.append(r.retry_after_s)
        # during the wait even the right passcode is refused, without being compared
        n = a.comparisons
        early = a.unlock(PASSCODE, client=1, address=HOME)
        assert early == Unlock("observer", compared=False, retry_after_s=r.retry_after_s)
        assert a.comparisons == n
        assert f"wait {int(r.retry_after_s)} s" in early.message
        clock.t += r.retry_after_s - 0.5
        assert not a.unlock(PASSCODE, client=1, address=HOME).compared
        clock.t += 0.5
    assert waits == [1.0, 2.0, 4.0, 8.0, 8.0]
    assert a.unlock(PASSCODE, client=1, address=HOME).role == "pilot"  # once the wait is over


def test_a_client_is_locked_out_after_n_failures_until_the_lockout_expires(caplog):
    clock = Clock()
    a = _access(clock, client_lockout_after=3, address_lockout_after=10, lockout_s=600.0)
    with caplog.at_level(logging.INFO, logger="console.access"):
        for _ in range(3):
            clock.t += 100.0
            r = a.unlock("wrong-guess", client=7, address=HOME)
        assert r.compared and r.locked and r.retry_after_s == 600.0
        assert "locked out for 10 min" in r.message
        for _ in range(20):  # hammering the lockout compares nothing and logs nothing more
            clock.t += 10.0
            refused = a.unlock(PASSCODE, client=7, address=HOME)
            assert not refused.compared and refused.locked and refused.role == "observer"
        assert a.comparisons == 3
        assert "try again in 7 min" in refused.message
        clock.t += 400.0 - 0.25
        assert not a.unlock(PASSCODE, client=7, address=HOME).compared
        clock.t += 0.25
        assert a.unlock(PASSCODE, client=7, address=HOME).role == "pilot"
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    failures = [m for m in warnings if m.startswith("wrong passcode")]
    lockouts = [m for m in warnings if "locked out" in m]
    assert len(failures) == 3 and all(HOME in m and "client 7" in m for m in failures)
    assert failures[-1].endswith("failure 3 of this client, 3 of this address")
    assert lockouts == ["passcode attempts of client 7 locked out for 600 s after 3 wrong passcodes"]
    assert any("unlocked by client 7" in r.getMessage() and r.levelno == logging.INFO for r in caplog.records)
    assert all(PASSCODE not in r.getMessage() and "wrong-guess" not in r.getMessage() for r in caplog.records)


def test_new_clients_from_one_address_share_its_limit_and_other_addresses_do_not():
    clock = Clock()
    a = _access(clock, client_lockout_after=5, address_lockout_after=4, lockout_s=900.0)
    for client in range(4):  # a reconnect for every guess: a new client id each time
        clock.t += 120.0
        assert a.unlock("wrong-guess", client=client, address=HOME).compared
    clock.t += 120.0
    r = a.unlock(PASSCODE, client=99, address=HOME)
    assert not r.compared and r.locked and r.retry_after_s == 900.0 - 120.0
    assert a.unlock(PASSCODE, client=100, address="192.168.1.21").role == "pilot"  # the pilot elsewhere
    # one host's IPv6 addresses are one /64; an IPv4-mapped address is the IPv4 one
    for i in range(4):
        clock.t += 120.0
        assert a.unlock("wrong-guess", client=200 + i, address=f"2001:db8:1:2::{i + 1:x}").compared
    assert not a.unlock(PASSCODE, client=300, address="2001:db8:1:2:ffff::9").compared
    assert a.unlock(PASSCODE, client=301, address="2001:db8:1:3::1").role == "pilot"
    assert address_key("::ffff:192.168.1.20") == HOME == address_key(HOME)
    assert address_key("2001:db8:1:2::1") == "2001:db8:1:2::/64" and address_key("unknown") == "unknown"


def test_failures_are_forgotten_after_the_lockout_time_and_the_right_passcode_clears_its_client():
    clock = Clock()
    a = _access(clock, first_wait_s=1.0, client_lockout_after=3, address_lockout_after=5, lockout_s=300.0)
    a.unlock("wrong-guess", client=1, address=HOME)
    clock.t += 1.0
    a.unlock("wrong-guess", client=1, address=HOME)
    clock.t += 2.0
    assert a.unlock(PASSCODE, client=1, address=HOME).role == "pilot"
    clock.t += 0.5
    r = a.unlock("wrong-guess", client=1, address=HOME)  # the client's count starts again: 1 failure
    assert r.compared and not r.locked and r.retry_after_s == 4.0  # ... but its address remembers 3
    clock.t += 300.0
    r = a.unlock("wrong-guess", client=1, address=HOME)
    assert r.compared and r.retry_after_s == 1.0  # all forgotten: a first failure again
    assert a.wait_s(client=1, address=HOME) == 1.0 and a.wait_s(client=2, address="10.0.0.1") == 0.0


def test_the_book_of_failures_stays_bounded():
    clock = Clock()
    a = _access(clock, lockout_s=60.0)
    for i in range(5000):
        clock.t += 0.1
        a.unlock("wrong-guess", client=i, address=f"10.{i // 65536}.{i // 256 % 256}.{i % 256}")
    assert len(a._failures) <= 2 * (600 * 2) + 1024  # what 60 s of failures hold, plus the slack


def test_bad_limits_and_arguments_are_refused_naming_the_field():
    for kwargs, field in [
        ({"first_wait_s": 0.0}, "first_wait_s"),
        ({"max_wait_s": float("nan")}, "max_wait_s"),
        ({"lockout_s": -1.0}, "lockout_s"),
        ({"client_lockout_after": 0}, "client_lockout_after"),
        ({"address_lockout_after": True}, "address_lockout_after"),
        ({"first_wait_s": 5.0, "max_wait_s": 2.0}, "first_wait_s"),
        ({"max_wait_s": 100.0, "lockout_s": 50.0}, "max_wait_s"),
    ]:
        with pytest.raises(ValueError, match=f"^{field}"):
            AttemptLimits(**kwargs)
    a = _access()
    with pytest.raises(ValueError, match=r"^attempt"):
        a.unlock(None, client=1, address=HOME)
    with pytest.raises(ValueError, match=r"^client"):
        a.unlock(PASSCODE, client=None, address=HOME)
    with pytest.raises(ValueError, match=r"^address"):
        a.unlock(PASSCODE, client=1, address=None)
    with pytest.raises(ValueError, match=r"^limits"):
        Access(host="127.0.0.1", passcode=PASSCODE, limits={"lockout_s": 1})
    with pytest.raises(ValueError, match=r"^clock"):
        Access(host="127.0.0.1", passcode=PASSCODE, clock=12.0)


# Time in quarter seconds, so that every sum of times and waits is exact and the window edges
# below mean what the limiter means.
_steps = st.lists(
    st.tuples(
        st.one_of(st.integers(0, 8), st.integers(0, 4000), st.sampled_from([3596, 3600, 3604])).map(lambda q: q / 4),
        st.integers(0, 3),  # which client (a reconnect: another id)
        st.integers(0, 1),  # which of two addresses
    ),
    max_size=80,
)
_limits = st.builds(
    AttemptLimits,
    first_wait_s=st.sampled_from([0.25, 1.0, 2.0]),
    max_wait_s=st.sampled_from([4.0, 60.0]),
    client_lockout_after=st.integers(1, 6),
    address_lockout_after=st.integers(1, 12),
    lockout_s=st.sampled_from([60.0, 900.0]),
)


@settings(max_examples=200, deadline=None)
@given(limits=_limits, steps=_steps)
def test_property_never_more_than_n_wrong_passcodes_compared_within_a_lockout(limits, steps):
    """Whatever the times and the clients, a guesser who does not know the passcode gets at most
    ``address_lockout_after`` compared attempts from one address, and ``client_lockout_after``
    from one client, in any window of ``lockout_s``; and each refused attempt is told a wait."""
    clock = Clock(0.0)
    a = Access(host="0.0.0.0", passcode=PASSCODE, limits=limits, clock=clock)
    compared: dict[tuple, list[float]] = {}
    for dt, client, addr in steps:
        clock.t += dt
        address = ("10.0.0.1", "10.0.0.2")[addr]
        client_id = addr * 10 + client  # a client id has one address
        n = a.comparisons
        r = a.unlock("not-the-passcode", client=client_id, address=address)
        assert r.role == "observer"
        assert a.comparisons == n + r.compared
        assert r.compared or r.retry_after_s > 0.0
        if r.compared:
            compared.setdefault(("address", address), []).append(clock.t)
            compared.setdefault(("client", client_id), []).append(clock.t)
    for (kind, _), times in compared.items():
        most = limits.address_lockout_after if kind == "address" else limits.client_lockout_after
        for t0 in times:
            assert sum(t0 <= t < t0 + limits.lockout_s for t in times) <= most


@settings(max_examples=200, deadline=None)
@given(limits=_limits, steps=_steps, who=st.integers(0, 3), addr=st.integers(0, 1))
def test_property_the_right_passcode_is_accepted_once_the_wait_is_over(limits, steps, who, addr):
    """After any wrong attempts, the right passcode is refused (not compared) until the wait the
    limiter gave, and accepted from then on."""
    clock = Clock(0.0)
    a = Access(host="0.0.0.0", passcode=PASSCODE, limits=limits, clock=clock)
    for dt, client, a_index in steps:
        clock.t += dt
        a.unlock("not-the-passcode", client=a_index * 10 + client, address=("10.0.0.1", "10.0.0.2")[a_index])
    client_id, address = addr * 10 + who, ("10.0.0.1", "10.0.0.2")[addr]
    wait = a.wait_s(client=client_id, address=address)
    assert 0.0 <= wait <= limits.lockout_s
    if wait > 0.0:
        n = a.comparisons
        r = a.unlock(PASSCODE, client=client_id, address=address)
        assert not r.compared and r.role == "observer" and r.retry_after_s == wait
        clock.t += wait - min(wait, 0.25) / 2
        assert not a.unlock(PASSCODE, client=client_id, address=address).compared
        assert a.comparisons == n
        clock.t += min(wait, 0.25) / 2
    assert a.unlock(PASSCODE, client=client_id, address=address) == Unlock("pilot", compared=True)


# -- the peer address of a real viser client ------------------------------------------------------


def test_the_peer_address_of_a_real_viser_client(viser_client):
    import viser

    from console.browser import free_port

    port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    seen: list[tuple[int, str]] = []
    connected = threading.Event()

    def on_connect(client):
        seen.append((client.client_id, peer_address(server, client.client_id)))
        connected.set()

    server.on_client_connect(on_connect)
    try:
        with viser_client(port, source="127.0.0.2"):
            assert connected.wait(10), "the server did not see the client connect"
            ((client_id, address),) = seen
            assert address == "127.0.0.2"  # where the socket really came from, not the server's host
        assert peer_address(server, client_id + 1000) == "unknown"
        assert peer_address(object(), client_id) == "unknown"
    finally:
        server.stop()
