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
    ``(mask (h, w) uint8, paint (h, w, 3) uint8)``; the pixels under ``mask`` (non-zero) take
    ``paint``'s line colour (``cv2.copyTo``)."""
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
    mask = (canvas > 96).astype(np.uint8)
    paint = np.empty((h, w, 3), dtype=np.uint8)
    paint[:] = _LINE
    mask.setflags(write=False)
    paint.setflags(write=False)
    return mask, paint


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
    # Every per-frame step is one OpenCV call (SIMD, and it lets the loop thread run meanwhile):
    # numpy's fancy-indexed table look-up and boolean-mask writes took ~6 ms of a 420-row frame.
    rgb = cv2.LUT(cv2.merge((image, image, image)), _lut3(palette, float(gain), float(contrast)))
    hs, ws = image.shape
    if rings:
        half = max(abs(float(spec.bearings_rad[0])), abs(float(spec.bearings_rad[-1])))
        mask, paint = _grid(hs, ws, float(spec.range_max_m) * (hs / (scale * h)), half)
        cv2.copyTo(paint, mask, rgb)
    if frontier and frontier_px is not None and len(frontier_px):
        _draw_dots(rgb, np.asarray(frontier_px, dtype=float) * scale)
    return rgb


@lru_cache(maxsize=64)
def _lut3(name: str, gain: float, contrast: float) -> np.ndarray:
    """:func:`palette_lut` as the (256, 1, 3) table ``cv2.LUT`` takes for a 3-channel image."""
    return np.ascontiguousarray(palette_lut(name, gain, contrast).reshape(256, 1, 3))


_DOT = (60, 255, 60)
_DOT_RADIUS_PX = 2


@lru_cache(maxsize=1)
def _dot_kernel() -> np.ndarray:
    """The coverage (0..1, float32) of one anti-aliased dot of :data:`_DOT_RADIUS_PX` around a
    pixel, turned by 180 degrees: ``cv2.filter2D`` correlates, so this spreads a centre as the dot."""
    size = 2 * _DOT_RADIUS_PX + 3
    stamp = np.zeros((size, size), dtype=np.uint8)
    c = size // 2
    cv2.circle(stamp, (c, c), _DOT_RADIUS_PX, 255, -1, cv2.LINE_AA)
    return np.ascontiguousarray((stamp[::-1, ::-1] / 255.0).astype(np.float32))


def _draw_dots(rgb: np.ndarray, points_xy: np.ndarray) -> None:
    """Frontier dots at pixel ``points_xy`` (N, 2) on ``rgb`` (in place), the look of one
    anti-aliased ``cv2.circle`` per point without a Python call per point: the centres go into one
    coverage image at once, one filter spreads them by the dot's disc (coverage summed where dots
    overlap, capped at 1), and only the covered pixels are blended towards the dot colour."""
    hs, ws = rgb.shape[:2]
    pad = _DOT_RADIUS_PX + 1  # a dot centred just outside the picture still shows its edge
    pts = np.rint(points_xy).astype(np.int64) + pad
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < ws + 2 * pad) & (pts[:, 1] >= 0) & (pts[:, 1] < hs + 2 * pad)
    if not inside.any():
        return
    centres = np.zeros((hs + 2 * pad, ws + 2 * pad), dtype=np.float32)
    centres[pts[inside, 1], pts[inside, 0]] = 1.0
    cover = cv2.filter2D(centres, -1, _dot_kernel(), borderType=cv2.BORDER_CONSTANT)[pad:-pad, pad:-pad]
    covered = np.flatnonzero(cover > 1e-3)
    alpha = np.minimum(cover.reshape(-1)[covered], 1.0)[:, None]
    flat = rgb.reshape(-1, 3)
    old = flat[covered].astype(np.float32)
    flat[covered] = np.rint(old + alpha * (np.array(_DOT, dtype=np.float32) - old)).astype(np.uint8)
