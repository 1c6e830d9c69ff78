"""Frontier detection scored against labelled masks, ray by ray (``tiltscan frontier-eval``).

Masks follow the public labelled forward-looking-sonar datasets: one PNG per image, with the
image's file stem, pixel value = class id, 0 = background (a colour mask counts a pixel as
labelled when any channel is non-zero). ``tiltscan sim --labels`` writes such sets.

Per image, each scan ray of the extractor (the frontier's own rays, the same ray table, so the
same pixels) is scored:

- **truth**: the first labelled (non-zero) mask pixel along the ray, from the apex out (the
  extractor in threshold mode at grey level 1 over the mask, without a minimum range:
  :func:`truth_extractor`);
- **detection**: the frontier point of that ray in the image;
- a **match** (TP) when both exist and ``|range difference| <= tolerance_m`` (3 % of R_max in
  the command).

``precision = TP / detections``, ``recall = TP / rays with truth``, ``F1 = 2 TP / (detections +
rays with truth)``; ``median_error_m`` is the median |range difference| of the matches. The misses
of rays with truth are classed ``no_point`` (no detection), ``too_early`` (the detection is nearer
than the truth by more than the tolerance) and ``too_late`` (further); a detection on a ray
without truth is ``spurious``. ``near_points`` counts detections within :data:`NEAR_BAND_FRACTION`
of R_max beyond the fan's near range (``range_min_m``, 0 if unknown): the bright band behind a cut
near range. ``by_class`` splits the rays with truth by the class id of their truth pixel (a grey
mask's value there; a colour mask has no class ids and gives none): per class the counts of
:data:`CLASS_KEYS` and its recall, so that, say, walls and objects are scored apart.

Geometry: ``IMAGES_DIR/fan.json`` (``range_max_m``, ``hfov_deg``, optional ``range_min_m``) if it
exists, else ``range_m`` / ``hfov_deg`` (both needed); an explicit value overrides the file's.
:func:`resolve_geometry` is the one place that decides it and :func:`extract_with` the one place
that calls the extractor with it. A fan that does not follow the standard convention (a cut near
range, the apex below the image, a resized export) gets a
:class:`~core.perception.fan.FanGeometry` per image under the key ``"fan"`` (the command fits it to
the image's outline, or builds it from explicit flags); its mask is walked through the same
geometry, so truth and detection share their rays.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from core.config import FrontierConfig
from core.perception.frontier import FrontierExtractor
from core.types import FrontierPoints

__all__ = [
    "CLASS_KEYS",
    "COUNT_KEYS",
    "IMAGE_SUFFIXES",
    "NEAR_BAND_FRACTION",
    "evaluate_image",
    "extract_with",
    "load_labelled_set",
    "resolve_geometry",
    "score_counts",
    "summarise",
    "truth_extractor",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
"""Files of IMAGES_DIR read as images (case-insensitive); masks are looked up with the same stem."""

NEAR_BAND_FRACTION = 0.05
"""Width of the near band of ``near_points`` [fraction of R_max]."""

COUNT_KEYS = ("rays", "truth", "detections", "tp", "no_point", "too_early", "too_late", "spurious", "near_points")
"""The counts of :func:`evaluate_image`, summed over a set."""

CLASS_KEYS = ("truth", "tp", "no_point", "too_early", "too_late")
"""The counts of each class in ``by_class`` (rays whose truth pixel has that class id)."""


def resolve_geometry(
    images_dir: str | Path, *, range_m: float | None = None, hfov_deg: float | None = None
) -> dict[str, Any]:
    """``{"range_max_m", "range_min_m", "hfov_deg", "source"}`` of the fans in ``images_dir``:
    ``fan.json`` there, with ``range_m`` / ``hfov_deg`` overriding it; without the file both are needed."""
    images_dir = Path(images_dir)
    geometry: dict[str, Any] = {"range_max_m": None, "range_min_m": 0.0, "hfov_deg": None, "source": "options"}
    fan_json = images_dir / "fan.json"
    if fan_json.is_file():
        try:
            data = json.loads(fan_json.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{fan_json}: not readable JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{fan_json}: expected a JSON object")
        for key in ("range_max_m", "hfov_deg", "range_min_m"):
            if key in data:
                value = data[key]
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"{fan_json}: {key} must be a finite number, got {value!r}")
                geometry[key] = float(value)
        geometry["source"] = str(fan_json)
    if range_m is not None:
        geometry["range_max_m"] = float(range_m)
    if hfov_deg is not None:
        geometry["hfov_deg"] = float(hfov_deg)
    if geometry["range_max_m"] is None or geometry["hfov_deg"] is None:
        raise ValueError(f"{images_dir}: no fan.json there; give --range-m and --hfov-deg")
    if not geometry["range_max_m"] > 0:
        raise ValueError(f"range_m: must be > 0, got {geometry['range_max_m']}")
    if not 0 < geometry["hfov_deg"] < 180:
        raise ValueError(f"hfov_deg: must be in (0, 180) deg, got {geometry['hfov_deg']}")
    if not 0 <= geometry["range_min_m"] < geometry["range_max_m"]:
        raise ValueError(f"range_min_m: must be in [0, range_max_m), got {geometry['range_min_m']}")
    return geometry


def load_labelled_set(images_dir: str | Path, masks_dir: str | Path) -> tuple[list[tuple[str, Path, Path]], list[str]]:
    """``([(stem, image_path, mask_path)], unmatched_image_names)`` of two folders, sorted by name.
    An image without a mask is listed, not an error; no image with a mask is."""
    images_dir, masks_dir = Path(images_dir), Path(masks_dir)
    for name, folder in (("IMAGES_DIR", images_dir), ("MASKS_DIR", masks_dir)):
        if not folder.is_dir():
            raise ValueError(f"{name}: {folder} is not a folder")
    masks: dict[str, Path] = {}
    for path in sorted(masks_dir.iterdir()):
        if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            masks.setdefault(path.stem, path)
    pairs: list[tuple[str, Path, Path]] = []
    unmatched: list[str] = []
    for path in sorted(images_dir.iterdir()):
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if path.stem in masks:
            pairs.append((path.stem, path, masks[path.stem]))
        else:
            unmatched.append(path.name)
    if not pairs:
        found = f"{len(unmatched)} images, none with a mask" if unmatched else "no images"
        raise ValueError(f"{images_dir}: {found} in {masks_dir} (masks need the image's file stem)")
    return pairs, unmatched


def extract_with(extractor: FrontierExtractor, image: np.ndarray, geometry: dict[str, Any]) -> FrontierPoints:
    """The one call of the extractor with a set's geometry: the image's own
    :class:`~core.perception.fan.FanGeometry` under ``"fan"`` when there is one (fitted or given
    per image), else the standard convention (apex at (W/2, H-1), R_max at the top row)."""
    fan = geometry.get("fan")
    if fan is not None:
        return extractor.extract(image, geometry=fan)
    return extractor.extract(image, range_max_m=geometry["range_max_m"], hfov_rad=math.radians(geometry["hfov_deg"]))


def _hfov_rad(geometry: dict[str, Any]) -> float:
    fan = geometry.get("fan")
    return float(fan.hfov_rad) if fan is not None else math.radians(geometry["hfov_deg"])


def truth_extractor(config: FrontierConfig) -> FrontierExtractor:
    """The extractor of the truth for ``config``'s rays: threshold 1 over a 0/255 mask, the same
    scan angles, no minimum range and no other stage."""
    return FrontierExtractor(
        dataclasses.replace(
            FrontierConfig(),
            angle_min_deg=config.angle_min_deg,
            angle_max_deg=config.angle_max_deg,
            angle_step_deg=config.angle_step_deg,
            threshold=1,
        )
    )


def _per_ray(points: FrontierPoints, bearings: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(has, range_m, pixel_xy) per ray of ``bearings`` (the extractor's own bearing values)."""
    index = {b: i for i, b in enumerate(bearings)}
    has = np.zeros(len(bearings), dtype=bool)
    rng = np.full(len(bearings), np.nan)
    xy = np.zeros((len(bearings), 2), dtype=np.int64)
    for b, r, p in zip(points.bearing_rad.tolist(), points.range_m.tolist(), points.pixels_xy.tolist(), strict=True):
        i = index[b]
        has[i], rng[i], xy[i] = True, r, p
    return has, rng, xy


def score_counts(tp: int, detections: int, truth: int) -> dict[str, float | None]:
    """``{"precision", "recall", "f1"}`` of the counts (None where undefined: nothing to divide)."""
    return {
        "precision": tp / detections if detections else None,
        "recall": tp / truth if truth else None,
        "f1": 2 * tp / (detections + truth) if detections + truth else None,
    }


def _class_counts(counts: dict[str, dict[str, int]]) -> dict[str, dict[str, Any]]:
    """``by_class`` of summed counts: each class's :data:`CLASS_KEYS` and its ``recall``, by class id."""
    return {
        name: {**{key: c[key] for key in CLASS_KEYS}, "recall": c["tp"] / c["truth"] if c["truth"] else None}
        for name, c in sorted(counts.items(), key=lambda item: int(item[0]))
    }


def summarise(results: list[dict[str, Any]], *, keys: tuple[str, ...] = COUNT_KEYS) -> dict[str, Any]:
    """The overall figures of several :func:`evaluate_image` results: the sums of ``keys``, their
    scores (:func:`score_counts`) and ``median_error_m``, the median over every match; and, when
    every result has one, ``by_class`` summed over the results."""
    totals = {key: sum(int(r[key]) for r in results) for key in keys}
    errors = [e for r in results for e in r["errors_m"].tolist()]
    overall: dict[str, Any] = {
        **totals,
        **score_counts(totals["tp"], totals["detections"], totals["truth"]),
        "median_error_m": statistics.median(errors) if errors else None,
    }
    if results and all("by_class" in r for r in results):
        summed: dict[str, dict[str, int]] = {}
        for r in results:
            for name, c in r["by_class"].items():
                into = summed.setdefault(name, dict.fromkeys(CLASS_KEYS, 0))
                for key in CLASS_KEYS:
                    into[key] += int(c[key])
        overall["by_class"] = _class_counts(summed)
    return overall


def evaluate_image(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    extractor: FrontierExtractor,
    truth: FrontierExtractor,
    geometry: dict[str, Any],
    tolerance_m: float,
) -> dict[str, Any]:
    """Score one image against its mask (both H x W; the mask's non-zero pixels are labelled);
    ``truth`` is :func:`truth_extractor` of the extractor's config.

    Returns the counts of :data:`COUNT_KEYS`, the scores, ``median_error_m``, ``by_class`` and, not JSON,
    ``"errors_m"`` (the matches' |range errors| [m]), ``"rays_data"`` (per-ray arrays: detected,
    det_xy, truth, truth_xy, match) and ``"labelled"`` (the boolean mask)."""
    if image.shape != mask.shape[:2]:
        raise ValueError(f"mask shape {mask.shape[:2]} != image shape {image.shape}")
    labelled = (mask != 0) if mask.ndim == 2 else np.any(mask != 0, axis=2)
    truth_image = labelled.astype(np.uint8) * 255
    bearings = [math.radians(a - 90.0) for a in extractor.angles_for(_hfov_rad(geometry)).tolist()]
    d_has, d_range, d_xy = _per_ray(extract_with(extractor, image, geometry), bearings)
    t_has, t_range, t_xy = _per_ray(extract_with(truth, truth_image, geometry), bearings)
    both = d_has & t_has
    diff = np.where(both, d_range - t_range, 0.0)
    match = both & (np.abs(diff) <= tolerance_m)
    near_limit = geometry["range_min_m"] + NEAR_BAND_FRACTION * geometry["range_max_m"]
    counts = {
        "rays": len(bearings),
        "truth": int(t_has.sum()),
        "detections": int(d_has.sum()),
        "tp": int(match.sum()),
        "no_point": int((t_has & ~d_has).sum()),
        "too_early": int((both & ~match & (diff < 0)).sum()),
        "too_late": int((both & ~match & (diff > 0)).sum()),
        "spurious": int((d_has & ~t_has).sum()),
        "near_points": int((d_has & (np.where(d_has, d_range, np.inf) <= near_limit)).sum()),
    }
    errors = np.abs(diff[match])
    by_class: dict[str, dict[str, int]] = {}
    if mask.ndim == 2:  # the class id of each ray's truth pixel
        truth_class = mask[t_xy[:, 1], t_xy[:, 0]]
        for class_id in np.unique(truth_class[t_has]).tolist():
            rays = t_has & (truth_class == class_id)
            by_class[str(class_id)] = {
                "truth": int(rays.sum()),
                "tp": int((rays & match).sum()),
                "no_point": int((rays & ~d_has).sum()),
                "too_early": int((rays & both & ~match & (diff < 0)).sum()),
                "too_late": int((rays & both & ~match & (diff > 0)).sum()),
            }
    return {
        **counts,
        **score_counts(counts["tp"], counts["detections"], counts["truth"]),
        "median_error_m": float(np.median(errors)) if errors.size else None,
        "by_class": _class_counts(by_class),
        "errors_m": errors,
        "rays_data": {"detected": d_has, "det_xy": d_xy, "truth": t_has, "truth_xy": t_xy, "match": match},
        "labelled": labelled,
    }
