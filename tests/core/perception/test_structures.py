"""Structure measurement (core/perception/structures.py): circle fits on partial arcs, vertical
cylinders from slices, spacings along the principal line (the paper's Table 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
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


@settings(max_examples=12, deadline=None)
@given(
    radius=st.floats(0.5, 1.5),
    span_deg=st.floats(70.0, 160.0),
    noise=st.floats(0.005, 0.05),
    n=st.integers(40, 300),
    weighted=st.booleans(),
)
def test_the_circle_covariance_matches_the_scatter_of_repeated_fits(radius, span_deg, noise, n, weighted):
    """Over 150 noisy draws of the same arc, the standard deviation of the fitted radius and
    centre is what :func:`circle_covariance` says from one draw (within 35 %), where its first-order
    (linearised) estimate holds: range noise at most 15 % of the arc's sagitta. Beyond that (a
    0.5 m radius seen over 70 deg with 4.7 cm of noise: noise half the sagitta) the fit turns
    non-linear and the linearised sigma is several times too small."""
    from hypothesis import assume

    from core.perception.structures import circle_covariance

    sagitta_m = radius * (1.0 - math.cos(math.radians(span_deg) / 2.0))
    assume(noise <= 0.15 * sagitta_m)

    rng = np.random.default_rng(7)
    angles = np.radians(np.linspace(-span_deg / 2, span_deg / 2, n))
    fits, predicted = [], []
    for _ in range(150):
        r = radius + rng.normal(0.0, noise, n)
        xy = np.c_[r * np.cos(angles), r * np.sin(angles)]
        c, rr = fit_circle(xy)
        fits.append([c[0], c[1], rr])
        cov = circle_covariance(xy, c, rr, sigma_m=np.full(n, noise) if weighted else None)
        predicted.append(np.sqrt(np.diag(cov)))
    observed = np.std(np.array(fits), axis=0)
    assert np.allclose(np.median(predicted, axis=0), observed, rtol=0.35)


def test_point_sigmas_grow_with_range_and_incidence_towards_the_silhouette():
    from core.perception.structures import point_sigmas_m

    centre = np.array([0.0, 0.0])
    view = np.array([[0.0, -6.0]])
    # face-on (nearest point), and at the silhouette's edge (the ray tangent to the circle)
    tangent = math.asin(1.0 / 6.0)
    edge = np.array([math.cos(tangent), -math.sin(tangent)])  # unit circle, where the view ray is tangent
    xy = np.array([[0.0, -1.0], edge])
    sig = point_sigmas_m(xy, centre, view, bearing_sigma_rad=0.004, range_sigma_m=0.02)
    assert sig[0] == pytest.approx(0.02)
    assert sig[1] == pytest.approx(math.sqrt(35.0) * 0.004, rel=1e-6)  # range sqrt(36 - 1) times sigma


def _one_view_pier(rng, *, diameter, distance, flare_rad, n=4000):
    """The near-side arc of a pier seen from (0, -distance), 2 cm range noise, each point
    pushed outwards in bearing by ``flare_rad`` times how near it is to the silhouette's edge
    (the flare of a strong echo), over heights -7 .. -2 m."""
    r0 = diameter / 2
    sensor = np.array([0.0, -distance])
    half = math.asin(r0 / distance)
    bearing = rng.uniform(-half, half, n)  # from the sensor, about its line to the centre
    # the first hit of each bearing on the circle, then the flare and the range noise
    b = math.pi / 2 + bearing
    d = np.c_[np.cos(b), np.sin(b)]
    o = sensor
    proj = d @ -o
    rng_m = proj - np.sqrt(np.maximum(proj**2 - (o @ o - r0**2), 0.0)) + rng.normal(0.0, 0.02, n)
    b = b + np.sign(bearing) * flare_rad * (np.abs(bearing) / half) ** 8
    xy = sensor + rng_m[:, None] * np.c_[np.cos(b), np.sin(b)]
    return np.c_[xy, rng.uniform(-7.0, -2.0, n)], sensor


def test_weighting_by_range_and_incidence_reduces_the_flare_bias_and_reports_a_sigma():
    """A pier 7 m away whose arc is widened at its ends by half the beam width: the fit
    weighted by range and incidence (the sensor's place given) reads it less wide than the
    plain fit; both report finite uncertainties, and without the flare the error is within 2 sigma."""
    flared, sensor = _one_view_pier(np.random.default_rng(3), diameter=1.2, distance=7.0, flare_rad=math.radians(0.3))
    (p,) = fit_vertical_cylinders(flared, seed=0)
    (w,) = fit_vertical_cylinders(flared, seed=0, viewpoints_m=[sensor], beam_width_rad=math.radians(0.6))
    assert 0.0 < w.diameter_m - 1.2 < p.diameter_m - 1.2
    for s in (p, w):
        assert 0.0 < s.diameter_sigma_m < 0.2 and 0.0 < s.center_sigma_m < 0.2
        assert all(math.isfinite(c.radius_sigma_m) and c.radius_sigma_m > 0.0 for c in s.slice_circles)
    assert p.center_sigma_m >= 0.02  # without viewpoints: the common range offset as a floor
    clean, _ = _one_view_pier(np.random.default_rng(4), diameter=1.2, distance=7.0, flare_rad=0.0)
    (c,) = fit_vertical_cylinders(clean, seed=0, viewpoints_m=[sensor])
    assert abs(c.diameter_m - 1.2) <= 2.0 * c.diameter_sigma_m
    assert float(np.hypot(*c.center_m)) <= 2.0 * c.center_sigma_m
    for bad in ([[0.0]], [[np.nan, 0.0]], np.zeros((0, 2))):
        with pytest.raises(ValueError, match="viewpoints_m"):
            fit_vertical_cylinders(flared, viewpoints_m=bad)
    with pytest.raises(ValueError, match="beam_width_rad"):
        fit_vertical_cylinders(flared, beam_width_rad=0.0)


@settings(max_examples=20, deadline=None)
@given(radius=st.floats(0.5, 1.5), distance=st.floats(4.0, 9.0), offset=st.floats(-0.03, 0.03), n=st.integers(30, 200))
def test_the_range_offset_sensitivity_is_the_refit_of_points_moved_along_their_rays(radius, distance, offset, n):
    """The first-order response of the fit to a common range offset is what refitting the moved
    points gives (within 10 % of the move, plus 0.2 mm)."""
    from core.perception.structures import range_offset_sensitivity

    sensor = np.array([0.0, -distance])
    half = math.asin(radius / distance)
    bearing = math.pi / 2 + np.linspace(-0.97 * half, 0.97 * half, n)
    d = np.c_[np.cos(bearing), np.sin(bearing)]
    proj = d @ -sensor
    rng_m = proj - np.sqrt(np.maximum(proj**2 - (sensor @ sensor - radius**2), 0.0))
    xy = sensor + rng_m[:, None] * d
    moved = sensor + (rng_m + offset)[:, None] * d
    c0, r0 = fit_circle(xy)
    c1, r1 = fit_circle(moved)
    predicted = offset * range_offset_sensitivity(xy, c0, np.full(n, 0.02), sensor[None, :])
    observed = np.array([c1[0] - c0[0], c1[1] - c0[1], r1 - r0])
    assert np.all(np.abs(predicted - observed) <= 0.1 * abs(offset) + 2e-4)


def _one_view_pier_by_height(rng, *, diameter, distance, flare_rad, n=6000):
    """A pier seen from (0, -distance) over heights -7 .. -2 m, 2 cm range noise: above -3 m
    (the heights near the horizontal, which many pings see) the whole near-side arc, below it
    only the middle 60 % of the silhouette's bearings, whose ends are pushed outwards by up to
    ``flare_rad`` (a short arc widened at its ends)."""
    r0 = diameter / 2
    sensor = np.array([0.0, -distance])
    half = math.asin(r0 / distance)
    z = rng.uniform(-7.0, -2.0, n)
    whole = z > -3.0
    reach = np.where(whole, 0.97 * half, 0.6 * half)
    bearing = rng.uniform(-1.0, 1.0, n) * reach
    b = math.pi / 2 + bearing
    d = np.c_[np.cos(b), np.sin(b)]
    proj = d @ -sensor
    rng_m = proj - np.sqrt(np.maximum(proj**2 - (sensor @ sensor - r0**2), 0.0)) + rng.normal(0.0, 0.02, n)
    b = b + np.where(whole, 0.0, np.sign(bearing) * flare_rad * (np.abs(bearing) / reach) ** 6)
    xy = sensor + rng_m[:, None] * np.c_[np.cos(b), np.sin(b)]
    return np.c_[xy, z], sensor


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_with_viewpoints_the_slices_are_combined_by_their_uncertainty(seed):
    """Eight slices see a short, widened arc of a 1.2 m pier 7 m away and two see its whole
    arc: the median of the slices reads it about 8 cm wide; weighted by their uncertainties the
    whole arcs count most and the error is within 3 cm and within 2 sigma, and the sigma is not
    below the best slice's."""
    pts, sensor = _one_view_pier_by_height(
        np.random.default_rng(seed), diameter=1.2, distance=7.0, flare_rad=math.radians(0.25)
    )
    (w,) = fit_vertical_cylinders(pts, seed=0, viewpoints_m=[sensor], beam_width_rad=math.radians(0.6))
    median = 2.0 * float(np.median([c.radius_m for c in w.slice_circles]))
    assert median - 1.2 > 0.06
    assert abs(w.diameter_m - 1.2) < 0.03
    assert abs(w.diameter_m - 1.2) <= 2.0 * w.diameter_sigma_m
    assert w.diameter_sigma_m >= 2.0 * min(c.radius_sigma_m for c in w.slice_circles)
    assert w.center_sigma_m >= min(c.center_sigma_m for c in w.slice_circles)


def _structure(x, y, diameter):
    return Structure(
        center_m=np.array([x, y]),
        diameter_m=diameter,
        inliers=100,
        slices=5,
        z_min_m=-5.0,
        z_max_m=-2.0,
        diameter_spread_m=0.01,
        rms_m=0.01,
    )


def test_add_unmatched_adds_only_the_structures_that_overlap_none_found():
    from core.perception.structures import add_unmatched

    found = [_structure(0.0, 0.0, 2.0), _structure(6.0, 0.0, 1.5)]
    more = [_structure(0.3, 0.1, 2.1), _structure(12.0, 0.5, 1.2), _structure(6.0, 1.2, 1.5)]
    out = add_unmatched(found, more)
    assert [round(float(s.center_m[0]), 1) for s in out] == [0.0, 6.0, 12.0]  # along the line
    assert out[0] is found[0] and out[1] is found[1] and out[2] is more[1]
    assert add_unmatched([], more[:2]) == order_along_line(more[:2])
    assert add_unmatched(found, []) == order_along_line(found)


def _tilted_ray(tilt_rad, bearing_rad, elevation_rad):
    """A ray of a sonar whose boresight is ``tilt_rad`` above the horizontal, in W (heading +x)."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    ce, se = np.cos(elevation_rad), np.sin(elevation_rad)
    cb, sb = np.cos(bearing_rad), np.sin(bearing_rad)
    return np.stack([c * ce * cb - s * se, ce * sb, s * ce * cb + c * se], axis=-1)


@settings(max_examples=40, deadline=None)
@given(
    eps_deg=st.floats(0.0, 40.0),
    vfov_deg=st.floats(2.0, 20.0),
    hfov_deg=st.floats(20.0, 130.0),
    up=st.booleans(),
)
def test_the_cone_spread_bounds_how_far_apart_a_tilted_beams_rays_point(eps_deg, vfov_deg, hfov_deg, up):
    """A point placed at the aperture's edge nearest the horizontal, ``eps`` from it: over the
    fan's bearings and the aperture's elevations, the plan-view azimuth of a ray differs from
    that of the edge's ray at the same bearing by at most the spread, which it reaches; the
    spread grows with ``eps`` and is the same looking up or down."""
    from core.perception.structures import elevation_azimuth_spread_rad

    eps, half_v, half_h = math.radians(eps_deg), 0.5 * math.radians(vfov_deg), 0.5 * math.radians(hfov_deg)
    sign = 1.0 if up else -1.0
    point = np.array([[7.0 * math.cos(eps), 0.0, sign * 7.0 * math.sin(eps)]])
    kw = {"vfov_rad": 2.0 * half_v, "hfov_rad": 2.0 * half_h}
    spread = float(elevation_azimuth_spread_rad(point, np.zeros((1, 3)), **kw)[0])
    tilt = sign * (eps + half_v)
    b, e = np.meshgrid(np.linspace(-half_h, half_h, 201), np.linspace(-half_v, half_v, 41), indexing="ij")
    rays = _tilted_ray(tilt, b, e)
    edge = _tilted_ray(tilt, b[:, :1], np.full((len(b), 1), -sign * half_v))
    az = np.arctan2(rays[..., 1], rays[..., 0]) - np.arctan2(edge[..., 1], edge[..., 0])
    assert float(np.abs(az).max()) <= spread * 1.01 + 1e-9
    assert float(np.abs(az).max()) >= spread * 0.97 - 1e-9
    steeper = np.array([[7.0 * math.cos(eps + 0.05), 0.0, sign * 7.0 * math.sin(eps + 0.05)]])
    assert float(elevation_azimuth_spread_rad(steeper, np.zeros((1, 3)), **kw)[0]) > spread


def _cone_pier(rng, *, diameter, distance, off_deg, station_z=-3.0, vfov_deg=12.0, hfov_deg=70.0):
    """A pier ``off_deg`` off the fan's centre line scanned at tilts -30 .. +6 deg from one place at
    ``station_z``: every beam's echo is the first hit over its vertical aperture's rays (the floor
    at -8 m ends the pier), 2 cm range noise, and placed like ``nearest_horizontal`` does, along
    the ray of the aperture's edge nearest the horizontal."""
    r0, half = diameter / 2, math.radians(vfov_deg) / 2
    c = distance * np.array([math.cos(math.radians(off_deg)), math.sin(math.radians(off_deg))])
    b, e = np.meshgrid(
        np.radians(np.linspace(-hfov_deg / 2, hfov_deg / 2, 256)), np.linspace(-half, half, 48), indexing="ij"
    )
    out = []
    for tilt in np.radians(np.arange(-30.0, 7.0)):
        d = _tilted_ray(tilt, b, e)
        dh = d[..., :2]
        a, q = (dh * dh).sum(axis=-1), dh @ c
        disc = q * q - a * (c @ c - r0 * r0)
        t = np.where(disc > 0.0, (q - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12), np.inf)
        t = np.where(station_z + t * d[..., 2] < -8.0, np.inf, t).min(axis=1)
        hit = np.isfinite(t)
        edge = _tilted_ray(tilt, b[hit, 0], np.full(int(hit.sum()), min(half, max(-half, -tilt))))
        out.append(np.array([0.0, 0.0, station_z]) + (t[hit] + rng.normal(0.0, 0.02, int(hit.sum())))[:, None] * edge)
    return np.concatenate(out), c


@pytest.mark.parametrize("seed", [0, 1])
def test_the_cone_spread_in_the_weights_keeps_a_pier_off_the_fans_centre_honest(seed):
    """A 1 m pier 7.5 m away, 25 deg off the fan's centre line: the steeper rays of the tilted
    pings reach past its flank nearer the centre line, and their echoes, placed along the
    aperture's edge nearest the horizontal, widen the arcs of the steep slices. Without the
    aperture the fit reads it several centimetres wide with a sigma that does not cover it; with
    the cone's spread in the points' bearing errors it reads it less wide, within 2 sigma. On the
    fan's centre line there is no spread to speak of and both read it within 1 cm."""
    pts, centre = _cone_pier(np.random.default_rng(seed), diameter=1.0, distance=7.5, off_deg=25.0)
    views = [[0.0, 0.0, -3.0]]
    (plain,) = fit_vertical_cylinders(pts, seed=0, viewpoints_m=views, min_points=10)
    aperture = {"vfov_rad": math.radians(12.0), "hfov_rad": math.radians(70.0)}
    (cone,) = fit_vertical_cylinders(pts, seed=0, viewpoints_m=views, min_points=10, **aperture)
    assert plain.diameter_m - 1.0 > 2.0 * plain.diameter_sigma_m
    assert abs(cone.diameter_m - 1.0) < plain.diameter_m - 1.0
    assert abs(cone.diameter_m - 1.0) <= 2.0 * cone.diameter_sigma_m
    assert float(np.hypot(*(cone.center_m - centre))) <= 2.0 * cone.center_sigma_m
    pts, centre = _cone_pier(np.random.default_rng(seed), diameter=1.0, distance=7.5, off_deg=0.0)
    for options in ({}, aperture):
        (s,) = fit_vertical_cylinders(pts, seed=0, viewpoints_m=views, min_points=10, **options)
        assert abs(s.diameter_m - 1.0) < 0.01
    with pytest.raises(ValueError, match="vfov_rad"):
        fit_vertical_cylinders(pts, viewpoints_m=[[0.0, 0.0]], **aperture)
    with pytest.raises(ValueError, match="hfov_rad"):
        fit_vertical_cylinders(pts, viewpoints_m=views, vfov_rad=0.2, hfov_rad=-1.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_each_points_own_origin_replaces_the_nearest_of_a_list_of_viewpoints(seed):
    """The sonar saw a 1.2 m pier from 7 m, and went on to a place 1.6 m behind it that saw
    none of these points. Given both places, each point is weighted as seen from the nearer one,
    the wrong one here; given each point's own origin (as the map keeps it), the fit is the one
    from the true place alone, bit for bit."""
    pts, sensor = _one_view_pier_by_height(
        np.random.default_rng(seed), diameter=1.2, distance=7.0, flare_rad=math.radians(0.25)
    )
    seen_from = np.array([sensor[0], sensor[1], -3.0])
    (alone,) = fit_vertical_cylinders(pts, seed=0, viewpoints_m=[seen_from])
    (own,) = fit_vertical_cylinders(pts, seed=0, origins_m=np.broadcast_to(seen_from, pts.shape))
    for name in ("diameter_m", "diameter_sigma_m", "center_sigma_m"):
        assert getattr(own, name) == getattr(alone, name), name
    assert np.array_equal(own.center_m, alone.center_m)
    assert abs(own.diameter_m - 1.2) < 0.03 and abs(own.diameter_m - 1.2) <= 2.0 * own.diameter_sigma_m
    (nearest,) = fit_vertical_cylinders(pts, seed=0, viewpoints_m=[seen_from, [0.0, 1.6, -3.0]])
    assert nearest.diameter_m != own.diameter_m and nearest.diameter_sigma_m != own.diameter_sigma_m


def test_per_point_origins_and_bearings_are_checked_naming_the_argument():
    pts, sensor = _one_view_pier_by_height(np.random.default_rng(3), diameter=1.2, distance=7.0, flare_rad=0.0)
    origins = np.broadcast_to([sensor[0], sensor[1], -3.0], pts.shape).copy()
    aperture = {"vfov_rad": math.radians(12.0), "hfov_rad": math.radians(70.0)}
    with pytest.raises(ValueError, match=r"origins_m: expected one finite origin per point, shape \(\d+, 3\), got"):
        fit_vertical_cylinders(pts, origins_m=origins[:-1])
    origins[5] = np.nan
    with pytest.raises(ValueError, match=r"origins_m: row 5 is not finite \(an unknown origin\)"):
        fit_vertical_cylinders(pts, origins_m=origins)
    origins[5] = origins[4]
    with pytest.raises(ValueError, match="viewpoints_m, origins_m: give one of them"):
        fit_vertical_cylinders(pts, origins_m=origins, viewpoints_m=[[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="bearing_rad: needs origins_m"):
        fit_vertical_cylinders(pts, bearing_rad=np.zeros(len(pts)), viewpoints_m=origins[:1], **aperture)
    with pytest.raises(ValueError, match="bearing_rad: needs vfov_rad"):
        fit_vertical_cylinders(pts, origins_m=origins, bearing_rad=np.zeros(len(pts)))
    with pytest.raises(ValueError, match=r"bearing_rad: expected \(\d+,\) finite values"):
        fit_vertical_cylinders(pts, origins_m=origins, bearing_rad=np.zeros(3), **aperture)


@settings(max_examples=40, deadline=None)
@given(
    eps_deg=st.floats(0.0, 40.0),
    vfov_deg=st.floats(2.0, 20.0),
    hfov_deg=st.floats(20.0, 130.0),
    fraction=st.floats(0.0, 1.0),
    up=st.booleans(),
)
@example(eps_deg=39.0, vfov_deg=20.0, hfov_deg=121.0, fraction=0.0, up=False)  # its worst inside the edge
def test_the_cone_spread_at_a_points_own_bearing(eps_deg, vfov_deg, hfov_deg, fraction, up):
    """With each point's bearing known, the spread is the one at that bearing: the plan-view
    azimuths of that beam's rays differ from its edge ray's by at most it, and reach it; none on
    the fan's centre line, never above the worst, the same for either sign of the bearing. The
    worst is at the fan's edge or, at steep tilts and wide fans, a few degrees inside it: at the
    box's corner (eps 40, vfov 20, hfov 130 deg) the spread peaks at 55 of 65 deg, 0.47 % above
    the edge's (a scan of 4001 bearings over the whole box), so the edge is within 1 % of it."""
    from core.perception.structures import elevation_azimuth_spread_rad

    eps, half_v, half_h = math.radians(eps_deg), 0.5 * math.radians(vfov_deg), 0.5 * math.radians(hfov_deg)
    sign = 1.0 if up else -1.0
    point = np.array([[7.0 * math.cos(eps), 0.0, sign * 7.0 * math.sin(eps)]] * 3)
    kw = {"vfov_rad": 2.0 * half_v, "hfov_rad": 2.0 * half_h}
    bearing = fraction * half_h
    at = elevation_azimuth_spread_rad(
        point, np.zeros((3, 3)), per_point=True, bearing_rad=[bearing, -bearing, 0.0], **kw
    )
    worst = float(elevation_azimuth_spread_rad(point[:1], np.zeros((1, 3)), **kw)[0])
    edge_of_fan = elevation_azimuth_spread_rad(point[:1], np.zeros((1, 3)), bearing_rad=[half_h], **kw)
    assert at[0] == at[1] and at[2] == 0.0 and at[0] <= worst + 1e-12
    assert 0.99 * worst <= float(edge_of_fan[0]) <= worst + 1e-12
    tilt = sign * (eps + half_v)
    e = np.linspace(-half_v, half_v, 401)
    rays = _tilted_ray(tilt, np.full_like(e, bearing), e)
    edge = _tilted_ray(tilt, bearing, -sign * half_v)
    az = np.abs(np.arctan2(rays[:, 1], rays[:, 0]) - math.atan2(edge[1], edge[0]))
    assert float(az.max()) == pytest.approx(float(at[0]), rel=1e-6, abs=1e-12)


def test_a_maps_cloud_gives_the_fit_its_origins_only_when_it_knows_them_all():
    from core.perception.structures import seen_from_options
    from core.types import Cloud

    pts, sensor = _one_view_pier_by_height(np.random.default_rng(4), diameter=1.2, distance=7.0, flare_rad=0.0)
    n = len(pts)
    origins = np.broadcast_to([sensor[0], sensor[1], -3.0], (n, 3)).astype(np.float32)
    bearing = np.arctan2(sensor[0] - pts[:, 0], pts[:, 1] - sensor[1]).astype(np.float32)  # boresight +y, left +
    cloud = Cloud(pts.astype(np.float32), np.zeros(n), np.zeros(n, np.uint8), origins_m=origins, bearing_rad=bearing)
    sonar = {"beam_width_rad": math.radians(0.6), "vfov_rad": math.radians(12.0), "hfov_rad": math.radians(70.0)}
    options = seen_from_options(cloud, **sonar)
    assert options.keys() == {"origins_m", *sonar} and options["origins_m"] is cloud.origins_m
    by_bearing = seen_from_options(cloud, **sonar, by_bearing=True)
    assert by_bearing.keys() == {"origins_m", "bearing_rad", *sonar} and by_bearing["bearing_rad"] is cloud.bearing_rad
    for opts in (options, by_bearing):
        (pier,) = fit_vertical_cylinders(cloud.points_m, seed=0, **opts)
        assert abs(pier.diameter_m - 1.2) <= 2.0 * pier.diameter_sigma_m
    with pytest.raises(ValueError, match="by_bearing"):
        seen_from_options(cloud, **sonar, by_bearing="yes")
    # seen from two places 5 m apart (a second station): the plain fit, which reads such maps better
    moved = cloud.origins_m.copy()
    moved[::2, 0] += 5.0
    two = Cloud(cloud.points_m, cloud.t_s, cloud.intensity, origins_m=moved, bearing_rad=cloud.bearing_rad)
    assert seen_from_options(two, **sonar) == {} and seen_from_options(two, **sonar, one_place_m=6.0) != {}
    turned = cloud.origins_m.copy()
    turned[::2, :2] += 0.3 * np.array([math.cos(1.0), math.sin(1.0)])  # the sonar's circle, turning in place
    one = Cloud(cloud.points_m, cloud.t_s, cloud.intensity, origins_m=turned, bearing_rad=cloud.bearing_rad)
    assert seen_from_options(one, **sonar)["origins_m"] is one.origins_m
    with pytest.raises(ValueError, match="one_place_m"):
        seen_from_options(cloud, **sonar, one_place_m=-1.0)
    unknown_one = cloud.origins_m.copy(), cloud.bearing_rad.copy()
    unknown_one[0][7], unknown_one[1][7] = np.nan, np.nan
    partly = Cloud(cloud.points_m, cloud.t_s, cloud.intensity, origins_m=unknown_one[0], bearing_rad=unknown_one[1])
    assert seen_from_options(partly, **sonar) == {}  # the plain fit, unit weights
    assert seen_from_options(Cloud(cloud.points_m, cloud.t_s, cloud.intensity), **sonar) == {}
    with pytest.raises(ValueError, match="cloud: expected a Cloud"):
        seen_from_options(pts, **sonar)
    with pytest.raises(ValueError, match="vfov_rad"):
        seen_from_options(cloud, **{**sonar, "vfov_rad": 0.0})
