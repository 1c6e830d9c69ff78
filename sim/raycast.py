"""The sonar's ray casts: PyBullet's ``rayTestBatch`` (the reference) and Intel Embree through open3d.

Both answer the same question for a fan of rays from one origin: the first hit of each ray within
the range, as a :class:`RayHits` of per-ray body id (PyBullet's unique id, -1 for no hit), hit
fraction (distance / range, 1.0 for no hit) and unit surface normal in W (zeros for no hit).

- :func:`cast_pybullet`: ``pybullet.rayTestBatch`` on a PyBullet client, in chunks of at most
  :data:`MAX_RAYS_PER_BATCH` rays. Bullet (double precision) intersects a triangle mesh exactly
  (``btTriangleRaycastCallback``) and reports the triangle's normal turned to face the ray's
  origin, whichever way the triangle is wound (checked: a ray from inside a box meshed with
  outward triangles gets the inward normal of the face it leaves by).
- :class:`EmbreeScene`: open3d's ``o3d.t.geometry.RaycastingScene`` (Embree, float32) on the same
  triangles, given in W per body (:class:`MeshSet`). Embree's geometry id is mapped back to the
  PyBullet body id, so everything keyed by body (reflectivity) is unchanged. The normal is the hit
  triangle's, computed once in float64 from the vertices (``(v1 - v0) x (v2 - v0)``, as Bullet
  does) and turned to face the ray's origin as Bullet turns it. Distances are Embree's float32
  ``t_hit``: within ~1e-6 of the range of Bullet's, far below one range bin. open3d's
  ``cast_rays`` takes only the rays and a thread count (no far limit, no choice of outputs: it
  always fills the distance, both ids, the barycentric coordinates and its own normal); the rays
  are filled and its answer read by ``sim/raycast.c`` in one pass each (``native=True``, the
  default), the same :class:`RayHits` bit for bit as the numpy path (about 0.5 ms less a ping).

A ray that meets an edge shared by two triangles may be given either triangle by either backend
(same distance, the other facet's normal), and where two bodies touch (a pillar standing on the
floor) either body; tests/sim/test_raycast.py counts those rays on every shipped scenario.

:class:`MeshSet` holds one world's triangles (``World.meshes``) and builds its one Embree scene
when first asked after a change (a body added or removed), so a world that changes is cast
against as it is now.
"""

from __future__ import annotations

import ctypes
import itertools
import logging
import math
from collections.abc import Mapping
from operator import itemgetter
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
import pybullet

from core.native import CompiledPart, load_c_function

__all__ = [
    "MAX_RAYS_PER_BATCH",
    "BodyMesh",
    "EmbreeScene",
    "MeshSet",
    "RayHits",
    "cast_pybullet",
    "mesh_in_world",
    "native_error",
    "prepare_native",
]

MAX_RAYS_PER_BATCH = 16383
"""rayTestBatch's limit per call: exactly 16384 rays given as numpy silently return nothing."""


class RayHits(NamedTuple):
    """The first hit of each of ``n`` rays."""

    body: np.ndarray
    """(n,) int64: PyBullet body unique id, -1 where the ray hit nothing within range."""
    fraction: np.ndarray
    """(n,) float64: hit distance / range, 1.0 where nothing was hit."""
    normal: np.ndarray
    """(n, 3) float64: the hit surface's unit normal in W, facing the ray's origin (zeros: no hit)."""


class BodyMesh(NamedTuple):
    """One body's triangles in W."""

    vertices_m: np.ndarray
    """(N, 3) float64, world frame W [m]."""
    triangles: np.ndarray
    """(M, 3) int64 vertex indices."""


_BODY, _FRACTION, _NORMAL = itemgetter(0), itemgetter(2), itemgetter(4)  # fields of a rayTestBatch hit


def cast_pybullet(client_id: int, origins_m: np.ndarray, targets_m: np.ndarray, *, threads: int = 1) -> RayHits:
    """``pybullet.rayTestBatch`` from ``origins_m`` to ``targets_m`` ((n, 3) float64, W [m]) on PyBullet
    client ``client_id``, in chunks of :data:`MAX_RAYS_PER_BATCH`; ``threads`` is its ``numThreads``
    (0: Bullet decides). The fraction is along each origin -> target segment."""
    n_rays = int(origins_m.shape[0])
    body = np.empty(n_rays, dtype=np.int64)
    frac = np.empty(n_rays, dtype=np.float64)
    normal = np.empty(n_rays * 3, dtype=np.float64)
    for lo in range(0, n_rays, MAX_RAYS_PER_BATCH):
        hi = min(lo + MAX_RAYS_PER_BATCH, n_rays)
        hits = pybullet.rayTestBatch(
            origins_m[lo:hi], targets_m[lo:hi], numThreads=int(threads), physicsClientId=int(client_id)
        )
        if len(hits) != hi - lo:
            raise RuntimeError(f"rayTestBatch returned {len(hits)} results for {hi - lo} rays")
        body[lo:hi] = np.fromiter(map(_BODY, hits), dtype=np.int64, count=hi - lo)
        frac[lo:hi] = np.fromiter(map(_FRACTION, hits), dtype=np.float64, count=hi - lo)
        normal[3 * lo : 3 * hi] = np.fromiter(
            itertools.chain.from_iterable(map(_NORMAL, hits)), dtype=np.float64, count=3 * (hi - lo)
        )
    return RayHits(body, frac, normal.reshape(-1, 3))


def mesh_in_world(client_id: int, body_id: int, vertices, triangles) -> BodyMesh:
    """The triangles a PyBullet body was built from (``vertices`` in the body's frame, as given
    to ``createCollisionShape``), placed in W by the body's pose as PyBullet holds it."""
    position, quat_xyzw = pybullet.getBasePositionAndOrientation(int(body_id), physicsClientId=int(client_id))
    rot = np.array(pybullet.getMatrixFromQuaternion(quat_xyzw), dtype=np.float64).reshape(3, 3)
    local = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    return BodyMesh(local @ rot.T + np.asarray(position, dtype=np.float64), np.asarray(triangles).reshape(-1, 3))


# ------------------------------------------------------------------ the compiled rays and hits (raycast.c)

_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[_Kernels] = CompiledPart(
    lambda: _load_native(),
    fallback="raycast: the Embree scene's hits run their numpy path (slower)",
    logger=_log,
)
_I = ctypes.c_longlong
_D = ctypes.c_double
_P = ctypes.c_void_p


class _Kernels(NamedTuple):
    rays: Any
    hits: Any


def native_error() -> str | None:
    """Why the compiled rays and hits of :class:`EmbreeScene` are not in use (None while they
    are, or before they were first needed)."""
    return _NATIVE.error


def prepare_native() -> str | None:
    """Build (or load from the cache) the compiled rays and hits now; returns :func:`native_error`."""
    return _NATIVE.prepare()


def _native_kernels() -> _Kernels | None:
    return _NATIVE.get()


def _load_native() -> _Kernels:
    def load(symbol: str, restype: Any, argtypes: list[Any]) -> Any:
        return load_c_function(
            package="sim",
            source="raycast.c",
            library="tiltscan_raycast",
            symbol=symbol,
            restype=restype,
            argtypes=argtypes,
        )

    return _Kernels(
        rays=load("ts_embree_rays", None, [_I, _P, _P, _P]),
        hits=load("ts_embree_hits", _I, [_I, _P, _P, _P, _D, _I, _P, _P, _P, _P, _P, _P, _P]),
    )


class EmbreeScene:
    """One Embree scene (open3d ``RaycastingScene``) of a set of bodies' triangles in W.

    ``bodies`` maps PyBullet body id -> :class:`BodyMesh`. The scene is built here, at once.
    ``native`` (default) fills the rays and reads open3d's answer compiled (``sim/raycast.c``,
    built at first use by :mod:`core.native`): the same :class:`RayHits` bit for bit as the numpy
    path, which runs without a C compiler (:func:`native_error` says why) or with ``native=False``.
    """

    def __init__(self, bodies: Mapping[int, BodyMesh], *, native: bool = True) -> None:
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        import open3d as o3d  # ~0.5 s to import: only when an Embree scene is wanted

        self._kernels = _native_kernels() if native else None

        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        body_of_geometry: list[int] = []
        first_triangle: list[int] = []
        normals: list[np.ndarray] = []
        count = 0
        for body, mesh in bodies.items():
            vertices = np.ascontiguousarray(mesh.vertices_m, dtype=np.float32)
            triangles = np.ascontiguousarray(mesh.triangles, dtype=np.uint32)
            geometry = self._scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
            if geometry != len(body_of_geometry):
                raise RuntimeError(
                    f"open3d gave geometry id {geometry} to body {body}, expected {len(body_of_geometry)}"
                )
            body_of_geometry.append(int(body))
            first_triangle.append(count)
            v = np.asarray(mesh.vertices_m, dtype=np.float64)
            t = np.asarray(mesh.triangles, dtype=np.int64)
            n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
            length = np.linalg.norm(n, axis=1, keepdims=True)
            normals.append(np.divide(n, length, out=np.zeros_like(n), where=length > 0.0))
            count += t.shape[0]
        # Index -1 (the last entry) stands for "no hit": body -1, normal 0.
        self._body_of_geometry = np.array([*body_of_geometry, -1], dtype=np.int64)
        self._first_triangle = np.array([*first_triangle, count], dtype=np.int64)
        self._normals = np.concatenate([*normals, np.zeros((1, 3))]) if normals else np.zeros((1, 3))
        self._rays = np.empty((0, 6), dtype=np.float32)
        self._rays_address: tuple[np.ndarray | None, int] = (None, 0)
        self._tables_at = (
            self._first_triangle.ctypes.data,
            self._normals.ctypes.data,
            self._body_of_geometry.ctypes.data,
        )
        self.triangles = count

    @property
    def bodies(self) -> tuple[int, ...]:
        """The body ids in the scene, in geometry id order."""
        return tuple(int(b) for b in self._body_of_geometry[:-1])

    @property
    def native(self) -> bool:
        """True when the compiled rays and hits run (False: the numpy path)."""
        return self._kernels is not None

    def cast(self, origin_m, directions: np.ndarray, range_m: float, *, threads: int = 1) -> RayHits:
        """First hits of the rays from ``origin_m`` ((3,), W [m]) along the unit ``directions``
        ((n, 3), W) within ``range_m`` [m]; ``threads`` for Embree (0: all cores). Embree's float32
        distance is compared with the range in float32."""
        range_m = float(range_m)
        if not math.isfinite(range_m) or range_m <= 0.0:
            raise ValueError(f"range_m: must be finite and > 0, got {range_m}")
        directions = np.asarray(directions)
        if directions.ndim != 2 or directions.shape[1] != 3 or np.shape(origin_m) != (3,):
            raise ValueError(
                f"directions: expected (n, 3) and origin_m (3,), got {directions.shape}, {np.shape(origin_m)}"
            )
        n_rays = int(directions.shape[0])
        if self._rays.shape[0] != n_rays:
            self._rays = np.empty((n_rays, 6), dtype=np.float32)
        rays = self._rays
        if self._kernels is not None:
            directions = np.ascontiguousarray(directions, dtype=np.float64)
            origin = np.ascontiguousarray(origin_m, dtype=np.float64)
            self._kernels.rays(n_rays, origin.ctypes.data, directions.ctypes.data, self._rays_at())
        else:
            rays[:, :3] = origin_m
            rays[:, 3:] = directions
        answer = self._scene.cast_rays(self._o3c.Tensor.from_numpy(rays), nthreads=int(threads))
        hits = self._hits_native if self._kernels is not None else self._hits
        return hits(
            answer["t_hit"].numpy(),
            answer["geometry_ids"].numpy(),
            answer["primitive_ids"].numpy(),
            directions,
            range_m,
        )

    def _rays_at(self) -> int:
        """The address of the rays' buffer (``ndarray.ctypes.data`` costs microseconds)."""
        if self._rays_address[0] is not self._rays:
            self._rays_address = (self._rays, self._rays.ctypes.data)
        return self._rays_address[1]

    def _hits(self, t_hit, geometry_ids, primitive_ids, directions: np.ndarray, range_m: float) -> RayHits:
        """The numpy path from open3d's answer (float32 ``t_hit``, uint32 geometry and primitive
        ids) to the :class:`RayHits` of rays along ``directions``."""
        miss = ~(t_hit <= range_m)  # inf (no hit) and hits beyond the range
        geometry = geometry_ids.astype(np.int64)
        geometry[miss] = -1
        triangle = self._first_triangle[geometry]
        triangle += primitive_ids
        triangle[miss] = -1
        normal = np.take(self._normals, triangle, axis=0)
        # Bullet's convention: the normal faces the ray's origin (n . d < 0), whatever the winding.
        flip = np.einsum("ij,ij->i", normal, directions) > 0.0
        np.negative(normal, out=normal, where=flip[:, None])
        fraction = t_hit.astype(np.float64)
        fraction /= range_m
        fraction[miss] = 1.0
        return RayHits(self._body_of_geometry[geometry], fraction, normal)

    def _hits_native(self, t_hit, geometry_ids, primitive_ids, directions: np.ndarray, range_m: float) -> RayHits:
        """:meth:`_hits` by ``ts_embree_hits``."""
        assert self._kernels is not None
        t_hit = np.ascontiguousarray(t_hit, dtype=np.float32)
        geometry = np.ascontiguousarray(geometry_ids, dtype=np.uint32)
        primitive = np.ascontiguousarray(primitive_ids, dtype=np.uint32)
        directions = np.ascontiguousarray(directions, dtype=np.float64)
        n_rays = int(t_hit.shape[0])
        if geometry.shape != (n_rays,) or primitive.shape != (n_rays,) or directions.shape != (n_rays, 3):
            raise ValueError("the answer's t_hit, geometry_ids, primitive_ids and the directions must be of one length")
        body = np.empty(n_rays, dtype=np.int64)
        fraction = np.empty(n_rays)
        normal = np.empty((n_rays, 3))
        tables = self._tables_at
        rc = self._kernels.hits(
            n_rays,
            t_hit.ctypes.data,
            geometry.ctypes.data,
            primitive.ctypes.data,
            range_m,
            self._body_of_geometry.size - 1,
            *tables,
            directions.ctypes.data,
            body.ctypes.data,
            fraction.ctypes.data,
            normal.ctypes.data,
        )
        if rc != 0:
            raise RuntimeError("open3d's cast_rays named a geometry or triangle that is not in the scene")
        return RayHits(body, fraction, normal)


class MeshSet:
    """The triangles of one world's bodies in W, by PyBullet body id, and their Embree scene.

    :meth:`scene` builds the scene the first time it is asked for after a change (:meth:`add`,
    :meth:`remove`) and returns the same scene until the next one; ``version`` counts changes.
    """

    def __init__(self) -> None:
        self._bodies: dict[int, BodyMesh] = {}
        self._version = 0
        self._scene: EmbreeScene | None = None
        self._scene_version = -1

    @property
    def version(self) -> int:
        """How many times the set has changed."""
        return self._version

    @property
    def bodies(self) -> Mapping[int, BodyMesh]:
        """Read-only view: body id -> :class:`BodyMesh`."""
        return MappingProxyType(self._bodies)

    def __len__(self) -> int:
        return len(self._bodies)

    def __contains__(self, body_id: object) -> bool:
        return body_id in self._bodies

    def add(self, body_id: int, mesh: BodyMesh) -> None:
        """Add body ``body_id``'s triangles (in W); a body id already present is refused."""
        if isinstance(body_id, bool) or not isinstance(body_id, (int, np.integer)) or body_id < 0:
            raise ValueError(f"body_id: expected a PyBullet body id >= 0, got {body_id!r}")
        body_id = int(body_id)
        if body_id in self._bodies:
            raise ValueError(f"body_id: body {body_id} already has a mesh")
        vertices = np.array(mesh.vertices_m, dtype=np.float64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or vertices.shape[0] < 3:
            raise ValueError(f"body {body_id}: vertices_m must be (N >= 3, 3), got shape {vertices.shape}")
        if not np.all(np.isfinite(vertices)):
            raise ValueError(f"body {body_id}: vertices_m must be finite")
        triangles = np.asarray(mesh.triangles)
        if triangles.ndim != 2 or triangles.shape[1] != 3 or triangles.shape[0] < 1:
            raise ValueError(f"body {body_id}: triangles must be (M >= 1, 3), got shape {triangles.shape}")
        if not np.issubdtype(triangles.dtype, np.integer):
            raise ValueError(f"body {body_id}: triangles must be integer indices, got dtype {triangles.dtype}")
        if triangles.min() < 0 or triangles.max() >= vertices.shape[0]:
            raise ValueError(
                f"body {body_id}: triangle indices must be in 0..{vertices.shape[0] - 1}, "
                f"got {triangles.min()}..{triangles.max()}"
            )
        self._bodies[body_id] = BodyMesh(vertices, triangles.astype(np.int64))
        self._version += 1

    def remove(self, body_id: int) -> None:
        """Drop body ``body_id``'s triangles (KeyError if it has none)."""
        del self._bodies[int(body_id)]
        self._version += 1

    def release_scene(self) -> None:
        """Drop the Embree scene (and its Embree device); the next :meth:`scene` builds it again."""
        self._scene = None
        self._scene_version = -1

    def scene(self) -> EmbreeScene:
        """The Embree scene of the bodies as they are now (built again after each change)."""
        if self._scene is None or self._scene_version != self._version:
            self._scene = EmbreeScene(self._bodies)
            self._scene_version = self._version
        return self._scene
