"""The console's roles: who is a pilot, and what unlocks the role."""

import pytest

from console.access import Access, is_loopback


def test_a_public_host_needs_a_passcode():
    with pytest.raises(ValueError, match="--passcode"):
        Access(host="0.0.0.0", passcode=None)
    assert Access(host="0.0.0.0", passcode="x").initial_role() == "observer"
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("192.168.1.4")


def test_the_passcode_unlocks_the_pilot_role_and_nothing_else_does():
    a = Access(host="127.0.0.1", passcode="reef")
    assert a.initial_role() == "observer"
    assert a.unlock("reef") == "pilot"
    assert a.unlock("Reef") == "observer" and a.unlock("") == "observer"
    assert Access(host="127.0.0.1", passcode=None).initial_role() == "pilot"
