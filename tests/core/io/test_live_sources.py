"""The command line's live sources: ``--vehicle mavlink:URL`` and ``--sonar oculus:HOST[:PORT]``."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.io.live_sources import (
    OCULUS_DATA_PORT,
    MavlinkSource,
    SonarSource,
    parse_sonar_source,
    parse_vehicle_source,
)


@pytest.mark.parametrize(
    ("text", "expected", "listens"),
    [
        ("mavlink:udpin:0.0.0.0:14550", MavlinkSource("udpin", "0.0.0.0", 14550), True),
        ("mavlink:udpout:192.168.2.2:14550", MavlinkSource("udpout", "192.168.2.2", 14550), False),
        ("mavlink:udp:127.0.0.1:0", MavlinkSource("udp", "127.0.0.1", 0), True),
        ("mavlink:tcp:blueos.local:5777", MavlinkSource("tcp", "blueos.local", 5777), False),
        ("mavlink:tcpin:0.0.0.0:5760", MavlinkSource("tcpin", "0.0.0.0", 5760), True),
    ],
)
def test_vehicle_sources_are_pymavlink_urls(text, expected, listens):
    source = parse_vehicle_source(text)
    assert source == expected and source.listens is listens
    assert source.url == f"{expected.scheme}:{expected.host}:{expected.port}"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("udpin:0.0.0.0:14550", "is not a vehicle this console can drive; expected mavlink:URL"),
        ("ros:/odom", "is not a vehicle this console can drive"),
        ("mavlink:serial:/dev/ttyACM0:115200", "is not a MAVLink connection this console takes; expected one of udpin"),
        ("mavlink:udpin:0.0.0.0", "no port in 'mavlink:udpin:0.0.0.0'"),
        ("mavlink:udpin:0.0.0.0:port", "the port 'port' in 'mavlink:udpin:0.0.0.0:port' is not a number"),
        ("mavlink:udpin:0.0.0.0:70000", "the port 70000 in 'mavlink:udpin:0.0.0.0:70000' must be in 0..65535"),
        ("mavlink:udpout:192.168.2.1:0", "the port 0 in 'mavlink:udpout:192.168.2.1:0' must be in 1..65535"),
        ("mavlink:tcp::5760", "no host in 'mavlink:tcp::5760'"),
        ("mavlink:tcp:bad host:5760", "'bad host' in 'mavlink:tcp:bad host:5760' is not a host name or an address"),
        ("mavlink:tcp:fe80::1:5760", "pymavlink's UDP and TCP links take an IPv4 address or a host name"),
        ("mavlink:tcp:[::1]:5760", "pymavlink's UDP and TCP links take an IPv4 address or a host name"),
    ],
)
def test_bad_vehicle_sources_are_refused_naming_what_is_wrong(text, message):
    with pytest.raises(ValueError, match="--vehicle: ") as err:
        parse_vehicle_source(text)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("oculus:192.168.2.10", SonarSource("192.168.2.10", OCULUS_DATA_PORT)),
        ("oculus:127.0.0.1:40123", SonarSource("127.0.0.1", 40123)),
        ("oculus:sonar.local", SonarSource("sonar.local", 52100)),
        ("oculus:[fe80::2]:52100", SonarSource("fe80::2", 52100)),
        ("oculus:[::1]", SonarSource("::1", 52100)),
    ],
)
def test_sonar_sources(text, expected):
    assert parse_sonar_source(text) == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("192.168.2.10", "is not a sonar this console reads; expected oculus:HOST[:PORT]"),
        ("blueview:192.168.2.10", "is not a sonar this console reads"),
        ("oculus:", "no host in 'oculus:'"),
        ("oculus:192.168.2.10:0", "the port 0 in 'oculus:192.168.2.10:0' must be in 1..65535"),
        ("oculus:192.168.2.10:x", "the port 'x' in 'oculus:192.168.2.10:x' is not a number"),
        ("oculus:[::1]52100", "expected ':PORT' after ']'"),
        ("oculus:fe80::1", "put an IPv6 address in brackets"),
        ("oculus:[fe80::1", "an unclosed '['"),
        ("oculus:[nothost]:52100", "'nothost' in 'oculus:[nothost]:52100' is not an IPv6 address"),
    ],
)
def test_bad_sonar_sources_are_refused_naming_what_is_wrong(text, message):
    with pytest.raises(ValueError, match="--sonar: ") as err:
        parse_sonar_source(text)
    assert message in str(err.value)


@given(st.text(max_size=40))
def test_any_text_parses_or_is_refused_with_a_value_error(text):
    """Nothing else escapes; what parses is given back as it was meant (the URL round-trips)."""
    try:
        source = parse_vehicle_source(text)
    except ValueError as exc:
        assert str(exc).startswith("--vehicle: ")
    else:
        assert parse_vehicle_source(f"mavlink:{source.url}") == source
    try:
        sonar = parse_sonar_source(text)
    except ValueError as exc:
        assert str(exc).startswith("--sonar: ")
    else:
        assert 1 <= sonar.port <= 65535 and sonar.host


def test_non_strings_are_refused():
    with pytest.raises(ValueError, match="--vehicle: expected a string"):
        parse_vehicle_source(None)
    with pytest.raises(ValueError, match="--sonar: expected a string"):
        parse_sonar_source(52100)
