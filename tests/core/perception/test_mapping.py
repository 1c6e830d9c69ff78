"""The map (core/perception/mapping.py): bounded store, eq. 10-12 filters, incremental = full."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from core.config import ConfigError, MappingConfig
from core.perception.mapping import Map, filter_full
from core.types import Cloud


def _plane(rng, n_side=60, spacing=0.05, z=-5.0, noise=0.005):
    g = (np.arange(n_side) - n_side / 2) * spacing
    x, y = np.meshgrid(g, g)
    pts = np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]
    pts[:, 2] += rng.normal(0.0, noise, len(pts))
    return pts


def _frames(fan_ping, seed=0, n_frames=160, beams=200):
    """Sonar-like frames: a fan of rays from a fixed head sweeping -30 .. +5 deg, each ray at a
    random elevation in the 12 deg aperture, first hit on a floor (z = -8) or on two round piers,
    2 cm range noise, 3 % speckle at random ranges."""
    rng = np.random.default_rng(seed)
    p0 = np.array([0.0, 0.0, -5.0])
    piers = np.array([[3.0, 6.0], [-3.0, 6.5]])
    out = []
    for i in range(n_frames):
        step = i % 36
        tilt = math.radians(-30 + (step if (i // 36) % 2 == 0 else 35 - step))
        yaw = math.radians(90.0 + 25.0 * math.sin(i / 40.0))
        bearing = yaw + np.linspace(-math.radians(35), math.radians(35), beams)
        out.append(fan_ping(rng, origin_m=p0, bearings_rad=bearing, tilt_rad=tilt, piers_xy=piers, radius_m=1.0))
    return out


def _snapshot(m: Map):
    s = m.stored()
    return m.counts, s.points_m.copy(), s.t_s.copy(), s.intensity.copy(), m.cloud().points_m.copy()


def _same(a, b) -> bool:
    return a[0] == b[0] and all(np.array_equal(x, y) for x, y in zip(a[1:], b[1:]))


def test_outlier_filter_removes_injected_outliers_and_keeps_a_dense_plane():
    rng = np.random.default_rng(1)
    plane = _plane(rng)
    outliers = np.c_[rng.uniform(-3, 3, 40), rng.uniform(-3, 3, 40), rng.uniform(-4.0, -1.0, 40)]
    pts = np.concatenate([plane, outliers])
    m = Map(MappingConfig())
    delta = m.add(pts, t_s=1.0, intensity=np.full(len(pts), 200, np.uint8))
    labels = m.labels()
    stored = m.stored().points_m
    is_outlier = stored[:, 2] > -4.5
    assert is_outlier.sum() == 40
    assert not labels["inlier"][is_outlier].any(), "an injected outlier survived eq. 11"
    assert labels["inlier"][~is_outlier].mean() > 0.98
    assert m.counts["rejected_outlier"] >= 40
    assert len(delta) == m.counts["kept"] == len(m.cloud())
    # same labels as open3d's remove_statistical_outlier on the same points (a full pass ran)
    ref = filter_full(stored, k=20, alpha=1.0)
    assert np.mean(ref == labels["inlier"]) > 0.999


def test_depth_filter_eq12_and_live_toggle():
    rng = np.random.default_rng(2)
    shallow = _plane(rng, n_side=40, z=-5.0)
    deep = _plane(rng, n_side=40, z=-9.9)
    m = Map(MappingConfig(depth_min_z_m=-9.6))
    m.add(np.concatenate([shallow, deep]), t_s=0.0)
    c = m.counts
    labels = m.labels()
    is_deep = m.stored().points_m[:, 2] < -9.6
    assert c["rejected_depth"] == np.count_nonzero(labels["inlier"] & is_deep) >= 0.85 * len(deep)
    assert not labels["kept"][is_deep].any()
    assert np.all(m.cloud().points_m[:, 2] >= -9.6)
    m.set_config(MappingConfig(depth_filter=False))
    assert m.counts == c  # applies from the next step only
    delta = m.add(np.empty((0, 3)), t_s=1.0)  # an empty add is a step
    assert m.counts["rejected_depth"] == 0
    assert len(delta) == c["rejected_depth"]
    assert np.all(delta.points_m[:, 2] < -9.6)


def test_incremental_filter_matches_the_full_filter(fan_ping):
    cfg = MappingConfig()
    m = Map(cfg)
    incremental_steps = 0
    for frame in _frames(fan_ping):
        m.add(frame, t_s=0.0)
        incremental_steps += not m.last_info["full_pass"]
    assert incremental_steps > 100
    stored = m.stored().points_m
    assert len(stored) > 15000
    ref = filter_full(stored, k=cfg.outlier_k, alpha=cfg.outlier_alpha)
    agreement = np.mean(ref == m.labels()["inlier"])
    print(f"incremental vs full label agreement {agreement:.4f} over {len(stored)} points")
    assert agreement >= 0.97, agreement
    # eq. 12 on top: the kept set is the inliers at or above the threshold
    kept = m.labels()["kept"]
    assert np.array_equal(kept, m.labels()["inlier"] & (stored[:, 2] >= cfg.depth_min_z_m))


def test_step_cost_does_not_depend_on_the_map_size(fan_ping):
    """The work of an incremental step (points searched, support gathered) is local: a map that
    also holds a far-away copy of the same data does the same work for the same frame."""
    frames = _frames(fan_ping, seed=3, n_frames=120)
    warm = np.concatenate(frames[:80])
    small, big = Map(refresh_points=0), Map(refresh_points=0)
    small.add(warm, t_s=0.0)
    big.add(np.concatenate([warm, warm + np.float32([252.0, 0.0, 0.0])]), t_s=0.0)
    assert big.counts["stored"] == 2 * small.counts["stored"]
    work_small, work_big = [], []
    for frame in frames[80:]:
        small.add(frame, t_s=1.0)
        big.add(frame, t_s=1.0)
        assert not small.last_info["full_pass"] and not big.last_info["full_pass"]
        work_small.append((small.last_info["queried"], small.last_info["support"]))
        work_big.append((big.last_info["queried"], big.last_info["support"]))
    ws, wb = np.array(work_small, float).sum(axis=0), np.array(work_big, float).sum(axis=0)
    assert np.all(np.abs(wb - ws) <= 0.05 * ws), (ws, wb)


def test_bounded_memory_and_keep_newest():
    rng = np.random.default_rng(4)
    cfg = MappingConfig(voxel_m=0.1, max_points_per_voxel=5)
    m = Map(cfg)
    for i in range(40):
        pts = rng.uniform([0, 0, -2], [1.0, 1.0, -1.8], (600, 3))
        m.add(pts, t_s=float(i))
        c = m.counts
        assert c["stored"] <= c["voxels"] * cfg.max_points_per_voxel
        assert c["voxels"] <= 10 * 10 * 3
    assert m.counts["raw"] == 40 * 600
    # keep the newest: a dense last batch replaces every older point of the voxels it fills
    last = rng.uniform([0, 0, -2], [1.0, 1.0, -1.8], (20000, 3))
    m.add(last, t_s=99.0)
    assert np.all(m.stored().t_s == 99.0)
    assert m.counts["stored"] == m.counts["voxels"] * cfg.max_points_per_voxel


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"points_m": np.array([[0.0, 0.0, np.nan]])}, "points_m"),
        ({"points_m": np.array([[0.0, np.inf, 1.0]])}, "points_m"),
        ({"points_m": np.zeros((4, 2))}, "points_m"),
        ({"points_m": np.zeros(3)}, "points_m"),
        ({"points_m": np.array([["a", "b", "c"]])}, "points_m"),
        ({"intensity": np.zeros(3, np.float32)}, "intensity"),
        ({"intensity": np.zeros(2, np.uint8)}, "intensity"),
        ({"t_s": np.array([0.0, 1.0])}, "t_s"),
        ({"t_s": math.nan}, "t_s"),
        ({"t_s": "now"}, "t_s"),
    ],
)
def test_bad_input_names_the_argument_and_changes_nothing(kwargs, name):
    rng = np.random.default_rng(5)
    m = Map()
    m.add(_plane(rng, n_side=30), t_s=0.0)
    before = _snapshot(m)
    args = {"points_m": rng.normal(size=(3, 3)), "t_s": 1.0, "intensity": np.zeros(3, np.uint8)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        m.add(args.pop("points_m"), **args)
    assert _same(before, _snapshot(m))
    m.add(rng.normal(size=(3, 3)), t_s=2.0)  # still usable
    assert m.counts["raw"] == before[0]["raw"] + 3


def test_delta_accounting_and_cloud_types(fan_ping):
    m = Map()
    seen = 0
    for i, frame in enumerate(_frames(fan_ping, seed=6, n_frames=60)):
        kept_before = m.counts["kept"]
        delta = m.add(frame, t_s=float(i), intensity=np.full(len(frame), 190, np.uint8))
        assert isinstance(delta, Cloud)
        assert m.counts["kept"] == kept_before + len(delta) - m.last_removed
        assert m.last_ms > 0.0
        seen += len(frame)
    c = m.counts
    assert c["raw"] == seen
    assert c["stored"] == c["kept"] + c["rejected_outlier"] + c["rejected_depth"]
    cloud = m.cloud()
    assert cloud.points_m.dtype == np.float32 and cloud.points_m.shape == (c["kept"], 3)
    assert cloud.t_s.dtype == np.float64 and cloud.intensity.dtype == np.uint8
    assert np.all(cloud.intensity == 190)


def test_set_config_k_alpha_and_store_rebuild(fan_ping):
    m = Map()
    for frame in _frames(fan_ping, seed=7, n_frames=80):
        m.add(frame, t_s=0.0)
    stored = m.stored().points_m
    # outlier_k: a full pass at the next step, equal to the open3d reference
    m.set_config(MappingConfig(outlier_k=10))
    m.add(np.empty((0, 3)), t_s=1.0)
    assert m.last_info["full_pass"]
    assert np.mean(filter_full(stored, k=10, alpha=1.0) == m.labels()["inlier"]) > 0.999
    # alpha: re-labels without a search
    m.set_config(MappingConfig(outlier_k=10, outlier_alpha=0.5))
    m.add(np.empty((0, 3)), t_s=2.0)
    assert np.mean(filter_full(stored, k=10, alpha=0.5) == m.labels()["inlier"]) > 0.999
    # voxel edge and cap: the store is rebuilt (newest kept), memory bound holds, raw is kept
    raw = m.counts["raw"]
    m.set_config(MappingConfig(voxel_m=0.2, max_points_per_voxel=3))
    m.add(np.empty((0, 3)), t_s=3.0)
    c = m.counts
    assert c["raw"] == raw and c["stored"] <= 3 * c["voxels"] < len(stored)
    assert m.config.voxel_m == 0.2
    with pytest.raises(ConfigError, match="mapping.voxel_m"):
        m.set_config(MappingConfig(voxel_m=-1.0))
    with pytest.raises(ValueError, match="config"):
        m.set_config({"voxel_m": 0.1})


def test_clear_and_small_maps():
    m = Map()
    m.add(np.zeros((1, 3)), t_s=0.0)
    assert m.counts["stored"] == 1 and m.counts["kept"] == 0  # no neighbour: no d_i
    m.add(np.array([[0.05, 0.0, 0.0], [0.0, 0.05, 0.0]]), t_s=0.0)
    assert m.counts["stored"] == 3
    m.clear()
    assert m.counts == {"raw": 0, "stored": 0, "kept": 0, "rejected_outlier": 0, "rejected_depth": 0, "voxels": 0}
    assert len(m.cloud()) == 0 and m.cloud().points_m.shape == (0, 3)


def test_filter_full_validates():
    with pytest.raises(ValueError, match="points_m"):
        filter_full(np.zeros((3, 2)), k=5, alpha=1.0)
    with pytest.raises(ValueError, match="k"):
        filter_full(np.zeros((3, 3)), k=0, alpha=1.0)
    assert filter_full(np.zeros((0, 3)), k=5, alpha=1.0).shape == (0,)


def test_config_is_a_copy():
    cfg = MappingConfig()
    m = Map(cfg)
    cfg.voxel_m = 1.0
    assert m.config.voxel_m == 0.1
    assert dataclasses.asdict(m.config) == dataclasses.asdict(MappingConfig())
