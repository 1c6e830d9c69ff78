"""The map: frontier points accumulated in the world frame W with bounded memory, and the
statistical outlier filter (eq. 10-11) and the depth filter (eq. 12) of Zhi et al. 2025, sec. 3.1.

Definitions (the paper is terse; these are our choices, tested in tests/core/perception):

- eq. 10: ``d_i`` is the mean Euclidean distance from point i to its ``k = outlier_k`` nearest
  *other* stored points (the point itself is not its own neighbour). While the map holds fewer than
  ``k + 1`` points, all the others are used.
- eq. 11: ``mu`` and ``sigma`` are the mean and the sample standard deviation (n - 1) of ``d_i``
  over every stored point; a point is an *inlier* iff ``d_i < mu + alpha * sigma``.
- eq. 12: applied after eq. 11 (the statistics include points below the threshold): a point is
  *kept* iff it is an inlier and, when ``depth_filter``, ``z >= depth_min_z_m``.
- The reference :func:`filter_full` is open3d's ``remove_statistical_outlier`` called with
  ``nb_neighbors = k + 1``: open3d counts the query point among its own neighbours (at distance 0),
  so its mean is ours times ``k / (k + 1)``; the test ``d < mu + alpha sigma`` is invariant under a
  common scale, so the labels are the same. (One difference we keep on purpose: open3d rejects a
  point whose ``k`` neighbours all coincide with it, ``d_i = 0``; we keep it, a heavily repeated
  echo is the opposite of an outlier. It cannot happen while ``max_points_per_voxel <= k``.)

The store (bounded memory):

- A voxel hash (edge ``voxel_m``; packed int64 key -> voxel id) where each voxel owns exactly
  ``max_points_per_voxel`` slots. Memory is ``voxels x cap`` slots, whatever is added.
- Cap policy: **keep the newest**. Each voxel is a ring buffer: once full, a new point replaces
  the oldest one of that voxel ("newest" = most recently added: call order, then row order;
  ``t_s`` is stored but not used to order). Why: recent echoes come from the freshest pose
  estimate, a re-scanned surface follows the current odometry instead of freezing the first pass,
  and the replacement is O(1) and deterministic (a reservoir would keep a uniform sample of the
  past, which also keeps old odometry errors forever).
- Voxels are grouped into *blocks* of ``s x s x s`` voxels (a second hash, with per-block linked
  lists of voxel ids) so that gathering a neighbourhood costs 27 block look-ups, not hundreds of
  voxel look-ups.

The incremental filter (cost per step independent of the map's size):

- Which points get ``d_i`` recomputed in a step (open3d ``core.nns`` k-NN search): the new points;
  every point whose neighbourhood changed *enough*: a point ``p`` is affected by an added or
  replaced point at distance ``delta < rk_p`` (its cached k-th neighbour distance), which moves
  ``d_p`` by about ``(rk_p - delta) / k`` (exactly that for one insertion); these estimates are
  accumulated per point (reverse k-NN of the changes, from the same search structure) and the
  point is recomputed once they exceed ``stale_sigma * max(sigma, |d_p - mu|)`` (until then the
  signed estimate is applied to its ``d_p``: insertions lower it, removals raise it); and a
  round-robin *refresh window* of voxels (``refresh_points`` per step) that re-syncs whatever the
  estimate missed. This is "the touched voxels and their neighbours", narrowed to the points whose k
  nearest neighbours actually changed.
- The neighbours are searched among the *support*: every point of the 3 x 3 x 3 blocks around
  the blocks of the touched and refreshed voxels. Any point closer to a query point than
  ``s * voxel_m`` is in the support (for points of the centre blocks; for the others, the exact
  distance to the support's edge is computed), so the k-NN distances are exact when the k-th one is
  within that radius. Points where it is not (sparse ones, mostly outliers) are searched again
  in the 5^3-block neighbourhood (by brute force when they are few); where even that is not
  enough, the neighbours beyond it are taken from per-block summaries (count and centroid of
  every block out to 4 blocks away). Outliers dominate ``sigma``, so their ``d_i`` is estimated
  that carefully rather than guessed. The block edge ``s`` adapts to the map's density at each
  full pass (the 90th percentile of the k-th neighbour distances).
- ``mu`` and ``sigma`` are the *current* global statistics of the cached ``d_i``: running sums
  ``n, sum d, sum d^2`` updated exactly whenever a point's ``d_i`` changes or a point leaves, and
  recomputed from scratch at every full pass. The threshold therefore moves a little every step;
  a point's label is computed when its ``d_i`` is, and a relabel sweep (``relabel_slots`` slots per
  step, round robin over the whole store; a vectorised comparison, no search) keeps the labels of
  untouched points following the moving threshold.
- A full pass (k-NN of every stored point) runs when the map is small, when a batch is large
  compared with the map (then it is also the cheaper path), after a change of ``outlier_k``, and
  after a change of ``voxel_m`` or ``max_points_per_voxel`` (the store is rebuilt first, keeping
  the newest points).

Deltas: :meth:`Map.add` returns the points that *entered* the kept set in that step (new points
that passed both filters, and older points re-labelled kept); :attr:`Map.last_removed` counts the
points that *left* it (replaced by the cap, or re-labelled rejected). A UI drawing chunks can add
each delta and redraw from :meth:`Map.cloud` when ``last_removed`` has accumulated.

Bad input: a call with a non-finite point, a wrong shape or a wrong dtype raises ``ValueError``
naming the argument, before anything changes: nothing already mapped is lost.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c

from core.config import Config, MappingConfig
from core.types import Cloud

__all__ = ["Map", "filter_full"]

_BITS = 21
_BIAS = 1 << (_BITS - 1)  # voxel coordinates must lie in [-_BIAS, _BIAS)
_FULL_FRACTION = 0.25  # a step querying more than this fraction of the map runs a full pass
_MAX_BLOCK_VOXELS = 16
_FAR_RING = 4  # sparse points: exact k-NN within 2 blocks, block summaries out to this ring
_BLOCK_QUANTILE, _BLOCK_FACTOR = 0.9, 1.0  # exact support radius = factor x this quantile of the k-th distances
_BRUTE_PAIRS = 400_000  # up to this many query x point distances, brute force beats building a tree
_REVERSE_FACTOR = 1  # the reverse k-NN of a change is looked for among its k + 1 nearest points


def _pack(ijk: np.ndarray) -> np.ndarray:
    """(n, 3) int64 cell coordinates -> (n,) int64 keys, 21 bits per axis."""
    u = ijk + _BIAS
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def _ring(r: int) -> np.ndarray:
    a = np.arange(-r, r + 1, dtype=np.int64)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)


class _Index:
    """k-NN search over a fixed set of points: open3d's ``core.nns`` KD-tree, built on the first
    query. A handful of queries (the rare sparse-point fallback) is answered by brute force in numpy
    instead, where building a tree would cost more than the search."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self._nns = None

    def query(self, queries: np.ndarray, knn: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices (m, knn') into the points and sorted distances [m] (float64), knn' = min(knn, n)."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        knn = int(min(knn, len(self.points)))
        if self._nns is None and len(queries) * len(self.points) <= _BRUTE_PAIRS:
            p = self.points.astype(np.float64)
            pp = (p * p).sum(axis=1)
            idx_parts, dist_parts = [], []
            for start in range(0, len(queries), 16):  # bounded memory: 16 queries x n points
                qq = queries[start:start + 16].astype(np.float64)
                d2 = np.maximum((qq * qq).sum(axis=1)[:, None] + pp[None, :] - 2.0 * (qq @ p.T), 0.0)
                if knn < d2.shape[1]:
                    part = np.argpartition(d2, knn - 1, axis=1)[:, :knn]
                else:
                    part = np.tile(np.arange(d2.shape[1]), (len(d2), 1))
                dp = np.take_along_axis(d2, part, axis=1)
                order = np.argsort(dp, axis=1)
                idx_parts.append(np.take_along_axis(part, order, axis=1))
                dist_parts.append(np.sqrt(np.take_along_axis(dp, order, axis=1)))
            return np.concatenate(idx_parts), np.concatenate(dist_parts)
        if self._nns is None:
            self._nns = o3c.nns.NearestNeighborSearch(o3c.Tensor.from_numpy(self.points))
            self._nns.knn_index()
        idx, d2 = self._nns.knn_search(o3c.Tensor.from_numpy(queries), knn)
        return idx.numpy().astype(np.int64), np.sqrt(d2.numpy().astype(np.float64))


def _knn_distances(support: np.ndarray, queries: np.ndarray, knn: int) -> np.ndarray:
    """Sorted distances (m, knn) from each query to its ``knn`` nearest support points."""
    return _Index(support).query(queries, knn)[1]


def _check_mapping_config(config) -> MappingConfig:
    if not isinstance(config, MappingConfig):
        raise ValueError(f"config: expected MappingConfig, got {type(config).__name__}")
    checked = Config(mapping=dataclasses.replace(config)).validate()  # ConfigError names mapping.<field>
    return checked.mapping


def filter_full(points_m, *, k: int, alpha: float, depth_min_z_m: float | None = None) -> np.ndarray:
    """Reference (non-incremental) filter with open3d: the kept mask (N,) bool of eq. 11, and of
    eq. 12 too when ``depth_min_z_m`` is given.

    ``points_m`` (N, 3) world points [m]; ``k`` neighbours of eq. 10; ``alpha`` of eq. 11. Uses
    ``PointCloud.remove_statistical_outlier(nb_neighbors=k + 1, std_ratio=alpha)``: see the module
    docstring for why ``k + 1``.
    """
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_m: expected shape (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points_m: contains non-finite values")
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"k: must be an integer >= 1, got {k!r}")
    if not math.isfinite(float(alpha)) or alpha < 0:
        raise ValueError(f"alpha: must be finite and >= 0, got {alpha!r}")
    mask = np.zeros(len(pts), dtype=bool)
    if len(pts) == 0:
        return mask
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, idx = pc.remove_statistical_outlier(nb_neighbors=int(k) + 1, std_ratio=float(alpha))
    mask[np.asarray(idx, dtype=np.int64)] = True
    if depth_min_z_m is not None:
        mask &= pts[:, 2] >= float(depth_min_z_m)
    return mask


class Map:
    """The accumulated, filtered cloud (see the module docstring for every choice).

    ``config`` the :class:`MappingConfig` (default: the paper's). Keyword options (ours):
    ``refresh_points`` points re-searched per step by the round-robin refresh window;
    ``relabel_slots`` store slots re-labelled per step by the relabel sweep;
    ``stale_sigma`` how far (in units of ``max(sigma, |d_i - mu|)``) a point's estimated drift of
    ``d_i`` may go before it is recomputed; ``support_radius_m`` the initial exact k-NN radius [m]
    (adapted at each full pass).
    """

    def __init__(self, config: MappingConfig | None = None, *, refresh_points: int = 256,
                 relabel_slots: int = 8192, stale_sigma: float = 0.25, support_radius_m: float = 0.3) -> None:
        self._config = _check_mapping_config(MappingConfig() if config is None else config)
        for name, value in (("refresh_points", refresh_points), ("relabel_slots", relabel_slots)):
            if isinstance(value, bool) or int(value) != value or value < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {value!r}")
        if not math.isfinite(float(stale_sigma)) or stale_sigma < 0:
            raise ValueError(f"stale_sigma: must be finite and >= 0, got {stale_sigma!r}")
        self._stale_sigma = float(stale_sigma)
        if not math.isfinite(float(support_radius_m)) or support_radius_m <= 0:
            raise ValueError(f"support_radius_m: must be finite and > 0, got {support_radius_m!r}")
        self._refresh_points = int(refresh_points)
        self._relabel_slots = int(relabel_slots)
        self._support_radius_m = float(support_radius_m)
        self._pending: MappingConfig | None = None
        self._last_ms = 0.0
        self._last_removed = 0
        self._last_info: dict = {}
        self._reset()

    # ------------------------------------------------------------------ public API

    @property
    def config(self) -> MappingConfig:
        """The configuration in force (a copy); a pending :meth:`set_config` applies at the next step."""
        return dataclasses.replace(self._config)

    @property
    def last_ms(self) -> float:
        """Wall time of the last :meth:`add` (store update plus filtering) [ms]."""
        return self._last_ms

    @property
    def last_removed(self) -> int:
        """Points that left the kept set during the last :meth:`add` (cap replacement or re-labelled)."""
        return self._last_removed

    @property
    def last_info(self) -> dict:
        """Diagnostics of the last step: ``full_pass``; ``queried`` points whose ``d_i`` was
        searched, ``stale`` of them for drift, ``support`` points searched among, ``fallback``
        sparse points searched wider, ``far`` of them estimated from block summaries;
        ``gather_ms``, ``search_ms``, ``fallback_ms`` (incremental steps); ``mu_m``, ``sigma_m``,
        ``threshold_m`` of eq. 11."""
        return dict(self._last_info)

    @property
    def counts(self) -> dict:
        """``raw`` points ever accepted by :meth:`add` since the last :meth:`clear`; ``stored`` in the
        store now; ``kept`` passing eq. 11 and 12; ``rejected_outlier`` failing eq. 11;
        ``rejected_depth`` passing eq. 11 but failing eq. 12; ``voxels`` occupied voxels."""
        return {
            "raw": self._raw,
            "stored": self._n_alive,
            "kept": self._n_kept,
            "rejected_outlier": self._n_alive - self._n_inlier,
            "rejected_depth": self._n_inlier - self._n_kept,
            "voxels": self._nv,
        }

    def set_config(self, config: MappingConfig) -> None:
        """Live tuning: validate ``config`` now, apply it at the next :meth:`add` (an empty add is a
        step). ``outlier_alpha`` and the depth fields re-label the store (no search);
        ``outlier_k`` triggers a full pass; ``voxel_m`` or ``max_points_per_voxel`` rebuild the
        store (keeping the newest points per voxel) and then run a full pass."""
        self._pending = _check_mapping_config(config)

    def clear(self) -> None:
        """Forget every point (a pending configuration is applied now)."""
        if self._pending is not None:
            self._config, self._pending = self._pending, None
        self._reset()
        self._last_removed = 0

    def cloud(self) -> Cloud:
        """The filtered cloud (kept points) in store order: ``points_m`` (N, 3) float32 in W,
        ``t_s`` (N,) the time each was added, ``intensity`` (N,) uint8."""
        idx = np.flatnonzero(self._kept[: self._nv * self._K])
        return self._cloud_of(idx)

    def stored(self) -> Cloud:
        """Every stored point (before the filters), in store order."""
        return self._cloud_of(self._alive_slots())

    def labels(self) -> dict:
        """Per stored point, aligned with :meth:`stored`: ``inlier`` (N,) bool (eq. 11), ``kept``
        (N,) bool (eq. 11 and 12), ``d_m`` (N,) float64 the cached mean k-NN distance of eq. 10."""
        idx = self._alive_slots()
        return {"inlier": self._inlier[idx].copy(), "kept": self._kept[idx].copy(), "d_m": self._d[idx].copy()}

    def add(self, points_m, *, t_s, intensity=None) -> Cloud:
        """Add one frame of world points and filter; return the delta of newly kept points.

        ``points_m`` (N, 3) finite world coordinates [m] (any real dtype, stored as float32);
        ``t_s`` the time [s], a float or an (N,) array; ``intensity`` (N,) uint8 echo grey levels
        (default 0). Invalid input raises ``ValueError`` naming the argument and changes nothing.
        ``N = 0`` is allowed (a step: applies a pending configuration).
        """
        t0 = time.perf_counter()
        pts, ts, inten = self._validate(points_m, t_s, intensity)
        kept_before = self._n_kept
        delta: list[np.ndarray] = []
        info = {"full_pass": False, "queried": 0, "support": 0, "fallback": 0}
        need_full = self._apply_pending(delta)

        touched = np.empty(0, np.int64)
        written = np.empty(0, np.int64)
        changed = np.empty((0, 3), np.float32)
        if len(pts):
            touched, written, old_pts = self._insert(pts, ts, inten)
            changed = np.concatenate([self._pts[written], old_pts])
        self._raw += len(pts)
        self._step += 1

        if self._n_alive:
            window = np.empty(0, np.int64)
            if self._refresh_points and self._nv:
                nvw = min(self._nv, max(1, self._refresh_points // self._K))
                window = (self._refresh_cursor + np.arange(nvw)) % self._nv
                self._refresh_cursor = int((self._refresh_cursor + nvw) % self._nv)
            n_query = len(written) + len(window) * self._K
            if need_full or self._n_alive <= 4 * (self._config.outlier_k + 1) or n_query > _FULL_FRACTION * self._n_alive:
                self._full_pass(delta, info)
            else:
                self._incremental(written, touched, window, changed, delta, info)
            self._relabel_sweep(delta)
        thr, mu, sigma = self._threshold()
        info.update(mu_m=mu, sigma_m=sigma, threshold_m=thr)

        idx = np.unique(np.concatenate(delta)) if delta else np.empty(0, np.int64)
        idx = idx[self._kept[idx]]
        self._last_removed = int(kept_before + len(idx) - self._n_kept)
        self._last_info = info
        out = self._cloud_of(idx)
        self._last_ms = (time.perf_counter() - t0) * 1e3
        return out

    # ------------------------------------------------------------------ store

    def _reset(self) -> None:
        cfg = self._config
        self._K = int(cfg.max_points_per_voxel)
        self._voxel_m = float(cfg.voxel_m)
        self._block = max(1, min(_MAX_BLOCK_VOXELS, math.ceil(self._support_radius_m / self._voxel_m - 1e-9)))
        self._vdict: dict[int, int] = {}
        self._bkeys = np.empty(0, np.int64)  # sorted block keys
        self._bkey_ids = np.empty(0, np.int64)  # block id of each sorted key
        self._nv = 0
        self._nb = 0
        self._vcap = 0
        self._bcap = 0
        self._v_ijk = np.empty((0, 3), np.int64)
        self._v_writes = np.empty(0, np.int64)
        self._v_block = np.empty(0, np.int64)
        self._v_next = np.empty(0, np.int64)
        self._b_ijk = np.empty((0, 3), np.int64)
        self._b_head = np.empty(0, np.int64)
        self._b_sum = np.empty((0, 3), np.float64)  # per block: sum of its points' coordinates
        self._b_cnt = np.empty(0, np.int64)  # and their count (for the far estimate)
        self._pts = np.empty((0, 3), np.float32)
        self._t = np.empty(0, np.float64)
        self._inten = np.empty(0, np.uint8)
        self._seq = np.empty(0, np.int64)
        self._alive = np.empty(0, bool)
        self._d = np.empty(0, np.float64)
        self._rk = np.empty(0, np.float32)
        self._drift = np.empty(0, np.float32)
        self._inlier = np.empty(0, bool)
        self._kept = np.empty(0, bool)
        self._grow_voxels(1024)
        self._grow_blocks(256)
        self._s0 = 0
        self._s1 = 0.0
        self._s2 = 0.0
        self._n_alive = 0
        self._n_inlier = 0
        self._n_kept = 0
        self._raw = 0
        self._seq_next = 0
        self._step = 0
        self._refresh_cursor = 0
        self._relabel_cursor = 0

    def _grow_voxels(self, need: int) -> None:
        """Room for ``need`` voxels (capacity doubles). New arrays come zeroed from the allocator
        (lazily, at no cost); a slot beyond the written ones is never read before it is written,
        except its alive / inlier / kept flags, which must be False: zero."""
        if need <= self._vcap:
            return
        cap = max(need, 2 * self._vcap)
        n, K = self._nv, self._K
        s = n * K

        def grow(a, shape, used):
            b = np.zeros(shape, dtype=a.dtype)
            b[:used] = a[:used]
            return b

        self._v_ijk = grow(self._v_ijk, (cap, 3), n)
        self._v_writes = grow(self._v_writes, cap, n)
        self._v_block = grow(self._v_block, cap, n)
        self._v_next = grow(self._v_next, cap, n)
        for name in ("_pts", "_t", "_inten", "_seq", "_alive", "_d", "_rk", "_drift", "_inlier", "_kept"):
            old = getattr(self, name)
            setattr(self, name, grow(old, (cap * K,) + old.shape[1:], s))
        self._vcap = cap

    def _grow_blocks(self, need: int) -> None:
        if need <= self._bcap:
            return
        cap = max(need, 2 * self._bcap)
        b_ijk = np.zeros((cap, 3), np.int64)
        b_ijk[: self._nb] = self._b_ijk[: self._nb]
        head = np.full(cap, -1, np.int64)
        head[: self._nb] = self._b_head[: self._nb]
        b_sum = np.zeros((cap, 3), np.float64)
        b_sum[: self._nb] = self._b_sum[: self._nb]
        b_cnt = np.zeros(cap, np.int64)
        b_cnt[: self._nb] = self._b_cnt[: self._nb]
        self._b_ijk, self._b_head, self._bcap = b_ijk, head, cap
        self._b_sum, self._b_cnt = b_sum, b_cnt

    def _validate(self, points_m, t_s, intensity):
        try:
            raw = np.asarray(points_m)
        except Exception as exc:  # noqa: BLE001 - anything unconvertible is a bad argument
            raise ValueError(f"points_m: cannot convert to an array ({exc})") from None
        if raw.dtype.kind not in "fiu":
            raise ValueError(f"points_m: expected a real numeric array, got dtype {raw.dtype}")
        if raw.ndim != 2 or raw.shape[1] != 3:
            raise ValueError(f"points_m: expected shape (N, 3), got {raw.shape}")
        pts = raw.astype(np.float64)
        if not np.all(np.isfinite(pts)):
            raise ValueError("points_m: contains non-finite values")
        n = len(pts)
        limit = (_BIAS - 2) * self._voxel_m
        if n and float(np.abs(pts).max()) >= limit:
            raise ValueError(f"points_m: coordinates must be within +-{limit:.0f} m at voxel_m={self._voxel_m}")
        try:
            if isinstance(t_s, (str, bytes)):
                raise TypeError("a string")
            ts = np.asarray(t_s, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"t_s: expected a float or an (N,) float array ({exc})") from None
        if ts.ndim == 0:
            ts = np.full(n, float(ts))
        elif ts.shape != (n,):
            raise ValueError(f"t_s: expected a scalar or shape ({n},), got {ts.shape}")
        if not np.all(np.isfinite(ts)):
            raise ValueError("t_s: contains non-finite values")
        if intensity is None:
            inten = np.zeros(n, np.uint8)
        else:
            inten = np.asarray(intensity)
            if inten.dtype != np.uint8:
                raise ValueError(f"intensity: expected dtype uint8, got {inten.dtype}")
            if inten.shape != (n,):
                raise ValueError(f"intensity: expected shape ({n},), got {inten.shape}")
        return pts, ts, inten

    def _insert(self, pts64: np.ndarray, ts: np.ndarray, inten: np.ndarray, seq: np.ndarray | None = None):
        """Write points into the ring buffers; return the ids of the touched voxels, the slots
        written and the positions of the points they replaced."""
        K = self._K
        n = len(pts64)
        ijk = np.floor(pts64 / self._voxel_m).astype(np.int64)
        keys = _pack(ijk)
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

        old = slot[self._alive[slot]]
        old_pts = self._pts[old]
        if len(old):
            ob = self._v_block[old // K]
            np.add.at(self._b_sum, ob, -old_pts.astype(np.float64))
            np.add.at(self._b_cnt, ob, -1)
        nb = self._v_block[vid]
        np.add.at(self._b_sum, nb, pts64[sel].astype(np.float32).astype(np.float64))
        np.add.at(self._b_cnt, nb, 1)
        if len(old):  # replaced by the cap: they leave the store
            self._stats_sub(self._d[old])
            self._n_inlier -= int(np.count_nonzero(self._inlier[old]))
            self._n_kept -= int(np.count_nonzero(self._kept[old]))
            self._n_alive -= len(old)
        self._pts[slot] = pts64[sel].astype(np.float32)
        self._t[slot] = ts[sel]
        self._inten[slot] = inten[sel]
        if seq is None:
            self._seq[slot] = self._seq_next + sel
            self._seq_next += n
        else:
            self._seq[slot] = seq[sel]
        self._alive[slot] = True
        self._d[slot] = np.nan
        self._rk[slot] = np.nan
        self._drift[slot] = 0.0
        self._inlier[slot] = False
        self._kept[slot] = False
        self._n_alive += len(slot)
        return vids_u, slot, old_pts

    def _new_voxels(self, keys: np.ndarray, ijk: np.ndarray) -> np.ndarray:
        m = len(keys)
        vids = np.arange(self._nv, self._nv + m, dtype=np.int64)
        self._grow_voxels(self._nv + m)
        self._vdict.update(zip(keys.tolist(), vids.tolist()))
        self._v_ijk[vids] = ijk
        self._v_writes[vids] = 0
        self._nv += m
        self._link_voxels(vids)
        return vids

    def _link_voxels(self, vids: np.ndarray) -> None:
        """Put voxels into their blocks (creating blocks), prepending to each block's list."""
        bijk = np.floor_divide(self._v_ijk[vids], self._block)
        bkeys = _pack(bijk)
        ub, first, inv = np.unique(bkeys, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        bids_u = self._block_ids(ub)
        missing = np.flatnonzero(bids_u < 0)
        if len(missing):
            new = np.arange(self._nb, self._nb + len(missing), dtype=np.int64)
            self._grow_blocks(self._nb + len(missing))
            at = np.searchsorted(self._bkeys, ub[missing])
            self._bkeys = np.insert(self._bkeys, at, ub[missing])
            self._bkey_ids = np.insert(self._bkey_ids, at, new)
            self._b_ijk[new] = bijk[first[missing]]
            self._b_head[new] = -1
            self._b_sum[new] = 0.0
            self._b_cnt[new] = 0
            self._nb += len(missing)
            bids_u[missing] = new
        bid = bids_u[inv]
        self._v_block[vids] = bid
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

    def _reindex_blocks(self, block: int) -> None:
        self._block = int(block)
        self._bkeys = np.empty(0, np.int64)
        self._bkey_ids = np.empty(0, np.int64)
        self._nb = 0
        self._b_head[:] = -1
        self._b_sum[:] = 0.0
        self._b_cnt[:] = 0
        if self._nv:
            self._link_voxels(np.arange(self._nv, dtype=np.int64))
            slots = self._alive_slots()
            b = self._v_block[slots // self._K]
            np.add.at(self._b_sum, b, self._pts[slots].astype(np.float64))
            np.add.at(self._b_cnt, b, 1)

    def _block_ids(self, keys: np.ndarray) -> np.ndarray:
        """Block id of each key, -1 where there is no such block (sorted-array hash)."""
        if not len(self._bkeys):
            return np.full(len(keys), -1, np.int64)
        pos = np.minimum(np.searchsorted(self._bkeys, keys), len(self._bkeys) - 1)
        return np.where(self._bkeys[pos] == keys, self._bkey_ids[pos], -1)

    def _alive_slots(self) -> np.ndarray:
        return np.flatnonzero(self._alive[: self._nv * self._K])

    def _slots_of_voxels(self, vids: np.ndarray) -> np.ndarray:
        s = (vids[:, None] * self._K + np.arange(self._K)).reshape(-1)
        return s[self._alive[s]]

    def _support(self, block_ids: np.ndarray, ring: int) -> np.ndarray:
        """Alive slots of every block within ``ring`` blocks (Chebyshev) of ``block_ids``."""
        ijk = self._b_ijk[np.unique(block_ids)]
        keys = np.unique(_pack((ijk[:, None, :] + _ring(ring)[None, :, :]).reshape(-1, 3)))
        bids = self._block_ids(keys)
        cur = self._b_head[bids[bids >= 0]]
        cur = cur[cur >= 0]
        parts = []
        while len(cur):
            parts.append(cur)
            cur = self._v_next[cur]
            cur = cur[cur >= 0]
        vids = np.concatenate(parts) if parts else np.empty(0, np.int64)
        return self._slots_of_voxels(vids)

    def _cloud_of(self, idx: np.ndarray) -> Cloud:
        return Cloud(points_m=self._pts[idx], t_s=self._t[idx], intensity=self._inten[idx])

    # ------------------------------------------------------------------ filter

    def _stats_sub(self, d: np.ndarray) -> None:
        v = d[np.isfinite(d)]
        self._s0 -= len(v)
        self._s1 -= float(v.sum())
        self._s2 -= float(np.dot(v, v))

    def _stats_add(self, d: np.ndarray) -> None:
        v = d[np.isfinite(d)]
        self._s0 += len(v)
        self._s1 += float(v.sum())
        self._s2 += float(np.dot(v, v))

    def _set_d(self, slots: np.ndarray, d: np.ndarray, rk: np.ndarray) -> None:
        self._stats_sub(self._d[slots])
        self._d[slots] = d
        self._rk[slots] = rk
        self._stats_add(d)

    def _threshold(self) -> tuple[float, float, float]:
        n = self._s0
        if n <= 0:
            return math.nan, math.nan, math.nan
        mu = self._s1 / n
        var = max(self._s2 - self._s1 * self._s1 / n, 0.0) / (n - 1) if n > 1 else 0.0
        sigma = math.sqrt(var)
        return mu + self._config.outlier_alpha * sigma, mu, sigma

    def _relabel(self, slots: np.ndarray, thr: float, delta: list) -> None:
        """Labels of unique ``slots`` with threshold ``thr``; append those entering the kept set."""
        if not len(slots):
            return
        d = self._d[slots]
        inl = self._alive[slots] & (d < thr)  # NaN (no neighbours) compares False
        kept = inl
        if self._config.depth_filter:
            kept = inl & (self._pts[slots, 2] >= self._config.depth_min_z_m)
        old_kept = self._kept[slots]
        self._n_inlier += int(np.count_nonzero(inl)) - int(np.count_nonzero(self._inlier[slots]))
        self._n_kept += int(np.count_nonzero(kept)) - int(np.count_nonzero(old_kept))
        self._inlier[slots] = inl
        self._kept[slots] = kept
        delta.append(slots[kept & ~old_kept])

    def _relabel_sweep(self, delta: list) -> None:
        total = self._nv * self._K
        if not self._relabel_slots or not total:
            return
        w = min(self._relabel_slots, total)
        s = (self._relabel_cursor + np.arange(w)) % total
        self._relabel_cursor = int((self._relabel_cursor + w) % total)
        s = np.unique(s[self._alive[s]])
        self._relabel(s, self._threshold()[0], delta)

    def _full_pass(self, delta: list, info: dict) -> None:
        """eq. 10-11 for every stored point (k-NN over the whole store); statistics from scratch."""
        k = self._config.outlier_k
        slots = self._alive_slots()
        n = len(slots)
        pts = self._pts[slots]
        knn = min(k + 1, n)
        if knn >= 2:
            dist = _knn_distances(pts, pts, knn)
            d = dist[:, 1:].sum(axis=1) / (knn - 1)
            rk = dist[:, -1].astype(np.float32)
        else:
            d = np.full(n, np.nan)
            rk = np.full(n, np.nan, np.float32)
        self._d[slots] = d
        self._rk[slots] = rk
        self._drift[slots] = 0.0
        self._s0, self._s1, self._s2 = 0, 0.0, 0.0
        self._stats_add(d)
        self._relabel(slots, self._threshold()[0], delta)
        info.update(full_pass=True, queried=n, support=n)
        if n >= 200 and knn == k + 1:  # adapt the block edge to the density (exact radius)
            radius = _BLOCK_FACTOR * float(np.quantile(rk, _BLOCK_QUANTILE))
            block = max(1, min(_MAX_BLOCK_VOXELS, math.ceil(radius / self._voxel_m - 1e-9)))
            if block != self._block:
                self._reindex_blocks(block)

    def _incremental(self, written: np.ndarray, touched: np.ndarray, window: np.ndarray,
                     changed: np.ndarray, delta: list, info: dict) -> None:
        """One incremental step of eq. 10-11 (see the module docstring).

        ``written`` the slots of the new points, ``touched`` their voxels, ``window`` the refresh
        window's voxels, ``changed`` the positions of the points added and replaced. Recomputed
        exactly: the new points, the refresh window, and every point near a change whose estimated
        drift of ``d_i`` since its last exact computation exceeds ``stale_sigma * max(sigma,
        |d_i - mu|)``; the other points near a change get the estimated change applied.
        """
        k, K = self._config.outlier_k, self._K
        t0 = time.perf_counter()
        radius = self._block * self._voxel_m  # exact k-NN radius inside a 3^3-block support
        q_vox = np.union1d(touched, window)
        q_blocks = np.unique(self._v_block[q_vox])
        support = self._support(q_blocks, 1)
        index = _Index(self._pts[support])
        parts = [written, self._slots_of_voxels(window)]
        n_new = len(written)  # changed = new positions, then the replaced ones
        n_stale = 0
        moved = np.empty(0, np.int64)
        t1 = time.perf_counter()
        if len(changed) and len(support) > 1:
            # Reverse k-NN of the changes: p is affected when a change lies within its cached k-th
            # neighbour distance; inserting (or removing) a point at distance delta moves d_i by
            # about (rk - delta) / k. Accumulate that estimate; recompute once it matters.
            idx, dist = index.query(changed, _REVERSE_FACTOR * k + 1)
            cand = support[idx]
            rkc = self._rk[cand]
            with np.errstate(invalid="ignore"):
                hit = dist <= rkc  # NaN (new points) compares False
            if hit.any():
                u, inv = np.unique(cand[hit], return_inverse=True)
                inv = inv.reshape(-1)
                step = (rkc[hit] - dist[hit]) / k
                # signed estimate: an insertion lowers d_p, a removal raises it
                sign = np.where(np.nonzero(hit)[0] < n_new, -1.0, 1.0)
                moved_d = np.maximum(self._d[u] + np.bincount(inv, sign * step, minlength=len(u)), 0.0)
                self._set_d(u, moved_d, self._rk[u])
                self._drift[u] += np.bincount(inv, step, minlength=len(u)).astype(np.float32)
                _, mu, sigma = self._threshold()
                if math.isfinite(sigma):
                    # far from mu a point's label cannot flip: there, only a relative drift matters
                    tol = self._stale_sigma * np.maximum(sigma, np.abs(self._d[u] - mu))
                    parts.append(u[self._drift[u] > tol])
                else:
                    parts.append(u)
                n_stale = len(parts[-1])
                moved = u
        q = np.unique(np.concatenate(parts))
        d, rk, ok = self._distances_to_d(index.query(self._pts[q], k + 1)[1], k, radius)
        inside = np.isin(self._v_block[q // K], q_blocks, assume_unique=False)
        outer = np.flatnonzero(~inside & ~ok)
        if len(outer):  # outside the query blocks the exact radius is the distance to the support's edge
            ok[outer] = (rk[outer] <= self._support_bound(q[outer], q_blocks)) & np.isfinite(d[outer])
        fallback = np.flatnonzero(~ok & inside)
        info.update(queried=len(q), support=len(support), fallback=len(fallback), stale=n_stale)
        t2 = time.perf_counter()
        n_far = 0
        if len(fallback):  # sparse points: exact within two blocks, block summaries beyond
            fq = q[fallback]
            support = self._support(self._v_block[fq // K], 2)
            dist = _knn_distances(self._pts[support], self._pts[fq], k + 1)
            d2, rk2, ok2 = self._distances_to_d(dist, k, 2.0 * radius)
            far = np.flatnonzero(~ok2)
            if len(far):
                d2[far], rk2[far] = self._far_estimate(fq[far], dist[far], k)
            d[fallback], rk[fallback] = d2, rk2
            ok[fallback] = True
            n_far = len(far)
        info["far"] = n_far
        q = q[ok]  # outer points that cannot be checked exactly keep their drift for later
        self._set_d(q, d[ok], rk[ok])
        self._drift[q] = 0.0
        self._relabel(np.union1d(q, moved), self._threshold()[0], delta)
        t3 = time.perf_counter()
        info.update(gather_ms=(t1 - t0) * 1e3, search_ms=(t2 - t1) * 1e3, fallback_ms=(t3 - t2) * 1e3)

    def _far_estimate(self, slots: np.ndarray, dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``d_i`` and the k-th distance of isolated points whose k nearest neighbours reach beyond
        the 5^3-block support: the neighbours found there (``dist``, sorted, self first) plus the
        blocks of the shell out to ``_FAR_RING`` blocks, each taken as its point count at its
        centroid; anything beyond counts at the shell's inner radius (a lower bound)."""
        K, S = self._K, self._block * self._voxel_m
        offs = _ring(_FAR_RING)
        offs = offs[np.abs(offs).max(axis=1) > 2]
        own = self._v_block[slots // K]
        keys = _pack((self._b_ijk[own][:, None, :] + offs[None, :, :]).reshape(-1, 3))
        bids = self._block_ids(keys).reshape(len(slots), -1)
        cnt = np.where(bids >= 0, self._b_cnt[np.maximum(bids, 0)], 0).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            cen = self._b_sum[np.maximum(bids, 0)] / cnt[..., None]
        p = self._pts[slots].astype(np.float64)
        dc = np.where(cnt > 0, np.linalg.norm(cen - p[:, None, :], axis=2), np.inf)
        found = dist[:, 1:]
        cand = np.concatenate([found, dc], axis=1)
        weight = np.concatenate([np.ones_like(found), cnt], axis=1)
        order = np.argsort(cand, axis=1)
        cand = np.take_along_axis(cand, order, axis=1)
        weight = np.take_along_axis(weight, order, axis=1)
        before = np.cumsum(weight, axis=1) - weight
        take = np.clip(k - before, 0.0, weight)  # how many of each candidate join the k nearest
        with np.errstate(invalid="ignore"):
            total = np.where(take > 0, take * cand, 0.0).sum(axis=1)
        short = k - take.sum(axis=1)
        floor = (_FAR_RING + 0.0) * S
        used = take > 0
        last = np.where(used.any(axis=1), cand[np.arange(len(cand)), np.maximum(used.sum(axis=1) - 1, 0)], floor)
        total = total + short * np.maximum(floor, last)
        rk = np.where(short > 0, np.maximum(floor, last), last)
        return total / k, rk.astype(np.float32)

    def _support_bound(self, slots: np.ndarray, q_blocks: np.ndarray) -> np.ndarray:
        """Distance [m] from each slot's point to the outside of the support (the 3^3-block cubes
        around ``q_blocks``): a lower bound, from the cubes centred on a block next to its own.

        Per axis, with the point at ``f`` inside its block of edge ``S`` and the cube's centre block
        at offset ``o`` from its own, the distance to the cube's faces is ``S - f`` (o = -1),
        ``min(S + f, 2S - f)`` (o = 0) or ``f`` (o = +1)."""
        S = self._block * self._voxel_m
        qkeys = np.sort(_pack(self._b_ijk[q_blocks]))
        own = self._v_block[slots // self._K]
        ub, inv = np.unique(own, return_inverse=True)
        offs = _ring(1)
        keys = _pack((self._b_ijk[ub][:, None, :] + offs[None, :, :]).reshape(-1, 3))
        pos = np.minimum(np.searchsorted(qkeys, keys), len(qkeys) - 1)
        member = (qkeys[pos] == keys).reshape(len(ub), -1)[inv.reshape(-1)]
        f = self._pts[slots].astype(np.float64) - self._b_ijk[own] * S
        g = np.stack([S - f, np.minimum(S + f, 2 * S - f), f], axis=1)  # (n, 3 offsets, 3 axes)
        per = g[:, offs + 1, np.arange(3)].min(axis=2)  # (n, 27)
        return np.where(member, per, -np.inf).max(axis=1)

    @staticmethod
    def _distances_to_d(dist: np.ndarray, k: int, radius: float):
        """Mean k-NN distance (eq. 10) from sorted distances including the query itself, with an
        exactness flag (k-th distance within ``radius``); beyond it, missing neighbours count at
        ``max(radius, farthest found)`` (an estimate for sparse points)."""
        others = dist[:, 1:]
        m = others.shape[1]
        if m == 0:
            n = len(dist)
            return np.full(n, np.nan), np.full(n, np.nan, np.float32), np.zeros(n, bool)
        far = others[:, -1]
        ok = (far <= radius) if m == k else np.zeros(len(dist), bool)
        d = others.sum(axis=1)
        if m < k:
            d = d + (k - m) * np.maximum(far, radius)
        return d / k, far.astype(np.float32), ok

    def _apply_pending(self, delta: list) -> bool:
        """Apply a pending configuration; return True when a full pass is needed."""
        new = self._pending
        if new is None:
            return False
        self._pending = None
        old, self._config = self._config, new
        if new.voxel_m != old.voxel_m or new.max_points_per_voxel != old.max_points_per_voxel:
            self._rebuild()
            return True
        if new.outlier_k != old.outlier_k:
            return True
        if (new.outlier_alpha, new.depth_filter, new.depth_min_z_m) != (old.outlier_alpha, old.depth_filter, old.depth_min_z_m):
            self._relabel(self._alive_slots(), self._threshold()[0], delta)
        return False

    def _rebuild(self) -> None:
        """Re-bucket every stored point into a store with the current voxel edge and cap."""
        slots = self._alive_slots()
        order = slots[np.argsort(self._seq[slots], kind="stable")]
        pts = self._pts[order].astype(np.float64)
        ts, inten, seq = self._t[order].copy(), self._inten[order].copy(), self._seq[order].copy()
        raw, seq_next, step = self._raw, self._seq_next, self._step
        self._reset()
        self._raw, self._seq_next, self._step = raw, seq_next, step
        if len(pts):
            self._insert(pts, ts, inten, seq)
