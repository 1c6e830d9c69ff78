"""The map's statistical outlier filter (eq. 10-11) and depth filter (eq. 12) of Zhi et al. 2025,
sec. 3.1, run incrementally over the points of a :class:`core.perception.voxels.VoxelStore`.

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
  in the 5^3-block neighbourhood; where even that is not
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
  compared with the map (then it is also the cheaper path), and when the map asks for one (after a
  change of ``outlier_k``, or after the store was rebuilt).
"""

from __future__ import annotations

import ctypes
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d
import open3d.core as o3c
from scipy.spatial import cKDTree

from core.arrays import sorted_unique
from core.config import MappingConfig
from core.native import CodegenError, CompiledPart, load_c_function
from core.perception.voxels import VoxelStore, cube_offsets, pack_keys

__all__ = ["OutlierFilter", "filter_full", "native_error", "prepare_native"]

_FULL_FRACTION = 0.25  # a step querying more than this fraction of the map runs a full pass
_FAR_RING = 4  # sparse points: exact k-NN within 2 blocks, block summaries out to this ring
_BLOCK_QUANTILE, _BLOCK_FACTOR = 0.9, 1.0  # exact support radius = factor x this quantile of the k-th distances
_BRUTE_PAIRS = 400_000  # up to this many query x point pairs, a float64 cKDTree instead of open3d's tree
_REVERSE_FACTOR = 1  # the reverse k-NN of a change is looked for among its k + 1 nearest points
_CELL_M = 0.2  # the compiled k-NN search's grid cell [m] (its speed only)


class _Index:
    """k-NN search over a fixed set of points, by one of two metrics chosen as the searches it
    stands in for choose them: up to ``_BRUTE_PAIRS`` query x point pairs (most incremental steps,
    and the sparse-point fallback) scipy's ``cKDTree`` in float64 (exact distances, as the
    brute-force numpy search it replaced gave, to 1e-12, at a fraction of its cost); beyond,
    and for every later query once a query went that way, open3d's ``core.nns`` KD-tree in
    float32 (docs/architecture.md, under "The data flow").

    ``native`` (default) runs both metrics in the compiled grid search of ``outliers.c`` (built
    at first use by :mod:`core.native`): the same sorted distances bit for bit, and the same
    neighbours wherever the k-th distance is not tied with a point left out; a query that needs
    the indices (:meth:`query` with ``indices=True``) asks the tree for its tied rows. The trees
    run when no C compiler is there (:func:`native_error` says why) or with ``native=False``.
    ``cell_m`` the compiled search's grid cell [m] (its speed only, not its result)."""

    def __init__(self, points: np.ndarray, *, native: bool = True, cell_m: float = _CELL_M) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float32)
        self._float32 = False  # once a query took open3d's float32 tree, every later one does
        self._nns: o3c.nns.NearestNeighborSearch | None = None
        self._tree: cKDTree | None = None
        self._search = _native_knn() if native else None
        self._cell_m = float(cell_m)

    def query(self, queries: np.ndarray, knn: int, *, indices: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Indices (m, knn') into the points and sorted distances [m] (float64), knn' = min(knn, n).
        The distances are the reference's; the indices too where ``indices`` (else a tied k-th
        neighbour may be another point at the same distance)."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        knn = int(min(knn, len(self.points)))
        if not self._float32 and len(queries) * len(self.points) > _BRUTE_PAIRS:
            self._float32 = True
        if self._search is None or knn < 1 or not len(queries):
            return self._reference(queries, knn)
        idx, dist, tie = self._search(self.points, queries, knn, 1 if self._float32 else 0, self._cell_m)
        if indices and tie.any():
            rows = np.flatnonzero(tie)
            idx[rows], dist[rows] = self._reference(queries[rows], knn)
        return idx, dist

    def _reference(self, queries: np.ndarray, knn: int) -> tuple[np.ndarray, np.ndarray]:
        """The trees: scipy's cKDTree in float64, or open3d's in float32 (see the class docstring)."""
        if not self._float32:
            if self._tree is None:
                self._tree = cKDTree(self.points.astype(np.float64))
            dist, idx = self._tree.query(queries.astype(np.float64), k=knn)
            return np.asarray(idx, np.int64).reshape(len(queries), knn), np.asarray(dist, np.float64).reshape(
                len(queries), knn
            )
        if self._nns is None:
            self._nns = o3c.nns.NearestNeighborSearch(o3c.Tensor.from_numpy(self.points))
            self._nns.knn_index()
        idx, d2 = self._nns.knn_search(o3c.Tensor.from_numpy(queries), knn)
        return idx.numpy().astype(np.int64), np.sqrt(d2.numpy().astype(np.float64))


def _window_ranges(start: int, count: int, total: int) -> list[tuple[int, int]]:
    """The slots ``(start + arange(count)) % total`` (``0 <= start < total``, ``count <= total``)
    as ascending half-open ranges: one, or two when the window wraps around."""
    if start + count <= total:
        return [(start, start + count)]
    return [(0, start + count - total), (start, total)]


def _knn_distances(support: np.ndarray, queries: np.ndarray, knn: int, *, native: bool = True) -> np.ndarray:
    """Sorted distances (m, knn) from each query to its ``knn`` nearest support points."""
    return _Index(support, native=native).query(queries, knn)[1]


# ------------------------------------------------------------------ the compiled search (outliers.c)

_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]] = CompiledPart(
    lambda: _load_native(),
    fallback="map: the k-NN search runs its trees (slower)",
    logger=_log,
)
_P = ctypes.c_void_p
_I = ctypes.c_longlong


def native_error() -> str | None:
    """Why the compiled k-NN search is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error


def prepare_native() -> str | None:
    """Build (or load from the cache) the compiled k-NN search now; returns :func:`native_error`.
    Once per process; :class:`OutlierFilter` calls it when it is made."""
    return _NATIVE.prepare()


def _native_knn() -> Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """The compiled search (``ts_knn`` of ``outliers.c``, built at first use, cached per user by
    :mod:`core.native`) behind a numpy call, or None when it cannot be built or disagrees with
    the trees on a check set: then the trees run, a warning is logged once, and
    :func:`native_error` says why."""
    return _NATIVE.get()


def _load_native() -> Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]:
    fn = load_c_function(
        package="core.perception",
        source="outliers.c",
        library="tiltscan_outliers",
        symbol="ts_knn",
        restype=ctypes.c_int,
        argtypes=[_P, _I, _P, _I, _I, ctypes.c_int, ctypes.c_double, _P, _P, _P],
    )

    def search(
        points: np.ndarray, queries: np.ndarray, knn: int, metric: int, cell_m: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = len(queries)
        dist = np.empty((m, knn), np.float64)
        idx = np.empty((m, knn), np.int64)
        tie = np.empty(m, bool)
        rc = fn(
            points.ctypes.data, len(points), queries.ctypes.data, m, knn, metric, cell_m,
            dist.ctypes.data, idx.ctypes.data, tie.ctypes.data,
        )  # fmt: skip
        if rc == -1:
            raise MemoryError("map: the compiled k-NN search ran out of memory")
        if rc != 0:
            raise ValueError(f"map: the compiled k-NN search refused its arguments (code {rc})")
        return idx, dist, tie

    _check_native(search)
    return search


def _check_native(search: Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """The compiled search against both trees on a fixed random set (with repeated points, whose
    ties it must flag): raises :class:`CodegenError` on any difference of distance or untied
    neighbour, so a compiler or a platform that rounds otherwise falls back to the trees."""
    rng = np.random.default_rng(12345)
    pts = rng.normal(size=(600, 3)).astype(np.float32)
    pts[500:] = pts[:100]  # duplicates: ties
    queries = np.concatenate([pts[::7], rng.normal(scale=1.5, size=(50, 3)).astype(np.float32)])
    for metric in (0, 1):
        ref = _Index(pts, native=False)
        ref._float32 = bool(metric)
        r_idx, r_dist = ref._reference(queries, 21)
        idx, dist, tie = search(pts, queries, 21, metric, 0.25)
        same_set = [set(a.tolist()) == set(b.tolist()) for a, b in zip(idx, r_idx, strict=True)]
        if not np.array_equal(dist, r_dist) or not all(s or t for s, t in zip(same_set, tie, strict=True)):
            raise CodegenError(f"the compiled k-NN search disagrees with the {'open3d' if metric else 'scipy'} tree")


def filter_full(points_m: npt.ArrayLike, *, k: int, alpha: float, depth_min_z_m: float | None = None) -> np.ndarray:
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


class OutlierFilter:
    """Eq. 10-12 over the points of ``store``, kept up to date step by step (see the module docstring).

    ``config`` the :class:`MappingConfig` in force (its ``outlier_k``, ``outlier_alpha``,
    ``depth_filter`` and ``depth_min_z_m``; the map replaces it on live tuning). Options (ours):
    ``refresh_points`` points re-searched per step by the round-robin refresh window;
    ``relabel_slots`` store slots re-labelled per step by the relabel sweep; ``stale_sigma`` how
    far (in units of ``max(sigma, |d_i - mu|)``) a point's estimated drift of ``d_i`` may go before
    it is recomputed; ``native`` (default) runs the k-NN searches compiled (the same results; see
    :class:`_Index`), :attr:`native` says whether they do.

    Per slot of the store: ``d_m`` the cached ``d_i`` of eq. 10 (NaN until computed), ``inlier``
    (eq. 11) and ``kept`` (eq. 11 and 12); ``n_inlier`` and ``n_kept`` count them. Every change of
    the store goes through :meth:`on_insert`; :meth:`step` then filters.
    """

    def __init__(
        self,
        store: VoxelStore,
        config: MappingConfig,
        *,
        refresh_points: int,
        relabel_slots: int,
        stale_sigma: float,
        native: bool = True,
    ) -> None:
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        self._native = native and _native_knn() is not None
        self._store = store
        self.config = config
        self._refresh_points = int(refresh_points)
        self._relabel_slots = int(relabel_slots)
        self._stale_sigma = float(stale_sigma)
        self.d_m = np.empty(0, np.float64)
        self._rk = np.empty(0, np.float32)
        self._drift = np.empty(0, np.float32)
        self.inlier = np.empty(0, bool)
        self.kept = np.empty(0, bool)
        self._fit_store()
        self._s0 = 0
        self._s1 = 0.0
        self._s2 = 0.0
        self.n_inlier = 0
        self.n_kept = 0
        self._refresh_cursor = 0
        self._relabel_cursor = 0

    @property
    def native(self) -> bool:
        """The k-NN searches run compiled (else scipy's and open3d's trees)."""
        return self._native

    def _fit_store(self) -> None:
        """Grow the per-slot arrays to the store's slot capacity (new slots zero: not inlier, not kept)."""
        cap = self._store.slot_capacity
        if len(self.d_m) >= cap:
            return
        for name in ("d_m", "_rk", "_drift", "inlier", "kept"):
            old = getattr(self, name)
            new = np.zeros(cap, dtype=old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)

    def on_insert(self, replaced: np.ndarray, written: np.ndarray) -> None:
        """The store wrote the slots ``written``; ``replaced`` of them held a point that left."""
        self._fit_store()
        if len(replaced):
            self._stats_sub(self.d_m[replaced])
            self.n_inlier -= int(np.count_nonzero(self.inlier[replaced]))
            self.n_kept -= int(np.count_nonzero(self.kept[replaced]))
        self.d_m[written] = np.nan
        self._rk[written] = np.nan
        self._drift[written] = 0.0
        self.inlier[written] = False
        self.kept[written] = False

    def step(
        self,
        written: np.ndarray,
        touched: np.ndarray,
        changed: np.ndarray,
        *,
        full: bool,
        delta: list[np.ndarray],
        info: dict[str, Any],
    ) -> None:
        """One filter step after an insertion: ``written`` the new points' slots, ``touched`` their
        voxels, ``changed`` the positions of the points added and replaced; ``full`` forces a full
        pass. Appends to ``delta`` the slots that entered the kept set and fills ``info`` (see
        :attr:`core.perception.mapping.Map.last_info`)."""
        store = self._store
        if not store.n_alive:
            return
        window = np.empty(0, np.int64)
        if self._refresh_points and store.n_voxels:
            nvw = min(store.n_voxels, max(1, self._refresh_points // store.cap))
            window = (self._refresh_cursor + np.arange(nvw)) % store.n_voxels
            self._refresh_cursor = int((self._refresh_cursor + nvw) % store.n_voxels)
        n_query = len(written) + len(window) * store.cap
        if full or store.n_alive <= 4 * (self.config.outlier_k + 1) or n_query > _FULL_FRACTION * store.n_alive:
            self._full_pass(delta, info)
        else:
            self._incremental(written, touched, window, changed, delta, info)
        self._relabel_sweep(delta)

    def relabel_all(self, delta: list[np.ndarray]) -> None:
        """Re-label every stored point with the current threshold (after a change of ``outlier_alpha``
        or of the depth filter: no search)."""
        self._relabel(self._store.alive_slots(), self.threshold()[0], delta)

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
        self._stats_sub(self.d_m[slots])
        self.d_m[slots] = d
        self._rk[slots] = rk
        self._stats_add(d)

    def threshold(self) -> tuple[float, float, float]:
        """``(mu + alpha sigma, mu, sigma)`` of eq. 11 over the cached ``d_i`` now (NaN while none)."""
        n = self._s0
        if n <= 0:
            return math.nan, math.nan, math.nan
        mu = self._s1 / n
        var = max(self._s2 - self._s1 * self._s1 / n, 0.0) / (n - 1) if n > 1 else 0.0
        sigma = math.sqrt(var)
        return mu + self.config.outlier_alpha * sigma, mu, sigma

    def _relabel(self, slots: np.ndarray, thr: float, delta: list[np.ndarray]) -> None:
        """Labels of unique ``slots`` with threshold ``thr``; append those entering the kept set."""
        if not len(slots):
            return
        d = self.d_m[slots]
        inl = self._store.alive[slots] & (d < thr)  # NaN (no neighbours) compares False
        kept = inl
        if self.config.depth_filter:
            kept = inl & (self._store.points[slots, 2] >= self.config.depth_min_z_m)
        old_kept = self.kept[slots]
        self.n_inlier += int(np.count_nonzero(inl)) - int(np.count_nonzero(self.inlier[slots]))
        self.n_kept += int(np.count_nonzero(kept)) - int(np.count_nonzero(old_kept))
        self.inlier[slots] = inl
        self.kept[slots] = kept
        delta.append(slots[kept & ~old_kept])

    def _relabel_sweep(self, delta: list[np.ndarray]) -> None:
        total = self._store.n_slots
        if not self._relabel_slots or not total:
            return
        w = min(self._relabel_slots, total)
        c = self._relabel_cursor % total
        self._relabel_cursor = int((self._relabel_cursor + w) % total)
        thr = self.threshold()[0]
        for a, b in _window_ranges(c, w, total):
            self._relabel_range(a, b, thr, delta)

    def _relabel_range(self, a: int, b: int, thr: float, delta: list[np.ndarray]) -> None:
        """:meth:`_relabel` of the alive slots among ``a .. b - 1``, on slices: a slot that holds no
        point was never written, so its labels are False and stay so (``alive`` masks it)."""
        inl = self._store.alive[a:b] & (self.d_m[a:b] < thr)  # NaN (no neighbours) compares False
        kept = inl
        if self.config.depth_filter:
            kept = inl & (self._store.points[a:b, 2] >= self.config.depth_min_z_m)
        old_kept = self.kept[a:b]
        self.n_inlier += int(np.count_nonzero(inl)) - int(np.count_nonzero(self.inlier[a:b]))
        self.n_kept += int(np.count_nonzero(kept)) - int(np.count_nonzero(old_kept))
        entered = np.flatnonzero(kept & ~old_kept) + a
        self.inlier[a:b] = inl
        self.kept[a:b] = kept
        delta.append(entered)

    def _full_pass(self, delta: list[np.ndarray], info: dict[str, Any]) -> None:
        """eq. 10-11 for every stored point (k-NN over the whole store); statistics from scratch."""
        k = self.config.outlier_k
        slots = self._store.alive_slots()
        n = len(slots)
        pts = self._store.points[slots]
        knn = min(k + 1, n)
        if knn >= 2:
            dist = _knn_distances(pts, pts, knn, native=self._native)
            d = dist[:, 1:].sum(axis=1) / (knn - 1)
            rk = dist[:, -1].astype(np.float32)
        else:
            d = np.full(n, np.nan)
            rk = np.full(n, np.nan, np.float32)
        self.d_m[slots] = d
        self._rk[slots] = rk
        self._drift[slots] = 0.0
        self._s0, self._s1, self._s2 = 0, 0.0, 0.0
        self._stats_add(d)
        self._relabel(slots, self.threshold()[0], delta)
        info.update(full_pass=True, queried=n, support=n)
        if n >= 200 and knn == k + 1:  # adapt the block edge to the density (exact radius)
            radius = _BLOCK_FACTOR * float(np.quantile(rk, _BLOCK_QUANTILE))
            block = self._store.block_for_radius(radius)
            if block != self._store.block:
                self._store.reindex_blocks(block)

    def _incremental(
        self,
        written: np.ndarray,
        touched: np.ndarray,
        window: np.ndarray,
        changed: np.ndarray,
        delta: list[np.ndarray],
        info: dict[str, Any],
    ) -> None:
        """One incremental step of eq. 10-11 (see the module docstring).

        ``written`` the slots of the new points, ``touched`` their voxels, ``window`` the refresh
        window's voxels, ``changed`` the positions of the points added and replaced. Recomputed
        exactly: the new points, the refresh window, and every point near a change whose estimated
        drift of ``d_i`` since its last exact computation exceeds ``stale_sigma * max(sigma,
        |d_i - mu|)``; the other points near a change get the estimated change applied.
        """
        k, K = self.config.outlier_k, self._store.cap
        t0 = time.perf_counter()
        radius = self._store.block * self._store.voxel_m  # exact k-NN radius inside a 3^3-block support
        q_vox = sorted_unique(np.concatenate([touched, window]))
        q_blocks = sorted_unique(self._store.voxel_block[q_vox])
        support = self._store.support(q_blocks, 1)
        index = _Index(self._store.points[support], native=self._native)
        parts = [written, self._store.slots_of_voxels(window)]
        n_new = len(written)  # changed = new positions, then the replaced ones
        n_stale = 0
        moved = np.empty(0, np.int64)
        t1 = time.perf_counter()
        if len(changed) and len(support) > 1:
            # Reverse k-NN of the changes: p is affected when a change lies within its cached k-th
            # neighbour distance; inserting (or removing) a point at distance delta moves d_i by
            # about (rk - delta) / k. Accumulate that estimate; recompute once it matters.
            idx, dist = index.query(changed, _REVERSE_FACTOR * k + 1, indices=True)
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
                moved_d = np.maximum(self.d_m[u] + np.bincount(inv, sign * step, minlength=len(u)), 0.0)
                self._set_d(u, moved_d, self._rk[u])
                self._drift[u] += np.bincount(inv, step, minlength=len(u)).astype(np.float32)
                _, mu, sigma = self.threshold()
                if math.isfinite(sigma):
                    # far from mu a point's label cannot flip: there, only a relative drift matters
                    tol = self._stale_sigma * np.maximum(sigma, np.abs(self.d_m[u] - mu))
                    parts.append(u[self._drift[u] > tol])
                else:
                    parts.append(u)
                n_stale = len(parts[-1])
                moved = u
        q = sorted_unique(np.concatenate(parts))
        d, rk, ok = self._distances_to_d(index.query(self._store.points[q], k + 1)[1], k, radius)
        in_query = np.zeros(len(self._store.block_ijk), bool)  # per block id: one of q_blocks
        in_query[q_blocks] = True
        inside = in_query[self._store.voxel_block[q // K]]
        outer = np.flatnonzero(~inside & ~ok)
        if len(outer):  # outside the query blocks the exact radius is the distance to the support's edge
            ok[outer] = (rk[outer] <= self._support_bound(q[outer], q_blocks)) & np.isfinite(d[outer])
        fallback = np.flatnonzero(~ok & inside)
        info.update(queried=len(q), support=len(support), fallback=len(fallback), stale=n_stale)
        t2 = time.perf_counter()
        n_far = 0
        if len(fallback):  # sparse points: exact within two blocks, block summaries beyond
            fq = q[fallback]
            support = self._store.support(self._store.voxel_block[fq // K], 2)
            dist = _knn_distances(self._store.points[support], self._store.points[fq], k + 1, native=self._native)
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
        self._relabel(sorted_unique(np.concatenate([q, moved])), self.threshold()[0], delta)
        t3 = time.perf_counter()
        info.update(gather_ms=(t1 - t0) * 1e3, search_ms=(t2 - t1) * 1e3, fallback_ms=(t3 - t2) * 1e3)

    def _far_estimate(self, slots: np.ndarray, dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``d_i`` and the k-th distance of isolated points whose k nearest neighbours reach beyond
        the 5^3-block support: the neighbours found there (``dist``, sorted, self first) plus the
        blocks of the shell out to ``_FAR_RING`` blocks, each taken as its point count at its
        centroid; anything beyond counts at the shell's inner radius (a lower bound)."""
        K, S = self._store.cap, self._store.block * self._store.voxel_m
        offs = cube_offsets(_FAR_RING)
        offs = offs[np.abs(offs).max(axis=1) > 2]
        own = self._store.voxel_block[slots // K]
        keys = pack_keys((self._store.block_ijk[own][:, None, :] + offs[None, :, :]).reshape(-1, 3))
        bids = self._store.block_ids(keys).reshape(len(slots), -1)
        cnt = np.where(bids >= 0, self._store.block_count[np.maximum(bids, 0)], 0).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            cen = self._store.block_sum[np.maximum(bids, 0)] / cnt[..., None]
        p = self._store.points[slots].astype(np.float64)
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
        S = self._store.block * self._store.voxel_m
        qkeys = np.sort(pack_keys(self._store.block_ijk[q_blocks]))
        own = self._store.voxel_block[slots // self._store.cap]
        ub, inv = np.unique(own, return_inverse=True)
        offs = cube_offsets(1)
        keys = pack_keys((self._store.block_ijk[ub][:, None, :] + offs[None, :, :]).reshape(-1, 3))
        pos = np.minimum(np.searchsorted(qkeys, keys), len(qkeys) - 1)
        member = (qkeys[pos] == keys).reshape(len(ub), -1)[inv.reshape(-1)]
        f = self._store.points[slots].astype(np.float64) - self._store.block_ijk[own] * S
        g = np.stack([S - f, np.minimum(S + f, 2 * S - f), f], axis=1)  # (n, 3 offsets, 3 axes)
        per = g[:, offs + 1, np.arange(3)].min(axis=2)  # (n, 27)
        out: np.ndarray = np.where(member, per, -np.inf).max(axis=1)
        return out

    @staticmethod
    def _distances_to_d(dist: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
