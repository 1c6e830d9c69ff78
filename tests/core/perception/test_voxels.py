"""The map's store (core/perception/voxels.py): ring buffers per voxel, blocks, their summaries."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.perception import voxels as voxel_module
from core.perception.voxels import MAX_BLOCK_VOXELS, VoxelStore


def _insert(store: VoxelStore, pts, t_s: float = 0.0):
    pts = np.asarray(pts, dtype=np.float64)
    return store.insert(pts, np.full(len(pts), t_s), np.zeros(len(pts), np.uint8))


def test_each_voxel_keeps_its_newest_points():
    store = VoxelStore(1.0, 3, support_radius_m=1.0)
    first = [[0.1 * i, 0.5, 0.5] for i in range(5)]  # one voxel, five points: the last three stay
    touched, written, replaced, old = _insert(store, first)
    assert len(touched) == 1 and len(np.unique(written)) == 3 and len(replaced) == 0 and len(old) == 0
    assert store.n_alive == 3 and store.n_voxels == 1 and store.seq_next == 5
    np.testing.assert_allclose(np.sort(store.cloud_of(store.alive_slots()).points_m[:, 0]), [0.2, 0.3, 0.4], rtol=1e-6)
    # two more: they replace the two oldest (x = 0.2, 0.3), whose positions come back
    _, written, replaced, old = _insert(store, [[0.8, 0.5, 0.5], [0.9, 0.5, 0.5]], t_s=1.0)
    assert np.array_equal(np.sort(replaced), np.sort(written)) and len(replaced) == 2
    np.testing.assert_allclose(np.sort(old[:, 0]), [0.2, 0.3], rtol=1e-6)
    kept = store.cloud_of(store.alive_slots())
    np.testing.assert_allclose(np.sort(kept.points_m[:, 0]), [0.4, 0.8, 0.9], rtol=1e-6)
    assert store.n_alive == 3 and sorted(store.seq[store.alive_slots()].tolist()) == [4, 5, 6]


def test_memory_is_bounded_by_voxels_times_cap_and_each_voxel_holds_its_newest():
    rng = np.random.default_rng(0)
    store = VoxelStore(0.1, 4, support_radius_m=0.3)
    batches = [rng.uniform([0, 0, 0], [4.0, 4.0, 0.3], (3000, 3)) for _ in range(10)]
    for i, batch in enumerate(batches):
        _insert(store, batch, t_s=float(i))
        assert store.n_alive <= store.n_voxels * store.cap <= store.slot_capacity
    assert store.n_voxels > 1024  # grew past the initial capacity
    # keep the newest: per voxel, the stored insertion numbers are the last `cap` of those it received
    every = np.concatenate(batches)
    keys = [tuple(k) for k in np.floor(every / 0.1).astype(np.int64)]
    want: dict = {}
    for seq, key in enumerate(keys):
        want.setdefault(key, []).append(seq)
    newest = sorted(s for seqs in want.values() for s in seqs[-store.cap :])
    assert sorted(store.seq[store.alive_slots()].tolist()) == newest
    assert store.n_voxels == len(want) and store.coordinate_limit_m == (2**20 - 2) * 0.1


def _check_blocks(store: VoxelStore, rng) -> None:
    slots = store.alive_slots()
    pts = store.points[slots].astype(np.float64)
    blocks = store.voxel_block[slots // store.cap]
    assert store.block_count[blocks].sum() > 0 and np.bincount(blocks).sum() == store.n_alive
    np.testing.assert_array_equal(
        np.bincount(blocks, minlength=len(store.block_count))[: blocks.max() + 1], store.block_count[: blocks.max() + 1]
    )
    for b in np.unique(blocks)[:20]:
        np.testing.assert_allclose(store.block_sum[b], pts[blocks == b].sum(axis=0), rtol=1e-9, atol=1e-9)
    radius = store.block * store.voxel_m
    for i in rng.choice(len(slots), 25, replace=False):
        support = set(store.support(np.array([blocks[i]]), 1).tolist())
        near = slots[np.linalg.norm(pts - pts[i], axis=1) < radius]
        assert set(near.tolist()) <= support  # everything within the block edge is in the 3^3 blocks


def test_blocks_gather_every_near_point_and_keep_their_summaries():
    rng = np.random.default_rng(1)
    store = VoxelStore(0.1, 5, support_radius_m=0.3)
    assert store.block == 3 and store.block_for_radius(100.0) == MAX_BLOCK_VOXELS and store.block_for_radius(0.01) == 1
    _insert(store, rng.uniform(-2.0, 2.0, (20000, 3)))
    _insert(store, rng.uniform(-2.0, 2.0, (20000, 3)), t_s=1.0)  # replacements move the summaries too
    _check_blocks(store, rng)
    store.reindex_blocks(2)
    assert store.block == 2
    _check_blocks(store, rng)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.sampled_from([1, 2, 3]), st.integers(1, 2))
def test_the_compiled_gather_gives_the_numpy_walks_slots_in_its_order(seed, cap, block, ring):
    # batches of clustered points (voxels linked into their blocks batch by batch, some slots
    # replaced by the cap), then neighbourhoods of random blocks gathered both ways
    rng = np.random.default_rng(seed)
    compiled = VoxelStore(0.1, cap, support_radius_m=0.1 * block)
    walk = VoxelStore(0.1, cap, support_radius_m=0.1 * block, native=False)
    assert not walk.native
    if not compiled.native:
        pytest.skip(f"no compiled gather: {voxel_module.native_error()}")
    for batch in range(6):
        centre = rng.uniform(-1.0, 1.0, 3)
        pts = centre + rng.normal(0.0, 0.15, (int(rng.integers(1, 400)), 3))
        for store in (compiled, walk):
            _insert(store, pts, t_s=float(batch))
    nb = compiled._nb
    for _ in range(5):
        ids = rng.integers(0, nb, int(rng.integers(1, 8)))
        got, want = compiled.support(ids, ring), walk.support(ids, ring)
        assert got.dtype == want.dtype == np.int64 and np.array_equal(got, want)
        assert len(want) and np.all(compiled.alive[got])
    with pytest.raises(ValueError, match="native"):
        VoxelStore(0.1, 2, support_radius_m=0.1, native="yes")  # type: ignore[arg-type]
