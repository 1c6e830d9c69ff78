"""The map: frontier points accumulated in the world frame W with bounded memory, filtered by the
statistical outlier filter (eq. 10-11) and the depth filter (eq. 12) of Zhi et al. 2025, sec. 3.1.

:class:`Map` composes the two halves and owns the order of a step:

- the store, :class:`core.perception.voxels.VoxelStore`: a voxel hash with ``max_points_per_voxel``
  slots per voxel (bounded memory, the newest points kept), grouped into blocks for neighbourhood
  look-ups;
- the filter, :class:`core.perception.outliers.OutlierFilter`: eq. 10-12, run incrementally (cost
  per step independent of the map's size), with :func:`core.perception.outliers.filter_full` (open3d)
  as its reference. The definitions and every choice are in that module's docstring.

A step (:meth:`Map.add`) applies a pending configuration, writes the frame into the store, and
filters. Live tuning (:meth:`Map.set_config`): ``outlier_alpha`` and the depth fields re-label
the store (no search); ``outlier_k`` triggers a full pass; ``voxel_m`` or ``max_points_per_voxel``
rebuild the store (keeping the newest points) and then run a full pass.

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
from typing import Any

import numpy as np
import numpy.typing as npt

from core.arrays import sorted_unique
from core.config import Config, MappingConfig
from core.perception.outliers import OutlierFilter
from core.perception.voxels import VoxelStore
from core.types import Cloud

__all__ = ["Map"]


def _check_mapping_config(config: object) -> MappingConfig:
    if not isinstance(config, MappingConfig):
        raise ValueError(f"config: expected MappingConfig, got {type(config).__name__}")
    checked = Config(mapping=dataclasses.replace(config)).validate()  # ConfigError names mapping.<field>
    return checked.mapping


class Map:
    """The accumulated, filtered cloud (see the module docstrings here, in :mod:`core.perception.voxels`
    and in :mod:`core.perception.outliers` for every choice).

    ``config`` the :class:`MappingConfig` (default: the paper's). Keyword options (ours):
    ``refresh_points`` points re-searched per step by the round-robin refresh window;
    ``relabel_slots`` store slots re-labelled per step by the relabel sweep;
    ``stale_sigma`` how far (in units of ``max(sigma, |d_i - mu|)``) a point's estimated drift of
    ``d_i`` may go before it is recomputed; ``support_radius_m`` the initial exact k-NN radius [m]
    (adapted at each full pass); ``native`` (default) runs the filter's k-NN searches and the
    store's neighbourhood gather compiled, the same map bit for bit (:attr:`native` says whether
    they do; without a C compiler the searches run in scipy's and open3d's trees, the gather in
    numpy).
    """

    def __init__(
        self,
        config: MappingConfig | None = None,
        *,
        refresh_points: int = 256,
        relabel_slots: int = 8192,
        stale_sigma: float = 0.25,
        support_radius_m: float = 0.3,
        native: bool = True,
    ) -> None:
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
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        self._native = native
        self._pending: MappingConfig | None = None
        self._last_ms = 0.0
        self._last_removed = 0
        self._last_info: dict[str, Any] = {}
        self._reset()

    # ------------------------------------------------------------------ public API

    @property
    def config(self) -> MappingConfig:
        """The configuration in force (a copy); a pending :meth:`set_config` applies at the next step."""
        return dataclasses.replace(self._config)

    @property
    def native(self) -> bool:
        """The filter's k-NN searches and the store's gather run compiled (see the class docstring)."""
        return self._filter.native and self._store.native

    @property
    def last_ms(self) -> float:
        """Wall time of the last :meth:`add` (store update plus filtering) [ms]."""
        return self._last_ms

    @property
    def last_removed(self) -> int:
        """Points that left the kept set during the last :meth:`add` (cap replacement or re-labelled)."""
        return self._last_removed

    @property
    def last_info(self) -> dict[str, Any]:
        """Diagnostics of the last step: ``full_pass``; ``queried`` points whose ``d_i`` was
        searched, ``stale`` of them for drift, ``support`` points searched among, ``fallback``
        sparse points searched wider, ``far`` of them estimated from block summaries;
        ``gather_ms``, ``search_ms``, ``fallback_ms`` (incremental steps); ``mu_m``, ``sigma_m``,
        ``threshold_m`` of eq. 11."""
        return dict(self._last_info)

    @property
    def counts(self) -> dict[str, int]:
        """``raw`` points ever accepted by :meth:`add` since the last :meth:`clear`; ``stored`` in the
        store now; ``kept`` passing eq. 11 and 12; ``rejected_outlier`` failing eq. 11;
        ``rejected_depth`` passing eq. 11 but failing eq. 12; ``voxels`` occupied voxels."""
        store, filt = self._store, self._filter
        return {
            "raw": self._raw,
            "stored": store.n_alive,
            "kept": filt.n_kept,
            "rejected_outlier": store.n_alive - filt.n_inlier,
            "rejected_depth": filt.n_inlier - filt.n_kept,
            "voxels": store.n_voxels,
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
        ``t_s`` (N,) the time each was added, ``intensity`` (N,) uint8, ``origins_m`` (N, 3) and
        ``bearing_rad`` (N,) where each was seen from (NaN where :meth:`add` was not told)."""
        idx = np.flatnonzero(self._filter.kept[: self._store.n_slots])
        return self._store.cloud_of(idx)

    def kept_points_m(self) -> np.ndarray:
        """The filtered cloud's points alone, (N, 3) float32 in W in store order (a copy): what
        :meth:`cloud` would give as ``points_m``, without gathering and checking the other fields."""
        return self._store.points[np.flatnonzero(self._filter.kept[: self._store.n_slots])]

    def stored(self) -> Cloud:
        """Every stored point (before the filters), in store order."""
        return self._store.cloud_of(self._store.alive_slots())

    def labels(self) -> dict[str, np.ndarray]:
        """Per stored point, aligned with :meth:`stored`: ``inlier`` (N,) bool (eq. 11), ``kept``
        (N,) bool (eq. 11 and 12), ``d_m`` (N,) float64 the cached mean k-NN distance of eq. 10."""
        idx = self._store.alive_slots()
        filt = self._filter
        return {"inlier": filt.inlier[idx].copy(), "kept": filt.kept[idx].copy(), "d_m": filt.d_m[idx].copy()}

    def add(
        self,
        points_m: npt.ArrayLike,
        *,
        t_s: npt.ArrayLike,
        intensity: npt.ArrayLike | None = None,
        origins_m: npt.ArrayLike | None = None,
        bearing_rad: npt.ArrayLike | None = None,
    ) -> Cloud:
        """Add one frame of world points and filter; return the delta of newly kept points.

        ``points_m`` (N, 3) finite world coordinates [m] (any real dtype, stored as float32);
        ``t_s`` the time [s], a float or an (N,) array; ``intensity`` (N,) uint8 echo grey levels
        (default 0); ``origins_m`` (N, 3) [m] the sonar's position in W each point was seen from
        and ``bearing_rad`` (N,) its beam's azimuth in S (positive to the left), both stored as
        float32 beside the point (default: unknown, NaN; a row may be NaN, unknown, in both).
        Invalid input raises ``ValueError`` naming the argument and changes nothing. ``N = 0`` is
        allowed (a step: applies a pending configuration).
        """
        t0 = time.perf_counter()
        pts, ts, inten = self._validate(points_m, t_s, intensity)
        origins, bearing = self._validate_views(len(pts), origins_m, bearing_rad)
        kept_before = self._filter.n_kept
        delta: list[np.ndarray] = []
        info: dict[str, Any] = {"full_pass": False, "queried": 0, "support": 0, "fallback": 0}
        need_full = self._apply_pending(delta)  # may rebuild: the store and the filter are new then

        touched = np.empty(0, np.int64)
        written = np.empty(0, np.int64)
        changed = np.empty((0, 3), np.float32)
        if len(pts):
            touched, written, old_pts = self._insert(pts, ts, inten, origins=origins, bearing=bearing)
            changed = np.concatenate([self._store.points[written], old_pts])
        self._raw += len(pts)

        self._filter.step(written, touched, changed, full=need_full, delta=delta, info=info)
        thr, mu, sigma = self._filter.threshold()
        info.update(mu_m=mu, sigma_m=sigma, threshold_m=thr)

        idx = sorted_unique(np.concatenate(delta)) if delta else np.empty(0, np.int64)
        idx = idx[self._filter.kept[idx]]
        self._last_removed = int(kept_before + len(idx) - self._filter.n_kept)
        self._last_info = info
        out = self._store.cloud_of(idx)
        self._last_ms = (time.perf_counter() - t0) * 1e3
        return out

    # ------------------------------------------------------------------ internals

    def _reset(self) -> None:
        """An empty store and filter for the configuration in force; ``raw`` back to 0."""
        cfg = self._config
        self._store = VoxelStore(
            cfg.voxel_m, cfg.max_points_per_voxel, support_radius_m=self._support_radius_m, native=self._native
        )
        self._filter = OutlierFilter(
            self._store,
            cfg,
            refresh_points=self._refresh_points,
            relabel_slots=self._relabel_slots,
            stale_sigma=self._stale_sigma,
            native=self._native,
        )
        self._raw = 0

    def _validate(
        self, points_m: npt.ArrayLike, t_s: npt.ArrayLike, intensity: npt.ArrayLike | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        try:
            raw = np.asarray(points_m)
        except Exception as exc:  # anything unconvertible is a bad argument
            raise ValueError(f"points_m: cannot convert to an array ({exc})") from None
        if raw.dtype.kind not in "fiu":
            raise ValueError(f"points_m: expected a real numeric array, got dtype {raw.dtype}")
        if raw.ndim != 2 or raw.shape[1] != 3:
            raise ValueError(f"points_m: expected shape (N, 3), got {raw.shape}")
        pts = raw.astype(np.float64)
        if not np.all(np.isfinite(pts)):
            raise ValueError("points_m: contains non-finite values")
        n = len(pts)
        limit = self._store.coordinate_limit_m
        if n and float(np.abs(pts).max()) >= limit:
            raise ValueError(f"points_m: coordinates must be within +-{limit:.0f} m at voxel_m={self._store.voxel_m}")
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

    def _validate_views(
        self, n: int, origins_m: npt.ArrayLike | None, bearing_rad: npt.ArrayLike | None
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``origins_m`` and ``bearing_rad`` checked as :class:`core.types.Cloud` checks them
        (float32, finite or unknown in both), or None when neither is given."""
        if origins_m is None and bearing_rad is None:
            return None, None
        if origins_m is None or bearing_rad is None:
            missing = "origins_m" if origins_m is None else "bearing_rad"
            raise ValueError(f"{missing}: needed with {'bearing_rad' if origins_m is None else 'origins_m'}")
        o, b = np.asarray(origins_m), np.asarray(bearing_rad)
        if o.dtype.kind == "f" and b.dtype.kind == "f" and o.shape == (n, 3) and b.shape == (n,):
            o, b = o.astype(np.float32), b.astype(np.float32)  # the Cloud check's conversion
            if np.isfinite(o).all() and np.isfinite(b).all():  # every view known, as the projector gives them
                return o, b
        empty = np.zeros((n, 3), np.float32)
        try:
            views = Cloud(
                empty,
                np.zeros(n),
                np.zeros(n, np.uint8),
                origins_m=np.asarray(origins_m),
                bearing_rad=np.asarray(bearing_rad),
            )
        except ValueError as exc:
            raise ValueError(str(exc).replace("Cloud.", "")) from None
        return views.origins_m, views.bearing_rad

    def _insert(
        self,
        pts64: np.ndarray,
        ts: np.ndarray,
        inten: np.ndarray,
        seq: np.ndarray | None = None,
        *,
        origins: np.ndarray | None = None,
        bearing: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Write points into the store and tell the filter; return the touched voxels, the slots
        written and the positions of the points they replaced."""
        touched, written, replaced, old_pts = self._store.insert(
            pts64, ts, inten, seq, origins_m=origins, bearing_rad=bearing
        )
        self._filter.on_insert(replaced, written)
        return touched, written, old_pts

    def _apply_pending(self, delta: list[np.ndarray]) -> bool:
        """Apply a pending configuration; return True when a full pass is needed."""
        new = self._pending
        if new is None:
            return False
        self._pending = None
        old, self._config = self._config, new
        self._filter.config = new
        if new.voxel_m != old.voxel_m or new.max_points_per_voxel != old.max_points_per_voxel:
            self._rebuild()
            return True
        if new.outlier_k != old.outlier_k:
            return True
        if (new.outlier_alpha, new.depth_filter, new.depth_min_z_m) != (
            old.outlier_alpha,
            old.depth_filter,
            old.depth_min_z_m,
        ):
            self._filter.relabel_all(delta)
        return False

    def _rebuild(self) -> None:
        """Re-bucket every stored point into a store with the current voxel edge and cap."""
        store = self._store
        slots = store.alive_slots()
        order = slots[np.argsort(store.seq[slots], kind="stable")]
        pts = store.points[order].astype(np.float64)
        ts, inten, seq = store.t_s[order].copy(), store.intensity[order].copy(), store.seq[order].copy()
        origins, bearing = store.origins[order].copy(), store.bearing[order].copy()
        raw, seq_next = self._raw, store.seq_next
        self._reset()
        self._raw, self._store.seq_next = raw, seq_next
        if len(pts):
            self._insert(pts, ts, inten, seq, origins=origins, bearing=bearing)
