"""The map (core/perception/mapping.py): bounded memory, deltas, live tuning, bad input, clear."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import ConfigError, MappingConfig
from core.perception.mapping import Map
from core.perception.outliers import filter_full
from core.types import Cloud


def _snapshot(m: Map):
    s = m.stored()
    return m.counts, s.points_m.copy(), s.t_s.copy(), s.intensity.copy(), m.cloud().points_m.copy()


def _same(a, b) -> bool:
    return a[0] == b[0] and all(np.array_equal(x, y) for x, y in zip(a[1:], b[1:], strict=True))


def test_bounded_memory_and_keep_newest():
    rng = np.random.default_rng(4)
    cfg = MappingConfig(voxel_m=0.1, max_points_per_voxel=5)
    m = Map(cfg)
    for i in range(40):
        pts = rng.uniform([0, 0, -2], [1.0, 1.0, -1.8], (600, 3))
        m.add(pts, t_s=float(i))
        c = m.counts
        assert c["stored"] <= c["voxels"] * cfg.max_points_per_voxel
        kept = m.kept_points_m()  # the filtered cloud's points without its other fields
        assert kept.dtype == np.float32 and np.array_equal(kept, m.cloud().points_m)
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
def test_bad_input_names_the_argument_and_changes_nothing(kwargs, name, plane_points):
    rng = np.random.default_rng(5)
    m = Map()
    m.add(plane_points(rng, n_side=30), t_s=0.0)
    before = _snapshot(m)
    args = {"points_m": rng.normal(size=(3, 3)), "t_s": 1.0, "intensity": np.zeros(3, np.uint8)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        m.add(args.pop("points_m"), **args)
    assert _same(before, _snapshot(m))
    m.add(rng.normal(size=(3, 3)), t_s=2.0)  # still usable
    assert m.counts["raw"] == before[0]["raw"] + 3


def test_delta_accounting_and_cloud_types(sweep_frames):
    m = Map()
    seen = 0
    for i, frame in enumerate(sweep_frames(seed=6, n_frames=60)):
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


def test_set_config_k_alpha_and_store_rebuild(sweep_frames):
    m = Map()
    for frame in sweep_frames(seed=7, n_frames=80):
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
    with pytest.raises(ConfigError, match=r"mapping.voxel_m"):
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


def test_config_is_a_copy():
    cfg = MappingConfig()
    m = Map(cfg)
    cfg.voxel_m = 1.0
    assert m.config.voxel_m == 0.1
    assert dataclasses.asdict(m.config) == dataclasses.asdict(MappingConfig())


def _seen_from(n: int, first: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times ``first`` .. ``first + n - 1`` (one per point: its key) and an origin and a bearing
    made from each time, so that a point's origin and bearing say whose they are."""
    key = np.arange(first, first + n, dtype=np.float64)
    origins = np.column_stack([key, -key, 0.5 * key]).astype(np.float32)
    bearing = np.float32(1e-4) * key.astype(np.float32) - np.float32(0.6)
    return key, origins, bearing


def _assert_attached(cloud: Cloud, points_by_key: np.ndarray) -> None:
    key = cloud.t_s.astype(np.int64)
    _, origins, bearing = _seen_from(int(key.max()) + 1, 0)
    assert np.array_equal(cloud.points_m, points_by_key[key].astype(np.float32))
    assert np.array_equal(cloud.origins_m, origins[key]) and np.array_equal(cloud.bearing_rad, bearing[key])


def test_origins_and_bearings_stay_with_their_points_through_the_cap_rebuild_and_clear(sweep_frames):
    m = Map(MappingConfig(voxel_m=0.3, max_points_per_voxel=2))
    frames = sweep_frames(seed=8, n_frames=60)
    everything, n = [], 0
    for frame in frames:
        key, origins, bearing = _seen_from(len(frame), n)
        delta = m.add(frame, t_s=key, origins_m=origins, bearing_rad=bearing)
        everything.append(frame)
        n += len(frame)
        if len(delta):
            _assert_attached(delta, np.concatenate(everything))
    points_by_key = np.concatenate(everything)
    assert m.counts["raw"] > 2 * m.counts["stored"]  # the cap replaced many
    _assert_attached(m.stored(), points_by_key)
    _assert_attached(m.cloud(), points_by_key)
    stored_before = m.counts["stored"]
    m.set_config(MappingConfig(voxel_m=0.5, max_points_per_voxel=1))  # rebuild: newest per voxel
    m.add(np.empty((0, 3)), t_s=0.0)
    assert m.counts["stored"] < stored_before and m.last_info["full_pass"]
    _assert_attached(m.stored(), points_by_key)
    _assert_attached(m.cloud(), points_by_key)
    # points added without them are unknown beside the known ones
    m.add(np.array([[40.0, 40.0, -2.0]]), t_s=1e6)
    stored = m.stored()
    assert stored.origins_known.sum() == len(stored) - 1 and stored.known_origins_m() is None
    m.clear()
    assert len(m.stored()) == 0 and m.stored().origins_m.shape == (0, 3)
    m.add(frames[0], t_s=0.0)
    assert not m.stored().origins_known.any()  # nothing of the cleared points comes back


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"origins_m": np.zeros((3, 2)), "bearing_rad": np.zeros(3)}, r"origins_m: expected shape \(3, 3\)"),
        ({"origins_m": np.zeros((3, 3)), "bearing_rad": np.zeros(4)}, r"bearing_rad: expected shape \(3,\)"),
        ({"origins_m": [[0, 0, 0], [0, np.nan, 0], [0, 0, 0]], "bearing_rad": np.zeros(3)}, r"origins_m: row 1"),
        ({"origins_m": np.zeros((3, 3)), "bearing_rad": [0.0, np.inf, 0.0]}, r"bearing_rad: row 1"),
        ({"origins_m": np.zeros((3, 3)), "bearing_rad": [0.0, 0.0, np.nan]}, r"bearing_rad: row 2 is NaN"),
        ({"origins_m": np.zeros((3, 3))}, r"bearing_rad: needed with origins_m"),
        ({"bearing_rad": np.zeros(3)}, r"origins_m: needed with bearing_rad"),
    ],
)
def test_bad_origins_or_bearings_name_the_argument_and_change_nothing(kwargs, match, plane_points):
    rng = np.random.default_rng(9)
    m = Map()
    m.add(plane_points(rng, n_side=30), t_s=0.0)
    before = _snapshot(m)
    with pytest.raises(ValueError, match=match):
        m.add(rng.normal(size=(3, 3)), t_s=1.0, **kwargs)
    assert _same(before, _snapshot(m))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 40), st.sampled_from([np.float32, np.float64]), st.booleans(), st.integers(0, 2**31 - 1))
def test_known_views_are_taken_as_the_cloud_check_takes_them(n, dtype, broadcast, seed):
    # the quick path for views that are all known gives what the Cloud check gives
    rng = np.random.default_rng(seed)
    origin = rng.normal(scale=50.0, size=3)
    origins = np.broadcast_to(origin, (n, 3)) if broadcast else rng.normal(scale=50.0, size=(n, 3))
    origins, bearing = origins.astype(dtype), rng.uniform(-1.0, 1.0, n).astype(dtype)
    m = Map(MappingConfig())
    got = m._validate_views(n, origins, bearing)
    want = Cloud(
        np.zeros((n, 3), np.float32), np.zeros(n), np.zeros(n, np.uint8), origins_m=origins, bearing_rad=bearing
    )
    assert got[0].dtype == got[1].dtype == np.float32
    assert got[0].tobytes() == want.origins_m.tobytes() and got[1].tobytes() == want.bearing_rad.tobytes()
