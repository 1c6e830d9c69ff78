"""The perception benchmarks (sim/bench/perception.py): timings, references, agreement."""

import math

import numpy as np
import pytest

from sim.bench.perception import bench_frontier, bench_frontier_native, bench_map, bench_projection


def test_frontier_bench_reports_timings_and_a_speedup():
    result = bench_frontier(repeats=3)
    for key in ("median_ms", "min_ms", "max_ms", "reference_median_ms", "speedup"):
        assert result[key] > 0.0
    assert result["min_ms"] <= result["median_ms"] <= result["max_ms"]
    assert result["image_shape"][0] == 512 and result["n_points"] > 0
    assert result["speedup"] > 5.0  # about 100x measured; loose here, the machine may be loaded
    for name in ("robust", "beams_threshold", "beams_robust"):
        assert 0.0 < result[f"{name}_min_ms"] <= result[f"{name}_median_ms"] <= result[f"{name}_max_ms"]
    assert result["robust_ratio"] > 0.0 and result["beams_robust_ratio"] > 0.0  # against interleaved threshold calls
    assert result["robust_ratio"] == pytest.approx(result["robust_median_ms"] / result["robust_reference_median_ms"])
    assert result["robust_reference_median_ms"] <= result["robust_reference_max_ms"]
    with pytest.raises(ValueError, match="repeats"):
        bench_frontier(repeats=0)


def _labelled_folder(tmp_path):
    """Two labelled fans (the bench fan and a darker copy), as ``tiltscan sim --labels`` lays them out."""
    import json

    import cv2

    from sim.bench.perception import _bench_image

    image, spec = _bench_image()
    (tmp_path / "masks").mkdir()
    for name, img in (("fan_a", image), ("fan_b", (image * 0.7).astype(np.uint8))):
        cv2.imwrite(str(tmp_path / f"{name}.png"), img)
        cv2.imwrite(str(tmp_path / "masks" / f"{name}.png"), np.zeros_like(img))
    (tmp_path / "fan.json").write_text(json.dumps({"range_max_m": spec.range_max_m, "hfov_deg": 70.0}))
    return tmp_path


def test_frontier_native_bench_times_compiled_numpy_and_threshold_on_the_fan_and_a_labelled_set(tmp_path):
    from core import native

    if native.find_compiler() is None:
        pytest.skip("no C compiler here")
    result = bench_frontier_native(repeats=4, labelled_dir=str(_labelled_folder(tmp_path)))
    for case, rays in (("fan_131", 131), ("fan_512", 512), ("tank_131", 131), ("tank_512", 512)):
        row = result[case]
        assert row["n_rays"] == rays
        for key in ("compiled", "numpy", "threshold"):
            assert 0.0 < row[key]["min_ms"] <= row[key]["median_ms"] <= row[key]["max_ms"]
        assert row["compiled_vs_numpy"] == pytest.approx(row["numpy"]["median_ms"] / row["compiled"]["median_ms"])
        assert row["compiled_vs_threshold"] == pytest.approx(
            row["compiled"]["median_ms"] / row["threshold"]["median_ms"]
        )
    assert "tank_131" not in bench_frontier_native(repeats=1)
    with pytest.raises(ValueError, match="repeats"):
        bench_frontier_native(repeats=0)


def test_frontier_native_bench_refuses_to_run_without_the_compiled_kernel(tmp_path, monkeypatch):
    from core.perception import frontier as frontier_module

    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(frontier_module, "_NATIVE", frontier_module._NATIVE.fresh())
    with pytest.raises(RuntimeError, match="no C compiler"):
        bench_frontier_native(repeats=1)


def test_projection_matches_its_per_point_reference():
    r = bench_projection(repeats=3, n_points=64)
    assert r["max_difference_m"] < 1e-9
    assert r["median_ms"] > 0 and r["reference_median_ms"] > 0 and r["ratio"] > 1.0


def test_bench_map_reports_the_documented_keys():
    r = bench_map(sizes=(3000,), frames=3)
    row = r["3000"]
    for key in ("median_ms", "max_ms", "min_ms", "full_filter_ms", "agreement"):
        assert key in row and math.isfinite(row[key])
    assert row["min_ms"] <= row["median_ms"] <= row["max_ms"]
    assert row["stored"] >= 3000
    # the compiled map beside its reference, the trees' map, fed the same points: the same deltas
    assert row["identical"] is True and row["trees_min_ms"] <= row["trees_median_ms"] <= row["trees_max_ms"]
    assert row["native_ratio"] == row["trees_median_ms"] / row["median_ms"]
