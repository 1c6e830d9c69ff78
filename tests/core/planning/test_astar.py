"""Budgeted 3D A*: paths through free cells, clear failures, the node and time budgets."""

import importlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core import native
from core.planning.astar import astar
from core.planning.occupancy import Occupancy

astar_module = importlib.import_module("core.planning.astar")  # the package exports the function


def _free_along(occ: Occupancy, path: np.ndarray) -> bool:
    seg = np.linspace(0.0, 1.0, 9)[:, None, None]
    pts = path[:-1][None] + seg * (path[1:] - path[:-1])[None]
    return not occ.inflated(pts.reshape(-1, 3)).any()


def test_free_map_gives_a_nearly_straight_path(build):
    occ = Occupancy(build.config())
    r = astar(occ, [-5.0, -3.0, -4.0], [5.0, 2.0, -6.0], heuristic_weight=1.0, time_budget_ms=5000.0)
    assert r.ok and r.reason == ""
    np.testing.assert_allclose(r.path_m[0], [-5.0, -3.0, -4.0])
    np.testing.assert_allclose(r.path_m[-1], [5.0, 2.0, -6.0])
    straight = np.linalg.norm([10.0, 5.0, -2.0])
    assert straight <= r.length_m <= 1.15 * straight  # a 26-connected path is at most ~13 % longer
    assert _free_along(occ, r.path_m)


def test_goes_around_a_pillar_through_free_cells_only(build):
    occ = Occupancy(build.config())
    occ.add(build.pillar(0.0, 0.0, 0.5))
    r = astar(occ, [-4.0, 0.0, -5.0], [4.0, 0.0, -5.0], heuristic_weight=1.5, time_budget_ms=5000.0)
    assert r.ok
    assert _free_along(occ, r.path_m)
    assert np.abs(r.path_m[:, 1]).max() > 1.0  # it had to leave the line y = 0
    assert np.all(np.linalg.norm(np.diff(r.path_m, axis=0), axis=1) <= np.sqrt(3) * occ.resolution_m + 1e-9)


def test_enclosed_goal_fails_with_a_reason_within_the_node_budget(build):
    occ = Occupancy(build.config())
    occ.add(build.box_shell([2.0, -1.5, -6.5], [5.0, 1.5, -3.5]))  # a closed box around the goal
    goal = [3.5, 0.0, -5.0]
    assert not occ.inflated([goal])[0]
    r = astar(occ, [-6.0, 0.0, -5.0], goal, max_nodes=2000, time_budget_ms=10000.0)
    assert not r.ok and "node budget" in r.reason and r.expanded == 2000
    assert r.path_m.shape == (0, 3)


def test_time_budget_stops_the_search(build):
    occ = Occupancy(build.config())
    occ.add(build.box_shell([2.0, -1.5, -6.5], [5.0, 1.5, -3.5]))
    r = astar(occ, [-6.0, 0.0, -5.0], [3.5, 0.0, -5.0], max_nodes=10_000_000, time_budget_ms=20.0)
    # The budget, not the node limit, ended it: how soon after 20 ms is a benchmark figure
    # (`tiltscan bench planner`), not something a unit test can assert on a loaded machine.
    assert not r.ok and "time budget" in r.reason
    assert r.elapsed_ms >= 20.0 and 0 < r.expanded < 10_000_000


def test_no_time_budget_leaves_only_the_node_budget(build):
    occ = Occupancy(build.config())
    occ.add(build.box_shell([2.0, -1.5, -6.5], [5.0, 1.5, -3.5]))
    r = astar(occ, [-6.0, 0.0, -5.0], [3.5, 0.0, -5.0], max_nodes=3000, time_budget_ms=None)
    assert not r.ok and "node budget" in r.reason and r.expanded == 3000
    with pytest.raises(ValueError, match="time_budget_ms"):
        astar(occ, [-6.0, 0.0, -5.0], [0.0, 0.0, -5.0], time_budget_ms=0.0)


def test_small_enclosure_is_exhausted_and_reported_as_no_path(build):
    occ = Occupancy(build.config())
    occ.add(build.box_shell([-1.5, -1.5, -6.5], [1.5, 1.5, -3.5]))
    r = astar(occ, [0.0, 0.0, -5.0], [6.0, 0.0, -5.0], max_nodes=100000, time_budget_ms=10000.0)
    assert not r.ok and "no free path" in r.reason and r.expanded > 0


def test_blocked_ends_and_bad_input(build):
    occ = Occupancy(build.config())
    occ.add(build.pillar(0.0, 0.0, 0.5))
    r = astar(occ, [0.8, 0.0, -5.0], [4.0, 0.0, -5.0])
    assert not r.ok and "start" in r.reason
    r = astar(occ, [4.0, 0.0, -5.0], [0.0, 0.9, -5.0])
    assert not r.ok and "goal" in r.reason
    with pytest.raises(ValueError, match=r"goal_m.*outside"):
        astar(occ, [4.0, 0.0, -5.0], [40.0, 0.0, -5.0])
    with pytest.raises(ValueError, match=r"start_m.*non-finite"):
        astar(occ, [np.nan, 0.0, -5.0], [4.0, 0.0, -5.0])
    with pytest.raises(ValueError, match="max_nodes"):
        astar(occ, [4.0, 0.0, -5.0], [5.0, 0.0, -5.0], max_nodes=0)
    with pytest.raises(ValueError, match="time_budget_ms"):
        astar(occ, [4.0, 0.0, -5.0], [5.0, 0.0, -5.0], time_budget_ms=-1.0)


@pytest.fixture(scope="module")
def cluttered(build):
    """Two maps for the compiled-vs-Python comparison: pillars and a box shell (a closed room)."""
    occ = Occupancy(build.config())
    occ.add(np.concatenate([build.pillar(x, y, 0.4) for x, y in ((-3, 0), (0, 2), (2, -2), (4, 3))]))
    room = Occupancy(build.config(astar_near_margin_m=0.3))
    room.add(build.box_shell([2.0, -1.5, -6.5], [5.0, 1.5, -3.5]))
    return occ, room


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.integers(0, 1),
    st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(-9, -1)),
    st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(-9, -1)),
    st.sampled_from([1.0, 1.2, 1.5, 3.0]),
    st.sampled_from([0.0, 0.5, 2.0]),
    st.sampled_from([50, 600, 30000]),
)
def test_compiled_search_is_the_python_search_step_for_step(cluttered, which, start, goal, weight, near, nodes):
    if native.find_compiler() is None:
        pytest.skip("no C compiler: only the Python search runs")
    occ = cluttered[which]
    kw = {"max_nodes": nodes, "time_budget_ms": None, "heuristic_weight": weight, "near_cost": near}
    fast = astar(occ, start, goal, **kw)
    assert astar_module.native_error() is None
    ref = astar(occ, start, goal, native=False, **kw)
    assert (fast.ok, fast.reason, fast.expanded) == (ref.ok, ref.reason, ref.expanded)
    assert fast.path_m.tobytes() == ref.path_m.tobytes() and fast.length_m == ref.length_m


def test_without_a_compiler_the_python_search_runs(build, monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(astar_module, "_NATIVE", astar_module._NATIVE.fresh())
    occ = Occupancy(build.config())
    occ.add(build.pillar(0.0, 0.0, 0.5))
    r = astar(occ, [-4.0, 0.0, -5.0], [4.0, 0.0, -5.0], heuristic_weight=1.5, time_budget_ms=None)
    assert r.ok and "no C compiler" in (astar_module.native_error() or "")
    assert (
        r.path_m.tobytes()
        == astar(
            occ, [-4.0, 0.0, -5.0], [4.0, 0.0, -5.0], heuristic_weight=1.5, time_budget_ms=None, native=False
        ).path_m.tobytes()
    )


def test_the_planner_builds_the_compiled_search_before_its_first_replan(build, monkeypatch, tmp_path, caplog):
    """A running loop must not wait for the C compiler at its first replan: the planning stage
    builds (or loads) the search when it is made, and says so when the Python loop must run."""
    from core.planning.replan import Planner

    monkeypatch.setattr(astar_module, "_NATIVE", astar_module._NATIVE.fresh())
    planner = Planner(build.config())
    assert astar_module._NATIVE.decided  # decided before any search ran
    assert planner.native_error == astar_module.native_error()
    if native.find_compiler() is not None:
        assert planner.native_error is None and astar_module._NATIVE.get() is not None
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(astar_module, "_NATIVE", astar_module._NATIVE.fresh())
    with caplog.at_level("WARNING", logger="core.planning.replan"):
        planner = Planner(build.config())
    assert "no C compiler" in (planner.native_error or "")
    assert "Python search loop" in caplog.text
