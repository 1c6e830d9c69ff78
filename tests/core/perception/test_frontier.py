"""Frontier extraction (Algorithm 1, eq. 4-5): geometry, the literal reference, CFAR, the CLI function."""

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from console.frontier_cmd import run_frontier_command
from core.config import FrontierConfig
from core.perception.fan import FanRenderer
from core.perception.frontier import (
    FrontierExtractor,
    beam_angles_deg,
    extract_frontier,
    first_step_px,
    frontier_reference,
    scan_angles_deg,
)
from core.types import FrontierPoints, SonarFrame, SonarSpec


def _ring_image(h, w, r_in_px, width_px=4, value=255):
    """A fan-centred ring: pixels whose distance to the apex (W/2, H-1) is in [r_in, r_in + width]."""
    ys, xs = np.mgrid[0:h, 0:w]
    rho = np.hypot(xs - w / 2.0, (h - 1.0) - ys)
    return (((rho >= r_in_px) & (rho <= r_in_px + width_px)) * value).astype(np.uint8)


def _assert_same(a: FrontierPoints, b: FrontierPoints):
    assert np.array_equal(a.pixels_xy, b.pixels_xy)
    assert np.array_equal(a.range_m, b.range_m)
    assert np.array_equal(a.bearing_rad, b.bearing_rad)
    assert np.array_equal(a.intensity, b.intensity)


# ----------------------------------------------------------------------------------------- geometry


def test_default_angles_are_algorithm_1():
    angles = FrontierExtractor(FrontierConfig()).angles_deg
    assert len(angles) == 131 and angles[0] == 25.0 and angles[-1] == 155.0
    assert np.allclose(np.diff(angles), 1.0)
    fine = scan_angles_deg(angle_min_deg=55.0, angle_max_deg=125.0, angle_step_deg=0.1)
    assert len(fine) == 701 and math.isclose(fine[-1], 125.0)


@pytest.mark.parametrize("r_in_px", [57.0, 123.3, 250.5, 333.0])
def test_ring_at_known_range_found_within_one_pixel(r_in_px):
    h, w = 400, 500
    image = _ring_image(h, w, r_in_px)
    points = extract_frontier(image, range_max_m=8.0, config=FrontierConfig(angle_step_deg=0.25))
    m_per_px = 8.0 / h
    assert len(points) > 300
    # The first pixel of the ring is centred half a pixel beyond its inner edge.
    err_px = points.range_m / m_per_px - (r_in_px + 0.5)
    assert np.all(np.abs(err_px) <= 1.0)
    # The tested pixel is on the ring, and its own range agrees too.
    x, y = points.pixels_xy.T
    assert np.all(image[y.astype(int), x.astype(int)] == 255)
    assert np.all(points.intensity == 255)


def test_fan_rendered_arcs_found_within_one_pixel_one_scan_per_beam():
    spec = SonarSpec()  # 10 m, 70 deg, 512 beams, 512 bins
    renderer = FanRenderer(spec, height_px=512)
    polar = np.zeros((spec.n_bins, spec.n_beams), np.uint8)
    near = np.arange(spec.n_beams) < spec.n_beams // 2  # right half (negative bearings): 3 m
    polar[150:154, near] = 255
    polar[350:354, ~near] = 255  # left half: about 6.8 m
    frame = SonarFrame(1.5, renderer.render(polar), spec, frame_id=7)
    extractor = FrontierExtractor(FrontierConfig(), angles_deg=beam_angles_deg(spec))
    points = extractor.step(frame)
    # The two outermost beams run along the fan's edge, where rounded pixels may fall outside it.
    assert len(points) >= spec.n_beams - 4
    assert points.t_s == 1.5 and points.frame_id == 7 and extractor.last_ms > 0.0
    expected_m = np.where(points.bearing_rad < 0.0, 150.5, 350.5) * spec.range_resolution_m
    # Away from the fan's edges and from the step between the halves (where bilinear rendering
    # blends the two arcs), every beam finds its arc within one pixel.
    gap = np.abs(points.bearing_rad[:, None] - spec.bearings_rad[None, :])
    beam = np.argmin(gap, axis=1)
    inner = (beam >= 2) & (beam < spec.n_beams - 2) & (np.abs(beam - spec.n_beams // 2) > 2)
    assert inner.sum() >= spec.n_beams - 12
    assert np.all(np.abs(points.range_m - expected_m)[inner] <= renderer.metres_per_px)
    # Bearing = theta - 90 deg: the beams' own bearings, positive to the left of the apex.
    assert np.all(gap.min(axis=1) < 1e-12) and len(np.unique(beam)) == len(points)
    left = points.bearing_rad > 0.0
    assert np.all(points.pixels_xy[left, 0] < renderer.apex_px[0])
    assert np.all(points.pixels_xy[~left, 0] >= renderer.apex_px[0])


def test_bearing_sign_left_of_apex_is_positive():
    h, w = 200, 240
    image = np.zeros((h, w), np.uint8)
    cv2.circle(image, (60, 100), 6, 255, -1)  # up and to the left of the apex (120, 199)
    points = extract_frontier(image, range_max_m=10.0)
    assert len(points) > 0
    assert np.all(points.bearing_rad > 0.0)
    theta_deg = np.degrees(points.bearing_rad) + 90.0
    expected_deg = math.degrees(math.atan2(199 - 100, 60 - 120))  # image polar angle of the blob
    assert np.all(np.abs(theta_deg - expected_deg) < 6.0)


def test_all_dark_image_gives_no_points_in_every_mode():
    image = np.zeros((128, 150), np.uint8)
    for method in ("threshold", "ca_cfar", "soca_cfar"):
        points = extract_frontier(image, range_max_m=5.0, config=FrontierConfig(method=method))
        assert len(points) == 0 and points.pixels_xy.shape == (0, 2)


def test_saturated_near_field_is_skipped_with_a_minimum_range():
    h, w = 256, 300
    m_per_px = 10.0 / h
    image = _ring_image(h, w, 120.0)
    ys, xs = np.mgrid[0:h, 0:w]
    image[np.hypot(xs - w / 2.0, (h - 1.0) - ys) < 30.0] = 255  # a 1.17 m saturated ring
    raw = extract_frontier(image, range_max_m=10.0)
    assert np.all(raw.range_m <= 2 * m_per_px)  # every ray stops in the near field
    config = FrontierConfig(min_range_m=1.5)
    skipped = extract_frontier(image, range_max_m=10.0, config=config)
    assert len(skipped) == len(raw) > 0
    assert np.all(skipped.range_m >= 1.5)
    assert np.all(np.abs(skipped.range_m / m_per_px - 120.5) <= 1.0)
    # The conversion uses R_max / H metres per pixel, and a range beyond R_max leaves nothing.
    assert first_step_px(1.5, height_px=h, range_max_m=10.0) == math.ceil(1.5 / m_per_px)
    assert len(extract_frontier(image, range_max_m=10.0, config=FrontierConfig(min_range_m=12.0))) == 0


def test_clip_to_aperture_ignores_annotations_outside_the_fan():
    spec = SonarSpec(hfov_rad=math.radians(60.0), n_beams=128, n_bins=256)
    renderer = FanRenderer(spec, height_px=256)
    image = renderer.render(np.zeros((256, 128), np.uint8)).copy()
    # A range label low on the left, beside the fan (bearings 40..50 deg, outside +-30 deg).
    cv2.putText(image, "10m", (15, 200), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 255, 2)
    ys, xs = np.nonzero(image)
    assert np.all(np.degrees(np.arctan2(renderer.apex_px[0] - xs, renderer.apex_px[1] - ys)) > 31.0)
    frame = SonarFrame(0.0, image, spec)
    assert len(FrontierExtractor(FrontierConfig()).step(frame)) == 0
    assert len(FrontierExtractor(FrontierConfig(), clip_to_aperture=False).step(frame)) > 0


def test_pre_smoothing_is_applied_before_the_search():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (90, 120), dtype=np.uint8)
    for kind, smoothed in (("median", cv2.medianBlur(image, 5)), ("gaussian", cv2.GaussianBlur(image, (5, 5), 0))):
        config = FrontierConfig(threshold=140, smoothing=kind, smoothing_kernel_px=5)
        got = extract_frontier(image, range_max_m=4.0, config=config)
        want = frontier_reference(smoothed, threshold=140, angles_deg=scan_angles_deg(), range_max_m=4.0)
        _assert_same(got, want)


# ------------------------------------------------------------------------ reference == vectorised


_image_cases = st.tuples(
    st.integers(0, 2**32 - 1),  # seed
    st.integers(2, 40),  # H
    st.integers(2, 48),  # W
    st.floats(0.0, 1.0),  # fraction of bright pixels
)


def _random_image(seed, h, w, bright):
    rng = np.random.default_rng(seed)
    low = rng.integers(0, 128, (h, w))
    high = rng.integers(128, 256, (h, w))
    return np.where(rng.random((h, w)) < bright, high, low).astype(np.uint8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=_image_cases,
    threshold=st.integers(0, 255),
    angle_min=st.floats(0.0, 180.0),
    span=st.floats(0.0, 180.0),
    step=st.floats(0.05, 10.0),
    min_range_frac=st.sampled_from([0.0, 0.0, 0.1, 0.37, 0.9, 1.5]),
)
def test_reference_and_vectorised_agree_exactly_in_threshold_mode(
    case, threshold, angle_min, span, step, min_range_frac
):
    image = _random_image(*case)
    range_max_m = 3.7
    config = FrontierConfig(
        threshold=threshold,
        angle_min_deg=angle_min,
        angle_max_deg=min(180.0, angle_min + span),
        angle_step_deg=step,
        min_range_m=min_range_frac * range_max_m,
    )
    extractor = FrontierExtractor(config)
    got = extractor.extract(image, range_max_m=range_max_m)
    want = frontier_reference(
        image,
        threshold=threshold,
        angles_deg=extractor.angles_deg,
        range_max_m=range_max_m,
        min_range_m=config.min_range_m,
    )
    _assert_same(got, want)
    assert np.all(got.intensity >= threshold)


@settings(max_examples=60, deadline=None)
@given(
    case=_image_cases, angles=st.lists(st.floats(0.0, 180.0), min_size=1, max_size=40), threshold=st.integers(0, 255)
)
def test_reference_and_vectorised_agree_on_arbitrary_angle_sets(case, angles, threshold):
    image = _random_image(*case)
    got = extract_frontier(image, range_max_m=1.0, angles_deg=angles, config=FrontierConfig(threshold=threshold))
    want = frontier_reference(image, threshold=threshold, angles_deg=angles, range_max_m=1.0)
    _assert_same(got, want)


@settings(max_examples=60, deadline=None)
@given(
    case=_image_cases,
    method=st.sampled_from(["ca_cfar", "soca_cfar"]),
    guard=st.integers(0, 4),
    train=st.integers(1, 8),
    scale=st.floats(0.5, 4.0),
    floor=st.integers(0, 200),
    min_range_frac=st.sampled_from([0.0, 0.2]),
)
def test_cfar_matches_a_cell_by_cell_reference(case, method, guard, train, scale, floor, min_range_frac):
    image = _random_image(*case)
    config = FrontierConfig(
        method=method,
        cfar_guard_px=guard,
        cfar_train_px=train,
        cfar_scale=scale,
        min_range_m=min_range_frac * 2.0,
        angle_step_deg=3.0,
    )
    extractor = FrontierExtractor(config, cfar_floor=floor)
    got = extractor.extract(image, range_max_m=2.0)
    want = frontier_reference(
        image,
        threshold=180,
        angles_deg=extractor.angles_deg,
        range_max_m=2.0,
        min_range_m=config.min_range_m,
        method=method,
        cfar_guard_px=guard,
        cfar_train_px=train,
        cfar_scale=scale,
        cfar_floor=floor,
    )
    _assert_same(got, want)


def test_uneven_beam_table_one_scan_per_beam_agrees_with_reference():
    bearings = np.radians(np.cumsum(np.r_[-30.0, np.random.default_rng(4).uniform(0.2, 0.3, 255)]))
    spec = SonarSpec(hfov_rad=math.radians(62.0), n_beams=256, bearings_rad=bearings)
    angles = beam_angles_deg(spec)
    assert np.allclose(angles, 90.0 + np.degrees(bearings))
    image = _random_image(11, 300, 320, 0.02)
    got = extract_frontier(image, range_max_m=2.0, angles_deg=angles)
    _assert_same(got, frontier_reference(image, threshold=180, angles_deg=angles, range_max_m=2.0))


# ------------------------------------------------------------------------------------------- CFAR


def test_cfar_finds_a_weak_target_where_a_fixed_threshold_fails():
    spec = SonarSpec(range_max_m=10.0, hfov_rad=math.radians(60.0), n_beams=256, n_bins=512)
    renderer = FanRenderer(spec, height_px=512)
    rng = np.random.default_rng(3)
    range_m = (np.arange(spec.n_bins) + 0.5) * spec.range_resolution_m
    clutter = 20.0 + 130.0 * np.exp(-range_m / 1.5)  # strong near field, quiet far field
    polar = rng.gamma(4.0, 0.25, size=(spec.n_bins, spec.n_beams)) * clutter[:, None]
    i0 = int(7.0 / spec.range_resolution_m)
    polar[i0 : i0 + 5] += 90.0  # weak target at 7 m: about 110 grey levels on a background of 20
    frame = SonarFrame(0.0, renderer.render(np.clip(polar, 0, 255).astype(np.float32)), spec)
    target_m, tol_m = i0 * spec.range_resolution_m, 3 * renderer.metres_per_px

    def on_target(points):
        return int(np.sum(np.abs(points.range_m - target_m) <= tol_m))

    n_rays = len(FrontierExtractor(FrontierConfig()).angles_for(spec.hfov_rad))
    for threshold in (180, 90):  # above the target: misses it (fires on clutter); below: fires on clutter
        points = FrontierExtractor(FrontierConfig(threshold=threshold)).step(frame)
        assert on_target(points) == 0
        assert np.sum(points.range_m < target_m - tol_m) >= 0.75 * n_rays
    for method in ("soca_cfar", "ca_cfar"):
        config = FrontierConfig(method=method, smoothing="gaussian", smoothing_kernel_px=5)
        points = FrontierExtractor(config).step(frame)
        assert on_target(points) >= 0.9 * n_rays


def test_soca_keeps_the_leading_edge_that_ca_masks():
    # A long bright target right after a dark gap: CA's lagging window sits on the target itself.
    h, w = 200, 200
    image = np.full((h, w), 10, np.uint8)
    ys, xs = np.mgrid[0:h, 0:w]
    rho = np.hypot(xs - w / 2.0, (h - 1.0) - ys)
    image[(rho >= 80) & (rho < 84)] = 60  # weak leading edge
    image[rho >= 84] = 200  # strong extended return behind it
    base = {"cfar_guard_px": 1, "cfar_train_px": 8, "cfar_scale": 2.5, "angle_min_deg": 60.0, "angle_max_deg": 120.0}
    soca = extract_frontier(image, range_max_m=2.0, config=FrontierConfig(method="soca_cfar", **base))
    ca = extract_frontier(image, range_max_m=2.0, config=FrontierConfig(method="ca_cfar", **base))
    m_per_px = 2.0 / h
    assert np.all(np.abs(soca.range_m / m_per_px - 80.5) <= 1.0)
    assert np.all(ca.range_m / m_per_px > 82.0)


# ----------------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "image, word",
    [
        (np.zeros((20, 20), np.float32), "uint8"),
        (np.zeros((20, 20), np.uint16), "uint8"),
        (np.zeros((20, 20, 3), np.uint8), "2-D"),
        (np.zeros((1, 20), np.uint8), "2 x 2"),
        ([[0, 1], [2, 3]], "numpy array"),
    ],
)
def test_bad_images_raise_value_error_naming_the_argument(image, word):
    with pytest.raises(ValueError, match=rf"image: .*{word}"):
        extract_frontier(image, range_max_m=1.0)
    with pytest.raises(ValueError, match=rf"image: .*{word}"):
        frontier_reference(image, threshold=180, angles_deg=[90.0], range_max_m=1.0)


def test_bad_arguments_and_config_raise_value_error_naming_them():
    image = np.zeros((20, 20), np.uint8)
    with pytest.raises(ValueError, match="range_max_m"):
        extract_frontier(image, range_max_m=0.0)
    with pytest.raises(ValueError, match=r"frontier.threshold"):
        FrontierExtractor(FrontierConfig(threshold=300))
    with pytest.raises(ValueError, match=r"frontier.method"):
        FrontierExtractor(FrontierConfig(method="cfar"))
    with pytest.raises(ValueError, match=r"frontier.smoothing_kernel_px"):
        FrontierExtractor(FrontierConfig(smoothing="median", smoothing_kernel_px=4))
    with pytest.raises(ValueError, match=r"frontier.angle_min_deg"):
        FrontierExtractor(FrontierConfig(angle_min_deg=120.0, angle_max_deg=60.0))
    with pytest.raises(ValueError, match="config"):
        FrontierExtractor({"threshold": 180})
    with pytest.raises(ValueError, match="angles_deg"):
        FrontierExtractor(FrontierConfig(), angles_deg=[90.0, 200.0])
    with pytest.raises(ValueError, match="cfar_floor"):
        FrontierExtractor(FrontierConfig(), cfar_floor=300)
    with pytest.raises(ValueError, match="frame"):
        FrontierExtractor(FrontierConfig()).step(image)
    with pytest.raises(ValueError, match="threshold"):
        frontier_reference(image, threshold=256, angles_deg=[90.0], range_max_m=1.0)


# ------------------------------------------------------------------------------------------ CLI


def test_cli_function_writes_overlay_and_json(tmp_path):
    h, w = 240, 280
    grey = _ring_image(h, w, 150.0, width_px=5)
    colour = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    colour[grey > 0] = (255, 255, 255)
    colour[10:30, 10:60] = (0, 255, 255)  # a yellow label in the corner, outside a 60 deg fan
    src = tmp_path / "fan.png"
    assert cv2.imwrite(str(src), colour)
    out = tmp_path / "overlay.png"

    result = run_frontier_command(src, range_m=6.0, hfov_deg=60.0, out=out)
    json.dumps(result)  # JSON-ready
    for key in ("image", "height_px", "width_px", "range_m", "metres_per_pixel", "points", "count", "ms"):
        assert key in result
    assert (result["height_px"], result["width_px"]) == (h, w) and result["image"] == str(src)
    assert result["metres_per_pixel"] == pytest.approx(6.0 / h)
    assert result["count"] == len(result["points"]) == 61  # 60..120 deg, clipped to the aperture
    for p in result["points"]:
        assert set(p) == {"x_px", "y_px", "range_m", "bearing_deg", "x_m", "y_m", "intensity"}
        assert abs(p["range_m"] / result["metres_per_pixel"] - 150.5) <= 1.0
        assert abs(p["bearing_deg"]) <= 30.0 + 1e-9
        # eq. 6 of the pixel agrees with the ray's polar coordinates up to the pixel rounding
        b = math.radians(p["bearing_deg"])
        assert (
            math.hypot(p["x_m"] - p["range_m"] * math.cos(b), p["y_m"] - p["range_m"] * math.sin(b)) <= 0.71 * 6.0 / h
        )
        assert (p["y_m"] > 0) == (p["x_px"] < w / 2) or p["x_px"] == w / 2
    assert result["ms"] >= 0.0

    overlay = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert overlay is not None and overlay.shape == (h, w, 3)
    for p in result["points"]:
        b, g, r = overlay[p["y_px"], p["x_px"]].tolist()
        assert r > 200 and g < 50 and b < 50  # a red dot at every point

    cfar = run_frontier_command(src, range_m=6.0, hfov_deg=60.0, mode="cfar", threshold=50)
    assert cfar["mode"] == "cfar" and cfar["threshold"] == 50 and cfar["count"] > 0 and cfar["overlay"] is None


def test_cli_function_errors_name_the_file_or_argument(tmp_path):
    missing = tmp_path / "nope.png"
    with pytest.raises(ValueError, match=r"nope.png"):
        run_frontier_command(missing, range_m=10.0, hfov_deg=70.0)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all")
    with pytest.raises(ValueError, match=r"junk.png.*decode"):
        run_frontier_command(junk, range_m=10.0, hfov_deg=70.0)
    good = tmp_path / "ok.png"
    cv2.imwrite(str(good), np.zeros((50, 60), np.uint8))
    with pytest.raises(ValueError, match="range_m"):
        run_frontier_command(good, range_m=-1.0, hfov_deg=70.0)
    with pytest.raises(ValueError, match="hfov_deg"):
        run_frontier_command(good, range_m=10.0, hfov_deg=190.0)
    with pytest.raises(ValueError, match="mode"):
        run_frontier_command(good, range_m=10.0, hfov_deg=70.0, mode="magic")
    with pytest.raises(ValueError, match="threshold"):
        run_frontier_command(good, range_m=10.0, hfov_deg=70.0, threshold=999)
    assert run_frontier_command(good, range_m=10.0, hfov_deg=70.0)["count"] == 0


def test_frontier_points_are_the_shared_type():
    image = _ring_image(64, 80, 30.0)
    points = extract_frontier(image, range_max_m=3.0, t_s=2.5, frame_id=3)
    assert isinstance(points, FrontierPoints) and points.t_s == 2.5 and points.frame_id == 3
    assert points.pixels_xy.dtype == np.float64 and points.intensity.dtype == np.uint8
    assert dataclasses.is_dataclass(points)


# ------------------------------------------------------------------- detection stages for real images


def _speckle_fan(h, w, *, seed, scale=20.0):
    """Rayleigh speckle over the whole image (mean about 1.25 x scale), never exactly 0."""
    rng = np.random.default_rng(seed)
    return np.clip(rng.rayleigh(scale, (h, w)), 1.0, 255.0).astype(np.uint8)


def _rho(h, w):
    ys, xs = np.mgrid[0:h, 0:w]
    return np.hypot(xs - w / 2.0, (h - 1.0) - ys)


_STAGE_FIELDS = (
    "cfar_guard_px",
    "cfar_train_px",
    "cfar_scale",
    "cfar_floor",
    "cfar_background",
    "skip_zero_px",
    "relative_factor",
    "relative_k",
    "background_percentile",
    "background_rings_px",
    "min_run_px",
    "shadow_m",
    "shadow_len_px",
    "shadow_factor",
    "strong_factor",
    "strong_shadow_m",
    "lead_factor",
    "lead_m",
    "lead_guard_m",
    "consistency_beams",
    "consistency_min",
    "consistency_m",
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=_image_cases,
    method=st.sampled_from(["threshold", "ca_cfar", "soca_cfar", "relative"]),
    threshold=st.integers(0, 255),
    guard=st.integers(0, 3),
    train=st.integers(1, 6),
    scale=st.floats(0.5, 3.0),
    floor=st.integers(0, 150),
    cfar_background=st.booleans(),
    skip_zero=st.booleans(),
    relative_factor=st.floats(0.0, 3.0),
    relative_k=st.floats(0.0, 3.0),
    percentile=st.floats(0.0, 100.0),
    rings=st.integers(0, 3),
    min_run=st.integers(1, 4),
    shadow=st.sampled_from([0.0, 0.005, 0.02, 0.05, 0.12]),
    shadow_len=st.integers(1, 4),
    shadow_factor=st.floats(0.0, 2.0),
    strong=st.floats(0.0, 4.0),
    strong_shadow=st.sampled_from([0.0, 0.005, 0.02, 0.08]),
    lead=st.sampled_from([0.0, 0.5, 1.0, 1.4, 2.5]),
    lead_m=st.sampled_from([0.0, 0.01, 0.1, 0.3]),
    lead_guard_m=st.sampled_from([0.0, 0.04, 0.1]),
    beams=st.integers(0, 3),
    agree=st.integers(1, 6),
    within=st.floats(0.0, 1.0),
    min_range_frac=st.sampled_from([0.0, 0.15, 0.5]),
    zero_rows=st.integers(0, 10),
)
def test_every_stage_matches_the_literal_reference(
    case,
    method,
    threshold,
    guard,
    train,
    scale,
    floor,
    cfar_background,
    skip_zero,
    relative_factor,
    relative_k,
    percentile,
    rings,
    min_run,
    shadow,
    shadow_len,
    shadow_factor,
    strong,
    strong_shadow,
    lead,
    lead_m,
    lead_guard_m,
    beams,
    agree,
    within,
    min_range_frac,
    zero_rows,
):
    image = _random_image(*case)
    image[image.shape[0] - zero_rows :] = 0  # a cut near range: zeros next to the apex
    config = FrontierConfig(
        method=method,
        threshold=threshold,
        angle_step_deg=2.5,
        min_range_m=min_range_frac * 2.0,
        cfar_guard_px=guard,
        cfar_train_px=train,
        cfar_scale=scale,
        cfar_floor=floor,
        cfar_background=cfar_background,
        skip_zero_px=skip_zero,
        relative_factor=relative_factor,
        relative_k=relative_k,
        background_percentile=percentile,
        background_rings_px=rings,
        min_run_px=min_run,
        shadow_m=shadow,
        shadow_len_px=shadow_len,
        shadow_factor=shadow_factor,
        strong_factor=strong,
        strong_shadow_m=strong_shadow,
        lead_factor=lead,
        lead_m=lead_m,
        lead_guard_m=lead_guard_m,
        consistency_beams=beams,
        consistency_min=min(agree, max(1, 2 * beams)),
        consistency_m=within,
    )
    extractor = FrontierExtractor(config)
    got = extractor.extract(image, range_max_m=2.0)
    want = frontier_reference(
        image,
        threshold=threshold,
        angles_deg=extractor.angles_deg,
        range_max_m=2.0,
        min_range_m=config.min_range_m,
        method=method,
        **{name: getattr(config, name) for name in _STAGE_FIELDS},
    )
    _assert_same(got, want)
    assert np.all(got.range_m >= config.min_range_m - 1e-12)  # the blanking holds in every mode


@pytest.mark.parametrize("shadow_px, strong_px", [(6, 6), (6, 10), (6, 12), (6, 20), (10, 4)])
def test_strong_shadow_reach_longer_shorter_or_equal_matches_the_literal_reference(shadow_px, strong_px):
    # The strong test's reach against the weak test's distance: equal, up to twice it (a shifted
    # minimum), longer (a second erosion) and shorter (an erosion of its own).
    h, w = 120, 140
    image = _random_image(7 + strong_px, h, w, 0.5)
    mpp = 2.0 / h
    config = FrontierConfig(
        method="relative",
        background_percentile=60.0,
        relative_factor=1.0,
        cfar_floor=40,
        min_run_px=2,
        angle_step_deg=2.0,
        shadow_m=shadow_px * mpp,
        shadow_len_px=3,
        shadow_factor=0.5,
        strong_factor=1.2,
        strong_shadow_m=strong_px * mpp,
    )
    extractor = FrontierExtractor(config)
    got = extractor.extract(image, range_max_m=2.0)
    want = frontier_reference(
        image,
        threshold=config.threshold,
        angles_deg=extractor.angles_deg,
        range_max_m=2.0,
        method="relative",
        **{name: getattr(config, name) for name in _STAGE_FIELDS},
    )
    _assert_same(got, want)
    assert len(got) > 0
    without = extract_frontier(image, range_max_m=2.0, config=dataclasses.replace(config, strong_shadow_m=0.0))
    assert not np.array_equal(got.range_m, without.range_m) or len(got) != len(without)  # the stage acts here


def test_default_config_keeps_the_paper_threshold_bit_identical():
    image = _speckle_fan(200, 240, seed=3, scale=60.0)
    got = FrontierExtractor(FrontierConfig()).extract(image, range_max_m=5.0)
    want = frontier_reference(image, threshold=180, angles_deg=scan_angles_deg(), range_max_m=5.0)
    _assert_same(got, want)
    assert len(got) > 0


def test_min_run_skips_a_single_speckle_grain():
    h, w = 200, 200
    image = np.full((h, w), 20, np.uint8)
    rho = _rho(h, w)
    image[(rho >= 120) & (rho < 126)] = 230  # the target: a 6 px thick arc
    grain_y, grain_x = h - 1 - 60, w // 2  # one bright pixel on the 90 deg ray, at 60 px
    image[grain_y, grain_x] = 250
    angles = [90.0]
    one = extract_frontier(image, range_max_m=2.0, angles_deg=angles, config=FrontierConfig())
    assert one.pixels_xy.tolist() == [[grain_x, grain_y]]  # the paper's threshold takes the grain
    run = extract_frontier(image, range_max_m=2.0, angles_deg=angles, config=FrontierConfig(min_run_px=3))
    assert run.pixels_xy.tolist() == [[w // 2, h - 1 - 120]]  # the run's first sample, on the target
    too_long = extract_frontier(image, range_max_m=2.0, angles_deg=angles, config=FrontierConfig(min_run_px=8))
    assert len(too_long) == 0  # no run of 8 anywhere


def test_relative_mode_finds_a_dim_target_that_threshold_180_misses():
    h, w = 300, 360
    image = _speckle_fan(h, w, seed=11, scale=24.0).astype(np.float64)  # background median about 28
    # (the object covers 40 % of the scanned rays at its range: the ring's 30th percentile is still background)
    ys, xs = np.mgrid[0:h, 0:w]
    rho = _rho(h, w)
    bearing_deg = np.degrees(np.arctan2(w / 2.0 - xs, (h - 1.0) - ys))
    arc = (rho >= 200) & (rho < 206) & (np.abs(bearing_deg) <= 12.0)  # a dim object across 24 deg
    image[arc] = 2.2 * 28 + np.random.default_rng(2).normal(0.0, 4.0, arc.sum())  # about 2x the background
    image = np.clip(image, 0, 255).astype(np.uint8)
    mpp = 6.0 / h
    paper = extract_frontier(image, range_max_m=6.0, hfov_rad=math.radians(60.0))
    assert len(paper) == 0  # I_th = 180 is far above it
    config = FrontierConfig(
        method="relative",
        relative_factor=2.0,
        background_percentile=30.0,
        min_run_px=3,
        smoothing="median",
        smoothing_kernel_px=5,
    )
    rel = extract_frontier(image, range_max_m=6.0, hfov_rad=math.radians(60.0), config=config)
    on_object = np.abs(np.degrees(rel.bearing_rad)) <= 11.0
    assert on_object.sum() == 23  # every ray across the object has a point ...
    assert np.all(np.abs(rel.range_m[on_object] / mpp - 200.0) <= 2.0)  # ... on its front edge
    assert (~on_object).sum() <= 3  # and speckle elsewhere rarely makes a 3-sample run that bright


def test_shadow_stage_skips_a_lit_floor_and_takes_the_dim_object_that_casts_a_shadow():
    h, w = 300, 360
    rng = np.random.default_rng(4)
    image = rng.normal(25.0, 5.0, (h, w))  # dark water
    ys, xs = np.mgrid[0:h, 0:w]
    rho = _rho(h, w)
    bearing_deg = np.degrees(np.arctan2(w / 2.0 - xs, (h - 1.0) - ys))
    image[rho >= 150] = rng.normal(90.0, 25.0, (h, w))[rho >= 150]  # a lit rough floor from 150 px on
    obj = (rho >= 200) & (rho < 232) & (np.abs(bearing_deg) <= 6.0)
    image[obj] = rng.normal(130.0, 20.0, obj.sum())  # a dim object, not much brighter than the floor ...
    shadow = (rho >= 232) & (rho < 262) & (np.abs(bearing_deg) <= 6.0)
    image[shadow] = rng.normal(12.0, 4.0, shadow.sum())  # ... with its acoustic shadow behind it
    image = np.clip(image, 0, 255).astype(np.uint8)
    mpp, hfov = 6.0 / h, math.radians(60.0)
    relative = FrontierConfig(method="relative", background_percentile=70.0, relative_factor=1.0, min_run_px=3)
    plain = extract_frontier(image, range_max_m=6.0, hfov_rad=hfov, config=relative)
    on_object = np.abs(np.degrees(plain.bearing_rad)) <= 5.0
    assert on_object.sum() >= 9 and np.sum(plain.range_m[on_object] / mpp < 195.0) >= 6  # mostly on the floor before it
    config = dataclasses.replace(relative, shadow_m=30 * mpp, shadow_len_px=8, shadow_factor=0.4, strong_factor=2.0)
    got = extract_frontier(image, range_max_m=6.0, hfov_rad=hfov, config=config)
    on_object = np.abs(np.degrees(got.bearing_rad)) <= 5.0
    assert on_object.sum() == 11  # every ray across the object ...
    # ... on its front edge (30 px deep or more: a floor sample nearer than 30 px to the shadow would pass)
    assert np.all(np.abs(got.range_m[on_object] / mpp - 200.0) <= 6.0)  # (frontier-eval matches within 9 px here)
    assert np.sum(~on_object & (np.abs(np.degrees(got.bearing_rad)) > 7.0)) <= 2  # the bare floor: no shadow
    strong = image.copy()
    wall = (rho >= 270) & (rho < 276) & (bearing_deg >= 14.5) & (bearing_deg <= 22.5)
    strong[wall] = 255  # a bright wall beyond the floor (on 8 of the 61 rays) needs no shadow
    walls = extract_frontier(strong, range_max_m=6.0, hfov_rad=hfov, config=config)
    on_wall = (np.degrees(walls.bearing_rad) >= 15.5) & (np.degrees(walls.bearing_rad) <= 21.5)
    assert on_wall.sum() == 6 and np.all(np.abs(walls.range_m[on_wall] / mpp - 270.0) <= 1.0)


def test_strong_shadow_skips_a_lit_floor_onset_and_keeps_echoes_followed_by_dark_or_the_ray_end():
    h, w = 300, 360
    rng = np.random.default_rng(6)
    image = rng.normal(15.0, 4.0, (h, w))  # dark water
    ys, xs = np.mgrid[0:h, 0:w]
    rho = _rho(h, w)
    bearing_deg = np.degrees(np.arctan2(w / 2.0 - xs, (h - 1.0) - ys))
    # A lit floor from 150 px on, and from 110 px on 10-20 deg: there most rays are still in the
    # water, so that ring's level is the water's and the floor's onset is strong against it.
    floor = (rho >= 150) | ((rho >= 110) & (bearing_deg >= 10.0) & (bearing_deg <= 20.0))
    image[floor] = rng.normal(90.0, 20.0, (h, w))[floor]
    obj = (rho >= 100) & (rho < 110) & (bearing_deg >= -20.0) & (bearing_deg <= -12.0)
    image[obj] = 160.0  # an object in the water, dark water behind it
    image[rho >= 280] = 15.0
    image[(rho >= 292) & (bearing_deg >= 4.0) & (bearing_deg <= 19.5)] = 255.0  # a wall up to the rays' end
    image = np.clip(image, 0, 255).astype(np.uint8)
    mpp, hfov = 6.0 / h, math.radians(60.0)
    config = FrontierConfig(
        method="relative",
        background_percentile=70.0,
        relative_factor=1.3,
        cfar_floor=40,
        min_run_px=3,
        shadow_m=0.35,
        shadow_len_px=8,
        shadow_factor=0.55,
        strong_factor=1.7,
    )
    for strong_shadow_m, onset_px in ((0.0, 110.0), (0.5, 292.0)):
        got = extract_frontier(
            image, range_max_m=6.0, hfov_rad=hfov, config=dataclasses.replace(config, strong_shadow_m=strong_shadow_m)
        )
        b = np.degrees(got.bearing_rad)
        onset = (b >= 11.0) & (b <= 19.0)
        assert onset.sum() == 9  # without it on the floor's onset, with it on the wall behind (the ray's end)
        assert np.all(np.abs(got.range_m[onset] / mpp - onset_px) <= 1.5)
        on_object = (b >= -19.0) & (b <= -13.0)
        assert on_object.sum() == 7 and np.all(np.abs(got.range_m[on_object] / mpp - 100.0) <= 1.5)
        on_wall = (b >= 5.0) & (b <= 9.0)
        assert on_wall.sum() == 5 and np.all(np.abs(got.range_m[on_wall] / mpp - 292.0) <= 1.5)


def test_cfar_does_not_fire_on_the_edge_of_a_cut_near_range():
    h, w = 300, 360
    image = _speckle_fan(h, w, seed=5, scale=20.0)
    rho = _rho(h, w)
    image[rho < 60] = 0  # the exported fan's cut near range
    image[(rho >= 200) & (rho < 206)] = 200
    mpp = 6.0 / h
    hfov = math.radians(60.0)
    n_rays = len(FrontierExtractor().angles_for(hfov))
    for method in ("ca_cfar", "soca_cfar"):
        base = FrontierConfig(method=method)
        plain = extract_frontier(image, range_max_m=6.0, hfov_rad=hfov, config=base)
        near = plain.range_m / mpp < 70
        assert near.sum() >= 0.6 * n_rays  # the leading window reads the cut's zeros: the near arc fires
        fixed = extract_frontier(
            image, range_max_m=6.0, hfov_rad=hfov, config=dataclasses.replace(base, skip_zero_px=True, min_run_px=2)
        )
        assert np.sum(fixed.range_m / mpp < 70) <= 0.05 * n_rays  # (almost) none on the near arc
        assert np.sum(np.abs(fixed.range_m / mpp - 200.0) <= 3.0) >= 0.9 * n_rays


def test_consistency_removes_an_isolated_single_beam_outlier():
    h, w = 200, 200
    image = np.full((h, w), 10, np.uint8)
    rho = _rho(h, w)
    image[(rho >= 150) & (rho < 154)] = 220
    image[h - 1 - 70 : h - 1 - 66, w // 2] = 220  # one beam's early echo at 90 deg
    angles = np.arange(70.0, 110.5, 1.0)
    plain = extract_frontier(image, range_max_m=4.0, angles_deg=angles)
    assert len(plain) == len(angles)
    early = plain.range_m < 2.0
    assert early.sum() == 1 and plain.bearing_rad[early][0] == 0.0
    config = FrontierConfig(consistency_beams=2, consistency_min=2, consistency_m=0.1)
    kept = extract_frontier(image, range_max_m=4.0, angles_deg=angles, config=config)
    assert len(kept) == len(angles) - 1  # the outlier's ray has no point; every ray on the arc keeps its own
    assert np.all(kept.range_m > 2.9) and 0.0 not in kept.bearing_rad.tolist()
    # the arc's ends, with neighbours on one side only, are kept with consistency_min <= beams
    assert math.radians(70.0 - 90.0) in kept.bearing_rad.tolist()


def test_ring_background_is_the_median_and_iqr_of_each_ring():
    from core.perception.frontier import _ring_background

    samples = np.array([[1, 9, 0, 4], [3, 9, 0, 4], [5, 0, 7, 4], [200, 9, 0, 4]], dtype=np.uint8)
    n_valid = np.array([4, 4, 3, 2])
    median, iqr, has = _ring_background(samples, n_valid, skip_zero=True, rings=0)
    # ring 0: 1 3 5 200 -> median rank 1 = 3, q25 rank 0 = 1, q75 rank 2 = 5; ring 2: only 7; ring 3: 4 4
    assert median.tolist() == [3, 9, 7, 4] and iqr.tolist() == [4, 0, 0, 0] and has.all()
    median, iqr, has = _ring_background(samples, n_valid, skip_zero=False, rings=0)
    assert median.tolist() == [3, 9, 0, 4]  # ring 1 of 9 9 0 9 and ring 2 of 0 0 7 counted with their zeros
    median, _, _ = _ring_background(samples, n_valid, skip_zero=True, rings=1)
    assert median[0] == 9  # rings 0 and 1 pooled: 1 3 5 9 9 9 200, rank 3


def _oculus_pings():
    import os
    from pathlib import Path

    from core.io.oculus import read_pings

    root = Path(os.environ.get("TILTSCAN_SHARED_DATA", Path(__file__).resolve().parents[3].parent / "shared" / "data"))
    path = root / "oculus" / "three_pings_8bit.raw"
    if not path.is_file():
        pytest.skip(f"the real Oculus pings are not here ({path}); set TILTSCAN_SHARED_DATA")
    return read_pings(path)


def test_robust_preset_on_real_oculus_pings_stays_on_the_bright_structure():
    """The three real pings (2 m range, 256 beams) show a bright structure from about 0.7 m to 1.2 m
    and faint streaks nearer. The band is found from the image itself: from the first range where
    the beams' median grey level (smoothed over 9 bins) reaches a quarter of its peak, to 0.1 m past
    the last range where it is above half of it."""
    from core.io.oculus import ping_to_frame
    from core.perception.frontier import preset_config

    for ping in _oculus_pings():
        median = np.convolve(np.median(ping.image.astype(np.float64), axis=1), np.ones(9) / 9.0, mode="same")
        near_m = np.flatnonzero(median >= 0.25 * median.max()).min() * ping.range_resolution_m
        far_m = (np.flatnonzero(median >= 0.5 * median.max()).max() + 1) * ping.range_resolution_m + 0.1
        assert 0.5 < near_m < 0.9 < far_m < 1.5  # what the fan shows
        frame = ping_to_frame(ping, t_s=0.0)
        extractor = FrontierExtractor(preset_config("robust"))
        points = extractor.step(frame)
        rays = len(extractor.angles_for(frame.spec.hfov_rad))
        assert len(points) >= 0.7 * rays  # most beams have a point (49-53 of 61)
        on_structure = (points.range_m >= near_m) & (points.range_m <= far_m)
        assert on_structure.mean() >= 0.9
        assert np.mean(points.range_m < near_m) <= 0.05  # few in the near band


def test_leading_window_skips_a_lit_floor_s_far_end_and_keeps_an_echo_above_the_floor_before_it():
    h, w = 300, 360
    rng = np.random.default_rng(8)
    image = rng.normal(15.0, 4.0, (h, w))  # dark water
    ys, xs = np.mgrid[0:h, 0:w]
    rho = _rho(h, w)
    bearing_deg = np.degrees(np.arctan2(w / 2.0 - xs, (h - 1.0) - ys))
    # A lit floor from 100 px on, ending at 150 px, but at 240 px on 10-25 deg: from 150 px on
    # most rays are in dark water, so there the ring's level is the water's and the far floor is
    # bright against it, with the dark behind its end as a shadow.
    far = (bearing_deg >= 10.0) & (bearing_deg <= 25.0)
    floor = (rho >= 100) & ((rho < 150) | ((rho < 240) & far))
    image[floor] = rng.normal(100.0, 12.0, (h, w))[floor]
    obj = (rho >= 200) & (rho < 206) & (bearing_deg >= 10.0) & (bearing_deg <= 15.0)
    image[obj] = 190.0  # an object on that floor, above the floor before it, its shadow behind it
    image[(rho >= 206) & (rho < 240) & (bearing_deg >= 10.0) & (bearing_deg <= 15.0)] = 15.0
    image = np.clip(image, 0, 255).astype(np.uint8)
    mpp, hfov = 6.0 / h, math.radians(60.0)
    from core.perception.frontier import preset_config

    config = dataclasses.replace(preset_config("robust"), smoothing="none")
    without = extract_frontier(
        image, range_max_m=6.0, hfov_rad=hfov, config=dataclasses.replace(config, lead_factor=0.0)
    )
    with_lead = extract_frontier(image, range_max_m=6.0, hfov_rad=hfov, config=config)

    def between(points, lo_deg, hi_deg):
        bearing = np.degrees(points.bearing_rad)
        return (bearing >= lo_deg - 1e-9) & (bearing <= hi_deg + 1e-9)

    assert between(without, 16.0, 24.0).sum() >= 6  # the far floor before its end fires without the stage
    assert not np.any(between(with_lead, 16.0, 24.0))  # ... not with it: no rise above the floor before
    on_object = between(with_lead, 11.0, 14.0)
    assert on_object.sum() == 4 and np.all(np.abs(with_lead.range_m[on_object] / mpp - 200.0) <= 2.0)
    assert np.all(without.range_m[between(without, 11.0, 14.0)] / mpp < 195.0)  # on the floor before it


@settings(max_examples=60, deadline=None)
@given(factor=st.floats(0.0, 8.0), steps=st.integers(1, 300), data=st.data())
def test_lead_limits_are_the_reference_expressions_bound(factor, steps, data):
    from core.perception.frontier import _lead_limits

    limits = _lead_limits(factor, steps)
    for value in data.draw(st.lists(st.integers(0, 255), min_size=1, max_size=8)):
        limit = int(limits[value])
        assert 0 <= limit <= 255 * steps + 1
        if limit > 0:  # every total below the limit passes ...
            assert value > factor * ((limit - 1) / steps)
        if limit <= 255 * steps:  # ... and the limit itself fails
            assert not value > factor * (limit / steps)
        total = data.draw(st.integers(0, 255 * steps))
        assert (total < limit) == (value > factor * (total / steps))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 40), cols=st.integers(1, 5), width=st.integers(1, 300))
def test_sliding_sums_are_the_sums_of_consecutive_rows(seed, rows, cols, width):
    from core.perception.frontier import _sliding_sums

    x = np.random.default_rng(seed).integers(0, 256, (rows + width - 1, cols), dtype=np.uint8)
    got = _sliding_sums(x, width)
    want = np.array([x[j : j + width].astype(np.int64).sum(axis=0) for j in range(rows)])
    assert got.shape == (rows, cols) and np.array_equal(got.astype(np.int64), want)
    assert got.dtype == (np.uint16 if 255 * width < 65535 else np.int32)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    method=st.sampled_from(["relative", "soca_cfar"]),
    percentile=st.floats(0.0, 100.0),
    rings=st.integers(0, 2),
    skip_zero=st.booleans(),
)
def test_ring_background_from_every_sth_ray_matches_the_reference(seed, method, percentile, rings, skip_zero):
    from core.perception.frontier import BACKGROUND_RAYS_MAX

    image = _random_image(seed, 24, 40, 0.2)
    config = FrontierConfig(
        method=method,
        angle_step_deg=0.25,  # 521 rays: the background reads every 5th
        background_percentile=percentile,
        background_rings_px=rings,
        skip_zero_px=skip_zero,
        relative_factor=1.2,
        cfar_background=True,
        cfar_floor=0,
    )
    extractor = FrontierExtractor(config)
    assert len(extractor.angles_deg) > 4 * BACKGROUND_RAYS_MAX
    got = extractor.extract(image, range_max_m=1.0)
    want = frontier_reference(
        image,
        threshold=180,
        angles_deg=extractor.angles_deg,
        range_max_m=1.0,
        method=method,
        **{name: getattr(config, name) for name in _STAGE_FIELDS},
    )
    _assert_same(got, want)


def test_frontier_command_runs_the_robust_preset(tmp_path):
    from console.frontier_cmd import mode_config

    image = _speckle_fan(240, 280, seed=1, scale=20.0)
    ys, xs = np.mgrid[0:240, 0:280]
    across = np.abs(np.degrees(np.arctan2(140.0 - xs, 239.0 - ys))) <= 7.5
    image[(_rho(240, 280) >= 150) & (_rho(240, 280) < 156) & across] = 200  # an object across 15 of the 61 beams
    src = tmp_path / "fan.png"
    assert cv2.imwrite(str(src), image)
    robust = run_frontier_command(src, range_m=6.0, hfov_deg=60.0, mode="robust")
    assert robust["mode"] == "robust" and robust["threshold"] == 70  # the preset's detection floor
    assert robust["count"] == 15 and all(abs(p["range_m"] / (6.0 / 240) - 150) <= 2 for p in robust["points"])
    config, floor = mode_config("robust", threshold=120)
    assert config.method == "relative" and config.cfar_floor == floor == 120
    with pytest.raises(ValueError, match="mode"):
        mode_config("best")


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_rays=st.integers(1, 140),
    length=st.integers(1, 30),
    max_offset=st.integers(0, 12),
    percentile=st.floats(0.0, 100.0),
    rings=st.integers(0, 3),
    skip_zero=st.booleans(),
)
def test_ring_background_groups_rays_by_their_absolute_step(
    seed, n_rays, length, max_offset, percentile, rings, skip_zero
):
    """With a fan geometry's per-ray step offsets (rays that enter the image late), ring j holds
    sample k of ray i when k + offset[i] = j: checked against sorting each ring's pool."""
    from core.perception.frontier import _background_stride, _per_sample, _ring_background

    rng = np.random.default_rng(seed)
    samples = rng.integers(0, 256, (n_rays, length)).astype(np.uint8)
    n_valid = rng.integers(0, length + 1, n_rays)
    offset = rng.integers(0, max_offset + 1, n_rays)
    level, iqr, has = _ring_background(
        samples, n_valid, skip_zero=skip_zero, rings=rings, percentile=percentile, step_offset=offset
    )
    assert level.shape == (length + int(offset.max()),)
    stride = _background_stride(n_rays)
    by_ring: dict[int, list[int]] = {}
    for i in range(0, n_rays, stride):
        for k in range(int(n_valid[i])):
            if not (skip_zero and samples[i, k] == 0):
                by_ring.setdefault(k + int(offset[i]), []).append(int(samples[i, k]))
    for j in range(level.size):
        pool = sorted(v for q in range(j - rings, j + rings + 1) for v in by_ring.get(q, []))
        assert has[j] == bool(pool)
        if pool:
            n = len(pool)
            assert level[j] == pool[math.floor((percentile / 100.0) * (n - 1))]
            assert iqr[j] == pool[math.floor(0.75 * (n - 1))] - pool[math.floor(0.25 * (n - 1))]
    spread = _per_sample(level, length, offset)
    assert spread.shape == (n_rays, length)
    assert all(spread[i, k] == level[k + offset[i]] for i in range(n_rays) for k in range(length))
    assert np.array_equal(_per_sample(level, length, None), level[None, :length])


@pytest.mark.parametrize("seed", [0, 1])
def test_robust_preset_on_a_full_size_fan_matches_the_literal_reference(seed):
    """At the size the preset runs at (512 x 590, 131 rays: 44 background rays, 512 rings), on
    speckle whose grey level rises with range (so the ring level, not only the grey floor, decides),
    a cut near range, lit floor patches, speckle grains and bright arcs, some with shadows behind."""
    import cv2

    from core.perception.frontier import preset_config

    h, w = 512, 590
    rng = np.random.default_rng(seed)
    rho = _rho(h, w)
    image = _speckle_fan(h, w, seed=seed, scale=25.0) * (0.6 + 2.0 * rho / h)  # a gain rising with range
    theta = np.degrees(np.arctan2((h - 1.0) - np.mgrid[0:h, 0:w][0], np.mgrid[0:h, 0:w][1] - w / 2.0))
    for _ in range(6):  # arcs across a few beams, half of them with a shadow behind
        r0, a0 = rng.uniform(60, 480), rng.uniform(40, 140)
        on = (np.abs(theta - a0) < rng.uniform(3, 15)) & (rho >= r0)
        image[on & (rho < r0 + rng.uniform(3, 10))] = rng.uniform(90, 255)
        if rng.random() < 0.5:
            image[on & (rho >= r0 + 12) & (rho < r0 + 40)] *= 0.2
    for _ in range(8):  # lit floor patches, near the ring's threshold
        r0, a0 = rng.uniform(60, 480), rng.uniform(40, 140)
        image[(np.abs(theta - a0) < 10) & (rho >= r0) & (rho < r0 + 30)] *= rng.uniform(1.3, 2.5)
    image[rng.random((h, w)) < 0.01] = 240  # speckle grains
    image = np.clip(image, 0, 255).astype(np.uint8)
    image[rho < 30] = 0  # the cut near range
    config = preset_config("robust")
    got = FrontierExtractor(config).extract(image, range_max_m=6.0)
    want = frontier_reference(
        cv2.medianBlur(image, config.smoothing_kernel_px),
        threshold=config.threshold,
        angles_deg=scan_angles_deg(),
        range_max_m=6.0,
        method="relative",
        **{name: getattr(config, name) for name in _STAGE_FIELDS},
    )
    _assert_same(got, want)
    assert len(got) >= 6


# ------------------------------------------------------------- the compiled relative mode (frontier.c)


def _compiled_or_skip():
    from core import native
    from core.perception import frontier as frontier_module

    if native.find_compiler() is None:
        pytest.skip("no C compiler here: the compiled relative mode cannot be built")
    assert frontier_module.prepare_native() is None


_RELATIVE_FIELDS = tuple(name for name in _STAGE_FIELDS if not name.startswith("cfar_") or name == "cfar_floor")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=_image_cases,
    floor=st.integers(0, 150),
    skip_zero=st.booleans(),
    relative_factor=st.floats(0.0, 3.0),
    relative_k=st.sampled_from([0.0, 0.0, 0.5, 1.7]),
    percentile=st.floats(0.0, 100.0),
    rings=st.integers(0, 3),
    min_run=st.integers(1, 4),
    shadow=st.sampled_from([0.0, 0.005, 0.02, 0.05, 0.12]),
    shadow_len=st.integers(1, 5),
    shadow_factor=st.floats(0.0, 2.0),
    strong=st.floats(0.0, 4.0),
    strong_shadow=st.sampled_from([0.0, 0.005, 0.02, 0.08]),
    lead=st.sampled_from([0.0, 0.5, 1.0, 1.4, 2.5]),
    lead_m=st.sampled_from([0.0, 0.01, 0.1, 0.3]),
    lead_guard_m=st.sampled_from([0.0, 0.04, 0.1]),
    beams=st.integers(0, 2),
    angle_step=st.sampled_from([0.7, 2.5, 9.0]),
    min_range_frac=st.sampled_from([0.0, 0.15, 0.5]),
    zero_rows=st.integers(0, 10),
    smoothing=st.sampled_from(["none", "median"]),
)
def test_compiled_relative_mode_matches_numpy_and_the_literal_reference(
    case,
    floor,
    skip_zero,
    relative_factor,
    relative_k,
    percentile,
    rings,
    min_run,
    shadow,
    shadow_len,
    shadow_factor,
    strong,
    strong_shadow,
    lead,
    lead_m,
    lead_guard_m,
    beams,
    angle_step,
    min_range_frac,
    zero_rows,
    smoothing,
):
    """Every relative-mode option: the compiled kernel, the numpy path and the literal loop give the
    same ranges, bearings, pixels and intensities (a cut near range of zeros next to the apex)."""
    _compiled_or_skip()
    image = _random_image(*case)
    image[image.shape[0] - zero_rows :] = 0
    config = FrontierConfig(
        method="relative",
        angle_step_deg=angle_step,
        min_range_m=min_range_frac * 2.0,
        cfar_floor=floor,
        skip_zero_px=skip_zero,
        relative_factor=relative_factor,
        relative_k=relative_k,
        background_percentile=percentile,
        background_rings_px=rings,
        min_run_px=min_run,
        shadow_m=shadow,
        shadow_len_px=shadow_len,
        shadow_factor=shadow_factor,
        strong_factor=strong,
        strong_shadow_m=strong_shadow,
        lead_factor=lead,
        lead_m=lead_m,
        lead_guard_m=lead_guard_m,
        consistency_beams=beams,
        smoothing=smoothing,
        smoothing_kernel_px=3,
    )
    compiled = FrontierExtractor(config)
    assert compiled.native
    numpy_path = FrontierExtractor(config, native=False)
    assert not numpy_path.native
    got = compiled.extract(image, range_max_m=2.0)
    _assert_same(got, numpy_path.extract(image, range_max_m=2.0))
    searched = cv2.medianBlur(image, 3) if smoothing == "median" else image
    want = frontier_reference(
        searched,
        threshold=config.threshold,
        angles_deg=compiled.angles_deg,
        range_max_m=2.0,
        min_range_m=config.min_range_m,
        method="relative",
        **{name: getattr(config, name) for name in _RELATIVE_FIELDS},
    )
    _assert_same(got, want)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    apex_below=st.floats(0.9, 1.4),
    scale_y=st.floats(0.8, 1.25),
    near=st.floats(0.0, 0.5),
    rings=st.integers(0, 2),
    lead=st.sampled_from([0.0, 1.4]),
    strong_shadow=st.sampled_from([0.0, 0.2]),
)
def test_compiled_relative_mode_matches_numpy_through_a_fan_geometry(
    seed, apex_below, scale_y, near, rings, lead, strong_shadow
):
    """Through a fan geometry whose apex may lie below the image (rays enter it at different steps,
    so a ring is sample k + step_offset of each ray) and whose x and y scales differ."""
    from core.perception.fan import FanGeometry
    from core.perception.frontier import preset_config

    _compiled_or_skip()
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(20, 90)), int(rng.integers(24, 120))
    geometry = FanGeometry(
        width_px=w,
        height_px=h,
        apex_x_px=float(rng.uniform(0.3, 0.7) * w),
        apex_y_px=float(h * apex_below),
        metres_per_px_x=0.03,
        metres_per_px_y=0.03 * scale_y,
        range_min_m=near,
        range_max_m=h * 0.03 * 1.5,
        hfov_rad=math.radians(float(rng.uniform(40.0, 130.0))),
    )
    image = _speckle_fan(h, w, seed=seed % 1000, scale=float(rng.uniform(10.0, 60.0)))
    image[rng.random((h, w)) < 0.05] = 230
    config = dataclasses.replace(
        preset_config("robust"),
        background_rings_px=rings,
        lead_factor=lead,
        strong_shadow_m=strong_shadow,
        shadow_m=0.1,
        shadow_len_px=4,
        lead_m=0.1,
        angle_step_deg=1.5,
    )
    compiled = FrontierExtractor(config)
    assert compiled.native
    _assert_same(
        compiled.extract(image, geometry=geometry),
        FrontierExtractor(config, native=False).extract(image, geometry=geometry),
    )


def test_without_a_compiler_the_relative_mode_runs_numpy_and_says_so(tmp_path, monkeypatch, caplog):
    """CC naming a missing compiler: the numpy path runs (the same points), native_error() says why,
    and a warning is logged; other modes do not ask for the compiled kernel."""
    from core.perception import frontier as frontier_module
    from core.perception.frontier import native_error, preset_config

    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(frontier_module, "_NATIVE", frontier_module._NATIVE.fresh())
    assert FrontierExtractor(FrontierConfig()).native is False  # threshold mode: nothing built
    assert native_error() is None and not frontier_module._NATIVE.decided
    image = _speckle_fan(120, 160, seed=3, scale=30.0)
    rho = _rho(120, 160)
    ys, xs = np.mgrid[0:120, 0:160]
    arc = np.abs(np.degrees(np.arctan2(119.0 - ys, xs - 80.0)) - 90.0) < 15.0
    image[arc & (rho > 60) & (rho < 66)] = 220  # an arc across a fifth of the beams ...
    image[arc & (rho >= 66) & (rho < 100)] = 5  # ... with its shadow behind
    with caplog.at_level("WARNING", logger="core.perception.frontier"):
        fallback = FrontierExtractor(preset_config("robust"))
    assert fallback.native is False
    assert "no C compiler" in (native_error() or "")
    assert any("numpy path" in r.getMessage() and "no C compiler" in r.getMessage() for r in caplog.records)
    got = fallback.extract(image, range_max_m=4.0)
    assert len(got) > 20
    _assert_same(got, FrontierExtractor(preset_config("robust"), native=False).extract(image, range_max_m=4.0))


def test_native_must_be_a_bool():
    with pytest.raises(ValueError, match="native"):
        FrontierExtractor(FrontierConfig(method="relative"), native="yes")
