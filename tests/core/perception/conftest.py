"""Shared synthetic sonar for the perception tests."""

import numpy as np
import pytest


def _fan_ping(rng, *, origin_m, bearings_rad, tilt_rad, piers_xy, radius_m, floor_z_m=-8.0,
              vfov_rad=np.radians(12.0), range_noise_m=0.02, speckle=0.03, range_max_m=10.0):
    """One sonar-like ping as world points: a ray per bearing at a random elevation in the
    aperture around ``tilt_rad``, first hit on a flat floor or a vertical round pier, Gaussian
    range noise and a fraction ``speckle`` of returns at random ranges."""
    n = len(bearings_rad)
    elev = tilt_rad + rng.uniform(-vfov_rad / 2, vfov_rad / 2, n)
    d = np.c_[np.cos(elev) * np.cos(bearings_rad), np.cos(elev) * np.sin(bearings_rad), np.sin(elev)]
    t = np.full(n, np.inf)
    down = d[:, 2] < -1e-9
    t[down] = (floor_z_m - origin_m[2]) / d[down, 2]
    a = (d[:, :2] ** 2).sum(axis=1)
    for c in piers_xy:
        o = origin_m[:2] - c
        b = d[:, :2] @ o
        disc = b * b - a * (o @ o - radius_m**2)
        th = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        t = np.minimum(t, np.where(th > 0, th, np.inf))
    r = t + rng.normal(0.0, range_noise_m, n)
    noisy = rng.random(n) < speckle
    r[noisy] = rng.uniform(1.0, range_max_m, int(noisy.sum()))
    ok = np.isfinite(r) & (r < range_max_m)
    return (origin_m + r[ok, None] * d[ok]).astype(np.float32)


@pytest.fixture
def fan_ping():
    return _fan_ping
