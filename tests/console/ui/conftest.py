"""The console views' tests: one real snapshot of a pool session (one tick, no loop thread),
which a test varies with ``dataclasses.replace``."""

import pytest

from console.session import Session
from sim.scenario import load_scenario


@pytest.fixture(scope="module")
def snapshot():
    s = Session(load_scenario("pool"), speed=0.0)
    try:
        s.tick()
        s.publish()
        yield s.snapshot
    finally:
        s.close()
