"""Structure measurement (core/perception/structures.py): circle fits on partial arcs, vertical
cylinders from slices, spacings along the principal line (the paper's Table 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import MappingConfig
from core.perception.mapping import Map
from core.perception.structures import (
    Structure,
    fit_circle,
    fit_circle_ransac,
    fit_vertical_cylinders,
    measure_structures,
    order_along_line,
    spacings,
)


def _piers_scene(seed: int):
    """2-5 piers (diameter 1-3 m, spacings 4-9 m) on a line of random direction; each seen by a
    sensor 8 m in front as a near-side arc of 100-150 deg with 2-5 cm Gaussian radial noise;
    10-20 % uniform outliers in the bounding box (inside the piers too)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 6))
    diameters = rng.uniform(1.0, 3.0, n)
    gaps = np.maximum(rng.uniform(4.0, 9.0, n - 1), (diameters[:-1] + diameters[1:]) / 2 + 1.0)
    heading = rng.uniform(0.0, math.pi)
    u = np.array([math.cos(heading), math.sin(heading)])
    centres = np.concatenate([[0.0], np.cumsum(gaps)])[:, None] * u + rng.uniform(-20, 20, 2)
    sensor = centres.mean(axis=0) + 8.0 * np.array([-u[1], u[0]])
    noise, outliers, arc = rng.uniform(0.02, 0.05), rng.uniform(0.10, 0.20), rng.uniform(100.0, 150.0)
    parts = []
    for c, d in zip(centres, diameters, strict=True):
        look = math.atan2(sensor[1] - c[1], sensor[0] - c[0])
        a = look + np.radians(rng.uniform(-arc / 2, arc / 2, 2000))
        r = d / 2 + rng.normal(0.0, noise, 2000)
        parts.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), rng.uniform(-7.0, -2.0, 2000)])
    pts = np.concatenate(parts)
    lo, hi = pts.min(axis=0) - np.array([2, 2, 0]), pts.max(axis=0) + np.array([2, 2, 0])
    pts = np.concatenate([pts, rng.uniform(lo, hi, (int(outliers / (1 - outliers) * len(pts)), 3))])
    rng.shuffle(pts)
    return pts, centres, diameters


def _match(structures, centres):
    est = np.array([s.center_m for s in structures])
    idx = [int(np.argmin(np.hypot(*(est - c).T))) for c in centres]
    assert len(set(idx)) == len(idx), "two true piers matched the same structure"
    return [structures[i] for i in idx]


@settings(max_examples=60, deadline=None)
@given(
    cx=st.floats(-50, 50),
    cy=st.floats(-50, 50),
    r=st.floats(0.2, 5.0),
    start=st.floats(0, 2 * math.pi),
    span_deg=st.floats(30, 360),
    n=st.integers(3, 60),
)
def test_fit_circle_recovers_exact_points(cx, cy, r, start, span_deg, n):
    span = math.radians(span_deg)
    steps = n if span_deg >= 359.0 else n - 1
    a = start + span * np.arange(n) / steps
    xy = np.c_[cx + r * np.cos(a), cy + r * np.sin(a)]
    center, radius = fit_circle(xy)
    assert abs(center[0] - cx) < 1e-6 and abs(center[1] - cy) < 1e-6
    assert abs(radius - r) < 1e-6


def test_fit_circle_rejects_degenerate_input():
    with pytest.raises(ValueError, match="xy"):
        fit_circle(np.c_[np.arange(5.0), 2 * np.arange(5.0)])  # collinear
    with pytest.raises(ValueError, match="xy"):
        fit_circle(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="xy"):
        fit_circle(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="xy"):
        fit_circle(np.array([[0.0, 1.0], [1.0, np.nan], [2.0, 0.0]]))


def test_ransac_on_a_short_noisy_arc_with_outliers():
    rng = np.random.default_rng(11)
    a = np.radians(rng.uniform(-50, 50, 400))
    r = 1.2 + rng.normal(0, 0.03, 400)
    arc = np.c_[3.0 + r * np.cos(a), -2.0 + r * np.sin(a)]
    junk = rng.uniform([1.0, -4.5], [5.5, 0.5], (170, 2))  # 30 % outliers
    center, radius, inliers = fit_circle_ransac(np.concatenate([arc, junk]), inlier_tol_m=0.08, seed=0)
    assert np.hypot(center[0] - 3.0, center[1] + 2.0) < 0.05
    assert abs(radius - 1.2) < 0.03
    assert inliers[:400].mean() > 0.95
    assert fit_circle_ransac(np.c_[np.arange(50.0), np.zeros(50)], seed=0) is None  # a line


@pytest.mark.parametrize("seed", range(8))
def test_piers_on_noisy_partial_arcs(seed):
    pts, centres, diameters = _piers_scene(seed)
    fit = measure_structures(pts, seed=seed)
    assert len(fit.structures) == len(centres)
    matched = _match(list(fit.structures), centres)
    d_err = np.abs(np.array([s.diameter_m for s in matched]) - diameters)
    true_spacings = spacings([Structure(c, 0.0, 0, 0, 0.0, 0.0, 0.0, 0.0) for c in centres])
    s_err = np.abs(np.array(fit.spacings_m) - np.array(true_spacings))
    assert d_err.max() <= 0.06, d_err
    assert s_err.max() <= 0.05, s_err
    for s in fit.structures:
        assert s.slices >= 8 and s.inliers > 1000
        assert -7.0 <= s.z_min_m < s.z_max_m <= -2.0


def test_floor_and_noise_are_not_piers():
    rng = np.random.default_rng(12)
    floor = np.c_[rng.uniform(-10, 10, 20000), rng.uniform(-10, 10, 20000), rng.normal(-8.0, 0.03, 20000)]
    noise = rng.uniform([-10, -10, -8], [10, 10, -1], (3000, 3))
    assert fit_vertical_cylinders(np.concatenate([floor, noise])) == []
    assert fit_vertical_cylinders(np.empty((0, 3))) == []


def test_spacings_follow_the_principal_line_whatever_the_input_order():
    centres = [np.array([6.702, 0.1]), np.array([-6.178, -0.1]), np.array([0.0, 0.0])]
    structs = [Structure(c, 2.0, 100, 5, -5.0, -1.0, 0.01, 0.02) for c in centres]
    ordered = order_along_line(structs)
    assert [s.center_m[0] for s in ordered] == [-6.178, 0.0, 6.702]
    assert spacings(structs) == pytest.approx([math.hypot(6.178, 0.1), math.hypot(6.702, 0.1)])
    assert spacings(structs[:1]) == [] and spacings([]) == []


@pytest.mark.parametrize(
    "points, options, name",
    [
        (np.full((30, 3), np.nan), {}, "points_m"),
        (np.zeros((30, 2)), {}, "points_m"),
        (np.zeros((30, 3)), {"slice_m": 0.0}, "slice_m"),
        (np.zeros((30, 3)), {"radius_range_m": (2.0, 1.0)}, "radius_range_m"),
        (np.zeros((30, 3)), {"min_points": 2}, "min_points"),
        (np.zeros((30, 3)), {"inlier_tol_m": -0.1}, "inlier_tol_m"),
    ],
)
def test_bad_input_names_the_argument(points, options, name):
    with pytest.raises(ValueError, match=name):
        fit_vertical_cylinders(points, **options)


def _sonar_frames(fan_ping, seed=0):
    """The Table 2 layout (three piers, diameter 1.973 m, spacings 6.178 / 6.702 m) scanned from
    5.5 m in front of the middle pier at 3 m depth: the head sweeps -30 .. +5 deg at 1 deg per
    ping while the vehicle turns to each pier; rays at random elevations in the 12 deg aperture,
    first hit on a pier or the river bed (8 m), 2 cm range noise, 3 % speckle."""
    rng = np.random.default_rng(seed)
    p0 = np.array([0.0, -5.5, -3.0])
    piers = np.array([[-6.178, 0.0], [0.0, 0.0], [6.702, 0.0]])
    radius = 1.973 / 2
    frames = []
    for heading in (90.0, 40.0, 138.0):
        for i in range(72):
            step = i % 36
            tilt = math.radians(-30 + (step if i < 36 else 35 - step))
            bearing = math.radians(heading) + np.linspace(-math.radians(35), math.radians(35), 300)
            frames.append(
                fan_ping(rng, origin_m=p0, bearings_rad=bearing, tilt_rad=tilt, piers_xy=piers, radius_m=radius)
            )
    return frames, piers, radius


def test_table2_layout_through_the_map(fan_ping):
    frames, piers, radius = _sonar_frames(fan_ping)
    m = Map(MappingConfig())
    for i, frame in enumerate(frames):
        m.add(frame, t_s=0.1 * i)
    found = fit_vertical_cylinders(m.cloud().points_m, seed=0)
    assert len(found) == 3
    matched = _match(found, piers)
    errors = [abs(s.diameter_m - 2 * radius) for s in matched]
    errors += [abs(a - b) for a, b in zip(spacings(matched), (6.178, 6.702), strict=True)]
    assert max(errors) <= 0.10, errors
