"""The map re-laid with the poses known afterwards: a pose graph over the tilt sweeps.

The scan-to-map registration (:mod:`core.perception.registration`) corrects the navigation
frame from each sweep on; the points laid before a correction keep the drift of their moment.
At a pier station the first sweeps are laid before any registration can run (too few anchors
near), and every later correction is a Kalman blend, so a pier's arcs seen at different times
lie a few centimetres apart, and a circle fitted to all of them is too wide or too narrow.

:class:`SweepHistory` keeps, while a run goes, each sweep's points (thinned to ``voxel_m``, each
with its mean time) in the odometry's own frame, and the correction the odometry was given at
each message (``p_map = Rz(psi_c) p_odom + t_c``, :class:`core.perception.registration.FrameCorrection`).
:func:`smooth_history` then solves for the odometry's offset from the map at every sweep end at
once, ``G_k = (tx, ty, psi)`` (``p = Rz(psi) p_odom + t``), linear in time between the nodes:

- every sweep's points are paired with the nearest point of *another* sweep, and the distance
  along that point's normal (local PCA) is minimised (a multi-view point-to-plane ICP, Huber
  weighted, over all the nodes together); only near-vertical surfaces (piers, walls) take part,
  a floor says nothing of x, y or heading;
- consecutive nodes are tied by the drift the dead reckoning can make between them (at the
  vehicle's position: the registration's ``drift_m_rt_m`` over the distance, its drift rate's
  ``drift_rate_std_m_s`` and ``drift_m_rt_s`` over the time, and the heading's walks), and the
  first node by the correction in force when the history began (the identity at the origin);
- only points seen within ``max_incidence_deg`` of face-on (the angle between the surface's
  normal and the line of sight from the vehicle, in plan view) take part, in both sweeps of a
  pair: the beam width smears a strong echo past a silhouette, so a flank's points lie outside
  the surface by an amount that depends on where it was seen from. Matched against another
  view's face-on points, they move the views apart, and the arcs of a pier seen from several
  stations are then laid concentric with the flare's larger radius (a 1.08 m pier: 0.057 m as
  laid, 0.107 m re-laid with every point matched, 0.087 m with 70 deg);
- each sweep's pairs count as at most ``independent_points`` independent measurements (the
  sonar's errors are correlated along a beam and across a sweep).

Gauss-Newton, coarse to fine (the pairs' distance shrinking from ``start_correspondence_m`` to
``max_correspondence_m``), until no offset moves by 1e-4 (m, rad) or after ``iterations``. The
result, a :class:`FrameTrack`, moves any point seen at a known time from where it was laid to
where the whole run says it is (:meth:`FrameTrack.reproject`: the map's points and their sonar
origins; bearings, in the sonar's frame, stay).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from core.config import RegistrationConfig
from core.perception.voxels import pack_keys
from core.types import Cloud

__all__ = ["FrameTrack", "SweepHistory", "SweepRecord", "smooth_history"]

NORMAL_NEIGHBOURS = 10
"""Neighbours (of all the sweeps' points) whose PCA gives a point's normal."""
PARTNER_CANDIDATES = 8
"""Nearest neighbours searched for a point's partner in another sweep."""
MAX_NORMAL_Z = 0.8
"""A pair takes part only if its normal's vertical component is below this (a near-vertical surface)."""


def _rot(psi: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(psi), np.sin(psi)


def _to_odometry(points_m: np.ndarray, t_m: np.ndarray, psi_rad: np.ndarray) -> np.ndarray:
    """``points_m`` (N, 3) laid with the corrections (t_m (N, 2), psi_rad (N,)): in the odometry's frame."""
    c, s = _rot(psi_rad)
    dx = points_m[:, 0] - t_m[:, 0]
    dy = points_m[:, 1] - t_m[:, 1]
    out = points_m.copy()
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    return out


def _apply(points_m: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``points_m`` (N, 3) in the odometry's frame moved by per-point offsets ``g`` (N, 3) = (tx, ty, psi)."""
    c, s = _rot(g[:, 2])
    out = points_m.copy()
    out[:, 0] = c * points_m[:, 0] - s * points_m[:, 1] + g[:, 0]
    out[:, 1] = s * points_m[:, 0] + c * points_m[:, 1] + g[:, 1]
    return out


@dataclass(frozen=True)
class SweepRecord:
    """One sweep of a :class:`SweepHistory`: ``start_s`` .. ``end_s`` [s], its points (M, 3) in the
    odometry's frame thinned to one per voxel (their centroid) and ``t_s`` (M,) their mean time."""

    start_s: float
    end_s: float
    points_m: np.ndarray
    t_s: np.ndarray


class SweepHistory:
    """What :func:`smooth_history` needs of a run (see the module docstring): each sweep's points
    in the odometry's frame (:meth:`on_frame`, :meth:`end_sweep`) and the correction each
    odometry message was given, with the vehicle's position (:meth:`on_odometry`)."""

    def __init__(self, *, voxel_m: float):
        if not voxel_m > 0.0:
            raise ValueError(f"voxel_m: must be > 0, got {voxel_m}")
        self.voxel_m = float(voxel_m)
        self.sweeps: list[SweepRecord] = []
        self._parts: list[np.ndarray] = []
        self._part_t: list[np.ndarray] = []
        self._t: list[float] = []
        self._corrections: list[tuple[float, float, float]] = []
        self._positions: list[tuple[float, float]] = []
        self.start_covariance: np.ndarray | None = None

    def on_odometry(self, t_s: float, *, position_m: np.ndarray, t_m: np.ndarray, psi_rad: float) -> None:
        """An odometry message at ``t_s`` [s] was moved into the map's frame by the correction
        (``t_m`` (2,), ``psi_rad``); ``position_m`` the corrected vehicle position."""
        if self._t and t_s < self._t[-1]:
            return  # out of order: the correction in force is kept
        self._t.append(float(t_s))
        self._corrections.append((float(t_m[0]), float(t_m[1]), float(psi_rad)))
        c, s = math.cos(psi_rad), math.sin(psi_rad)
        dx, dy = float(position_m[0]) - float(t_m[0]), float(position_m[1]) - float(t_m[1])
        self._positions.append((c * dx + s * dy, -s * dx + c * dy))

    def corrections_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The correction (``t_m`` (N, 2), ``psi_rad`` (N,)) the odometry had at each of ``t_s``
        (N,): that of the last message at or before it (the first one's before it)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if not self._t:
            return np.zeros((len(t), 2)), np.zeros(len(t))
        i = np.clip(np.searchsorted(np.asarray(self._t), t, side="right") - 1, 0, len(self._t) - 1)
        corr = np.asarray(self._corrections)[i]
        return corr[:, :2], corr[:, 2]

    def positions_at(self, t_s: np.ndarray) -> np.ndarray:
        """The vehicle's position (N, 2) in the odometry's frame at each of ``t_s`` (N,)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if not self._t:
            return np.zeros((len(t), 2))
        i = np.clip(np.searchsorted(np.asarray(self._t), t, side="right") - 1, 0, len(self._t) - 1)
        out: np.ndarray = np.asarray(self._positions)[i]
        return out

    def on_frame(self, t_s: float, points_m: np.ndarray) -> None:
        """One frame's world points (N, 3), laid at ``t_s`` [s] with the correction of then."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return
        t = np.full(len(pts), float(t_s))
        t_m, psi = self.corrections_at(t[:1])
        self._parts.append(_to_odometry(pts, np.repeat(t_m, len(pts), axis=0), np.repeat(psi, len(pts))))
        self._part_t.append(t)

    def end_sweep(self, start_s: float, end_s: float) -> None:
        """The sweep from ``start_s`` to ``end_s`` [s] ended: its frames become a :class:`SweepRecord`."""
        parts, self._parts = self._parts, []
        times, self._part_t = self._part_t, []
        if not parts:
            return
        pts = np.concatenate(parts)
        t = np.concatenate(times)
        keys = pack_keys(np.floor(pts / self.voxel_m).astype(np.int64))
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        sums = np.zeros((len(counts), 3))
        np.add.at(sums, inverse, pts)
        t_sum = np.zeros(len(counts))
        np.add.at(t_sum, inverse, t)
        self.sweeps.append(SweepRecord(float(start_s), float(end_s), sums / counts[:, None], t_sum / counts))


@dataclass(frozen=True)
class FrameTrack:
    """The odometry's offset from the map over a run: at ``times_s`` (K,) the offsets ``offsets``
    (K, 3) = (tx [m], ty [m], psi [rad]), ``p_map = Rz(psi) p_odom + t``, linear in time between
    them (held before the first and after the last), and the corrections the odometry was given
    (``history``), so that a point laid at a known time can be moved to where the track has it.
    ``iterations`` and ``pairs`` (in the last) say how the solve went."""

    times_s: np.ndarray
    offsets: np.ndarray
    history: SweepHistory
    iterations: int = 0
    pairs: int = 0

    def offsets_at(self, t_s: np.ndarray) -> np.ndarray:
        """The offsets (N, 3) at each of ``t_s`` (N,) [s]."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        return np.column_stack([np.interp(t, self.times_s, self.offsets[:, j]) for j in range(3)])

    def move(self, points_m: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """``points_m`` (N, 3) laid at ``t_s`` (N,) with the run's corrections, moved to where the
        track has them (N, 3) float64."""
        pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if len(pts) != len(t):
            raise ValueError(f"t_s: expected {len(pts)} times, got {len(t)}")
        t_m, psi = self.history.corrections_at(t)
        return _apply(_to_odometry(pts, t_m, psi), self.offsets_at(t))

    def reproject(self, cloud: Cloud) -> Cloud:
        """``cloud`` (a map's, each point with the time it was seen) with its points and their
        known sonar origins moved by :meth:`move`; times, intensities and bearings as they were."""
        points = self.move(cloud.points_m, cloud.t_s).astype(np.float32)
        origins = np.array(cloud.origins_m, dtype=np.float32, copy=True)
        known = np.isfinite(origins[:, 0])
        if known.any():
            origins[known] = self.move(origins[known], cloud.t_s[known]).astype(np.float32)
        return Cloud(points, cloud.t_s, cloud.intensity, origins, cloud.bearing_rad)


def _interp_weights(times: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``t``: the node ``k`` before it and the weight ``a`` of node ``k + 1`` (linear in time)."""
    k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    span = times[k + 1] - times[k]
    a = np.clip((t - times[k]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    return k, a


def smooth_history(
    history: SweepHistory,
    *,
    config: RegistrationConfig,
    start_correspondence_m: float = 0.6,
    max_correspondence_m: float = 0.2,
    huber_m: float = 0.05,
    independent_points: int = 200,
    noise_m: float = 0.05,
    iterations: int = 12,
    max_incidence_deg: float | None = 70.0,
) -> FrameTrack:
    """The :class:`FrameTrack` of ``history`` (see the module docstring): the drift priors from
    ``config`` (a :class:`core.config.RegistrationConfig`), the pairs' distance from
    ``start_correspondence_m`` down to ``max_correspondence_m`` [m] over the first iterations,
    ``huber_m`` [m] the robust weight's knee, ``noise_m`` [m] a pair's standard deviation, at most
    ``independent_points`` independent pairs per sweep, at most ``iterations`` Gauss-Newton steps;
    only points seen within ``max_incidence_deg`` of face-on are matched (None: all).
    With fewer than two sweeps, the corrections the odometry was given, unchanged."""
    if not isinstance(history, SweepHistory):
        raise ValueError(f"history: expected a SweepHistory, got {type(history).__name__}")
    if not 0.0 < max_correspondence_m <= start_correspondence_m:
        raise ValueError(
            "max_correspondence_m, start_correspondence_m: need 0 < max <= start, got "
            f"{max_correspondence_m}, {start_correspondence_m}"
        )
    for name, value in (("huber_m", huber_m), ("noise_m", noise_m)):
        if not value > 0.0:
            raise ValueError(f"{name}: must be > 0, got {value}")
    if max_incidence_deg is not None and not 0.0 < max_incidence_deg <= 90.0:
        raise ValueError(f"max_incidence_deg: must be in (0, 90] or None, got {max_incidence_deg}")
    if independent_points < 1 or iterations < 0:
        raise ValueError(f"independent_points, iterations: need >= 1 and >= 0, got {independent_points}, {iterations}")
    sweeps = history.sweeps
    t0 = history._t[0] if history._t else (sweeps[0].start_s if sweeps else 0.0)
    times = np.array([t0] + [s.end_s for s in sweeps], dtype=np.float64)
    times = np.maximum.accumulate(times)
    keep = np.concatenate([[True], np.diff(times) > 1e-6])
    times = times[keep]
    t_m, psi = history.corrections_at(times)
    offsets = np.column_stack([t_m, psi])
    if len(sweeps) < 2 or len(times) < 2:
        return FrameTrack(times, offsets, history)
    pts = np.concatenate([s.points_m for s in sweeps])
    t_pts = np.concatenate([s.t_s for s in sweeps])
    sweep_id = np.concatenate([np.full(len(s.points_m), i) for i, s in enumerate(sweeps)])
    k_pt, a_pt = _interp_weights(times, t_pts)
    # the horizontal direction each point was seen in, from the vehicle (the odometry's frame)
    look = pts[:, :2] - history.positions_at(t_pts)
    look /= np.maximum(np.hypot(look[:, 0], look[:, 1]), 1e-9)[:, None]
    min_cos = -1.0 if max_incidence_deg is None else math.cos(math.radians(max_incidence_deg))
    n_nodes = len(times)

    # the priors between consecutive nodes: the drift the dead reckoning may make, at the vehicle
    q = history.positions_at(times)
    dist = np.hypot(*(np.diff(q, axis=0).T))
    dt = np.diff(times)
    rate_m = config.drift_rate_std_m_s * dt
    var_pos = config.drift_m_rt_m**2 * dist + config.drift_m_rt_s**2 * dt + rate_m**2 + 1e-6
    var_psi = (
        math.radians(config.heading_drift_deg_rt_m) ** 2 * dist
        + math.radians(config.heading_drift_deg_rt_s) ** 2 * dt
        + 1e-10
    )
    start_cov = history.start_covariance if history.start_covariance is not None else np.zeros((3, 3))
    start_var = np.maximum(np.diag(start_cov), [1e-8, 1e-8, 1e-12])

    radius = start_correspondence_m
    used = 0
    done = 0
    for done in range(1, iterations + 1):  # noqa: B007 (the count is returned)
        g_pt = (1.0 - a_pt)[:, None] * offsets[k_pt] + a_pt[:, None] * offsets[k_pt + 1]
        moved = _apply(pts, g_pt)
        tree = cKDTree(moved)
        _, nb = tree.query(moved, k=min(NORMAL_NEIGHBOURS, len(moved)))
        nbp = moved[nb]
        centred = nbp - nbp.mean(axis=1, keepdims=True)
        _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
        normals = vecs[:, :, 0]
        dist_c, cand = tree.query(moved, k=min(PARTNER_CANDIDATES + 1, len(moved)), distance_upper_bound=radius)
        other = np.isfinite(dist_c)
        cand_safe = np.where(other, cand, 0)
        other &= sweep_id[cand_safe] != sweep_id[:, None]
        has = other.any(axis=1)
        first = np.argmax(other, axis=1)
        i = np.flatnonzero(has)
        j = cand_safe[i, first[i]]
        n = normals[j]
        vertical = np.abs(n[:, 2]) < MAX_NORMAL_Z
        if min_cos > -1.0:  # seen near face-on from both sweeps: a flank's echo is smeared past the surface
            flat = np.maximum(np.hypot(normals[:, 0], normals[:, 1]), 1e-9)
            facing = np.abs(np.einsum("ij,ij->i", normals[:, :2], look)) / flat >= min_cos
            vertical &= facing[i] & facing[j]
        i, j, n = i[vertical], j[vertical], n[vertical]
        used = len(i)
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        res_parts: list[np.ndarray] = []
        w_parts: list[np.ndarray] = []
        n_rows = 0
        if used:
            r = np.einsum("ij,ij->i", n, moved[i] - moved[j])
            w = np.where(np.abs(r) <= huber_m, 1.0, huber_m / np.maximum(np.abs(r), 1e-12)) / noise_m**2
            per_sweep = np.bincount(sweep_id[i], minlength=len(sweeps)).astype(np.float64)
            w = w * np.minimum(1.0, independent_points / np.maximum(per_sweep[sweep_id[i]], 1.0))
            row = np.arange(used)
            for idx, sign in ((i, 1.0), (j, -1.0)):
                p = pts[idx]
                gp = g_pt[idx]
                c, s = _rot(gp[:, 2])
                # d moved / d psi = (-s x - c y, c x - s y)
                dpsi = n[:, 0] * (-s * p[:, 0] - c * p[:, 1]) + n[:, 1] * (c * p[:, 0] - s * p[:, 1])
                derivs = (n[:, 0], n[:, 1], dpsi)
                for node, weight in ((k_pt[idx], 1.0 - a_pt[idx]), (k_pt[idx] + 1, a_pt[idx])):
                    for comp in range(3):
                        rows.append(row)
                        cols.append(3 * node + comp)
                        vals.append(sign * weight * derivs[comp])
            res_parts.append(r)
            w_parts.append(w)
            n_rows = used
        # prior rows: node 0 at the start correction, consecutive nodes by the drift between them
        prior_r: list[float] = []
        prior_w: list[float] = []
        base = n_rows
        for comp in range(3):
            rows.append(np.array([base]))
            cols.append(np.array([comp]))
            vals.append(np.array([1.0]))
            prior_r.append(float(offsets[0, comp] - np.column_stack([t_m[:1], psi[:1]])[0, comp]))
            prior_w.append(1.0 / float(start_var[comp]))
            base += 1
        ga, gb = offsets[:-1], offsets[1:]
        qk = q[1:]
        ca, sa = _rot(ga[:, 2])
        cb, sb = _rot(gb[:, 2])
        # where each node maps the vehicle's position, the later node's minus the earlier's
        ex = (cb * qk[:, 0] - sb * qk[:, 1] + gb[:, 0]) - (ca * qk[:, 0] - sa * qk[:, 1] + ga[:, 0])
        ey = (sb * qk[:, 0] + cb * qk[:, 1] + gb[:, 1]) - (sa * qk[:, 0] + ca * qk[:, 1] + ga[:, 1])
        epsi = gb[:, 2] - ga[:, 2]
        m = n_nodes - 1
        kk = np.arange(m)
        rx, ry, rp = base + kk, base + m + kk, base + 2 * m + kk
        dxa = -(-sa * qk[:, 0] - ca * qk[:, 1])
        dya = -(ca * qk[:, 0] - sa * qk[:, 1])
        dxb = -sb * qk[:, 0] - cb * qk[:, 1]
        dyb = cb * qk[:, 0] - sb * qk[:, 1]
        for rr, cc, vv in (
            (rx, 3 * kk, -np.ones(m)),
            (rx, 3 * kk + 2, dxa),
            (rx, 3 * (kk + 1), np.ones(m)),
            (rx, 3 * (kk + 1) + 2, dxb),
            (ry, 3 * kk + 1, -np.ones(m)),
            (ry, 3 * kk + 2, dya),
            (ry, 3 * (kk + 1) + 1, np.ones(m)),
            (ry, 3 * (kk + 1) + 2, dyb),
            (rp, 3 * kk + 2, -np.ones(m)),
            (rp, 3 * (kk + 1) + 2, np.ones(m)),
        ):
            rows.append(rr)
            cols.append(cc)
            vals.append(vv)
        residual = np.concatenate([*res_parts, np.array(prior_r), ex, ey, epsi])
        weights = np.concatenate([*w_parts, np.array(prior_w), 1.0 / var_pos, 1.0 / var_pos, 1.0 / var_psi])
        jac = coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(len(residual), 3 * n_nodes),
        ).tocsr()
        jw = jac.multiply(weights[:, None]).tocsr()
        h = (jac.T @ jw).toarray()
        grad = jw.T @ residual
        step = np.linalg.solve(h + 1e-9 * np.eye(3 * n_nodes), -grad).reshape(n_nodes, 3)
        offsets = offsets + step
        shrinking = radius > max_correspondence_m * (1.0 + 1e-9)
        radius = max(max_correspondence_m, 0.6 * radius)
        if not shrinking and float(np.max(np.abs(step))) < 1e-4:
            break
    return FrameTrack(times, offsets, history, iterations=done, pairs=used)
