"""The live sonar fan as the pilot sees it: a palette, gain and contrast, range rings with their
labels, bearing lines with theirs, and the frontier points of the frame on top.

Fan geometry is the one of docs/architecture.md (eq. 4): H x W, apex at (W/2, H - 1), range grows upward at
``range_max_m / H`` metres per pixel, bearing positive to the left of the centre line.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

__all__ = ["PALETTES", "palette_lut", "render_fan", "ring_spacing_m"]

PALETTES = ("copper", "gray", "viridis", "inferno", "ocean")


@lru_cache(maxsize=64)
def palette_lut(name: str, gain: float, contrast: float) -> np.ndarray:
    """A (256, 3) uint8 table: grey level g -> RGB of ``palette((min(1, gain * g / 255)) ** contrast)``.

    ``gain`` > 1 brightens weak echoes; ``contrast`` is a gamma (> 1 darkens the background
    speckle against bright returns)."""
    if name not in PALETTES:
        raise ValueError(f"palette: must be one of {PALETTES}, got {name!r}")
    if not (gain > 0.0 and math.isfinite(gain)):
        raise ValueError(f"gain: must be a finite number > 0, got {gain}")
    if not (contrast > 0.0 and math.isfinite(contrast)):
        raise ValueError(f"contrast: must be a finite number > 0, got {contrast}")
    import matplotlib

    level = np.clip(gain * np.arange(256) / 255.0, 0.0, 1.0) ** contrast
    rgb = np.repeat(level[:, None], 3, axis=1) if name == "gray" else matplotlib.colormaps[name](level)[:, :3]
    lut = np.rint(255.0 * rgb).astype(np.uint8)
    lut.setflags(write=False)
    return lut


def ring_spacing_m(range_max_m: float) -> float:
    """A round ring spacing giving 4 to 10 rings over the range."""
    for step in (0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 25.0, 50.0, 100.0):
        if range_max_m / step <= 10.0:
            return step
    return range_max_m / 5.0


@lru_cache(maxsize=16)
def _grid(h: int, w: int, range_max_m: float, half_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The range rings, bearing lines and their labels for an h x w picture, drawn once:
    ``(mask (h, w) bool, colour (3,) uint8)``; the pixels under ``mask`` take the line colour."""
    canvas = np.zeros((h, w), dtype=np.uint8)
    cx, cy = w / 2.0, h - 1.0
    px_per_m = h / range_max_m
    step = ring_spacing_m(range_max_m)
    for k in range(1, int(range_max_m / step + 1e-9) + 1):
        r = k * step * px_per_m
        # cv2 angles: 0 along +x, clockwise in image coordinates; the fan spans 270 -/+ half.
        cv2.ellipse(
            canvas,
            (round(cx), round(cy)),
            (round(r), round(r)),
            0.0,
            270.0 - math.degrees(half_rad),
            270.0 + math.degrees(half_rad),
            255,
            1,
            cv2.LINE_AA,
        )
        lx = cx + r * math.sin(half_rad) + 3
        ly = cy - r * math.cos(half_rad)
        cv2.putText(canvas, f"{k * step:g} m", (int(lx), int(ly)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, 255, 1, cv2.LINE_AA)
    r_max = range_max_m * px_per_m
    for deg in range(-int(math.degrees(half_rad) // 15) * 15, int(math.degrees(half_rad)) + 1, 15):
        b = math.radians(deg)
        x1, y1 = cx - r_max * math.sin(b), cy - r_max * math.cos(b)
        cv2.line(canvas, (round(cx), round(cy)), (round(x1), round(y1)), 255, 1, cv2.LINE_AA)
        cv2.putText(
            canvas,
            f"{deg:+d}" if deg else "0",
            (int(x1) - 10, max(10, int(y1) - 4)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.38,
            255,
            1,
            cv2.LINE_AA,
        )
    mask = canvas > 96
    mask.setflags(write=False)
    return mask, np.array(_LINE, dtype=np.uint8)


_LINE = (90, 200, 255)


def render_fan(
    image: np.ndarray,
    spec,
    *,
    frontier_px=None,
    palette: str = "copper",
    gain: float = 1.0,
    contrast: float = 1.0,
    rings: bool = True,
    frontier: bool = True,
    max_height_px: int = 420,
) -> np.ndarray:
    """The fan image (H x W uint8) as an RGB picture with overlays, scaled to at most
    ``max_height_px`` high (the grid is drawn at the shown size, once per geometry, so it stays
    crisp and costs nothing per frame)."""
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(
            f"image: expected an H x W uint8 fan image, got {getattr(image, 'shape', None)} "
            f"{getattr(image, 'dtype', None)}"
        )
    h, w = image.shape
    scale = min(1.0, max_height_px / h)
    if scale < 1.0:  # scale the grey image, then colour it: a third of the work of scaling RGB
        image = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    rgb = palette_lut(palette, float(gain), float(contrast))[image]
    hs, ws = image.shape
    if rings:
        half = max(abs(float(spec.bearings_rad[0])), abs(float(spec.bearings_rad[-1])))
        mask, colour = _grid(hs, ws, float(spec.range_max_m) * (hs / (scale * h)), half)
        rgb[mask] = colour
    if frontier and frontier_px is not None and len(frontier_px):
        pts = np.rint(np.asarray(frontier_px, dtype=float) * scale).astype(int)
        for x, y in pts:
            cv2.circle(rgb, (int(x), int(y)), 2, (60, 255, 60), -1, cv2.LINE_AA)
    return rgb
