"""Frontier detection scored per ray against a labelled mask (core.perception.frontier_eval)."""

import math

import numpy as np
import pytest

from core.config import FrontierConfig
from core.perception.frontier import FrontierExtractor
from core.perception.frontier_eval import COUNT_KEYS, evaluate_image, score_counts, summarise, truth_extractor


def test_score_counts_are_undefined_without_counts():
    assert score_counts(0, 0, 0) == {"precision": None, "recall": None, "f1": None}
    assert score_counts(3, 4, 6) == {"precision": 0.75, "recall": 0.5, "f1": 0.6}


def test_one_ray_at_a_time():
    """A 200 x 200 fan, R_max 4 m (0.02 m a pixel), one scan ray at 90 deg: straight up from the apex."""
    h = w = 200
    geometry = {"range_max_m": 4.0, "range_min_m": 0.0, "hfov_deg": 10.0}
    config = FrontierConfig(angle_min_deg=90.0, angle_max_deg=90.0)
    extractor, truth = FrontierExtractor(config), truth_extractor(config)
    x = w // 2

    def score(det_r, truth_r, *, tolerance_m=0.1):
        image = np.full((h, w), 30, np.uint8)
        mask = np.zeros((h, w), np.uint8)
        if det_r is not None:
            image[h - 1 - det_r, x] = 250
        if truth_r is not None:
            mask[h - 1 - truth_r : h - 1 - truth_r - 10 : -1, x] = 4
        r = evaluate_image(image, mask, extractor=extractor, truth=truth, geometry=geometry, tolerance_m=tolerance_m)
        return {k: r[k] for k in COUNT_KEYS if r[k]}, r

    assert score(100, 103)[0] == {"rays": 1, "truth": 1, "detections": 1, "tp": 1}
    assert score(100, 103)[1]["median_error_m"] == pytest.approx(0.06)
    assert score(100, 103, tolerance_m=0.05)[0] == {"rays": 1, "truth": 1, "detections": 1, "too_early": 1}
    assert score(120, 100)[0] == {"rays": 1, "truth": 1, "detections": 1, "too_late": 1}
    assert score(None, 100)[0] == {"rays": 1, "truth": 1, "no_point": 1}
    assert score(5, None)[0] == {"rays": 1, "detections": 1, "spurious": 1, "near_points": 1}  # 0.1 m <= 0.2 m
    assert score(None, None)[1]["f1"] is None
    colour = np.zeros((h, w, 3), np.uint8)
    colour[h - 1 - 100 : h - 1 - 110 : -1, x, 2] = 255  # a colour mask: any channel labels a pixel
    image = np.full((h, w), 30, np.uint8)
    r = evaluate_image(image, colour, extractor=extractor, truth=truth, geometry=geometry, tolerance_m=0.1)
    assert r["truth"] == 1 and r["no_point"] == 1
    with pytest.raises(ValueError, match="mask shape"):
        evaluate_image(image, colour[1:], extractor=extractor, truth=truth, geometry=geometry, tolerance_m=0.1)
    assert math.isclose(truth.config.threshold, 1) and truth.config.min_range_m == 0.0


def test_rays_are_scored_by_the_class_of_their_truth_pixel():
    """Three rays (80, 90 and 100 deg) over a 200 x 200 fan at 0.02 m a pixel: a wall (class 1)
    matched, an object (class 2) found too early and another object without a point."""
    h = w = 200
    geometry = {"range_max_m": 4.0, "range_min_m": 0.0, "hfov_deg": 70.0}
    config = FrontierConfig(angle_min_deg=80.0, angle_max_deg=100.0, angle_step_deg=10.0)
    extractor, truth = FrontierExtractor(config), truth_extractor(config)

    def pixel(angle_deg, r):  # eq. 4 with the extractor's rounding, as (row, column)
        x = math.floor(w / 2.0 + r * math.cos(math.radians(angle_deg)) + 0.5)
        return math.floor(h - 1.0 - r * math.sin(math.radians(angle_deg)) + 0.5), x

    image = np.full((h, w), 30, np.uint8)
    mask = np.zeros((h, w), np.uint8)
    for angle, class_id, truth_r, det_r in ((80.0, 1, 100, 101), (90.0, 2, 80, 50), (100.0, 2, 120, None)):
        for r in range(truth_r, truth_r + 6):
            mask[pixel(angle, r)] = class_id
        if det_r is not None:
            image[pixel(angle, det_r)] = 250
    r = evaluate_image(image, mask, extractor=extractor, truth=truth, geometry=geometry, tolerance_m=0.1)
    assert (r["truth"], r["tp"], r["too_early"], r["no_point"]) == (3, 1, 1, 1)
    wall = {"truth": 1, "tp": 1, "no_point": 0, "too_early": 0, "too_late": 0, "recall": 1.0}
    objects = {"truth": 2, "tp": 0, "no_point": 1, "too_early": 1, "too_late": 0, "recall": 0.0}
    assert r["by_class"] == {"1": wall, "2": objects}
    # summed over images per class; results without it (older callers) give none
    both = summarise([r, r])
    assert both["by_class"]["2"] == {**{k: 2 * v for k, v in objects.items() if k != "recall"}, "recall": 0.0}
    assert both["by_class"]["1"]["truth"] == 2 and both["tp"] == 2
    assert "by_class" not in summarise([{k: v for k, v in r.items() if k != "by_class"}])
    # a colour mask has no class ids: no split
    colour = np.repeat(mask[:, :, None], 3, axis=2)
    assert (
        evaluate_image(image, colour, extractor=extractor, truth=truth, geometry=geometry, tolerance_m=0.1)["by_class"]
        == {}
    )
