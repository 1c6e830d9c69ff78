"""The perception benchmarks: frontier extraction, projection, and the map update and filter.

Each times the stage beside its reference in the same run (and checks that both agree):

- :func:`bench_frontier`: the vectorised extractor against :func:`core.perception.frontier.frontier_reference`,
  the literal per-ray loop of Algorithm 1, on a synthetic 512-beam fan image;
- :func:`bench_projection`: :meth:`core.perception.projection.Projector.on_frontier` against
  :func:`core.perception.projection.projection_reference`, eq. 6-9 written out per point;
- :func:`bench_map`: :meth:`core.perception.mapping.Map.add` per frame at a few map sizes against one
  full open3d statistical filter of the whole map (:func:`core.perception.outliers.filter_full`).

``python -m sim.bench.perception`` prints the map rows.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import sys
import time

import numpy as np

from core.config import Config, FrontierConfig, MappingConfig
from core.geometry import quat_from_euler
from core.perception.fan import FanRenderer
from core.perception.frontier import FrontierExtractor, beam_angles_deg, frontier_reference, preset_config
from core.perception.mapping import Map
from core.perception.outliers import filter_full
from core.perception.projection import Projector, projection_reference
from core.timing import time_calls, timing_stats
from core.types import FrontierPoints, Odometry, Pose, SonarSpec, TiltAngle, Twist

__all__ = ["bench_frontier", "bench_frontier_native", "bench_map", "bench_projection"]


# --------------------------------------------------------------------------------------------
# Frontier extraction
# --------------------------------------------------------------------------------------------


def _bench_image(seed: int = 7) -> tuple[np.ndarray, SonarSpec]:
    """A realistic 512-beam fan (H = 512): Rayleigh speckle, a seabed band, two pier-like arcs."""
    spec = SonarSpec()  # the paper's sonar: 10 m, 70 deg, 512 beams, 512 bins
    rng = np.random.default_rng(seed)
    n_bins, n_beams = spec.n_bins, spec.n_beams
    res = spec.range_resolution_m
    range_m = spec.range_min_m + (np.arange(n_bins) + 0.5) * res
    polar = rng.rayleigh(scale=22.0, size=(n_bins, n_beams)) * (1.0 + 1.5 * np.exp(-range_m / 1.0))[:, None]
    bearings = spec.bearings_rad
    # A sloping seabed band across most beams, brighter towards the middle.
    seabed_m = 7.5 + 1.5 * np.sin(3.0 * bearings)
    for j in range(n_beams):
        if abs(bearings[j]) < np.radians(30.0):
            near = range_m - seabed_m[j]
            polar[:, j] += 210.0 * np.exp(-0.5 * (near / 0.12) ** 2) + 60.0 * (near > 0)
    # Two pier faces: round arcs at about 3 m and 5 m.
    for centre_rad, dist_m, radius_m in ((np.radians(-15.0), 3.2, 0.6), (np.radians(12.0), 5.0, 0.9)):
        across = dist_m * np.sin(bearings - centre_rad)
        on = np.abs(across) < radius_m
        face_m = dist_m * np.cos(bearings - centre_rad) - np.sqrt(np.clip(radius_m**2 - across**2, 0.0, None))
        for j in np.flatnonzero(on):
            polar[:, j] += 230.0 * np.exp(-0.5 * ((range_m - face_m[j]) / 0.08) ** 2)
    polar = np.clip(polar, 0.0, 255.0).astype(np.float32)
    return FanRenderer(spec, height_px=512).render(polar), spec


def bench_frontier(*, repeats: int = 50) -> dict:
    """Time the vectorised extractor against :func:`frontier_reference` on a 512-beam fan image.

    Paper defaults (I_th 180, 25 .. 155 deg by 1 deg, no smoothing, no clipping to the aperture).
    Returns min / median / max [ms] of the vectorised threshold extraction (table already cached,
    as in a running pipeline), the reference's median, their ratio, a SOCA-CFAR median, the
    ``robust`` preset's min / median / max and its ratio to the threshold (``robust_*``), and both
    with one scan per beam, 512 rays (``beams_threshold_*``, ``beams_robust_*``); the preset is
    timed interleaved call by call with the threshold, and its ratios are to those calls.
    Both implementations are checked to agree before timing.
    """
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats: expected an integer >= 1, got {repeats!r}")
    image, spec = _bench_image()
    config = FrontierConfig()
    extractor = FrontierExtractor(config, clip_to_aperture=False)
    ref_kwargs = {"threshold": config.threshold, "angles_deg": extractor.angles_deg, "range_max_m": spec.range_max_m}

    start = time.perf_counter()
    points = extractor.extract(image, range_max_m=spec.range_max_m)
    first_call_ms = (time.perf_counter() - start) * 1e3
    reference = frontier_reference(image, **ref_kwargs)
    if not (
        np.array_equal(points.pixels_xy, reference.pixels_xy) and np.array_equal(points.range_m, reference.range_m)
    ):
        raise RuntimeError("bench_frontier: vectorised and reference frontiers differ")

    def timed(fn, n):
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1e3)
        return out

    fast = timed(lambda: extractor.extract(image, range_max_m=spec.range_max_m), repeats)
    slow = timed(lambda: frontier_reference(image, **ref_kwargs), max(3, min(repeats, 15)))
    cfar = FrontierExtractor(dataclasses.replace(config, method="soca_cfar"), clip_to_aperture=False)
    cfar.extract(image, range_max_m=spec.range_max_m)
    cfar_ms = timed(lambda: cfar.extract(image, range_max_m=spec.range_max_m), repeats)

    def interleaved(first, second, n):  # call by call, so both see the same load
        out_a, out_b = [], []
        for _ in range(n):
            out_a += timed(first, 1)
            out_b += timed(second, 1)
        return out_a, out_b

    # The robust preset on the same scan angles, and the paper's threshold and the preset with one
    # scan per beam (512 rays), each interleaved call by call with the paper's threshold.
    robust = FrontierExtractor(preset_config("robust"), clip_to_aperture=False)
    robust.extract(image, range_max_m=spec.range_max_m)
    beside_ms, robust_ms = interleaved(
        lambda: extractor.extract(image, range_max_m=spec.range_max_m),
        lambda: robust.extract(image, range_max_m=spec.range_max_m),
        repeats,
    )
    per_beam = {}
    paper, preset = (
        FrontierExtractor(beam_config, angles_deg=beam_angles_deg(spec), clip_to_aperture=False)
        for beam_config in (config, preset_config("robust"))
    )
    for beams in (paper, preset):
        beams.extract(image, range_max_m=spec.range_max_m)
    per_beam["threshold"], per_beam["robust"] = interleaved(
        lambda: paper.extract(image, range_max_m=spec.range_max_m),
        lambda: preset.extract(image, range_max_m=spec.range_max_m),
        repeats,
    )
    median = statistics.median(fast)
    reference_median = statistics.median(slow)
    return {
        "median_ms": median,
        "min_ms": min(fast),
        "max_ms": max(fast),
        "reference_median_ms": reference_median,
        "reference_min_ms": min(slow),
        "reference_max_ms": max(slow),
        "speedup": reference_median / median,
        "first_call_ms": first_call_ms,
        "cfar_median_ms": statistics.median(cfar_ms),
        "robust_min_ms": min(robust_ms),
        "robust_median_ms": statistics.median(robust_ms),
        "robust_max_ms": max(robust_ms),
        "robust_ratio": statistics.median(robust_ms) / statistics.median(beside_ms),
        "robust_reference_median_ms": statistics.median(beside_ms),  # the threshold's interleaved calls
        "robust_reference_max_ms": max(beside_ms),
        "beams_robust_ratio": statistics.median(per_beam["robust"]) / statistics.median(per_beam["threshold"]),
        **{
            f"beams_{name}_{stat}_ms": fn(times)
            for name, times in per_beam.items()
            for stat, fn in (("min", min), ("median", statistics.median), ("max", max))
        },
        "image_shape": list(image.shape),
        "n_angles": len(extractor.angles_deg),
        "n_points": len(points),
        "repeats": repeats,
    }


def _stats(times: list[float]) -> dict:
    return {"min_ms": min(times), "median_ms": statistics.median(times), "max_ms": max(times)}


def bench_frontier_native(*, repeats: int = 200, labelled_dir: str | None = None) -> dict:
    """The robust preset compiled (``frontier.c``) and on its numpy path, beside the paper's
    threshold, interleaved call by call (threshold, numpy, compiled), on ``bench_frontier``'s fan
    over 131 scan angles and one scan per beam (512 rays), ``repeats`` frames each; with
    ``labelled_dir`` (a folder as ``tiltscan sim --labels`` writes it) also on its images, each
    frame a new image, 131 rays and 512 rays across the fan's aperture, ``repeats`` frames in all.

    Per case: ``threshold`` / ``numpy`` / ``compiled`` min / median / max [ms], ``compiled_vs_numpy``
    (numpy median / compiled median) and ``compiled_vs_threshold`` (compiled median / threshold
    median). The compiled and the numpy points are checked equal on every frame. Raises
    RuntimeError when the compiled kernel is not available (the reason in the message).
    """
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats: expected an integer >= 1, got {repeats!r}")
    from core.perception.frontier import native_error, prepare_native, scan_angles_deg

    if prepare_native() is not None:
        raise RuntimeError(f"bench_frontier_native: no compiled kernel ({native_error()})")
    image, spec = _bench_image()
    cases: dict[str, tuple[list[np.ndarray], float, np.ndarray]] = {
        "fan_131": ([image], spec.range_max_m, scan_angles_deg()),
        "fan_512": ([image], spec.range_max_m, beam_angles_deg(spec)),
    }
    if labelled_dir is not None:
        from sim.bench.frontier_sweep import LabelledSet

        labelled = LabelledSet.read(labelled_dir)
        if not labelled.pairs:
            raise ValueError(f"labelled_dir: {labelled_dir} holds no labelled images")
        images = [img for img, _ in labelled.pairs]
        half = labelled.geometry["hfov_deg"] / 2.0
        cases["tank_131"] = (images, labelled.geometry["range_max_m"], scan_angles_deg())
        cases["tank_512"] = (images, labelled.geometry["range_max_m"], np.linspace(90.0 - half, 90.0 + half, 512))
    robust = preset_config("robust")
    out: dict = {"repeats": repeats, "image_shape": list(image.shape)}
    for name, (images, range_m, angles) in cases.items():
        threshold, numpy_path, compiled = (
            FrontierExtractor(config, angles_deg=angles, clip_to_aperture=False, native=native)
            for config, native in ((FrontierConfig(), False), (robust, False), (robust, True))
        )
        times: dict[str, list[float]] = {"threshold": [], "numpy": [], "compiled": []}
        for ex in (threshold, numpy_path, compiled):
            ex.extract(images[0], range_max_m=range_m)  # the ray table built before timing
        for i in range(repeats):
            frame = images[i % len(images)]
            got = {}
            for key, ex in (("threshold", threshold), ("numpy", numpy_path), ("compiled", compiled)):
                t0 = time.perf_counter()
                got[key] = ex.extract(frame, range_max_m=range_m)
                times[key].append((time.perf_counter() - t0) * 1e3)
            a, b = got["numpy"], got["compiled"]
            if not (np.array_equal(a.range_m, b.range_m) and np.array_equal(a.intensity, b.intensity)):
                raise RuntimeError(f"bench_frontier_native: {name}: compiled and numpy points differ")
        row = {key: _stats(t) for key, t in times.items()}
        row["n_rays"] = len(angles)
        row["compiled_vs_numpy"] = row["numpy"]["median_ms"] / row["compiled"]["median_ms"]
        row["compiled_vs_threshold"] = row["compiled"]["median_ms"] / row["threshold"]["median_ms"]
        out[name] = row
    return out


def _print_native(result: dict) -> None:
    print(f"frontier, robust preset: compiled / numpy path / paper's threshold, {result['repeats']} frames each")
    for name, row in result.items():
        if not isinstance(row, dict):
            continue
        parts = [
            f"{key} {row[key]['min_ms']:.3f} / {row[key]['median_ms']:.3f} / {row[key]['max_ms']:.3f}"
            for key in ("compiled", "numpy", "threshold")
        ]
        print(
            f"{name:>9} ({row['n_rays']} rays) min / median / max ms: {'; '.join(parts)};"
            f" compiled {row['compiled_vs_numpy']:.2f}x faster than numpy,"
            f" {row['compiled_vs_threshold']:.2f}x the threshold's time"
        )


# --------------------------------------------------------------------------------------------
# Projection
# --------------------------------------------------------------------------------------------


def bench_projection(*, repeats: int = 200, n_points: int = 512) -> dict:
    """Time :meth:`Projector.on_frontier` on one frame's frontier (``n_points`` points, a 2 s odometry
    window at 20 Hz, a swept tilt) beside :func:`projection_reference`, the per-point reference.
    Returns ``{"min_ms", "median_ms", "p99_ms", "max_ms", "reference_*", "ratio",
    "max_difference_m", "points"}``."""
    config = Config()
    config.sync.elevation_model = "beam_centre"
    projector = Projector(config.sync, config.pantilt, vfov_rad=math.radians(config.sonar.vfov_deg))
    rng = np.random.default_rng(0)
    for k in range(41):  # 2 s of odometry at 20 Hz around t = 1 s, moving and turning
        t = 0.05 * k
        pose = Pose(
            np.array([0.3 * t, 0.1 * t, -3.0]) + 0.02 * rng.standard_normal(3), quat_from_euler(0.01, -0.02, 0.2 * t)
        )
        projector.on_odometry(Odometry(t_s=t, pose=pose, twist=Twist(np.zeros(3), np.zeros(3))))
        projector.on_tilt(TiltAngle(t_s=t, angle_rad=math.radians(-15.0 + 5.0 * t)))
    bearings = np.linspace(-0.6, 0.6, n_points)
    ranges = rng.uniform(1.0, 9.0, n_points)
    frame = FrontierPoints(
        t_s=1.013,
        pixels_xy=np.zeros((n_points, 2)),
        range_m=ranges,
        bearing_rad=bearings,
        intensity=np.full(n_points, 200, np.uint8),
    )
    fast = projector.on_frontier(frame).world_points_m
    tilt = projector.tilts.angle_at(frame.t_s)
    ref = projection_reference(frame, projector.poses, tilt, projector.mount_m, projector.offset_m)
    times = time_calls(lambda: projector.on_frontier(frame), repeats=repeats)
    ref_times = time_calls(
        lambda: projection_reference(frame, projector.poses, tilt, projector.mount_m, projector.offset_m),
        repeats=max(3, repeats // 20),
    )
    s, r = timing_stats(times), timing_stats(ref_times)
    return {
        **s,
        **{f"reference_{k}": v for k, v in r.items()},
        "reference": "per-point eq. 6-9 and a Python loop for the pose smoothing",
        "ratio": round(r["median_ms"] / s["median_ms"], 1) if s["median_ms"] else None,
        "max_difference_m": float(np.abs(fast - ref).max()),
        "points": n_points,
    }


# --------------------------------------------------------------------------------------------
# The map: store update and filter
# --------------------------------------------------------------------------------------------


class _Survey:
    """Synthetic sonar frames for the benchmark: a flat river bed (z = -8 m) with a grid of round
    piers (diameter 2 m, spacing 6.5 m); the vehicle holds station at z = -6 m, the head sweeps
    -30 .. +5 deg at 1 deg per ping, 300 beams over the 70 deg fan, each ray at a random elevation
    in the 12 deg vertical aperture; first hit within 10 m, 2 cm range noise, 3 % speckle outliers
    at a random range. Every 4 sweeps the station moves on a lawn-mower pattern (new ground)."""

    def __init__(self, *, seed: int = 0, beams: int = 300) -> None:
        self.rng = np.random.default_rng(seed)
        self.beams = beams
        self.i = 0
        g = np.arange(-30, 31) * 6.5
        cx, cy = np.meshgrid(g, g + 3.25, indexing="ij")
        self.piers = np.c_[cx.ravel(), cy.ravel()]
        self.radius = 1.0
        self.floor_z = -8.0
        self.station = 0

    def _pose(self):
        sweep = self.i // 36
        station = sweep // 4
        row, col = divmod(station, 12)
        x = (col if row % 2 == 0 else 11 - col) * 4.0
        y = row * 8.0
        yaw = (sweep % 4) * (math.pi / 2) + 0.3
        step = self.i % 36
        tilt = math.radians(-30 + (step if (sweep % 2 == 0) else 35 - step))
        return np.array([x, y, -6.0]), yaw, tilt

    def frame(self) -> np.ndarray:
        p0, yaw, tilt = self._pose()
        self.i += 1
        rng = self.rng
        n = self.beams
        bearing = yaw + np.linspace(-math.radians(35), math.radians(35), n)
        elev = tilt + rng.uniform(-math.radians(6), math.radians(6), n)
        d = np.c_[np.cos(elev) * np.cos(bearing), np.cos(elev) * np.sin(bearing), np.sin(elev)]
        t = np.full(n, np.inf)
        down = d[:, 2] < -1e-9
        t[down] = (self.floor_z - p0[2]) / d[down, 2]
        near = self.piers[np.linalg.norm(self.piers - p0[:2], axis=1) < 12.0]
        dxy = d[:, :2]
        a = np.einsum("ij,ij->i", dxy, dxy)
        for c in near:
            o = p0[:2] - c
            b = dxy @ o
            disc = b * b - a * (o @ o - self.radius**2)
            hit = disc > 0
            th = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(a, 1e-12), np.inf)
            th[th <= 0] = np.inf
            t = np.minimum(t, th)
        r = t + rng.normal(0.0, 0.02, n)
        outlier = rng.random(n) < 0.03
        r[outlier] = rng.uniform(1.0, 10.0, int(outlier.sum()))
        valid = np.isfinite(r) & (r < 10.0)
        return (p0 + r[valid, None] * d[valid]).astype(np.float32)


def bench_map(
    *,
    sizes=(10000, 100000, 300000),
    frames: int = 50,
    config: MappingConfig | None = None,
    seed: int = 0,
    trees: bool = True,
) -> dict:
    """Time :meth:`Map.add` (store update plus filtering) per frame once the map holds each size.

    One synthetic survey (:class:`_Survey`, ~200-300 points a frame) fills a map in batches up to
    each size in ``sizes`` (stored points), then ``frames`` frames are added one by one and timed.
    Returns ``{str(size): {"median_ms", "max_ms", "min_ms", "points_per_frame", "stored",
    "full_filter_ms", "ratio", "agreement"}}`` where ``stored`` is the map's size when the timing
    starts, ``full_filter_ms`` is one open3d
    ``remove_statistical_outlier`` run over the whole stored map in the same run, ``ratio`` is
    ``full_filter_ms / median_ms`` and ``agreement`` the fraction of stored points whose eq. 11
    label equals that of the full reference at the end. With ``trees`` (default) a second map runs
    its k-NN searches in scipy's and open3d's trees and its gather in numpy (``Map(native=False)``,
    the compiled parts' reference), fed the same points and timed frame by frame in turn with the
    compiled one: ``trees_min_ms``, ``trees_median_ms``, ``trees_max_ms``, ``native_ratio``
    (``trees_median_ms / median_ms``) and ``identical`` (every delta and removal count the same).
    """
    cfg = MappingConfig() if config is None else config
    if isinstance(frames, bool) or int(frames) != frames or frames < 1:
        raise ValueError(f"frames: must be an integer >= 1, got {frames!r}")
    survey = _Survey(seed=seed)
    m = Map(cfg)
    ref_map = Map(cfg, native=False) if trees else None
    out = {}
    for size in sorted(int(s) for s in sizes):
        while m.counts["stored"] < size:
            batch = max(2000, min(size - m.counts["stored"], m.counts["stored"] // 3))
            chunk = []
            while sum(len(c) for c in chunk) < batch:
                chunk.append(survey.frame())
            m.add(np.concatenate(chunk), t_s=float(survey.i) * 0.1)
            if ref_map is not None:
                ref_map.add(np.concatenate(chunk), t_s=float(survey.i) * 0.1)
        stored_start = m.counts["stored"]
        ms, npts, tree_ms, identical = [], [], [], True
        for _ in range(int(frames)):
            f = survey.frame()
            t0 = time.perf_counter()
            delta = m.add(f, t_s=float(survey.i) * 0.1)
            ms.append((time.perf_counter() - t0) * 1e3)
            npts.append(len(f))
            if ref_map is not None:
                t0 = time.perf_counter()
                ref_delta = ref_map.add(f, t_s=float(survey.i) * 0.1)
                tree_ms.append((time.perf_counter() - t0) * 1e3)
                identical &= delta.points_m.tobytes() == ref_delta.points_m.tobytes()
                identical &= m.last_removed == ref_map.last_removed
        stored = m.stored()
        t0 = time.perf_counter()
        ref = filter_full(stored.points_m, k=cfg.outlier_k, alpha=cfg.outlier_alpha)
        full_ms = (time.perf_counter() - t0) * 1e3
        agree = float(np.mean(ref == m.labels()["inlier"])) if len(ref) else 1.0
        med = float(np.median(ms))
        out[str(size)] = {
            "median_ms": med,
            "max_ms": float(np.max(ms)),
            "min_ms": float(np.min(ms)),
            "points_per_frame": float(np.mean(npts)),
            "stored": int(stored_start),
            "full_filter_ms": full_ms,
            "ratio": full_ms / med if med > 0 else math.inf,
            "agreement": agree,
        }
        if ref_map is not None:
            tree_med = float(np.median(tree_ms))
            out[str(size)].update(
                trees_min_ms=float(np.min(tree_ms)),
                trees_median_ms=tree_med,
                trees_max_ms=float(np.max(tree_ms)),
                native_ratio=tree_med / med if med > 0 else math.inf,
                identical=bool(identical),
            )
    return out


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "frontier-native":
    # python -m sim.bench.perception frontier-native [LABELLED_DIR] [REPEATS]
    _print_native(
        bench_frontier_native(
            labelled_dir=sys.argv[2] if len(sys.argv) > 2 else None,
            repeats=int(sys.argv[3]) if len(sys.argv) > 3 else 200,
        )
    )
elif __name__ == "__main__":  # python -m sim.bench.perception
    for size, r in bench_map().items():
        print(
            f"{size:>7} pts: add+filter min {r['min_ms']:.2f} / median {r['median_ms']:.2f} / max {r['max_ms']:.2f} ms"
            f" ({r['points_per_frame']:.0f} pts/frame); open3d full filter {r['full_filter_ms']:.0f} ms"
            f" (x{r['ratio']:.0f}); label agreement {100 * r['agreement']:.2f} %; the trees' map min"
            f" {r['trees_min_ms']:.2f} / median {r['trees_median_ms']:.2f} / max {r['trees_max_ms']:.2f} ms"
            f" (x{r['native_ratio']:.2f} the compiled map's median), identical: {r['identical']}"
        )
