"""Polar frontier extraction from fan sonar images (paper section 3.1: Algorithm 1, eq. 4-6).

For every scan angle ``theta`` (the image polar angle, 90 deg on the boresight) a ray is walked
outward from the apex ``(cx, cy) = (W / 2, H - 1)`` for ``r = 1 .. H`` pixels (eq. 4)::

    x = cx + r cos(theta),   y = cy - r sin(theta)

and the first pixel whose grey level is ``>= I_th`` is the frontier point of that angle (eq. 5).
The bearing in the sonar frame is ``theta - 90 deg`` (positive to the left, like the sonar's y
axis: a pixel left of the apex has ``theta > 90 deg``), the range is ``r * R_max / H`` metres.

Choices where the paper is vague (written down here, pinned by tests/core/perception/test_frontier.py):

- Rounding of eq. 4: each coordinate is rounded to the nearest pixel, halves upward
  (``floor(v + 0.5)``), evaluated in float64 in the order written above. Both implementations
  below use exactly this arithmetic, so they agree bit for bit.
- A sample outside the image ends its ray: the image is convex and the rounded coordinates are
  monotone in ``r``, so a ray that has left the image never comes back.
- ``range_m`` and ``bearing_rad`` are the ray's own polar coordinates (step ``r`` and scan angle
  ``theta``), not those of the rounded pixel centre; ``pixels_xy`` is the pixel that was tested
  (integer coordinates, x right, y down). They differ by the rounding, at most half a pixel on
  each axis.
- At most one point per scan angle, in scan-angle order. Algorithm 1 collects a *set* of pixels,
  so near the apex, where neighbouring rays hit the same pixel, the paper would merge them; we keep
  one point per angle (each carries its own bearing) and leave de-duplication to the map.
- Eq. 6 writes ``x_p = (H - y) * Delta_r``; with the apex at row ``H - 1`` (eq. 4) the forward
  distance of a pixel is ``(H - 1 - y) * Delta_r``, which is what we use where a pixel is turned
  into metres (console.frontier_cmd).

Beyond the paper, for real (noisy) images:

- optional pre-smoothing (``median`` or ``gaussian``, ``smoothing_kernel_px``) before the search;
  the reported intensity is the grey level of the searched (smoothed) image;
- ``min_range_m`` skips the near-field ring: ray steps with ``r * R_max / H < min_range_m``;
- CFAR along each ray (``ca_cfar`` / ``soca_cfar``). For a ray sample (cell under test) the noise is
  estimated from ``cfar_train_px`` training cells on each side beyond ``cfar_guard_px`` guard cells,
  on the ray's valid samples only (from the minimum range to the image edge). A side near the end
  of a ray is used when it still holds at least ``ceil(cfar_train_px / 2)`` cells. CA pools the
  cells of the usable sides; SOCA takes the smaller of the usable side means (it keeps a target's
  own echo, which lies beyond the leading edge, from masking that edge). A sample is detected when
  ``sample > cfar_scale * noise`` and ``sample >= cfar_floor`` (a grey-level floor that keeps faint
  speckle in black areas from firing; ``frontier.cfar_floor``, or the extractor's keyword). The
  first detection along the ray wins. ``threshold`` is not used in CFAR modes.

Fan images that do not follow the convention above (a cut near range, the apex below the image,
different x and y scales) are read through a :class:`core.perception.fan.FanGeometry`
(``extract(image, geometry=...)``): the rays start at its apex and walk from its near arc to its far
arc in steps of one pixel of the finer axis; with ``FanGeometry.standard`` the arithmetic is the
one above, bit for bit.

Detection stages for real images (all off in the default config; the paper's threshold mode
with them off is bit-identical to Algorithm 1):

- ``skip_zero_px``: grey level 0 is no data (an exported fan's cut near range, the outside of the
  fan). Zero cells are not counted in CFAR training windows (a side needs ``ceil(train / 2)``
  cells that hold data) nor in ring backgrounds. Without it, the leading window of the first
  samples behind a cut reads only zeros and CFAR fires on the near arc.
- the **ring background**: for each ray step (ring), the ``background_percentile`` of the samples
  of the scanned rays at that step (every ``s``-th ray, :data:`BACKGROUND_RAYS_MAX`), pooled over
  ``background_rings_px`` rings on each side, and the ring's interquartile range; the ranks are
  ``floor(q (n - 1))`` of the sorted pool. The image's own noise floor at that range, whatever
  the unit's gain and TVG: the near band behind a cut, spanning every beam, is background there.
- method ``relative``: a sample is bright when ``sample >= cfar_floor`` and ``sample >
  relative_factor * level + relative_k * IQR`` of its ring (a ring without data has no detections).
- ``cfar_background``: in the CFAR modes the noise estimate is at least the ring's level.
- **shadow evidence** (relative mode, ``shadow_m`` > 0; D: ``shadow_m`` in ray steps, at least 1):
  an object on the floor hides the floor behind it (a dark acoustic shadow); a lit patch of rough
  floor does not. A bright sample ``k`` is kept only if it is strong (``sample > strong_factor *
  level_k``, ``level_k`` its ring's level) or a shadow starts at one of the samples ``k + 1 .. k +
  D``: a shadow starts at ``j`` when the ``shadow_len_px`` M samples ``j .. j + M - 1`` lie inside
  the ray and their sum is ``< shadow_factor * level_k * M`` (against the bright sample's ring, so
  an echo spanning every beam, which is its own ring's level, still has a shadow behind it; zeros
  count as dark). The point is still the first run of ``min_run_px`` kept samples, so a lit floor
  farther than D before an object is skipped.
  With ``strong_shadow_m`` > 0 (D2 in ray steps, at least 1) a strong sample needs evidence too:
  the weak samples' shadow, or a shadow starting at one of ``k + 1 .. k + D2`` dark against the
  sample's own grey level (the M samples' sum ``< shadow_factor * sample * M``), or the ray's end
  within reach (``k + D2 + M >`` the ray's samples: nothing behind a far echo to look at). The
  onset of a lit floor is strong against a ring whose level still rises with range, but more
  floor follows it; an object or a wall is followed by its shadow or by dark water.
- the **leading window** (relative mode, ``lead_factor`` > 0; T = ``lead_m`` and G =
  ``lead_guard_m`` in ray steps, T at least 1): a bright sample ``k`` must also be above
  ``lead_factor`` x the mean of its ray's samples ``k - G - T .. k - G - 1`` (zeros count as dark;
  a sample nearer the ray's start than ``G + T`` samples has no whole window and passes). An echo rises above what its
  beam saw just before it; the far end of a lit floor band, bright against a ring whose other rays
  have already gone dark, does not rise above the floor before it.
- ``min_run_px``: a detection needs that many consecutive bright samples along the ray (inside
  it); the point is the run's first sample. In threshold mode "bright" is ``>= threshold``.
- **consistency across beams** (``consistency_beams`` K > 0): a ray's point is kept when at least
  ``consistency_min`` of the K rays on each side (in scan-angle order; fewer at the ends) have a
  point whose range is within ``consistency_m``; otherwise the ray has none. It removes an
  isolated single-beam outlier without moving any point (a median of ranges across beams would
  invent ranges that no sample had). With ``consistency_min <= K`` the ends of a surface, which
  have neighbours on one side only, are kept.

:data:`PRESETS` names the recommended combination (``robust``).

The vectorised extractor builds one index table per (image shape, angle set, first step) -- for
each ray and step the flat index of its pixel -- caches it, and then extracts a frame with one
gather and a first-hit search (``argmax``); CFAR uses cumulative sums along the ray axis. The
relative mode gathers the samples ring-major (row k: every ray's sample k), so that a ring is a
row and a window along a ray is a sum of consecutive rows: it sorts each ring's cells once per
frame (int32, through a ring layout cached with the table), turns every per-ring threshold into an
integer one, sums the leading and the shadow windows by doubling (uint16), takes the shadow
windows' lowest ahead by one erosion, and tests every stage as one pass over the whole array (the
per-grey-level limits by look-up tables); the runs are rows ANDed, the first per ray one argmax.
:func:`frontier_reference` is the literal, loop-by-loop Algorithm 1 that the tests and the
benchmark (:mod:`sim.bench.perception`) compare it against.

The relative mode runs compiled by default (``frontier.c``, built at first use by
:mod:`core.native`, ``FrontierExtractor(native=...)``): one pass for the ring background (a
histogram per ring), the same integer limits, and per ray a walk that reads only the samples up to
its first run (and those its shadow tests look at). It gives the numpy path's points bit for bit;
the numpy path runs when there is no C compiler (:func:`native_error` says why).
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import logging
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import cv2
import numpy as np
import numpy.typing as npt

from core.config import FRONTIER_METHODS, Config, FrontierConfig
from core.native import CompiledPart, load_c_function
from core.perception.fan import FanGeometry
from core.types import FrontierPoints, SonarFrame, SonarSpec

__all__ = [
    "BACKGROUND_RAYS_MAX",
    "CFAR_FLOOR_DEFAULT",
    "METHODS",
    "PRESETS",
    "FrontierExtractor",
    "beam_angles_deg",
    "extract_frontier",
    "first_step_px",
    "frontier_reference",
    "native_error",
    "prepare_native",
    "preset_config",
    "scan_angles_deg",
]

METHODS = FRONTIER_METHODS  # the config's choices, one list

CFAR_FLOOR_DEFAULT = FrontierConfig().cfar_floor
"""Default grey-level floor of a CFAR or relative detection (``frontier.cfar_floor``; ours, the paper uses no CFAR)."""

PRESETS: dict[str, dict[str, object]] = {
    "robust": {
        "method": "relative",
        "skip_zero_px": True,
        "background_percentile": 70.0,
        "relative_factor": 1.2,
        "cfar_floor": 70,
        "min_run_px": 3,
        "smoothing": "median",
        "smoothing_kernel_px": 3,
        "shadow_m": 0.35,
        "shadow_len_px": 12,
        "shadow_factor": 0.55,
        "strong_factor": 2.0,
        "strong_shadow_m": 0.5,
        "lead_factor": 1.4,
        "lead_m": 0.4,
        "lead_guard_m": 0.05,
    },
}
"""Named sets of FrontierConfig fields. ``robust``: the detection stages for real images, with the
defaults chosen on labelled simulated hard cases (docs/architecture.md, perception)."""


def preset_config(name: str, *, base: FrontierConfig | None = None) -> FrontierConfig:
    """``base`` (default FrontierConfig()) with the fields of preset ``name`` (:data:`PRESETS`), validated."""
    if name not in PRESETS:
        raise ValueError(f"preset: must be one of {tuple(PRESETS)}, got {name!r}")
    config = dataclasses.replace(base if base is not None else FrontierConfig(), **PRESETS[name])  # type: ignore[arg-type]
    return _checked_config(config)


# Tolerances of the float -> integer conversions (pixels, degrees): they only keep a value that
# is an integer up to float noise (1.0 m at 10/512 m per px, 155 deg after 130 steps of 1 deg)
# from falling to the wrong side.
_EPS_PX = 1e-9
_EPS_DEG = 1e-9


# --------------------------------------------------------------------------------------------
# Angle sets and the metric conversion
# --------------------------------------------------------------------------------------------


def scan_angles_deg(
    *, angle_min_deg: float = 25.0, angle_max_deg: float = 155.0, angle_step_deg: float = 1.0
) -> np.ndarray:
    """The scan angles ``angle_min_deg, angle_min_deg + step, ... <= angle_max_deg`` [deg], float64.

    Image polar angles (90 deg = boresight, > 90 deg left). The defaults are Algorithm 1's
    25 .. 155 deg in 1 deg steps (131 angles).
    """
    lo, hi, step = float(angle_min_deg), float(angle_max_deg), float(angle_step_deg)
    for name, value in (("angle_min_deg", lo), ("angle_max_deg", hi), ("angle_step_deg", step)):
        if not math.isfinite(value):
            raise ValueError(f"{name}: must be finite, got {value}")
    if not 0.0 <= lo <= hi <= 180.0:
        raise ValueError(f"angle_min_deg, angle_max_deg: need 0 <= min <= max <= 180, got {lo}, {hi}")
    if step <= 0.0:
        raise ValueError(f"angle_step_deg: must be > 0, got {step}")
    n = math.floor((hi - lo) / step + _EPS_DEG) + 1
    return np.minimum(lo + step * np.arange(n, dtype=np.float64), hi)  # no rounding past the end


def beam_angles_deg(spec: SonarSpec) -> np.ndarray:
    """One scan angle per beam of ``spec`` [deg]: ``90 + degrees(spec.bearings_rad)``, ascending.

    Follows the spec's real (possibly uneven) bearing table, so a fan image rendered from a polar
    image is scanned along its beams' centre lines.
    """
    if not isinstance(spec, SonarSpec):
        raise ValueError(f"spec: expected SonarSpec, got {type(spec).__name__}")
    assert spec.bearings_rad is not None  # SonarSpec.__post_init__ always sets it
    angles: np.ndarray = 90.0 + np.degrees(spec.bearings_rad)
    return angles


def first_step_px(min_range_m: float, *, height_px: int, range_max_m: float) -> int:
    """The first ray step ``r`` [px] (>= 1) whose range ``r * range_max_m / height_px`` is >= ``min_range_m``."""
    if min_range_m <= 0.0:
        return 1
    metres_per_px = range_max_m / height_px
    return max(1, math.ceil(min_range_m / metres_per_px - _EPS_PX))


def _round_half_up(value: float) -> int:
    """Nearest integer, halves upward: the pixel rounding of eq. 4 (scalar form)."""
    return math.floor(value + 0.5)


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------


def _check_image(image: npt.ArrayLike) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image: expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected dtype uint8, got {image.dtype}")
    if image.ndim != 2:
        raise ValueError(f"image: expected a 2-D (H, W) grey image, got shape {image.shape}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"image: expected at least 2 x 2 pixels, got shape {image.shape}")
    return image


def _check_positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name}: must be finite and > 0, got {value}")
    return value


def _check_grey(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected an integer grey level 0..255, got {value!r}")
    if int(value) != value or not 0 <= value <= 255:
        raise ValueError(f"{name}: expected an integer grey level 0..255, got {value!r}")
    return int(value)


def _check_angles(angles_deg: npt.ArrayLike | None) -> np.ndarray:
    try:
        angles = np.array(angles_deg, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"angles_deg: cannot convert to a float array ({exc})") from None
    if angles.ndim != 1:
        raise ValueError(f"angles_deg: expected a 1-D array of angles, got shape {angles.shape}")
    if not np.all(np.isfinite(angles)):
        raise ValueError("angles_deg: contains non-finite values")
    if angles.size and (angles.min() < 0.0 or angles.max() > 180.0):
        raise ValueError(f"angles_deg: must lie in [0, 180] deg, got {angles.min()} .. {angles.max()}")
    angles.setflags(write=False)
    return angles


def _check_cfar(guard_px: int, train_px: int, scale: float, floor: int) -> tuple[int, int, float, int]:
    for name, value, lo in (("cfar_guard_px", guard_px, 0), ("cfar_train_px", train_px, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
            raise ValueError(f"{name}: expected an integer >= {lo}, got {value!r}")
    return int(guard_px), int(train_px), _check_positive("cfar_scale", scale), _check_grey("cfar_floor", floor)


def _checked_config(config: object) -> FrontierConfig:
    """A validated, normalised copy of ``config`` (the same rules as ``Config.validate``)."""
    if config is None:
        return FrontierConfig()
    if not isinstance(config, FrontierConfig):
        raise ValueError(f"config: expected FrontierConfig, got {type(config).__name__}")
    copy = dataclasses.replace(config)
    Config(frontier=copy).validate()  # raises ConfigError (a ValueError) naming frontier.<field>
    return copy


# --------------------------------------------------------------------------------------------
# The literal Algorithm 1 (reference)
# --------------------------------------------------------------------------------------------


def frontier_reference(
    image: np.ndarray,
    *,
    threshold: int,
    angles_deg: npt.ArrayLike | None,
    range_max_m: float,
    min_range_m: float = 0.0,
    method: str = "threshold",
    cfar_guard_px: int = 2,
    cfar_train_px: int = 10,
    cfar_scale: float = 3.0,
    cfar_floor: int = CFAR_FLOOR_DEFAULT,
    cfar_background: bool = False,
    skip_zero_px: bool = False,
    relative_factor: float = 2.0,
    relative_k: float = 0.0,
    background_percentile: float = 50.0,
    background_rings_px: int = 0,
    min_run_px: int = 1,
    shadow_m: float = 0.0,
    shadow_len_px: int = 8,
    shadow_factor: float = 0.4,
    strong_factor: float = 2.0,
    strong_shadow_m: float = 0.0,
    lead_factor: float = 0.0,
    lead_m: float = 0.4,
    lead_guard_m: float = 0.05,
    consistency_beams: int = 0,
    consistency_min: int = 1,
    consistency_m: float = 0.3,
    t_s: float = 0.0,
    frame_id: int = 0,
) -> FrontierPoints:
    """Algorithm 1 as written: for each angle, for r = first step .. H, test one pixel, stop at the first hit.

    Plain Python loops, one pixel at a time; the reference for :class:`FrontierExtractor` in the
    tests and in :func:`sim.bench.perception.bench_frontier`. No pre-smoothing (smooth the image first if wanted).
    ``method`` "ca_cfar" / "soca_cfar" runs the CFAR test of the module docstring, also cell by cell;
    "relative" the ring background test (with the ``lead_*`` test and the ``shadow_*`` /
    ``strong_factor`` evidence).
    ``min_run_px`` and the ``consistency_*`` keywords are the run and the cross-beam stages; every
    keyword means what the FrontierConfig field of that name means, with the same defaults.
    """
    _check_image(image)
    if method not in METHODS:
        raise ValueError(f"method: must be one of {METHODS}, got {method!r}")
    threshold = _check_grey("threshold", threshold)
    angles = _check_angles(angles_deg)
    range_max_m = _check_positive("range_max_m", range_max_m)
    guard, train, scale, floor = _check_cfar(cfar_guard_px, cfar_train_px, cfar_scale, cfar_floor)
    h, w = image.shape
    cx, cy = w / 2.0, h - 1.0
    metres_per_px = range_max_m / h
    r_first = first_step_px(float(min_range_m), height_px=h, range_max_m=range_max_m)

    # Every ray's samples (r, x, y, grey), from the first step to the image's edge.
    rays: list[list[tuple[int, int, int, int]]] = []
    for theta_deg in angles.tolist():
        c = math.cos(math.radians(theta_deg))
        s = math.sin(math.radians(theta_deg))
        ray = []
        for r in range(r_first, h + 1):
            x = _round_half_up(cx + r * c)
            y = _round_half_up(cy - r * s)
            if not (0 <= x < w and 0 <= y < h):
                break  # left the image: a straight ray never re-enters it
            ray.append((r, x, y, image.item(y, x)))
        rays.append(ray)

    # The ring background: per step r, the samples of every ray at r - rings .. r + rings.
    background: dict[int, tuple[int, int] | None] = {}
    if method == "relative" or (method != "threshold" and cfar_background):
        by_ring: dict[int, list[int]] = {}
        for ray in rays[:: _background_stride(len(rays))]:
            for r, _x, _y, value in ray:
                if not (skip_zero_px and value == 0):
                    by_ring.setdefault(r, []).append(value)
        for r in range(r_first, h + 1):
            pool = sorted(
                v for q in range(r - background_rings_px, r + background_rings_px + 1) for v in by_ring.get(q, [])
            )
            if pool:
                n = len(pool)
                level = pool[math.floor((background_percentile / 100.0) * (n - 1))]
                iqr = pool[math.floor(0.75 * (n - 1))] - pool[math.floor(0.25 * (n - 1))]
                background[r] = (level, iqr)
            else:
                background[r] = None

    shadow_steps = _shadow_steps(shadow_m, metres_per_px)
    strong_steps = _shadow_steps(strong_shadow_m, metres_per_px)
    lead_steps, lead_guard = _lead_steps(lead_m, lead_guard_m, metres_per_px)

    def dark(ray: list[tuple[int, int, int, int]], j: int, level: int) -> bool:
        """A shadow starts at sample j: its shadow_len_px samples (inside the ray) are dark against ``level``."""
        if j + shadow_len_px > len(ray):
            return False
        total = sum(ray[q][3] for q in range(j, j + shadow_len_px))
        return total < shadow_factor * level * shadow_len_px

    def bright(ray: list[tuple[int, int, int, int]], k: int) -> bool:
        r, _x, _y, value = ray[k]
        if method == "threshold":
            return value >= threshold
        if method == "relative":
            ring = background[r]
            if ring is None or not (value >= floor and value > relative_factor * ring[0] + relative_k * ring[1]):
                return False
            if lead_factor > 0.0 and k - lead_guard - lead_steps >= 0:
                window = [ray[q][3] for q in range(k - lead_guard - lead_steps, k - lead_guard)]
                if not value > lead_factor * (sum(window) / len(window)):
                    return False
            if shadow_m > 0.0 and not value > strong_factor * ring[0]:
                return any(dark(ray, j, ring[0]) for j in range(k + 1, k + shadow_steps + 1))
            if shadow_m > 0.0 and strong_shadow_m > 0.0:
                ends = k + strong_steps + shadow_len_px > len(ray)
                return (
                    ends
                    or any(dark(ray, j, value) for j in range(k + 1, k + strong_steps + 1))
                    or any(dark(ray, j, ring[0]) for j in range(k + 1, k + shadow_steps + 1))
                )
            return True

        def counted(j: int) -> bool:
            return 0 <= j < len(ray) and not (skip_zero_px and ray[j][3] == 0)

        lead = [ray[j][3] for j in range(k - guard - train, k - guard) if counted(j)]
        lag = [ray[j][3] for j in range(k + guard + 1, k + guard + 1 + train) if counted(j)]
        sides = [side for side in (lead, lag) if len(side) >= max(1, (train + 1) // 2)]
        if not sides:
            return False
        if method == "ca_cfar":
            noise = sum(sum(side) for side in sides) / sum(len(side) for side in sides)
        else:
            noise = min(sum(side) / len(side) for side in sides)
        if cfar_background:
            ring = background[r]
            noise = max(noise, ring[0] if ring is not None else 0)
        return value >= floor and value > scale * noise

    hits: list[tuple[int, int, int, int] | None] = []
    for ray in rays:
        hit = None
        for k in range(len(ray) - min_run_px + 1):
            if all(bright(ray, j) for j in range(k, k + min_run_px)):
                hit = ray[k]
                break
        hits.append(hit)

    pixels, ranges, bearings, values = [], [], [], []
    for i, (theta_deg, hit) in enumerate(zip(angles.tolist(), hits, strict=True)):
        if hit is None:
            continue
        r, x, y, value = hit
        if consistency_beams > 0:
            agree = 0
            for j in range(i - consistency_beams, i + consistency_beams + 1):
                other = hits[j] if 0 <= j < len(hits) and j != i else None
                if other is not None and abs(r * metres_per_px - other[0] * metres_per_px) <= consistency_m:
                    agree += 1
            if agree < consistency_min:
                continue
        pixels.append((x, y))
        ranges.append(r * metres_per_px)
        bearings.append(math.radians(theta_deg - 90.0))
        values.append(value)
    return FrontierPoints(
        t_s=t_s,
        pixels_xy=np.asarray(pixels, dtype=np.float64).reshape(-1, 2),
        range_m=np.asarray(ranges, dtype=np.float64),
        bearing_rad=np.asarray(bearings, dtype=np.float64),
        intensity=np.asarray(values, dtype=np.uint8),
        frame_id=frame_id,
    )


# --------------------------------------------------------------------------------------------
# The vectorised extractor
# --------------------------------------------------------------------------------------------


class _RayTable(NamedTuple):
    """Per (image shape, angle set, first step, fan geometry): where each ray's samples are in the image."""

    flat_index: np.ndarray  # (n_angles, L) intp into image.ravel(); 0 past a ray's end
    n_valid: np.ndarray  # (n_angles,) samples of each ray inside the image (a prefix of its row)
    steps_px: np.ndarray  # (L,) the ray step r of each column, first_step .. first_step + L - 1
    bearings_rad: np.ndarray  # (n_angles,) theta - 90 deg
    # (n_angles,) steps a ray skips before it enters the image (apex below it); sample k of ray i
    # is at step steps_px[k] + step_offset[i]. All 0 for an apex inside the image (the default).
    step_offset: np.ndarray
    in_ray: np.ndarray  # (n_angles, L) bool: column k < n_valid (the ray's own samples)
    flat_index_t: np.ndarray  # (L, n_angles): flat_index ring-major (row k: every ray's sample k)
    in_ray_t: np.ndarray  # (L, n_angles): in_ray ring-major
    flat_index_32: np.ndarray  # flat_index as int32 (the compiled kernel's: half the bytes to read), or empty


@functools.lru_cache(maxsize=32)
def _ray_table(
    height_px: int,
    width_px: int,
    angles_bytes: bytes,
    r_first: int,
    r_last: int | None = None,
    apex_xy_px: tuple[float, float] | None = None,
    step_factors: tuple[float, float] = (1.0, 1.0),
) -> _RayTable:
    """The table of rays from ``apex_xy_px`` (default ``(W / 2, H - 1)``) for steps ``r_first .. r_last``
    (default ``H``); step ``r`` of angle ``theta`` is at ``apex + (r kx cos theta, -r ky sin theta)``
    with ``(kx, ky) = step_factors``. A ray's samples are its in-image run: the samples before it
    enters the image are skipped (``step_offset``), the ray ends where it leaves the image."""
    angles = np.frombuffer(angles_bytes, dtype=np.float64)
    # Trigonometry with the same scalar functions as the reference, so the table is bit-identical.
    cos = np.array([math.cos(math.radians(a)) for a in angles.tolist()], dtype=np.float64)
    sin = np.array([math.sin(math.radians(a)) for a in angles.tolist()], dtype=np.float64)
    bearings = np.array([math.radians(a - 90.0) for a in angles.tolist()], dtype=np.float64)
    cx, cy = (width_px / 2.0, height_px - 1.0) if apex_xy_px is None else apex_xy_px
    kx, ky = step_factors  # exactly 1.0 by default: r * 1.0 == r, so the default table is unchanged
    steps = np.arange(r_first, (height_px if r_last is None else r_last) + 1, dtype=np.int64)
    r = steps.astype(np.float64)[None, :]
    x = np.floor(cx + (r * kx) * cos[:, None] + 0.5)
    y = np.floor(cy - (r * ky) * sin[:, None] + 0.5)
    inside = (x >= 0) & (x < width_px) & (y >= 0) & (y < height_px)
    # A ray's samples start where it enters the image (its first step with an apex inside it) and
    # end at its first sample outside after that (as in the reference): the image is convex.
    offset = np.argmax(inside, axis=1).astype(np.int64) if inside.size else np.zeros(len(angles), np.int64)
    if np.any(offset):
        cols = np.minimum(offset[:, None] + np.arange(inside.shape[1])[None, :], inside.shape[1] - 1)
        shifted = offset[:, None] + np.arange(inside.shape[1])[None, :] < inside.shape[1]
        inside = np.take_along_axis(inside, cols, axis=1) & shifted
        x = np.take_along_axis(x, cols, axis=1)
        y = np.take_along_axis(y, cols, axis=1)
    n_valid = np.cumprod(inside, axis=1, dtype=np.int64).sum(axis=1)  # leading in-image samples
    length = int(n_valid.max()) if n_valid.size else 0
    in_ray = np.arange(length)[None, :] < n_valid[:, None]
    flat = np.where(in_ray, y[:, :length] * width_px + x[:, :length], 0).astype(np.intp)
    offset = np.where(n_valid > 0, offset, 0)
    flat_t, in_ray_t = np.ascontiguousarray(flat.T), np.ascontiguousarray(in_ray.T)
    # The compiled kernel's int32 copy; an image of 2**31 pixels or more has none (the numpy path reads it).
    flat_32 = flat.astype(np.int32) if height_px * width_px < 2**31 else np.zeros((0, 0), np.int32)
    for arr in (flat, n_valid, steps, bearings, offset, in_ray, flat_t, in_ray_t, flat_32):
        arr.setflags(write=False)
    return _RayTable(flat, n_valid, steps[:length], bearings, offset, in_ray, flat_t, in_ray_t, flat_32)


def _smooth(image: np.ndarray, kind: str, kernel_px: int) -> np.ndarray:
    if kind == "none" or kernel_px <= 1:
        return image
    if kind == "median":
        return cv2.medianBlur(image, kernel_px)
    return cv2.GaussianBlur(image, (kernel_px, kernel_px), 0)


def _first_threshold(samples: np.ndarray, n_valid: np.ndarray, threshold: int) -> tuple[np.ndarray, np.ndarray]:
    """(found, k): for each ray, whether and where the first sample >= threshold lies."""
    hit = samples >= threshold
    k = np.argmax(hit, axis=1)
    rows = np.arange(samples.shape[0])
    # Past a ray's end the table points at pixel 0: a first hit there means no hit inside.
    return hit[rows, k] & (k < n_valid), k


def _first_run(bright: np.ndarray, in_ray: np.ndarray, run: int) -> tuple[np.ndarray, np.ndarray]:
    """(found, k) of the first ``run`` consecutive bright samples inside each ray (k: the run's
    first); ``in_ray``: the ray table's mask of each ray's own samples."""
    n_rays, length = bright.shape
    inside = bright & in_ray
    if run > 1:
        if length < run:
            return np.zeros(n_rays, dtype=bool), np.zeros(n_rays, dtype=np.int64)
        # Sample k starts a run when samples k .. k + run - 1 are all bright: a grey erosion with
        # anchor (0, 0) (the border past the end is 0), of which the starts k <= length - run count.
        eroded = cv2.erode(
            inside.view(np.uint8),
            np.ones((1, run), np.uint8),
            anchor=(0, 0),
            borderType=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        inside = eroded[:, : length - run + 1].view(bool)  # (n_rays, length - run + 1)
    first = np.argmax(inside, axis=1)
    return inside[np.arange(n_rays), first], first


BACKGROUND_RAYS_MAX = 64
"""The ring background is estimated from every ``s``-th ray, ``s = ceil(n_rays / 64)`` (the first
included): enough samples per ring, and a bounded cost for one-scan-per-beam angle sets."""


def _background_stride(n_rays: int) -> int:
    return max(1, -(-n_rays // BACKGROUND_RAYS_MAX))


def _bytes(n_valid: np.ndarray) -> bytes:
    """``n_valid`` as the int64 bytes that key the per-table caches below."""
    return np.ascontiguousarray(n_valid, dtype=np.int64).tobytes()


def _ring_background(
    samples: np.ndarray,
    n_valid: np.ndarray,
    *,
    skip_zero: bool,
    rings: int,
    percentile: float = 50.0,
    with_iqr: bool = True,
    step_offset: np.ndarray | None = None,
    ring_major: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(level, iqr, has) per ring [grey levels]: the samples of the rays at that step (every
    ``s``-th ray, :data:`BACKGROUND_RAYS_MAX`) and at ``rings`` steps on each side, zeros left out
    with ``skip_zero``. Ranks as in the reference: the sorted pool's value of rank
    ``floor(q (n - 1))`` (0-based) for the quantile q. ``iqr`` is zero unless ``with_iqr``.

    Ring ``j`` holds sample ``k`` of ray ``i`` when ``j = k + step_offset[i]`` (a fan geometry's
    rays that enter the image late skip ``step_offset[i]`` steps; None: 0), so a ring is one range
    for every ray. There are ``L + max(step_offset)`` rings; :func:`_per_sample` spreads them back.

    Each ring's pool is sorted once, as int32 (numpy sorts 32-bit integers with SIMD, several
    times faster than uint8): its cells are gathered by :func:`_ring_layout` (cached per ray
    table), a cell that holds no sample (or a zero, with ``skip_zero``) is 256, past every grey
    level, and ``n`` is the count of cells below 256."""
    length = samples.shape[0 if ring_major else 1]
    offset = b"" if step_offset is None else np.ascontiguousarray(step_offset, dtype=np.int64).tobytes()
    index, empty = _ring_layout(_bytes(n_valid), offset, length, ring_major)
    cells = cv2.LUT(samples.reshape(-1)[index], _NO_ZERO if skip_zero else _GREYS)  # (n_rings, m) int32
    np.copyto(cells, 256, where=empty)
    n_rings, m = cells.shape
    if rings > 0:
        # The pool of ring j: the cells of rings j - rings .. j + rings (those that exist).
        pooled = np.full((n_rings, (2 * rings + 1) * m), 256, dtype=np.int32)
        for d in range(-min(rings, n_rings - 1), min(rings, n_rings - 1) + 1):
            block = pooled[:, (d + rings) * m : (d + rings + 1) * m]
            block[max(0, -d) : n_rings - max(0, d)] = cells[max(0, d) : n_rings - max(0, -d)]
        cells = pooled
    cells.sort(axis=1)
    n = cv2.reduce((cells < 256).view(np.uint8), 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)[:, 0]
    has = n > 0
    rows = np.arange(n_rings)

    def rank(q: float) -> np.ndarray:  # the value of rank floor(q (n - 1)); rings without samples: 0
        value: np.ndarray = np.where(has, cells[rows, np.maximum(np.floor(q * (n - 1)), 0).astype(np.intp)], 0)
        return value.astype(np.float64)

    level = rank(percentile / 100.0)
    iqr = rank(0.75) - rank(0.25) if with_iqr else np.zeros(n_rings)
    return level, iqr, has


_GREYS = np.arange(256, dtype=np.int32)  # cv2.LUT tables: the grey level as int32 ...
_NO_ZERO = np.where(_GREYS == 0, 256, _GREYS).astype(np.int32)  # ... with 0 (no data) past every level
for _table in (_GREYS, _NO_ZERO):
    _table.setflags(write=False)


@functools.lru_cache(maxsize=32)
def _ring_layout(
    n_valid_bytes: bytes, offset_bytes: bytes, length: int, ring_major: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(index, empty), each (n_rings, m): for ring j and the background ray i (every ``s``-th ray,
    :data:`BACKGROUND_RAYS_MAX`), the flat index into the ``(n_rays, length)`` samples of the ray's
    sample at that ring (``k = j - offset``), and whether it has none there (``k`` outside
    ``0 .. n_valid - 1``; its index is then 0). ``offset_bytes`` empty: no offsets. ``ring_major``:
    the index into the ``(length, n_rays)`` layout instead. Read-only, cached."""
    n_valid = np.frombuffer(n_valid_bytes, dtype=np.int64)
    n_rays = n_valid.size
    offset = np.frombuffer(offset_bytes, dtype=np.int64) if offset_bytes else np.zeros(n_rays, np.int64)
    n_rings = length + (int(offset.max()) if n_rays else 0)
    rays = np.arange(0, n_rays, _background_stride(n_rays))
    k = np.arange(n_rings)[:, None] - offset[rays][None, :]
    empty = (k < 0) | (k >= n_valid[rays][None, :])
    flat = k * n_rays + rays[None, :] if ring_major else rays[None, :] * length + k
    index = np.where(empty, 0, flat).astype(np.intp)
    for arr in (index, empty):
        arr.setflags(write=False)
    return index, empty


def _per_sample(per_ring: np.ndarray, length: int, step_offset: np.ndarray | None) -> np.ndarray:
    """A per-ring array (of :func:`_ring_background`) as an array broadcasting to the samples
    ``(n_rays, length)``: ``(1, length)`` without offsets, else ``(n_rays, length)``."""
    if step_offset is None:
        return per_ring[None, :length]
    spread: np.ndarray = per_ring[np.arange(length)[None, :] + step_offset[:, None].astype(np.intp)]
    return spread


def _cfar_cells(
    samples: np.ndarray,
    in_ray: np.ndarray,
    *,
    guard: int,
    train: int,
    scale: float,
    floor: int,
    soca: bool,
    skip_zero: bool = False,
    noise_min: np.ndarray | None = None,
) -> np.ndarray:
    """Which samples pass the CFAR test (windows from cumulative sums); ``in_ray``: the ray table's
    mask of each ray's own samples; ``noise_min`` (broadcasting to the samples) is a lower bound of
    the noise estimate, the ring background of ``cfar_background``."""
    n_rays, length = samples.shape
    k = np.arange(length, dtype=np.int64)
    # Past a ray's end its values are 0 and it holds no cells, so the cumulative sums are flat
    # there and a window needs clipping to [0, length] only: one column index for every ray.
    vals = np.where(in_ray, samples, 0).astype(np.int64)
    csum = np.zeros((n_rays, length + 1), dtype=np.int64)
    np.cumsum(vals, axis=1, out=csum[:, 1:])
    ccount = np.zeros((n_rays, length + 1), dtype=np.int64)
    np.cumsum(in_ray & (samples != 0) if skip_zero else in_ray, axis=1, out=ccount[:, 1:])

    def window(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo = np.clip(lo, 0, length)
        hi = np.clip(hi, 0, length)
        return csum[:, hi] - csum[:, lo], ccount[:, hi] - ccount[:, lo]

    lead_sum, lead_n = window(k - guard - train, k - guard)
    lag_sum, lag_n = window(k + guard + 1, k + guard + 1 + train)
    min_cells = max(1, (train + 1) // 2)
    lead_ok = lead_n >= min_cells
    lag_ok = lag_n >= min_cells
    usable = lead_ok | lag_ok
    with np.errstate(invalid="ignore", divide="ignore"):
        if soca:
            lead_mean = lead_sum / lead_n
            lag_mean = lag_sum / lag_n
            noise = np.where(lead_ok & lag_ok, np.minimum(lead_mean, lag_mean), np.where(lead_ok, lead_mean, lag_mean))
        else:
            noise = (np.where(lead_ok, lead_sum, 0) + np.where(lag_ok, lag_sum, 0)) / (
                np.where(lead_ok, lead_n, 0) + np.where(lag_ok, lag_n, 0)
            )
        if noise_min is not None:
            noise = np.maximum(noise, noise_min)
        detect: np.ndarray = in_ray & usable & (samples >= floor) & (samples > scale * noise)
    return detect


def _shadow_steps(shadow_m: float, metres_per_step: float) -> int:
    """The ray steps (>= 1) within which a shadow must start: ``floor(shadow_m / metres_per_step)``."""
    return max(1, math.floor(shadow_m / metres_per_step + _EPS_PX))


def _lead_steps(lead_m: float, guard_m: float, metres_per_step: float) -> tuple[int, int]:
    """(T, G): the leading window's length ``floor(lead_m / step)`` (>= 1) and its guard
    ``floor(guard_m / step)`` (>= 0), in ray steps."""
    return _shadow_steps(lead_m, metres_per_step), max(0, math.floor(guard_m / metres_per_step + _EPS_PX))


def _sliding_sums(x: np.ndarray, width: int) -> np.ndarray:
    """``(rows - width + 1, cols)``: the sums of ``width`` consecutive rows of ``x`` (uint8), by
    doubling (sums of 1, 2, 4, ... rows, the set bits of ``width`` added at their offsets): uint16
    when ``255 width + 1`` fits it (exact, and so does a limit one above every sum), else int32."""
    power: np.ndarray = x.astype(np.uint16 if 255 * width < 65535 else np.int32)
    rows = x.shape[0] - width + 1
    result: np.ndarray | None = None
    size, offset, remaining = 1, 0, width
    while remaining:
        if remaining & 1:
            part = power[offset : offset + rows]
            result = part.copy() if result is None else np.add(result, part, out=result)
            offset += size
        remaining >>= 1
        if remaining:
            power = np.add(power[:-size], power[size:])
            size *= 2
    assert result is not None  # width >= 1
    return result


def _per_ring_t(per_ring: np.ndarray, length: int, step_offset: np.ndarray | None) -> np.ndarray:
    """A per-ring array as an array broadcasting to ring-major samples ``(length, n_rays)``:
    ``(length, 1)`` without offsets, else ``(length, n_rays)`` (sample k of ray i is ring
    ``k + step_offset[i]``)."""
    if step_offset is None:
        return per_ring[:length, None]
    spread: np.ndarray = per_ring[np.arange(length)[:, None] + step_offset[None, :].astype(np.intp)]
    return spread


@functools.lru_cache(maxsize=32)
def _lead_limits(factor: float, steps: int) -> np.ndarray:
    """``(256,)`` int64: ``limit[v]``, the least window total ``t`` of ``steps`` samples for which
    ``v > factor * (t / steps)`` (the reference's float64 expression) fails, so that the leading
    test passes exactly when ``total < limit[v]``; ``255 steps + 1`` when it never fails. Found by
    bisection, the expression being monotone in t."""
    values = np.arange(256, dtype=np.float64)
    lo = np.zeros(256, dtype=np.int64)
    hi = np.full(256, 255 * steps + 1, dtype=np.int64)
    while np.any(lo < hi):
        mid = (lo + hi) // 2
        passes = values > factor * (mid / float(steps))
        lo = np.where(passes & (lo < hi), mid + 1, lo)
        hi = np.where(~passes & (lo < hi), mid, hi)
    lo.setflags(write=False)
    return lo


@functools.lru_cache(maxsize=32)
def _ring_masks(n_valid_bytes: bytes, length: int, stretch: int, reach: int) -> tuple[np.ndarray, np.ndarray]:
    """(leaves, ends), ring-major: ``leaves`` ``(length - stretch + 1, n_rays)`` uint16, 65535 where
    the window of ``stretch`` samples from that row leaves the ray, else 0; ``ends`` ``(length,
    n_rays)`` bool, ``k + reach + stretch > n_valid`` (the ray's end within a strong sample's
    reach). Read-only, cached like the ray tables they follow."""
    n_valid = np.frombuffer(n_valid_bytes, dtype=np.int64)
    starts = np.arange(max(length - stretch + 1, 0))[:, None]
    leaves = ((starts + stretch > n_valid[None, :]).astype(np.uint16) * np.uint16(65535)).astype(np.uint16)
    ends = np.arange(length)[:, None] + (reach + stretch) > n_valid[None, :]
    for arr in (leaves, ends):
        arr.setflags(write=False)
    return leaves, ends


def _dark_limit(factor: float, level: np.ndarray, stretch: int) -> np.ndarray:
    """The uint16 window sum below which a window of ``stretch`` samples is dark against ``level``:
    for an integer sum, ``sum < t <=> sum < ceil(t)``; capped at 65535, which no window inside a ray reaches."""
    limit: np.ndarray = np.minimum(np.ceil(factor * level * stretch), 65535).astype(np.uint16)
    return limit


@functools.lru_cache(maxsize=32)
def _grey_limits(factor: float, stretch: int) -> np.ndarray:
    """:func:`_dark_limit` of every grey level 0..255 (a look-up table, read-only)."""
    table = _dark_limit(factor, np.arange(256, dtype=np.float64), stretch)
    table.setflags(write=False)
    return table


def _consistent(found: np.ndarray, range_m: np.ndarray, *, beams: int, min_agree: int, within_m: float) -> np.ndarray:
    """``found`` less the points that fewer than ``min_agree`` of the ``beams`` rays on each side
    confirm with a point within ``within_m`` metres of range (rays in scan-angle order)."""
    n = found.size
    agree = np.zeros(n, dtype=np.int64)
    for d in range(1, min(beams, n - 1) + 1):
        close = found[d:] & found[:-d] & (np.abs(range_m[d:] - range_m[:-d]) <= within_m)
        agree[d:] += close  # the neighbour d rays before
        agree[:-d] += close  # the neighbour d rays after
    kept: np.ndarray = found & (agree >= min_agree)
    return kept


# --------------------------------------------------------------------------------------------
# The compiled relative mode (frontier.c)
# --------------------------------------------------------------------------------------------

_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[Callable[..., int]] = CompiledPart(
    lambda: _load_native(),
    fallback="frontier: the relative mode runs its numpy path (slower)",
    logger=_log,
)
_I = ctypes.c_longlong
_D = ctypes.c_double
_P = ctypes.c_void_p
# ts_frontier_relative's arguments, in order (frontier.c)
_KERNEL_ARGS: list[Any] = [_P, _P, _P, _P, _I, _I, _I, _I, _I, _D, _I, _D, _D, _I, _I, _I, _I, _P]
_KERNEL_ARGS += [_I, _I, _I, _I, _D, _D, _I, _P, _I, _P, _P]


def native_error() -> str | None:
    """Why the compiled relative mode is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error


def prepare_native() -> str | None:
    """Build (or load from the cache) the compiled relative mode now; returns :func:`native_error`.
    Once per process; :class:`FrontierExtractor` calls it when it is made for the relative mode."""
    return _NATIVE.prepare()


def _native_kernel() -> Callable[..., int] | None:
    """``ts_frontier_relative`` of ``frontier.c`` (built at first use, cached per user by
    :mod:`core.native`), or None when it cannot be built: then the numpy path runs, a warning is
    logged once, and :func:`native_error` says why."""
    return _NATIVE.get()


def _load_native() -> Callable[..., int]:
    kernel: Callable[..., int] = load_c_function(
        package="core.perception",
        source="frontier.c",
        library="tiltscan_frontier",
        symbol="ts_frontier_relative",
        restype=ctypes.c_int,
        argtypes=_KERNEL_ARGS,
    )
    return kernel


class FrontierExtractor:
    """Frontier points of fan images (Algorithm 1, vectorised), with the options of ``config``.

    ``angles_deg`` overrides the config's scan angles (e.g. :func:`beam_angles_deg` for one scan
    per beam). With ``clip_to_aperture`` (default) scan angles outside the horizontal aperture are
    dropped when the aperture is known (``step``: the spec's bearing span; ``extract``: ``hfov_rad``):
    outside the fan there is no sonar data, only black or, in screenshots, annotations.
    ``cfar_floor`` overrides the config's grey-level floor of a CFAR or relative detection.
    ``last_ms`` is the wall time of the last ``step``/``extract`` [ms], including smoothing and (on
    a new image shape) the table build.
    ``native`` (default) runs the relative mode compiled (``frontier.c``, built at first use by
    :mod:`core.native`): the same points as its numpy path, which runs when no C compiler is there
    (:func:`native_error` says why, and a warning is logged once) or with ``native=False``.
    :attr:`native` says which runs.
    """

    def __init__(
        self,
        config: FrontierConfig | None = None,
        *,
        angles_deg: npt.ArrayLike | None = None,
        clip_to_aperture: bool = True,
        cfar_floor: int | None = None,
        native: bool = True,
    ) -> None:
        self._config = _checked_config(config)
        c = self._config
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        # The compiled relative mode (frontier.c), built or loaded now rather than at the first frame.
        self._kernel = _native_kernel() if native and c.method == "relative" else None
        self._kernel_args: dict[float, tuple[Any, ...]] = {}
        if angles_deg is None:
            angles = scan_angles_deg(
                angle_min_deg=c.angle_min_deg, angle_max_deg=c.angle_max_deg, angle_step_deg=c.angle_step_deg
            )
            angles.setflags(write=False)
        else:
            angles = _check_angles(angles_deg)
        self._angles = angles
        self._clip = bool(clip_to_aperture)
        floor = c.cfar_floor if cfar_floor is None else cfar_floor
        self._cfar = _check_cfar(c.cfar_guard_px, c.cfar_train_px, c.cfar_scale, floor)
        self._clipped: dict[float, np.ndarray] = {}
        self.last_ms = 0.0

    @property
    def native(self) -> bool:
        """True when the compiled relative mode runs (False: another mode, or the numpy path)."""
        return self._kernel is not None

    @property
    def config(self) -> FrontierConfig:
        """The (validated copy of the) configuration in use."""
        return self._config

    @property
    def angles_deg(self) -> np.ndarray:
        """The scan angles [deg] before any clipping to the aperture (read-only)."""
        return self._angles

    def angles_for(self, hfov_rad: float | None) -> np.ndarray:
        """The scan angles [deg] used for an image of horizontal aperture ``hfov_rad`` (None: all)."""
        if hfov_rad is None or not self._clip:
            return self._angles
        hfov_rad = _check_positive("hfov_rad", hfov_rad)
        angles = self._clipped.get(hfov_rad)
        if angles is None:
            half_deg = math.degrees(hfov_rad) / 2.0
            angles = self._angles[np.abs(self._angles - 90.0) <= half_deg + _EPS_DEG]
            angles.setflags(write=False)
            self._clipped[hfov_rad] = angles
        return angles

    def step(self, frame: SonarFrame, *, geometry: FanGeometry | None = None) -> FrontierPoints:
        """The frontier of one frame: its fan image, scaled by ``frame.spec.range_max_m / H``
        (or read through ``geometry`` when the frame's image is not in the standard convention)."""
        if not isinstance(frame, SonarFrame):
            raise ValueError(f"frame: expected SonarFrame, got {type(frame).__name__}")
        if geometry is not None:
            return self.extract(frame.image, geometry=geometry, t_s=frame.t_s, frame_id=frame.frame_id)
        b = frame.spec.bearings_rad
        assert b is not None  # SonarSpec.__post_init__ always sets it
        hfov_rad = 2.0 * max(abs(float(b[0])), abs(float(b[-1])))
        return self.extract(
            frame.image, range_max_m=frame.spec.range_max_m, hfov_rad=hfov_rad, t_s=frame.t_s, frame_id=frame.frame_id
        )

    def _detect(
        self,
        samples: np.ndarray,
        table: _RayTable,
        step_offset: np.ndarray | None = None,
        metres_per_step: float = 1.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(found, k): the first detection of each ray (the run's first sample), before the
        cross-beam stage. ``step_offset``: the steps each ray skipped before its first sample (a fan
        geometry's ``_RayTable.step_offset``; None: 0), so that a ring is one range for every ray.
        ``metres_per_step``: the ray step [m] (turns ``shadow_m`` into steps)."""
        c = self._config
        n_valid = table.n_valid
        if c.method == "threshold" and c.min_run_px == 1:
            return _first_threshold(samples, n_valid, c.threshold)  # the paper's Algorithm 1, as it was
        if c.method == "relative":  # extract() gathers ring-major samples for it directly
            return self._relative_rings(np.ascontiguousarray(samples.T), table, step_offset, metres_per_step)
        guard, train, scale, floor = self._cfar
        length = samples.shape[1]
        if c.method == "threshold":
            bright = samples >= c.threshold
        else:
            noise_min = None
            if c.cfar_background:
                level, _, has = _ring_background(
                    samples,
                    n_valid,
                    skip_zero=c.skip_zero_px,
                    rings=c.background_rings_px,
                    percentile=c.background_percentile,
                    with_iqr=False,
                    step_offset=step_offset,
                )
                noise_min = _per_sample(np.where(has, level, 0.0), length, step_offset)
            bright = _cfar_cells(
                samples,
                table.in_ray,
                guard=guard,
                train=train,
                scale=scale,
                floor=floor,
                soca=c.method == "soca_cfar",
                skip_zero=c.skip_zero_px,
                noise_min=noise_min,
            )
        return _first_run(bright, table.in_ray, c.min_run_px)

    def _relative_rings(
        self,
        samples: np.ndarray,
        table: _RayTable,
        step_offset: np.ndarray | None,
        metres_per_step: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(found, k) of the relative mode on ring-major samples ``(L, n_rays)`` (row k: every
        ray's sample k, ``table.flat_index_t``): the same points as the module docstring's tests,
        each stage one pass over the whole array (rows are rings, so every per-ring threshold is a
        row's, and the windows along a ray are sums of consecutive rows).

        Every per-ring threshold is an integer one: for an integer sample ``s``, ``s > t <=> s >
        floor(t)`` and ``s >= floor <=> s > floor - 1``; for a window sum ``w < t <=> w <
        ceil(t)``; the leading window's test is ``total < limit[s]`` (:func:`_lead_limits`)."""
        c = self._config
        n_valid = table.n_valid
        length, n_rays = samples.shape
        level, iqr, has = _ring_background(
            samples,
            n_valid,
            skip_zero=c.skip_zero_px,
            rings=c.background_rings_px,
            percentile=c.background_percentile,
            with_iqr=c.relative_k > 0.0,
            step_offset=step_offset,
            ring_major=True,
        )
        floor = self._cfar[3]
        above = np.maximum(np.floor(c.relative_factor * level + c.relative_k * iqr), floor - 1)
        bright_above = np.where(has, np.minimum(above, 255), 255).astype(np.uint8)
        kept = samples > _per_ring_t(bright_above, length, step_offset)
        kept &= table.in_ray_t
        if c.lead_factor > 0.0:
            kept &= self._lead_rings(samples, metres_per_step)
        if c.shadow_m > 0.0:
            within = _shadow_steps(c.shadow_m, metres_per_step)
            reach = _shadow_steps(c.strong_shadow_m, metres_per_step) if c.strong_shadow_m > 0.0 else within
            stretch = c.shadow_len_px
            width = min(within, reach)
            pad = 1 + max(within, reach) - width
            leaves, ends = _ring_masks(_bytes(n_valid), length, stretch, reach)
            # Window sums (65535 where the window leaves the ray: never dark), padded past the last
            # row so that every read below stays in the array; their lowest over ``width`` rows.
            sums = np.full((length + pad, n_rays), 65535, dtype=np.uint16)
            if length >= stretch:
                np.maximum(_sliding_sums(samples, stretch), leaves, out=sums[: length - stretch + 1])
            lowest = cv2.erode(
                sums, np.ones((width, 1), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=65535
            )

            def lowest_behind(span: int) -> np.ndarray:
                """Per sample k, the lowest window sum at k + 1 .. k + span (rows 1 + start ...)."""
                starts = sorted({min(j * width, span - width) for j in range(-(-span // width))})
                out = lowest[1 + starts[0] : 1 + starts[0] + length]
                for start in starts[1:]:
                    out = np.minimum(out, lowest[1 + start : 1 + start + length])
                return out

            dark = _dark_limit(c.shadow_factor, level, stretch)
            evidence = lowest_behind(within) < _per_ring_t(dark, length, step_offset)
            strong_above = np.minimum(np.floor(c.strong_factor * level), 255).astype(np.uint8)
            strong = samples > _per_ring_t(strong_above, length, step_offset)
            if c.strong_shadow_m > 0.0:
                # A strong sample too needs a shadow, dark against its own grey level, within reach,
                # or the ray's end within reach (nothing behind a far echo to look at).
                own_dark = lowest_behind(reach) < cv2.LUT(samples, _grey_limits(c.shadow_factor, stretch))
                strong &= ends | own_dark
            kept &= evidence | strong
        run = c.min_run_px
        if length < run:
            return np.zeros(n_rays, dtype=bool), np.zeros(n_rays, dtype=np.int64)
        starts_run = kept[: length - run + 1]
        for d in range(1, run):
            starts_run = starts_run & kept[d : length - run + 1 + d]
        by_ray = cv2.transpose(np.ascontiguousarray(starts_run).view(np.uint8)).view(bool)
        first = np.argmax(by_ray, axis=1)
        return by_ray[np.arange(n_rays), first], first.astype(np.int64)

    def _relative_native(
        self, flat: np.ndarray, table: _RayTable, step_offset: np.ndarray, metres_per_step: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(found, k) of the relative mode by the compiled kernel (``frontier.c``) from the searched
        image ``flat`` (raveled, C-contiguous uint8): the points of :meth:`_relative_rings`."""
        args = self._kernel_args.get(metres_per_step)
        if args is None:
            c = self._config
            steps, guard = _lead_steps(c.lead_m, c.lead_guard_m, metres_per_step)
            within = _shadow_steps(c.shadow_m, metres_per_step)
            reach = _shadow_steps(c.strong_shadow_m, metres_per_step) if c.strong_shadow_m > 0.0 else within
            lead_limit = np.ascontiguousarray(_lead_limits(c.lead_factor, steps), dtype=np.int64)
            grey_limit = np.ascontiguousarray(_grey_limits(c.shadow_factor, c.shadow_len_px), dtype=np.uint16)
            options: tuple[Any, ...] = (int(c.skip_zero_px), c.background_rings_px, c.background_percentile / 100.0)
            options += (int(c.relative_k > 0.0), c.relative_factor, c.relative_k, self._cfar[3])
            options += (int(c.lead_factor > 0.0), steps, guard, lead_limit.ctypes.data, int(c.shadow_m > 0.0))
            options += (within, reach, c.shadow_len_px, c.shadow_factor, c.strong_factor)
            options += (int(c.strong_shadow_m > 0.0), grey_limit.ctypes.data)
            args = (options, (lead_limit, grey_limit))  # the tables kept alive with their addresses
            if len(self._kernel_args) >= 32:  # fitted geometries may each have their own step
                self._kernel_args.clear()
            self._kernel_args[metres_per_step] = args
        n_rays, length = table.flat_index.shape
        found = np.empty(n_rays, dtype=np.uint8)
        first = np.empty(n_rays, dtype=np.int64)
        assert self._kernel is not None
        rc = self._kernel(
            flat.ctypes.data,
            table.flat_index_32.ctypes.data,
            table.n_valid.ctypes.data,
            step_offset.ctypes.data,
            n_rays,
            length,
            _background_stride(n_rays),
            *args[0],
            self._config.min_run_px,
            found.ctypes.data,
            first.ctypes.data,
        )
        if rc != 0:
            raise MemoryError("frontier: the compiled relative mode ran out of memory")
        return found.view(bool), first

    def _lead_rings(self, samples: np.ndarray, metres_per_step: float) -> np.ndarray:
        """Ring-major (L, n_rays) bool: the leading window's test of every sample (module docstring)."""
        c = self._config
        steps, guard = _lead_steps(c.lead_m, c.lead_guard_m, metres_per_step)
        length = samples.shape[0]
        passes = np.ones(samples.shape, dtype=bool)
        full = guard + steps  # from this row on the window is whole (nearer rows: no test)
        if length > full:
            sums = _sliding_sums(samples[: length - guard - 1], steps)  # row j: rows j .. j + steps - 1
            table = _lead_limits(c.lead_factor, steps).astype(sums.dtype if sums.dtype == np.uint16 else np.int32)
            np.less(sums[: length - full], cv2.LUT(samples[full:], table), out=passes[full:])
        return passes

    def extract(
        self,
        image: np.ndarray,
        *,
        range_max_m: float | None = None,
        hfov_rad: float | None = None,
        geometry: FanGeometry | None = None,
        t_s: float = 0.0,
        frame_id: int = 0,
    ) -> FrontierPoints:
        """The frontier of a fan image (H x W uint8, apex at (W/2, H-1), R_max = ``range_max_m``).

        ``hfov_rad`` is the fan's full horizontal aperture [rad], used to clip the scan angles
        (see the class docstring); None scans every configured angle.

        With ``geometry`` (instead of ``range_max_m`` / ``hfov_rad``) the image is read as that
        :class:`FanGeometry` says: each ray starts at the apex, walks from the near arc (or
        ``min_range_m`` if farther) to the far arc in steps of ``geometry.metres_per_step`` (one
        pixel of the finer axis), step ``r`` at pixel ``apex + (r kx cos theta, -r ky sin theta)``
        with ``(kx, ky) = geometry.step_factors``; samples before the ray enters the image are
        skipped. ``range_m`` is ``r * metres_per_step``, the scan angles are clipped to
        ``geometry.hfov_rad``. ``FanGeometry.standard`` gives the same points as no geometry.
        """
        start = time.perf_counter()
        _check_image(image)
        c = self._config
        h, w = image.shape
        if geometry is None:
            if range_max_m is None:
                raise ValueError("range_max_m: needed when no geometry is given")
            range_max_m = _check_positive("range_max_m", range_max_m)
            angles = self.angles_for(hfov_rad)
            r_first = first_step_px(c.min_range_m, height_px=h, range_max_m=range_max_m)
            metres_per_px = range_max_m / h
            table = _ray_table(h, w, angles.tobytes(), r_first)
        else:
            if not isinstance(geometry, FanGeometry):
                raise ValueError(f"geometry: expected FanGeometry or None, got {type(geometry).__name__}")
            if range_max_m is not None or hfov_rad is not None:
                raise ValueError("range_max_m, hfov_rad: give either them or geometry, not both")
            if geometry.shape != (h, w):
                raise ValueError(f"geometry: is for a {geometry.shape} (H, W) image, got shape {image.shape}")
            angles = self.angles_for(geometry.hfov_rad)
            metres_per_px = geometry.metres_per_step
            near_m = max(c.min_range_m, geometry.range_min_m)
            r_first = max(1, math.ceil(near_m / metres_per_px - _EPS_PX)) if near_m > 0.0 else 1
            r_last = max(r_first - 1, math.floor(geometry.range_max_m / metres_per_px + _EPS_PX))
            table = _ray_table(h, w, angles.tobytes(), r_first, r_last, geometry.apex_px, geometry.step_factors)
        searched = _smooth(np.ascontiguousarray(image), c.smoothing, c.smoothing_kernel_px)
        flat = searched.reshape(-1)
        if table.flat_index.shape[1] == 0:
            found = np.zeros(len(angles), dtype=bool)
            first = np.zeros(len(angles), dtype=np.int64)
            samples = np.zeros((len(angles), 1), dtype=np.uint8)
            flat_index = np.zeros((len(angles), 1), dtype=np.intp)
            steps = np.ones(1, dtype=np.int64)
        else:
            flat_index, steps = table.flat_index, table.steps_px
            offset = table.step_offset if geometry is not None else None
            compiled = self._kernel is not None and table.flat_index_32.size > 0
            if compiled:  # the compiled relative mode reads the image itself
                found, first = self._relative_native(flat, table, table.step_offset, metres_per_px)
                samples = None
            elif c.method == "relative":  # ring-major samples: every stage a pass over rows of rings
                samples = flat[table.flat_index_t].T
                found, first = self._relative_rings(samples.T, table, offset, metres_per_px)
            else:
                samples = flat[flat_index]
                found, first = self._detect(samples, table, offset, metres_per_px)
        if c.consistency_beams > 0:
            # Each ray's first-hit range (with a fan geometry: + the ray's table.step_offset steps).
            first_steps = steps[first] + table.step_offset if geometry is not None else steps[first]
            found = _consistent(
                found,
                first_steps * metres_per_px,
                beams=c.consistency_beams,
                min_agree=c.consistency_min,
                within_m=c.consistency_m,
            )
        rays = np.flatnonzero(found)
        k = first[rays]
        pixel = flat_index[rays, k]
        y_px, x_px = np.divmod(pixel, w)
        found_steps = steps[k] + table.step_offset[rays] if geometry is not None else steps[k]
        points = FrontierPoints(
            t_s=t_s,
            pixels_xy=np.column_stack([x_px, y_px]).astype(np.float64),
            range_m=found_steps * metres_per_px,
            bearing_rad=table.bearings_rad[rays],
            intensity=flat[pixel] if samples is None else samples[rays, k],
            frame_id=frame_id,
        )
        self.last_ms = (time.perf_counter() - start) * 1e3
        return points


def extract_frontier(
    image: np.ndarray,
    *,
    range_max_m: float | None = None,
    config: FrontierConfig | None = None,
    hfov_rad: float | None = None,
    geometry: FanGeometry | None = None,
    angles_deg: npt.ArrayLike | None = None,
    cfar_floor: int | None = None,
    t_s: float = 0.0,
    frame_id: int = 0,
) -> FrontierPoints:
    """One-shot :meth:`FrontierExtractor.extract` (the ray tables are cached across calls)."""
    extractor = FrontierExtractor(config, angles_deg=angles_deg, cfar_floor=cfar_floor)
    return extractor.extract(
        image, range_max_m=range_max_m, hfov_rad=hfov_rad, geometry=geometry, t_s=t_s, frame_id=frame_id
    )
