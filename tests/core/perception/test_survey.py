"""Fitted structures against a surveyed truth (core/perception/survey.py): matching, diameter and
spacing errors, what is missing and what is extra."""

from __future__ import annotations

import numpy as np
import pytest

from core.perception.structures import Structure
from core.perception.survey import compare_with_truth

TRUTH = [
    {"name": "pier I", "center_m": (-6.0, 0.0, -4.0), "radius_m": 1.0},
    {"name": "pier II", "center_m": (0.0, 0.0, -4.0), "radius_m": 1.0},
    {"name": "pier III", "center_m": (6.5, 0.0, -4.0), "radius_m": 1.25},
]


def _fit(x: float, y: float, diameter: float) -> Structure:
    return Structure(
        center_m=np.array([x, y]),
        diameter_m=diameter,
        inliers=100,
        slices=5,
        z_min_m=-8.0,
        z_max_m=-1.0,
        diameter_spread_m=0.01,
        rms_m=0.02,
    )


def test_every_cylinder_found_gives_diameter_and_spacing_errors():
    fits = [_fit(6.6, 0.1, 2.4), _fit(-6.05, 0.0, 2.1), _fit(0.0, -0.1, 1.95)]  # in no particular order
    r = compare_with_truth(TRUTH, fits)
    assert r["all_found"] and r["extra_structures"] == 0
    assert [p["name"] for p in r["piers"]] == ["pier I", "pier II", "pier III"]
    assert [p["structure_index"] for p in r["piers"]] == [1, 2, 0]
    assert [p["error_m"] for p in r["piers"]] == pytest.approx([0.1, 0.05, 0.1])
    assert r["piers"][2]["true_diameter_m"] == 2.5 and r["piers"][2]["est_center_m"] == [6.6, 0.1]
    assert [s["between"] for s in r["spacings"]] == [["pier I", "pier II"], ["pier II", "pier III"]]
    assert [s["true_m"] for s in r["spacings"]] == [6.0, 6.5]
    est = [np.hypot(6.05, 0.1), np.hypot(6.6, 0.2)]
    assert [s["est_m"] for s in r["spacings"]] == pytest.approx(est, abs=1e-4)
    assert [s["error_m"] for s in r["spacings"]] == pytest.approx([abs(est[0] - 6.0), abs(est[1] - 6.5)], abs=1e-4)
    assert r["max_error_m"] == pytest.approx(max(0.1, abs(est[0] - 6.0), abs(est[1] - 6.5)), abs=1e-4)


def test_a_missing_cylinder_leaves_no_max_error_and_far_fits_are_extra():
    # pier I has no fit within radius + 1 m (the nearest is 2.5 m off); one fit is nowhere near any pier
    fits = [_fit(-8.5, 0.0, 2.0), _fit(0.1, 0.0, 2.0), _fit(20.0, 5.0, 1.0), _fit(6.5, 0.0, 2.5)]
    r = compare_with_truth(TRUTH, fits)
    assert not r["all_found"] and r["max_error_m"] is None
    assert r["extra_structures"] == 2
    first = r["piers"][0]
    assert first["structure_index"] is None and first["est_diameter_m"] is None and first["error_m"] is None
    assert [p["structure_index"] for p in r["piers"][1:]] == [1, 3]
    assert r["spacings"][0]["est_m"] is None and r["spacings"][0]["error_m"] is None
    assert r["spacings"][1]["est_m"] == pytest.approx(6.4)


def test_each_fit_is_matched_once_nearest_first():
    truth = [
        {"name": "a", "center_m": (0.0, 0.0, 0.0), "radius_m": 1.0},
        {"name": "b", "center_m": (1.5, 0.0, 0.0), "radius_m": 1.0},
    ]
    r = compare_with_truth(truth, [_fit(1.4, 0.0, 2.0)])  # nearer to b: b gets it, a goes without
    assert [p["structure_index"] for p in r["piers"]] == [None, 0]
    assert compare_with_truth(truth, [])["extra_structures"] == 0
