"""SonarRaycaster: geometry of echoes, shadows, determinism, ray chunking, display mapping."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pybullet
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import RaycastConfig
from core.geometry import quat_from_axis_angle, quat_to_matrix, tilt_quaternion
from core.perception.fan import FanRenderer
from core.types import SonarSpec
from sim.sonar import (
    DISPLAY_FLOOR_DB,
    DISPLAY_TOP_DB,
    LABEL_MIN_GREY,
    MAX_RAYS_PER_BATCH,
    UNIT_GAIN_DB_PER_PCT,
    SonarRaycaster,
    display_grey,
    native_error,
    prepare_native,
)

SPEC = SonarSpec(n_beams=128, n_bins=256, range_max_m=10.0)
FAN_H = 200
IDENTITY = (1.0, 0.0, 0.0, 0.0)
SONAR_AT = (0.0, 0.0, -5.0)
CLEAN = dataclasses.replace(RaycastConfig(), speckle=False, background_level=0.0, background_std=0.0)


@pytest.fixture
def client():
    cid = pybullet.connect(pybullet.DIRECT)
    yield cid
    pybullet.disconnect(cid)


def add_box(cid: int, half_extents, position, *, yaw_rad: float = 0.0) -> int:
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=cid)
    orn = pybullet.getQuaternionFromEuler([0.0, 0.0, yaw_rad])
    return pybullet.createMultiBody(
        baseMass=0, baseCollisionShapeIndex=shape, basePosition=list(position), baseOrientation=orn, physicsClientId=cid
    )


def add_wall_ahead(cid: int, range_m: float) -> int:
    """A large wall whose face is perpendicular to +x at ``range_m`` from the sonar."""
    return add_box(cid, [0.1, 30.0, 30.0], [SONAR_AT[0] + range_m + 0.1, 0.0, SONAR_AT[2]])


def make(
    cid: int, *, spec: SonarSpec = SPEC, config: RaycastConfig = CLEAN, seed: int = 0, reflectivity=None, **kw
) -> SonarRaycaster:
    # These worlds are PyBullet primitives (boxes) on a bare client: only the pybullet backend casts them.
    return SonarRaycaster(
        cid,
        spec=spec,
        config=dataclasses.replace(config, backend="pybullet"),
        reflectivity=reflectivity or {},
        default_reflectivity=1.0,
        fan_height_px=FAN_H,
        seed=seed,
        **kw,
    )


def expected_bin(spec: SonarSpec, range_m):
    """Continuous bin index (bin centres at integers) of a range."""
    return (np.asarray(range_m) - spec.range_min_m) / spec.range_resolution_m - 0.5


def range_centroid(polar: np.ndarray) -> np.ndarray:
    """Intensity-weighted bin index per beam (NaN where a beam is empty)."""
    w = polar.astype(np.float64)
    total = w.sum(axis=0)
    rows = np.arange(polar.shape[0])[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (w * rows).sum(axis=0) / total


def test_wall_ahead_lands_in_the_right_bins(client):
    add_wall_ahead(client, 6.0)
    sonar = make(client)
    polar, _fan = sonar.ping(SONAR_AT, IDENTITY)
    assert polar.shape == (SPEC.n_bins, SPEC.n_beams) and polar.dtype == np.uint8
    expected = expected_bin(SPEC, 6.0 / np.cos(SPEC.bearings_rad))
    got = range_centroid(polar)
    assert np.all(np.isfinite(got)), "every beam sees the wall"
    np.testing.assert_array_less(np.abs(got - expected), 1.0 + 1e-9)
    assert np.all(polar.max(axis=0) > 200)
    # Nothing in front of the wall, nothing behind it (the first hit only). Near the edges the
    # wall's range changes ~1 bin per beam and the beam-pattern blur mixes neighbours: wider margin.
    rows = np.arange(SPEC.n_bins)[:, None]
    margin = np.where(np.abs(SPEC.bearings_rad) < math.radians(20.0), 4.0, 8.0)
    assert np.all(polar[rows < expected - margin] == 0)
    assert np.all(polar[rows > expected + margin + 1] == 0)


def test_wall_on_the_left_shows_in_high_columns(client):
    # A wall along the x axis 3 m to the left (+y): beams at bearing >= asin(3/10) reach it.
    add_box(client, [20.0, 0.1, 30.0], [10.0, 3.1, SONAR_AT[2]])
    sonar = make(client)
    polar, _ = sonar.ping(SONAR_AT, IDENTITY)
    lit = polar.max(axis=0) > 100
    bearings = SPEC.bearings_rad
    assert not np.any(lit[bearings < 0.0])
    assert np.all(lit[bearings > math.radians(19.0)])
    assert np.flatnonzero(lit).min() > SPEC.n_beams // 2
    # Range along a beam: 3 / sin(bearing).
    beam = int(np.argmin(np.abs(bearings - math.radians(30.0))))
    assert abs(range_centroid(polar)[beam] - expected_bin(SPEC, 3.0 / math.sin(bearings[beam]))) < 1.5


def test_yawed_sonar_sees_a_target_on_the_correct_side(client):
    # A post straight ahead along +x; turning the sonar left (yaw +20 deg) puts it at bearing -20 deg.
    add_box(client, [0.2, 0.2, 30.0], [5.0, 0.0, SONAR_AT[2]])
    sonar = make(client)
    polar, _ = sonar.ping(SONAR_AT, quat_from_axis_angle([0.0, 0.0, 1.0], math.radians(20.0)))
    col = int(np.argmax(polar.max(axis=0) * (polar.max(axis=0) > 100)))
    assert polar.max() > 200
    assert abs(math.degrees(SPEC.bearings_rad[col]) - (-20.0)) < 3.0


def test_pillar_casts_a_shadow_on_the_wall(client):
    add_wall_ahead(client, 8.0)
    add_box(client, [0.5, 0.5, 30.0], [SONAR_AT[0] + 4.0, 0.0, SONAR_AT[2]])
    sonar = make(client, config=RaycastConfig())  # speckle and noise on
    polar, _ = sonar.ping(SONAR_AT, IDENTITY)
    b = SPEC.bearings_rad
    wall_bin = expected_bin(SPEC, 8.0 / np.cos(b))
    rows = np.arange(SPEC.n_bins)[:, None]
    at_wall = np.where(np.abs(rows - wall_bin) <= 2, polar, 0).max(axis=0)
    shadow = np.abs(b) < math.radians(4.0)  # through the pillar (it spans +-6.3 deg at least)
    beside = (np.abs(b) > math.radians(12.0)) & (8.0 / np.cos(b) < SPEC.range_max_m - 0.2)
    assert np.all(at_wall[shadow] < 60), "only background noise in the shadow"
    assert np.mean(at_wall[beside] > 180) > 0.95
    # The pillar's own face (3.5 m) is bright in the shadowed beams.
    face = np.where(np.abs(rows - expected_bin(SPEC, 3.5 / np.cos(b))) <= 2, polar, 0).max(axis=0)
    assert np.all(face[shadow] > 200)


def test_same_seed_same_images_other_seed_other_speckle(client):
    add_wall_ahead(client, 5.0)
    add_box(client, [30.0, 30.0, 0.1], [0.0, 0.0, SONAR_AT[2] - 2.0])
    q = tilt_quaternion(math.radians(-20.0))
    a = make(client, config=RaycastConfig(), seed=7)
    b = make(client, config=RaycastConfig(), seed=7)
    c = make(client, config=RaycastConfig(), seed=8)
    pa = [a.ping(SONAR_AT, q) for _ in range(2)]
    pb = [b.ping(SONAR_AT, q) for _ in range(2)]
    for (polar_a, fan_a), (polar_b, fan_b) in zip(pa, pb, strict=True):
        assert np.array_equal(polar_a, polar_b) and np.array_equal(fan_a, fan_b)
    assert not np.array_equal(pa[0][0], pa[1][0]), "speckle changes from ping to ping"
    polar_c, fan_c = c.ping(SONAR_AT, q)
    assert not np.array_equal(polar_c, pa[0][0]) and not np.array_equal(fan_c, pa[0][1])
    lit = pa[0][0] > 60
    assert np.mean(polar_c[lit] != pa[0][0][lit]) > 0.5
    a.reset(7)
    assert a.pings == 0
    polar_r, fan_r = a.ping(SONAR_AT, q)
    assert np.array_equal(polar_r, pa[0][0]) and np.array_equal(fan_r, pa[0][1])


@pytest.mark.parametrize("n_beams,rays", [(512, 32), (1024, 32)])
def test_more_rays_than_one_batch(client, n_beams, rays):
    """512 x 32 = 16384 rays exactly (one more than a batch) and 1024 x 32 (three batches)."""
    add_wall_ahead(client, 6.0)
    spec = SonarSpec(n_beams=n_beams, n_bins=256, range_max_m=10.0)
    sonar = make(client, spec=spec, config=dataclasses.replace(CLEAN, elevation_rays=rays))
    assert sonar.rays_per_ping == n_beams * rays > MAX_RAYS_PER_BATCH
    polar, _ = sonar.ping(SONAR_AT, IDENTITY)
    assert sonar.last_hits == n_beams * rays
    got = range_centroid(polar)
    assert np.all(np.isfinite(got)), "every beam, including the last batch's, sees the wall"
    np.testing.assert_array_less(np.abs(got - expected_bin(spec, 6.0 / np.cos(spec.bearings_rad))), 1.0 + 1e-9)


def test_fan_shape_and_dark_water(client):
    sonar = make(client, config=RaycastConfig())  # an empty world: water only
    polar, fan = sonar.ping(SONAR_AT, IDENTITY)
    assert fan.shape == FanRenderer(SPEC, height_px=FAN_H).shape and fan.dtype == np.uint8
    assert sonar.last_hits == 0
    assert np.mean(polar < 40) > 0.99
    assert 8.0 < polar.mean() < 20.0  # background_level 14, std 7
    inside = sonar.renderer.valid_mask
    assert np.mean(fan[inside] < 40) > 0.99 and np.all(fan[~inside] == 0)
    assert sonar.pings == 1 and sonar.last_ping_ms > 0.0
    assert sonar.rays_per_ping == SPEC.n_beams * RaycastConfig().elevation_rays


def test_ignored_body_is_invisible(client):
    hull = add_box(client, [0.3, 0.3, 0.3], [SONAR_AT[0] + 3.0, 0.0, SONAR_AT[2]])
    sonar = make(client, ignore_body_ids=[hull])
    polar, _ = sonar.ping(SONAR_AT, IDENTITY)
    assert polar.max() == 0
    seen, _ = make(client).ping(SONAR_AT, IDENTITY)
    assert seen.max() > 200


def test_reflectivity_per_body(client):
    wall = add_wall_ahead(client, 6.0)
    bright, _ = make(client, reflectivity={wall: 1.0}).ping(SONAR_AT, IDENTITY)
    dim, _ = make(client, reflectivity={wall: 0.001}).ping(SONAR_AT, IDENTITY)
    assert dim.astype(int).sum() < bright.astype(int).sum()


def test_display_mapping_targets(client):
    """Gain 1: a unit reflector facing the sonar saturates out to ~10 m; a grazing floor is mid-grey."""
    wall = add_wall_ahead(client, 9.5)
    sonar = make(client, config=RaycastConfig(), reflectivity={wall: 1.0})
    polar, _ = sonar.ping(SONAR_AT, IDENTITY)
    b = SPEC.bearings_rad
    in_range = 9.5 / np.cos(b) < SPEC.range_max_m - 0.1
    assert np.all(polar.max(axis=0)[in_range] > 200)
    pybullet.resetSimulation(physicsClientId=client)
    floor = add_box(client, [30.0, 30.0, 0.1], [0.0, 0.0, SONAR_AT[2] - 3.0 - 0.1])
    sonar = make(client, config=RaycastConfig(), reflectivity={floor: 0.35})
    polar, _ = sonar.ping(SONAR_AT, tilt_quaternion(math.radians(-25.0)))  # rays 19..31 deg from grazing
    lit = polar[range_band(polar)]
    assert 60 < np.median(lit) < 170
    assert np.mean(lit >= 180) < 0.2


def range_band(polar: np.ndarray) -> np.ndarray:
    """Rows where the mean of the polar image is clearly above the background."""
    return polar.mean(axis=1) > 45


def test_multipath_ghost(client):
    add_wall_ahead(client, 4.0)
    depth = -SONAR_AT[2]
    plain, _ = make(client).ping(SONAR_AT, IDENTITY)
    ghosted, _ = make(client, config=dataclasses.replace(CLEAN, multipath_gain=0.5)).ping(SONAR_AT, IDENTITY)
    centre = SPEC.n_beams // 2
    r_g = (4.0 + math.sqrt(16.0 + 4.0 * depth * depth)) / 2.0
    g = round(expected_bin(SPEC, r_g))
    assert plain[g - 2 : g + 3, centre].max() == 0
    assert ghosted[g - 2 : g + 3, centre].max() > 100


def test_bad_arguments_name_themselves(client):
    sonar = make(client)
    with pytest.raises(ValueError, match="quaternion_wxyz"):
        sonar.ping(SONAR_AT, (1.0, 1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="position_m"):
        sonar.ping((0.0, 0.0), IDENTITY)
    with pytest.raises(ValueError, match="reflectivity"):
        make(client, reflectivity={0: -1.0})
    with pytest.raises(ValueError, match="client_id"):
        SonarRaycaster(
            client + 100,
            spec=SPEC,
            config=CLEAN,
            reflectivity={},
            default_reflectivity=1.0,
            fan_height_px=FAN_H,
            seed=0,
        )
    with pytest.raises(ValueError, match="seed"):
        make(client, seed=-1)
    with pytest.raises(ValueError, match="echo"):
        display_grey(np.zeros((4, 4)), gain=1.0)


@pytest.mark.parametrize("bank", [0, 4])
def test_speckle_and_background_statistics(client, bank):
    """Fresh fields and windows of the bank alike: speckle power ~ Exp(1) (mean 1, P(> 1) = e^-1),
    background ~ N(level, std), a new pattern every ping."""
    config = dataclasses.replace(RaycastConfig(), noise_bank=bank, background_level=20.0, background_std=5.0)
    sonar = make(client, config=config, seed=3)
    powers, noises = [], []
    for _ in range(3):
        powers.append(sonar._speckle_field().astype(np.float64).copy())
        noises.append(sonar._background().astype(np.float64).copy())
    for s in powers:
        assert s.shape == (SPEC.n_bins, SPEC.n_beams)
        assert abs(s.mean() - 1.0) < 0.1
        assert abs(np.mean(s > 1.0) - math.exp(-1.0)) < 0.03
    for n in noises:
        assert abs(n.mean() - 20.0) < 0.3 and abs(n.std() - 5.0) < 0.3
    assert np.mean(np.abs(powers[0] - powers[1]) > 0.1) > 0.5, "a new speckle pattern each ping"
    assert not np.array_equal(noises[0], noises[1])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    gain=st.sampled_from([0.0, 1e-3, 0.37, 1.0, 3.0, 100.0]),
    zeros=st.floats(0.0, 0.9),
    background=st.booleans(),
    native=st.booleans(),
)
def test_fast_display_mapping_is_the_reference_bit_for_bit(seed, gain, zeros, background, native):
    # The ping maps echoes with cv2.log and takes display_grey (log10) only near rounding edges:
    # the polar image must be rint(clip(display_grey(echo) + background)) exactly, by the numpy
    # path and by the compiled one.
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        sonar = make(cid, config=dataclasses.replace(RaycastConfig(), gain=gain), native=native)
        assert sonar.native is native or native_error() is not None
        rng = np.random.default_rng(seed)
        shape = (SPEC.n_bins, SPEC.n_beams)
        echo = (10.0 ** rng.uniform(-12.0, 2.0, shape)).astype(np.float32)
        echo[rng.random(shape) < zeros] = 0.0
        bg = rng.normal(14.0, 7.0, shape).astype(np.float32) if background else None
        got = sonar._levels(echo.copy(), bg)
        ref = display_grey(echo.copy(), gain=gain)
        if bg is not None:
            ref += bg
        expected = np.rint(np.clip(ref, 0.0, 255.0)).astype(np.uint8)
        assert got.dtype == np.uint8 and np.array_equal(got, expected)
    finally:
        pybullet.disconnect(cid)


# ---------------------------------------------------------------------------- the hard cases

GREY_PER_DB = 255.0 / (DISPLAY_TOP_DB - DISPLAY_FLOOR_DB)


def _golden_world(cid: int) -> None:
    add_box(cid, [0.1, 30.0, 30.0], [6.1, 0.0, -5.0])
    add_box(cid, [0.3, 0.3, 3.0], [3.0, 0.5, -5.0])
    add_box(cid, [30.0, 30.0, 0.1], [0.0, 0.0, -8.1])


# sha256 (first 16 hex digits) of the polar and fan images of two pings of _golden_world with the
# default RaycastConfig (pybullet rays, seed 3), recorded with the model before the hard cases and
# the labels were added: with them off (the defaults) the images must stay these, bit for bit.
GOLDEN_DEFAULT = {
    4: ["3bd62b6f0b52d23b", "102681e7c58210a3", "31fd5a6710718a37", "2e9ab78bd8076f90"],
    0: ["27c2c0dd7263a797", "19b9c16e3ef122ff", "89cccdc6c940c678", "aefec26d4205815e"],
}


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("bank", sorted(GOLDEN_DEFAULT))
def test_default_images_are_bit_for_bit_those_before_the_hard_cases(client, bank, native):
    import hashlib

    _golden_world(client)
    sonar = make(client, config=dataclasses.replace(RaycastConfig(), noise_bank=bank), seed=3, native=native)
    digests = []
    for q in (IDENTITY, tilt_quaternion(math.radians(-15.0))):
        polar, fan = sonar.ping((0.0, 0.0, -5.0), q)
        digests += [hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16] for a in (polar, fan)]
    assert digests == GOLDEN_DEFAULT[bank]


def test_hard_case_fields_are_off_by_default():
    c = RaycastConfig()
    assert (c.near_band_echo, c.tvg_db_per_decade, c.unit_gain_pct, c.floor_texture_db) == (0.0, 0.0, 50.0, 0.0)


@given(
    level_db=st.floats(-40.0, -20.0),
    width_m=st.floats(0.0, 1.0),
    falloff_m=st.floats(0.02, 0.5),
    range_min_m=st.sampled_from([0.0, 0.5, 1.2]),
)
@settings(max_examples=25, deadline=None)
def test_near_band_profile_is_the_documented_one(level_db, width_m, falloff_m, range_min_m):
    """An empty world, no noise: every beam shows the band alone, flat at its level from the near
    range over its width, then falling by 10 log10(e) / falloff dB per metre (on the display)."""
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        spec = SonarSpec(n_beams=32, n_bins=256, range_max_m=10.0, range_min_m=range_min_m)
        cfg = dataclasses.replace(
            CLEAN, near_band_echo=10.0 ** (level_db / 10.0), near_band_width_m=width_m, near_band_falloff_m=falloff_m
        )
        polar, _ = make(cid, spec=spec, config=cfg).ping(SONAR_AT, IDENTITY)
    finally:
        pybullet.disconnect(cid)
    r = spec.range_min_m + (np.arange(spec.n_bins) + 0.5) * spec.range_resolution_m
    beyond = np.maximum(r - range_min_m - width_m, 0.0)
    echo_db = level_db - 10.0 * np.log10(np.e) * beyond / falloff_m
    expected = np.clip((10.0 * math.log10(255.0) + echo_db - DISPLAY_FLOOR_DB) * GREY_PER_DB, 0.0, 255.0)
    assert np.all(polar == polar[:, :1]), "the same band in every beam"
    np.testing.assert_allclose(polar[:, 0], expected, atol=0.51 + 1e-3 * expected.max())


def test_near_band_raises_the_near_range_mean_under_speckle(client):
    add_wall_ahead(client, 6.0)
    spec = SonarSpec(n_beams=128, n_bins=256, range_max_m=10.0, range_min_m=0.5)
    plain, _ = make(client, spec=spec, config=RaycastConfig()).ping(SONAR_AT, IDENTITY)
    cfg = dataclasses.replace(RaycastConfig(), near_band_echo=2e-4, near_band_width_m=0.3, near_band_falloff_m=0.05)
    band, _ = make(client, spec=spec, config=cfg).ping(SONAR_AT, IDENTITY)
    rows = round(0.3 / spec.range_resolution_m)
    near_plain, near_band = plain[:rows].mean(), band[:rows].mean()
    assert near_plain < 25 < 150 < near_band  # background noise only, then a bright speckled band
    assert 0.05 < np.mean(band[:rows] >= 180) < 0.6  # the paper's threshold fires on part of it
    far = slice(round(1.5 / spec.range_resolution_m), None)
    assert abs(float(band[far].mean()) - float(plain[far].mean())) < 0.5  # nothing further out


def _peak_grey(client, range_m: float, cfg: RaycastConfig) -> float:
    pybullet.resetSimulation(physicsClientId=client)
    add_wall_ahead(client, range_m)
    polar, _ = make(client, config=cfg).ping(SONAR_AT, IDENTITY)
    centre = slice(SPEC.n_beams // 2 - 8, SPEC.n_beams // 2 + 8)
    return float(polar[:, centre].max(axis=0).astype(float).mean())


@given(tvg_db=st.floats(-20.0, 20.0), range_m=st.floats(1.5, 8.0))
@settings(max_examples=20, deadline=None)
def test_tvg_tilts_the_range_profile_by_its_law(tvg_db, range_m):
    """A wall at ``range_m`` (display gain low enough not to saturate): with the TVG it is brighter
    by tvg * log10(r) dB than without (r its bin's centre), so the range profile tilts by the law."""
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        low = dataclasses.replace(CLEAN, gain=0.003)
        gained = _peak_grey(cid, range_m, dataclasses.replace(low, tvg_db_per_decade=tvg_db))
        gained -= _peak_grey(cid, range_m, low)
    finally:
        pybullet.disconnect(cid)
    r_bin = SPEC.range_min_m + (round(expected_bin(SPEC, range_m)) + 0.5) * SPEC.range_resolution_m
    assert gained == pytest.approx(tvg_db * math.log10(r_bin) * GREY_PER_DB, abs=1.0)


def test_unit_gain_percentage_is_linear_in_db(client):
    low = dataclasses.replace(CLEAN, gain=0.003)
    base = _peak_grey(client, 4.0, low)
    for pct in (25.0, 60.0, 70.0):
        got = _peak_grey(client, 4.0, dataclasses.replace(low, unit_gain_pct=pct)) - base
        assert got == pytest.approx((pct - 50.0) * UNIT_GAIN_DB_PER_PCT * GREY_PER_DB, abs=1.0)


def _floor_ping(client, cfg: RaycastConfig, *, seed: int = 0, textured: bool = True, at=SONAR_AT):
    pybullet.resetSimulation(physicsClientId=client)
    floor = add_box(client, [30.0, 30.0, 0.1], [0.0, 0.0, SONAR_AT[2] - 2.0 - 0.1])
    sonar = make(client, config=cfg, seed=seed, textured_body_ids=(floor,) if textured else ())
    return sonar.ping(at, tilt_quaternion(math.radians(-25.0)))[0]


def test_rough_floor_is_patchy_fixed_in_the_world_and_off_without_the_floor(client):
    rough = dataclasses.replace(CLEAN, floor_texture_db=6.0, floor_texture_m=0.3)
    smooth = _floor_ping(client, CLEAN)
    patchy = _floor_ping(client, rough)
    lit = (smooth > 40) & (patchy > 0) & (patchy < 255) & (smooth < 255)
    assert lit.sum() > 2000
    # Per cell, the texture's factor in dB: its spread is the configured std, less what the
    # bilinear lookup and the footprint's averaging along range take off.
    factor_db = (patchy[lit].astype(float) - smooth[lit].astype(float)) / GREY_PER_DB
    assert 0.5 * 6.0 < factor_db.std() < 6.0
    # The floor's variance: across the central beams (+-10 deg, where a row of the smooth floor is
    # nearly uniform) the spread of grey levels per range row is several times larger.
    centre = np.abs(SPEC.bearings_rad) < math.radians(10.0)
    rows = np.all(lit[:, centre], axis=1)
    spread_smooth = smooth[rows][:, centre].astype(float).std(axis=1).mean()
    spread_patchy = patchy[rows][:, centre].astype(float).std(axis=1).mean()
    assert rows.sum() > 30 and spread_patchy > 2.0 * spread_smooth
    # The same seed, the same floor; another seed, another floor; a body not given as textured: smooth.
    assert np.array_equal(_floor_ping(client, rough), patchy)
    assert not np.array_equal(_floor_ping(client, rough, seed=1), patchy)
    assert np.array_equal(_floor_ping(client, rough, textured=False), smooth)
    # Fixed in W: moving the sonar 0.6 m along x leaves the smooth floor's image as it is (the
    # floor is the same everywhere); a texture that moved with the sonar would leave the rough
    # one as it is too, but the rough floor shows other patches.
    moved = _floor_ping(client, rough, at=(0.6, 0.0, SONAR_AT[2]))
    moved_smooth = _floor_ping(client, CLEAN, at=(0.6, 0.0, SONAR_AT[2]))
    assert np.array_equal(moved_smooth, smooth)
    assert not np.array_equal(moved, patchy)


# ---------------------------------------------------------------------------- labels


def test_labels_mark_first_hits_by_class_and_respect_shadows(client):
    wall = add_wall_ahead(client, 8.0)
    pillar = add_box(client, [0.5, 0.5, 30.0], [SONAR_AT[0] + 4.0, 0.0, SONAR_AT[2]])
    add_box(client, [0.2, 0.2, 30.0], [SONAR_AT[0] + 3.0, -2.0, SONAR_AT[2]])  # clutter: not in classes
    sonar = make(client, classes={wall: 1, pillar: 2})
    polar, _fan = sonar.ping(SONAR_AT, IDENTITY)
    labels = sonar.last_labels()
    assert labels.shape == polar.shape and labels.dtype == np.uint8
    assert set(np.unique(labels)) == {0, 1, 2}
    b = SPEC.bearings_rad
    rows = np.arange(SPEC.n_bins)[:, None]
    wall_bin = expected_bin(SPEC, 8.0 / np.cos(b))
    shadow = np.abs(b) < math.radians(4.0)
    post_b = math.atan2(-2.0, 3.0)
    beside = (np.abs(b) > math.radians(12.0)) & (8.0 / np.cos(b) < SPEC.range_max_m - 0.2)
    beside &= np.abs(b - post_b) > math.radians(5.0)  # not in the clutter post's shadow either
    wall_rows = np.abs(rows - wall_bin) <= 2
    assert np.all(np.any((labels == 1) & wall_rows, axis=0)[beside])
    assert not np.any(labels[:, shadow] == 1), "the wall behind the pillar is in its shadow: no label"
    assert np.all(np.any(labels == 2, axis=0)[shadow])
    assert not np.any(labels[(labels > 0) & ~wall_rows & (labels == 1)])
    # The clutter post's echo is in the image but not in the labels.
    post = np.abs(b - post_b) < math.radians(1.0)
    assert polar[:, post].max() > 200 and not np.any(labels[:, post] == 2)
    # Labelled cells are bright in a clean render; unlabelled cells off the echoes are dark.
    assert np.percentile(polar[labels > 0], 5) > 100
    near_label = np.zeros(labels.shape, dtype=bool)
    for dr in range(-5, 6):  # within 5 bins and 3 beams of a labelled cell: the blurs' reach
        for db in range(-3, 4):
            near_label |= np.roll(labels > 0, (dr, db), axis=(0, 1))
    off_echoes = ~near_label & (np.abs(b - post_b) > math.radians(5.0))[None, :]
    assert np.all(polar[off_echoes] < 60)


def test_labels_follow_the_visibility_threshold_and_the_gain(client):
    wall = add_wall_ahead(client, 6.0)
    sonar = make(client, classes={wall: 1}, reflectivity={wall: 1e-5})
    sonar.ping(SONAR_AT, IDENTITY)
    faint = sonar.last_labels()
    assert not faint.any(), "an echo below LABEL_MIN_GREY is not labelled"
    assert sonar.last_labels(min_grey=0.0).any()
    sonar.set_config(dataclasses.replace(CLEAN, backend="pybullet", unit_gain_pct=100.0))  # +20 dB
    sonar.ping(SONAR_AT, IDENTITY)
    assert sonar.last_labels().any()
    assert LABEL_MIN_GREY == 40.0


def test_label_fan_is_nearest_neighbour_on_the_renderers_maps(client):
    wall = add_wall_ahead(client, 6.0)
    post = add_box(client, [0.2, 0.2, 30.0], [SONAR_AT[0] + 3.0, 1.0, SONAR_AT[2]])
    sonar = make(client, classes={wall: 1, post: 7})
    _, fan = sonar.ping(SONAR_AT, IDENTITY)
    mask = sonar.label_fan(sonar.last_labels())
    assert mask.shape == fan.shape and mask.dtype == np.uint8
    assert set(np.unique(mask)) == {0, 1, 7}, "class ids are never blended"
    assert not np.any(mask[~sonar.renderer.valid_mask])
    # Each labelled fan pixel lies on the range of its class's echo.
    r, _b = sonar.renderer.pixel_to_range_bearing(*np.meshgrid(np.arange(fan.shape[1]), np.arange(fan.shape[0])))
    assert np.all(np.abs(r[mask == 1] * np.cos(_b[mask == 1]) - 6.0) < 0.1)
    assert np.percentile(fan[mask > 0], 5) > 100


def test_label_errors_name_the_argument(client):
    wall = add_wall_ahead(client, 6.0)
    sonar = make(client, classes={wall: 1})
    with pytest.raises(RuntimeError, match="last_labels"):
        sonar.last_labels()
    sonar.ping(SONAR_AT, IDENTITY)
    with pytest.raises(ValueError, match="min_grey"):
        sonar.last_labels(min_grey=300.0)
    with pytest.raises(ValueError, match="labels"):
        sonar.label_fan(np.zeros((3, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match=r"classes\[0\]"):
        make(client, classes={0: 256})
    with pytest.raises(ValueError, match="textured_body_ids"):
        make(client, textured_body_ids=(-1,))
    with pytest.raises(ValueError, match="classes"):
        make(client, classes=[1, 2])


# ---------------------------------------------------------------------------- the compiled model


def _require_compiled() -> None:
    from core import native

    if native.find_compiler() is None:
        pytest.skip("no C compiler here: the compiled acoustic model cannot be built")
    assert prepare_native() is None, native_error()


def _bits(a: np.ndarray) -> np.ndarray:
    """The raw bits of a float array (so that -0.0 != 0.0 and NaNs compare by payload)."""
    return np.ascontiguousarray(a).view(np.uint32 if a.dtype == np.float32 else np.uint64)


_CONFIGS = st.fixed_dictionaries(
    {
        "elevation_rays": st.sampled_from([1, 3, 8, 32]),
        "incidence_exponent": st.sampled_from([0.0, 0.5, 1.0, 1.3, 2.0, 3.0]),
        "spreading_exponent": st.sampled_from([0.0, 0.7, 1.0, 2.0]),
        "absorption_db_per_m": st.sampled_from([0.0, 0.1, 1.7]),
        "vertical_beam_sigma": st.sampled_from([0.2, 0.5, 3.0]),
        "gain": st.sampled_from([0.0, 0.01, 1.0, 7.0]),
        "speckle": st.booleans(),
        "background_level": st.sampled_from([0.0, 14.0]),
        "background_std": st.sampled_from([0.0, 7.0]),
        "noise_bank": st.sampled_from([0, 2]),
        "azimuth_blur": st.booleans(),
        "range_blur_bins": st.sampled_from([0.0, 0.7, 2.5]),
        "multipath_gain": st.sampled_from([0.0, 0.4]),
        "near_band_echo": st.sampled_from([0.0, 0.02]),
        "tvg_db_per_decade": st.sampled_from([0.0, -12.0, 20.0]),
        "unit_gain_pct": st.sampled_from([50.0, 13.0, 90.0]),
        "floor_texture_db": st.sampled_from([0.0, 5.0]),
        "floor_texture_m": st.sampled_from([0.05, 0.4]),
    }
)


@settings(max_examples=60, deadline=None)
@given(
    fields=_CONFIGS,
    seed=st.integers(0, 2**32 - 1),
    range_min_m=st.sampled_from([0.0, 0.7]),
    unknown=st.booleans(),
)
def test_compiled_model_gives_the_numpy_images_bit_for_bit_on_any_hits(fields, seed, range_min_m, unknown):
    """Random first hits (no hit, hits beyond the range or inside the near range, an ignored body,
    bodies past the reflectivity table, grazing and head-on normals, the textured floor) through
    the compiled and the numpy model of raycasters alike: the same echo bits, images and labels."""
    _require_compiled()
    spec = SonarSpec(n_beams=48, n_bins=96, range_max_m=10.0, range_min_m=range_min_m)
    config = dataclasses.replace(RaycastConfig(), **fields)
    rng = np.random.default_rng(seed)
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        kw = {
            "spec": spec,
            "config": config,
            "seed": seed % 1000,
            "reflectivity": {1: 0.7, 2: 0.35, 4: 0.0},
            "ignore_body_ids": (3,),
            "textured_body_ids": (2,),
            "classes": {1: 1, 2: 3, 5: 2} if not unknown else {1: 4},
        }
        compiled, reference = make(cid, native=True, **kw), make(cid, native=False, **kw)
        assert compiled.native and not reference.native
        n = compiled.rays_per_ping
        pos = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-9.0, 0.5)])
        q = rng.normal(size=4)
        rot = quat_to_matrix(q / np.linalg.norm(q))
        dirs = compiled.ray_directions_s @ rot.T
        body = rng.choice(np.array([-1, 0, 1, 2, 3, 4, 5, 9, 60]), size=n)
        frac = rng.uniform(0.0, 1.0, n)
        frac[rng.random(n) < 0.1] = 1.0
        near = rng.random(n) < 0.05  # within or just past the near range (range_min_m / range_max_m = 0.07)
        frac[near] = rng.uniform(0.0, 0.08, int(near.sum()))
        normal = rng.normal(size=(n, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        head_on = rng.random(n) < 0.1
        normal[head_on] = -dirs[head_on]
        grazing = rng.random(n) < 0.1  # the normal perpendicular to the ray: the footprint's slope cap
        side = np.cross(dirs[grazing], rng.normal(size=(int(grazing.sum()), 3)))
        normal[grazing] = side / np.linalg.norm(side, axis=1, keepdims=True)
        normal[body < 0] = 0.0
        frac[body < 0] = 1.0
        cast = (pos, rot, dirs, body, frac, normal)
        for sonar in (compiled, reference):
            sonar.reset(seed % 1000)
        echoes = [sonar._echo(*cast) for sonar in (compiled, reference)]
        assert compiled.last_hits == reference.last_hits
        assert echoes[0].dtype == echoes[1].dtype == np.float32
        assert np.array_equal(_bits(echoes[0]), _bits(echoes[1]))
        bgs = [sonar._background() for sonar in (compiled, reference)]
        levels = [sonar._levels(e, b) for sonar, e, b in zip((compiled, reference), echoes, bgs, strict=True)]
        assert np.array_equal(levels[0], levels[1])
        assert np.array_equal(compiled.labels_of(cast), reference.labels_of(cast))
        a, b = compiled._footprints(*cast), reference._footprints(*cast)
        assert np.array_equal(a[0], b[0])
        if b[1] is not None:
            for x, y in zip(a[1], b[1], strict=True):
                assert x.dtype == y.dtype
                assert np.array_equal(_bits(x), _bits(y)) if x.dtype.kind == "f" else np.array_equal(x, y)
        else:
            assert a[1] is None
    finally:
        pybullet.disconnect(cid)


@settings(max_examples=25, deadline=None)
@given(
    fields=_CONFIGS,
    seed=st.integers(0, 2**16),
    x=st.floats(-4.0, 2.0),
    y=st.floats(-2.0, 2.0),
    depth_m=st.floats(2.0, 7.5),
    yaw_deg=st.floats(-180.0, 180.0),
    tilt_deg=st.floats(-50.0, 10.0),
)
def test_compiled_model_gives_the_numpy_pings_bit_for_bit(fields, seed, x, y, depth_m, yaw_deg, tilt_deg):
    """Whole pings from random poses in a world of walls, a pillar and a textured floor, with
    random acoustic models: the compiled and the numpy model give the same polar and fan images
    and labels, ping after ping."""
    _require_compiled()
    from core.geometry import quat_from_euler, quat_multiply

    cid = pybullet.connect(pybullet.DIRECT)
    try:
        _golden_world(cid)
        floor = add_box(cid, [30.0, 30.0, 0.1], [0.0, 0.0, -8.3])
        wall = add_box(cid, [0.1, 30.0, 30.0], [-6.0, 0.0, -5.0], yaw_rad=0.3)
        config = dataclasses.replace(RaycastConfig(), **fields)
        kw = {"config": config, "seed": seed, "textured_body_ids": (floor,), "classes": {wall: 1, 1: 2}}
        compiled, reference = make(cid, native=True, **kw), make(cid, native=False, **kw)
        q = quat_multiply(quat_from_euler(0.0, 0.0, math.radians(yaw_deg)), tilt_quaternion(math.radians(tilt_deg)))
        for step in range(2):
            at = (x + 0.3 * step, y, -depth_m)
            (pa, fa), (pb, fb) = compiled.ping(at, q), reference.ping(at, q)
            assert np.array_equal(pa, pb) and np.array_equal(fa, fb)
            assert np.array_equal(compiled.last_labels(), reference.last_labels())
    finally:
        pybullet.disconnect(cid)


def test_compiled_model_on_the_pool_with_embree_rays():
    """Real pings of the pool scenario's world cast by Embree, the default model and its hard cases:
    the compiled model's images are the numpy path's."""
    _require_compiled()
    from core.geometry import quat_from_euler, quat_multiply
    from sim.scenario import load_scenario
    from sim.world import World

    scenario = load_scenario("pool")
    config = scenario.config()
    world = World(scenario, config)
    try:
        hard = dataclasses.replace(
            config.raycast, near_band_echo=0.01, tvg_db_per_decade=15.0, unit_gain_pct=70.0, floor_texture_db=4.0
        )
        for raycast in (config.raycast, hard):
            kw = {
                "spec": config.sonar.spec(),
                "config": raycast,
                "reflectivity": world.reflectivity,
                "default_reflectivity": raycast.reflectivity,
                "fan_height_px": config.sonar.fan_height_px,
                "seed": 5,
                "meshes": world.meshes,
                "textured_body_ids": (world.floor_id,),
                "classes": world.classes,
            }
            compiled = SonarRaycaster(world.client, native=True, **kw)
            reference = SonarRaycaster(world.client, native=False, **kw)
            for i, (px, yaw_deg) in enumerate([(-8.0, 0.0), (-3.0, 20.0), (4.0, -160.0), (7.0, 90.0)]):
                q = quat_multiply(quat_from_euler(0.0, 0.0, math.radians(yaw_deg)), tilt_quaternion(-0.2 * i))
                (pa, fa), (pb, fb) = compiled.ping((px, -2.0, -3.0 - i), q), reference.ping((px, -2.0, -3.0 - i), q)
                assert compiled.last_hits > 1000
                assert np.array_equal(pa, pb) and np.array_equal(fa, fb)
                assert np.array_equal(compiled.last_labels(), reference.last_labels())
    finally:
        world.close()


def test_without_a_compiler_the_numpy_model_runs_and_says_so(client, tmp_path, monkeypatch, caplog):
    """CC naming a missing compiler: the numpy path runs (the same images), native_error() says
    why, and a warning is logged once; native=False asks for nothing."""
    from sim import sonar as sonar_module

    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(sonar_module, "_NATIVE", sonar_module._NATIVE.fresh())
    add_wall_ahead(client, 5.0)
    assert make(client, native=False).native is False
    assert native_error() is None and not sonar_module._NATIVE.decided
    with caplog.at_level("WARNING", logger="sim.sonar"):
        fallback = make(client, config=RaycastConfig(), seed=2)
        make(client, config=RaycastConfig(), seed=2)
    assert fallback.native is False
    assert "no C compiler" in (native_error() or "")
    warnings = [r for r in caplog.records if "numpy path" in r.getMessage()]
    assert len(warnings) == 1 and "no C compiler" in warnings[0].getMessage()
    got = fallback.ping(SONAR_AT, IDENTITY)
    monkeypatch.setattr(sonar_module, "_NATIVE", sonar_module._NATIVE.fresh())
    monkeypatch.delenv("CC")
    if prepare_native() is None:
        expected = make(client, config=RaycastConfig(), seed=2).ping(SONAR_AT, IDENTITY)
        assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])


def test_native_must_be_a_bool(client):
    with pytest.raises(ValueError, match="native"):
        make(client, native="yes")


def test_compiled_accumulation_refuses_rays_out_of_beam_order(client):
    """The compiled difference array is built beam block by beam block: footprints not in beam
    order (never made by the raycaster) are refused, not summed wrongly."""
    _require_compiled()
    from sim import sonar as sonar_module

    kernels = sonar_module._native_kernels()
    assert kernels is not None
    density = np.array([1.0, 2.0])
    first, stop = np.array([3, 4], dtype=np.int64), np.array([5, 6], dtype=np.int64)
    acc, echo = np.zeros(17 * 16), np.zeros((16, 40), dtype=np.float32)
    args = (density.ctypes.data, first.ctypes.data, stop.ctypes.data)
    for beam, rc in (([30, 2], -1), ([2, 30], 0), ([2, 40], -1)):
        beam = np.array(beam, dtype=np.int64)
        assert kernels.accumulate(2, *args, beam.ctypes.data, 16, 40, acc.ctypes.data, echo.ctypes.data) == rc
    assert echo[3:5, 2].tolist() == [1.0, 1.0] and echo[5, 2] == 0.0 and echo[4:6, 30].tolist() == [2.0, 2.0]


def test_the_portable_c_paths_give_the_same_images_as_the_sse2_ones(client):
    """acoustic.c and fan.c take four or eight pixels at a time with SSE2 (x86-64's baseline) and
    fall back to plain C elsewhere: the same source built without __SSE2__ gives the same pings."""
    import ctypes
    from importlib import resources

    from core import native
    from core.perception import fan as fan_module
    from sim import sonar as sonar_module

    _require_compiled()

    def scalar_build(package: str, source: str, name: str):
        text = resources.files(package).joinpath(source).read_text(encoding="utf-8")
        return ctypes.CDLL(str(native.build_shared_library("#undef __SSE2__\n" + text, name=name)))

    def rebind(lib, fn):
        scalar = getattr(lib, fn.__name__)
        scalar.restype, scalar.argtypes = fn.restype, fn.argtypes
        return scalar

    kernels = sonar_module._native_kernels()
    lib = scalar_build("sim", "acoustic.c", "tiltscan_acoustic_portable")
    portable_kernels = sonar_module._Kernels(*(rebind(lib, fn) for fn in kernels))
    fan_lib = scalar_build("core.perception", "fan.c", "tiltscan_fan_portable")
    _golden_world(client)
    floor = add_box(client, [30.0, 30.0, 0.1], [0.0, 0.0, -8.3])
    for fields in ({}, {"noise_bank": 0, "floor_texture_db": 4.0, "tvg_db_per_decade": 10.0, "range_blur_bins": 0.0}):
        config = dataclasses.replace(RaycastConfig(), **fields)
        sse2 = make(client, config=config, seed=4, textured_body_ids=(floor,), spec=SonarSpec(n_beams=130, n_bins=250))
        portable = make(
            client, config=config, seed=4, textured_body_ids=(floor,), spec=SonarSpec(n_beams=130, n_bins=250)
        )
        portable._kernels = portable_kernels
        portable.renderer._kernel = rebind(fan_lib, fan_module._native_kernel())
        for tilt_deg in (0.0, -20.0, -40.0):
            q = tilt_quaternion(math.radians(tilt_deg))
            (pa, fa), (pb, fb) = sse2.ping(SONAR_AT, q), portable.ping(SONAR_AT, q)
            assert np.array_equal(pa, pb) and np.array_equal(fa, fb)
            assert pa.max() > 200
