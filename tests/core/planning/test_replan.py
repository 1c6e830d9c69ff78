"""The planning stage: waypoints in order, local goals, replanning triggers, stop-and-hold."""

import itertools
import math

import numpy as np
import pytest

from core.planning.ego import PlanResult
from core.planning.replan import TRANSITIONS, Planner
from core.types import PLANNER_MODES, PlannerMode


def _fly(planner, out, t, seconds, dt=0.1):
    """Perfect tracking: the vehicle sits on the reference; returns (out, t, the new events)."""
    events = []
    end = t + seconds
    while t < end - 1e-9 and out.status.mode not in ("done",):
        t += dt
        pos, vel, _ = out.trajectory.sample(t)
        out = planner.step(t, position_m=pos, velocity_m_s=vel)
        events.extend(out.events)
    return out, t, events


def _kinds(events):
    return [e.kind for e in events]


def _collides(planner, traj, t_from=None):
    t = np.linspace(traj.t0_s if t_from is None else t_from, traj.t_end_s, 4000)
    return bool(planner.occupancy.inflated(traj.sample_many(t)[0]).any())


def test_waypoints_are_taken_in_order_until_the_mission_completes(build):
    planner = Planner(build.config())
    wps = [[-2.0, 0.0, -4.0], [-2.0, 2.0, -5.0], [0.0, 2.0, -5.0]]
    out = planner.step(0.0, position_m=[-4.0, 0.0, -4.0], velocity_m_s=[0, 0, 0], waypoints_m=wps)
    assert _kinds(out.events) == ["mission", "replanned"]
    assert out.status.mode == "tracking" and out.status.waypoint_count == 3
    np.testing.assert_allclose(out.trajectory.end_m, wps[0], atol=1e-9)
    out, t, events = _fly(planner, out, 0.0, 120.0)
    reached = [e.detail for e in events if e.kind == "waypoint_reached"]
    assert [d.split()[1] for d in reached] == ["0", "1", "2"]
    assert _kinds(events)[-1] == "mission_complete" and out.status.mode == "done"
    assert out.status.waypoint_index == 3
    assert np.linalg.norm(out.trajectory.sample(t + 100.0)[0] - wps[-1]) <= planner.config.goal_tolerance_m


def test_replans_at_the_configured_rate(build):
    planner = Planner(build.config(replan_rate_hz=2.0))
    out = planner.step(0.0, position_m=[-8.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[8.0, 0.0, -5.0]])
    first = list(out.events)
    out, _t, events = _fly(planner, out, 0.0, 5.0)
    times = [e.t_s for e in first + events if e.kind == "replanned"]
    assert len(times) == 11  # t = 0, 0.5, ..., 5.0
    assert np.allclose(np.diff(times), 0.5)
    assert "failure" not in _kinds(events)


def test_a_newly_mapped_obstacle_on_the_path_triggers_an_immediate_replan_around_it(build):
    planner = Planner(build.config(replan_rate_hz=0.1))
    out = planner.step(0.0, position_m=[-8.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[8.0, 0.0, -5.0]])
    out, t, _ = _fly(planner, out, 0.0, 2.0)
    pos, vel, _ = out.trajectory.sample(t)
    unrelated = build.cloud(build.pillar(0.0, 8.0, 0.4))
    out = planner.step(t, position_m=pos, velocity_m_s=vel, cloud=unrelated)
    assert out.events == ()  # mapped, but nowhere near the path: no replan before the period
    old = out.trajectory
    assert out.guides_m == ()  # the straight plans in free water needed no A* guide
    out = planner.step(t + 0.1, position_m=pos, velocity_m_s=vel, cloud=build.cloud(build.pillar(0.0, 0.0, 0.5)))
    assert _kinds(out.events) == ["collision_replan"]
    assert out.guides_m and all(g.ndim == 2 and g.shape[1] == 3 for g in out.guides_m)  # the way round, for views
    assert _collides(planner, old, t + 0.1)
    assert not out.trajectory.is_hold and not _collides(planner, out.trajectory)
    p_new, v_new, _ = out.trajectory.sample(t + 0.1)
    p_old, v_old, _ = old.sample(t + 0.1)
    np.testing.assert_allclose(p_new, p_old, atol=1e-9)  # joins the old reference
    np.testing.assert_allclose(v_new, v_old, atol=1e-9)


def test_stop_and_hold_when_enclosed_never_a_colliding_trajectory(build):
    planner = Planner(build.config())
    start = np.array([0.0, 0.0, -5.0])
    out = planner.step(0.0, position_m=start, velocity_m_s=[0, 0, 0], waypoints_m=[[6.0, 0.0, -5.0]])
    assert out.status.mode == "tracking"
    cage = build.cloud(build.box_shell([-2.0, -2.0, -7.0], [2.0, 2.0, -3.0]))
    out = planner.step(0.1, position_m=start, velocity_m_s=[0, 0, 0], cloud=cage)
    kinds = _kinds(out.events)
    assert "failure" in kinds and kinds[-1] == "hold"
    assert out.trajectory.is_hold and out.status.mode == "holding" and out.status.reason
    assert out.status.reason == out.trajectory.hold_reason
    np.testing.assert_allclose(out.trajectory.sample(50.0)[0], out.trajectory.sample(0.1)[0])
    assert np.linalg.norm(out.trajectory.sample(0.1)[0] - start) < 0.05
    assert not planner.occupancy.inflated(out.trajectory.sample(0.1)[0][None])[0]
    # it keeps trying at the replan rate, and keeps holding without repeating the hold event
    out, _, events = _fly(planner, out, 0.1, 2.0)
    assert out.trajectory.is_hold and "hold" not in _kinds(events) and _kinds(events).count("failure") >= 3


def test_a_failed_periodic_replan_keeps_a_still_safe_trajectory(build, monkeypatch):
    planner = Planner(build.config())
    out = planner.step(0.0, position_m=[-8.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[8.0, 0.0, -5.0]])
    first = out.trajectory
    monkeypatch.setattr(planner.ego, "plan", lambda **kw: PlanResult(False, None, "simulated failure"))
    out, _, events = _fly(planner, out, 0.0, 1.0)
    assert out.trajectory is first and not out.trajectory.is_hold
    assert next(e.detail for e in events if e.kind == "failure") == "simulated failure; keeping the previous trajectory"


def test_the_local_goal_is_at_the_horizon_and_clipped_to_free_space(build):
    planner = Planner(build.config(planning_horizon_m=5.0))
    out = planner.step(0.0, position_m=[-8.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[8.0, 0.0, -5.0]])
    np.testing.assert_allclose(out.trajectory.end_m, [-3.0, 0.0, -5.0], atol=1e-9)
    np.testing.assert_allclose(out.status.local_goal_m, [-3.0, 0.0, -5.0], atol=1e-9)
    # an obstacle where the horizon point falls: the goal moves back along the path, to free space
    planner = Planner(build.config(planning_horizon_m=8.0))
    planner.step(
        0.0, position_m=[-8.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], cloud=build.cloud(build.pillar(0.0, 0.0, 0.5))
    )
    out = planner.step(0.1, position_m=[-8.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[8.0, 0.0, -5.0]])
    end = out.trajectory.end_m
    assert not planner.occupancy.inflated(end[None])[0]
    assert abs(end[1]) < 1e-9 and -1.4 <= end[0] <= -1.1  # just before the inflated pillar on the line


def test_a_waypoint_inside_an_obstacle_ends_in_a_hold_that_says_so(build):
    planner = Planner(build.config())
    planner.step(
        0.0, position_m=[-3.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], cloud=build.cloud(build.pillar(0.0, 0.0, 0.5))
    )
    out = planner.step(0.1, position_m=[-3.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[0.0, 0.0, -5.0]])
    out, _, events = _fly(planner, out, 0.1, 40.0)
    assert out.trajectory.is_hold and "inside an inflated obstacle" in out.status.reason
    assert "hold" in _kinds(events)


def test_escape_from_inside_the_inflation(build):
    planner = Planner(build.config())
    planner.step(
        0.0, position_m=[-5.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], cloud=build.cloud(build.pillar(0.0, 0.0, 0.5))
    )
    inside = np.array([-0.95, 0.0, -5.0])  # 0.45 m from the surface: inside the 0.6 m inflation
    assert planner.occupancy.inflated(inside[None])[0]
    out = planner.step(0.1, position_m=inside, velocity_m_s=[0, 0, 0], waypoints_m=[[-5.0, 0.0, -5.0]])
    assert _kinds(out.events)[-1] == "escape"
    traj = out.trajectory
    assert not planner.occupancy.inflated(traj.end_m[None])[0]
    pts = traj.sample_many(np.linspace(traj.t0_s, traj.t_end_s, 500))[0]
    assert not planner.occupancy.occupied(pts).any()
    out, _, _events = _fly(planner, out, 0.1, 60.0)
    assert out.status.mode == "done"


def test_the_modes_are_one_enum_and_move_only_along_the_transitions(build):
    assert PLANNER_MODES == ("idle", "tracking", "holding", "done")
    assert tuple(m.value for m in PlannerMode) == PLANNER_MODES and set(TRANSITIONS) == set(PlannerMode)
    assert PlannerMode.DONE not in TRANSITIONS[PlannerMode.IDLE]  # a mission is taken before it completes
    planner = Planner(build.config())
    seen = [planner.mode]
    out = planner.step(0.0, position_m=[-4.0, 0.0, -5.0], velocity_m_s=[0, 0, 0])
    seen.append(planner.mode)
    out = planner.step(0.1, position_m=[-4.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[-2.0, 0.0, -5.0]])
    seen.append(planner.mode)
    out, t, _ = _fly(planner, out, 0.1, 60.0)
    seen.append(planner.mode)
    assert out.status.mode == planner.mode.value
    out = planner.step(t + 0.1, position_m=[-2.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], waypoints_m=[[-4.0, 0.0, -5.0]])
    seen.append(planner.mode)
    assert seen == [PlannerMode.IDLE, PlannerMode.IDLE, PlannerMode.TRACKING, PlannerMode.DONE, PlannerMode.TRACKING]
    assert all(b in TRANSITIONS[a] or a is b for a, b in itertools.pairwise(seen))


def test_no_mission_is_an_idle_hold_with_the_given_yaw(build):
    planner = Planner(build.config())
    out = planner.step(0.0, position_m=[1.0, 2.0, -3.0], velocity_m_s=[0, 0, 0], yaw_rad=0.7)
    assert out.status.mode == "idle" and out.trajectory.is_hold and out.events == ()
    pos, vel, yaw = out.trajectory.sample(10.0)
    np.testing.assert_allclose(pos, [1.0, 2.0, -3.0])
    assert np.all(vel == 0.0) and yaw == pytest.approx(0.7)


def test_bad_input_gets_a_clear_error(build):
    planner = Planner(build.config())
    with pytest.raises(ValueError, match=r"waypoints_m\[1\].*finite"):
        planner.step(0.0, position_m=[0, 0, -5], velocity_m_s=[0, 0, 0], waypoints_m=[[1, 0, -5], [np.nan, 0, -5]])
    with pytest.raises(ValueError, match=r"waypoints_m\[0\].*outside the planner's map"):
        planner.step(0.0, position_m=[0, 0, -5], velocity_m_s=[0, 0, 0], waypoints_m=[[50.0, 0, -5]])
    with pytest.raises(ValueError, match=r"waypoints_m.*shape"):
        planner.step(0.0, position_m=[0, 0, -5], velocity_m_s=[0, 0, 0], waypoints_m=[1.0, 2.0])
    with pytest.raises(ValueError, match="position_m"):
        planner.step(0.0, position_m=[0, np.nan, -5], velocity_m_s=[0, 0, 0])
    with pytest.raises(ValueError, match="t_s"):
        planner.step(math.inf, position_m=[0, 0, -5], velocity_m_s=[0, 0, 0])
    with pytest.raises(ValueError, match="cloud"):
        planner.step(0.0, position_m=[0, 0, -5], velocity_m_s=[0, 0, 0], cloud=np.zeros((3, 3)))


def test_config_changes_regrid_the_map_and_reset_map_rebuilds_it(build):
    import dataclasses

    planner = Planner(build.config())
    planner.step(
        0.0, position_m=[-5.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], cloud=build.cloud(build.pillar(0.0, 0.0, 0.5))
    )
    probe = np.array([[1.25, 0.0, -5.0]])  # 0.75 m from the pillar's surface
    assert not planner.occupancy.inflated(probe)[0]
    planner.set_config(dataclasses.replace(planner.config, inflation_m=1.0))
    assert planner.occupancy.inflation_m == 1.0 and planner.occupancy.inflated(probe)[0]
    assert planner.ego.occupancy is planner.occupancy
    planner.reset_map()
    assert planner.occupancy.occupied_count == 0 and not planner.occupancy.inflated(probe)[0]
    planner.reset_map(build.cloud(build.pillar(0.0, 0.0, 0.5)))
    assert planner.occupancy.inflated(probe)[0]


def test_a_failed_plan_from_just_outside_the_inflation_backs_off_first(build, monkeypatch):
    from core.planning.occupancy import FREE, NEAR

    planner = Planner(build.config())
    planner.step(
        0.0, position_m=[-5.0, 0.0, -5.0], velocity_m_s=[0, 0, 0], cloud=build.cloud(build.pillar(0.0, 0.0, 0.5))
    )
    occ = planner.occupancy
    near = np.array([-1.3, 0.0, -5.0])  # 0.8 m from the surface: outside the inflated cells, in the near shell
    assert occ.classes(near[None])[0] == NEAR
    target = occ.nearest_free(near, max_radius_m=1.0, clear_of_near=True)
    assert occ.classes(target[None])[0] == FREE and np.linalg.norm(target - near) < 0.5
    # the curve cannot be planned from there (as when its fixed first control points cut a corner)
    monkeypatch.setattr(
        planner.ego, "plan", lambda **kw: PlanResult(False, None, "collisions left after 16 optimisation rounds")
    )
    out = planner.step(0.1, position_m=near, velocity_m_s=[0, 0, 0], waypoints_m=[[5.0, 0.0, -5.0]])
    escape = [e for e in out.events if e.kind == "escape"]
    assert escape and "backing off from the inflation: collisions left" in escape[0].detail
    traj = out.trajectory
    assert not traj.is_hold and occ.classes(traj.end_m[None])[0] == FREE
    assert not _collides(planner, traj)
    # from a free start, a failure holds as before (nothing to back off from)
    free = np.array([-5.0, 0.0, -5.0])
    planner2 = Planner(build.config())
    planner2.step(0.0, position_m=free, velocity_m_s=[0, 0, 0], cloud=build.cloud(build.pillar(0.0, 0.0, 0.5)))
    monkeypatch.setattr(planner2.ego, "plan", lambda **kw: PlanResult(False, None, "simulated failure"))
    out = planner2.step(0.1, position_m=free, velocity_m_s=[0, 0, 0], waypoints_m=[[5.0, 0.0, -5.0]])
    assert "escape" not in _kinds(out.events) and out.trajectory.is_hold


def _fly_until(planner, out, t, index, seconds=120.0, dt=0.1):
    """Perfect tracking until the mission's progress reaches ``index``."""
    end = t + seconds
    while out.status.waypoint_index < index and t < end:
        t += dt
        pos, vel, _ = out.trajectory.sample(t)
        out = planner.step(t, position_m=pos, velocity_m_s=vel)
    assert out.status.waypoint_index == index, out.status
    return out, t


def test_an_edited_mission_keeps_its_progress(build):
    planner = Planner(build.config())
    wps = np.array([[-2.0, 0.0, -4.0], [-2.0, 3.0, -5.0], [2.0, 3.0, -5.0]])
    out = planner.step(0.0, position_m=[-4.0, 0.0, -4.0], velocity_m_s=[0, 0, 0], waypoints_m=wps)
    out, t = _fly_until(planner, out, 0.0, 1)  # waypoint 0 reached, heading for 1

    def edit(new, reached):
        nonlocal t
        t += 0.1
        pos, vel, _ = out.trajectory.sample(t)
        return planner.step(t, position_m=pos, velocity_m_s=vel, waypoints_m=new, reached=reached)

    # a waypoint added: 0 stays reached, 1 stays the target
    added = np.vstack([wps, [[2.0, -3.0, -5.0]]])
    out = edit(added, 1)
    assert out.status.waypoint_index == 1 and out.status.waypoint_count == 4
    assert [e.detail for e in out.events if e.kind == "mission"] == ["4 waypoints, from waypoint 1"]
    # the current target moved: still the target, at its new place
    moved = added.copy()
    moved[1] = [-1.0, 4.0, -4.5]
    out = edit(moved, 1)
    assert out.status.waypoint_index == 1
    np.testing.assert_allclose(out.trajectory.end_m, moved[1], atol=1e-9)  # the leg is short: the goal is on it
    # a reached waypoint moved: it stays reached
    moved[0] = [-3.0, -1.0, -4.0]
    out = edit(moved, 1)
    assert out.status.waypoint_index == 1
    # the same waypoints with the same progress change nothing
    out = edit(moved.copy(), 1)
    assert "mission" not in _kinds(out.events)
    out, t, events = _fly(planner, out, t, 120.0)
    assert [e.detail.split()[1] for e in events if e.kind == "waypoint_reached"] == ["1", "2", "3"]
    assert out.status.mode == "done" and out.status.waypoint_index == 4
    # a waypoint added after the mission completed becomes the target
    out = edit(np.vstack([moved, [[0.0, -3.0, -5.0]]]), 4)
    assert out.status.mode == "tracking" and out.status.waypoint_index == 4
    # a new mission (reached 0) starts at the first waypoint again
    out = edit(moved, 0)
    assert out.status.waypoint_index == 0 and out.status.mode == "tracking"
    # every waypoint reached: the mission is complete at once, and the vehicle holds
    out = edit(moved, 4)
    assert out.status.mode == "done" and out.trajectory.is_hold
    assert _kinds(out.events)[-2:] == ["mission_complete", "hold"]
    for bad in (5, -1, 1.5, True):
        with pytest.raises(ValueError, match="reached"):
            edit(moved, bad)


def test_reset_map_takes_a_cloud_or_its_points_alone(build):
    cloud = build.cloud(build.pillar(0.0, 0.0, 0.5))
    from_cloud, from_points = Planner(build.config()), Planner(build.config())
    from_cloud.reset_map(cloud)
    from_points.reset_map(np.asarray(cloud.points_m))
    assert from_points.occupancy.occupied_count == from_cloud.occupancy.occupied_count > 0
    assert np.array_equal(from_points.occupancy._cls_pad, from_cloud.occupancy._cls_pad)
    with pytest.raises(ValueError, match=r"cloud: expected a Cloud or points \(N, 3\)"):
        from_points.reset_map(np.zeros((4, 2)))
