"""Scan-to-map registration: each completed tilt sweep matched against the map built before it,
and the correction of the navigation frame that it gives.

Dead reckoning drifts in the horizontal position and the heading; depth (a pressure sensor) and
roll and pitch (the attitude sensor) are absolute. So the match has three degrees of freedom,
``(dx, dy, dpsi)``: a translation in W [m] and a turn about the vertical through a pivot ``q``
(the vehicle's position when the sweep ended),

    p' = Rz(dpsi) (p - q) + q + (dx, dy, 0).

:func:`register_scan` is a point-to-plane ICP over those three parameters (Gauss-Newton, with a
Huber weight on the residuals): the scan's points (thinned to one per ``voxel_m`` voxel) are
paired with their nearest map point within ``max_correspondence_m``, and the distance along the
map point's normal (local PCA over its neighbours) is minimised. It also returns the information
matrix ``sum J' W J`` at the solution. open3d's ICP was measured first: it estimates all six
degrees of freedom, and its multi-threaded reductions gave a different transform on each of five
runs of the same inputs (in the last digits), which breaks replaying a recording bit for bit.
This one is deterministic (numpy and scipy's k-d tree) and solves only for what drifts.

It goes coarse to fine: the first pairs may lie as far apart as the correction's own
uncertainty allows (``max_correspondence_m`` plus ``gate_sigmas`` of its position std, at most
:data:`MAX_SEARCH_FACTOR` times the fine distance), the distance shrinking to
``max_correspondence_m``. With ``vertical_scale`` below 1 the pairs are searched with vertical
distances shrunk, so a point on a wall finds the same wall seen earlier at another depth.

**Degeneracy.** The information per matched point is scaled to metres (the heading's row and
column by the scan's RMS radius about the pivot), and its eigenvectors with an eigenvalue below
``min_eigenvalue`` are the directions the geometry leaves free: a bare floor constrains none of
the three, one wall leaves the direction along it free. The estimate is projected onto the
constrained directions, so nothing is corrected along a free one (:func:`constrained_part`).

**The correction** (:class:`FrameCorrection`) is the transform from the odometry's frame to the
map's, ``p_map = Rz(psi_c) p_odom + t_c``, with a covariance that starts at zero (the pilot sets
the origin) and grows as a random walk over the distance travelled (``drift_m_rt_m``,
``heading_drift_deg_rt_m``). A registration is a measurement of the pose in the map, with the
information matrix above divided by the residual variance (matched points are not independent: at most
:data:`INDEPENDENT_POINTS` count); the step applied is the Kalman blend of the two, in
information form, so a free direction (zero information) gets no step. The measurement's
variance along each constrained direction is floored by ``min_std_m`` squared
(:func:`floored_information`): the residuals' scatter says nothing of the anchors' own
placement error, and without the floor one sweep claimed centimetres and overrode the
correction, and the next honest one was refused. A registration that disagrees with the
odometry by more than ``gate_m`` plus ``gate_sigmas`` of the correction's position std (or
``gate_deg`` plus as many of its heading std), or matches too few of the scan's points over
the map's ground (``min_fitness``), is refused. The fitness counts only the scan's points with
an anchor within twice ``max_correspondence_m``: a sweep reaching new ground is judged on the
part the map covers, and a sweep with fewer than ``min_scan_points`` such points is skipped
(and anchored), not refused. Counting the whole scan refused most sweeps entering new ground,
whose points were then never anchored, and the next sweeps there found nothing to match.

**The map matched against** (:class:`AnchorMap`) is built from the points the perception map kept
in earlier sweeps, one per voxel, the first seen there and never replaced. Matching against the
perception map itself (which keeps the newest points per voxel) was tried first: a vehicle
scanning one place for minutes then matched each sweep against points placed with the
corrections of the sweeps just before, and the correction crept along with the sonar's own
viewpoint-dependent bias (0.7 m in 300 s of dead reckoning on the pool, against 0.35 m of
odometry error). Against fixed anchors, repeated sweeps from one place converge instead.

:class:`ScanRegistration` is the stage: :meth:`~ScanRegistration.on_tilt` finds the ends of the
sweeps (the head turning back), :meth:`~ScanRegistration.on_points` collects a sweep's world
points and :meth:`~ScanRegistration.on_kept` the map's kept ones, and
:meth:`~ScanRegistration.on_sweep_end` registers the sweep against the anchors, updates the
correction and anchors the sweep; it returns a :class:`core.types.RegistrationResult`.
:meth:`~ScanRegistration.keep_history` keeps what :mod:`core.perception.sweep_graph` needs to
re-lay the map afterwards with the poses the whole run gives (the piers experiment's corrected map).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from core.config import RegistrationConfig
from core.geometry import quat_from_euler, quat_to_euler, wrap_angle
from core.perception.sweep_graph import SweepHistory
from core.perception.voxels import pack_keys
from core.types import Odometry, Pose, RegistrationResult, RegistrationState, RegistrationStatus

__all__ = [
    "DIRECTIONS",
    "INDEPENDENT_POINTS",
    "AnchorMap",
    "FrameCorrection",
    "Match",
    "ScanRegistration",
    "constrained_part",
    "estimate_normals",
    "floored_information",
    "register_scan",
    "thin",
]

DIRECTIONS = ("x", "y", "heading")
"""The names of the three corrected degrees of freedom, in the order of every vector here."""
INDEPENDENT_POINTS = 20
"""At most this many matched points count as independent measurements (the sonar's errors are
correlated along a beam and across a sweep): the information matrix is scaled down above it."""
NORMAL_NEIGHBOURS = 10
"""Neighbours of a map point whose PCA gives its normal."""
COARSE_SHRINK = 0.6
"""The coarse-to-fine match's correspondence distance is multiplied by this each coarse iteration."""
MAX_SEARCH_FACTOR = 4.0
"""The coarse search distance is at most this many times ``max_correspondence_m``."""


def _check_points(name: str, points: np.ndarray) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: has non-finite values")
    return a


def thin(points_m: np.ndarray, *, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel of edge ``voxel_m`` [m]: the centroid of its points, the voxels
    in the order of their packed keys (deterministic). (N, 3) float64."""
    pts = _check_points("points_m", points_m)
    if not voxel_m > 0.0:
        raise ValueError(f"voxel_m: must be > 0, got {voxel_m}")
    if len(pts) == 0:
        return np.zeros((0, 3))
    keys = pack_keys(np.floor(pts / voxel_m).astype(np.int64))
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), pts)
    out: np.ndarray = sums / counts[:, None]
    return out


def estimate_normals(
    points_m: np.ndarray, tree: cKDTree, *, k: int = NORMAL_NEIGHBOURS, only: np.ndarray | None = None
) -> np.ndarray:
    """Unit normals (N, 3) of ``points_m`` (the points ``tree`` was built on): the eigenvector of
    the smallest eigenvalue of each point's ``k``-neighbour covariance. With ``only`` (a (N,) bool
    mask), just those points get one; the others are NaN (no match is made on them)."""
    n = len(points_m)
    if n < 3:
        return np.tile([0.0, 0.0, 1.0], (n, 1))
    which = np.arange(n) if only is None else np.flatnonzero(only)
    _, idx = tree.query(points_m[which], k=min(k, n))
    nb = points_m[idx]  # (n, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    if only is None:
        normals: np.ndarray = vecs[:, :, 0]
        return normals
    out = np.full((n, 3), np.nan)
    out[which] = vecs[:, :, 0]
    return out


@dataclass(frozen=True)
class Match:
    """What :func:`register_scan` found: ``delta`` (dx [m], dy [m], dpsi [rad]) about ``pivot_m``,
    ``information`` (3, 3) ``sum J' W J`` over the matched points (same units), ``matched`` of the
    scan's ``points`` paired within the correspondence distance, the weighted RMS point-to-plane
    residual ``rmse_m`` and the ``iterations`` taken."""

    delta: np.ndarray
    information: np.ndarray
    matched: int
    points: int
    rmse_m: float
    iterations: int
    overlapping: int = -1

    @property
    def fitness(self) -> float:
        """The share of the scan's points over the map's ground (:attr:`overlapping`) that were
        matched (of all its points when ``overlapping`` is not known)."""
        over = self.points if self.overlapping < 0 else self.overlapping
        return min(1.0, self.matched / over) if over else 0.0


def _moved(scan: np.ndarray, pivot: np.ndarray, x: np.ndarray) -> np.ndarray:
    c, s = math.cos(x[2]), math.sin(x[2])
    rel = scan - pivot
    out = np.empty_like(scan)
    out[:, 0] = c * rel[:, 0] - s * rel[:, 1] + pivot[0] + x[0]
    out[:, 1] = s * rel[:, 0] + c * rel[:, 1] + pivot[1] + x[1]
    out[:, 2] = scan[:, 2]
    return out


def register_scan(
    scan_m: np.ndarray,
    target_m: np.ndarray,
    target_normals: np.ndarray,
    *,
    tree: cKDTree,
    pivot_m: np.ndarray,
    max_correspondence_m: float,
    max_iterations: int,
    huber_m: float = 0.05,
    start_correspondence_m: float | None = None,
    vertical_scale: float = 1.0,
    min_eigenvalue: float | None = None,
) -> Match:
    """Point-to-plane ICP of ``scan_m`` (N, 3) onto ``target_m`` (M, 3) with ``target_normals``
    (``tree`` built on ``target_m``) over (dx, dy, dpsi) about ``pivot_m``; see the module
    docstring. Starts at zero; stops when a step is below 1e-5 m (and rad) or after
    ``max_iterations``.

    Coarse to fine: with ``start_correspondence_m`` (> ``max_correspondence_m``) the first
    iterations pair points that far apart, the distance shrinking by :data:`COARSE_SHRINK` each
    iteration down to ``max_correspondence_m`` (an offset larger than the fine distance is then
    still found); those coarse iterations do not count toward ``max_iterations``. ``overlapping``
    counts the scan's points with a map point within twice ``max_correspondence_m`` at the
    solution: the part of the scan over ground the map covers.

    With ``vertical_scale`` below 1 the pairs are searched with vertical distances shrunk by it
    (``tree`` must then be built on ``target_m`` with its z multiplied by it): a point on a
    vertical surface finds the surface seen at another depth (the residual stays the true
    point-to-plane distance).

    With ``min_eigenvalue``, every Gauss-Newton step is taken only along the directions the pairs
    of that iteration constrain (the eigenvectors of the information per matched point, heading
    scaled by the scan's RMS radius about the pivot, with an eigenvalue at least this; see
    :func:`constrained_part`): the match does not slide along a direction the geometry leaves
    free (around one pier's arc, along one wall), where a step of the plain least squares is
    set by noise and the curvature of the surfaces and, once taken, moves the pairs of the
    constrained directions too."""
    zs = np.array([1.0, 1.0, float(vertical_scale)])
    scan = _check_points("scan_m", scan_m)
    pivot = np.asarray(pivot_m, dtype=np.float64).reshape(3)
    if min_eigenvalue is not None and not min_eigenvalue > 0.0:
        raise ValueError(f"min_eigenvalue: must be > 0 or None, got {min_eigenvalue}")
    restrict = None
    if min_eigenvalue is not None and len(scan):
        radius = float(np.sqrt(np.mean(np.sum((scan[:, :2] - pivot[:2]) ** 2, axis=1))))
        restrict = (np.array([1.0, 1.0, max(radius, 1e-3)]), float(min_eigenvalue))
    x = np.zeros(3)
    info = np.zeros((3, 3))
    matched, rmse, iterations = 0, math.nan, 0
    radius = max(float(start_correspondence_m or 0.0), max_correspondence_m)
    coarse = 0
    while radius > max_correspondence_m * (1.0 + 1e-9):
        moved = _moved(scan, pivot, x)
        dist, j = tree.query(moved * zs, k=1, distance_upper_bound=radius)
        _, fitted = _gauss_newton_step(moved, dist, j, target_m, target_normals, pivot, x, huber_m, restrict)
        radius = max(max_correspondence_m, radius * COARSE_SHRINK)
        coarse += 1
        if fitted is None:
            break
        x = x + fitted[0]
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is returned)
        moved = _moved(scan, pivot, x)
        dist, j = tree.query(moved * zs, k=1, distance_upper_bound=max_correspondence_m)
        matched, fitted = _gauss_newton_step(moved, dist, j, target_m, target_normals, pivot, x, huber_m, restrict)
        if fitted is None:
            break
        step, info, rmse = fitted
        x = x + step
        if float(np.max(np.abs(step))) < 1e-5:
            break
    near, _ = tree.query(_moved(scan, pivot, x) * zs, k=1, distance_upper_bound=2.0 * max_correspondence_m)
    return Match(x, info, matched, len(scan), rmse, iterations + coarse, int(np.isfinite(near).sum()))


def _gauss_newton_step(
    moved: np.ndarray,
    dist: np.ndarray,
    j: np.ndarray,
    target: np.ndarray,
    normals: np.ndarray,
    pivot: np.ndarray,
    x: np.ndarray,
    huber_m: float,
    restrict: tuple[np.ndarray, float] | None = None,
) -> tuple[int, tuple[np.ndarray, np.ndarray, float] | None]:
    """The pairs matched among ``dist``, ``j`` of the ``moved`` scan, and one Huber-weighted
    Gauss-Newton step (3,), its information (3, 3) and the weighted RMS residual [m]; None with
    fewer than 3 pairs. With ``restrict`` = ``(scale (3,), min_eigenvalue)`` the step is taken only
    along the eigenvectors of the scaled information per pair with an eigenvalue at least
    ``min_eigenvalue`` (none: a zero step)."""
    ok = np.isfinite(dist)
    ok[ok] = np.isfinite(normals[j[ok], 0])  # a map point without a normal makes no match
    matched = int(ok.sum())
    if matched < 3:
        return matched, None
    p, n = moved[ok], normals[j[ok]]
    r = np.einsum("ij,ij->i", n, p - target[j[ok]])
    rel = p - pivot - np.array([x[0], x[1], 0.0])
    jac = np.column_stack([n[:, 0], n[:, 1], n[:, 1] * rel[:, 0] - n[:, 0] * rel[:, 1]])
    a = np.abs(r)
    w = np.where(a <= huber_m, 1.0, huber_m / np.maximum(a, 1e-12))
    info = (jac * w[:, None]).T @ jac
    rmse = float(math.sqrt(float(np.sum(w * r * r)) / float(np.sum(w))))
    gradient = -(jac * w[:, None]).T @ r
    if restrict is None:
        step = np.linalg.lstsq(info + 1e-9 * np.eye(3), gradient, rcond=None)[0]
        return matched, (step, info, rmse)
    scale, min_eigenvalue = restrict
    d = 1.0 / scale  # x_scaled = scale * x: info_scaled = D info D, gradient_scaled = D gradient
    vals, vecs = np.linalg.eigh(0.5 * (info + info.T) * np.outer(d, d))
    keep = vals >= min_eigenvalue * matched
    v = vecs[:, keep]
    step = (v @ ((v.T @ (gradient * d)) / vals[keep])) * d
    return matched, (step, info, rmse)


def constrained_part(
    delta: np.ndarray, information: np.ndarray, *, matched: int, radius_m: float, min_eigenvalue: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split a match by what the geometry constrains. The information per matched point is taken
    in metres (heading scaled by ``radius_m``); its eigenvectors with eigenvalue >= ``min_eigenvalue``
    span the constrained directions. Returns ``(delta projected onto them, the information kept
    along them (3, 3), the eigenvalues (3,) ascending, a (3,) bool: which of x, y, heading the
    constrained directions reach (a component of at least 0.5))``."""
    scale = np.array([1.0, 1.0, max(radius_m, 1e-3)])
    d = np.diag(1.0 / scale)  # x_scaled = scale * x  <->  info_scaled = d info d
    info_s = d @ information @ d / max(matched, 1)
    vals, vecs = np.linalg.eigh(0.5 * (info_s + info_s.T))
    keep = vals >= min_eigenvalue
    v = vecs[:, keep]
    x_s = delta * scale  # heading in metres at the scan's radius
    projected = (v @ (v.T @ x_s)) / scale
    kept_s = v @ np.diag(vals[keep]) @ v.T * max(matched, 1)
    kept = np.diag(scale) @ kept_s @ np.diag(scale)  # back to (m, m, rad)
    reach = (np.abs(v) >= 0.5).any(axis=1) if v.size else np.zeros(3, dtype=bool)
    return projected, kept, vals, reach


def floored_information(information: np.ndarray, *, radius_m: float, floor_m: float) -> np.ndarray:
    """``information`` (3, 3, over x [m], y [m], heading [rad]) with a floor on the error it
    claims: along each direction it constrains, the variance gains ``floor_m`` squared (heading
    in metres at ``radius_m``, the scan's radius about the pivot). The match's own information
    counts the residuals' scatter only; the anchors' placement and the sonar's
    viewpoint-dependent bias add an error that more points do not average away. A direction
    without information stays without."""
    if floor_m <= 0.0:
        return information
    scale = np.array([1.0, 1.0, max(radius_m, 1e-3)])
    d = np.diag(1.0 / scale)
    info_s = d @ information @ d
    vals, vecs = np.linalg.eigh(0.5 * (info_s + info_s.T))
    floored = np.where(vals > 1e-12, vals / (1.0 + vals * floor_m**2), 0.0)
    out_s = vecs @ np.diag(floored) @ vecs.T
    out: np.ndarray = np.diag(1.0 / np.diag(d)) @ out_s @ np.diag(1.0 / np.diag(d))
    return out


class FrameCorrection:
    """The odometry frame's offset from the map's: ``p_map = Rz(psi_c) p_odom + t_c`` and
    ``psi_map = psi_odom + psi_c``, with its covariance (3, 3) over (x [m], y [m], heading [rad])
    at the vehicle (see the module docstring). Identity, with zero covariance, until a
    registration is fused.

    A drift rate: ``rate_m_s`` (2,), the velocity [m/s] in the vehicle's body axes (x ahead, y
    to port) at which the correction's translation moves, as a DVL's velocity bias moves the dead
    reckoning: :meth:`drift` moves ``t_m`` by it, in the map's frame at the vehicle's heading,
    and lets it decay as a Gauss-Markov process. A registration updates it through its
    covariance with the pose (``rate_covariance`` (2, 5): the rate's rows of the joint
    covariance over x, y, heading, rate x, rate y), so a drift measured over several sweeps is
    followed between them instead of lagging one sweep's blend behind. It stays 0, with zero
    covariance, while :meth:`drift` is not called with a rate std above 0."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.t_m = np.zeros(2)
        self.psi_rad = 0.0
        self.covariance = np.zeros((3, 3))
        self.updates = 0
        self._last_xy: np.ndarray | None = None
        self.rate_m_s = np.zeros(2)
        self.rate_covariance = np.zeros((2, 5))
        self._last_t: float | None = None

    @property
    def identity(self) -> bool:
        return self.updates == 0

    def restore(self, state: RegistrationState) -> None:
        """Take the correction of ``state`` (its ``t_m``, ``psi_rad``, ``covariance``, ``updates``,
        ``last_xy_m`` and the drift rate's ``rate_m_s``, ``rate_covariance`` and ``rate_t_s``), exactly."""
        if not isinstance(state, RegistrationState):
            raise ValueError(f"state: expected a RegistrationState, got {type(state).__name__}")
        self.t_m = np.array(state.t_m, dtype=np.float64)
        self.psi_rad = float(state.psi_rad)
        self.covariance = np.array(state.covariance, dtype=np.float64)
        self.updates = state.updates
        self._last_xy = None if state.last_xy_m is None else np.array(state.last_xy_m, dtype=np.float64)
        self.rate_m_s = np.array(state.rate_m_s, dtype=np.float64)
        self.rate_covariance = np.array(state.rate_covariance, dtype=np.float64)
        self._last_t = state.rate_t_s

    def drift(self, t_s: float, yaw_rad: float, *, rate_std_m_s: float, rate_correlation_s: float) -> None:
        """Move the correction by its drift rate from the last call to ``t_s`` [s], the vehicle
        heading ``yaw_rad`` (map frame) turning the body-axes rate into the map's, and propagate
        the joint covariance: the rate a Gauss-Markov process of stationary std ``rate_std_m_s``
        [m/s] per axis and correlation ``rate_correlation_s`` [s], taken to start at 0 with the
        correction (the pilot sets the origin). Nothing with ``rate_std_m_s`` 0."""
        if rate_std_m_s <= 0.0:
            return
        last, self._last_t = self._last_t, float(t_s)
        if last is None or not t_s > last:
            return
        dt = float(t_s) - last
        a = math.exp(-dt / rate_correlation_s)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        g = np.zeros((3, 2))  # d pose / d rate over dt
        g[:2, :] = np.array([[c, -s], [s, c]]) * dt
        cross, rate = self.rate_covariance[:, :3], self.rate_covariance[:, 3:]
        self.t_m = self.t_m + g[:2] @ self.rate_m_s
        pose = self.covariance + g @ cross + cross.T @ g.T + g @ rate @ g.T
        self.covariance = 0.5 * (pose + pose.T)
        new_cross = a * (cross + rate @ g.T)
        new_rate = a * a * rate + rate_std_m_s**2 * (1.0 - a * a) * np.eye(2)
        self.rate_covariance = np.hstack([new_cross, 0.5 * (new_rate + new_rate.T)])
        self.rate_m_s = a * self.rate_m_s

    def predict(self, position_m: np.ndarray, *, drift_m_rt_m: float, heading_drift_rad_rt_m: float) -> None:
        """Grow the covariance with the distance since the last call (the corrected position): a
        random walk over the distance travelled, ``drift_m_rt_m`` [m] and ``heading_drift_rad_rt_m``
        [rad] of std after one metre, so that the growth does not depend on how often it is called."""
        xy = np.asarray(position_m, dtype=np.float64)[:2]
        if self._last_xy is not None:
            d = float(np.hypot(*(xy - self._last_xy)))
            self.covariance = self.covariance + np.diag(
                [drift_m_rt_m**2 * d, drift_m_rt_m**2 * d, heading_drift_rad_rt_m**2 * d]
            )
        self._last_xy = xy.copy()

    def grow(self, dt_s: float, *, drift_m_rt_s: float, heading_drift_rad_rt_s: float = 0.0) -> None:
        """Grow the covariance with time as well, whatever the distance: random walks of
        ``drift_m_rt_s`` [m] (position) and ``heading_drift_rad_rt_s`` [rad] (heading) of std
        after one second."""
        if dt_s > 0.0:
            self.covariance = self.covariance + np.diag(
                [drift_m_rt_s**2 * dt_s, drift_m_rt_s**2 * dt_s, heading_drift_rad_rt_s**2 * dt_s]
            )

    @property
    def position_std_m(self) -> float:
        """The largest standard deviation of the corrected horizontal position [m]."""
        return float(math.sqrt(max(float(np.linalg.eigvalsh(self.covariance[:2, :2]).max()), 0.0)))

    def step_for(self, measured: np.ndarray, information: np.ndarray) -> np.ndarray:
        """The step (3,) the Kalman blend takes toward a measured ``(dx, dy, dpsi)`` with
        ``information`` (3, 3): ``(P^-1 + I)^-1 I measured``, computed without inverting P."""
        p = self.covariance
        # (P^-1 + I)^-1 I = P (I + I P)^-1 ... with I the information: P (1 + info P)^-1 info
        m = np.eye(3) + information @ p
        step: np.ndarray = p @ np.linalg.solve(m, information @ measured)
        return step

    def rate_step_for(self, measured: np.ndarray, information: np.ndarray) -> np.ndarray:
        """The step (2,) of the drift rate for the same measurement as :meth:`step_for`: its
        covariance with the pose times the same gain, ``C (1 + I P)^-1 I measured``."""
        m = np.eye(3) + information @ self.covariance
        out: np.ndarray = self.rate_covariance[:, :3] @ np.linalg.solve(m, information @ measured)
        return out

    def mahalanobis2(self, measured: np.ndarray, information: np.ndarray) -> float:
        """The squared Mahalanobis distance of a measured ``(dx, dy, dpsi)`` with ``information``
        (3, 3), against the covariance in force plus the measurement's own:
        ``m' (P + I^-1)^-1 m``, written ``m' (I - I P (1 + I P)^-1 I) m`` so that a direction
        without information (zero eigenvalues) counts for nothing and P may be singular."""
        p = self.covariance
        s_inv = information - information @ p @ np.linalg.solve(np.eye(3) + information @ p, information)
        return float(measured @ s_inv @ measured)

    def fuse(
        self, step: np.ndarray, information: np.ndarray, *, pivot_m: np.ndarray, rate_step: np.ndarray | None = None
    ) -> None:
        """Apply ``step`` (dx, dy, dpsi about ``pivot_m``, in the map frame) and ``rate_step`` (2,)
        to the drift rate (from :meth:`rate_step_for`), and shrink the covariance."""
        p = self.covariance
        if rate_step is not None:
            self.rate_m_s = self.rate_m_s + np.asarray(rate_step, dtype=np.float64)
        cross = self.rate_covariance[:, :3]
        if np.any(cross):  # the joint covariance's rate rows: P5 - P5[:, :3] (1 + I P)^-1 I P5[:3, :]
            gain = np.linalg.solve(np.eye(3) + information @ p, information)  # (1 + I P)^-1 I
            new_cross = cross - cross @ gain @ p
            new_rate = self.rate_covariance[:, 3:] - cross @ gain @ cross.T
            self.rate_covariance = np.hstack([new_cross, 0.5 * (new_rate + new_rate.T)])
        self.covariance = p @ np.linalg.inv(np.eye(3) + information @ p)
        self.covariance = 0.5 * (self.covariance + self.covariance.T)
        c, s = math.cos(step[2]), math.sin(step[2])
        rz = np.array([[c, -s], [s, c]])
        q = np.asarray(pivot_m, dtype=np.float64)[:2]
        self.t_m = rz @ (self.t_m - q) + q + step[:2]
        self.psi_rad = float(wrap_angle(self.psi_rad + step[2]))
        self.updates += 1
        if self._last_xy is not None:
            self._last_xy = rz @ (self._last_xy - q) + q + step[:2]

    def apply(self, message: Odometry) -> Odometry:
        """The message with its position and heading in the map's frame (the twist, in B, is kept)."""
        if self.identity:
            return message
        c, s = math.cos(self.psi_rad), math.sin(self.psi_rad)
        p = np.asarray(message.pose.position_m, dtype=np.float64)
        pos = np.array([c * p[0] - s * p[1] + self.t_m[0], s * p[0] + c * p[1] + self.t_m[1], p[2]])
        phi, theta, psi = (float(a) for a in quat_to_euler(message.pose.quaternion_wxyz))
        quat = quat_from_euler(phi, theta, float(wrap_angle(psi + self.psi_rad)))
        return Odometry(t_s=message.t_s, pose=Pose(pos, quat), twist=message.twist)


class AnchorMap:
    """The map a sweep is registered against: one point per voxel of edge ``voxel_m`` [m] (fixed
    when it is made: a new ``registration.voxel_m`` applies from the next reset), the
    first one seen there (the centroid of the batch that first reached the voxel), never
    replaced. A surface seen again does not move its anchor, so repeated sweeps from one place
    converge on one correction instead of chasing their own corrected points (the perception
    map keeps the newest points, which is right for planning and wrong for this)."""

    def __init__(self, *, voxel_m: float):
        if not voxel_m > 0.0:
            raise ValueError(f"voxel_m: must be > 0, got {voxel_m}")
        self.voxel_m = float(voxel_m)
        self.keys = np.zeros(0, dtype=np.int64)
        self.points_m = np.zeros((0, 3))

    @classmethod
    def from_points(cls, points_m: np.ndarray, *, voxel_m: float) -> AnchorMap:
        """Anchors as :attr:`points_m` held them (a saved state): the same points, in order."""
        out = cls(voxel_m=voxel_m)
        out.points_m = _check_points("anchor_points_m", points_m).copy()
        out.keys = pack_keys(np.floor(out.points_m / out.voxel_m).astype(np.int64))
        return out

    def __len__(self) -> int:
        return len(self.keys)

    def add(self, points_m: np.ndarray) -> int:
        """Anchor the voxels of ``points_m`` (N, 3) not anchored yet; returns how many were new."""
        centroids = thin(points_m, voxel_m=self.voxel_m)
        if len(centroids) == 0:
            return 0
        keys = pack_keys(np.floor(centroids / self.voxel_m).astype(np.int64))
        new = ~np.isin(keys, self.keys)
        self.keys = np.concatenate([self.keys, keys[new]])
        self.points_m = np.concatenate([self.points_m, centroids[new]])
        return int(new.sum())

    def within(self, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
        """The anchors inside the box [lo_m, hi_m] (3,), in the order they were added."""
        inside = ((self.points_m >= lo_m) & (self.points_m <= hi_m)).all(axis=1)
        out: np.ndarray = self.points_m[inside]
        return out


class ScanRegistration:
    """The registration stage (see the module docstring). ``correction`` is the
    :class:`FrameCorrection` in force; ``counts`` says how the sweeps went."""

    def __init__(self, config: RegistrationConfig):
        self.config = config
        self.correction = FrameCorrection()
        self.counts = {"sweeps": 0, "accepted": 0, "refused": 0, "degenerate": 0, "skipped": 0}
        self.last: RegistrationResult | None = None
        self._parts: list[np.ndarray] = []
        self._kept: list[np.ndarray] = []
        self.anchors = AnchorMap(voxel_m=config.voxel_m)
        self._sweep_start_t: float | None = None
        self._last_angle: float | None = None
        self._direction = 0
        self.history: SweepHistory | None = None

    def keep_history(self) -> SweepHistory:
        """From now on, keep each sweep's points in the odometry's frame and the correction each
        odometry message was given (:class:`core.perception.sweep_graph.SweepHistory`): what
        :func:`core.perception.sweep_graph.smooth_history` re-lays the map with afterwards. Off
        until called (it grows with the run); a :meth:`reset` starts it again empty."""
        self.history = SweepHistory(voxel_m=self.config.voxel_m)
        self.history.start_covariance = self.correction.covariance.copy()
        return self.history

    def set_config(self, config: RegistrationConfig) -> None:
        self.config = config

    @property
    def active(self) -> bool:
        """A correction is in force (a registration was fused since the last reset): odometry
        must go through :meth:`FrameCorrection.apply` into the map's frame."""
        return self.correction.updates > 0

    def reset(self) -> None:
        """Forget the correction, the anchors and the sweep in progress (a new origin)."""
        self.correction.reset()
        self.anchors = AnchorMap(voxel_m=self.config.voxel_m)
        self._parts = []
        self._kept = []
        self._sweep_start_t = None
        self._last_angle = None
        self._direction = 0
        if self.history is not None:
            self.keep_history()

    def state(self) -> RegistrationState:
        """The correction, the sweep in progress and the counts, as they are now (copies): what a
        recording begun now starts from (:mod:`core.io.snapshot`). ``last`` is not part of it."""
        c = self.correction
        parts = self._parts
        return RegistrationState(
            t_m=c.t_m,
            psi_rad=c.psi_rad,
            covariance=c.covariance,
            updates=c.updates,
            last_xy_m=c._last_xy,
            rate_m_s=c.rate_m_s,
            rate_covariance=c.rate_covariance,
            rate_t_s=c._last_t,
            sweep_start_s=self._sweep_start_t,
            last_angle_rad=self._last_angle,
            direction=self._direction,
            sweep_points_m=np.concatenate(parts) if parts else np.zeros((0, 3)),
            sweep_kept_m=np.concatenate(self._kept) if self._kept else np.zeros((0, 3)),
            anchor_voxel_m=self.anchors.voxel_m,
            anchor_points_m=self.anchors.points_m,
            counts=self.counts,
        )

    def restore(self, state: RegistrationState) -> None:
        """Continue from ``state`` (from :meth:`state`, perhaps of another session): the same
        correction, sweep in progress and counts, exactly; ``last`` is cleared."""
        if not isinstance(state, RegistrationState):
            raise ValueError(f"state: expected a RegistrationState, got {type(state).__name__}")
        self.correction.restore(state)
        points = np.array(state.sweep_points_m, dtype=np.float64)
        self._parts = [points] if len(points) else []
        kept = np.array(state.sweep_kept_m, dtype=np.float64)
        self._kept = [kept] if len(kept) else []
        self.anchors = AnchorMap.from_points(state.anchor_points_m, voxel_m=state.anchor_voxel_m)
        self._sweep_start_t = state.sweep_start_s
        self._last_angle = state.last_angle_rad
        self._direction = state.direction
        self.counts = dict(state.counts)
        self.last = None

    def on_tilt(self, t_s: float, angle_rad: float) -> bool:
        """Take a measured head angle; True when it ends a sweep (the head turned back)."""
        ended = False
        if self._last_angle is not None:
            change = angle_rad - self._last_angle
            direction = 1 if change > 1e-6 else -1 if change < -1e-6 else 0
            if direction != 0:
                if self._direction != 0 and direction != self._direction:
                    ended = self._sweep_start_t is not None
                self._direction = direction
        if self._sweep_start_t is None:
            self._sweep_start_t = t_s
        self._last_angle = angle_rad
        return ended

    def on_points(self, points_m: np.ndarray, *, t_s: float | None = None) -> None:
        """World points of one frame of the sweep in progress (projected with the corrected poses):
        the scan that is matched. With the frame's time ``t_s`` [s], also kept in the
        :attr:`history` when one is kept (:meth:`keep_history`)."""
        if len(points_m):
            self._parts.append(np.asarray(points_m, dtype=np.float64))
            if self.history is not None and t_s is not None:
                self.history.on_frame(t_s, self._parts[-1])

    def on_kept(self, points_m: np.ndarray) -> None:
        """The points the map kept of one frame of the sweep in progress (its outlier filter
        passed them): anchored once the sweep has been registered, moved by its correction."""
        if len(points_m):
            self._kept.append(np.asarray(points_m, dtype=np.float64))

    def on_position(self, position_m: np.ndarray, *, t_s: float | None = None, yaw_rad: float | None = None) -> None:
        """The corrected vehicle position (grows the correction's covariance with the distance)
        and, with ``t_s`` [s] and ``yaw_rad`` (the corrected heading), the drift rate's motion
        (:meth:`FrameCorrection.drift`, when ``drift_rate_std_m_s`` is above 0)."""
        c = self.config
        if self.history is not None and t_s is not None:  # the correction this message was given
            self.history.on_odometry(
                t_s, position_m=position_m, t_m=self.correction.t_m, psi_rad=self.correction.psi_rad
            )
        self.correction.predict(
            position_m, drift_m_rt_m=c.drift_m_rt_m, heading_drift_rad_rt_m=math.radians(c.heading_drift_deg_rt_m)
        )
        if t_s is not None and yaw_rad is not None:
            self.correction.drift(
                t_s, yaw_rad, rate_std_m_s=c.drift_rate_std_m_s, rate_correlation_s=c.drift_rate_correlation_s
            )

    def on_sweep_end(self, t_s: float, *, pivot_m: np.ndarray) -> RegistrationResult:
        """Register the sweep that just ended against the anchors of the sweeps before it, fuse
        the correction, anchor this sweep's kept points (moved by the step it made), and start the
        next sweep."""
        t0 = time.perf_counter()
        start = self._sweep_start_t if self._sweep_start_t is not None else t_s
        parts, self._parts = self._parts, []
        kept, self._kept = self._kept, []
        self._sweep_start_t = t_s
        self.counts["sweeps"] += 1
        pivot = np.asarray(pivot_m, dtype=np.float64).reshape(3)
        self.correction.grow(
            t_s - start,
            drift_m_rt_s=self.config.drift_m_rt_s,
            heading_drift_rad_rt_s=math.radians(self.config.heading_drift_deg_rt_s),
        )
        result = self._register(t_s, start, parts, pivot)
        # anchored unless the sweep disagreed with the anchors (refused), or while the position is still well known
        if kept and (result.status != "refused" or self.correction.position_std_m <= self.config.anchor_sigma_m):
            self.anchors.add(_moved(np.concatenate(kept), pivot, result.step))
        if self.history is not None:
            self.history.end_sweep(start, t_s)
        result = result.with_duration(1e3 * (time.perf_counter() - t0))
        self.counts[result.status] += 1
        self.last = result
        return result

    def _register(self, t_s: float, start: float, parts: list[np.ndarray], pivot: np.ndarray) -> RegistrationResult:
        c = self.config
        base = {"t_s": t_s, "sweep_start_s": start, "pivot_m": pivot.copy()}
        scan = thin(np.concatenate(parts), voxel_m=c.voxel_m) if parts else np.zeros((0, 3))
        if len(scan) < c.min_scan_points:
            return self._result(
                base, "skipped", f"{len(scan)} scan points (< {c.min_scan_points})", scan_points=len(scan)
            )
        # the search reaches as far as the correction's own uncertainty says the pose may be off
        sigma_m = self.correction.position_std_m
        search = min(c.max_correspondence_m + c.gate_sigmas * sigma_m, MAX_SEARCH_FACTOR * c.max_correspondence_m)
        pad = search * np.array([1.0, 1.0, 1.0 / c.vertical_scale])
        lo, hi = scan.min(axis=0) - pad, scan.max(axis=0) + pad
        target = self.anchors.within(lo, hi)
        if len(target) < c.min_map_points:
            return self._result(
                base,
                "skipped",
                f"{len(target)} anchored map points near the scan (< {c.min_map_points})",
                scan_points=len(scan),
                map_points=len(target),
            )
        tree = cKDTree(target)
        zs = np.array([1.0, 1.0, c.vertical_scale])
        search_tree = tree if c.vertical_scale == 1.0 else cKDTree(target * zs)
        # normals only where a match can be made: map points near enough to a scan point
        near, _ = cKDTree(scan * zs).query(target * zs, k=1, distance_upper_bound=1.5 * search)
        normals = estimate_normals(target, tree, only=np.isfinite(near))
        match = register_scan(
            scan,
            target,
            normals,
            tree=search_tree,
            pivot_m=pivot,
            max_correspondence_m=c.max_correspondence_m,
            max_iterations=c.max_iterations,
            start_correspondence_m=search,
            vertical_scale=c.vertical_scale,
            min_eigenvalue=c.min_eigenvalue,
        )
        radius = float(np.sqrt(np.mean(np.sum((scan[:, :2] - pivot[:2]) ** 2, axis=1))))
        projected, kept, eig, reach = constrained_part(
            match.delta, match.information, matched=match.matched, radius_m=radius, min_eigenvalue=c.min_eigenvalue
        )
        fields = {
            "scan_points": len(scan),
            "map_points": len(target),
            "fitness": match.fitness,
            "rmse_m": match.rmse_m,
            "iterations": match.iterations,
            "measured": match.delta.copy(),
            "eigenvalues": eig,
            "constrained": tuple(name for name, r in zip(DIRECTIONS, reach, strict=True) if r),
        }
        if match.overlapping < c.min_scan_points:
            return self._result(
                base,
                "skipped",
                f"{match.overlapping} scan points over the map (< {c.min_scan_points}): new ground",
                **fields,
            )
        if match.fitness < c.min_fitness:
            return self._result(base, "refused", f"fitness {match.fitness:.2f} < {c.min_fitness}", **fields)
        if not reach.any():
            return self._result(base, "degenerate", "the geometry constrains none of x, y, heading", **fields)
        shift = float(np.hypot(projected[0], projected[1]))
        turn = math.degrees(abs(projected[2]))
        gate_m = c.gate_m + c.gate_sigmas * sigma_m
        gate_deg = c.gate_deg + c.gate_sigmas * math.degrees(
            math.sqrt(max(float(self.correction.covariance[2, 2]), 0.0))
        )
        if shift > gate_m or turn > gate_deg:
            return self._result(
                base,
                "refused",
                f"disagrees with odometry by {shift:.2f} m, {turn:.2f} deg (gate {gate_m:.2f} m, {gate_deg:.2f} deg)",
                **fields,
            )
        sigma2 = max(match.rmse_m, 0.25 * c.voxel_m) ** 2
        information = kept / sigma2 * min(1.0, INDEPENDENT_POINTS / max(match.matched, 1))
        information = floored_information(information, radius_m=radius, floor_m=c.min_std_m)
        d2 = self.correction.mahalanobis2(projected, information)
        if d2 > c.gate_chi2:
            return self._result(
                base,
                "refused",
                f"unlikely given the drift since the last registration: Mahalanobis^2 {d2:.1f} > {c.gate_chi2} "
                f"({shift:.2f} m, {turn:.2f} deg)",
                **fields,
            )
        step = self.correction.step_for(projected, information)
        rate_step = self.correction.rate_step_for(projected, information)
        self.correction.fuse(step, information, pivot_m=pivot, rate_step=rate_step)
        free = [name for name, r in zip(DIRECTIONS, reach, strict=True) if not r]
        reason = "corrected" + (f"; free along {', '.join(free)}" if free else "")
        return self._result(base, "accepted", reason, step=step, **fields)

    def _result(
        self, base: dict[str, Any], status: RegistrationStatus, reason: str, **fields: Any
    ) -> RegistrationResult:
        return RegistrationResult(
            status=status,
            reason=reason,
            offset_m=self.correction.t_m.copy(),
            offset_rad=self.correction.psi_rad,
            **base,
            **fields,
        )
