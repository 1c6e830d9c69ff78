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

A fan image exported by sonar software need not follow that convention: the near range may be cut
(black inside a near arc), the apex may lie below the image, and a resized image has different x
and y scales. :class:`FanGeometry` describes any such image: the apex pixel (anywhere, also
outside the image), metres per pixel along x and along y, the near and far ranges and the
aperture, symmetric about the image's vertical through the apex. The metric offset of a pixel from
the apex is ``((cx - x) * mx, (cy - y) * my)`` (left, forward), so range and bearing follow as
above. :meth:`FanGeometry.standard` is the convention of the first paragraph; a renderer given a
geometry draws that image (a resized, cut fan), and the frontier extractor reads it.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from core.native import CompiledPart, load_c_function
from core.types import SonarSpec

__all__ = ["FanGeometry", "FanRenderer", "native_error", "prepare_native"]

# Source coordinate for fan pixels outside the polar image: far enough outside that bilinear
# interpolation against the constant-0 border gives exactly 0.
_OUTSIDE = -16.0

# The compiled render of uint8 polar images (fan.c), built at first use by core.native.
_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[Any] = CompiledPart(
    lambda: _load_native(),
    fallback="fan: uint8 images are drawn by cv2.remap (slower)",
    logger=_log,
)
_I = ctypes.c_longlong
_P = ctypes.c_void_p
_TAB_BITS = 5  # cv2's INTER_BITS: map2 holds fy * 32 + fx


def native_error() -> str | None:
    """Why the compiled fan render is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error


def prepare_native() -> str | None:
    """Build (or load from the cache) the compiled fan render now; returns :func:`native_error`."""
    return _NATIVE.prepare()


def _native_kernel() -> Any:
    """``ts_fan_render`` of ``fan.c``, or None when it cannot be built (a warning is logged once)."""
    return _NATIVE.get()


def _load_native() -> Any:
    return load_c_function(
        package="core.perception",
        source="fan.c",
        library="tiltscan_fan",
        symbol="ts_fan_render",
        restype=None,
        argtypes=[_P, _I, _I, _I, _I, _I, _P, _P, _P, _P, _P],
    )


@dataclasses.dataclass(frozen=True)
class FanGeometry:
    """Where a fan lies in an image and what its pixels measure (see the module docstring).

    ``width_px`` x ``height_px`` is the image; ``(apex_x_px, apex_y_px)`` the sonar's position in
    pixel coordinates (x right, y down; may lie outside the image, e.g. below it); a pixel spans
    ``metres_per_px_x`` across and ``metres_per_px_y`` along the image's vertical; the fan covers
    ranges ``range_min_m .. range_max_m`` (the near and far arcs: ellipse arcs centred on the apex
    when the two scales differ) and bearings within ``+-hfov_rad / 2`` of the vertical through the
    apex (bearing positive left, as in the sonar frame).
    """

    width_px: int
    height_px: int
    apex_x_px: float
    apex_y_px: float
    metres_per_px_x: float
    metres_per_px_y: float
    range_min_m: float
    range_max_m: float
    hfov_rad: float

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 2:
                raise ValueError(f"FanGeometry.{name}: must be an integer >= 2, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("apex_x_px", "apex_y_px", "metres_per_px_x", "metres_per_px_y", "range_min_m", "range_max_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"FanGeometry.{name}: expected a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"FanGeometry.{name}: must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("metres_per_px_x", "metres_per_px_y"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"FanGeometry.{name}: must be > 0 metres per pixel, got {getattr(self, name)}")
        if not 0.0 <= self.range_min_m < self.range_max_m:
            raise ValueError(
                f"FanGeometry.range_min_m, range_max_m: need 0 <= range_min_m < range_max_m, "
                f"got {self.range_min_m}, {self.range_max_m}"
            )
        hfov = self.hfov_rad
        if isinstance(hfov, bool) or not isinstance(hfov, (int, float, np.integer, np.floating)):
            raise ValueError(f"FanGeometry.hfov_rad: expected a number, got {hfov!r}")
        if not (math.isfinite(float(hfov)) and 0.0 < float(hfov) < math.pi):
            raise ValueError(f"FanGeometry.hfov_rad: must be in (0, pi) rad, got {hfov!r}")
        object.__setattr__(self, "hfov_rad", float(hfov))

    @classmethod
    def standard(
        cls, *, width_px: int, height_px: int, range_max_m: float, hfov_rad: float, range_min_m: float = 0.0
    ) -> FanGeometry:
        """The default convention: apex at ``(W / 2, H - 1)``, both scales ``range_max_m / H``.

        The range is 0 at the apex and ``range_max_m`` at ``H`` pixels above it (eq. 4 and 6).
        """
        if isinstance(height_px, bool) or not isinstance(height_px, (int, np.integer)) or height_px < 2:
            raise ValueError(f"FanGeometry.height_px: must be an integer >= 2, got {height_px!r}")
        if isinstance(width_px, bool) or not isinstance(width_px, (int, np.integer)) or width_px < 2:
            raise ValueError(f"FanGeometry.width_px: must be an integer >= 2, got {width_px!r}")
        if isinstance(range_max_m, bool) or not isinstance(range_max_m, (int, float, np.integer, np.floating)):
            raise ValueError(f"FanGeometry.range_max_m: expected a number, got {range_max_m!r}")
        m_per_px = float(range_max_m) / int(height_px)
        return cls(
            width_px=int(width_px),
            height_px=int(height_px),
            apex_x_px=int(width_px) / 2.0,
            apex_y_px=int(height_px) - 1.0,
            metres_per_px_x=m_per_px,
            metres_per_px_y=m_per_px,
            range_min_m=range_min_m,
            range_max_m=range_max_m,
            hfov_rad=hfov_rad,
        )

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the image."""
        return self.height_px, self.width_px

    @property
    def apex_px(self) -> tuple[float, float]:
        """(apex_x_px, apex_y_px)."""
        return self.apex_x_px, self.apex_y_px

    @property
    def isotropic(self) -> bool:
        """True when x and y pixels measure the same (``metres_per_px_x == metres_per_px_y``)."""
        return self.metres_per_px_x == self.metres_per_px_y

    @property
    def scale_ratio(self) -> float:
        """``metres_per_px_x / metres_per_px_y``: > 1 when the image was squeezed horizontally."""
        return self.metres_per_px_x / self.metres_per_px_y

    @property
    def metres_per_step(self) -> float:
        """The finer of the two scales [m/px]: the step of a frontier scan ray."""
        return min(self.metres_per_px_x, self.metres_per_px_y)

    @property
    def step_factors(self) -> tuple[float, float]:
        """(kx, ky): pixels along x and y per metres_per_step; exactly (1.0, 1.0) when isotropic."""
        m = self.metres_per_step
        return m / self.metres_per_px_x, m / self.metres_per_px_y

    def pixel_to_range_bearing(self, x_px: npt.ArrayLike, y_px: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(range_m, bearing_rad) of pixel coordinates (x right, y down; broadcast arrays).

        Metric offset from the apex ``(dx, dy) = ((cx - x) * mx, (cy - y) * my)`` (left, forward);
        ``range = hypot(dx, dy)``, ``bearing = atan2(dx, dy)`` in (-pi, pi], positive left.
        """
        x = _finite_array("x_px", x_px)
        y = _finite_array("y_px", y_px)
        dx = self.apex_x_px - x  # > 0 left of the centre line
        dy = self.apex_y_px - y  # > 0 above the apex
        if self.isotropic:  # one scale: the same arithmetic as the default renderer always had
            return np.hypot(dx, dy) * self.metres_per_px_y, np.arctan2(dx, dy)
        dx_m = dx * self.metres_per_px_x
        dy_m = dy * self.metres_per_px_y
        return np.hypot(dx_m, dy_m), np.arctan2(dx_m, dy_m)

    def range_bearing_to_pixel(
        self, range_m: npt.ArrayLike, bearing_rad: npt.ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        """(x_px, y_px) of points at ``range_m`` and ``bearing_rad`` (broadcast arrays).

        The inverse of :meth:`pixel_to_range_bearing` for range > 0 and bearing in (-pi, pi].
        """
        r = _finite_array("range_m", range_m)
        b = _finite_array("bearing_rad", bearing_rad)
        if self.isotropic:
            rho_px = r / self.metres_per_px_y
            return self.apex_x_px - rho_px * np.sin(b), self.apex_y_px - rho_px * np.cos(b)
        return (
            self.apex_x_px - r * np.sin(b) / self.metres_per_px_x,
            self.apex_y_px - r * np.cos(b) / self.metres_per_px_y,
        )

    def contains(self, x_px: npt.ArrayLike, y_px: npt.ArrayLike) -> np.ndarray:
        """Bool array: True where a point lies in the fan (range and bearing span; image bounds not checked)."""
        r, b = self.pixel_to_range_bearing(x_px, y_px)
        in_fan: np.ndarray = (r >= self.range_min_m) & (r <= self.range_max_m) & (np.abs(b) <= self.hfov_rad / 2.0)
        return in_fan

    def valid_mask(self) -> np.ndarray:
        """Bool (H, W): True at the pixels whose centres lie in the fan."""
        ys, xs = np.mgrid[0 : self.height_px, 0 : self.width_px].astype(np.float64)
        return self.contains(xs, ys)

    def outline_px(self, *, points_per_arc: int = 181) -> np.ndarray:
        """(N, 2) float pixel coordinates of the fan's closed outline: near arc, a side, far arc, the other side.

        With ``range_min_m == 0`` the near arc is the apex. The outline may leave the image.
        """
        if isinstance(points_per_arc, bool) or not isinstance(points_per_arc, int) or points_per_arc < 2:
            raise ValueError(f"points_per_arc: must be an integer >= 2, got {points_per_arc!r}")
        half = self.hfov_rad / 2.0
        b = np.linspace(-half, half, points_per_arc)
        near_x, near_y = self.range_bearing_to_pixel(np.full_like(b, self.range_min_m), b)
        far_x, far_y = self.range_bearing_to_pixel(np.full_like(b, self.range_max_m), b[::-1])
        return np.column_stack([np.concatenate([near_x, far_x]), np.concatenate([near_y, far_y])])

    def to_dict(self) -> dict[str, float | int]:
        """The fields as a JSON-ready dict, plus ``hfov_deg``."""
        out: dict[str, float | int] = dataclasses.asdict(self)
        out["hfov_deg"] = math.degrees(self.hfov_rad)
        return out


class FanRenderer:
    """Renders polar sonar images of one :class:`SonarSpec` into fan images.

    By default the fan is ``spec.fan_size_px(height_px)`` in the standard convention (apex at
    ``(W / 2, H - 1)``, ``spec.range_max_m / H`` metres per pixel). With ``geometry`` the image is
    the one that geometry describes (its size, apex, per-axis scales, near and far arcs and
    aperture): pixels outside the geometry's fan or outside the spec's bearing and range span are 0.
    This draws resized fans with a cut near range and the apex below the image.

    The ``cv2.remap`` maps are built once, in the constructor; :meth:`render` only remaps. With
    ``native`` (default) a uint8 polar image is drawn by the compiled render (``fan.c``, built at
    first use by :mod:`core.native`) from tables of the same maps: the image ``cv2.remap`` draws,
    bit for bit, in about a third of its time; float32 images, and every image when no C compiler
    is there (:func:`native_error` says why) or with ``native=False``, go through ``cv2.remap``.
    """

    def __init__(
        self,
        spec: SonarSpec,
        *,
        height_px: int | None = None,
        geometry: FanGeometry | None = None,
        native: bool = True,
    ) -> None:
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        if not isinstance(spec, SonarSpec):
            raise ValueError(f"spec: expected SonarSpec, got {type(spec).__name__}")
        if geometry is not None and not isinstance(geometry, FanGeometry):
            raise ValueError(f"geometry: expected FanGeometry or None, got {type(geometry).__name__}")
        if height_px is None and geometry is None:
            raise ValueError("height_px: needed when no geometry is given")
        if height_px is not None and (isinstance(height_px, bool) or int(height_px) != height_px or height_px < 2):
            raise ValueError(f"height_px: must be an integer >= 2, got {height_px!r}")
        bearings = spec.bearings_rad
        assert bearings is not None  # SonarSpec.__post_init__ always sets it
        if geometry is None:
            assert height_px is not None
            h, w = spec.fan_size_px(int(height_px))
            half = max(abs(float(bearings[0])), abs(float(bearings[-1])))
            self._geometry = FanGeometry.standard(
                width_px=w,
                height_px=h,
                range_max_m=spec.range_max_m,
                hfov_rad=min(max(spec.hfov_rad, 2.0 * half), math.nextafter(math.pi, 0.0)),
                range_min_m=spec.range_min_m,
            )
        else:
            if height_px is not None and int(height_px) != geometry.height_px:
                raise ValueError(f"height_px: {height_px} differs from geometry.height_px={geometry.height_px}")
            self._geometry = geometry
        self._spec = spec
        g = self._geometry
        self._shape = g.shape
        h, w = self._shape
        self._cx, self._cy = g.apex_px
        self._m_per_px = g.metres_per_px_y

        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        range_m, bearing_rad = g.pixel_to_range_bearing(xs, ys)
        in_bearing = (bearing_rad >= bearings[0]) & (bearing_rad <= bearings[-1])
        in_range = (range_m >= spec.range_min_m) & (range_m <= spec.range_max_m)
        valid = in_bearing & in_range
        if geometry is not None:
            valid &= (range_m >= g.range_min_m) & (range_m <= g.range_max_m) & (np.abs(bearing_rad) <= g.hfov_rad / 2.0)

        beam_idx = np.interp(bearing_rad, bearings, np.arange(spec.n_beams, dtype=np.float64))
        bin_idx = (range_m - spec.range_min_m) / spec.range_resolution_m - 0.5
        bin_idx = np.clip(bin_idx, 0.0, spec.n_bins - 1.0)
        map_x = np.where(valid, beam_idx, _OUTSIDE).astype(np.float32)
        map_y = np.where(valid, bin_idx, _OUTSIDE).astype(np.float32)
        # Fixed-point maps: remap is several times faster with them than with float maps.
        self._maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        self._valid: np.ndarray = valid
        self._valid.setflags(write=False)
        self._kernel: Any = _native_kernel() if native else None
        self._tables = self._native_tables() if self._kernel is not None else None
        if self._tables is None:
            self._kernel = None
        # the tables' addresses, taken once (ndarray.ctypes.data costs microseconds)
        self._tables_at: tuple[int, ...] = ()
        if self._tables is not None:
            self._tables_at = (self._tables[0].shape[0], *(t.ctypes.data for t in self._tables))

    @property
    def geometry(self) -> FanGeometry:
        """The geometry of the rendered image (:meth:`FanGeometry.standard` unless one was given)."""
        return self._geometry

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
        """(cx, cy): the sonar's position in the fan image, pixels ((W / 2, H - 1) by default)."""
        return self._cx, self._cy

    @property
    def metres_per_px(self) -> float:
        """Metres per pixel along y: ``spec.range_max_m / H`` by default (eq. 6's Delta_r), both axes."""
        return self._m_per_px

    @property
    def valid_mask(self) -> np.ndarray:
        """Read-only bool (H, W): True where a pixel lies inside the bearing and range span."""
        return self._valid

    @property
    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """The fixed-point ``cv2.remap`` maps, built once per renderer."""
        return self._maps

    @property
    def native(self) -> bool:
        """True when uint8 images are drawn by the compiled render (False: by ``cv2.remap``)."""
        return self._kernel is not None

    def _native_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """fan.c's tables of the maps: the runs (row, first column, end) of in-fan pixels, and
        per such pixel its sample's flat index in the polar image padded by a column and a row
        and its fraction (map2); None (cv2.remap draws) if a map points where fan.c does not
        read: outside the image, or past the last sample with a weight on the padding."""
        n_bins, n_beams = self._spec.n_bins, self._spec.n_beams
        ys, xs = np.nonzero(self._valid)
        m1, m2 = self._maps
        sx = m1[ys, xs, 0].astype(np.int64)
        sy = m1[ys, xs, 1].astype(np.int64)
        frac = m2[ys, xs].astype(np.int64)
        fx, fy = frac & ((1 << _TAB_BITS) - 1), frac >> _TAB_BITS
        inside = (sx >= 0) & (sy >= 0) & (sx <= n_beams - 1) & (sy <= n_bins - 1)
        if not (np.all(inside) and np.all(fx[sx == n_beams - 1] == 0) and np.all(fy[sy == n_bins - 1] == 0)):
            return None
        offset = np.ascontiguousarray(sy * (n_beams + 1) + sx, dtype=np.int32)
        fraction = np.ascontiguousarray(frac, dtype=np.uint16)
        if ys.size == 0:
            return np.zeros((0, 3), dtype=np.int32), offset, fraction
        starts = np.flatnonzero(np.concatenate([[True], (np.diff(ys) != 0) | (np.diff(xs) != 1)]))
        ends = np.concatenate([starts[1:], [ys.size]])
        runs = np.column_stack([ys[starts], xs[starts], xs[ends - 1] + 1])
        return np.ascontiguousarray(runs, dtype=np.int32), offset, fraction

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
        if self._kernel is not None and src.dtype == np.uint8:
            h, w = self._shape
            out = np.empty((h, w), dtype=np.uint8)
            # fan.c's work space, per call: a renderer may draw in several threads at once
            padded = np.empty((self._spec.n_bins + 1) * (self._spec.n_beams + 1), dtype=np.uint8)
            self._kernel(
                src.ctypes.data,
                self._spec.n_bins,
                self._spec.n_beams,
                h,
                w,
                *self._tables_at,
                padded.ctypes.data,
                out.ctypes.data,
            )
            return out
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
        0 on the boresight, positive left of the centre line, in (-pi, pi] (per-axis scales with a
        geometry: :meth:`FanGeometry.pixel_to_range_bearing`).
        """
        return self._geometry.pixel_to_range_bearing(x_px, y_px)

    def range_bearing_to_pixel(
        self, range_m: npt.ArrayLike, bearing_rad: npt.ArrayLike
    ) -> tuple[np.ndarray, np.ndarray]:
        """(x_px, y_px) of points at ``range_m`` and ``bearing_rad`` (broadcast arrays).

        The exact inverse of :meth:`pixel_to_range_bearing` for range > 0 and bearing in (-pi, pi].
        """
        return self._geometry.range_bearing_to_pixel(range_m, bearing_rad)


def _finite_array(name: str, value: npt.ArrayLike) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert to a float array ({exc})") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr
