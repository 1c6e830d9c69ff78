"""The console's session without a browser: roles, config application, the cloud's chunks."""

import math

import numpy as np
import pytest

from console.access import Access, AccessError, is_loopback
from console.chunks import ChunkBook
from console.session import Session
from console.ui.controls import TUNABLES, config_value, control_spec
from core.config import Config, ConfigError, load_config
from core.types import Cloud
from sim.scenario import load_scenario


def _cloud(n, z=-2.0, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    pts[:, 2] = z
    return Cloud(pts, np.zeros(n), np.full(n, 200, np.uint8))


@pytest.fixture(scope="module")
def session():
    s = Session(load_scenario("pool"), speed=0.0)
    yield s
    s.close()


# -- roles -----------------------------------------------------------------------------------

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


def test_an_observer_cannot_change_anything(session):
    before = session.config.frontier.threshold
    for call in (lambda: session.set_param("frontier.threshold", 200, role="observer"),
                 lambda: session.emergency_stop(True, role="observer"),
                 lambda: session.set_speed(1.0, role="observer"),
                 lambda: session.set_waypoints([[0.0, 0.0, -2.0]], role="observer"),
                 lambda: session.reset(role="observer")):
        with pytest.raises(AccessError, match="pilot"):
            call()
    assert session.config.frontier.threshold == before
    with pytest.raises(ValueError, match="role"):
        session.set_param("frontier.threshold", 200, role="admin")


# -- config application --------------------------------------------------------------------------

def test_a_parameter_applies_on_the_next_step(session):
    session.set_param("frontier.threshold", 231, role="pilot")
    assert session.config.frontier.threshold == 231
    assert session.autonomy.config.frontier.threshold != 231  # not yet: queued for the loop
    session._drain_commands()
    session.tick()
    assert session.autonomy.config.frontier.threshold == 231
    assert session.autonomy.perception.extractor.config.threshold == 231


def test_bad_values_are_refused_by_name_and_nothing_changes(session):
    version = session.config_version
    with pytest.raises(ConfigError, match="frontier.threshold"):
        session.set_param("frontier.threshold", 300, role="pilot")
    with pytest.raises(ConfigError, match="pantilt.sweep_min_deg"):
        session.set_param("pantilt.sweep_min_deg", 10.0, role="pilot")  # above sweep_max_deg
    with pytest.raises(ConfigError, match="nosuch"):
        session.set_param("planner.nosuch", 1.0, role="pilot")
    with pytest.raises(ConfigError, match="index"):
        session.set_param("mpc.q_diag[12]", 1.0, role="pilot")
    with pytest.raises(ConfigError, match="finite"):
        session.set_param("planner.max_vel_m_s", math.nan, role="pilot")
    assert session.config_version == version


def test_an_element_of_a_list_field_and_the_odometry_reach_the_vehicle(session):
    session.set_param("mpc.q_diag[5]", 111.0, role="pilot")
    session.set_param("odometry.sigma_m", 0.25, role="pilot")
    session._drain_commands()
    session.tick()
    assert session.autonomy.config.mpc.q_diag[5] == 111.0
    assert session.autonomy.config.mpc.q_diag[0] == Config().mpc.q_diag[0]
    assert session.vehicle.odometry.config.sigma_m == 0.25


def test_save_config_writes_toml_that_loads_back_equal(session, tmp_path):
    session.set_param("planner.inflation_m", 0.75, role="pilot")
    path = session.save_config(tmp_path / "tuned.toml", role="pilot")
    assert load_config(path) == session.config
    with pytest.raises(ValueError, match=".toml"):
        session.save_config(tmp_path / "tuned.txt", role="pilot")


def test_mission_edits_are_checked_and_applied(session):
    with pytest.raises(ValueError, match="outside the water"):
        session.add_waypoint([0.0, 0.0, 3.0], role="pilot")
    with pytest.raises(ValueError, match="no waypoint 9"):
        session.move_waypoint(9, [0.0, 0.0, -2.0], role="pilot")
    n = len(session.waypoints_m)
    session.add_waypoint([1.0, 2.0, -3.0], role="pilot")
    session.move_waypoint(n, [2.0, 2.0, -3.0], role="pilot")
    session._drain_commands()
    assert len(session.autonomy.waypoints_m) == n + 1
    np.testing.assert_allclose(session.autonomy.waypoints_m[-1], [2.0, 2.0, -3.0])


def test_emergency_stop_reaches_the_autonomy_before_the_next_step(session):
    session.emergency_stop(True, role="pilot")
    session._drain_commands()
    assert session.autonomy.emergency_stop
    alerts, _ = session.alerts_since(0)
    assert any(a.title == "Emergency stop" for a in alerts)
    session.emergency_stop(False, role="pilot")
    session._drain_commands()
    assert not session.autonomy.emergency_stop


def test_every_control_comes_from_a_config_field():
    c = Config()
    for t in TUNABLES:
        spec = control_spec(c, t)
        base = t.path.split("[")[0]
        assert spec["hint"].startswith(base) and Config.describe(base)["doc"] in spec["hint"]
        assert spec["value"] == config_value(c, t.path)
        if spec["kind"] == "slider":
            meta = Config.describe(base)
            assert meta["lo"] is None or spec["lo"] >= meta["lo"]
            assert meta["hi"] is None or spec["hi"] <= meta["hi"]
    kinds = {control_spec(c, t)["kind"] for t in TUNABLES}
    assert kinds == {"slider", "dropdown", "checkbox", "number"}


# -- the cloud's chunks --------------------------------------------------------------------------

def test_chunks_are_closed_once_and_never_resent():
    book = ChunkBook(min_chunk_points=100, max_wait_s=1.0, merge_every=1000)
    book.add(_cloud(60), t_s=0.0)
    assert book.flush(t_s=0.1) == 0  # too few, too early
    book.add(_cloud(60, seed=1), t_s=0.1)
    assert book.flush(t_s=0.2) == 120
    gen, ops, cursor, reset = book.ops_since(-1, 0)
    assert reset and [o.kind for o in ops] == ["add"] and len(ops[0].points_m) == 120
    assert ops[0].points_m.dtype == np.float32
    book.add(_cloud(10, seed=2), t_s=0.3)
    assert book.flush(t_s=1.4) == 10  # waited long enough
    gen2, ops2, cursor2, reset2 = book.ops_since(gen, cursor)
    assert not reset2 and gen2 == gen and len(ops2) == 1 and len(ops2[0].points_m) == 10
    assert book.ops_since(gen2, cursor2)[1] == []
    assert book.drawn_points == 130


def test_small_chunks_are_merged_and_removals_trigger_a_rebuild():
    book = ChunkBook(min_chunk_points=1, merge_every=3, rebuild_fraction=0.2)
    for i in range(3):
        book.add(_cloud(10, seed=i), t_s=float(i))
        book.flush(t_s=float(i))
    _, ops, _, _ = book.ops_since(-1, 0)
    live = {}
    for o in ops:
        if o.kind == "add":
            live[o.chunk_id] = len(o.points_m)
        else:
            del live[o.chunk_id]
    assert list(live.values()) == [30]  # three small chunks became one
    book.add(None, t_s=4.0, removed=5)
    assert not book.needs_rebuild()
    book.add(None, t_s=4.0, removed=2)
    assert book.needs_rebuild()
    gen = book.generation
    book.rebuild(_cloud(25))
    g, ops, _, reset = book.ops_since(gen, 99)
    assert reset and g == gen + 1 and sum(len(o.points_m) for o in ops) == 25
    assert book.removed_since_rebuild == 0


def test_the_op_log_stays_bounded_and_a_reader_left_behind_gets_the_live_chunks():
    book = ChunkBook(min_chunk_points=1, merge_every=4, max_ops=16)
    gen, _, cursor, _ = book.ops_since(-1, 0)
    first = None
    for i in range(200):
        book.add(_cloud(5, seed=i), t_s=float(i))
        book.flush(t_s=float(i))
        if i == 0:
            first = book.ops_since(gen, cursor)  # a reader that then falls far behind
    assert len(book._ops) <= 16
    g, ops, end, reset = book.ops_since(first[0], first[2])
    assert reset and g == gen and all(o.kind == "add" for o in ops)
    assert sum(len(o.points_m) for o in ops) == book.drawn_points == 200 * 5
    assert book.ops_since(g, end) == (g, [], end, False)  # and it is then up to date


def test_the_session_cloud_follows_the_map(session):
    session.reset(role="pilot")
    session._drain_commands()
    for _ in range(60):  # 3 s: about 30 sonar frames
        session.tick()
    session.chunks.flush(t_s=session.vehicle.time_s, force=True)
    mapped = len(session.autonomy.perception.cloud())
    assert mapped > 0
    # what was drawn is what entered the map (chunks), give or take what the filter removed since
    assert session.chunks.drawn_points >= mapped * 0.8
    session._publish(force=True)
    snap = session.snapshot
    assert snap.points == session.chunks.drawn_points and snap.fan_image is not None
    assert snap.frontier_count == len(session.autonomy.perception.last_frontier)
    assert snap.series["t"].size > 10 and np.isfinite(snap.series["thrust0"][-1])


def test_speed_is_checked():
    with pytest.raises(ValueError, match="speed"):
        Session._check_speed(-1.0)
    with pytest.raises(ValueError, match="speed"):
        Session._check_speed(math.nan)


@pytest.mark.slow
def test_measure_structures_runs_beside_the_loop_and_a_reset_clears_it():
    s = Session(load_scenario("piers"), speed=0.0)
    try:
        with pytest.raises(ValueError, match="role"):
            s.measure_structures(role="guest")
        for _ in range(int(15.0 / s.dt_s)):  # 15 s: more than one sweep of the head
            s.tick()
        s.measure_structures(role="observer")  # any role: it changes nothing
        s._drain_commands()
        while s._measuring.is_alive():
            s.tick()  # the loop goes on while the fit runs
        (pier,) = s.structures["structures"]  # the ROV faces pier II only
        assert pier["true_diameter_m"] == pytest.approx(1.973) and pier["error_m"] < 0.1
        assert s.structures["points"] > 1000 and s.structures_version == 1
        alerts, _ = s.alerts_since(0)
        assert alerts[-1].title == "Structures" and "1 found" in alerts[-1].body
        # turn to pier III (bearing 39.4 deg from the station), sweep, measure again: two piers
        # and the spacing between them, as the paper's Table 2 is made
        with pytest.raises(AccessError):
            s.set_hold_heading(39.4, role="observer")
        with pytest.raises(ValueError, match="heading"):
            s.set_hold_heading(float("nan"), role="pilot")
        s.set_hold_heading(39.4, role="pilot")
        s._drain_commands()
        for _ in range(int(20.0 / s.dt_s)):
            s.tick()
        s.measure_structures(role="observer")
        s._drain_commands()
        while s._measuring.is_alive():
            s.tick()
        found = s.structures["structures"]
        assert len(found) == 2 and all(p["error_m"] < 0.1 for p in found), found
        (spacing,) = s.structures["spacings_m"]
        assert spacing == pytest.approx(6.702, abs=0.1)
        s.reset(role="pilot")
        s._drain_commands()
        assert s.structures is None and s.structures_version == 3
    finally:
        s.close()
