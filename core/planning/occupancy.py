"""The planner's occupancy and inflation grid, built incrementally from the filtered cloud.

The map is a fixed box in W, as EGO-Planner's grid map is (Table 4: 30 x 30 x 15 m): x and y span
``map_size_m[0:2]`` centred on ``map_center_xy_m``, z spans ``ground_height_m`` ..
``ground_height_m + map_size_m[2]``. Cells are cubes of edge ``resolution_m``; a cell's index
along an axis is ``floor((p - origin) / resolution)``.

Three layers (one uint8 array, :meth:`Occupancy.cell_classes`, for the last two):

- *occupied*: a cell holding at least one cloud point. The cloud carries no free-space evidence
  (no rays), so occupancy only grows with deltas; :meth:`Occupancy.sync` makes it a whole
  cloud's again (for points the perception map has since rejected), touching only the balls and
  shells of the cells that changed, and :meth:`Occupancy.rebuild` starts from scratch.
- *inflated* (``BLOCKED``): the cells the planner must keep out of. A cell is inflated when some
  point of it lies closer than ``inflation_m`` to some point of an occupied cell (the distance
  between the two cubes), so any point of a free cell is at least ``inflation_m`` from every cloud point: the
  inflation is a guarantee, not an approximation at the cell centres. The effective margin from a
  point is therefore between ``inflation_m`` and ``inflation_m + 2 sqrt(3) resolution_m``
  (``+ 2 resolution_m`` along an axis). The floor (``ground_height_m``) and the virtual ceiling
  (``ceiling_z_m``, the surface) are inflated the same way; everything outside the map counts as
  occupied.
- *near* (``NEAR``, A*'s costs only): the shell ``inflation_m .. inflation_m +
  astar_near_margin_m`` by the same cube distance.

Incremental update (:meth:`Occupancy.add`): the new points' cells are deduplicated, the cells that
were not yet occupied are marked, and only those are dilated: each one's ball and near-shell
offsets are counted into two coverage counts per padded cell and raise those cells' classes (the
pad, ``R`` cells wide, is blocked once, so neither the dilation nor A* needs a bounds check). A
cell that empties (:meth:`Occupancy.sync`) is counted out the same way, and the cells it
uncovered fall back to their empty class. Compiled (``cover.c``), with a numpy fallback that
computes the same counts. Cost per delta is proportional to the cells that changed, not to the map.

Queries are vectorised: :meth:`inflated` / :meth:`occupied` of many points, :meth:`first_hit` (the
nearest inflated point along many segments), :meth:`nearest_free`. For the views:
:meth:`inflated_layer` (the inflated cells at one depth) and :meth:`surface_below` (the height of
the mapped surface under a point, for an altitude readout).
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from core.arrays import sorted_unique
from core.config import PlannerConfig
from core.native import CompiledPart, load_c_function

__all__ = ["BLOCKED", "FREE", "NEAR", "Occupancy", "native_error"]

_SCATTER_CHUNK = 2_000_000  # flat indices per scatter call (bounds the temporary memory)
FREE, NEAR, BLOCKED = 0, 1, 2  # cell classes of the padded grid


def _points(name: str, points: npt.ArrayLike) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape == (3,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains non-finite values")
    return p


class Occupancy:
    """Occupancy and inflation over the planner's map (see the module docstring).

    ``Occupancy(config)`` takes a :class:`core.config.PlannerConfig` (map_size_m, resolution_m,
    inflation_m, ground_height_m, ceiling_z_m, map_center_xy_m). ``version`` increases whenever
    the inflated layer changes.
    """

    def __init__(self, config: PlannerConfig):
        self.config = config
        self.resolution_m = float(config.resolution_m)
        self.inflation_m = float(config.inflation_m)
        self.near_margin_m = float(config.astar_near_margin_m)
        size = np.asarray(config.map_size_m, dtype=np.float64)
        cx, cy = (float(v) for v in config.map_center_xy_m)
        self.origin_m = np.array([cx - size[0] / 2.0, cy - size[1] / 2.0, float(config.ground_height_m)])
        self.shape = tuple(math.ceil(s / self.resolution_m - 1e-9) for s in size)
        self.upper_m = self.origin_m + np.asarray(self.shape) * self.resolution_m
        res, infl = self.resolution_m, self.inflation_m
        # Ball offsets by cube-to-cube distance: sum(max(|i| - 1, 0)^2) * res^2 < radius^2.
        outer = infl + self.near_margin_m
        r = math.ceil(outer / res) + 1
        self.pad = r
        rng = np.arange(-r, r + 1)
        grid = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
        gap = np.maximum(np.abs(grid) - 1, 0)
        gap2 = np.sum(gap * gap, axis=1) * res * res
        centre = np.all(grid == 0, axis=1)
        self.ball_offsets = grid[(gap2 < infl * infl - 1e-12) | centre]
        self.padded_shape = tuple(n + 2 * r for n in self.shape)
        self.strides = (self.padded_shape[1] * self.padded_shape[2], self.padded_shape[2], 1)
        self._ball_flat = self.ball_offsets @ np.asarray(self.strides)
        near = grid[(gap2 < outer * outer - 1e-12) & ~((gap2 < infl * infl - 1e-12) | centre)]
        self._near_flat = near @ np.asarray(self.strides)  # the shell only: the core is inflated anyway
        # Floor and ceiling bands (z index k): some point of the cell within infl of the plane.
        k = np.arange(self.shape[2])
        z_lo = k * res
        top = float(config.ceiling_z_m) - self.origin_m[2]
        self._band = (z_lo < infl - 1e-9) | (z_lo + res > top - infl + 1e-9)
        self._near_band = (z_lo < outer - 1e-9) | (z_lo + res > top - outer + 1e-9)
        # the class of an empty cell at each z index: what clear() and sync() reset cells to
        self._band_classes = np.where(self._band, BLOCKED, np.where(self._near_band, NEAR, FREE)).astype(np.uint8)
        self._occ = np.zeros(self.shape, dtype=bool)
        self._cls_pad = np.full(self.padded_shape, BLOCKED, dtype=np.uint8)
        # each padded cell's class with nothing occupied (the pad blocked, the bands by depth), and
        # by how many occupied cells' balls and near shells it is covered
        self._empty_pad = np.full(self.padded_shape, BLOCKED, dtype=np.uint8)
        self._empty_pad[r:-r, r:-r, r:-r] = self._band_classes[None, None, :]
        self._ball_count = np.zeros(self.padded_shape, dtype=np.uint16)
        self._near_count = np.zeros(self.padded_shape, dtype=np.uint16)
        self.version = 0
        self.dropped_points = 0
        self._layer_cache: tuple[object, np.ndarray] = (None, np.zeros((0, 3)))
        self._surface_cache: tuple[object, float | None] = (None, None)
        self.clear()

    # -- building ------------------------------------------------------------------------------

    def clear(self) -> None:
        """Forget every point (the floor and ceiling bands stay)."""
        self._occ[:] = False
        self._cls_pad[:] = self._empty_pad
        self._ball_count[:] = 0
        self._near_count[:] = 0
        self.version += 1

    def rebuild(self, points_m: npt.ArrayLike) -> int:
        """Start again from a whole cloud's points (N, 3); returns the occupied cell count."""
        self.clear()
        self.add(points_m)
        return self.occupied_count

    def add(self, points_m: npt.ArrayLike) -> int:
        """Add points (N, 3) [m] in W (a cloud delta); returns how many cells became occupied.
        Points outside the map are counted in ``dropped_points`` and otherwise ignored."""
        flat = self._cells(_points("points_m", points_m))
        if flat.size == 0:
            return 0
        occ_flat = self._occ.reshape(-1)
        new = flat[~occ_flat[flat]]
        if new.size == 0:
            return 0
        occ_flat[new] = True
        self._cover(new, +1)
        self.version += 1
        return int(new.size)

    def sync(self, points_m: npt.ArrayLike) -> tuple[int, int]:
        """Make the grid exactly what :meth:`rebuild` of these points (N, 3) [m] would make, but
        touch only what changed: returns ``(added, removed)`` occupied-cell counts. A cell that
        empties uncovers its own ball and near shell (the coverage counts), so the cost is
        proportional to the cells that changed, not to the map."""
        flat = self._cells(_points("points_m", points_m), unique=False)
        occ_flat = self._occ.reshape(-1)
        wanted = np.zeros(occ_flat.size, dtype=bool)
        wanted[flat] = True  # a cell's repeats are one: no sort of the whole cloud's cells
        removed = np.flatnonzero(occ_flat & ~wanted)
        added = np.flatnonzero(wanted & ~occ_flat)
        if removed.size:
            occ_flat[removed] = False
            self._cover(removed, -1)
        if added.size:
            occ_flat[added] = True
            self._cover(added, +1)
        if removed.size or added.size:
            self.version += 1
        return int(added.size), int(removed.size)

    # -- internals of building -----------------------------------------------------------------

    def _cells(self, p: np.ndarray, *, unique: bool = True) -> np.ndarray:
        """Flat (unpadded) indices of the cells of points ``p`` inside the map, sorted and unique
        (``unique``) or one per point in ``p``'s order; the others are counted in
        ``dropped_points``."""
        if p.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        # axis by axis, the same float64 floor((p - origin) / resolution) as over the (N, 3) array
        # at once but on contiguous columns (6x faster at 200k points)
        n = p.shape[0]
        flat = np.zeros(n, dtype=np.int64)
        inside = np.ones(n, dtype=bool)
        stride = 1
        for k in (2, 1, 0):
            c = np.floor((p[:, k] - self.origin_m[k]) / self.resolution_m)
            inside &= (c >= 0.0) & (c < self.shape[k])
            np.clip(c, 0.0, self.shape[k] - 1, out=c)  # the cast of a point far outside stays defined
            flat += c.astype(np.int64) * stride
            stride *= self.shape[k]
        self.dropped_points += int(n - np.count_nonzero(inside))
        flat = flat[inside]
        return sorted_unique(flat) if unique else flat

    def _cover(self, flat: np.ndarray, sign: int) -> None:
        """Cells ``flat`` (unpadded flat indices) became occupied (``sign`` +1) or emptied (-1):
        count them in (or out of) the coverage of their balls and near shells and set the classes
        of the cells those cover (compiled, ``cover.c``; the numpy fallback below is the same)."""
        base = np.ascontiguousarray(self._padded_flat(np.stack(np.unravel_index(flat, self.shape), axis=1)), np.int64)
        fn = _native_cover()
        if fn is not None:
            counts = (self._ball_count, self._near_count)
            fn(base, self._ball_flat, self._near_flat, *counts, self._cls_pad, self._empty_pad, sign)
            return
        cls = self._cls_pad.reshape(-1)
        ball_count, near_count = self._ball_count.reshape(-1), self._near_count.reshape(-1)
        touched = []
        for offsets, count in ((self._ball_flat, ball_count), (self._near_flat, near_count)):
            if offsets.size == 0:
                continue
            chunk = max(1, _SCATTER_CHUNK // offsets.size)
            for i in range(0, base.size, chunk):
                idx = (base[i : i + chunk, None] + offsets[None, :]).reshape(-1)
                if sign > 0:
                    np.add.at(count, idx, 1)
                    if count is ball_count:
                        cls[idx] = BLOCKED
                    else:
                        cls[idx] = np.maximum(cls[idx], NEAR)
                else:
                    np.subtract.at(count, idx, 1)
                    touched.append(idx)
        if touched:
            idx = np.concatenate(touched)
            empty = self._empty_pad.reshape(-1)[idx]
            near = np.where(near_count[idx] > 0, np.maximum(empty, NEAR), empty)
            cls[idx] = np.where(ball_count[idx] > 0, BLOCKED, near)

    # -- queries -------------------------------------------------------------------------------

    @property
    def occupied_count(self) -> int:
        return int(np.count_nonzero(self._occ))

    def _inside(self, idx: np.ndarray) -> np.ndarray:
        """(N,) bool: cell indices (N, 3) int64 within ``[0, shape)`` on every axis (one unsigned
        comparison per axis: a negative index wraps around to a huge one)."""
        u = idx.view(np.uint64)
        nx, ny, nz = self.shape
        out: np.ndarray = (u[:, 0] < nx) & (u[:, 1] < ny) & (u[:, 2] < nz)
        return out

    def _padded_flat(self, idx: np.ndarray) -> np.ndarray:
        """Flat indices into the padded grid of cell indices (N, 3) inside the map (exact integer
        arithmetic, as ``(idx + pad) @ strides``)."""
        r = self.pad
        s0, s1, _ = self.strides
        out: np.ndarray = (idx[:, 0] + r) * s0 + (idx[:, 1] + r) * s1 + (idx[:, 2] + r)
        return out

    def cell_index(self, points_m: npt.ArrayLike) -> np.ndarray:
        """Cell indices (N, 3) int64 of points (N, 3); outside the map they fall outside
        ``[0, shape)``."""
        p = _points("points_m", points_m)
        out: np.ndarray = np.floor((p - self.origin_m) / self.resolution_m).astype(np.int64)
        return out

    def cell_centre(self, index: npt.ArrayLike) -> np.ndarray:
        """World centres (N, 3) of cell indices (N, 3)."""
        return self.origin_m + (np.asarray(index, dtype=np.float64) + 0.5) * self.resolution_m

    def contains(self, points_m: npt.ArrayLike) -> np.ndarray:
        """(N,) bool: the points lie inside the map's box."""
        p = _points("points_m", points_m)
        out: np.ndarray = np.all((p >= self.origin_m) & (p < self.upper_m), axis=1)
        return out

    def inflated(self, points_m: npt.ArrayLike) -> np.ndarray:
        """(N,) bool: the points lie in an inflated cell (or outside the map): places the planned
        trajectory must not go."""
        idx = self.cell_index(points_m)
        inside = self._inside(idx)
        out = np.ones(idx.shape[0], dtype=bool)
        if inside.any():
            out[inside] = self._cls_pad.reshape(-1)[self._padded_flat(idx[inside])] == BLOCKED
        return out

    def classes(self, points_m: npt.ArrayLike) -> np.ndarray:
        """(N,) uint8: each point's cell class, ``FREE``, ``NEAR`` or ``BLOCKED`` (outside the map
        is blocked)."""
        idx = self.cell_index(points_m)
        inside = self._inside(idx)
        out = np.full(idx.shape[0], BLOCKED, dtype=np.uint8)
        if inside.any():
            out[inside] = self._cls_pad.reshape(-1)[self._padded_flat(idx[inside])]
        return out

    def occupied(self, points_m: npt.ArrayLike) -> np.ndarray:
        """(N,) bool: the points lie in a cell holding a cloud point (or outside the map)."""
        idx = self.cell_index(points_m)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        out = np.ones(idx.shape[0], dtype=bool)
        if np.any(inside):
            out[inside] = self._occ[tuple(idx[inside].T)]
        return out

    def first_hit(
        self, starts_m: npt.ArrayLike, ends_m: npt.ArrayLike, *, step_m: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The nearest inflated point along each segment start -> end, for N segments at once.

        Returns ``(hit (N,) bool, distance_m (N,))``: the distance from the start of the first
        sample (every ``step_m``, default a quarter cell, and the end point) that is inflated;
        ``inf`` where the whole segment is free."""
        a = _points("starts_m", starts_m)
        b = _points("ends_m", ends_m)
        if a.shape != b.shape:
            raise ValueError(f"ends_m: expected the shape of starts_m {a.shape}, got {b.shape}")
        step = self.resolution_m / 4.0 if step_m is None else float(step_m)
        if not step > 0.0:
            raise ValueError(f"step_m: must be > 0, got {step_m}")
        n = a.shape[0]
        if n == 0:
            return np.zeros(0, bool), np.zeros(0)
        d = b - a
        length = np.linalg.norm(d, axis=1)
        steps = math.ceil(float(length.max()) / step) + 1
        s = np.minimum(np.arange(steps)[None, :] * step, length[:, None])  # (N, L) distances
        frac = np.divide(s, length[:, None], out=np.zeros_like(s), where=length[:, None] > 0)
        pts = a[:, None, :] + frac[..., None] * d[:, None, :]
        occ = self.inflated(pts.reshape(-1, 3)).reshape(n, steps)
        hit = occ.any(axis=1)
        assert isinstance(hit, np.ndarray)  # a 2-D array reduced along one axis
        first = np.argmax(occ, axis=1)
        dist = np.where(hit, s[np.arange(n), first], np.inf)
        return hit, dist

    def segment_free(self, starts_m: npt.ArrayLike, ends_m: npt.ArrayLike) -> np.ndarray:
        """(N,) bool: the whole segment is free (sampled every quarter cell)."""
        hit, _ = self.first_hit(starts_m, ends_m)
        return ~hit

    def nearest_free(
        self, point_m: npt.ArrayLike, *, max_radius_m: float, clear_of_near: bool = False
    ) -> np.ndarray | None:
        """The centre of the free cell nearest to ``point_m`` (by cell-centre distance) within
        ``max_radius_m``, or None. With ``clear_of_near`` the cell must also lie outside the near
        shell (at least ``astar_near_margin_m`` from the inflation)."""
        p = _points("point_m", point_m)
        if p.shape[0] != 1:
            raise ValueError(f"point_m: expected one point, got {p.shape[0]}")
        r = math.ceil(max_radius_m / self.resolution_m)
        rng = np.arange(-r, r + 1)
        grid = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
        centre_idx = self.cell_index(p)[0]
        centres = self.cell_centre(centre_idx + grid)
        dist = np.linalg.norm(centres - p[0], axis=1)
        ok = dist <= max_radius_m
        order = np.argsort(dist[ok], kind="stable")
        cand = centres[ok][order]
        free = self.classes(cand) == FREE if clear_of_near else ~self.inflated(cand)
        if not np.any(free):
            return None
        out: np.ndarray = cand[int(np.argmax(free))]
        return out

    def inflated_layer(self, z_m: float) -> np.ndarray:
        """Centres (N, 3) of the inflated cells in the horizontal layer of cells that holds height
        ``z_m`` [m]: where the planner keeps out of at that depth (the floor and ceiling bands
        included; none when ``z_m`` lies outside the map's z span)."""
        z = float(z_m)
        if not math.isfinite(z):
            raise ValueError(f"z_m: must be finite, got {z_m}")
        k = math.floor((z - self.origin_m[2]) / self.resolution_m)
        if not 0 <= k < self.shape[2]:
            return np.zeros((0, 3))
        key = (self.version, k)
        if self._layer_cache[0] != key:  # the views ask at every snapshot; the grid changes less often
            r = self.pad
            ij = np.argwhere(self._cls_pad[r:-r, r:-r, k + r] == BLOCKED)
            self._layer_cache = (key, self.cell_centre(np.column_stack([ij, np.full(len(ij), k)])))
        out: np.ndarray = self._layer_cache[1].copy()
        return out

    def surface_below(self, point_m: npt.ArrayLike, *, radius_m: float, min_columns: int = 3) -> float | None:
        """The height [m] in W of the mapped surface below ``point_m``: in each column of cells
        whose centre lies within ``radius_m`` (horizontally) of the point, the centre of the
        highest occupied cell below the point's cell; the median of those over the columns that
        have one, or None when fewer than ``min_columns`` do (the map has not seen what lies
        below, or the point is outside the map). Exact to half a cell (``resolution_m``)."""
        p = _points("point_m", point_m)
        if p.shape[0] != 1:
            raise ValueError(f"point_m: expected one point, got {p.shape[0]}")
        if not radius_m > 0.0 or not math.isfinite(radius_m):
            raise ValueError(f"radius_m: must be a finite number > 0, got {radius_m}")
        if isinstance(min_columns, bool) or not isinstance(min_columns, int) or min_columns < 1:
            raise ValueError(f"min_columns: must be an integer >= 1, got {min_columns!r}")
        i0, j0, k0 = (int(v) for v in self.cell_index(p)[0])
        k0 = min(k0, self.shape[2])  # above the map: every cell of the column lies below
        if k0 <= 0:
            return None
        key = (self.version, i0, j0, k0, float(radius_m), min_columns)
        if self._surface_cache[0] == key:  # asked at every snapshot; the answer moves with the cell
            return self._surface_cache[1]
        surface = self._surface_below(p[0], i0, j0, k0, radius_m, min_columns)
        self._surface_cache = (key, surface)
        return surface

    def _surface_below(
        self, p: np.ndarray, i0: int, j0: int, k0: int, radius_m: float, min_columns: int
    ) -> float | None:
        n = math.ceil(radius_m / self.resolution_m)
        rng = np.arange(-n, n + 1)
        di, dj = (a.reshape(-1) for a in np.meshgrid(rng, rng, indexing="ij"))
        i, j = i0 + di, j0 + dj
        centres = self.cell_centre(np.column_stack([i, j, np.zeros_like(i)]))[:, 0:2]
        near = np.linalg.norm(centres - p[0:2], axis=1) <= radius_m
        inside = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        i, j = i[near & inside], j[near & inside]
        columns = self._occ[i, j, :k0]  # (C, k0): the cells below the point's cell
        seen = columns.any(axis=1)
        if int(np.count_nonzero(seen)) < min_columns:
            return None
        top = k0 - 1 - np.argmax(columns[seen, ::-1], axis=1)
        return float(np.median(self.origin_m[2] + (top + 0.5) * self.resolution_m))

    def occupied_centres(self) -> np.ndarray:
        """Centres (K, 3) of the occupied cells."""
        return self.cell_centre(np.argwhere(self._occ))

    def cell_classes(self) -> np.ndarray:
        """The padded grid as a flat uint8 array (read it, don't write it): ``FREE`` (0), ``NEAR``
        (1: the shell ``inflation_m .. inflation_m + astar_near_margin_m``, where A* pays extra so
        that its guide paths avoid slots too narrow for a smooth curve) or ``BLOCKED`` (2:
        inflated). Index ``(i + pad) * strides[0] + (j + pad) * strides[1] + (k + pad)``; the pad
        is blocked, so a move from an interior cell never needs a bounds check."""
        return self._cls_pad.reshape(-1)

    def blocked_flat(self) -> np.ndarray:
        """A copy of the inflated layer as a flat bool array in the same indexing."""
        out: np.ndarray = self._cls_pad.reshape(-1) == BLOCKED
        return out

    def flat_index(self, points_m: npt.ArrayLike) -> np.ndarray:
        """Flat indices (N,) into :meth:`blocked_flat` of points inside the map."""
        idx = self.cell_index(points_m)
        if not np.all((idx >= 0) & (idx < np.asarray(self.shape))):
            raise ValueError("points_m: some points lie outside the map")
        out: np.ndarray = (idx + self.pad) @ np.asarray(self.strides)
        return out

    def flat_to_world(self, flat: npt.ArrayLike) -> np.ndarray:
        """World cell centres (N, 3) of flat padded indices."""
        f = np.asarray(flat, dtype=np.int64)
        i, rem = np.divmod(f, self.strides[0])
        j, k = np.divmod(rem, self.strides[1])
        return self.cell_centre(np.stack([i, j, k], axis=-1) - self.pad)


# ------------------------------------------------------------------ the compiled coverage (cover.c)

_log = logging.getLogger(__name__)
_I64 = np.ctypeslib.ndpointer(np.int64, flags="C_CONTIGUOUS")
_U16 = np.ctypeslib.ndpointer(np.uint16, flags="C_CONTIGUOUS")
_U8 = np.ctypeslib.ndpointer(np.uint8, flags="C_CONTIGUOUS")


def _load_native() -> Callable[..., None]:
    fn = load_c_function(
        package="core.planning",
        source="cover.c",
        library="tiltscan_cover",
        symbol="ts_cover",
        restype=None,
        argtypes=[
            _I64,  # base: padded flat indices of the cells that changed
            ctypes.c_longlong,
            _I64,  # ball offsets
            ctypes.c_longlong,
            _I64,  # near-shell offsets
            ctypes.c_longlong,
            _U16,  # ball coverage counts
            _U16,  # near coverage counts
            _U8,  # classes
            _U8,  # empty classes
            ctypes.c_int,  # +1 occupied, -1 emptied
        ],
    )

    def cover(
        base: np.ndarray,
        ball: np.ndarray,
        near: np.ndarray,
        ball_count: np.ndarray,
        near_count: np.ndarray,
        cls: np.ndarray,
        empty: np.ndarray,
        sign: int,
    ) -> None:
        fn(base, base.size, ball, ball.size, near, near.size, ball_count, near_count, cls, empty, sign)

    return cover


_NATIVE: CompiledPart[Callable[..., None]] = CompiledPart(
    _load_native, fallback="planner map: the coverage counts run in numpy (slower)", logger=_log
)


def _native_cover() -> Callable[..., None] | None:
    """``ts_cover`` of ``cover.c`` (built at first use, cached per user by :mod:`core.native`), or
    None when it cannot be built: then numpy counts (``np.add.at``), a warning is logged once, and
    :func:`native_error` says why."""
    return _NATIVE.get()


def native_error() -> str | None:
    """Why the compiled coverage is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error
