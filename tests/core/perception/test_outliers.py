"""The outlier filter (core/perception/outliers.py): eq. 10-12, incremental = full (open3d)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import MappingConfig
from core.perception import outliers as outlier_module
from core.perception.mapping import Map
from core.perception.outliers import filter_full


def test_outlier_filter_removes_injected_outliers_and_keeps_a_dense_plane(plane_points):
    rng = np.random.default_rng(1)
    plane = plane_points(rng)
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


def test_depth_filter_eq12_and_live_toggle(plane_points):
    rng = np.random.default_rng(2)
    shallow = plane_points(rng, n_side=40, z=-5.0)
    deep = plane_points(rng, n_side=40, z=-9.9)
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


def test_incremental_filter_matches_the_full_filter(sweep_frames):
    cfg = MappingConfig()
    m = Map(cfg)
    incremental_steps = 0
    for frame in sweep_frames():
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


def test_step_cost_does_not_depend_on_the_map_size(sweep_frames):
    """The work of an incremental step (points searched, support gathered) is local: a map that
    also holds a far-away copy of the same data does the same work for the same frame."""
    frames = sweep_frames(seed=3, n_frames=120)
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


def test_filter_full_validates():
    with pytest.raises(ValueError, match="points_m"):
        filter_full(np.zeros((3, 2)), k=5, alpha=1.0)
    with pytest.raises(ValueError, match="k"):
        filter_full(np.zeros((3, 3)), k=0, alpha=1.0)
    assert filter_full(np.zeros((0, 3)), k=5, alpha=1.0).shape == (0,)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 300),
    st.integers(1, 40),
    st.integers(1, 25),
    st.integers(0, 2**31 - 1),
)
def test_small_search_is_the_exact_knn(n_points, n_queries, knn, seed):
    # the few-pairs regime of the k-NN index (a float64 KD-tree, no open3d tree built) against
    # the definition: the knn smallest Euclidean distances, sorted, and their points
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n_points, 3)).astype(np.float32)
    queries = np.concatenate([pts[: n_queries // 2], rng.normal(size=(n_queries - n_queries // 2, 3))])
    index = outlier_module._Index(pts)
    assert len(queries) * len(pts) <= outlier_module._BRUTE_PAIRS
    idx, dist = index.query(queries, knn)
    assert index._nns is None
    m = min(knn, n_points)
    assert idx.shape == dist.shape == (len(queries), m) and idx.dtype == np.int64 and dist.dtype == np.float64
    full = np.linalg.norm(queries.astype(np.float32).astype(np.float64)[:, None] - pts.astype(np.float64)[None], axis=2)
    want = np.sort(full, axis=1)[:, :m]
    np.testing.assert_allclose(dist, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.take_along_axis(full, idx, axis=1), want, rtol=1e-12, atol=1e-12)
    assert all(len(set(row)) == m for row in idx.tolist())


def _reference_query(pts, queries, knn, *, float32):
    index = outlier_module._Index(pts, native=False)
    index._float32 = float32
    return index._reference(np.ascontiguousarray(queries, dtype=np.float32), min(knn, len(pts)))


@settings(max_examples=80, deadline=None)
@given(
    st.integers(1, 400),
    st.integers(1, 60),
    st.integers(1, 25),
    st.sampled_from([0.01, 0.05, 0.2, 1.0, 50.0]),
    st.booleans(),
    st.integers(0, 2**31 - 1),
)
def test_compiled_search_gives_the_trees_distances_bit_for_bit(n_points, n_queries, knn, cell_m, float32, seed):
    # the compiled grid search against scipy's float64 tree and open3d's float32 one: the same
    # sorted distances to the last bit, and the same neighbours wherever the k-th is not tied;
    # with indices=True the tied rows are the tree's own (points repeated, on a lattice: ties)
    if outlier_module.prepare_native() is not None:
        pytest.skip(f"no compiled search: {outlier_module.native_error()}")
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n_points, 3)).astype(np.float32)
    repeat = rng.integers(0, n_points, n_points // 3)
    pts[rng.integers(0, n_points, len(repeat))] = pts[repeat]
    if seed % 3 == 0:  # a lattice: many equal distances
        pts = (np.round(pts * 2.0) / 2.0).astype(np.float32)
    queries = np.concatenate(
        [pts[rng.integers(0, n_points, (n_queries + 1) // 2)], rng.normal(scale=3.0, size=(n_queries // 2, 3))]
    ).astype(np.float32)
    search = outlier_module._native_knn()
    m = min(knn, n_points)
    idx, dist, tie = search(pts, queries, m, 1 if float32 else 0, cell_m)
    r_idx, r_dist = _reference_query(pts, queries, knn, float32=float32)
    assert dist.tobytes() == r_dist.tobytes()
    for row, (a, b) in enumerate(zip(idx.tolist(), r_idx.tolist(), strict=True)):
        assert len(set(a)) == m
        assert set(a) == set(b) or tie[row], row
    index = outlier_module._Index(pts, cell_m=cell_m)
    index._float32 = float32
    got_idx, got_dist = index.query(queries, knn, indices=True)
    assert got_dist.tobytes() == r_dist.tobytes()
    assert [set(a) for a in got_idx.tolist()] == [set(b) for b in r_idx.tolist()]


def test_the_compiled_search_takes_the_trees_metric_as_they_would():
    # float64 while queries x points stay within _BRUTE_PAIRS, float32 from the first larger
    # query on (then every later query too): the choice the trees made
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(2000, 3)).astype(np.float32)
    small, large = pts[:10], pts[:400]
    for native in (True, False):
        index = outlier_module._Index(pts, native=native)
        assert index.query(small, 21)[1].tobytes() == _reference_query(pts, small, 21, float32=False)[1].tobytes()
        assert not index._float32
        assert index.query(large, 21)[1].tobytes() == _reference_query(pts, large, 21, float32=True)[1].tobytes()
        assert index.query(small, 21)[1].tobytes() == _reference_query(pts, small, 21, float32=True)[1].tobytes()
        assert index._float32


def test_a_compiled_search_that_rounds_otherwise_is_refused():
    if outlier_module.prepare_native() is not None:
        pytest.skip(f"no compiled search: {outlier_module.native_error()}")
    search = outlier_module._native_knn()

    def off_by_one_ulp(points, queries, knn, metric, cell_m):
        idx, dist, tie = search(points, queries, knn, metric, cell_m)
        dist[3, 5] = np.nextafter(dist[3, 5], np.inf)
        return idx, dist, tie

    outlier_module._check_native(search)
    with pytest.raises(outlier_module.CodegenError, match="disagrees"):
        outlier_module._check_native(off_by_one_ulp)


def _untimed(info):
    return {k: v for k, v in info.items() if not k.endswith("_ms")}


def test_the_compiled_map_is_the_trees_map_bit_for_bit(sweep_frames):
    # every delta, removal count, label and cached d_i of a survey with full passes, incremental
    # steps and sparse-point fallbacks, compiled against the trees
    compiled, trees = Map(MappingConfig()), Map(MappingConfig(), native=False)
    assert trees.native is False
    if outlier_module.prepare_native() is None:
        assert compiled.native is True
    kinds = set()
    for i, frame in enumerate(sweep_frames(n_frames=120)):
        a = compiled.add(frame, t_s=0.1 * i)
        b = trees.add(frame, t_s=0.1 * i)
        assert a.points_m.tobytes() == b.points_m.tobytes() and a.t_s.tobytes() == b.t_s.tobytes()
        assert compiled.last_removed == trees.last_removed and compiled.counts == trees.counts
        info = compiled.last_info
        assert _untimed(info) == _untimed(trees.last_info)
        kinds.add("full" if info["full_pass"] else "incremental")
        if info.get("fallback"):
            kinds.add("fallback")
    assert kinds == {"full", "incremental", "fallback"}
    la, lb = compiled.labels(), trees.labels()
    assert all(la[k].tobytes() == lb[k].tobytes() for k in la)
    with pytest.raises(ValueError, match="native"):
        Map(MappingConfig(), native=1)  # type: ignore[arg-type]


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 5000), st.data())
def test_the_relabel_window_is_the_round_robin_slots_sorted(total, data):
    start = data.draw(st.integers(0, total - 1))
    count = data.draw(st.integers(0, total))
    ranges = outlier_module._window_ranges(start, count, total)
    got = np.concatenate([np.arange(a, b) for a, b in ranges])
    want = np.unique((start + np.arange(count)) % total)
    assert got.dtype == want.dtype and np.array_equal(got, want)


@pytest.mark.parametrize("depth_filter", [False, True])
def test_the_sweeps_relabel_on_slices_is_the_relabel_of_its_alive_slots(sweep_frames, depth_filter):
    # a map part-way through a survey, relabelled at another threshold over windows that cover
    # empty slots too: the slice path changes what the slot path changes, and nothing else
    m = Map(MappingConfig(depth_filter=depth_filter, depth_min_z_m=-7.9))
    for i, frame in enumerate(sweep_frames(n_frames=60)):
        m.add(frame, t_s=0.1 * i)
    filt, total = m._filter, m._store.n_slots
    assert not m._store.alive[:total].all()  # some slots hold no point
    thr = 0.8 * filt.threshold()[0]
    saved = (filt.inlier.copy(), filt.kept.copy(), filt.n_inlier, filt.n_kept)

    def state():
        return filt.inlier.copy(), filt.kept.copy(), filt.n_inlier, filt.n_kept

    def restore():
        filt.inlier[:], filt.kept[:] = saved[0], saved[1]
        filt.n_inlier, filt.n_kept = saved[2], saved[3]

    moved = 0
    for a, b in [(0, total), (total // 3, total // 3 + 700), (total - 5, total)]:
        d1, d2 = [], []
        filt._relabel(np.flatnonzero(m._store.alive[a:b]) + a, thr, d1)
        by_slots = state()
        restore()
        filt._relabel_range(a, b, thr, d2)
        by_range = state()
        restore()
        assert np.array_equal(by_slots[0], by_range[0]) and np.array_equal(by_slots[1], by_range[1])
        assert by_slots[2:] == by_range[2:]
        assert np.array_equal(
            np.concatenate([*d1, np.empty(0, np.int64)]), np.concatenate([*d2, np.empty(0, np.int64)])
        )
        moved += int(np.count_nonzero(by_slots[1] != saved[1]))
    assert moved > 0  # the threshold moved labels


def test_a_query_far_from_the_points_walks_only_the_grids_cells():
    # a query 2 km from a 1 m cluster on a 1 cm grid: thousands of rings lie between them, and
    # only the grid's own cells are visited (else this test would not finish); the trees' answer
    if outlier_module.prepare_native() is not None:
        pytest.skip(f"no compiled search: {outlier_module.native_error()}")
    rng = np.random.default_rng(8)
    pts = rng.uniform(0.0, 1.0, (300, 3)).astype(np.float32)
    queries = np.array([[2000.0, -1500.0, 3.0], [-0.5, 0.5, 0.5], [0.5, 0.5, 900.0]], np.float32)
    for float32 in (False, True):
        idx, dist, tie = outlier_module._native_knn()(pts, queries, 21, int(float32), 0.01)
        r_idx, r_dist = _reference_query(pts, queries, 21, float32=float32)
        assert dist.tobytes() == r_dist.tobytes() and not tie.any()
        assert [set(a) for a in idx.tolist()] == [set(b) for b in r_idx.tolist()]
