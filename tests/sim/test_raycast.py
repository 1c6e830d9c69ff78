"""The two ray-cast backends (sim/raycast.py): Embree gives PyBullet's hits on every shipped
scenario (body, distance to float32, normal and its sign), the same pings, a scene rebuilt when the
world changes, mesh files seen alike."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pybullet
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import RaycastConfig
from core.geometry import quat_from_euler, quat_to_matrix, sonar_pose
from core.types import SonarFrame, SonarSpec
from sim.raycast import BodyMesh, MeshSet, cast_pybullet, mesh_in_world
from sim.scenario import Obstacle, list_scenarios, load_scenario
from sim.sonar import SonarRaycaster
from sim.world import World, _box_mesh

TILTS_DEG = (-30.0, -20.0, -10.0, 0.0, 5.0)
DISTANCE_TOL = 1e-5  # of the range: float32 t_hit against Bullet's doubles
NORMAL_TOL = 1e-4
EDGE_SHARE = 1e-4  # rays on an edge (two facets, two touching bodies, a silhouette) may differ: < 0.01 %
N_EDGE_MAX = 25  # and few in absolute terms (of 0.5 .. 1 million rays per scenario; 7 at most measured)


def raycaster(world: World, config: RaycastConfig, backend: str, *, spec, seed: int = 0, **kw) -> SonarRaycaster:
    return SonarRaycaster(
        world.client,
        spec=spec,
        config=dataclasses.replace(config, backend=backend),
        reflectivity=world.reflectivity,
        default_reflectivity=config.reflectivity,
        fan_height_px=256,
        seed=seed,
        meshes=world.meshes,
        **kw,
    )


def scenario_poses(scenario, world: World, *, random_positions: int = 3):
    """The start, every waypoint and scan station, and a few seeded positions in open water
    (>= 0.6 m clear of every body); at the start heading and turned 90 deg left and 135 deg right."""
    positions = [scenario.start_m, *scenario.waypoints_m, *scenario.scan_stations_m]
    rng = np.random.default_rng(7)
    sx, sy, _ = scenario.world_size_m
    found = 0
    while found < random_positions:
        p = (
            rng.uniform(-0.45 * sx, 0.45 * sx),
            rng.uniform(-0.45 * sy, 0.45 * sy),
            -rng.uniform(0.8, 0.9 * scenario.floor_depth_m),
        )
        if world.clearance_m(p, (1.0, 0.0, 0.0, 0.0), include_floor=True) > 0.6:
            positions.append(p)
            found += 1
    headings = [math.radians(scenario.start_yaw_deg + d) for d in (0.0, 90.0, -135.0)]
    return [(np.asarray(p, dtype=float), quat_from_euler(0.0, 0.0, yaw)) for p in positions for yaw in headings]


def edge_distance_m(mesh: BodyMesh, point) -> tuple[float, float]:
    """Distance from ``point`` to the nearest triangle edge of ``mesh``, and the mesh's longest edge."""
    v, t = mesh.vertices_m, mesh.triangles
    a = v[t].reshape(-1, 3)  # each triangle's 3 vertices, edge k from vertex k to vertex k+1
    b = v[np.roll(t, -1, axis=1)].reshape(-1, 3)
    ab = b - a
    s = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.linalg.norm(a + s[:, None] * ab - point, axis=1).min()), float(np.linalg.norm(ab, axis=1).max())


def compare(a, b, range_m: float) -> dict:
    """Per-ray agreement of two RayHits."""
    same_body = a.body == b.body
    hit = a.body >= 0
    dr = np.abs(a.fraction - b.fraction) * range_m
    dn = np.abs(a.normal - b.normal).max(axis=1)
    agree = same_body & (~hit | ((dr <= DISTANCE_TOL * range_m) & (dn <= NORMAL_TOL)))
    return {
        "rays": int(a.body.size),
        "hits": int(hit.sum()),
        "differ": int((~agree).sum()),
        "body_differs": int((~same_body).sum()),
        "max_dr_agreeing": float(dr[agree & hit].max(initial=0.0)),
        "max_dn_agreeing": float(dn[agree & hit].max(initial=0.0)),
        "agree": agree,
    }


def differences(a, b, directions, origin, meshes: MeshSet, range_m: float) -> dict:
    """How two backends' hits of the same rays differ. ``worst_dr`` / ``worst_dn``: the largest
    distance and normal differences over the rays that agree; ``grazing``: rays with the same body
    and normal whose distances differ by more than the tolerance but whose offset across the
    surface (dr * |n . d|) is within it; ``edges``: for each other ray, (the distance from the
    nearer of the two hit points to an edge of its body, the edge band allowed there)."""
    hit = a.body >= 0
    dr = np.abs(a.fraction - b.fraction) * range_m
    dn = np.abs(a.normal - b.normal).max(axis=1)
    agree = (a.body == b.body) & (~hit | ((dr <= DISTANCE_TOL * range_m) & (dn <= NORMAL_TOL)))
    cos = np.abs(np.einsum("ij,ij->i", a.normal, directions))
    grazing = ~agree & (a.body == b.body) & hit & (dn <= NORMAL_TOL) & (dr * cos <= DISTANCE_TOL * range_m)
    edges = []
    for i in np.flatnonzero(~agree & ~grazing):
        near = []
        for h in (a, b):
            if h.body[i] >= 0:
                point = origin + directions[i] * h.fraction[i] * range_m
                gap, longest = edge_distance_m(meshes.bodies[int(h.body[i])], point)
                near.append((gap, 1e-4 * longest + DISTANCE_TOL * range_m))
        edges.append(min(near))
    return {
        "worst_dr": float(dr[agree & hit].max(initial=0.0)),
        "worst_dn": float(dn[agree & hit].max(initial=0.0)),
        "grazing": int(grazing.sum()),
        "edges": edges,
    }


@pytest.mark.parametrize(("name", "seed"), [*((n, None) for n in list_scenarios()), ("random", 5)])
def test_embree_gives_pybullets_hits_on_every_shipped_scenario(name, seed):
    """Every ray of pings from several poses per scenario (start, waypoints, stations, three
    seeded positions in open water; three headings; tilts -30 .. 5 deg): same body, distance
    within 1e-5 of the range, normal within 1e-4 and facing the ray's origin in both. The few
    rays that differ (fewer than 0.01 %) are of two kinds, both legitimate:
    - grazing a surface (same body and normal): float32's error in the ray moves the hit along
      the surface by ~1/cos(incidence); its offset across the surface, dr * |n . d|, is still
      within 1e-5 of the range;
    - meeting an edge (of two facets, of two touching bodies, or a silhouette): one backend's hit
      lies within Bullet's edge tolerance of an edge of its body (btTriangleRaycastCallback takes
      points up to ~1e-4 of a triangle's size outside it), where either side is a right answer."""
    scenario = load_scenario(name, seed=seed)
    # The caps below were measured with 16 rays a beam (0.5 .. 1 million rays a scenario); the
    # parity is ray by ray, whatever their number, so the workload stays that one.
    config = scenario.config().updated({"raycast": {"elevation_rays": 16}})
    world = World(scenario, config)
    try:
        spec = config.sonar.spec()
        r_max = spec.range_max_m
        bullet = raycaster(world, config.raycast, "pybullet", spec=spec)
        embree = raycaster(world, config.raycast, "embree", spec=spec)
        mount, offset = np.asarray(config.pantilt.mount_m), np.asarray(config.pantilt.offset_m)
        rays = hits = grazed = 0
        differ: list[tuple[float, float]] = []  # (distance to the nearest edge, allowed) per differing ray
        worst_dr = worst_dn = 0.0
        for position, quat in scenario_poses(scenario, world):
            for tilt in TILTS_DEG:
                p, q = sonar_pose(position, quat, math.radians(tilt), mount_m=mount, offset_m=offset)
                a, b = bullet.cast_rays(p, q), embree.cast_rays(p, q)
                d = bullet.ray_directions_s @ quat_to_matrix(q).T
                # Bullet's sign convention, kept by Embree: every normal faces the ray's origin.
                for h in (a, b):
                    assert np.all(np.einsum("ij,ij->i", h.normal, d)[h.body >= 0] < 0.0)
                    assert np.all(h.normal[h.body < 0] == 0.0) and np.all(h.fraction[h.body < 0] == 1.0)
                rays += a.body.size
                hits += int((a.body >= 0).sum())
                diff = differences(a, b, d, p, world.meshes, r_max)
                worst_dr, worst_dn = max(worst_dr, diff["worst_dr"]), max(worst_dn, diff["worst_dn"])
                grazed += diff["grazing"]
                differ += diff["edges"]
        print(f"{name} seed {seed}: {rays} rays, {hits} hits, {grazed} grazing, {len(differ)} on an edge {differ}")
        assert hits > 0.2 * rays
        assert worst_dr <= DISTANCE_TOL * r_max and worst_dn <= NORMAL_TOL
        assert grazed + len(differ) <= min(EDGE_SHARE * rays, N_EDGE_MAX)
        assert all(gap <= allowed for gap, allowed in differ), differ
    finally:
        world.close()


@pytest.mark.parametrize("name", list_scenarios())
def test_a_ping_is_the_same_image_with_either_backend(name):
    """Full pings (speckle and background noise on, the same seed) from the start and tilts
    -30 .. 5 deg: the polar images agree within 1 grey level on all but a few pixels."""
    scenario = load_scenario(name)
    config = scenario.config()
    world = World(scenario, config)
    try:
        spec = config.sonar.spec()
        bullet = raycaster(world, config.raycast, "pybullet", spec=spec, seed=11)
        embree = raycaster(world, config.raycast, "embree", spec=spec, seed=11)
        mount, offset = np.asarray(config.pantilt.mount_m), np.asarray(config.pantilt.offset_m)
        position = np.asarray(scenario.start_m, dtype=float)
        quat = quat_from_euler(0.0, 0.0, math.radians(scenario.start_yaw_deg))
        pixels = off = worst = seen = 0
        for tilt in TILTS_DEG:
            p, q = sonar_pose(position, quat, math.radians(tilt), mount_m=mount, offset_m=offset)
            (polar_a, fan_a), (polar_b, fan_b) = bullet.ping(p, q), embree.ping(p, q)
            diff = np.abs(polar_a.astype(np.int16) - polar_b.astype(np.int16))
            pixels += diff.size
            off += int((diff > 1).sum())
            worst = max(worst, int(diff.max()))
            seen = max(seen, int(polar_a.max()))
            assert np.mean(np.abs(fan_a.astype(np.int16) - fan_b.astype(np.int16)) <= 1) >= 0.999
        print(f"{name}: {pixels} pixels, {off} differ by more than 1 grey level, at most {worst}")
        assert seen > 200 and off <= 1e-4 * pixels
    finally:
        world.close()


# ---------------------------------------------------------------------------------------------
# Small worlds built by hand: one PyBullet client and the MeshSet of the same triangles.


@pytest.fixture
def client():
    cid = pybullet.connect(pybullet.DIRECT)
    yield cid
    pybullet.disconnect(cid)


def add_mesh_body(cid: int, meshes: MeshSet, vertices, triangles, position, yaw_rad: float = 0.0) -> int:
    shape = pybullet.createCollisionShape(
        pybullet.GEOM_MESH,
        vertices=np.asarray(vertices, dtype=float).tolist(),
        indices=np.asarray(triangles).ravel().tolist(),
        physicsClientId=cid,
    )
    body = pybullet.createMultiBody(
        0.0,
        shape,
        basePosition=list(position),
        baseOrientation=pybullet.getQuaternionFromEuler([0.0, 0.0, yaw_rad]),
        physicsClientId=cid,
    )
    meshes.add(body, mesh_in_world(cid, body, vertices, triangles))
    return body


def fan(origin, n: int = 400, seed: int = 0, spread: float = 0.6):
    """``n`` unit directions around +x from ``origin``."""
    rng = np.random.default_rng(seed)
    d = np.column_stack([np.ones(n), rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(np.asarray(origin, dtype=float), d.shape).copy(), d


def both(cid: int, meshes: MeshSet, origin, directions, range_m: float = 10.0):
    origins = np.broadcast_to(np.asarray(origin, dtype=float), directions.shape).copy()
    a = cast_pybullet(cid, origins, origins + range_m * directions)
    b = meshes.scene().cast(np.asarray(origin, dtype=float), directions, range_m)
    return a, b


def assert_same_hits(a, b, range_m: float = 10.0) -> None:
    np.testing.assert_array_equal(a.body, b.body)
    np.testing.assert_allclose(a.fraction * range_m, b.fraction * range_m, atol=DISTANCE_TOL * range_m, rtol=0.0)
    np.testing.assert_allclose(a.normal, b.normal, atol=NORMAL_TOL, rtol=0.0)


def test_normals_face_the_ray_origin_from_outside_inside_and_whatever_the_winding(client):
    """Bullet turns a triangle's normal towards the ray's origin: a ray from inside a box that
    leaves by its +x face gets (-1, 0, 0), as one from outside hitting the -x face does. Embree's
    normals follow the winding; ours are turned the same way, so a box wound inside out casts alike."""
    vertices, triangles = _box_mesh([1.0, 2.0, 2.0])
    meshes = MeshSet()
    add_mesh_body(client, meshes, vertices, triangles, [3.0, 0.0, 0.0])
    flipped = MeshSet()
    shifted = np.asarray(vertices) + np.array([3.0, 0.0, 0.0])
    flipped.add(0, BodyMesh(shifted, np.asarray(triangles).reshape(-1, 3)[:, ::-1]))
    for origin, face_x in (((0.0, 0.0, 0.0), 2.5), ((3.0, 0.0, 0.0), 3.5)):
        _, d = fan(origin, spread=0.15)
        a, b = both(client, meshes, origin, d)
        c = flipped.scene().cast(np.asarray(origin), d, 10.0)
        assert np.all(a.body == 0)
        np.testing.assert_allclose(a.normal, np.tile([-1.0, 0.0, 0.0], (d.shape[0], 1)), atol=1e-12)
        np.testing.assert_allclose(a.fraction * 10.0, (face_x - origin[0]) / d[:, 0], atol=1e-9)
        assert_same_hits(a, b)
        assert_same_hits(a, c)


def test_body_ids_come_back_and_misses_are_pybullets(client):
    """Geometry ids map back to PyBullet's body ids (not 0, 1, ...: bodies without a mesh come
    between them); a miss is body -1, fraction 1, normal 0 in both; hits beyond the range miss."""
    meshes = MeshSet()
    vertices, triangles = _box_mesh([0.5, 0.5, 0.5])
    pybullet.createMultiBody(
        0.0,
        pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=0.1, physicsClientId=client),
        basePosition=[0.0, 50.0, 0.0],
        physicsClientId=client,
    )  # a body of the client the sonar never sees
    near = add_mesh_body(client, meshes, vertices, triangles, [2.0, 0.0, 0.0], yaw_rad=0.3)
    far = add_mesh_body(client, meshes, vertices, triangles, [8.0, 1.5, 0.0])
    assert (near, far) == (1, 2) and meshes.scene().bodies == (1, 2)
    d = np.array([[1.0, 0.0, 0.0], [8.0, 1.5, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a, b = both(client, meshes, (0.0, 0.0, 0.0), d)
    assert list(a.body) == [near, far, -1, -1]
    assert_same_hits(a, b)
    short = meshes.scene().cast(np.zeros(3), d, 5.0)  # the far box is beyond 5 m
    assert list(short.body) == [near, -1, -1, -1] and short.fraction[1] == 1.0 and np.all(short.normal[1] == 0.0)


def test_the_scene_is_built_once_and_again_when_the_world_changes():
    scenario = load_scenario("pool")
    config = scenario.config()
    world = World(scenario, config)
    try:
        spec = config.sonar.spec()
        bullet = raycaster(world, config.raycast, "pybullet", spec=spec)
        embree = raycaster(world, config.raycast, "embree", spec=spec)
        p, q = np.array([-6.0, -3.0, -2.0]), (1.0, 0.0, 0.0, 0.0)  # looking along +x at pillar A
        first = world.meshes.scene()
        before = embree.cast_rays(p, q)
        assert world.meshes.scene() is first  # no change, no rebuild
        version = world.meshes.version
        post = Obstacle("box", (-3.0, -3.0, -2.0), size_m=(0.4, 0.4, 1.0), name="new post")
        body = world.add_obstacle(post, reflectivity=2.0)
        assert world.meshes.version == version + 1 and body in world.meshes and world.names[body] == "new post"
        assert world.reflectivity[body] == 2.0 and "new post" in [n for n, _lo, _hi in world.obstacle_boxes()]
        after, reference = embree.cast_rays(p, q), bullet.cast_rays(p, q)
        assert world.meshes.scene() is not first
        assert np.count_nonzero(after.body == body) > 50 and not np.any(before.body == body)
        np.testing.assert_array_equal(after.body, reference.body)
        np.testing.assert_allclose(after.fraction, reference.fraction, atol=DISTANCE_TOL, rtol=0.0)
        assert world.clearance_m((-3.0, -3.0, -2.0), (1.0, 0.0, 0.0, 0.0)) < 0.0  # the hull collides with it
    finally:
        world.close()


L_PRISM_OBJ = """# an L-shaped prism (not convex): quads on the sides, triangles top and bottom
v 0 0 0
v 2 0 0
v 2 1 0
v 1 1 0
v 1 2 0
v 0 2 0
v 0 0 1
v 2 0 1
v 2 1 1
v 1 1 1
v 1 2 1
v 0 2 1
f 1 2 8 7
f 2 3 9 8
f 3 4 10 9
f 4 5 11 10
f 5 6 12 11
f 6 1 7 12
f 1 4 2
f 2 4 3
f 1 6 4
f 4 6 5
f 7 8 10
f 8 9 10
f 7 10 12
f 10 11 12
"""


def tetra_stl() -> bytes:
    """A binary STL (PyBullet's loader reads binary STL) of a tetrahedron, outward wound."""
    v = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, 1.5]])
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    out = [b"tetra".ljust(80, b" "), struct.pack("<I", len(faces))]
    for f in faces:
        a, b, c = v[list(f)]
        n = np.cross(b - a, c - a)
        out.append(struct.pack("<12fH", *(n / np.linalg.norm(n)), *a, *b, *c, 0))
    return b"".join(out)


MESH_SCENARIO = """
name = "meshes"
[world]
size_m = [16.0, 16.0, 8.0]
floor_depth_m = 6.0
walls = false
[vehicle]
start_m = [-4.0, 0.0, -2.0]
[mission]
waypoints_m = [[4.0, 0.0, -2.0]]
[[obstacle]]
name = "l prism"
kind = "mesh"
file = "l.obj"
center_m = [1.0, -1.5, -3.0]
yaw_deg = 20.0
scale = 1.5
[[obstacle]]
name = "tetra"
kind = "mesh"
file = "tetra.stl"
center_m = [2.0, 2.0, -2.5]
scale = 1.2
"""


def test_mesh_files_are_cast_alike_and_as_pybullets_own_loader_casts_them(tmp_path):
    (tmp_path / "l.obj").write_text(L_PRISM_OBJ)
    (tmp_path / "tetra.stl").write_bytes(tetra_stl())
    (tmp_path / "meshes.toml").write_text(MESH_SCENARIO)
    scenario = load_scenario(tmp_path / "meshes.toml")
    config = scenario.config()
    world = World(scenario, config)
    own = pybullet.connect(pybullet.DIRECT)  # each file loaded by PyBullet itself, as the world did before
    try:
        spec = config.sonar.spec()
        embree = raycaster(world, config.raycast, "embree", spec=spec)
        bullet = raycaster(world, config.raycast, "pybullet", spec=spec)
        ids = {name: body for body, name in world.names.items()}
        assert world.meshes.bodies[ids["l prism"]].triangles.shape == (20, 3)  # 6 quads + 8 triangles
        assert world.meshes.bodies[ids["tetra"]].triangles.shape == (4, 3)
        for o in scenario.obstacles:
            shape = pybullet.createCollisionShape(
                pybullet.GEOM_MESH,
                fileName=o.file,
                meshScale=[o.scale] * 3,
                flags=pybullet.GEOM_FORCE_CONCAVE_TRIMESH,
                physicsClientId=own,
            )
            pybullet.createMultiBody(
                0.0,
                shape,
                basePosition=list(o.center_m),
                baseOrientation=pybullet.getQuaternionFromEuler([0.0, 0.0, math.radians(o.yaw_deg)]),
                physicsClientId=own,
            )
        mesh_hits = rays = differ = 0
        for yaw_deg in (-20.0, 0.0, 25.0):
            for tilt in TILTS_DEG:
                q = quat_from_euler(0.0, math.radians(-tilt), math.radians(yaw_deg))  # pitch down = tilt < 0
                p = np.array(scenario.start_m)
                a, b = bullet.cast_rays(p, q), embree.cast_rays(p, q)
                d = bullet.ray_directions_s @ quat_to_matrix(q).T
                diff = differences(a, b, d, p, world.meshes, spec.range_max_m)
                assert diff["worst_dr"] <= DISTANCE_TOL * spec.range_max_m and diff["worst_dn"] <= NORMAL_TOL
                assert all(gap <= allowed for gap, allowed in diff["edges"]), diff
                rays += a.body.size
                differ += diff["grazing"] + len(diff["edges"])
                on_mesh = np.isin(a.body, [ids["l prism"], ids["tetra"]])
                mesh_hits += int(on_mesh.sum())
                origins = np.broadcast_to(p, d.shape).copy()
                c = cast_pybullet(own, origins, origins + spec.range_max_m * d)
                # The same surfaces: equal hits but for a ray or two on a silhouette edge.
                common = on_mesh & (c.body >= 0)
                assert np.count_nonzero(on_mesh != (c.body >= 0)) <= 2
                np.testing.assert_allclose(c.fraction[common], a.fraction[common], atol=1e-9, rtol=0.0)
                np.testing.assert_allclose(c.normal[common], a.normal[common], atol=1e-9, rtol=0.0)
        # 20 of 122880 measured: small meshes close by, and at 5 deg a row of rays runs along
        # the prism's top edge, inside Bullet's edge band (it hits, 0.1 mm above the top face).
        assert mesh_hits > 1000 and differ <= 5e-4 * rays
    finally:
        pybullet.disconnect(own)
        world.close()


def test_an_unreadable_mesh_file_is_refused_naming_the_obstacle(tmp_path):
    (tmp_path / "l.obj").write_text("# nothing here\n")
    (tmp_path / "tetra.stl").write_bytes(tetra_stl())
    (tmp_path / "meshes.toml").write_text(MESH_SCENARIO)
    scenario = load_scenario(tmp_path / "meshes.toml")
    with pytest.raises(ValueError, match=r"obstacle 'l prism'.*l.obj.*no triangles"):
        World(scenario, scenario.config())


CLEAN = dataclasses.replace(RaycastConfig(), speckle=False, background_level=0.0, background_std=0.0)


def hand_sonar(cid: int, meshes: MeshSet | None, backend: str, **kw) -> SonarRaycaster:
    return SonarRaycaster(
        cid,
        spec=SonarSpec(n_beams=128, n_bins=256, range_max_m=10.0),
        config=dataclasses.replace(CLEAN, backend=backend),
        reflectivity={},
        default_reflectivity=1.0,
        fan_height_px=200,
        seed=0,
        meshes=meshes,
        **kw,
    )


def test_an_ignored_body_blocks_the_ray_and_gives_no_echo_in_both_backends(client):
    """The hull's rule (ignore_body_ids): a ray that meets it returns nothing, with either backend."""
    meshes = MeshSet()
    wall = add_mesh_body(client, meshes, *_box_mesh([0.2, 60.0, 60.0]), [6.1, 0.0, 0.0])
    hull = add_mesh_body(client, meshes, *_box_mesh([0.2, 1.0, 1.0]), [2.0, 0.0, 0.0])
    images = []
    for backend in ("pybullet", "embree"):
        sonar = hand_sonar(client, meshes, backend, ignore_body_ids=(hull,))
        hits = sonar.cast_rays((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        assert set(hits.body.tolist()) == {wall, hull}  # the cast keeps them; the ping drops the hull's
        polar, _ = sonar.ping((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        images.append(polar)
    np.testing.assert_array_equal(images[0], images[1])
    bearings = SonarSpec(n_beams=128, n_bins=256, range_max_m=10.0).bearings_rad
    behind = np.abs(bearings) < math.atan(0.4 / 2.0)  # well inside the hull's shadow
    outside = np.abs(bearings) > math.atan(0.6 / 2.0) + math.radians(3.0)
    assert np.all(images[0][:, behind] == 0) and np.all(images[0][:, outside].max(axis=0) > 200)


def test_the_backend_is_chosen_by_the_config_and_embree_needs_the_meshes(client):
    meshes = MeshSet()
    add_mesh_body(client, meshes, *_box_mesh([0.2, 60.0, 60.0]), [6.1, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"config.backend: 'embree'.*meshes="):
        hand_sonar(client, None, "embree")
    with pytest.raises(ValueError, match=r"meshes: expected sim.raycast.MeshSet"):
        hand_sonar(client, {0: None}, "pybullet")
    sonar = hand_sonar(client, None, "pybullet")
    with pytest.raises(ValueError, match=r"config.backend"):
        sonar.set_config(dataclasses.replace(CLEAN, backend="embree"))
    sonar = hand_sonar(client, meshes, "pybullet")
    pose = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    a, polar_a = sonar.cast_rays(*pose), sonar.ping(*pose)[0]
    sonar.set_config(dataclasses.replace(CLEAN, backend="embree"))
    assert sonar.config.backend == "embree"
    b, polar_b = sonar.cast_rays(*pose), sonar.ping(*pose)[0]
    assert_same_hits(a, b)
    np.testing.assert_array_equal(polar_a, polar_b)
    with pytest.raises(ValueError, match=r"config.backend: must be one of pybullet, embree"):
        sonar.set_config(dataclasses.replace(CLEAN, backend="optix"))


def test_mesh_set_refuses_bad_meshes_naming_the_body():
    meshes = MeshSet()
    v, t = np.asarray(_box_mesh([1.0, 1.0, 1.0])[0]), np.asarray(_box_mesh([1.0, 1.0, 1.0])[1]).reshape(-1, 3)
    meshes.add(3, BodyMesh(v, t))
    assert meshes.version == 1 and 3 in meshes and len(meshes) == 1
    for body, mesh, match in (
        (3, BodyMesh(v, t), r"body 3 already has a mesh"),
        (-1, BodyMesh(v, t), r"body_id: expected a PyBullet body id >= 0"),
        (True, BodyMesh(v, t), r"body_id"),
        (4, BodyMesh(v[:, :2], t), r"body 4: vertices_m must be \(N >= 3, 3\)"),
        (4, BodyMesh(np.where(v > 0, np.nan, v), t), r"body 4: vertices_m must be finite"),
        (4, BodyMesh(v, t.ravel()), r"body 4: triangles must be \(M >= 1, 3\)"),
        (4, BodyMesh(v, t.astype(float)), r"body 4: triangles must be integer"),
        (4, BodyMesh(v, t + 1), r"body 4: triangle indices must be in 0..7, got 1..8"),
    ):
        with pytest.raises(ValueError, match=match):
            meshes.add(body, mesh)
    assert meshes.version == 1
    scene = meshes.scene()
    assert scene.bodies == (3,) and scene.triangles == 12 and meshes.scene() is scene
    meshes.remove(3)
    assert meshes.version == 2 and meshes.scene() is not scene and meshes.scene().bodies == ()
    miss = meshes.scene().cast(np.zeros(3), np.array([[1.0, 0.0, 0.0]]), 10.0)  # an empty scene
    assert miss.body.tolist() == [-1] and miss.fraction.tolist() == [1.0]
    with pytest.raises(KeyError):
        meshes.remove(3)
    empty = meshes.scene()
    meshes.release_scene()
    assert meshes.scene() is not empty
    with pytest.raises(ValueError, match=r"range_m: must be finite and > 0"):
        scene.cast(np.zeros(3), np.array([[1.0, 0.0, 0.0]]), 0.0)


def test_a_simulator_configured_for_embree_pings_as_the_pybullet_one():
    """``[raycast] backend = "embree"`` end to end: the Simulator hands the world's meshes to its
    sonar; one simulated second of frames (the head sweeping) with either backend, the same seed."""
    from sim.simulator import Simulator

    scenario = load_scenario("pool")
    frames = {}
    for backend in ("pybullet", "embree"):
        config = scenario.config()
        config.set("raycast.backend", backend)
        sim = Simulator(scenario, config=config, seed=3)
        try:
            frames[backend] = [m.polar for m in sim.step(1.0) if isinstance(m, SonarFrame)]
        finally:
            sim.close()
    assert len(frames["pybullet"]) == len(frames["embree"]) >= 9
    for a, b in zip(frames["pybullet"], frames["embree"], strict=True):
        assert np.mean(np.abs(a.astype(np.int16) - b.astype(np.int16)) <= 1) >= 0.9999


# ---------------------------------------------------------------------------- the compiled rays and hits


def _require_compiled_hits() -> None:
    from core import native
    from sim.raycast import native_error, prepare_native

    if native.find_compiler() is None:
        pytest.skip("no C compiler here: the compiled rays and hits cannot be built")
    assert prepare_native() is None, native_error()


def _assert_identical(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x.view(np.uint64), y.view(np.uint64)) if x.dtype.kind == "f" else np.array_equal(x, y)


@pytest.mark.parametrize("name", ["pool", "piers", "random"])
def test_compiled_hits_are_the_numpy_paths_bit_for_bit(name):
    """The same RayHits, to the bit (sign of zero included), from the compiled rays and hits as from
    the numpy path: every ping of the scenario's poses, from inside the bodies too, at ranges that
    cut bodies off (7.3 m is no float32: open3d's t_hit is compared with it as numpy does), and
    rays of random directions."""
    _require_compiled_hits()
    from sim.raycast import EmbreeScene

    scenario = load_scenario(name, seed=3) if name == "random" else load_scenario(name)
    config = scenario.config()
    world = World(scenario, config)
    try:
        bodies = world.meshes.bodies
        compiled, reference = EmbreeScene(bodies), EmbreeScene(bodies, native=False)
        assert compiled.native and not reference.native
        spec = config.sonar.spec()
        sonar = raycaster(world, config.raycast, "embree", spec=spec)
        rng = np.random.default_rng(11)
        poses = list(scenario_poses(scenario, world, random_positions=2))
        inside = next(iter(bodies.values())).vertices_m.mean(axis=0)
        for position, quat in [*poses, (inside, (1.0, 0.0, 0.0, 0.0))]:
            dirs = sonar.ray_directions_s @ quat_to_matrix(np.asarray(quat, dtype=float)).T
            random = rng.normal(size=(2000, 3))
            random /= np.linalg.norm(random, axis=1, keepdims=True)
            for directions in (dirs, random):
                for range_m in (spec.range_max_m, 7.3, 2.0):
                    origin = np.asarray(position, dtype=float)
                    a = compiled.cast(origin, directions, range_m)
                    b = reference.cast(origin, directions, range_m)
                    _assert_identical(a, b)
        assert np.any(a.body >= 0) and np.any(a.body < 0)
    finally:
        world.close()


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), range_m=st.sampled_from([10.0, 7.3, 0.1 + 0.2, 1e-3]))
def test_compiled_reading_of_open3ds_answer_is_the_numpy_paths(seed, range_m):
    """Synthetic answers of cast_rays against random triangles: misses (inf, NaN, open3d's invalid
    ids), hits beyond the range and within a float32 step of it, and rays that graze their
    triangle, whose normal's turn depends on the order of einsum's sum: the compiled reading gives
    the numpy path's RayHits to the bit."""
    _require_compiled_hits()
    from sim.raycast import EmbreeScene

    rng = np.random.default_rng(seed)
    bodies = {}
    for body in rng.choice(40, size=3, replace=False):
        vertices = rng.normal(size=(9, 3)) * 3.0
        bodies[int(body)] = BodyMesh(vertices, rng.integers(0, 9, size=(int(rng.integers(1, 12)), 3)))
    compiled, reference = EmbreeScene(bodies), EmbreeScene(bodies, native=False)
    n = 3000
    counts = np.array([m.triangles.shape[0] for m in bodies.values()])
    geometry = rng.integers(0, len(bodies), n).astype(np.uint32)
    primitive = (rng.random(n) * counts[geometry]).astype(np.uint32)
    r32 = np.float32(range_m)
    t_hit = rng.uniform(0.0, 2.0 * range_m, n).astype(np.float32)
    t_hit[rng.random(n) < 0.1] = r32
    t_hit[rng.random(n) < 0.1] = np.nextafter(r32, np.float32(np.inf))
    t_hit[rng.random(n) < 0.1] = np.nextafter(r32, np.float32(0.0))
    missed = rng.random(n) < 0.15
    t_hit[missed] = np.where(rng.random(int(missed.sum())) < 0.8, np.inf, np.nan).astype(np.float32)
    geometry[missed] = np.uint32(0xFFFFFFFF)  # open3d's INVALID_ID
    primitive[missed] = np.uint32(0xFFFFFFFF)
    directions = rng.normal(size=(n, 3))
    first = np.cumsum([0, *counts[:-1]])
    grazing = (rng.random(n) < 0.5) & ~missed  # in the triangle's plane: n . d is a rounding error of either sign
    normals = reference._normals[first[geometry[grazing]] + primitive[grazing]]
    directions[grazing] -= np.sum(directions[grazing] * normals, axis=1, keepdims=True) * normals
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    a = compiled._hits_native(t_hit, geometry, primitive, directions, range_m)
    b = reference._hits(t_hit, geometry, primitive, directions, range_m)
    _assert_identical(a, b)
    assert np.any(a.body >= 0) and np.any(a.body == -1)


def test_compiled_hits_refuse_a_bad_native_flag():
    from sim.raycast import EmbreeScene

    with pytest.raises(ValueError, match="native"):
        EmbreeScene({}, native=1)
