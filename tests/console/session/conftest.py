"""The console session tests' fixtures: a fresh pool session for every test, built without its
loop thread (a test drives it with ``apply_commands()`` and ``tick()``)."""

import pytest

from console.session import Session
from sim.scenario import load_scenario


@pytest.fixture(scope="module")
def pool_scenario():
    return load_scenario("pool")


@pytest.fixture
def session(pool_scenario):
    s = Session(pool_scenario, speed=0.0)
    yield s
    s.close()
