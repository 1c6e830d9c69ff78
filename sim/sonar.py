"""The simulated forward-looking sonar: a PyBullet raycaster plus a small acoustic model.

Each beam of the spec is sampled by ``config.elevation_rays`` rays across the vertical aperture;
the first hit of every ray (which gives acoustic shadows for free) becomes an echo whose
intensity is (all factors vectorised over the rays)

    I = reflectivity(body) * |cos(incidence)|^incidence_exponent * r^-spreading_exponent
        * 10^(-absorption_db_per_m * r / 10) * w_vertical(elevation)

with ``r`` the one-way range in metres. ``absorption_db_per_m`` is already the *two-way* figure
(config.py says so), so the loss over a range ``r`` is ``absorption_db_per_m * r`` dB, not twice
that. ``r`` is floored at one range bin in the spreading term so a hit at the apex stays finite.
The vertical beam pattern is a Gaussian in elevation, sigma = ``vertical_beam_sigma`` times the
half aperture, normalised so that the weights of one beam's rays sum to 1: a unit target facing
the sonar and filling the beam at 1 m gives an echo of ~1 (the unit of ``config.gain``).

Each ray stands for an elevation slab of width ``vfov / elevation_rays``; on a surface inclined to
the ray the slab's footprint spans a range interval ``dr = r * de * |n . t_e| / |n . d|`` (``d``
the ray, ``t_e`` its elevation tangent, ``n`` the surface normal: exact for a plane, to first
order). The echo is spread evenly over that interval, so a grazing floor is a continuous band, not
``elevation_rays`` thin arcs. Accumulation uses a difference array: ``np.bincount`` of +density at
the first bin and -density after the last, then a cumulative sum along range.

Then: pulse blur along range (Gaussian, sigma ``range_blur_bins``), beam-pattern blur across beams
(Gaussian, FWHM ``spec.beam_width_rad`` in median beam spacings), an optional surface-bounce ghost
at ``r_g = (r + sqrt(r^2 + 4 d^2)) / 2`` (``d`` the sonar depth) scaled by ``multipath_gain``,
multiplicative speckle (echo amplitude times a Rayleigh variate of unit mean square, i.e. echo
power times an Exp(1) variate), the display mapping (see :func:`display_grey`) and additive
Gaussian background noise in grey levels (its own fields: level and std 0 turn it off; it does
not depend on ``speckle``). The fan image is rendered with :class:`core.perception.fan.FanRenderer`.

The hard cases of real images, all off by default (RaycastConfig; with their defaults the
images are bit for bit those of the model above):

- near-field bright band (``near_band_echo`` > 0): an echo of that level is added to every beam
  from the near range ``spec.range_min_m`` (the cut-off of the image) over a flat top of
  ``near_band_width_m``, then falling as ``exp(-(r - r_top) / near_band_falloff_m)``; it is added
  after the blurs and before the speckle, so it is speckled like a real return (the transducer's
  ringing and near-field clutter that real exports show just beyond their near-range cut);
- time-varied gain (``tvg_db_per_decade`` != 0): the echo at range ``r`` (the bin centre, floored
  at one bin) is multiplied by ``(r / 1 m)^(tvg_db_per_decade / 10)``: real units' TVG laws (20 or
  40 log r plus absorption, set for an assumed medium) do not cancel the spreading of a real scene,
  so their images brighten or darken with range; 10 dB/decade exactly undoes the residual
  ``spreading_exponent`` 1;
- receiver gain (``unit_gain_pct`` != 50): the echo is scaled by ``(unit_gain_pct - 50) * 0.4``
  dB. This is a model: the Oculus takes a ``gainPercent`` 0..100 in its fire message, and
  Blueprint Subsea says its 32-bit "scientific" mode maps that percentage to 0..96 dB of gain
  with the analogue and digital TVG off (liboculus issue 13); how its 8-bit mode maps it, with its
  own TVG and gain assist, is not published, so the span here (40 dB, about the display's 45 dB)
  is ours;
- rough floor (``floor_texture_db`` > 0): the reflectivity of the bodies given as
  ``textured_body_ids`` (the Simulator gives the floor) is multiplied at each hit point by
  ``10^(floor_texture_db * z(x, y) / 10)``, ``z`` a unit-variance Gaussian random field over W's
  x, y with correlation length (Gaussian sigma) ``floor_texture_m``, bilinear on a periodic grid
  of 256 x 256 cells of half that length, drawn from the seed at the first ping that needs it
  after a reset (its own stream: the ping noise is unchanged) and fixed while the world is
  pinged: patchy floor clutter that stays where it is from ping to ping.

Labels (:meth:`SonarRaycaster.last_labels`, or :meth:`~SonarRaycaster.labels_of` an earlier
ping's :attr:`~SonarRaycaster.last_cast`): ``classes`` maps body ids to class ids (0..255; 0 =
background, which is also every body not listed). The polar label image (n_bins, n_beams) uint8
marks the range cells of each first hit (the same footprint as its echo, so shadowed bodies get
no label) whose noise-free echo in that cell, before the blurs and the speckle, with the TVG and
the gain, maps to at least :data:`LABEL_MIN_GREY` (the background noise's mean + 3.7 std at the
defaults): a body that is hit but too faint to show above the noise (a face seen at grazing
incidence) is not labelled. Where bodies of several classes share a cell, the larger class id
wins. :meth:`~SonarRaycaster.label_fan` draws it to the fan with nearest-neighbour interpolation
on the fan renderer's own maps, so the mask lines up with the image pixel for pixel.

Random numbers: one ``numpy.random.Generator`` made from ``seed`` draws, every ping, the seeds of
OpenCV's (thread-local) RNG, which fills the speckle and noise fields: ``cv2.randn`` takes ~0.4 ms
per 512 x 512 field here where ``Generator.standard_normal(dtype=float32)`` takes ~2 ms. With
``noise_bank`` = K > 0 (the default), K speckle and K background fields twice the image size in
each axis are drawn once after a reset, and each ping multiplies and adds a window of one of them
at a random offset: windows of a stationary field have the same marginal statistics and grain, and
a ping saves ~1.7 ms (three 512 x 512 draws and two blurs). The same seed and world therefore still
give bit-identical images.

Rays (:mod:`sim.raycast`), by ``config.backend``: "pybullet" casts with ``pybullet.rayTestBatch``
on the client (the reference; ~1.6 us per ray that hits a GEOM_BOX here and ~0.7 us per ray that
hits a GEOM_MESH, Bullet's convex cast vs an analytic triangle test: static worlds built from
triangle meshes ping about twice as fast); "embree" casts with open3d's ``RaycastingScene`` on the
world's triangles (``meshes``, a :class:`sim.raycast.MeshSet`: ``World.meshes``), the same hits
(body, distance to float32, normal) much faster. Either way a hit on ``ignore_body_ids`` blocks
the ray and gives no echo.

The compiled model (``native=True``, the default; ``sim/acoustic.c``, built at first use by
:mod:`core.native`) does the ray selection, the footprints, the difference array with its running
sum, clip and float32 cast, and the display mapping after ``cv2.log`` (scale, offset, clips,
background, rint, and the list of pixels near a rounding edge for the exact pass) in four C
functions; numpy keeps the elevation tangents' matmul (BLAS may fuse its products), the texture
grid's draw, the blurs, ghost, band, gains and speckle (float32 elementwise, or OpenCV), ``cv2.log``
and the exact pass. Every float64 step is numpy's in numpy's order (einsum's row sum, the power
fast paths, bincount's input order), so the images are the numpy path's bit for bit
(``tests/sim/test_sonar.py`` checks random hits and configs, whole pings and the golden digests);
that path stays the reference, and the fallback without a C compiler (a warning, once).
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
import time
from collections.abc import Collection, Mapping
from typing import Any, NamedTuple

import cv2
import numpy as np
import pybullet

from core.config import RAYCAST_BACKENDS, RaycastConfig
from core.geometry import quat_to_matrix
from core.native import CompiledPart, load_c_function
from core.perception.fan import FanRenderer
from core.types import QUATERNION_NORM_TOLERANCE, SonarSpec, as_array
from sim.raycast import MAX_RAYS_PER_BATCH, MeshSet, RayHits, cast_pybullet

__all__ = [
    "DISPLAY_FLOOR_DB",
    "DISPLAY_TOP_DB",
    "FLOOR_TEXTURE_CELLS",
    "LABEL_MIN_GREY",
    "MAX_RAYS_PER_BATCH",
    "UNIT_GAIN_DB_PER_PCT",
    "SonarRaycaster",
    "display_grey",
    "native_error",
    "prepare_native",
]

DISPLAY_TOP_DB = 5.0
"""Level ``10 log10(u)`` of the pre-compression value ``u = 255 * gain * echo`` that maps to grey 255."""

DISPLAY_FLOOR_DB = -40.0
"""Level ``10 log10(u)`` that maps to grey 0 (the display's dynamic range is TOP - FLOOR = 45 dB)."""

UNIT_GAIN_DB_PER_PCT = 0.4
"""dB of echo gain per percent of ``RaycastConfig.unit_gain_pct`` away from its neutral 50 % (a model)."""

FLOOR_TEXTURE_CELLS = 256
"""Cells per side of the rough floor's periodic texture grid (each ``floor_texture_m / 2``)."""

LABEL_MIN_GREY = 40.0
"""Noise-free grey level from which a labelled body's echo counts as showing in a range cell."""

_TEXTURE_STREAM = 0x7E47  # the rough floor's random stream, beside the ping RNG's seed
_EXACT_MARGIN = 1e-3  # grey levels: pixels this near a rounding boundary are mapped with log10 (SonarRaycaster._levels)
_MAX_FOOTPRINT_SLOPE = 20.0  # cap of |n.t_e| / |n.d| (tan of the incidence, ~3 deg from grazing)
_EDGE_F = float(np.float32(0.5 - _EXACT_MARGIN))  # the compiled levels' threshold (_levels' float32 one)
_SCALE10_F = float(np.float32(2550.0 / (DISPLAY_TOP_DB - DISPLAY_FLOOR_DB)))  # display_grey's float32 scale

# ------------------------------------------------------------------ the compiled acoustic model

_log = logging.getLogger(__name__)
_NATIVE: CompiledPart[_Kernels] = CompiledPart(
    lambda: _load_native(),
    fallback="sonar: the acoustic model runs its numpy path (slower)",
    logger=_log,
)
_ACC_BLOCK_BEAMS = 16  # acoustic.c's ACC_BLOCK: beams per block of its difference array
_I = ctypes.c_longlong
_D = ctypes.c_double
_F = ctypes.c_float
_P = ctypes.c_void_p


class _Addresses(NamedTuple):
    """The addresses of a raycaster's tables and buffers (``ndarray.ctypes.data`` costs microseconds)."""

    keep_lut: int
    refl_lut: int
    tex_lut: int
    weights: int
    ray_beam: int
    acc: int
    echo: int
    grey: int


class _Kernels(NamedTuple):
    """The functions of ``acoustic.c``, one per step of a ping's model."""

    select: Any
    footprints: Any
    accumulate: Any
    speckle: Any
    levels: Any


def native_error() -> str | None:
    """Why the compiled acoustic model is not in use (None while it is, or before it was first needed)."""
    return _NATIVE.error


def prepare_native() -> str | None:
    """Build (or load from the cache) the compiled acoustic model now; returns :func:`native_error`.
    Once per process; :class:`SonarRaycaster` calls it when it is made with ``native=True``."""
    return _NATIVE.prepare()


def _native_kernels() -> _Kernels | None:
    """The functions of ``sim/acoustic.c`` (built at first use, cached per user by
    :mod:`core.native`), or None when they cannot be built: then the numpy path runs, a warning is
    logged once, and :func:`native_error` says why."""
    return _NATIVE.get()


def _load_native() -> _Kernels:
    def load(symbol: str, restype: Any, argtypes: list[Any]) -> Any:
        return load_c_function(
            package="sim",
            source="acoustic.c",
            library="tiltscan_acoustic",
            symbol=symbol,
            restype=restype,
            argtypes=argtypes,
        )

    footprint_args: list[Any] = [_I, _P, _P, _P, _P, _P, _P, _P, _P, _I, _P, _P, _P, _P, _I, _D]
    footprint_args += [_D, _D, _D, _D, _D, _D, _D, _D, _I, _P, _P, _P, _P, _P]
    return _Kernels(
        select=load("ts_sonar_select", _I, [_I, _P, _P, _D, _D, _P, _I, _P]),
        footprints=load("ts_sonar_footprints", None, footprint_args),
        accumulate=load("ts_sonar_accumulate", _I, [_I, _P, _P, _P, _P, _I, _I, _P, _P]),
        speckle=load("ts_sonar_speckle", None, [_I, _I, _P, _P, _I, _P]),
        levels=load("ts_sonar_levels", _I, [_I, _I, _P, _F, _F, _P, _I, _F, _P, _F, _P]),
    )


def display_grey(echo: np.ndarray, *, gain: float, out: np.ndarray | None = None) -> np.ndarray:
    """Grey levels (float32, 0..255) of echo intensities ``echo`` (float32; unit: the echo of a
    unit target facing the sonar at 1 m).

    As config.py's ``gain`` says, the echo becomes ``u = 255 * gain * echo`` before compression;
    the compression is logarithmic (a dB display):
    ``grey = 255 * (10 log10(u) - FLOOR) / (TOP - FLOOR)``, clipped to 0..255, with
    ``TOP = DISPLAY_TOP_DB`` (5 dB: u = 3.2, an echo of 0.0124 = -19 dB re the unit target) and
    ``FLOOR = DISPLAY_FLOOR_DB`` (-40 dB: an echo of 3.9e-7), 5.7 grey levels per dB.

    Measured with the defaults (512 bins over 10 m, gain 1): a reflectivity-1 wall facing the
    sonar is >= 5 dB over the top per range bin out to 9.5 m, so it saturates even after speckle
    and its leading edge crosses the frontier threshold 180 (1-2 bins early at short range, where
    the strong echo blooms through the pulse blur); a floor of reflectivity 0.35 seen 10-30 deg
    from grazing has a median grey of ~90-130 and few pixels >= 180; echo-free water is 0 here
    and only the background noise (14 +- 7) remains.
    """
    echo = np.asarray(echo)
    if echo.dtype != np.float32:
        raise ValueError(f"echo: expected dtype float32, got {echo.dtype}")
    if not math.isfinite(gain) or gain < 0.0:
        raise ValueError(f"gain: must be finite and >= 0, got {gain}")
    span_db = DISPLAY_TOP_DB - DISPLAY_FLOOR_DB
    scale = 2550.0 / span_db  # grey levels per decade of echo
    offset = 255.0 * (10.0 * math.log10(max(255.0 * gain, 1e-30)) - DISPLAY_FLOOR_DB) / span_db
    out = np.maximum(echo, np.float32(1e-30), out=out)
    np.log10(out, out=out)
    out *= np.float32(scale)
    out += np.float32(offset)
    return np.clip(out, 0.0, 255.0, out=out)


class SonarRaycaster:
    """Simulated FLS pings of the bodies of one PyBullet physics client (DIRECT mode).

    ``reflectivity`` maps body unique id -> reflectivity (callers usually fill it from
    ``RaycastConfig.reflectivity / wall_reflectivity / floor_reflectivity``); other bodies get
    ``default_reflectivity``. Hits on ``ignore_body_ids`` (the ROV's own hull) are dropped, so a
    ray blocked by the hull returns nothing. The RNG is created from ``seed``: the same seed and
    world give bit-identical images. ``ray_threads`` is rayTestBatch's ``numThreads``: on one core
    1 and 0 (Bullet decides) measured the same; 0 is ~1.6x faster with two free cores, at the
    cost of competing with the rest of the pipeline. With ``config.backend = "embree"`` the rays
    are cast against ``meshes`` (the world's triangles in W by body id of this client, required
    then) with ``ray_threads`` Embree threads (0: all cores).

    ``textured_body_ids`` are the bodies the rough-floor texture modulates (``floor_texture_db``);
    ``classes`` maps body ids to label class ids for :meth:`last_labels` (see the module docstring).

    ``native`` (default) runs the acoustic model compiled (``sim/acoustic.c``, built at first use
    by :mod:`core.native`) and draws the fan with the compiled render (:class:`FanRenderer`'s):
    the same images bit for bit as the numpy and ``cv2.remap`` paths, which run when no C
    compiler is there (:func:`native_error` says why, and a warning is logged once) or with
    ``native=False`` (the reference). :attr:`native` says which model runs.

    Counters: ``pings``, ``rays_per_ping``, ``last_hits``, ``last_ping_ms`` (wall time of the last
    :meth:`ping`) and ``last_timing_ms`` (its raycast / model / render split).
    """

    def __init__(
        self,
        client_id: int,
        *,
        spec: SonarSpec,
        config: RaycastConfig,
        reflectivity: Mapping[int, float],
        default_reflectivity: float,
        fan_height_px: int,
        seed: int,
        ignore_body_ids: Collection[int] = (),
        ray_threads: int = 1,
        meshes: MeshSet | None = None,
        textured_body_ids: Collection[int] = (),
        classes: Mapping[int, int] | None = None,
        native: bool = True,
    ) -> None:
        _check_int("client_id", client_id, 0)
        if not isinstance(native, bool):
            raise ValueError(f"native: expected a bool, got {native!r}")
        if not pybullet.isConnected(physicsClientId=int(client_id)):
            raise ValueError(f"client_id: PyBullet client {client_id} is not connected")
        if not isinstance(spec, SonarSpec):
            raise ValueError(f"spec: expected SonarSpec, got {type(spec).__name__}")
        if not isinstance(config, RaycastConfig):
            raise ValueError(f"config: expected RaycastConfig, got {type(config).__name__}")
        default_reflectivity = float(default_reflectivity)
        if not math.isfinite(default_reflectivity) or default_reflectivity < 0.0:
            raise ValueError(f"default_reflectivity: must be finite and >= 0, got {default_reflectivity}")
        _check_int("fan_height_px", fan_height_px, 2)
        _check_int("ray_threads", ray_threads, 0)
        if meshes is not None and not isinstance(meshes, MeshSet):
            raise ValueError(f"meshes: expected sim.raycast.MeshSet, got {type(meshes).__name__}")
        self._meshes = meshes
        # The compiled acoustic model (acoustic.c), built or loaded now rather than at the first ping.
        self._kernels = _native_kernels() if native else None
        self._client = int(client_id)
        self._ray_threads = int(ray_threads)
        self._spec = spec
        self._renderer = FanRenderer(spec, height_px=fan_height_px, native=native)
        self._set_reflectivity(reflectivity, default_reflectivity, ignore_body_ids)
        self._set_bodies(textured_body_ids, classes)
        self._last_cast: tuple | None = None
        self.set_config(config)
        self.reset(seed)

    # ------------------------------------------------------------------ set-up

    def _set_reflectivity(self, reflectivity, default: float, ignore) -> None:
        if not isinstance(reflectivity, Mapping):
            raise ValueError(
                f"reflectivity: expected a mapping body id -> reflectivity, got {type(reflectivity).__name__}"
            )
        ids = [int(k) for k in reflectivity] + [int(k) for k in ignore]
        if any(i < 0 for i in ids):
            raise ValueError("reflectivity: body ids must be >= 0 (ignore_body_ids too)")
        size = (max(ids) if ids else -1) + 2  # the last entry stands for every body not listed
        lut = np.full(size, default, dtype=np.float64)
        for body, value in reflectivity.items():
            value = float(value)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"reflectivity[{body}]: must be finite and >= 0, got {value}")
            lut[int(body)] = value
        keep = np.ones(size, dtype=bool)
        keep[[int(i) for i in ignore]] = False
        self._refl_lut = lut
        self._keep_lut = keep

    def _set_bodies(self, textured, classes) -> None:
        """Look-up tables (the size of the reflectivity table) of the textured bodies and the classes."""
        size = self._refl_lut.size
        tex = [_body_id("textured_body_ids", b) for b in textured]
        if classes is None:
            classes = {}
        if not isinstance(classes, Mapping):
            raise ValueError(f"classes: expected a mapping body id -> class id, got {type(classes).__name__}")
        cls = {_body_id("classes", b): c for b, c in classes.items()}
        for body, c in cls.items():
            if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c <= 255:
                raise ValueError(f"classes[{body}]: expected a class id 0..255, got {c!r}")
        size = max([size - 1, *[b + 1 for b in tex], *[b + 1 for b in cls]]) + 1
        if size > self._refl_lut.size:  # grow the tables: the last entry stands for every other body
            extra = size - self._refl_lut.size
            self._refl_lut = np.concatenate([self._refl_lut, np.full(extra, self._refl_lut[-1])])
            self._keep_lut = np.concatenate([self._keep_lut, np.ones(extra, dtype=bool)])
        self._tex_lut = np.zeros(size, dtype=bool)
        self._tex_lut[tex] = True
        self._class_lut = np.zeros(size, dtype=np.uint8)
        for body, c in cls.items():
            self._class_lut[body] = int(c)
        self._addresses: _Addresses | None = None  # of the tables, for the compiled model

    def set_config(self, config: RaycastConfig) -> None:
        """Adopt a new acoustic model (a copy of ``config``); rebuilds rays and kernels."""
        if not isinstance(config, RaycastConfig):
            raise ValueError(f"config: expected RaycastConfig, got {type(config).__name__}")
        cfg = dataclasses.replace(config)
        if cfg.backend not in RAYCAST_BACKENDS:
            raise ValueError(f"config.backend: must be one of {', '.join(RAYCAST_BACKENDS)}, got {cfg.backend!r}")
        if cfg.backend == "embree" and self._meshes is None:
            raise ValueError(
                "config.backend: 'embree' casts against the world's triangles: give meshes= (World.meshes)"
            )
        spec = self._spec
        n_elev = int(cfg.elevation_rays)
        if n_elev < 1:
            raise ValueError(f"config.elevation_rays: must be >= 1, got {cfg.elevation_rays}")
        half = 0.5 * spec.vfov_rad
        d_elev = spec.vfov_rad / n_elev
        elev = -half + (np.arange(n_elev) + 0.5) * d_elev  # slab centres, positive = up
        b, e = np.meshgrid(spec.bearings_rad, elev, indexing="ij")  # beam-major: ray = beam * n_elev + k
        ce, se, cb, sb = np.cos(e), np.sin(e), np.cos(b), np.sin(b)
        self._dirs_s = np.stack([ce * cb, ce * sb, se], axis=-1).reshape(-1, 3)
        self._tangent_s = np.stack([-se * cb, -se * sb, ce], axis=-1).reshape(-1, 3)
        w = np.exp(-0.5 * (elev / (cfg.vertical_beam_sigma * half)) ** 2)
        self._weights = np.tile(w / w.sum(), spec.n_beams)
        self._ray_beam = np.repeat(np.arange(spec.n_beams), n_elev)
        self._d_elev = d_elev
        n_rays = self._dirs_s.shape[0]
        self._from = np.empty((n_rays, 3))
        self._to = np.empty((n_rays, 3))

        # Pulse (range) and beam-pattern (azimuth) blur kernels; [1] = no blur on that axis.
        self._k_range = _gaussian_kernel(cfg.range_blur_bins)
        spacing = float(np.median(np.diff(spec.bearings_rad)))
        sigma_beams = (
            (spec.beam_width_rad / spacing) / (2.0 * math.sqrt(2.0 * math.log(2.0))) if cfg.azimuth_blur else 0.0
        )
        self._k_beam = _gaussian_kernel(sigma_beams)
        self._blur = self._k_range.size > 1 or self._k_beam.size > 1
        self._bin_centres_m = spec.range_min_m + (np.arange(spec.n_bins) + 0.5) * spec.range_resolution_m
        self._beam_cols = np.broadcast_to(np.arange(spec.n_beams, dtype=np.float32), (spec.n_bins, spec.n_beams)).copy()
        shape = (spec.n_bins, spec.n_beams)
        self._speckle_buf = np.empty((2, *shape), dtype=np.float32)
        self._speckle_norm = 1.0 / (
            2.0
            * float(np.sum(self._k_beam.astype(np.float64) ** 2))
            * float(np.sum(self._k_range.astype(np.float64) ** 2))
        )
        self._noise_buf = np.empty(shape, dtype=np.float32)
        self._grey_buf = np.empty(shape, dtype=np.float32)
        self._echo_buf = np.empty(shape, dtype=np.float32)
        self._round_buf = np.empty(shape, dtype=np.float32)
        self._acc_buf = np.empty((spec.n_bins + 1) * _ACC_BLOCK_BEAMS)  # the compiled model's work space
        span_db = DISPLAY_TOP_DB - DISPLAY_FLOOR_DB
        self._ln_scale = np.float32(2550.0 / span_db / math.log(10.0))  # grey levels per neper of echo
        self._ln_offset = np.float32(
            255.0 * (10.0 * math.log10(max(255.0 * cfg.gain, 1e-30)) - DISPLAY_FLOOR_DB) / span_db
        )
        self._ln_scale_f, self._ln_offset_f = float(self._ln_scale), float(self._ln_offset)  # exact: float32 values
        # The hard cases (module docstring): the near band (n_bins,) and the per-bin gain (n_bins,)
        # of the TVG and the unit's gain, or None when off (the default: then no extra pass at all).
        r_bins = np.maximum(self._bin_centres_m, spec.range_resolution_m)
        self._band: np.ndarray | None = None
        if cfg.near_band_echo > 0.0:
            beyond = np.maximum(self._bin_centres_m - spec.range_min_m - cfg.near_band_width_m, 0.0)
            band = cfg.near_band_echo * np.exp(-beyond / cfg.near_band_falloff_m)
            self._band = band.astype(np.float32)[:, None]
        row_db = np.zeros(spec.n_bins)
        if cfg.tvg_db_per_decade != 0.0:
            row_db += cfg.tvg_db_per_decade * np.log10(r_bins)
        if cfg.unit_gain_pct != 50.0:
            row_db += UNIT_GAIN_DB_PER_PCT * (cfg.unit_gain_pct - 50.0)
        self._row_gain: np.ndarray | None = None
        if cfg.tvg_db_per_decade != 0.0 or cfg.unit_gain_pct != 50.0:
            self._row_gain = (10.0 ** (0.1 * row_db)).astype(np.float32)[:, None]
        self._config = cfg
        self._addresses = None
        self._floored: np.ndarray | None = None  # the echo whose floor _echo left in the grey buffer
        self._bank = None  # (speckle, background) field banks, drawn at the next ping
        self._texture = None  # the rough floor's field, drawn at the next ping that needs it

    def reset(self, seed: int) -> None:
        """Restart the noise from ``seed`` and zero the counters."""
        _check_int("seed", seed, 0)
        self._rng = np.random.default_rng(int(seed))
        self._seed = int(seed)
        self._bank = None
        self._texture = None
        self._last_cast = None
        self.pings = 0
        self.last_ping_ms = 0.0
        self.last_hits = 0
        self.last_timing_ms = {"raycast": 0.0, "model": 0.0, "render": 0.0}

    # ------------------------------------------------------------------ properties

    @property
    def spec(self) -> SonarSpec:
        """The sonar geometry of every ping."""
        return self._spec

    @property
    def config(self) -> RaycastConfig:
        """A copy of the acoustic model in use (change it with :meth:`set_config`)."""
        return dataclasses.replace(self._config)

    @property
    def native(self) -> bool:
        """True when the compiled acoustic model runs (False: its numpy path)."""
        return self._kernels is not None

    @property
    def renderer(self) -> FanRenderer:
        """The fan renderer (its geometry helpers map fan pixels to range and bearing)."""
        return self._renderer

    @property
    def ray_directions_s(self) -> np.ndarray:
        """(rays_per_ping, 3) unit directions of the rays in the sonar frame S (a copy), in
        :meth:`cast_rays` order."""
        return self._dirs_s.copy()

    @property
    def rays_per_ping(self) -> int:
        """n_beams * elevation_rays."""
        return int(self._dirs_s.shape[0])

    # ------------------------------------------------------------------ the ping

    def ping(self, position_m, quaternion_wxyz) -> tuple[np.ndarray, np.ndarray]:
        """One ping from the sonar pose in W (frame S rotated into W by ``quaternion_wxyz``).

        ``position_m`` (3,) in metres (depth = -z); ``quaternion_wxyz`` (4,), unit norm. Returns
        ``(polar, fan)``: polar (n_bins, n_beams) uint8, bin 0 nearest, columns in
        ``spec.bearings_rad`` order; fan (H, W) uint8 as :class:`FanRenderer` draws it.
        """
        t0 = time.perf_counter()
        pos, rot = self._pose(position_m, quaternion_wxyz)
        cfg = self._config
        dirs, (body, frac, normal) = self._cast(pos, rot)
        self._last_cast = (pos, rot, dirs, body, frac, normal)
        t1 = time.perf_counter()

        echo = self._echo(pos, rot, dirs, body, frac, normal)
        background = self._background() if cfg.background_std > 0.0 or cfg.background_level > 0.0 else None
        polar = self._levels(echo, background)
        t2 = time.perf_counter()
        fan = self._renderer.render(polar)
        t3 = time.perf_counter()

        self.pings += 1
        self.last_ping_ms = 1e3 * (t3 - t0)
        self.last_timing_ms = {"raycast": 1e3 * (t1 - t0), "model": 1e3 * (t2 - t1), "render": 1e3 * (t3 - t2)}
        return polar, fan

    def cast_rays(self, position_m, quaternion_wxyz) -> RayHits:
        """The first hit of each ray of a ping from this pose (as :meth:`ping` takes it), by the
        configured backend: ray ``beam * elevation_rays + k`` is beam ``beam``'s ``k``-th elevation
        slab from the bottom; the fraction is of ``spec.range_max_m``. Hits on ``ignore_body_ids``
        are kept here (:meth:`ping` drops them)."""
        pos, rot = self._pose(position_m, quaternion_wxyz)
        return self._cast(pos, rot)[1]

    def _pose(self, position_m, quaternion_wxyz) -> tuple[np.ndarray, np.ndarray]:
        pos = as_array("position_m", position_m, (3,))
        q = as_array("quaternion_wxyz", quaternion_wxyz, (4,))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise ValueError(f"quaternion_wxyz: must have unit norm, got norm {norm:.9f}")
        return pos, quat_to_matrix(q / norm)

    def _cast(self, pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, RayHits]:
        """The rays' directions in W and their hits."""
        r_max = self._spec.range_max_m
        dirs = self._dirs_s @ rot.T
        if self._config.backend == "embree":
            assert self._meshes is not None  # set_config checked it
            return dirs, self._meshes.scene().cast(pos, dirs, r_max, threads=self._ray_threads)
        np.multiply(dirs, r_max, out=self._to)
        self._to += pos
        self._from[:] = pos
        return dirs, cast_pybullet(self._client, self._from, self._to, threads=self._ray_threads)

    def _levels(self, echo: np.ndarray, background: np.ndarray | None) -> np.ndarray:
        """The polar image (uint8) of echo intensities ``echo`` plus ``background`` (grey levels):
        ``rint(clip(display_grey(echo) + background, 0, 255))``, bit for bit.

        numpy's float32 ``log10`` is scalar libm (~10 ns a value, 5x that on the 1e-30 floor of
        echo-free water); OpenCV's SIMD ``cv2.log`` is ~50x faster and within ~6e-5 grey levels
        of it after the scaling (float32 rounding of the scale and offset dominates). The image
        is mapped with ``cv2.log``, and the few pixels whose grey level lands within
        ``_EXACT_MARGIN`` of a rounding boundary (about 0.2 %) are mapped again by
        :func:`display_grey` itself: the mapping is monotone, so every other pixel rounds the
        same either way. The compiled model maps the image after ``cv2.log`` in one pass
        (``ts_sonar_levels``), the exact pass included (numpy's float32 log10 is libm's log10f)."""
        if self._kernels is not None:
            return self._levels_native(echo, background)
        grey, rounded = self._grey_buf, self._round_buf
        np.maximum(echo, np.float32(1e-30), out=grey)
        cv2.log(grey, grey)
        grey *= self._ln_scale
        grey += self._ln_offset
        np.clip(grey, 0.0, 255.0, out=grey)
        if background is not None:
            grey += background
            np.clip(grey, 0.0, 255.0, out=grey)
        np.rint(grey, out=rounded)
        cv2.absdiff(grey, rounded, grey)
        near = np.flatnonzero(grey > np.float32(0.5 - _EXACT_MARGIN))
        if near.size:
            exact = display_grey(echo.reshape(-1)[near], gain=self._config.gain)
            if background is not None:
                exact += background.reshape(-1)[near]
            np.clip(exact, 0.0, 255.0, out=exact)
            rounded.reshape(-1)[near] = np.rint(exact, out=exact)
        return rounded.astype(np.uint8)

    def _levels_native(self, echo: np.ndarray, background: np.ndarray | None) -> np.ndarray:
        """:meth:`_levels` by ``ts_sonar_levels`` after numpy's floor and ``cv2.log``."""
        assert self._kernels is not None
        n_bins, n_beams = self._spec.n_bins, self._spec.n_beams
        grey = self._grey_buf
        at = self._native_addresses()
        if self._floored is not echo:  # else _echo left max(echo, 1e-30) in grey
            np.maximum(echo, np.float32(1e-30), out=grey)
        self._floored = None
        cv2.log(grey, grey)
        out = np.empty((n_bins, n_beams), dtype=np.uint8)
        bg_ptr, bg_stride = None, 0
        if background is not None:
            if background.dtype != np.float32 or background.strides[1] != 4 or background.shape != out.shape:
                background = np.ascontiguousarray(background, dtype=np.float32).reshape(out.shape)
            bg_ptr, bg_stride = background.ctypes.data, background.strides[0] // 4
        echo = np.ascontiguousarray(echo, dtype=np.float32)
        self._kernels.levels(
            n_bins,
            n_beams,
            at.grey,
            self._ln_scale_f,
            self._ln_offset_f,
            bg_ptr,
            bg_stride,
            _EDGE_F,
            echo.ctypes.data,
            _SCALE10_F,
            out.ctypes.data,
        )
        return out

    def _footprints(self, pos, rot, dirs, body, frac, normal):
        """The kept first hits of a cast: ``(sel, body_idx, density, first, stop, beam)``, the
        selected rays, their table index (body id, or the last entry for bodies not listed), the
        echo density per bin of each, and the bin interval ``[first, stop)`` it is spread over in
        beam ``beam``; None when no ray hits."""
        if self._kernels is not None:
            return self._footprints_native(pos, rot, dirs, body, frac, normal)
        spec, cfg = self._spec, self._config
        n_bins = spec.n_bins
        res = spec.range_resolution_m
        r_all = frac * spec.range_max_m
        lut_last = self._keep_lut.size - 1
        hit = body >= 0
        idx = np.minimum(body, lut_last)
        hit &= self._keep_lut[idx] & (frac < 1.0) & (r_all >= spec.range_min_m)
        sel = np.flatnonzero(hit)
        if not sel.size:
            return sel, None
        # np.take gathers rows ~4x faster than fancy indexing (the same values).
        r = np.take(r_all, sel)
        n = np.take(normal, sel, axis=0)
        d = np.take(dirs, sel, axis=0)
        cos_d = np.abs(np.einsum("ij,ij->i", n, d))
        cos_t = np.abs(np.einsum("ij,ij->i", n, np.take(self._tangent_s, sel, axis=0) @ rot.T))
        body_idx = np.take(idx, sel)
        intensity = np.take(self._refl_lut, body_idx) * np.take(self._weights, sel)
        if cfg.floor_texture_db > 0.0:
            textured = np.flatnonzero(np.take(self._tex_lut, body_idx))
            if textured.size:
                points = pos[None, :2] + d[textured, :2] * r[textured, None]
                intensity[textured] *= self._texture_gain(points)
        if cfg.incidence_exponent != 0.0:
            intensity *= cos_d**cfg.incidence_exponent
        if cfg.spreading_exponent != 0.0:
            intensity *= np.maximum(r, res) ** -cfg.spreading_exponent
        if cfg.absorption_db_per_m != 0.0:
            intensity *= 10.0 ** (-0.1 * cfg.absorption_db_per_m * r)
        slope = np.minimum(cos_t / np.maximum(cos_d, 1e-9), _MAX_FOOTPRINT_SLOPE)
        half_dr = 0.5 * r * self._d_elev * slope
        first = np.floor((r - half_dr - spec.range_min_m) / res).astype(np.int64)
        stop = np.floor((r + half_dr - spec.range_min_m) / res).astype(np.int64) + 1
        density = intensity / (stop - first)
        beam = np.take(self._ray_beam, sel)
        np.clip(first, 0, n_bins, out=first)
        np.clip(stop, 0, n_bins, out=stop)
        return sel, (body_idx, density, first, stop, beam)

    def _native_addresses(self) -> _Addresses:
        """The addresses of the tables and buffers the compiled model reads (taken again after
        :meth:`set_config` and :meth:`set_classes`, which replace them)."""
        if self._addresses is None:
            self._addresses = _Addresses(
                keep_lut=self._keep_lut.ctypes.data,
                refl_lut=self._refl_lut.ctypes.data,
                tex_lut=self._tex_lut.ctypes.data,
                weights=self._weights.ctypes.data,
                ray_beam=self._ray_beam.ctypes.data,
                acc=self._acc_buf.ctypes.data,
                echo=self._echo_buf.ctypes.data,
                grey=self._grey_buf.ctypes.data,
            )
        return self._addresses

    def _footprints_native(self, pos, rot, dirs, body, frac, normal):
        """:meth:`_footprints` by ``ts_sonar_select`` and ``ts_sonar_footprints``; the selected
        rays' elevation tangents in W are numpy's (the same matmul as the numpy path: BLAS may
        fuse its products)."""
        assert self._kernels is not None
        spec, cfg = self._spec, self._config
        body = np.ascontiguousarray(body, dtype=np.int64)
        frac = np.ascontiguousarray(frac, dtype=np.float64)
        normal = np.ascontiguousarray(normal, dtype=np.float64)
        dirs = np.ascontiguousarray(dirs, dtype=np.float64)
        pos = np.ascontiguousarray(pos, dtype=np.float64)
        n_rays = body.shape[0]
        if frac.shape != (n_rays,) or normal.shape != (n_rays, 3) or dirs.shape != (n_rays, 3):
            raise ValueError("cast: body, fraction, normal and directions must describe the same rays")
        if n_rays != self._weights.shape[0]:
            raise ValueError(f"cast: expected {self._weights.shape[0]} rays (this config's), got {n_rays}")
        at = self._native_addresses()
        sel = np.empty(n_rays, dtype=np.int64)
        lut_last = self._keep_lut.size - 1
        body_at, frac_at = body.ctypes.data, frac.ctypes.data
        k = self._kernels.select(
            n_rays, body_at, frac_at, spec.range_max_m, spec.range_min_m, at.keep_lut, lut_last, sel.ctypes.data
        )
        sel = sel[:k]
        if not k:
            return sel, None
        tangent = np.take(self._tangent_s, sel, axis=0) @ rot.T
        texture = self._texture_field() if cfg.floor_texture_db > 0.0 else None
        ints = np.empty((4, k), dtype=np.int64)  # body_idx, first, stop, beam: one buffer, rows of k
        density = np.empty(k)
        ints_at = ints.ctypes.data
        self._kernels.footprints(
            k,
            sel.ctypes.data,
            body_at,
            frac_at,
            normal.ctypes.data,
            dirs.ctypes.data,
            tangent.ctypes.data,
            pos.ctypes.data,
            at.refl_lut,
            lut_last,
            at.weights,
            at.ray_beam,
            at.tex_lut,
            None if texture is None else texture.ctypes.data,
            FLOOR_TEXTURE_CELLS,
            0.5 * cfg.floor_texture_m,
            cfg.incidence_exponent,
            cfg.spreading_exponent,
            cfg.absorption_db_per_m,
            spec.range_max_m,
            spec.range_min_m,
            spec.range_resolution_m,
            self._d_elev,
            _MAX_FOOTPRINT_SLOPE,
            spec.n_bins,
            ints_at,
            density.ctypes.data,
            ints_at + 8 * k,
            ints_at + 16 * k,
            ints_at + 24 * k,
        )
        body_idx, first, stop, beam = ints
        return sel, (body_idx, density, first, stop, beam)

    def _echo(self, pos, rot, dirs, body, frac, normal) -> np.ndarray:
        """Echo intensity (n_bins, n_beams) float32 before the display mapping and noise."""
        spec, cfg = self._spec, self._config
        n_bins, n_beams = spec.n_bins, spec.n_beams
        sel, rays = self._footprints(pos, rot, dirs, body, frac, normal)
        self.last_hits = int(sel.size)

        cells = (n_bins + 1) * n_beams
        if rays is not None and self._kernels is not None:
            _body_idx, density, first, stop, beam = rays
            echo = self._echo_buf
            at = self._native_addresses()
            assert first.base is not None and first.base is stop.base is beam.base
            first_at = first.ctypes.data  # first, stop, beam: rows of one buffer (_footprints_native)
            k = density.size
            rc = self._kernels.accumulate(
                k, density.ctypes.data, first_at, first_at + 8 * k, first_at + 16 * k, n_bins, n_beams, at.acc, at.echo
            )
            if rc != 0:
                raise RuntimeError("sonar: the compiled accumulation refused the footprints (beams out of order)")
        elif rays is not None:
            _body_idx, density, first, stop, beam = rays
            flat = np.concatenate([first * n_beams + beam, stop * n_beams + beam])
            acc = np.bincount(flat, weights=np.concatenate([density, -density]), minlength=cells)
            acc = acc.reshape(n_bins + 1, n_beams)
            # Running sum along range, row by row: np.cumsum(axis=0) is strided and ~8x slower.
            # Rows before the first echo are zeros and stay so; after the last stop nothing is
            # added, so those rows are copies of it (x + 0.0 is x): the same sums, fewer passes.
            lo = int(first.min())
            hi = min(int(stop.max()), n_bins - 1)
            for i in range(lo + 1, hi + 1):
                acc[i] += acc[i - 1]
            if hi + 1 < n_bins:
                acc[hi + 1 : n_bins] = acc[hi]
            # Cancellation leaves tiny negatives: clipped in float64 and cast in one pass (the
            # cast-then-clip order gave -0.0 where this gives 0.0, the same image after).
            echo = np.maximum(acc[:n_bins], 0.0, out=self._echo_buf, casting="same_kind")
        else:
            echo = np.zeros((n_bins, n_beams), dtype=np.float32)

        if self._blur and sel.size:
            echo = cv2.sepFilter2D(echo, cv2.CV_32F, self._k_beam, self._k_range, borderType=cv2.BORDER_REFLECT_101)
        depth_m = -float(pos[2])
        if cfg.multipath_gain > 0.0 and depth_m > 0.0 and sel.size:
            echo += self._ghost(echo, depth_m, cfg.multipath_gain)
        if self._band is not None:
            echo += self._band
        if self._row_gain is not None:
            echo *= self._row_gain
        if cfg.speckle and (sel.size or self._band is not None):
            speckle = self._speckle_field()
            if self._kernels is not None and echo.flags.c_contiguous and speckle.strides[1] == 4:
                # echo *= speckle, and _levels' floor of it into the grey buffer, in one pass
                at = self._native_addresses()
                self._kernels.speckle(
                    n_bins, n_beams, echo.ctypes.data, speckle.ctypes.data, speckle.strides[0] // 4, at.grey
                )
                self._floored = echo
            else:
                echo *= speckle
        return echo

    def _texture_gain(self, points_xy: np.ndarray) -> np.ndarray:
        """The rough floor's reflectivity factor at points (k, 2) of W's x, y [m] (bilinear on
        the periodic texture grid, drawn from the seed's own stream at the first use)."""
        cfg = self._config
        n = FLOOR_TEXTURE_CELLS
        tex = self._texture_field()
        u = points_xy / (0.5 * cfg.floor_texture_m)
        i0 = np.floor(u).astype(np.int64)
        f = u - i0
        i0 %= n
        i1 = (i0 + 1) % n
        fx, fy = f[:, 0], f[:, 1]
        return (
            tex[i0[:, 0], i0[:, 1]] * (1 - fx) * (1 - fy)
            + tex[i1[:, 0], i0[:, 1]] * fx * (1 - fy)
            + tex[i0[:, 0], i1[:, 1]] * (1 - fx) * fy
            + tex[i1[:, 0], i1[:, 1]] * fx * fy
        )

    def _texture_field(self) -> np.ndarray:
        """The rough floor's reflectivity factors on the periodic grid (FLOOR_TEXTURE_CELLS per side,
        float64, C order), drawn from the seed's own stream at the first use after a reset."""
        if self._texture is None:
            n = FLOOR_TEXTURE_CELLS
            rng = np.random.default_rng([self._seed, _TEXTURE_STREAM])
            white = rng.standard_normal((n, n))
            # sigma = floor_texture_m = 2 cells; blurred on a periodic copy so the field is seamless.
            pad = 8
            field = cv2.GaussianBlur(np.pad(white, pad, mode="wrap"), (0, 0), 2.0)[pad:-pad, pad:-pad].copy()
            field -= field.mean()
            field /= field.std()
            self._texture = np.ascontiguousarray(10.0 ** (0.1 * self._config.floor_texture_db * field))
        return self._texture

    # ------------------------------------------------------------------ labels

    def set_classes(self, classes: Mapping[int, int]) -> None:
        """Label bodies anew: ``classes`` maps body ids to class ids 0..255 (others: 0)."""
        self._set_bodies(np.flatnonzero(self._tex_lut).tolist(), classes)

    @property
    def last_cast(self) -> tuple | None:
        """The last :meth:`ping`'s pose, rays and hits (an opaque record for :meth:`labels_of`;
        None before the first ping after a reset). Holding it costs nothing: each ping makes new
        arrays."""
        return self._last_cast

    def last_labels(self, *, min_grey: float = LABEL_MIN_GREY) -> np.ndarray:
        """The polar label image (n_bins, n_beams) uint8 of the last :meth:`ping`: the class id
        (``classes``) of the first hits whose noise-free echo in a range cell maps to at least
        ``min_grey`` grey levels, 0 elsewhere (module docstring). Raises ``RuntimeError`` before
        the first ping after a reset."""
        if self._last_cast is None:
            raise RuntimeError("last_labels: no ping since the last reset")
        return self.labels_of(self._last_cast, min_grey=min_grey)

    def labels_of(self, cast: tuple, *, min_grey: float = LABEL_MIN_GREY) -> np.ndarray:
        """:meth:`last_labels` of an earlier ping, given its :attr:`last_cast` (with the classes,
        TVG and gains in use now)."""
        if not isinstance(cast, tuple) or len(cast) != 6:
            raise ValueError("cast: expected a SonarRaycaster.last_cast record")
        min_grey = float(min_grey)
        if not 0.0 <= min_grey <= 255.0:
            raise ValueError(f"min_grey: must be in 0..255, got {min_grey}")
        spec = self._spec
        n_bins, n_beams = spec.n_bins, spec.n_beams
        labels = np.zeros((n_bins, n_beams), dtype=np.uint8)
        _sel, rays = self._footprints(*cast)
        if rays is None:
            return labels
        body_idx, density, first, stop, beam = rays
        cls = np.take(self._class_lut, body_idx)
        gain = self._config.gain
        if gain <= 0.0:
            return labels
        level_db = DISPLAY_FLOOR_DB + min_grey * (DISPLAY_TOP_DB - DISPLAY_FLOOR_DB) / 255.0
        shows = 10.0 ** (0.1 * level_db) / (255.0 * gain)  # the echo that maps to min_grey
        cells = (n_bins + 1) * n_beams
        for c in np.unique(cls[cls > 0]):  # ascending: a larger class id wins a shared cell
            m = cls == c
            flat = np.concatenate([first[m] * n_beams + beam[m], stop[m] * n_beams + beam[m]])
            acc = np.bincount(flat, weights=np.concatenate([density[m], -density[m]]), minlength=cells)
            echo = np.cumsum(acc.reshape(n_bins + 1, n_beams), axis=0)[:n_bins]
            if self._row_gain is not None:
                echo *= self._row_gain
            labels[echo >= shows] = c
        return labels

    def label_fan(self, labels: np.ndarray) -> np.ndarray:
        """The fan image (H, W) uint8 of a polar label image: nearest-neighbour on the fan
        renderer's maps (class ids are never blended); 0 outside the fan."""
        labels = np.asarray(labels)
        expected = (self._spec.n_bins, self._spec.n_beams)
        if labels.shape != expected or labels.dtype != np.uint8:
            raise ValueError(f"labels: expected uint8 of shape {expected}, got {labels.dtype} {labels.shape}")
        m1, m2 = self._renderer.maps
        return cv2.remap(
            np.ascontiguousarray(labels), m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )

    def _window(self, which: int) -> np.ndarray:
        """A random (n_bins, n_beams) window of a random field of bank ``which`` (0 speckle,
        1 background); the banks are drawn from the ping RNG at the first ping after a reset."""
        if self._bank is None:
            count = self._config.noise_bank
            n_bins, n_beams = self._spec.n_bins, self._spec.n_beams
            speckle, background = [], []
            for _ in range(count):
                speckle.append(self._speckle((2 * n_bins, 2 * n_beams)))
                background.append(self._draw_background((2 * n_bins, 2 * n_beams)))
            self._bank = (speckle, background)
        fields = self._bank[which]
        k, oy, ox = self._rng.integers(0, (len(fields), self._spec.n_bins, self._spec.n_beams))
        return fields[k][oy : oy + self._spec.n_bins, ox : ox + self._spec.n_beams]

    def _background(self) -> np.ndarray:
        """Additive background noise (n_bins, n_beams) float32 [grey levels]."""
        if self._config.noise_bank > 0:
            return self._window(1)
        return self._draw_background(None)

    def _draw_background(self, shape) -> np.ndarray:
        cfg = self._config
        out = self._noise_buf if shape is None else np.empty(shape, dtype=np.float32)
        cv2.setRNGSeed(int(self._rng.integers(0, 2**31 - 1)))
        cv2.randn(out, cfg.background_level, cfg.background_std)
        return out

    def _speckle_field(self) -> np.ndarray:
        """Speckle power (n_bins, n_beams): a window of the bank, or a fresh field."""
        if self._config.noise_bank > 0:
            return self._window(0)
        return self._speckle(None)

    def _speckle(self, shape) -> np.ndarray:
        """Speckle power (n_bins, n_beams) float32: |h * z|^2 / E|h * z|^2, z complex white
        Gaussian, h the same range x beam blur as the echo (standing in for the amplitude PSF).
        Marginally Exp(1), i.e. a Rayleigh amplitude of unit mean square, with grains about as wide
        as the beam and as long as the pulse, as on real FLS images."""
        cv2.setRNGSeed(int(self._rng.integers(0, 2**31 - 1)))
        if shape is None:
            re, im = self._speckle_buf
        else:
            re, im = np.empty(shape, dtype=np.float32), np.empty(shape, dtype=np.float32)
        cv2.randn(re, 0.0, 1.0)
        cv2.randn(im, 0.0, 1.0)
        if self._blur:
            re = cv2.sepFilter2D(re, cv2.CV_32F, self._k_beam, self._k_range, borderType=cv2.BORDER_REFLECT_101)
            im = cv2.sepFilter2D(im, cv2.CV_32F, self._k_beam, self._k_range, borderType=cv2.BORDER_REFLECT_101)
        np.multiply(re, re, out=re)
        np.multiply(im, im, out=im)
        re += im
        re *= np.float32(self._speckle_norm)
        return re

    def _ghost(self, echo: np.ndarray, depth_m: float, gain: float) -> np.ndarray:
        """Surface-bounce copy of ``echo``: an echo at range r reappears at
        ``r_g = (r + sqrt(r^2 + 4 d^2)) / 2``; inverted per output bin, ``r = r_g - d^2 / r_g``."""
        spec = self._spec
        r_g = self._bin_centres_m
        r_src = r_g - depth_m * depth_m / r_g
        src_row = (r_src - spec.range_min_m) / spec.range_resolution_m - 0.5
        src_row = np.where(r_src >= spec.range_min_m, src_row, -16.0).astype(np.float32)
        map_y = np.repeat(src_row[:, None], spec.n_beams, axis=1)
        ghost = cv2.remap(echo, self._beam_cols, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        ghost *= np.float32(gain)
        return ghost


def _body_id(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}: body ids must be integers >= 0, got {value!r}")
    return int(value)


def _check_int(name: str, value, lo: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name}: expected an integer >= {lo}, got {value!r}")


def _gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised 1-D Gaussian (float32 column) of ``sigma`` samples, +-3 sigma; [1] if sigma < 0.2."""
    if sigma < 0.2:
        return np.ones((1, 1), dtype=np.float32)
    half = math.ceil(3.0 * sigma)
    x = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).astype(np.float32).reshape(-1, 1)
