"""``tiltscan frontier-eval IMAGES_DIR MASKS_DIR``: score frontier detection against labelled masks.

The scoring, per ray, is :mod:`core.perception.frontier_eval` (its docstring: truth, matches,
the kinds of miss, the geometry from ``fan.json``). This command reads the images and masks, runs
it with a ``--mode`` and its ``--set`` changes, sums the counts over the set and draws overlays.

An image without a mask is listed in ``unmatched_images`` and skipped; no image with a mask, a
missing folder, an undecodable file or a mask whose shape differs from its image's are errors
(``ValueError`` naming the folder or the file).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

from console.frontier_cmd import MODES, geometry_from_args, mode_config
from core.config import Config, FrontierConfig
from core.perception.frontier import FrontierExtractor
from core.perception.frontier_eval import (
    COUNT_KEYS,
    evaluate_image,
    load_labelled_set,
    resolve_geometry,
    summarise,
    truth_extractor,
)

__all__ = ["run_frontier_eval_command"]

_TRUTH_BGR = (0, 220, 0)  # green: the first labelled pixel of each ray
_OUTLINE_BGR = (0, 110, 0)  # dark green: the mask's outline
_HIT_BGR = (255, 200, 0)  # cyan-blue: a matched detection
_FALSE_BGR = (0, 0, 255)  # red: a detection that is not a match
_MISS_BGR = (255, 0, 255)  # magenta cross: a ray with truth and no match


def _read(path: Path, *, flags: int, what: str) -> np.ndarray:
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise ValueError(f"{path}: cannot decode the {what} as an image")
    return image


_NOT_JSON = ("rays_data", "labelled", "errors_m")


def _overlay(image: np.ndarray, result: dict) -> np.ndarray:
    canvas = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    contours, _ = cv2.findContours(result["labelled"].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(canvas, contours, -1, _OUTLINE_BGR, 1)
    rays = result["rays_data"]
    for i in range(len(rays["truth"])):
        if rays["truth"][i]:
            x, y = rays["truth_xy"][i].tolist()
            if not rays["match"][i]:
                cv2.drawMarker(canvas, (x, y), _MISS_BGR, cv2.MARKER_CROSS, 7, 1)
            cv2.circle(canvas, (x, y), 1, _TRUTH_BGR, -1)
        if rays["detected"][i]:
            x, y = rays["det_xy"][i].tolist()
            cv2.circle(canvas, (x, y), 2, _HIT_BGR if rays["match"][i] else _FALSE_BGR, -1)
    return canvas


def _frontier_config(mode: str, overrides: dict[str, object] | None) -> FrontierConfig:
    config, _ = mode_config(mode)
    if overrides:
        full = Config(frontier=config)
        for path, value in overrides.items():
            if not path.startswith("frontier."):
                raise ValueError(f"--set {path}: frontier-eval takes frontier.FIELD=VALUE only")
            full = full.set(path, value)
        config = full.frontier
    return config


def run_frontier_eval_command(
    images_dir,
    masks_dir,
    *,
    mode: str = "robust",
    range_m: float | None = None,
    hfov_deg: float | None = None,
    tolerance_pct: float = 3.0,
    overrides: dict[str, object] | None = None,
    config: FrontierConfig | None = None,
    out=None,
    geometry: str | None = None,
    apex_px=None,
    min_range_m: float | None = None,
    scale_xy: float | None = None,
    metres_per_px=None,
) -> dict:
    """Score ``mode`` (one of :data:`console.frontier_cmd.MODES`, with ``overrides`` of
    ``{"frontier.FIELD": value}`` on top; or an explicit ``config``) on every image of
    ``images_dir`` that has a mask in ``masks_dir``. ``tolerance_pct`` is the match tolerance [% of
    R_max]. With ``out`` (a folder, created) an overlay PNG per image is written there: the mask's
    outline (dark green), the first labelled pixel of each ray (green), matched detections (blue),
    other detections (red), rays with truth but no match (magenta cross).

    ``geometry`` ("auto" or "standard"), ``apex_px``, ``min_range_m``, ``scale_xy`` and
    ``metres_per_px`` are ``tiltscan frontier``'s fan-geometry flags
    (:func:`console.frontier_cmd.geometry_from_args`), applied to each image (with ``--geometry
    auto``: fitted to each image's outline; its mask is read through the same geometry). Each
    image's row then holds its ``fan_geometry`` (and ``fit``).

    Returns ``{"images_dir", "masks_dir", "mode", "config", "geometry", "tolerance_m", "overall",
    "images": [{"name", ...counts and scores, "overlay"}], "unmatched_images"}`` (JSON-ready);
    ``overall`` sums the counts over the images (its median error is over every match).
    """
    images_dir, masks_dir = Path(images_dir), Path(masks_dir)
    if isinstance(tolerance_pct, bool) or not isinstance(tolerance_pct, (int, float)) or not tolerance_pct > 0:
        raise ValueError(f"tolerance_pct: must be a number > 0, got {tolerance_pct!r}")
    if config is None:
        config = _frontier_config(mode, overrides)
    elif overrides:
        raise ValueError("overrides: give either config or overrides")
    elif mode not in MODES:
        raise ValueError(f"mode: must be one of {MODES}, got {mode!r}")
    pairs, unmatched = load_labelled_set(images_dir, masks_dir)
    per_image = geometry is not None or any(v is not None for v in (apex_px, min_range_m, scale_xy, metres_per_px))
    fan_flags = {
        "geometry": geometry,
        "apex_px": apex_px,
        "min_range_m": min_range_m,
        "scale_xy": scale_xy,
        "metres_per_px": metres_per_px,
    }
    geometry_dict: dict
    if per_image:  # each image's own FanGeometry; the set's figures are the flags'
        if range_m is None and (images_dir / "fan.json").is_file():
            range_m = resolve_geometry(images_dir)["range_max_m"]
        if range_m is None:
            raise ValueError("--range-m: the fan-geometry flags need the far range [m] (the image gives its shape)")
        geometry_dict = {
            "range_max_m": float(range_m),
            "range_min_m": float(min_range_m or 0.0),
            "hfov_deg": hfov_deg,
            "source": "per image",
        }
    else:
        geometry_dict = resolve_geometry(images_dir, range_m=range_m, hfov_deg=hfov_deg)
    tolerance_m = tolerance_pct / 100.0 * geometry_dict["range_max_m"]
    extractor = FrontierExtractor(config)
    truth = truth_extractor(config)
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"{out_dir}: cannot create the overlay folder ({exc})") from None

    rows: list[dict] = []
    scored: list[dict] = []  # each image's counts and match errors (not its per-ray arrays)
    for stem, image_path, mask_path in pairs:
        image = _read(image_path, flags=cv2.IMREAD_GRAYSCALE, what="image")
        mask = _read(mask_path, flags=cv2.IMREAD_UNCHANGED, what="mask")
        if mask.shape[:2] != image.shape:
            raise ValueError(f"{mask_path}: mask shape {mask.shape[:2]} differs from its image's {image.shape}")
        image_geometry = geometry_dict
        fan_info: dict = {}
        if per_image:
            try:
                fan, fit, source = geometry_from_args(
                    image, range_m=range_m, hfov_deg=None if geometry == "auto" else hfov_deg, **fan_flags
                )
            except ValueError as exc:
                raise ValueError(f"{image_path}: {exc}") from None
            image_geometry = {
                **geometry_dict,
                "fan": fan,
                "range_min_m": fan.range_min_m,
                "hfov_deg": math.degrees(fan.hfov_rad),
            }
            fan_info = {"fan_geometry": {**fan.to_dict(), "source": source}}
            if fit is not None:
                fan_info["fit"] = fit.to_dict()
        result = evaluate_image(
            image,
            mask,
            extractor=extractor,
            truth=truth,
            geometry=image_geometry,
            tolerance_m=tolerance_m,
        )
        overlay_path = None
        if out_dir is not None:
            overlay_path = out_dir / f"{stem}.png"
            ok, encoded = cv2.imencode(".png", _overlay(image, result))
            try:
                if not ok:
                    raise OSError("PNG encoding failed")
                encoded.tofile(str(overlay_path))
            except OSError as exc:
                raise ValueError(f"{overlay_path}: cannot write the overlay ({exc})") from None
        scored.append({key: result[key] for key in (*COUNT_KEYS, "errors_m", "by_class")})
        rows.append(
            {
                "name": image_path.name,
                **{k: v for k, v in result.items() if k not in _NOT_JSON},
                **fan_info,
                "overlay": str(overlay_path) if overlay_path is not None else None,
            }
        )
    overall = {
        "images": len(rows),
        **summarise(scored),
    }
    return {
        "images_dir": str(images_dir),
        "masks_dir": str(masks_dir),
        "mode": mode,
        "config": dataclasses.asdict(config),
        "geometry": geometry_dict,
        "tolerance_m": tolerance_m,
        "overall": overall,
        "images": rows,
        "unmatched_images": unmatched,
    }
