"""core/perception/registration.py: the point-to-plane match over (dx, dy, dpsi), what the
geometry constrains, the frame correction, and the stage's gates, on simulated scans of a pool
(floor, two walls, a pillar) sampled with sonar-like noise."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from core.config import RegistrationConfig
from core.geometry import quat_from_euler, quat_to_euler
from core.perception.registration import (
    FrameCorrection,
    ScanRegistration,
    constrained_part,
    estimate_normals,
    floored_information,
    register_scan,
    thin,
)
from core.types import Odometry, Pose, RegistrationState, Twist

PIVOT = np.array([6.0, 4.0, -3.0])


def _pool(rng, n, *, walls=True, pillar=True):
    parts = [np.c_[rng.uniform(0, 16, n), rng.uniform(0, 10, n), np.full(n, -10.0)]]
    if walls:
        parts.append(np.c_[np.zeros(n // 2), rng.uniform(0, 10, n // 2), rng.uniform(-10, 0, n // 2)])
        parts.append(np.c_[rng.uniform(0, 16, n // 2), np.zeros(n // 2), rng.uniform(-10, 0, n // 2)])
    if pillar:
        a = rng.uniform(0, 2 * np.pi, n // 4)
        parts.append(np.c_[9 + 0.5 * np.cos(a), 6 + 0.5 * np.sin(a), rng.uniform(-10, 0, n // 4)])
    pts = np.vstack(parts)
    return pts + rng.normal(0.0, 0.02, pts.shape)


def _seen_with_error(points, error):
    """The points as a vehicle whose pose is off by ``error`` (dx, dy, dpsi about PIVOT) maps them:
    the inverse of the correction that registration must find."""
    c, s = math.cos(-error[2]), math.sin(-error[2])
    rel = points - PIVOT - np.array([error[0], error[1], 0.0])
    return np.c_[c * rel[:, 0] - s * rel[:, 1] + PIVOT[0], s * rel[:, 0] + c * rel[:, 1] + PIVOT[1], points[:, 2]]


def _match(scan, target, *, voxel=0.15):
    t = thin(target, voxel_m=voxel)
    tree = cKDTree(t)
    s = thin(scan, voxel_m=voxel)
    m = register_scan(
        s, t, estimate_normals(t, tree), tree=tree, pivot_m=PIVOT, max_correspondence_m=0.5, max_iterations=30
    )
    radius = float(np.sqrt(np.mean(np.sum((s[:, :2] - PIVOT[:2]) ** 2, axis=1))))
    return m, constrained_part(m.delta, m.information, matched=m.matched, radius_m=radius, min_eigenvalue=0.05)


@settings(max_examples=12, deadline=None)
@given(
    dx=st.floats(-0.25, 0.25),
    dy=st.floats(-0.25, 0.25),
    dpsi_deg=st.floats(-2.0, 2.0),
    seed=st.integers(0, 2**16),
)
def test_a_known_offset_and_rotation_is_recovered_on_a_simulated_scan(dx, dy, dpsi_deg, seed):
    rng = np.random.default_rng(seed)
    target, scan = _pool(rng, 8000), _pool(rng, 3000)
    error = np.array([dx, dy, math.radians(dpsi_deg)])
    match, (projected, _, _, reach) = _match(_seen_with_error(scan, error), target)
    assert reach.all(), "floor, two walls and a pillar constrain x, y and heading"
    assert match.fitness > 0.95
    assert np.hypot(*(projected[:2] - error[:2])) < 0.02
    assert abs(projected[2] - error[2]) < math.radians(0.15)


def test_a_floor_alone_constrains_nothing_and_one_wall_leaves_the_direction_along_it_free():
    rng = np.random.default_rng(3)
    error = np.array([0.2, -0.15, math.radians(1.0)])
    floor_t, floor_s = _pool(rng, 8000, walls=False, pillar=False), _pool(rng, 3000, walls=False, pillar=False)
    _, (projected, kept, eig, reach) = _match(_seen_with_error(floor_s, error), floor_t)
    assert not reach.any() and np.all(projected == 0.0) and np.all(kept == 0.0)
    assert eig.max() < 0.01
    # the floor and the wall x = 0 (normal along x): x constrained, y (along the wall) free
    t, s = _pool(rng, 8000, pillar=False), _pool(rng, 3000, pillar=False)
    keep_t, keep_s = (t[:, 2] < -9.9) | (t[:, 0] < 0.1), (s[:, 2] < -9.9) | (s[:, 0] < 0.1)
    _, (projected, _, _, reach) = _match(_seen_with_error(s[keep_s], error), t[keep_t])
    assert reach[0] and not reach[1]
    assert abs(projected[0] - error[0]) < 0.03 and abs(projected[1]) < 0.01


@settings(max_examples=40, deadline=None)
@given(
    tx=st.floats(-5, 5),
    ty=st.floats(-5, 5),
    psi=st.floats(-0.3, 0.3),
    step=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.1, 0.1)),
    position=st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-10, 0)),
    yaw=st.floats(-3.0, 3.0),
)
def test_the_correction_composes_as_a_rigid_transform_about_the_pivot(tx, ty, psi, step, position, yaw):
    corr = FrameCorrection()
    corr.t_m, corr.psi_rad, corr.updates = np.array([tx, ty]), psi, 1
    p = np.array(position)
    message = Odometry(t_s=1.0, pose=Pose(p, quat_from_euler(0.1, -0.05, yaw)), twist=Twist(np.ones(3), np.zeros(3)))
    before = corr.apply(message)
    pivot = np.array([*before.pose.position_m[:2] + 1.0, -3.0])
    corr.fuse(np.array(step), np.zeros((3, 3)), pivot_m=pivot)
    after = corr.apply(message)
    # the step moves the corrected pose by a turn about the pivot, then a shift
    c, s = math.cos(step[2]), math.sin(step[2])
    rel = before.pose.position_m[:2] - pivot[:2]
    expected = np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]]) + pivot[:2] + step[:2]
    assert np.allclose(after.pose.position_m[:2], expected, atol=1e-9)
    assert after.pose.position_m[2] == p[2]
    e_before, e_after = quat_to_euler(before.pose.quaternion_wxyz), quat_to_euler(after.pose.quaternion_wxyz)
    assert np.allclose(e_after[:2], e_before[:2], atol=1e-9)
    assert math.isclose(math.remainder(e_after[2] - e_before[2] - step[2], 2 * math.pi), 0.0, abs_tol=1e-9)
    assert np.array_equal(after.twist.linear_m_s, message.twist.linear_m_s)


def test_the_kalman_step_takes_nothing_without_information_and_all_with_certainty():
    corr = FrameCorrection()
    corr.covariance = np.diag([0.04, 0.04, 1e-4])
    measured = np.array([0.1, -0.2, 0.01])
    assert np.array_equal(corr.step_for(measured, np.zeros((3, 3))), np.zeros(3))
    assert np.allclose(corr.step_for(measured, np.eye(3) * 1e12), measured, atol=1e-6)
    half = corr.step_for(measured, np.linalg.inv(corr.covariance))  # as sure as the prior: half way
    assert np.allclose(half, measured / 2)
    # no prior uncertainty (the origin was just set): no step at all
    assert np.array_equal(FrameCorrection().step_for(measured, np.eye(3) * 1e6), np.zeros(3))


def _sweep(reg, rng, error, *, t0, walls=True, pillar=True, scan_points=3000):
    """One sweep through the stage: head angles down then up, a scan seen with ``error``."""
    for i, angle in enumerate(np.linspace(-0.5, 0.1, 6)):
        reg.on_tilt(t0 + i, float(angle))
    reg.on_points(_seen_with_error(_pool(rng, scan_points, walls=walls, pillar=pillar), error))
    assert reg.on_tilt(t0 + 6, 0.0), "the head turning back ends the sweep"


def _anchor(reg, rng, *, walls=True, pillar=True):
    """What earlier sweeps left the stage to match against (the map's kept points)."""
    reg.anchors.add(_pool(rng, 8000, walls=walls, pillar=pillar))


def _stage(**overrides):
    reg = ScanRegistration(RegistrationConfig(enabled=True, **overrides))
    reg.on_position(np.zeros(3))
    reg.on_position(np.array([20.0, 0.0, 0.0]))  # 20 m travelled: the odometry may have drifted
    for angle in (0.1, 0.0):
        reg.on_tilt(0.0, angle)
    return reg


def test_the_stage_corrects_the_frame_and_the_corrected_pose_moves_toward_the_truth():
    rng = np.random.default_rng(5)
    reg = _stage()
    error = np.array([0.2, -0.1, math.radians(0.5)])
    _sweep(reg, rng, error, t0=1.0)
    _anchor(reg, rng)
    result = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    assert result.status == "accepted" and result.constrained == ("x", "y", "heading")
    assert result.fitness > 0.95 and result.duration_ms > 0.0
    assert np.all(np.abs(result.step) > 0) and np.all(np.abs(result.step) <= np.abs(result.measured) + 1e-12)
    assert np.hypot(*(result.measured[:2] - error[:2])) < 0.02
    assert reg.counts["accepted"] == 1 and not reg.correction.identity


def test_a_floor_only_sweep_is_degenerate_and_corrects_nothing():
    rng = np.random.default_rng(6)
    reg = _stage()
    _sweep(reg, rng, np.array([0.3, 0.2, 0.01]), t0=1.0, walls=False, pillar=False)
    _anchor(reg, rng, walls=False, pillar=False)
    result = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    assert result.status == "degenerate" and result.constrained == ()
    assert reg.correction.identity and np.array_equal(result.offset_m, np.zeros(2)) and result.offset_rad == 0.0


def test_a_registration_beyond_the_gate_is_refused_and_counted():
    rng = np.random.default_rng(7)
    reg = _stage(gate_m=0.1, gate_sigmas=0.0)
    _sweep(reg, rng, np.array([0.3, 0.0, 0.0]), t0=1.0)
    _anchor(reg, rng)
    result = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    assert result.status == "refused" and "disagrees with odometry by 0.3" in result.reason
    assert reg.counts["refused"] == 1 and reg.correction.identity


def test_too_few_points_skip_the_sweep_and_a_sweep_is_matched_only_against_those_before_it():
    rng = np.random.default_rng(8)
    reg = _stage()
    _sweep(reg, rng, np.zeros(3), t0=1.0, scan_points=20)
    _anchor(reg, rng)
    assert reg.on_sweep_end(7.0, pivot_m=PIVOT).status == "skipped"
    # far from the origin, a sweep that disagrees with the anchors does not add to them
    refusing = _stage(gate_m=0.1, gate_sigmas=0.0)
    _anchor(refusing, rng)
    before = refusing.anchors.points_m.copy()
    _sweep(refusing, rng, np.array([0.3, 0.0, 0.0]), t0=1.0)
    refusing.on_kept(_seen_with_error(_pool(rng, 6000) + np.array([0.0, 0.0, -5.0]), np.array([0.3, 0.0, 0.0])))
    assert refusing.on_sweep_end(7.0, pivot_m=PIVOT).status == "refused"
    assert np.array_equal(refusing.anchors.points_m, before)
    # at the origin (the position known): the first sweep's own kept points are not its target...
    reg = ScanRegistration(RegistrationConfig(enabled=True))
    reg.on_tilt(0.0, 0.1)
    _sweep(reg, rng, np.zeros(3), t0=1.0)
    reg.on_kept(_pool(rng, 6000))
    first = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    assert first.status == "skipped" and "anchored map points" in first.reason and len(reg.anchors) > 1000
    reg.on_position(np.zeros(3))
    reg.on_position(np.array([20.0, 0.0, 0.0]))
    # ...they are the next one's, and a surface seen again does not move its anchors
    before = reg.anchors.points_m.copy()
    _sweep(reg, rng, np.array([0.1, 0.0, 0.0]), t0=8.0)
    reg.on_kept(_seen_with_error(_pool(rng, 6000), np.array([0.1, 0.0, 0.0])))
    second = reg.on_sweep_end(14.0, pivot_m=PIVOT)
    assert second.status == "accepted" and abs(second.measured[0] - 0.1) < 0.02
    assert np.array_equal(reg.anchors.points_m[: len(before)], before)


def test_anchors_keep_the_first_point_seen_in_each_voxel():
    from core.perception.registration import AnchorMap

    anchors = AnchorMap(voxel_m=1.0)
    assert anchors.add(np.array([[0.2, 0.2, 0.2], [0.4, 0.4, 0.4], [1.5, 0.5, 0.5]])) == 2
    assert anchors.add(np.array([[0.9, 0.9, 0.9], [2.5, 0.5, 0.5]])) == 1  # the first voxel is taken
    assert np.allclose(anchors.points_m, [[0.3, 0.3, 0.3], [1.5, 0.5, 0.5], [2.5, 0.5, 0.5]])
    assert np.allclose(anchors.within(np.array([1.0, 0, 0]), np.array([3.0, 1, 1])), [[1.5, 0.5, 0.5], [2.5, 0.5, 0.5]])
    with pytest.raises(ValueError, match="voxel_m: must be > 0"):
        AnchorMap(voxel_m=-1.0)


def test_the_same_inputs_give_bit_identical_corrections():
    def run():
        rng = np.random.default_rng(11)
        reg = _stage()
        out = []
        for k in range(3):
            _sweep(reg, rng, np.array([0.1 * k, -0.05, 0.002]), t0=10.0 * k + 1.0)
            _anchor(reg, rng)
            reg.on_kept(_pool(rng, 2000))
            out.append(reg.on_sweep_end(10.0 * k + 7.0, pivot_m=PIVOT))
        return out

    a, b = run(), run()
    for x, y in zip(a, b, strict=True):
        assert x.status == y.status and np.array_equal(x.step, y.step) and np.array_equal(x.offset_m, y.offset_m)
        assert x.offset_rad == y.offset_rad


def test_bad_points_are_refused_with_the_name():
    with pytest.raises(ValueError, match=r"points_m: expected shape \(N, 3\)"):
        thin(np.zeros((4, 2)), voxel_m=0.1)
    with pytest.raises(ValueError, match="points_m: has non-finite values"):
        thin(np.array([[0.0, math.nan, 0.0]]), voxel_m=0.1)
    with pytest.raises(ValueError, match="voxel_m: must be > 0"):
        thin(np.zeros((4, 3)), voxel_m=0.0)


def _same_state(a: RegistrationState, b: RegistrationState) -> None:
    for name in RegistrationState.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.shape == y.shape and x.tobytes() == y.tobytes(), name
        else:
            assert x == y, name


@pytest.mark.parametrize("rate_std", [0.0, 0.008])
def test_a_stage_restored_mid_sweep_goes_on_exactly_as_the_one_it_was_taken_from(rate_std):
    """state() in the middle of a sweep, after two corrections; a fresh stage given it registers
    the rest of the sweep and the next bit for bit like the original (with a drift rate too)."""
    rng = np.random.default_rng(12)
    live = _stage(drift_rate_std_m_s=rate_std)
    _anchor(live, rng)
    for k in range(2):
        for dt in (0.5, 3.0):  # far enough for the second error to be likely
            live.on_position(np.array([20.0, 10.0 * k, 0.0]), t_s=10.0 * k + dt, yaw_rad=0.3)
        _sweep(live, rng, np.array([0.1, -0.05 * k, 0.002]), t0=10.0 * k + 1.0)
        live.on_kept(_pool(rng, 1000))
        assert live.on_sweep_end(10.0 * k + 7.0, pivot_m=PIVOT).status == "accepted"
    live.on_position(np.array([20.5, 0.3, 0.0]), t_s=20.5, yaw_rad=0.3)
    if rate_std:
        assert np.any(live.state().rate_m_s) and live.state().rate_t_s == 20.5
    for i, angle in enumerate(np.linspace(-0.5, -0.2, 3)):  # half a sweep
        live.on_tilt(21.0 + i, float(angle))
    live.on_points(_seen_with_error(_pool(rng, 1500), np.array([0.15, -0.1, 0.003])))
    live.on_kept(_pool(rng, 400))
    state = live.state()
    assert state.updates == 2 and len(state.sweep_points_m) == 1500 + 1500 // 2 * 2 + 1500 // 4
    assert state.counts == {"sweeps": 2, "accepted": 2, "refused": 0, "degenerate": 0, "skipped": 0}
    assert state.sweep_start_s == 17.0 and state.last_angle_rad == -0.2 and state.direction == 1
    assert len(state.sweep_kept_m) == 400 + 400 // 2 * 2 + 400 // 4 and len(state.anchor_points_m) > 1000

    fresh = ScanRegistration(RegistrationConfig(enabled=True, drift_rate_std_m_s=rate_std))
    fresh.restore(state)
    _same_state(fresh.state(), state)
    rest = _seen_with_error(_pool(rng, 1500), np.array([0.15, -0.1, 0.003]))
    results = []
    for reg in (live, fresh):
        reg.on_points(rest)
        reg.on_position(np.array([21.0, 0.5, 0.0]), t_s=23.0, yaw_rad=0.35)
        for i, angle in enumerate(np.linspace(-0.1, 0.1, 3)):
            reg.on_tilt(24.0 + i, float(angle))
        assert reg.on_tilt(27.0, 0.0)
        results.append(reg.on_sweep_end(27.0, pivot_m=PIVOT))
    a, b = results
    assert a.status == "accepted" and a.scan_points == b.scan_points
    assert a.step.tobytes() == b.step.tobytes() and a.offset_m.tobytes() == b.offset_m.tobytes()
    assert a.offset_rad == b.offset_rad
    _same_state(live.state(), fresh.state())
    assert not live.state().identity and RegistrationState().identity


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("t_m", np.zeros(3), r"RegistrationState.t_m: expected shape \(2,\)"),
        ("psi_rad", float("nan"), "RegistrationState.psi_rad"),
        ("covariance", np.arange(9.0).reshape(3, 3), "RegistrationState.covariance: must be symmetric"),
        ("covariance", np.zeros((2, 2)), "RegistrationState.covariance: expected shape"),
        ("updates", -1, "RegistrationState.updates"),
        ("last_xy_m", np.zeros(3), "RegistrationState.last_xy_m"),
        ("rate_m_s", np.zeros(3), "RegistrationState.rate_m_s"),
        ("rate_covariance", np.zeros((5, 5)), "RegistrationState.rate_covariance"),
        ("rate_t_s", float("nan"), "RegistrationState.rate_t_s"),
        ("sweep_start_s", float("inf"), "RegistrationState.sweep_start_s"),
        ("last_angle_rad", True, "RegistrationState.last_angle_rad"),
        ("direction", 2, "RegistrationState.direction"),
        ("sweep_points_m", np.zeros((4, 2)), "RegistrationState.sweep_points_m"),
        ("counts", {"sweeps": 1}, "RegistrationState.counts: expected the keys"),
        ("counts", {"sweeps": 1, "accepted": -1, "refused": 0, "degenerate": 0, "skipped": 0}, "counts.accepted"),
    ],
)
def test_a_malformed_registration_state_is_refused_naming_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        RegistrationState(**{field: value})
    with pytest.raises(ValueError, match="state: expected a RegistrationState"):
        ScanRegistration(RegistrationConfig()).restore({"t_m": [0.0, 0.0]})


def test_a_step_unlikely_for_the_distance_travelled_is_refused_and_likely_after_more_travel():
    rng = np.random.default_rng(13)
    reg = ScanRegistration(RegistrationConfig(enabled=True))
    _anchor(reg, rng)
    reg.on_position(np.zeros(3))
    reg.on_position(np.array([0.2, 0.0, 0.0]))  # 0.2 m (and 7 s): about 4 cm of assumed drift
    for angle in (0.1, 0.0):
        reg.on_tilt(0.0, angle)
    _sweep(reg, rng, np.array([0.3, 0.0, 0.0]), t0=1.0)
    result = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    assert result.status == "refused" and "unlikely given the drift" in result.reason and reg.correction.identity
    reg.on_position(np.array([41.0, 0.0, 0.0]))  # 40 m more: 0.3 m is within the drift assumed
    _sweep(reg, rng, np.array([0.3, 0.0, 0.0]), t0=8.0)
    assert reg.on_sweep_end(14.0, pivot_m=PIVOT).status == "accepted"


def test_the_coarse_to_fine_match_finds_an_offset_beyond_the_fine_correspondence_distance():
    # a floor and one pillar, 2 m off: the fine pairs (0.5 m) never reach the pillar's surface
    rng = np.random.default_rng(21)
    target = thin(_pool(rng, 8000, walls=False), voxel_m=0.15)
    scan = thin(_pool(rng, 3000, walls=False), voxel_m=0.15)
    error = np.array([2.0, 0.5, 0.0])
    seen = _seen_with_error(scan, error)
    tree = cKDTree(target)
    normals = estimate_normals(target, tree)
    kwargs = {"tree": tree, "pivot_m": np.array([9.0, 6.0, -3.0]), "max_correspondence_m": 0.5, "max_iterations": 30}
    fine = register_scan(seen, target, normals, **kwargs)
    coarse = register_scan(seen, target, normals, start_correspondence_m=3.0, **kwargs)
    assert np.hypot(*(fine.delta[:2] - error[:2])) > 1.0, "the fine pairs alone fall short of it"
    assert np.hypot(*(coarse.delta[:2] - error[:2])) < 0.15  # (a pillar leaves the turn about it loose)
    assert coarse.fitness > fine.fitness and coarse.fitness > 0.95


def test_fitness_is_the_share_of_the_scan_over_the_map_and_new_ground_is_anchored():
    rng = np.random.default_rng(22)
    reg = _stage()
    error = np.array([0.1, -0.05, 0.0])
    _sweep(reg, rng, error, t0=1.0)
    known = _pool(rng, 8000)
    reg.anchors.add(known[known[:, 0] < 8.0])  # earlier sweeps saw half of the pool
    reg.on_kept(_seen_with_error(_pool(rng, 6000), error))
    before = len(reg.anchors)
    result = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    # about half of the scan lies over new ground: it counts neither for nor against the match
    assert result.status == "accepted" and result.fitness > 0.9
    assert np.hypot(*(result.measured[:2] - error[:2])) < 0.03
    assert len(reg.anchors) > before + 500, "the new half is anchored, moved by the correction"
    # a sweep wholly over ground the anchors do not cover is skipped (and anchored), not refused
    far = ScanRegistration(RegistrationConfig(enabled=True, min_map_points=3))
    n = 3000  # ground beyond the pool's end (x = 16): a floor and a wall, from 0.8 m past it
    far.anchors.add(np.c_[rng.uniform(16.8, 17.4, n), rng.uniform(0, 10, n), np.full(n, -10.0)])
    far.anchors.add(np.c_[np.full(n, 17.4), rng.uniform(0, 10, n), rng.uniform(-10, 0, n)])
    far.on_position(np.zeros(3))
    far.on_position(np.array([20.0, 0.0, 0.0]))
    for angle in (0.1, 0.0):
        far.on_tilt(0.0, angle)
    _sweep(far, rng, np.zeros(3), t0=1.0)
    skipped = far.on_sweep_end(7.0, pivot_m=PIVOT)
    assert skipped.status == "skipped" and "new ground" in skipped.reason and far.counts["refused"] == 0


def test_the_distance_gate_widens_with_the_corrections_own_uncertainty():
    rng = np.random.default_rng(23)
    error = np.array([0.3, 0.0, 0.0])
    # 20 m travelled: the correction's std is 0.05 * sqrt(20) = 0.22 m, so 0.1 + 3 * 0.22 m lets 0.3 m in
    reg = _stage(gate_m=0.1, gate_sigmas=3.0)
    _sweep(reg, rng, error, t0=1.0)
    _anchor(reg, rng)
    result = reg.on_sweep_end(7.0, pivot_m=PIVOT)
    assert result.status == "accepted" and reg.active
    # the same sweep just after the origin was set (std about 0): refused by the gate itself
    tight = ScanRegistration(RegistrationConfig(enabled=True, gate_m=0.1, gate_sigmas=3.0, gate_chi2=1e6))
    for angle in (0.1, 0.0):
        tight.on_tilt(0.0, angle)
    _sweep(tight, rng, error, t0=1.0)
    _anchor(tight, rng)
    refused = tight.on_sweep_end(7.0, pivot_m=PIVOT)
    assert refused.status == "refused" and "disagrees with odometry by 0.3" in refused.reason and not tight.active


@settings(max_examples=40, deadline=None)
@given(
    a=st.lists(st.floats(-3, 3), min_size=9, max_size=9),
    rank=st.integers(0, 3),
    floor=st.floats(0.0, 0.2),
    radius=st.floats(0.5, 10.0),
)
def test_the_information_floor_adds_its_variance_along_each_constrained_direction_and_none_elsewhere(
    a, rank, floor, radius
):
    m = np.array(a).reshape(3, 3)
    u, _, _ = np.linalg.svd(m + 4.0 * np.eye(3))
    vals = np.array([1e4, 300.0, 20.0])[:rank]
    info_s = u[:, :rank] @ np.diag(vals) @ u[:, :rank].T  # in metres (heading at the radius)
    scale = np.diag([1.0, 1.0, radius])
    info = scale @ info_s @ scale
    out = floored_information(info, radius_m=radius, floor_m=floor)
    out_s = np.linalg.inv(scale) @ out @ np.linalg.inv(scale)
    for k in range(rank):  # the variance along each constrained direction gains the floor's
        v = u[:, k]
        assert math.isclose(float(v @ out_s @ v), 1.0 / (1.0 / vals[k] + floor**2), rel_tol=1e-6)
    for k in range(rank, 3):  # a free direction stays without information
        assert abs(float(u[:, k] @ out_s @ u[:, k])) < 1e-6
    assert np.linalg.eigvalsh(info - out).min() > -1e-6 * max(1.0, float(np.abs(info).max()))
    if floor == 0.0:
        assert np.array_equal(out, info)


def test_a_wall_seen_at_another_depth_is_paired_with_a_vertical_scale():
    rng = np.random.default_rng(24)

    def walls(n, z_lo, z_hi):
        a = np.c_[np.zeros(n), rng.uniform(0, 10, n), rng.uniform(z_lo, z_hi, n)]  # x = 0
        b = np.c_[rng.uniform(0, 16, n), np.zeros(n), rng.uniform(z_lo, z_hi, n)]  # y = 0
        return np.vstack([a, b]) + rng.normal(0.0, 0.02, (2 * n, 3))

    target = thin(walls(4000, -2.0, -1.0), voxel_m=0.15)
    scan = thin(walls(2000, -4.0, -2.8), voxel_m=0.15)  # the same walls, 0.8 m and more lower
    error = np.array([0.2, -0.15, 0.0])
    seen = _seen_with_error(scan, error)
    normals = estimate_normals(target, cKDTree(target))
    kwargs = {"pivot_m": PIVOT, "max_correspondence_m": 0.5, "max_iterations": 30}
    alone = register_scan(seen, target, normals, tree=cKDTree(target), **kwargs)
    assert alone.matched == 0, "in 3D the depths lie too far apart to pair"
    zs = np.array([1.0, 1.0, 0.25])
    scaled = register_scan(seen, target, normals, tree=cKDTree(target * zs), vertical_scale=0.25, **kwargs)
    assert scaled.matched > 0.5 * len(seen) and np.hypot(*(scaled.delta[:2] - error[:2])) < 0.03


def _pier_arc(rng, n, *, radius=0.9):
    """One pier's near face as a station 5.5 m off sees it (a 90 deg arc, 1 m to 8 m deep)."""
    a = rng.uniform(-math.pi / 2 - 0.8, -math.pi / 2 + 0.8, n)
    pts = np.c_[radius * np.cos(a), radius * np.sin(a), rng.uniform(-8.0, -1.0, n)]
    return pts + rng.normal(0.0, 0.03, pts.shape)


def test_the_match_restricted_to_the_constrained_directions_does_not_slide_around_a_pier():
    """One pier's arc constrains only the range to it: a turn about its axis (a slide along the
    arc with a turn about the vehicle) is free. The plain least squares slides along it by noise
    (up to 0.1 m and 1 deg here); restricted to the directions each iteration constrains, the
    match finds the 5 cm toward the pier and nothing along the arc."""
    pivot = np.array([0.0, -5.5, -3.0])
    slid = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        target = thin(_pier_arc(rng, 6000), voxel_m=0.15)
        scan = thin(_pier_arc(rng, 3000), voxel_m=0.15) + np.array([0.0, 0.05, 0.0])
        tree = cKDTree(target)
        normals = estimate_normals(target, tree)
        kwargs = {"tree": tree, "pivot_m": pivot, "max_correspondence_m": 0.5, "max_iterations": 20}
        kwargs["start_correspondence_m"] = 0.7
        plain = register_scan(scan, target, normals, **kwargs)
        restricted = register_scan(scan, target, normals, min_eigenvalue=0.05, **kwargs)
        assert restricted.delta[1] == pytest.approx(-0.05, abs=0.005)  # toward the pier: found
        assert abs(restricted.delta[0]) < 0.005 and abs(math.degrees(restricted.delta[2])) < 0.05  # no slide
        slid.append(max(abs(plain.delta[0]), abs(math.degrees(plain.delta[2]))))
    assert max(slid) > 0.05  # the unrestricted match does slide
    with pytest.raises(ValueError, match="min_eigenvalue"):
        register_scan(scan, target, normals, min_eigenvalue=0.0, **kwargs)


def _follow(rate_std, velocity, yaw, *, rng, sweeps=40, period=3.5, floor=0.05):
    """A vehicle holding station at heading ``yaw`` whose odometry drifts at ``velocity`` (2,)
    [m/s, map frame]: every ``period`` s a registration measures where the correction should be,
    with ``floor`` [m] of noise and as much claimed. Returns the correction's final lag [m] and
    its drift rate in the map's frame."""
    corr = FrameCorrection()
    info = np.diag([1.0 / floor**2, 1.0 / floor**2, 0.0])
    dt = 0.05
    t = 0.0
    for _ in range(sweeps):
        for _ in range(round(period / dt)):
            t += dt
            corr.drift(t, yaw, rate_std_m_s=rate_std, rate_correlation_s=120.0)
            corr.predict(np.zeros(3), drift_m_rt_m=0.05, heading_drift_rad_rt_m=1e-3)
        truth = -np.asarray(velocity) * t  # the correction that undoes the drift so far
        measured = np.r_[truth - corr.t_m + rng.normal(0.0, floor, 2), 0.0]
        step = corr.step_for(measured, info)
        corr.fuse(step, info, pivot_m=np.zeros(3), rate_step=corr.rate_step_for(measured, info))
    c, s = math.cos(yaw), math.sin(yaw)
    rate_map = np.array([[c, -s], [s, c]]) @ corr.rate_m_s
    return float(np.hypot(*(truth - corr.t_m))), rate_map


@settings(max_examples=10, deadline=None)
@given(speed=st.floats(0.003, 0.012), direction=st.floats(-math.pi, math.pi), yaw=st.floats(-math.pi, math.pi))
def test_a_drift_rate_state_follows_a_steady_drift_that_the_blend_alone_lags(speed, direction, yaw):
    """A DVL bias drifts the odometry of a vehicle at rest, where the distance-driven random walk
    lets the correction's uncertainty shrink sweep after sweep: the plain blend then lags the
    drift more and more; with a drift rate the correction follows it, its rate the bias's."""
    velocity = speed * np.array([math.cos(direction), math.sin(direction)])
    lag_plain, rate_plain = _follow(0.0, velocity, yaw, rng=np.random.default_rng(1))
    lag_rate, rate = _follow(0.008, velocity, yaw, rng=np.random.default_rng(1))
    assert np.array_equal(rate_plain, np.zeros(2))  # no rate unless asked for
    assert lag_plain > 0.25 * speed / 0.003  # 140 s at 3-12 mm/s: 0.4 m and more left behind
    assert lag_rate < 0.1
    assert np.hypot(*(rate + velocity)) < 0.3 * speed + 1e-3  # the rate undoes the drift


def test_the_drift_rate_moves_the_correction_in_the_vehicles_axes_and_its_covariance_grows():
    corr = FrameCorrection()
    corr.drift(0.0, 0.3, rate_std_m_s=0.01, rate_correlation_s=100.0)  # the first call only starts the clock
    assert np.array_equal(corr.covariance, np.zeros((3, 3)))
    for t in (5.0, 10.0):  # the rate's uncertainty grows, and through it the position's
        corr.drift(t, 0.3, rate_std_m_s=0.01, rate_correlation_s=100.0)
    assert corr.covariance[0, 0] > 0 and corr.rate_covariance[0, 3] > 0 and np.array_equal(corr.t_m, np.zeros(2))
    corr.rate_m_s = np.array([0.01, 0.0])  # ahead, in the vehicle's axes
    corr.drift(11.0, math.pi / 2, rate_std_m_s=0.01, rate_correlation_s=100.0)  # heading north: moves +y
    assert corr.t_m[0] == pytest.approx(0.0, abs=1e-12) and corr.t_m[1] == pytest.approx(0.01, rel=1e-9)
    assert corr.rate_m_s[0] == pytest.approx(0.01 * math.exp(-1.0 / 100.0))
    held = FrameCorrection()
    for t in (0.0, 5.0):
        held.drift(t, 0.0, rate_std_m_s=0.0, rate_correlation_s=100.0)
    assert np.array_equal(held.covariance, np.zeros((3, 3))) and held._last_t is None  # no rate: nothing


def test_the_heading_uncertainty_grows_with_time_at_rest_and_widens_the_heading_gate():
    """A heading reference walks with time, not distance: at rest, ``heading_drift_deg_rt_s``
    grows the heading's variance by its square per second, and the gate in degrees widens by
    ``gate_sigmas`` of that std (none of it without)."""
    corr = FrameCorrection()
    corr.grow(100.0, drift_m_rt_s=0.0, heading_drift_rad_rt_s=math.radians(0.1))
    assert corr.covariance[2, 2] == pytest.approx(math.radians(0.1) ** 2 * 100.0)
    assert np.array_equal(corr.covariance[:2, :2], np.zeros((2, 2)))
    rng = np.random.default_rng(31)
    turned = np.array([0.0, 0.0, math.radians(1.5)])  # beyond gate_deg (1), within 1 + 3 * 1 deg
    outcomes = []
    for walk in (0.0, 0.1):
        reg = _stage(heading_drift_deg_rt_s=walk, gate_chi2=1e6, gate_deg=1.0, heading_drift_deg_rt_m=1e-5)
        _anchor(reg, rng)
        _sweep(reg, rng, turned, t0=0.0)  # the sweep lasted 6 s; 94 s more at rest before it
        reg._sweep_start_t = -94.0
        outcomes.append(reg.on_sweep_end(6.0, pivot_m=PIVOT))
    assert outcomes[0].status == "refused" and "1.00 deg)" in outcomes[0].reason
    assert outcomes[1].status == "accepted", outcomes[1].reason
    assert math.degrees(outcomes[1].step[2]) == pytest.approx(1.5, abs=0.5)  # and mostly taken


def test_a_kept_history_holds_each_sweep_in_the_odometrys_frame_and_the_corrections_given():
    """keep_history(): a frame's points given with their time, laid with the correction in force,
    are kept in the odometry's frame (that correction taken off again) and thinned at the sweep's
    end, with the correction each odometry message was given; the corrections and the counts are
    those of a stage without a history; reset() starts it again empty."""

    def run(keep):
        rng = np.random.default_rng(21)
        reg = _stage()
        history = reg.keep_history() if keep else None
        _anchor(reg, rng)
        given, frames = [], []
        for k in range(2):
            reg.on_position(np.array([20.0, 0.5 * k, 0.0]), t_s=10.0 * k, yaw_rad=0.0)
            given.append((reg.correction.t_m.copy(), reg.correction.psi_rad))
            _sweep(reg, rng, np.array([0.15, -0.1, 0.002]), t0=10.0 * k + 1.0)
            frame = _pool(rng, 500, walls=False, pillar=False)
            reg.on_points(frame, t_s=10.0 * k + 6.5)
            frames.append(frame)
            reg.on_kept(_pool(rng, 1000))
            reg.on_sweep_end(10.0 * k + 7.0, pivot_m=PIVOT)
        return reg, history, given, frames

    plain, *_ = run(False)
    reg, history, given, frames = run(True)
    assert np.array_equal(plain.correction.t_m, reg.correction.t_m) and plain.counts == reg.counts
    assert history is not None and reg.correction.updates == 2
    assert [(s.start_s, s.end_s) for s in history.sweeps] == [(0.0, 7.0), (7.0, 17.0)]
    for k, (t_m, psi) in enumerate(given):
        got_t, got_psi = history.corrections_at(np.array([10.0 * k + 6.5]))
        assert np.array_equal(got_t[0], t_m) and got_psi[0] == psi
        c, s = math.cos(psi), math.sin(psi)
        d = frames[k][:, :2] - t_m
        odom = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], frames[k][:, 2]]
        np.testing.assert_allclose(history.sweeps[k].points_m, thin(odom, voxel_m=reg.config.voxel_m), atol=1e-9)
        assert np.all(history.sweeps[k].t_s == 10.0 * k + 6.5)
    assert np.any(given[1][0])  # the second frame was laid with the first sweep's correction
    reg.reset()
    assert reg.history is not None and reg.history.sweeps == [] and reg.history is not history
