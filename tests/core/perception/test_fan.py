"""FanRenderer: polar -> fan geometry (eq. 4 and 6), uneven bearing tables, map reuse."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.perception.fan import FanGeometry, FanRenderer
from core.types import SonarSpec

SPEC = SonarSpec(n_beams=128, n_bins=256, range_max_m=10.0)
HEIGHT = 256


def uneven_spec(*, n_beams: int = 96, range_min_m: float = 0.0) -> SonarSpec:
    """Bearings packed towards the edges (a sine table, like real Oculus tables are uneven)."""
    half = math.radians(65.0) / 2.0
    bearings = half * np.sin(np.linspace(-math.pi / 2.0, math.pi / 2.0, n_beams))
    return SonarSpec(
        n_beams=n_beams,
        n_bins=200,
        range_max_m=20.0,
        range_min_m=range_min_m,
        hfov_rad=2.0 * half,
        bearings_rad=bearings,
    )


def blob_centroid(fan: np.ndarray) -> tuple[float, float]:
    ys, xs = np.nonzero(fan)
    w = fan[ys, xs].astype(np.float64)
    return float(np.sum(xs * w) / w.sum()), float(np.sum(ys * w) / w.sum())


@pytest.fixture(scope="module")
def renderer() -> FanRenderer:
    return FanRenderer(SPEC, height_px=HEIGHT)


def test_shape_and_apex(renderer):
    h, w = renderer.shape
    assert (h, w) == SPEC.fan_size_px(HEIGHT)
    assert renderer.apex_px == (w / 2.0, h - 1.0)
    assert renderer.metres_per_px == pytest.approx(SPEC.range_max_m / h)
    fan = renderer.render(np.zeros((SPEC.n_bins, SPEC.n_beams), np.uint8))
    assert fan.shape == (h, w) and fan.dtype == np.uint8


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
@pytest.mark.parametrize("bin_idx,beam", [(30, 10), (128, 64), (200, 5), (240, 120), (100, 127)])
def test_single_cell_lands_at_expected_pixel(renderer, dtype, bin_idx, beam):
    polar = np.zeros((SPEC.n_bins, SPEC.n_beams), dtype)
    polar[bin_idx, beam] = 255
    fan = renderer.render(polar)
    assert fan.max() > 0
    range_m = SPEC.range_min_m + (bin_idx + 0.5) * SPEC.range_resolution_m
    x_exp, y_exp = renderer.range_bearing_to_pixel(range_m, SPEC.bearings_rad[beam])
    x, y = blob_centroid(fan)
    assert abs(x - x_exp) <= 1.0 and abs(y - y_exp) <= 1.0
    yb, xb = np.unravel_index(np.argmax(fan), fan.shape)
    assert abs(xb - x_exp) <= 1.0 and abs(yb - y_exp) <= 1.0


def test_single_cell_with_range_min():
    spec = SonarSpec(n_beams=64, n_bins=128, range_max_m=30.0, range_min_m=5.0)
    r = FanRenderer(spec, height_px=300)
    polar = np.zeros((spec.n_bins, spec.n_beams), np.uint8)
    polar[40, 20] = 255
    x, y = blob_centroid(r.render(polar))
    x_exp, y_exp = r.range_bearing_to_pixel(5.0 + 40.5 * spec.range_resolution_m, spec.bearings_rad[20])
    assert abs(x - x_exp) <= 1.0 and abs(y - y_exp) <= 1.0


@settings(max_examples=200, deadline=None)
@given(x=st.floats(0.0, 400.0), y=st.floats(0.0, 254.0))
def test_pixel_range_bearing_round_trip(renderer, x, y):
    r, b = renderer.pixel_to_range_bearing(x, y)
    x2, y2 = renderer.range_bearing_to_pixel(r, b)
    assert x2 == pytest.approx(x, abs=1e-9) and y2 == pytest.approx(y, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(r=st.floats(1e-3, 50.0), b=st.floats(-3.1, 3.1))
def test_range_bearing_pixel_round_trip(renderer, r, b):
    x, y = renderer.range_bearing_to_pixel(r, b)
    r2, b2 = renderer.pixel_to_range_bearing(x, y)
    assert r2 == pytest.approx(r, rel=1e-9, abs=1e-12) and b2 == pytest.approx(b, abs=1e-9)


def test_round_trip_vectorised(renderer):
    rng = np.random.default_rng(0)
    r = rng.uniform(0.1, 10.0, (7, 5))
    b = rng.uniform(-0.6, 0.6, (7, 5))
    x, y = renderer.range_bearing_to_pixel(r, b)
    assert x.shape == (7, 5)
    r2, b2 = renderer.pixel_to_range_bearing(x, y)
    np.testing.assert_allclose(r2, r, rtol=1e-12)
    np.testing.assert_allclose(b2, b, atol=1e-12)


def test_paper_eq6_sign(renderer):
    """Eq. 6: y_p = (W/2 - x) * Delta_r, sonar y left; x_p = (cy - y) * Delta_r on the boresight."""
    cx, cy = renderer.apex_px
    r, b = renderer.pixel_to_range_bearing(cx - 30.0, cy - 40.0)
    assert r * math.sin(b) == pytest.approx(30.0 * renderer.metres_per_px)
    assert r * math.cos(b) == pytest.approx(40.0 * renderer.metres_per_px)


def test_positive_bearing_is_left_of_centre(renderer):
    cx, _ = renderer.apex_px
    beam = int(np.argmin(np.abs(SPEC.bearings_rad - math.radians(20.0))))
    polar = np.zeros((SPEC.n_bins, SPEC.n_beams), np.uint8)
    polar[:, beam] = 255
    x, _ = blob_centroid(renderer.render(polar))
    assert x < cx - 20
    polar = np.zeros((SPEC.n_bins, SPEC.n_beams), np.uint8)
    polar[:, SPEC.n_beams - 1 - beam] = 255
    x, _ = blob_centroid(renderer.render(polar))
    assert x > cx + 20


@pytest.mark.parametrize("beam", [3, 10, 30, 70, 90])
def test_uneven_bearing_table(beam):
    spec = uneven_spec()
    r = FanRenderer(spec, height_px=400)
    polar = np.zeros((spec.n_bins, spec.n_beams), np.float32)
    polar[150, beam] = 255.0
    x, y = blob_centroid(r.render(polar))
    _, bearing = r.pixel_to_range_bearing(x, y)
    spacing = np.diff(spec.bearings_rad)
    local = spacing[min(beam, spacing.size - 1)]
    assert abs(bearing - spec.bearings_rad[beam]) < 0.5 * local
    # A linear beam -> bearing formula would put it elsewhere: the test can tell the difference.
    linear = spec.bearings_rad[0] + beam * (spec.bearings_rad[-1] - spec.bearings_rad[0]) / (spec.n_beams - 1)
    assert abs(linear - spec.bearings_rad[beam]) > 2.0 * local


def test_outside_the_fan_is_zero():
    spec = uneven_spec(range_min_m=3.0)
    r = FanRenderer(spec, height_px=300)
    fan = r.render(np.full((spec.n_bins, spec.n_beams), 255, np.uint8))
    h, w = r.shape
    ys, xs = np.mgrid[0:h, 0:w]
    rng_m, bearing = r.pixel_to_range_bearing(xs, ys)
    outside = (bearing < spec.bearings_rad[0]) | (bearing > spec.bearings_rad[-1]) | (rng_m < 3.0) | (rng_m > 20.0)
    assert np.all(fan[outside] == 0)
    assert np.array_equal(r.valid_mask, ~outside)
    inner = (np.abs(bearing) < 0.9 * spec.bearings_rad[-1]) & (rng_m > 3.5) & (rng_m < 19.5)
    assert np.all(fan[inner] == 255)


def test_maps_are_built_once(renderer):
    maps = renderer.maps
    ids = tuple(id(m) for m in maps)
    polar = np.random.default_rng(1).integers(0, 256, (SPEC.n_bins, SPEC.n_beams), dtype=np.uint8)
    first = renderer.render(polar)
    for _ in range(3):
        assert np.array_equal(renderer.render(polar), first)
    assert tuple(id(m) for m in renderer.maps) == ids
    assert renderer.maps[0] is maps[0] and renderer.maps[1] is maps[1]
    big = FanRenderer(SonarSpec(), height_px=512)
    big_maps = tuple(id(m) for m in big.maps)
    big.render(np.zeros((512, 512), np.uint8))
    assert tuple(id(m) for m in big.maps) == big_maps  # a render reuses the tables it built


def test_float_input_is_clipped(renderer):
    polar = np.full((SPEC.n_bins, SPEC.n_beams), 400.0, np.float32)
    polar[:, : SPEC.n_beams // 2] = -50.0
    fan = renderer.render(polar)
    assert fan.max() == 255 and fan.min() == 0


def test_bad_input_names_the_argument(renderer):
    with pytest.raises(ValueError, match="polar"):
        renderer.render(np.zeros((SPEC.n_bins + 1, SPEC.n_beams), np.uint8))
    with pytest.raises(ValueError, match="polar"):
        renderer.render(np.zeros((SPEC.n_bins, SPEC.n_beams), np.float64))
    with pytest.raises(ValueError, match="height_px"):
        FanRenderer(SPEC, height_px=1)
    with pytest.raises(ValueError, match="spec"):
        FanRenderer("not a spec", height_px=100)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="range_m"):
        renderer.range_bearing_to_pixel(float("nan"), 0.0)


# --------------------------------------------------------------------------------------------
# FanGeometry: any apex, per-axis scales, a cut near range
# --------------------------------------------------------------------------------------------


geometries = st.builds(
    FanGeometry,
    width_px=st.integers(2, 2000),
    height_px=st.integers(2, 2000),
    apex_x_px=st.floats(-500.0, 2500.0),
    apex_y_px=st.floats(-500.0, 2500.0),
    metres_per_px_x=st.floats(1e-3, 1.0),
    metres_per_px_y=st.floats(1e-3, 1.0),
    range_min_m=st.floats(0.0, 10.0),
    range_max_m=st.floats(10.5, 200.0),
    hfov_rad=st.floats(0.1, 3.1),
)


@settings(max_examples=300, deadline=None)
@given(g=geometries, x=st.floats(-1000.0, 3000.0), y=st.floats(-1000.0, 3000.0))
def test_geometry_pixel_range_bearing_round_trip(g, x, y):
    r, b = g.pixel_to_range_bearing(x, y)
    x2, y2 = g.range_bearing_to_pixel(r, b)
    assert x2 == pytest.approx(x, abs=1e-7) and y2 == pytest.approx(y, abs=1e-7)


@settings(max_examples=300, deadline=None)
@given(g=geometries, r=st.floats(1e-2, 200.0), b=st.floats(-3.1, 3.1))
def test_geometry_range_bearing_pixel_round_trip(g, r, b):
    x, y = g.range_bearing_to_pixel(r, b)
    r2, b2 = g.pixel_to_range_bearing(x, y)
    assert r2 == pytest.approx(r, rel=1e-9, abs=1e-9) and b2 == pytest.approx(b, abs=1e-9)


def test_geometry_scales_are_per_axis(cut_geometry):
    g = cut_geometry()
    # 10 px left of the apex is 0.5 m to the left (bearing +90 deg); 10 px up is 0.4 m ahead.
    r, b = g.pixel_to_range_bearing(g.apex_x_px - 10.0, g.apex_y_px)
    assert r == pytest.approx(0.5) and b == pytest.approx(math.pi / 2)
    r, b = g.pixel_to_range_bearing(g.apex_x_px, g.apex_y_px - 10.0)
    assert r == pytest.approx(0.4) and b == pytest.approx(0.0)
    assert g.scale_ratio == pytest.approx(1.25) and not g.isotropic
    assert g.metres_per_step == 0.04 and g.step_factors == (pytest.approx(0.8), 1.0)
    assert FanGeometry.standard(width_px=10, height_px=8, range_max_m=4.0, hfov_rad=1.0).step_factors == (1.0, 1.0)


def test_geometry_valid_mask_and_outline(cut_geometry):
    g = cut_geometry()
    mask = g.valid_mask()
    assert mask.shape == g.shape == (220, 300)
    ys, xs = np.nonzero(mask)
    r, b = g.pixel_to_range_bearing(xs, ys)
    assert r.min() >= 2.5 and r.max() <= 10.0 and np.abs(b).max() <= math.radians(45.0)
    # The apex is below the image: the bottom row is inside the fan only beyond the near arc.
    assert mask[-1].any() and not mask[-1, round(g.apex_x_px)]
    outline = g.outline_px(points_per_arc=50)
    r, b = g.pixel_to_range_bearing(outline[:, 0], outline[:, 1])
    assert np.allclose(r[:50], 2.5) and np.allclose(r[50:], 10.0)
    assert np.allclose(np.abs(b[[0, 49, 50, 99]]), math.radians(45.0))
    assert g.to_dict()["hfov_deg"] == pytest.approx(90.0)


def test_standard_geometry_is_the_default_convention():
    g = FanGeometry.standard(width_px=402, height_px=256, range_max_m=10.0, hfov_rad=math.radians(70))
    assert g.apex_px == (201.0, 255.0) and g.metres_per_px_x == g.metres_per_px_y == 10.0 / 256
    assert g.range_min_m == 0.0
    r = FanRenderer(SPEC, height_px=HEIGHT)
    assert r.geometry.apex_px == r.apex_px and r.geometry.metres_per_px_y == r.metres_per_px
    assert r.geometry.shape == r.shape


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("width_px", 1, "width_px"),
        ("height_px", 2.5, "height_px"),
        ("apex_x_px", float("nan"), "apex_x_px"),
        ("metres_per_px_x", 0.0, "metres_per_px_x"),
        ("metres_per_px_y", -1.0, "metres_per_px_y"),
        ("range_min_m", 10.0, "range_min_m"),
        ("range_max_m", "far", "range_max_m"),
        ("hfov_rad", math.pi, "hfov_rad"),
        ("hfov_rad", 0.0, "hfov_rad"),
    ],
)
def test_geometry_checks_name_the_field(field, value, match, cut_geometry):
    with pytest.raises(ValueError, match=f"FanGeometry.{match}"):
        cut_geometry(**{field: value})


def test_renderer_with_the_standard_geometry_is_bit_identical():
    spec = uneven_spec(range_min_m=3.0)
    default = FanRenderer(spec, height_px=300)
    explicit = FanRenderer(spec, geometry=default.geometry)
    polar = np.random.default_rng(2).integers(0, 256, (spec.n_bins, spec.n_beams), dtype=np.uint8)
    assert np.array_equal(default.render(polar), explicit.render(polar))
    assert np.array_equal(default.valid_mask, explicit.valid_mask)


@pytest.mark.parametrize("bin_idx,beam", [(60, 10), (100, 64), (190, 120), (150, 3)])
def test_renderer_with_a_cut_resized_geometry_puts_a_cell_where_the_geometry_says(bin_idx, beam, cut_geometry):
    g = cut_geometry()
    spec = SonarSpec(n_beams=128, n_bins=200, range_max_m=10.0, hfov_rad=g.hfov_rad)
    renderer = FanRenderer(spec, geometry=g)
    assert renderer.shape == g.shape and renderer.apex_px == g.apex_px
    polar = np.zeros((spec.n_bins, spec.n_beams), np.uint8)
    polar[bin_idx, beam] = 255
    fan = renderer.render(polar)
    x_exp, y_exp = g.range_bearing_to_pixel((bin_idx + 0.5) * spec.range_resolution_m, spec.bearings_rad[beam])
    x, y = blob_centroid(fan)
    assert abs(x - x_exp) <= 1.0 and abs(y - y_exp) <= 1.0


def test_renderer_with_a_geometry_blanks_outside_its_fan(cut_geometry):
    g = cut_geometry()
    spec = SonarSpec(n_beams=128, n_bins=200, range_max_m=12.0, hfov_rad=math.radians(120.0))
    renderer = FanRenderer(spec, geometry=g)
    fan = renderer.render(np.full((spec.n_bins, spec.n_beams), 200, np.uint8))
    assert np.array_equal(renderer.valid_mask, g.valid_mask())  # the geometry is inside the spec's span
    assert np.all(fan[~g.valid_mask()] == 0)
    assert np.all(fan[g.valid_mask()] > 0)
    with pytest.raises(ValueError, match="height_px"):
        FanRenderer(spec, height_px=100, geometry=g)
    with pytest.raises(ValueError, match="geometry"):
        FanRenderer(spec, geometry="wide")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="height_px"):
        FanRenderer(spec)


# --------------------------------------------------------------------------------------------
# The compiled render of uint8 images (fan.c): cv2.remap's image, bit for bit
# --------------------------------------------------------------------------------------------


def _require_compiled_render() -> None:
    from core import native
    from core.perception.fan import native_error, prepare_native

    if native.find_compiler() is None:
        pytest.skip("no C compiler here: the compiled fan render cannot be built")
    assert prepare_native() is None, native_error()


def _images(spec: SonarSpec, seed: int) -> list[np.ndarray]:
    """Random, saturated, alternating and smooth polar images."""
    rng = np.random.default_rng(seed)
    shape = (spec.n_bins, spec.n_beams)
    checker = (np.indices(shape).sum(axis=0) % 2 * 255).astype(np.uint8)
    ramp = np.broadcast_to(np.linspace(0, 255, spec.n_beams).astype(np.uint8), shape)
    return [rng.integers(0, 256, shape, dtype=np.uint8), np.full(shape, 255, np.uint8), checker, ramp.copy()]


@settings(max_examples=30, deadline=None)
@given(
    n_beams=st.integers(2, 300),
    n_bins=st.integers(16, 400),
    range_min_m=st.sampled_from([0.0, 0.3, 4.0]),
    hfov_deg=st.floats(5.0, 170.0),
    height_px=st.integers(16, 420),
    uneven=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_compiled_render_is_cv2_remaps_image_bit_for_bit(
    n_beams, n_bins, range_min_m, hfov_deg, height_px, uneven, seed
):
    _require_compiled_render()
    if uneven:
        spec = uneven_spec(n_beams=max(n_beams, 3), range_min_m=range_min_m)
    else:
        spec = SonarSpec(
            n_beams=n_beams, n_bins=n_bins, range_max_m=10.0, range_min_m=range_min_m, hfov_rad=math.radians(hfov_deg)
        )
    compiled, reference = FanRenderer(spec, height_px=height_px), FanRenderer(spec, height_px=height_px, native=False)
    assert compiled.native and not reference.native
    for image in _images(spec, seed):
        assert np.array_equal(compiled.render(image), reference.render(image))


@settings(max_examples=30, deadline=None)
@given(
    geometry=st.builds(
        FanGeometry,
        width_px=st.integers(2, 500),
        height_px=st.integers(2, 500),
        apex_x_px=st.floats(-100.0, 600.0),
        apex_y_px=st.floats(-100.0, 800.0),
        metres_per_px_x=st.floats(0.01, 0.2),
        metres_per_px_y=st.floats(0.01, 0.2),
        range_min_m=st.floats(0.0, 5.0),
        range_max_m=st.floats(5.5, 30.0),
        hfov_rad=st.floats(0.1, 3.1),
    ),
    seed=st.integers(0, 2**16),
)
def test_compiled_render_through_any_geometry_is_cv2_remaps_image(geometry, seed):
    """Resized fans, cut near ranges, apexes outside the image."""
    _require_compiled_render()
    spec = uneven_spec(range_min_m=1.0)
    compiled = FanRenderer(spec, geometry=geometry)
    reference = FanRenderer(spec, geometry=geometry, native=False)
    assert compiled.native
    for image in _images(spec, seed):
        assert np.array_equal(compiled.render(image), reference.render(image))


def test_compiled_render_on_simulated_pings():
    """Real sonar images (the pool's default sonar and model, embree rays) drawn both ways."""
    _require_compiled_render()
    from sim.scenario import load_scenario
    from sim.sonar import SonarRaycaster
    from sim.world import World

    scenario = load_scenario("pool")
    config = scenario.config()
    world = World(scenario, config)
    try:
        sonar = SonarRaycaster(
            world.client,
            spec=config.sonar.spec(),
            config=config.raycast,
            reflectivity=world.reflectivity,
            default_reflectivity=config.raycast.reflectivity,
            fan_height_px=config.sonar.fan_height_px,
            seed=1,
            meshes=world.meshes,
        )
        assert sonar.renderer.native
        reference = FanRenderer(config.sonar.spec(), height_px=config.sonar.fan_height_px, native=False)
        for x_m in (-8.0, -2.0, 5.0):
            polar, fan = sonar.ping((x_m, -3.0, -4.0), (1.0, 0.0, 0.0, 0.0))
            assert np.array_equal(fan, reference.render(polar)) and fan.max() > 200
    finally:
        world.close()


def test_float_images_and_the_numpy_flag_go_through_cv2(renderer):
    polar = np.random.default_rng(1).uniform(-20.0, 300.0, (SPEC.n_bins, SPEC.n_beams)).astype(np.float32)
    reference = FanRenderer(SPEC, height_px=HEIGHT, native=False)
    assert np.array_equal(renderer.render(polar), reference.render(polar))
    with pytest.raises(ValueError, match="native"):
        FanRenderer(SPEC, height_px=HEIGHT, native=None)


def test_without_a_compiler_cv2_draws_and_says_so(tmp_path, monkeypatch, caplog):
    from core.perception import fan as fan_module

    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(fan_module, "_NATIVE", fan_module._NATIVE.fresh())
    with caplog.at_level("WARNING", logger="core.perception.fan"):
        fallback = FanRenderer(SPEC, height_px=HEIGHT)
    assert not fallback.native and "no C compiler" in (fan_module.native_error() or "")
    assert any("cv2.remap" in r.getMessage() for r in caplog.records)
    image = _images(SPEC, 0)[0]
    assert np.array_equal(fallback.render(image), FanRenderer(SPEC, height_px=HEIGHT, native=False).render(image))


def test_compiled_render_draws_in_several_threads_at_once():
    """A renderer is shared (the Oculus decoder caches one per geometry): the compiled render keeps
    no state between calls, so threads drawing different images at once each get their own."""
    import threading

    _require_compiled_render()
    compiled, reference = FanRenderer(SPEC, height_px=HEIGHT), FanRenderer(SPEC, height_px=HEIGHT, native=False)
    images = [
        np.random.default_rng(seed).integers(0, 256, (SPEC.n_bins, SPEC.n_beams), dtype=np.uint8) for seed in range(4)
    ]
    expected = [reference.render(image) for image in images]
    wrong: list[int] = []

    def draw(k: int) -> None:
        for _ in range(200):
            if not np.array_equal(compiled.render(images[k]), expected[k]):
                wrong.append(k)

    threads = [threading.Thread(target=draw, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not wrong
