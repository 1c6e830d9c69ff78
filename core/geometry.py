"""Rotations and frame transforms: the only place they live in tiltscan.

Quaternions are (w, x, y, z) and rotate child-frame vectors into the parent frame. Euler angles
are roll phi, pitch theta, yaw psi in the Z-Y-X order of the paper's eq. 8 (R = Rz Ry Rx), which is
also Fossen's convention for eq. 14. Frames are those of docs/architecture.md (W z-up, B and S x forward,
y left, z up); the pan-tilt head turns S about the body y axis, and a tilt angle > 0 looks up,
so the head's rotation is R_y(-tilt).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "compose",
    "euler_to_matrix",
    "matrix_to_euler",
    "matrix_to_quat",
    "quat_conjugate",
    "quat_from_axis_angle",
    "quat_from_euler",
    "quat_multiply",
    "quat_normalize",
    "quat_to_euler",
    "quat_to_matrix",
    "rot_x",
    "rot_y",
    "rot_z",
    "sonar_pose",
    "tilt_quaternion",
    "transform_points",
    "wrap_angle",
]


def _quat(q, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected shape (..., 4), got {q.shape}")
    return q


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion(s) with w >= 0 (the same rotation, one canonical sign)."""
    q = _quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0) or not np.all(np.isfinite(n)):
        raise ValueError("q: zero or non-finite quaternion cannot be normalised")
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a (x) b: rotate by b first, then by a."""
    a, b = _quat(a, "a"), _quat(b, "b")
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q) -> np.ndarray:
    """The inverse rotation of a unit quaternion."""
    q = _quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion: the paper's eq. 3, element for element."""
    q = _quat(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = w * w + x * x - y * y - z * z
    m[..., 0, 1] = 2.0 * (x * y - w * z)
    m[..., 0, 2] = 2.0 * (x * z + w * y)
    m[..., 1, 0] = 2.0 * (x * y + w * z)
    m[..., 1, 1] = w * w - x * x + y * y - z * z
    m[..., 1, 2] = 2.0 * (y * z - w * x)
    m[..., 2, 0] = 2.0 * (x * z - w * y)
    m[..., 2, 1] = 2.0 * (y * z + w * x)
    m[..., 2, 2] = w * w - x * x - y * y + z * z
    return m


def matrix_to_quat(m) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, stable for all angles)."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"m: expected shape (..., 3, 3), got {m.shape}")
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        diag = (tr, r[0, 0], r[1, 1], r[2, 2])
        k = int(np.argmax(diag))
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
        out[i] = q
    return quat_normalize(out).reshape((*m.shape[:-2], 4))


def rot_x(phi):
    """Eq. 9, R_x(phi)."""
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(theta):
    """Eq. 9, R_y(theta)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(psi):
    """Eq. 9, R_z(psi)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_matrix(phi: float, theta: float, psi: float) -> np.ndarray:
    """Eq. 8: R = R_z(psi) R_y(theta) R_x(phi) (roll, pitch, yaw in rad)."""
    return rot_z(psi) @ rot_y(theta) @ rot_x(phi)


def matrix_to_euler(m) -> np.ndarray:
    """(phi, theta, psi) in rad of a rotation matrix, inverse of :func:`euler_to_matrix`;
    theta in [-pi/2, pi/2]."""
    m = np.asarray(m, dtype=np.float64)
    theta = -np.arcsin(np.clip(m[..., 2, 0], -1.0, 1.0))
    phi = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    psi = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([phi, theta, psi], axis=-1)


def quat_from_euler(phi, theta, psi) -> np.ndarray:
    """Unit quaternion of R_z(psi) R_y(theta) R_x(phi); broadcasts over array inputs."""
    phi, theta, psi = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (phi, theta, psi)))
    cr, sr = np.cos(phi / 2), np.sin(phi / 2)
    cp, sp = np.cos(theta / 2), np.sin(theta / 2)
    cy, sy = np.cos(psi / 2), np.sin(psi / 2)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def quat_to_euler(q) -> np.ndarray:
    """(phi, theta, psi) in rad of a unit quaternion (Z-Y-X)."""
    return matrix_to_euler(quat_to_matrix(q))


def quat_from_axis_angle(axis, angle_rad: float) -> np.ndarray:
    """Unit quaternion of a rotation by ``angle_rad`` about ``axis`` (any non-zero length)."""
    axis = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(axis)
    if axis.shape != (3,) or n == 0.0:
        raise ValueError(f"axis: expected a non-zero 3-vector, got {axis!r}")
    half = 0.5 * float(angle_rad)
    return quat_normalize(np.concatenate([[np.cos(half)], np.sin(half) * axis / n]))


def transform_points(points, position_m, quaternion_wxyz) -> np.ndarray:
    """Eq. 7: p_parent = R(q) p_child + t, for points of shape (N, 3)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    return points @ quat_to_matrix(quaternion_wxyz).T + np.asarray(position_m, dtype=np.float64)


def compose(position_a, quat_a, position_b, quat_b) -> tuple[np.ndarray, np.ndarray]:
    """Pose a (x) b: frame b given in frame a, a given in the parent; returns b in the parent.

    Eq. 1: p = p_a + R_a p_b, and eq. 2: q = q_a (x) q_b.
    """
    p = np.asarray(position_a, dtype=np.float64) + quat_to_matrix(quat_a) @ np.asarray(position_b, dtype=np.float64)
    return p, quat_normalize(quat_multiply(quat_a, quat_b))


def tilt_quaternion(tilt_rad: float) -> np.ndarray:
    """Rotation of the sonar frame S relative to the head's mount: R_y(-tilt), so tilt > 0 looks up."""
    return quat_from_axis_angle([0.0, 1.0, 0.0], -float(tilt_rad))


def sonar_pose(base_position_m, base_quat_wxyz, tilt_rad: float, *, mount_m, offset_m=(0.0, 0.0, 0.0)):
    """The sonar's pose in W (eq. 1-2) from the base pose and the head's tilt.

    ``mount_m`` is the tilt axis' position in B; ``offset_m`` is the sonar's position relative to
    the tilt axis in the head frame (it swings with the head). Returns (position_m, quat_wxyz).
    """
    q_head = tilt_quaternion(tilt_rad)
    head_to_sonar = quat_to_matrix(q_head) @ np.asarray(offset_m, dtype=np.float64)
    t_base_sonar = np.asarray(mount_m, dtype=np.float64) + head_to_sonar
    return compose(base_position_m, base_quat_wxyz, t_base_sonar, q_head)


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
