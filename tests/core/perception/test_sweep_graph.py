"""core/perception/sweep_graph.py: the history of a run's sweeps and corrections, and the pose graph
over the sweeps that re-lays the map, on simulated sweeps of a row of piers seen by a vehicle
whose dead reckoning drifts."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import RegistrationConfig
from core.perception.sweep_graph import FrameTrack, SweepHistory, smooth_history
from core.types import Cloud

PIERS = np.array([[-6.0, 0.0], [0.0, 0.0], [6.0, 0.0]])
RADIUS = 1.0
SWEEP_S = 3.5


def _drift(t):
    """The dead reckoning's error at ``t`` [s]: true-from-odometry (tx, ty, psi), 0 at t = 0."""
    t = np.asarray(t, dtype=float)
    return np.stack([0.004 * t, -0.003 * t, math.radians(0.01) * t], axis=-1)


def _to_odometry(points, g):
    c, s = math.cos(g[2]), math.sin(g[2])
    dx, dy = points[:, 0] - g[0], points[:, 1] - g[1]
    return np.c_[c * dx + s * dy, -s * dx + c * dy, points[:, 2]]


def _vehicle(t):
    """Along y = -5 from x = -6 to 6 in 60 s."""
    return np.array([-6.0 + 0.2 * min(t, 60.0), -5.0, -3.0])


def _seen(rng, position, *, piers=True, n=90):
    """True points a sonar at ``position`` sees in one frame: the near side of every pier within
    8 m (a 140 deg arc facing it) and the floor."""
    parts = [np.c_[position[:2] + rng.uniform(-6, 6, (n // 3, 2)), np.full(n // 3, -8.0)]]
    if piers:
        for c in PIERS:
            to = position[:2] - c
            if np.hypot(*to) > 8.0:
                continue
            a = math.atan2(to[1], to[0]) + rng.uniform(-math.radians(70), math.radians(70), n)
            parts.append(np.c_[c[0] + RADIUS * np.cos(a), c[1] + RADIUS * np.sin(a), rng.uniform(-8, 0, n)])
    pts = np.vstack(parts)
    return pts + rng.normal(0.0, 0.02, pts.shape)


def _history(rng, *, seconds=60.0, piers=True, drift=_drift):
    """A history as the registration keeps it with no correction in force (the laid points are
    the odometry's), and every frame's true and laid points with their times."""
    h = SweepHistory(voxel_m=0.15)
    truth, laid, times = [], [], []
    start = 0.0
    for k in range(int(seconds * 10) + 1):
        t = 0.1 * k
        h.on_odometry(t, position_m=_to_odometry(_vehicle(t)[None], drift(t))[0], t_m=np.zeros(2), psi_rad=0.0)
        if k % 4 == 0:
            true = _seen(rng, _vehicle(t), piers=piers)
            odom = _to_odometry(true, drift(t))
            h.on_frame(t, odom)
            truth.append(true)
            laid.append(odom)
            times.append(np.full(len(true), t))
        if t - start >= SWEEP_S - 1e-9:
            h.end_sweep(start, t)
            start = t
    return h, np.vstack(truth), np.vstack(laid), np.concatenate(times)


def _horizontal_error(a, b):
    return np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])


def test_the_pose_graph_relays_points_laid_with_a_growing_drift_where_they_were():
    """0.24 m, 0.18 m and 0.6 deg of drift over a minute along three piers: the map re-laid with
    the track is within a few centimetres of the truth everywhere, the drift's start included."""
    rng = np.random.default_rng(3)
    history, truth, laid, times = _history(rng)
    before = _horizontal_error(laid, truth)
    assert np.median(before[times > 40.0]) > 0.2
    track = smooth_history(history, config=RegistrationConfig())
    after = _horizontal_error(track.move(laid, times), truth)
    assert np.median(after) < 0.03
    assert np.percentile(after, 95) < 0.06
    assert track.pairs > 1000
    # the offsets follow the drift at every node
    assert np.abs(track.offsets[:, :2] - _drift(track.times_s)[:, :2]).max() < 0.06


def test_a_floor_alone_moves_nothing():
    """A bare floor says nothing of x, y or heading: no pair, and the track is the corrections
    the odometry was given (here none)."""
    rng = np.random.default_rng(4)
    history, _, laid, times = _history(rng, seconds=20.0, piers=False)
    track = smooth_history(history, config=RegistrationConfig())
    assert track.pairs == 0
    assert np.abs(track.offsets).max() < 1e-9
    np.testing.assert_allclose(track.move(laid, times), laid, atol=1e-9)


def test_the_same_history_gives_the_same_track():
    rng = np.random.default_rng(5)
    history, *_ = _history(rng, seconds=20.0)
    a = smooth_history(history, config=RegistrationConfig())
    b = smooth_history(history, config=RegistrationConfig())
    assert np.array_equal(a.offsets, b.offsets) and np.array_equal(a.times_s, b.times_s)


def test_without_drift_the_map_stays_where_it_was_laid():
    rng = np.random.default_rng(6)
    history, _truth, laid, times = _history(rng, seconds=30.0, drift=lambda t: np.zeros((*np.shape(t), 3)))
    track = smooth_history(history, config=RegistrationConfig())
    moved = track.move(laid, times)
    assert np.percentile(_horizontal_error(moved, laid), 95) < 0.01


def test_reproject_moves_points_and_origins_and_keeps_the_rest():
    """A cloud laid with a correction in force: the track moves its points and their sonar
    origins (unknown origins stay unknown); times, intensities and bearings are kept."""
    h = SweepHistory(voxel_m=0.15)
    h.on_odometry(0.0, position_m=np.zeros(3), t_m=np.array([0.5, -0.2]), psi_rad=0.1)
    track = FrameTrack(np.array([0.0, 1.0]), np.array([[0.5, -0.2, 0.1], [0.5, -0.2, 0.1]]), h)
    pts = np.array([[1.0, 2.0, -3.0], [4.0, -1.0, -2.0]], dtype=np.float32)
    origins = np.array([[0.0, 0.0, -3.0], [np.nan, np.nan, np.nan]], dtype=np.float32)
    bearing = np.array([0.2, np.nan], dtype=np.float32)
    cloud = Cloud(pts, np.array([0.2, 0.7]), np.array([10, 20], dtype=np.uint8), origins, bearing)
    same = track.reproject(cloud)  # the track is the correction the points were laid with
    np.testing.assert_allclose(same.points_m, pts, atol=1e-5)
    np.testing.assert_allclose(same.origins_m[0], origins[0], atol=1e-5)
    assert np.isnan(same.origins_m[1]).all()
    assert np.array_equal(same.t_s, cloud.t_s) and np.array_equal(same.intensity, cloud.intensity)
    np.testing.assert_array_equal(same.bearing_rad, bearing)
    shifted = FrameTrack(track.times_s, track.offsets + np.array([0.3, 0.0, 0.0]), h).reproject(cloud)
    np.testing.assert_allclose(shifted.points_m[:, 0] - pts[:, 0], 0.3, atol=1e-5)
    np.testing.assert_allclose(shifted.origins_m[0, 0] - origins[0, 0], 0.3, atol=1e-5)


@settings(max_examples=30, deadline=None)
@given(
    st.floats(-5, 5),
    st.floats(-5, 5),
    st.floats(-math.pi, math.pi),
    st.floats(-20, 20),
    st.floats(-20, 20),
)
def test_a_track_equal_to_the_corrections_moves_nothing(tx, ty, psi, x, y):
    """Moving a point laid with a correction by a track equal to that correction is the identity
    (the point to the odometry's frame and back)."""
    h = SweepHistory(voxel_m=0.1)
    h.on_odometry(0.0, position_m=np.zeros(3), t_m=np.array([tx, ty]), psi_rad=psi)
    track = FrameTrack(np.array([0.0, 1.0]), np.array([[tx, ty, psi], [tx, ty, psi]]), h)
    p = np.array([[x, y, -1.0]])
    np.testing.assert_allclose(track.move(p, np.array([0.5])), p, atol=1e-9)


def test_corrections_are_those_of_the_last_message_before():
    h = SweepHistory(voxel_m=0.1)
    for t, dx in ((1.0, 0.1), (2.0, 0.2), (3.0, 0.3)):
        h.on_odometry(t, position_m=np.zeros(3), t_m=np.array([dx, 0.0]), psi_rad=0.0)
    h.on_odometry(2.5, position_m=np.zeros(3), t_m=np.array([9.0, 0.0]), psi_rad=0.0)  # out of order: ignored
    t_m, _ = h.corrections_at(np.array([0.5, 1.0, 1.9, 2.0, 2.9, 7.0]))
    np.testing.assert_allclose(t_m[:, 0], [0.1, 0.1, 0.1, 0.2, 0.2, 0.3])


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="voxel_m"):
        SweepHistory(voxel_m=0.0)
    h = SweepHistory(voxel_m=0.1)
    with pytest.raises(ValueError, match="history"):
        smooth_history("not a history", config=RegistrationConfig())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_correspondence_m"):
        smooth_history(h, config=RegistrationConfig(), max_correspondence_m=0.5, start_correspondence_m=0.2)
    with pytest.raises(ValueError, match="max_incidence_deg"):
        smooth_history(h, config=RegistrationConfig(), max_incidence_deg=95.0)
    with pytest.raises(ValueError, match="huber_m"):
        smooth_history(h, config=RegistrationConfig(), huber_m=0.0)
    track = FrameTrack(np.array([0.0, 1.0]), np.zeros((2, 3)), h)
    with pytest.raises(ValueError, match="t_s"):
        track.move(np.zeros((2, 3)), np.zeros(3))


def _flared(rng, position, *, n=90):
    """As :func:`_seen`, with every pier's flanks smeared outward as the beam width smears a
    strong echo past the silhouette: from nothing 65 deg round the pier from the line of sight to
    0.15 m at 85 deg."""
    parts = [np.c_[position[:2] + rng.uniform(-6, 6, (n // 3, 2)), np.full(n // 3, -8.0)]]
    for c in PIERS:
        to = position[:2] - c
        if np.hypot(*to) > 8.0:
            continue
        off = rng.uniform(-math.radians(85), math.radians(85), n // 3)
        a = math.atan2(to[1], to[0]) + off
        r = RADIUS + 0.15 * np.clip((np.abs(off) - math.radians(65)) / math.radians(20), 0.0, 1.0)
        parts.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), rng.uniform(-8, 0, n // 3)])
    pts = np.vstack(parts)
    return pts + rng.normal(0.0, 0.01, pts.shape)


def test_flanks_seen_at_grazing_incidence_do_not_pull_the_views_apart(monkeypatch):
    """Without drift, but with each view's flanks flared outward: the flanks of one view lie off
    the surface another view sees face-on, and matched, they move the views by centimetres; only
    the points seen within ``max_incidence_deg`` of face-on are matched, and the map stays put."""
    import tests.core.perception.test_sweep_graph as here

    monkeypatch.setattr(here, "_seen", lambda rng, position, piers=True: _flared(rng, position))
    still = lambda t: np.zeros((*np.shape(t), 3))  # noqa: E731
    history, _, laid, times = _history(np.random.default_rng(8), seconds=40.0, drift=still)
    moved = {
        limit: _horizontal_error(
            smooth_history(history, config=RegistrationConfig(), max_incidence_deg=limit).move(laid, times), laid
        )
        for limit in (None, 70.0)
    }
    assert np.percentile(moved[None], 95) > 0.12
    assert np.percentile(moved[70.0], 95) < 0.05
