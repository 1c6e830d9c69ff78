"""Shared by the console's tests: one real recording of the pool mission, made once per run by
the real runner (15 s simulated), for the replay tests with and without a browser."""

import pytest

from core.recording import Recorder
from sim.runner import run_mission
from sim.scenario import load_scenario


@pytest.fixture(scope="session")
def pool_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "pool.mcap"
    rec = Recorder(path)
    try:
        run_mission(load_scenario("pool"), max_sim_s=15.0, recorder=rec)
    finally:
        rec.close()
    return path
