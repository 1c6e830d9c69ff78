"""Polar sonar image -> fan image (the picture sonar software shows), and the fan's pixel geometry.

Geometry (docs/architecture.md, paper eq. 4 and 6): the fan image is H x W with the apex at
``(cx, cy) = (W / 2, H - 1)`` in pixel coordinates (x to the right, y down). Range grows upward at
``spec.range_max_m / H`` metres per pixel. The image polar angle is
``theta = atan2(cy - y, x - cx)`` (90 deg on the boresight) and the bearing is
``beta = theta - 90 deg``, so a pixel left of the centre line (x < cx) has a positive bearing, as
the sonar frame's y axis points left (eq. 6: ``y_p = (W/2 - x) * Delta_r``).

The polar image is ``(spec.n_bins, spec.n_beams)``: row 0 is the nearest range bin, bins span
``range_min_m .. range_max_m`` evenly (bin i centred at ``range_min + (i + 0.5) * res``), and the
columns follow ``spec.bearings_rad``, which may be uneven: bearing -> column goes through the real
table with ``np.interp``, never a linear formula. Pixels outside the bearing or range span are 0.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from core.types import SonarSpec

__all__ = ["FanRenderer"]

# Source coordinate for fan pixels outside the polar image: far enough outside that bilinear
# interpolation against the constant-0 border gives exactly 0.
_OUTSIDE = -16.0


class FanRenderer:
    """Renders polar sonar images of one :class:`SonarSpec` into fan images of height ``height_px``.

    The ``cv2.remap`` maps are built once, in the constructor; :meth:`render` only remaps.
    """

    def __init__(self, spec: SonarSpec, *, height_px: int) -> None:
        if not isinstance(spec, SonarSpec):
            raise ValueError(f"spec: expected SonarSpec, got {type(spec).__name__}")
        if isinstance(height_px, bool) or int(height_px) != height_px or height_px < 2:
            raise ValueError(f"height_px: must be an integer >= 2, got {height_px!r}")
        self._spec = spec
        self._shape = spec.fan_size_px(int(height_px))
        h, w = self._shape
        self._cx = w / 2.0
        self._cy = h - 1.0
        self._m_per_px = spec.range_max_m / h

        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        range_m, bearing_rad = self.pixel_to_range_bearing(xs, ys)
        bearings = spec.bearings_rad
        assert bearings is not None  # SonarSpec.__post_init__ always sets it
        in_bearing = (bearing_rad >= bearings[0]) & (bearing_rad <= bearings[-1])
        in_range = (range_m >= spec.range_min_m) & (range_m <= spec.range_max_m)
        valid = in_bearing & in_range

        beam_idx = np.interp(bearing_rad, bearings, np.arange(spec.n_beams, dtype=np.float64))
        bin_idx = (range_m - spec.range_min_m) / spec.range_resolution_m - 0.5
        bin_idx = np.clip(bin_idx, 0.0, spec.n_bins - 1.0)
        map_x = np.where(valid, beam_idx, _OUTSIDE).astype(np.float32)
        map_y = np.where(valid, bin_idx, _OUTSIDE).astype(np.float32)
        # Fixed-point maps: remap is several times faster with them than with float maps.
        self._maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        self._valid: np.ndarray = valid
        self._valid.setflags(write=False)

    @property
    def spec(self) -> SonarSpec:
        """The sonar geometry these maps were built for."""
        return self._spec

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the fan image: ``spec.fan_size_px(height_px)``."""
        return self._shape

    @property
    def apex_px(self) -> tuple[float, float]:
        """(cx, cy) = (W / 2, H - 1): the sonar's position in the fan image, pixels."""
        return self._cx, self._cy

    @property
    def metres_per_px(self) -> float:
        """Radial scale: ``spec.range_max_m / H`` metres per pixel (eq. 6's Delta_r)."""
        return self._m_per_px

    @property
    def valid_mask(self) -> np.ndarray:
        """Read-only bool (H, W): True where a pixel lies inside the bearing and range span."""
        return self._valid

    @property
    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """The fixed-point ``cv2.remap`` maps, built once per renderer."""
        return self._maps

    def render(self, polar: np.ndarray) -> np.ndarray:
        """Fan image (H, W) uint8 of a polar image (n_bins, n_beams), uint8 or float32 grey levels.

        Bilinear interpolation; pixels outside the fan are 0. Float input is clipped to 0..255.
        """
        polar = np.asarray(polar)
        expected = (self._spec.n_bins, self._spec.n_beams)
        if polar.shape != expected:
            raise ValueError(f"polar: expected shape {expected} (n_bins, n_beams), got {polar.shape}")
        if polar.dtype not in (np.uint8, np.float32):
            raise ValueError(f"polar: expected dtype uint8 or float32, got {polar.dtype}")
        src = np.ascontiguousarray(polar)
        fan = cv2.remap(
            src, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        if fan.dtype != np.uint8:
            fan = np.clip(fan, 0.0, 255.0, out=fan)
            fan = np.rint(fan, out=fan).astype(np.uint8)
        return fan

    def pixel_to_range_bearing(self, x_px: npt.ArrayLike, y_px: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(range_m, bearing_rad) of fan pixel coordinates (x right, y down; broadcast arrays).

        ``range = hypot(x - cx, cy - y) * metres_per_px``; ``bearing = atan2(cx - x, cy - y)``,
        0 on the boresight, positive left of the centre line, in (-pi, pi].
        """
        x = _finite_array("x_px", x_px)
        y = _finite_array("y_px", y_px)
        dx = self._cx - x  # > 0 left of the centre line
        dy = self._cy - y  # > 0 above the apex
        return np.hypot(dx, dy) * self._m_per_px, np.arctan2(dx, dy)

    def range_bearing_to_pixel(
        self, range_m: npt.ArrayLike, bearing_rad: npt.ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        """(x_px, y_px) of points at ``range_m`` and ``bearing_rad`` (broadcast arrays).

        The exact inverse of :meth:`pixel_to_range_bearing` for range > 0 and bearing in (-pi, pi].
        """
        r = _finite_array("range_m", range_m)
        b = _finite_array("bearing_rad", bearing_rad)
        rho_px = r / self._m_per_px
        return self._cx - rho_px * np.sin(b), self._cy - rho_px * np.cos(b)


def _finite_array(name: str, value: npt.ArrayLike) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert to a float array ({exc})") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr
