"""The map's store: world points in a voxel hash, a fixed number of slots per voxel (bounded memory).

- A voxel hash (edge ``voxel_m``; packed int64 key -> voxel id) where each voxel owns exactly
  ``cap`` (``max_points_per_voxel``) slots. Memory is ``voxels x cap`` slots, whatever is added.
- Cap policy: **keep the newest**. Each voxel is a ring buffer: once full, a new point replaces
  the oldest one of that voxel ("newest" = most recently added: call order, then row order;
  ``t_s`` is stored but not used to order). Why: recent echoes come from the freshest pose
  estimate, a re-scanned surface follows the current odometry instead of freezing the first pass,
  and the replacement is O(1) and deterministic (a reservoir would keep a uniform sample of the
  past, which also keeps old odometry errors forever).
- Voxels are grouped into *blocks* of ``block x block x block`` voxels (a second hash, with
  per-block linked lists of voxel ids) so that gathering a neighbourhood costs 27 block look-ups,
  not hundreds of voxel look-ups. Each block also keeps the count and the coordinate sum of its
  points (for the outlier filter's estimate of isolated points).

A slot is ``voxel id * cap + ring position``; the per-slot arrays (``points``, ``t_s``,
``intensity``, ``origins``, ``bearing``, ``seq``, ``alive``) and the per-voxel and per-block arrays
are public for the outlier filter (:mod:`core.perception.outliers`) to read; only the store writes
them. ``origins`` (the sonar's position in W that saw the point, float32) and ``bearing`` (its
beam's azimuth in S, float32, positive to the left; NaN both when unknown) are written with the
point into the same slot and leave with it, so they stay attached to it through the cap's
replacement and a rebuild (:attr:`core.types.Cloud.origins_m`): 16 bytes a slot beside the
point's 12, its time's 8 and its intensity's 1. They are
reallocated when the store grows (:attr:`VoxelStore.slot_capacity`), so read them through the store.

The neighbourhood gather (:meth:`VoxelStore.support`, a walk of the blocks' voxel lists) runs
compiled (``voxels.c``, built at first use by :mod:`core.native`), the same slots in the same
order as its numpy walk, which runs without a C compiler (:func:`native_error` says why) or with
``VoxelStore(native=False)``.
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Callable
from functools import lru_cache

import numpy as np

from core.arrays import sorted_unique
from core.native import CompiledPart, load_c_function
from core.types import Cloud

__all__ = ["MAX_BLOCK_VOXELS", "VoxelStore", "cube_offsets", "native_error", "pack_keys"]

_BITS = 21
_BIAS = 1 << (_BITS - 1)  # voxel coordinates must lie in [-_BIAS, _BIAS)
MAX_BLOCK_VOXELS = 16
"""The largest block edge [voxels]."""


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(n, 3) int64 cell coordinates -> (n,) int64 keys, 21 bits per axis."""
    u = ijk + _BIAS
    keys: np.ndarray = (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]
    return keys


@lru_cache(maxsize=16)
def cube_offsets(r: int) -> np.ndarray:
    """The (2r + 1)^3 integer offsets (n, 3) of the cube of Chebyshev radius ``r`` (read-only,
    made once per radius: every incremental map step asks for them)."""
    a = np.arange(-r, r + 1, dtype=np.int64)
    out = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    out.setflags(write=False)
    return out


class VoxelStore:
    """World points in voxels of edge ``voxel_m`` [m], ``cap`` slots each (see the module docstring).

    The blocks start ``block_for_radius(support_radius_m)`` voxels a side; :meth:`reindex_blocks`
    changes that. ``n_voxels`` voxels are occupied, ``n_alive`` slots hold a point, ``seq_next`` is
    the insertion number the next point gets. ``native`` (default) gathers neighbourhoods compiled
    (see the module docstring).
    """

    def __init__(self, voxel_m: float, cap: int, *, support_radius_m: float, native: bool = True) -> None:
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        self._walk = _native_walk() if native else None
        self._walk_out = np.empty(0, np.int64)
        self.cap = int(cap)
        self.voxel_m = float(voxel_m)
        self.block = self.block_for_radius(support_radius_m)
        self._vdict: dict[int, int] = {}
        self._bkeys = np.empty(0, np.int64)  # sorted block keys
        self._bkey_ids = np.empty(0, np.int64)  # block id of each sorted key
        self.n_voxels = 0
        self._nb = 0
        self._vcap = 0
        self._bcap = 0
        self._v_ijk = np.empty((0, 3), np.int64)
        self._v_writes = np.empty(0, np.int64)
        self.voxel_block = np.empty(0, np.int64)
        self._v_next = np.empty(0, np.int64)
        self.block_ijk = np.empty((0, 3), np.int64)
        self._b_head = np.empty(0, np.int64)
        self.block_sum = np.empty((0, 3), np.float64)  # per block: sum of its points' coordinates
        self.block_count = np.empty(0, np.int64)  # and their count (for the far estimate)
        self.points = np.empty((0, 3), np.float32)
        self.t_s = np.empty(0, np.float64)
        self.intensity = np.empty(0, np.uint8)
        self.origins = np.empty((0, 3), np.float32)
        self.bearing = np.empty(0, np.float32)
        self.seq = np.empty(0, np.int64)
        self.alive = np.empty(0, bool)
        self._grow_voxels(1024)
        self._grow_blocks(256)
        self.n_alive = 0
        self.seq_next = 0

    @property
    def native(self) -> bool:
        """The neighbourhood gather runs compiled (else its numpy walk)."""
        return self._walk is not None

    @property
    def slot_capacity(self) -> int:
        """The length of the per-slot arrays now (it grows with the store)."""
        return self._vcap * self.cap

    @property
    def n_slots(self) -> int:
        """Slots of the occupied voxels (alive or not): every slot index is below this."""
        return self.n_voxels * self.cap

    @property
    def coordinate_limit_m(self) -> float:
        """A point's coordinates must lie within +- this [m] (21-bit voxel coordinates)."""
        return (_BIAS - 2) * self.voxel_m

    def block_for_radius(self, radius_m: float) -> int:
        """The block edge [voxels] that covers ``radius_m``: ceil(radius / voxel), 1 .. :data:`MAX_BLOCK_VOXELS`."""
        return max(1, min(MAX_BLOCK_VOXELS, math.ceil(radius_m / self.voxel_m - 1e-9)))

    def _grow_voxels(self, need: int) -> None:
        """Room for ``need`` voxels (capacity doubles). New arrays come zeroed from the allocator
        (lazily, at no cost); a slot beyond the written ones is never read before it is written,
        except its alive flag, which must be False: zero."""
        if need <= self._vcap:
            return
        cap = max(need, 2 * self._vcap)
        n, K = self.n_voxels, self.cap
        s = n * K

        def grow(a: np.ndarray, shape: int | tuple[int, ...], used: int) -> np.ndarray:
            b = np.zeros(shape, dtype=a.dtype)
            b[:used] = a[:used]
            return b

        self._v_ijk = grow(self._v_ijk, (cap, 3), n)
        self._v_writes = grow(self._v_writes, cap, n)
        self.voxel_block = grow(self.voxel_block, cap, n)
        self._v_next = grow(self._v_next, cap, n)
        for name in ("points", "t_s", "intensity", "origins", "bearing", "seq", "alive"):
            old = getattr(self, name)
            setattr(self, name, grow(old, (cap * K, *old.shape[1:]), s))
        self._vcap = cap

    def _grow_blocks(self, need: int) -> None:
        if need <= self._bcap:
            return
        cap = max(need, 2 * self._bcap)
        b_ijk = np.zeros((cap, 3), np.int64)
        b_ijk[: self._nb] = self.block_ijk[: self._nb]
        head = np.full(cap, -1, np.int64)
        head[: self._nb] = self._b_head[: self._nb]
        b_sum = np.zeros((cap, 3), np.float64)
        b_sum[: self._nb] = self.block_sum[: self._nb]
        b_cnt = np.zeros(cap, np.int64)
        b_cnt[: self._nb] = self.block_count[: self._nb]
        self.block_ijk, self._b_head, self._bcap = b_ijk, head, cap
        self.block_sum, self.block_count = b_sum, b_cnt

    def insert(
        self,
        pts64: np.ndarray,
        ts: np.ndarray,
        inten: np.ndarray,
        seq: np.ndarray | None = None,
        *,
        origins_m: np.ndarray | None = None,
        bearing_rad: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Write points (``pts64`` (N, 3) float64 [m], their times and intensities) into the ring
        buffers, the newest last; ``seq`` their insertion numbers (default: the next ones);
        ``origins_m`` (N, 3) and ``bearing_rad`` (N,) where each was seen from (default: unknown,
        NaN), kept in the point's slot. Returns the ids of the touched voxels, the slots written
        (unique), the slots among them that held a point before (replaced by the cap) and the
        positions of the points they replaced."""
        K = self.cap
        n = len(pts64)
        ijk = np.floor(pts64 / self.voxel_m).astype(np.int64)
        keys = pack_keys(ijk)
        ukeys, first, inv = np.unique(keys, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        get = self._vdict.get
        vids_u = np.fromiter((get(k, -1) for k in ukeys.tolist()), np.int64, len(ukeys))
        missing = np.flatnonzero(vids_u < 0)
        if len(missing):
            vids_u[missing] = self._new_voxels(ukeys[missing], ijk[first[missing]])
        counts = np.bincount(inv, minlength=len(ukeys))
        order = np.argsort(inv, kind="stable")
        starts = np.cumsum(counts) - counts
        rank = np.empty(n, np.int64)
        rank[order] = np.arange(n) - np.repeat(starts, counts)
        excess = np.maximum(counts - K, 0)[inv]
        sel = np.flatnonzero(rank >= excess)  # older rows beyond the cap never enter the store
        vid = vids_u[inv[sel]]
        slot = vid * K + (self._v_writes[vid] + rank[sel] - excess[sel]) % K
        self._v_writes[vids_u] += np.minimum(counts, K)

        old = slot[self.alive[slot]]
        old_pts = self.points[old]
        if len(old):
            ob = self.voxel_block[old // K]
            np.add.at(self.block_sum, ob, -old_pts.astype(np.float64))
            np.add.at(self.block_count, ob, -1)
        nb = self.voxel_block[vid]
        np.add.at(self.block_sum, nb, pts64[sel].astype(np.float32).astype(np.float64))
        np.add.at(self.block_count, nb, 1)
        self.n_alive -= len(old)  # replaced by the cap: they leave the store
        self.points[slot] = pts64[sel].astype(np.float32)
        self.t_s[slot] = ts[sel]
        self.intensity[slot] = inten[sel]
        self.origins[slot] = np.nan if origins_m is None else origins_m[sel]
        self.bearing[slot] = np.nan if bearing_rad is None else bearing_rad[sel]
        if seq is None:
            self.seq[slot] = self.seq_next + sel
            self.seq_next += n
        else:
            self.seq[slot] = seq[sel]
        self.alive[slot] = True
        self.n_alive += len(slot)
        return vids_u, slot, old, old_pts

    def _new_voxels(self, keys: np.ndarray, ijk: np.ndarray) -> np.ndarray:
        m = len(keys)
        vids = np.arange(self.n_voxels, self.n_voxels + m, dtype=np.int64)
        self._grow_voxels(self.n_voxels + m)
        self._vdict.update(zip(keys.tolist(), vids.tolist(), strict=True))
        self._v_ijk[vids] = ijk
        self._v_writes[vids] = 0
        self.n_voxels += m
        self._link_voxels(vids)
        return vids

    def _link_voxels(self, vids: np.ndarray) -> None:
        """Put voxels into their blocks (creating blocks), prepending to each block's list."""
        bijk = np.floor_divide(self._v_ijk[vids], self.block)
        bkeys = pack_keys(bijk)
        ub, first, inv = np.unique(bkeys, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        bids_u = self.block_ids(ub)
        missing = np.flatnonzero(bids_u < 0)
        if len(missing):
            new = np.arange(self._nb, self._nb + len(missing), dtype=np.int64)
            self._grow_blocks(self._nb + len(missing))
            at = np.searchsorted(self._bkeys, ub[missing])
            self._bkeys = np.insert(self._bkeys, at, ub[missing])
            self._bkey_ids = np.insert(self._bkey_ids, at, new)
            self.block_ijk[new] = bijk[first[missing]]
            self._b_head[new] = -1
            self.block_sum[new] = 0.0
            self.block_count[new] = 0
            self._nb += len(missing)
            bids_u[missing] = new
        bid = bids_u[inv]
        self.voxel_block[vids] = bid
        order = np.argsort(bid, kind="stable")
        v_sorted, b_sorted = vids[order], bid[order]
        nxt = np.empty(len(v_sorted), np.int64)
        same = b_sorted[1:] == b_sorted[:-1]
        nxt[:-1] = np.where(same, v_sorted[1:], -1)
        nxt[-1] = -1
        last = np.ones(len(v_sorted), bool)
        last[:-1] = ~same
        nxt[last] = self._b_head[b_sorted[last]]
        self._v_next[v_sorted] = nxt
        firsts = np.ones(len(v_sorted), bool)
        firsts[1:] = ~same
        self._b_head[b_sorted[firsts]] = v_sorted[firsts]

    def reindex_blocks(self, block: int) -> None:
        """Regroup every voxel into blocks of ``block`` voxels a side (block summaries recomputed)."""
        self.block = int(block)
        self._bkeys = np.empty(0, np.int64)
        self._bkey_ids = np.empty(0, np.int64)
        self._nb = 0
        self._b_head[:] = -1
        self.block_sum[:] = 0.0
        self.block_count[:] = 0
        if self.n_voxels:
            self._link_voxels(np.arange(self.n_voxels, dtype=np.int64))
            slots = self.alive_slots()
            b = self.voxel_block[slots // self.cap]
            np.add.at(self.block_sum, b, self.points[slots].astype(np.float64))
            np.add.at(self.block_count, b, 1)

    def block_ids(self, keys: np.ndarray) -> np.ndarray:
        """Block id of each key, -1 where there is no such block (sorted-array hash)."""
        if not len(self._bkeys):
            return np.full(len(keys), -1, np.int64)
        pos = np.minimum(np.searchsorted(self._bkeys, keys), len(self._bkeys) - 1)
        return np.where(self._bkeys[pos] == keys, self._bkey_ids[pos], -1)

    def alive_slots(self) -> np.ndarray:
        """The slots holding a point, ascending (store order)."""
        return np.flatnonzero(self.alive[: self.n_voxels * self.cap])

    def slots_of_voxels(self, vids: np.ndarray) -> np.ndarray:
        """The slots holding a point in the voxels ``vids``."""
        s = (vids[:, None] * self.cap + np.arange(self.cap)).reshape(-1)
        return s[self.alive[s]]

    def support(self, block_ids: np.ndarray, ring: int) -> np.ndarray:
        """Alive slots of every block within ``ring`` blocks (Chebyshev) of ``block_ids``."""
        ijk = self.block_ijk[sorted_unique(block_ids)]
        keys = sorted_unique(pack_keys((ijk[:, None, :] + cube_offsets(ring)[None, :, :]).reshape(-1, 3)))
        bids = self.block_ids(keys)
        cur = self._b_head[bids[bids >= 0]]
        cur = cur[cur >= 0]
        if self._walk is not None:
            if len(self._walk_out) < self.n_alive:
                self._walk_out = np.empty(self.slot_capacity, np.int64)
            heads = np.ascontiguousarray(cur, dtype=np.int64)
            n = self._walk(
                heads.ctypes.data, len(heads), self._v_next.ctypes.data, self.alive.ctypes.data, self.cap,
                self._walk_out.ctypes.data,
            )  # fmt: skip
            return self._walk_out[:n].copy()
        parts = []
        while len(cur):
            parts.append(cur)
            cur = self._v_next[cur]
            cur = cur[cur >= 0]
        vids = np.concatenate(parts) if parts else np.empty(0, np.int64)
        return self.slots_of_voxels(vids)

    def cloud_of(self, idx: np.ndarray) -> Cloud:
        """The points of slots ``idx`` as a :class:`Cloud`, with where each was seen from."""
        return Cloud(
            points_m=self.points[idx],
            t_s=self.t_s[idx],
            intensity=self.intensity[idx],
            origins_m=self.origins[idx],
            bearing_rad=self.bearing[idx],
        )


# ------------------------------------------------------------------ the compiled gather (voxels.c)

_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[Callable[..., int]] = CompiledPart(
    lambda: _load_native(),
    fallback="map: the neighbourhood gather runs its numpy walk (slower)",
    logger=_log,
)


def native_error() -> str | None:
    """Why the compiled neighbourhood gather is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error


def _native_walk() -> Callable[..., int] | None:
    """``ts_support`` of ``voxels.c`` (built at first use, cached per user by :mod:`core.native`), or
    None when it cannot be built: then the numpy walk runs, a warning is logged once, and
    :func:`native_error` says why."""
    return _NATIVE.get()


def _load_native() -> Callable[..., int]:
    fn: Callable[..., int] = load_c_function(
        package="core.perception",
        source="voxels.c",
        library="tiltscan_voxels",
        symbol="ts_support",
        restype=ctypes.c_longlong,
        argtypes=[
            ctypes.c_void_p,
            ctypes.c_longlong,
            ctypes.c_void_p,
            ctypes.c_void_p,
            ctypes.c_longlong,
            ctypes.c_void_p,
        ],
    )
    return fn
