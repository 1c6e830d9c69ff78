"""The console session tests' fixtures: a fresh pool session for every test, built without its
loop thread (a test drives it with ``apply_commands()`` and ``tick()``)."""

import pytest

from console.session import Session
from sim.scenario import load_scenario


@pytest.fixture(scope="module")
def pool_scenario():
    return load_scenario("pool")


@pytest.fixture
def session(pool_scenario, tmp_path):
    s = Session(pool_scenario, speed=0.0, workspace=tmp_path / "workspace")  # files a test makes stay in its tmp
    yield s
    s.close()
