"""The messages that cross any boundary in tiltscan.

Every stage (vehicle sources, perception, planning, control, the console, recordings) talks in
these types and no others. They are frozen dataclasses; array fields are read-only numpy arrays
whose shape and dtype are checked on construction, so a malformed message fails where it is made,
with a ``ValueError`` naming the field, instead of turning into a NaN three stages later.

Units are SI and are part of every field name or docstring. Frames (see DESIGN.md):
world W is z-up with the surface at z = 0; body B is x forward, y left, z up; sonar S is x along
the boresight, y left, z up. Quaternions are (w, x, y, z), unit norm. Times are float seconds in
one monotonic clock per run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Union

import numpy as np

__all__ = [
    "Pose",
    "Twist",
    "SonarSpec",
    "SonarFrame",
    "Odometry",
    "TiltAngle",
    "ThrustCommand",
    "TiltCommand",
    "VehicleEvent",
    "FrontierPoints",
    "Cloud",
    "Message",
    "as_array",
]

QUATERNION_NORM_TOLERANCE = 1e-6


def as_array(name: str, value, shape: tuple, dtype=np.float64, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a read-only array of ``shape`` (``-1`` = any length), or raise.

    The error names ``name``, the expected and the actual shape, so a caller sees at once which
    field of which message was wrong.
    """
    try:
        arr = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot convert to {np.dtype(dtype).name} array ({exc})") from None
    if arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape)):
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    arr.setflags(write=False)
    return arr


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: must be finite, got {value}")
    return value


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class Pose:
    """A rigid pose: ``position_m`` (3,) in the parent frame and ``quaternion_wxyz`` (4,), unit norm,
    rotating child-frame vectors into the parent frame."""

    position_m: np.ndarray
    quaternion_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))

    def __post_init__(self) -> None:
        _set(self, "position_m", as_array("Pose.position_m", self.position_m, (3,)))
        q = as_array("Pose.quaternion_wxyz", self.quaternion_wxyz, (4,))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise ValueError(f"Pose.quaternion_wxyz: must have unit norm, got norm {norm:.9f}")
        _set(self, "quaternion_wxyz", q)


@dataclass(frozen=True)
class Twist:
    """Body-frame velocity: ``linear_m_s`` (u, v, w) and ``angular_rad_s`` (p, q, r), in frame B."""

    linear_m_s: np.ndarray
    angular_rad_s: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "linear_m_s", as_array("Twist.linear_m_s", self.linear_m_s, (3,)))
        _set(self, "angular_rad_s", as_array("Twist.angular_rad_s", self.angular_rad_s, (3,)))


@dataclass(frozen=True)
class SonarSpec:
    """What a sonar image means: its geometry, so that a frame is self-describing.

    ``bearings_rad`` holds one bearing per beam in the sonar frame, ascending, positive to the left
    (towards +y of frame S). It may be uneven (real Oculus tables are); the default is an even
    spread over the horizontal aperture. ``n_bins`` range bins span ``range_min_m`` ..
    ``range_max_m`` evenly in the polar image (bin 0 nearest).
    """

    range_max_m: float = 10.0
    hfov_rad: float = math.radians(70.0)
    vfov_rad: float = math.radians(12.0)
    n_beams: int = 512
    beam_width_rad: float = math.radians(0.6)
    n_bins: int = 512
    range_min_m: float = 0.0
    bearings_rad: np.ndarray | None = None
    sound_speed_m_s: float = 1500.0

    def __post_init__(self) -> None:
        for name in ("range_max_m", "hfov_rad", "vfov_rad", "beam_width_rad", "sound_speed_m_s"):
            if _finite(f"SonarSpec.{name}", getattr(self, name)) <= 0.0:
                raise ValueError(f"SonarSpec.{name}: must be > 0, got {getattr(self, name)}")
        if not 0.0 <= _finite("SonarSpec.range_min_m", self.range_min_m) < self.range_max_m:
            raise ValueError(
                f"SonarSpec.range_min_m: must be in [0, range_max_m={self.range_max_m}), got {self.range_min_m}"
            )
        if self.hfov_rad >= math.pi:
            raise ValueError(f"SonarSpec.hfov_rad: must be < pi, got {self.hfov_rad}")
        for name in ("n_beams", "n_bins"):
            value = getattr(self, name)
            if int(value) != value or value < 2:
                raise ValueError(f"SonarSpec.{name}: must be an integer >= 2, got {value}")
            _set(self, name, int(value))
        if self.bearings_rad is None:
            half = self.hfov_rad / 2.0
            bearings = np.linspace(-half, half, self.n_beams)
        else:
            bearings = np.asarray(self.bearings_rad, dtype=np.float64)
        bearings = as_array("SonarSpec.bearings_rad", bearings, (self.n_beams,))
        if np.any(np.diff(bearings) <= 0.0):
            raise ValueError("SonarSpec.bearings_rad: must be strictly ascending")
        _set(self, "bearings_rad", bearings)

    @property
    def range_resolution_m(self) -> float:
        """Metres per range bin of the polar image."""
        return (self.range_max_m - self.range_min_m) / self.n_bins

    def fan_size_px(self, height_px: int) -> tuple[int, int]:
        """(H, W) of the fan image for a given height: W just holds the widest bearing."""
        half = max(abs(float(self.bearings_rad[0])), abs(float(self.bearings_rad[-1])))
        width = 2 * int(math.ceil(height_px * math.sin(half))) + 2
        return int(height_px), width

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SonarSpec):
            return NotImplemented
        scalars = ("range_max_m", "hfov_rad", "vfov_rad", "n_beams", "beam_width_rad", "n_bins",
                   "range_min_m", "sound_speed_m_s")
        return all(getattr(self, k) == getattr(other, k) for k in scalars) and np.array_equal(
            self.bearings_rad, other.bearings_rad
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class SonarFrame:
    """One sonar ping at time ``t_s``.

    ``image`` is the fan image (H x W uint8) as sonar software shows it: apex at (W/2, H-1), range
    growing upward at ``spec.range_max_m / H`` metres per pixel, image polar angle 90 deg on the
    boresight (eq. 4). ``polar`` is the raw polar image (``n_bins`` x ``n_beams`` uint8, bin 0
    nearest, columns in ``spec.bearings_rad`` order) when the source has it.
    """

    t_s: float
    image: np.ndarray
    spec: SonarSpec
    polar: np.ndarray | None = None
    frame_id: int = 0

    def __post_init__(self) -> None:
        _set(self, "t_s", _finite("SonarFrame.t_s", self.t_s))
        if not isinstance(self.spec, SonarSpec):
            raise ValueError(f"SonarFrame.spec: expected SonarSpec, got {type(self.spec).__name__}")
        image = np.asarray(self.image)
        if image.dtype != np.uint8:
            raise ValueError(f"SonarFrame.image: expected dtype uint8, got {image.dtype}")
        _set(self, "image", as_array("SonarFrame.image", image, (-1, -1), np.uint8))
        if self.polar is not None:
            polar = np.asarray(self.polar)
            if polar.dtype != np.uint8:
                raise ValueError(f"SonarFrame.polar: expected dtype uint8, got {polar.dtype}")
            _set(self, "polar", as_array("SonarFrame.polar", polar, (self.spec.n_bins, self.spec.n_beams), np.uint8))

    @property
    def metres_per_pixel(self) -> float:
        """Radial scale of the fan image: R_max / H (eq. 6's Delta_r)."""
        return self.spec.range_max_m / self.image.shape[0]


@dataclass(frozen=True)
class Odometry:
    """The vehicle's pose in W and its body-frame velocity at ``t_s``, as a navigation source
    (or the simulator's noisy odometry) reports it."""

    t_s: float
    pose: Pose
    twist: Twist

    def __post_init__(self) -> None:
        _set(self, "t_s", _finite("Odometry.t_s", self.t_s))
        if not isinstance(self.pose, Pose):
            raise ValueError(f"Odometry.pose: expected Pose, got {type(self.pose).__name__}")
        if not isinstance(self.twist, Twist):
            raise ValueError(f"Odometry.twist: expected Twist, got {type(self.twist).__name__}")


@dataclass(frozen=True)
class TiltAngle:
    """The pan-tilt head's measured angle at ``t_s``: ``angle_rad`` > 0 looks up, < 0 looks down."""

    t_s: float
    angle_rad: float

    def __post_init__(self) -> None:
        _set(self, "t_s", _finite("TiltAngle.t_s", self.t_s))
        _set(self, "angle_rad", _finite("TiltAngle.angle_rad", self.angle_rad))


@dataclass(frozen=True)
class ThrustCommand:
    """What goes to the thrusters at ``t_s``.

    ``u`` (4,) is the generalised command of eq. 18: surge force [N] (+ forward), sway force [N]
    (+ left), heave force [N] (+ up) and yaw moment [N m] (+ counter-clockwise seen from above),
    all in frame B. ``thrusts_n`` (6,) are the individual thruster forces after allocation and
    saturation. Both must be finite: a non-finite command is refused here, before any thruster.
    """

    t_s: float
    u: np.ndarray
    thrusts_n: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "t_s", _finite("ThrustCommand.t_s", self.t_s))
        _set(self, "u", as_array("ThrustCommand.u", self.u, (4,)))
        _set(self, "thrusts_n", as_array("ThrustCommand.thrusts_n", self.thrusts_n, (6,)))


TILT_MODES = ("triangle", "hold")


@dataclass(frozen=True)
class TiltCommand:
    """What the pan-tilt head should do from ``t_s`` on.

    ``mode`` "triangle" sweeps between ``min_rad`` and ``max_rad`` at ``rate_rad_s``;
    "hold" drives to ``target_rad`` at ``rate_rad_s`` and stays there.
    """

    t_s: float
    mode: str = "triangle"
    min_rad: float = math.radians(-30.0)
    max_rad: float = math.radians(5.0)
    rate_rad_s: float = math.radians(10.0)
    target_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in TILT_MODES:
            raise ValueError(f"TiltCommand.mode: must be one of {TILT_MODES}, got {self.mode!r}")
        for name in ("t_s", "min_rad", "max_rad", "rate_rad_s", "target_rad"):
            _set(self, name, _finite(f"TiltCommand.{name}", getattr(self, name)))
        if self.min_rad > self.max_rad:
            raise ValueError(f"TiltCommand.min_rad: must be <= max_rad ({self.min_rad} > {self.max_rad})")
        if self.rate_rad_s <= 0.0:
            raise ValueError(f"TiltCommand.rate_rad_s: must be > 0, got {self.rate_rad_s}")


@dataclass(frozen=True)
class VehicleEvent:
    """Something a vehicle source reports that is not a measurement: a hull collision, a dropped
    ping, a link loss. ``kind`` is a short machine-readable word, ``detail`` human-readable."""

    t_s: float
    kind: str
    detail: str = ""

    def __post_init__(self) -> None:
        _set(self, "t_s", _finite("VehicleEvent.t_s", self.t_s))
        if not self.kind:
            raise ValueError("VehicleEvent.kind: must not be empty")


@dataclass(frozen=True)
class FrontierPoints:
    """The frontier of one sonar frame (Algorithm 1): the first echo at or above threshold along
    each scan angle, at most one point per angle.

    ``pixels_xy`` (N, 2) float64 fan-image pixel coordinates (x right, y down); ``range_m`` and
    ``bearing_rad`` (N,) the same points in the sonar's polar frame (bearing positive to the left);
    ``intensity`` (N,) uint8 the grey level there. ``t_s`` is the frame's time, ``frame_id`` its id.
    """

    t_s: float
    pixels_xy: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    intensity: np.ndarray
    frame_id: int = 0

    def __post_init__(self) -> None:
        _set(self, "t_s", _finite("FrontierPoints.t_s", self.t_s))
        n = len(np.asarray(self.range_m))
        _set(self, "pixels_xy", as_array("FrontierPoints.pixels_xy", self.pixels_xy, (n, 2)))
        _set(self, "range_m", as_array("FrontierPoints.range_m", self.range_m, (n,)))
        _set(self, "bearing_rad", as_array("FrontierPoints.bearing_rad", self.bearing_rad, (n,)))
        _set(self, "intensity", as_array("FrontierPoints.intensity", self.intensity, (n,), np.uint8))

    def __len__(self) -> int:
        return len(self.range_m)


@dataclass(frozen=True)
class Cloud:
    """World-frame points: ``points_m`` (N, 3) float32 in W, ``t_s`` (N,) float64 the time each
    was seen, ``intensity`` (N,) uint8 its echo grey level. Used both for a whole map snapshot and
    for a delta (the points added since the last one)."""

    points_m: np.ndarray
    t_s: np.ndarray
    intensity: np.ndarray

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_m, dtype=np.float32).reshape(-1, 3) if np.size(self.points_m) == 0 else self.points_m
        _set(self, "points_m", as_array("Cloud.points_m", pts, (-1, 3), np.float32))
        n = self.points_m.shape[0]
        _set(self, "t_s", as_array("Cloud.t_s", self.t_s, (n,)))
        _set(self, "intensity", as_array("Cloud.intensity", self.intensity, (n,), np.uint8))

    def __len__(self) -> int:
        return self.points_m.shape[0]

    @staticmethod
    def empty() -> "Cloud":
        return Cloud(np.zeros((0, 3), np.float32), np.zeros(0), np.zeros(0, np.uint8))


Message = Union[SonarFrame, Odometry, TiltAngle, ThrustCommand, TiltCommand, VehicleEvent]
