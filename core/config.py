"""Every tunable of tiltscan, grouped by stage, with the paper's defaults and units.

A parameter has one name, one unit and one place: this module. Scenario files, the console's
controls and saved TOML files all use these section and field names. Each field carries metadata
(unit, bounds, choices, a one-line description), which ``validate()`` checks and which a UI can
read to build a control. Angles are in degrees here (``_deg`` fields, the edge of the system) and
are converted to radians once, by the properties or by the stage that reads them.

Defaults follow Zhi et al. 2025 (Tables 3-5, Algorithm 1) where the paper gives a value; where it
is silent the choice is ours and the description says so.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import tomli_w

from core.types import TILT_MODES, SonarSpec, TiltMode

__all__ = [
    "BUDGETS",
    "ELEVATION_MODELS",
    "ESTOP_ACTIONS",
    "FRONTIER_METHODS",
    "ODOMETRY_NOISES",
    "QP_SOLVERS",
    "RAYCAST_BACKENDS",
    "SMOOTHINGS",
    "AutonomyConfig",
    "Budgets",
    "Config",
    "ConfigError",
    "ElevationModel",
    "EstimatorConfig",
    "EstopAction",
    "FlareConfig",
    "FrontierConfig",
    "FrontierMethod",
    "LiveConfig",
    "MappingConfig",
    "MpcConfig",
    "OdometryConfig",
    "OdometryNoise",
    "PanTiltConfig",
    "PlannerConfig",
    "QpSolver",
    "RaycastBackend",
    "RaycastConfig",
    "RegistrationConfig",
    "RovConfig",
    "SimConfig",
    "Smoothing",
    "SonarConfig",
    "SyncConfig",
    "load_config",
    "save_config",
]

# The closed choices of the string fields: each a Literal, with the tuple of its values derived
# from it (the field's ``choices``, the stages' checks and the CLI's choices use the tuples).
# The pan-tilt head's modes are core.types.TiltMode (a TiltCommand carries one).
FrontierMethod = Literal["threshold", "ca_cfar", "soca_cfar", "relative"]
FRONTIER_METHODS: tuple[FrontierMethod, ...] = get_args(FrontierMethod)
Smoothing = Literal["none", "median", "gaussian"]
SMOOTHINGS: tuple[Smoothing, ...] = get_args(Smoothing)
ElevationModel = Literal["beam_centre", "nearest_horizontal"]
ELEVATION_MODELS: tuple[ElevationModel, ...] = get_args(ElevationModel)
QpSolver = Literal["hpipm", "osqp", "qrqp", "qpoases", "daqp", "highs", "proxqp", "fatrop"]
QP_SOLVERS: tuple[QpSolver, ...] = get_args(QpSolver)
OdometryNoise = Literal["white", "drift", "dead_reckoning"]
ODOMETRY_NOISES: tuple[OdometryNoise, ...] = get_args(OdometryNoise)
RaycastBackend = Literal["pybullet", "embree"]
RAYCAST_BACKENDS: tuple[RaycastBackend, ...] = get_args(RaycastBackend)
Budgets = Literal["wall", "work"]
"""Which planner budgets act in a run: "wall" the wall-time ones too (as live,
``planner.wall_budgets`` on), "work" only the work budgets (expansions, rounds, iterations), so
that a run depends on its seeds alone."""
BUDGETS: tuple[Budgets, ...] = get_args(Budgets)


class ConfigError(ValueError):
    """A bad configuration value; the message names the section, field and (if any) the file."""


def _f(
    default: Any,
    doc: str,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
) -> Any:
    """A config field with its metadata. ``lo``/``hi`` are inclusive bounds on every element."""
    meta = {"doc": doc, "unit": unit, "lo": lo, "hi": hi, "choices": choices, "length": length}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class SonarConfig:
    """The forward-looking sonar (paper section 4.1)."""

    range_m: float = _f(10.0, "maximum range R_max (paper: 10 m)", unit="m", lo=0.5, hi=200.0)
    range_min_m: float = _f(0.0, "nearest range of the polar image", unit="m", lo=0.0, hi=50.0)
    hfov_deg: float = _f(70.0, "horizontal aperture (paper: 70 deg)", unit="deg", lo=1.0, hi=170.0)
    vfov_deg: float = _f(12.0, "vertical aperture (paper: 12 deg)", unit="deg", lo=0.5, hi=60.0)
    n_beams: int = _f(512, "number of beams (paper: 512)", lo=2, hi=4096)
    beam_width_deg: float = _f(0.6, "horizontal beam width (paper: 0.6 deg)", unit="deg", lo=0.01, hi=10.0)
    n_bins: int = _f(512, "range bins of the polar image (ours)", lo=16, hi=4096)
    fan_height_px: int = _f(
        512, "height H of the fan image; W follows from the aperture (ours)", unit="px", lo=16, hi=4096
    )
    frame_rate_hz: float = _f(10.0, "ping rate (ours; the paper does not give it)", unit="Hz", lo=0.1, hi=100.0)
    sound_speed_m_s: float = _f(1500.0, "speed of sound", unit="m/s", lo=1300.0, hi=1700.0)

    def spec(self) -> SonarSpec:
        """The :class:`core.types.SonarSpec` these settings describe (even bearing table)."""
        return SonarSpec(
            range_max_m=self.range_m,
            range_min_m=self.range_min_m,
            hfov_rad=math.radians(self.hfov_deg),
            vfov_rad=math.radians(self.vfov_deg),
            n_beams=self.n_beams,
            beam_width_rad=math.radians(self.beam_width_deg),
            n_bins=self.n_bins,
            sound_speed_m_s=self.sound_speed_m_s,
        )


@dataclass
class PanTiltConfig:
    """The one-motor pitch head that swings the sonar (paper section 2.1)."""

    mode: TiltMode = _f("triangle", "sweep between min and max, or hold one angle", choices=TILT_MODES)
    sweep_min_deg: float = _f(-30.0, "lower end of the sweep (paper: -30 deg)", unit="deg", lo=-90.0, hi=90.0)
    sweep_max_deg: float = _f(5.0, "upper end of the sweep (paper: +5 deg)", unit="deg", lo=-90.0, hi=90.0)
    rate_deg_s: float = _f(10.0, "sweep rate (ours; not in the paper)", unit="deg/s", lo=0.1, hi=180.0)
    hold_deg: float = _f(0.0, "angle held in hold mode", unit="deg", lo=-90.0, hi=90.0)
    mech_min_deg: float = _f(-60.0, "mechanical lower limit (75 deg of travel in all)", unit="deg", lo=-90.0, hi=90.0)
    mech_max_deg: float = _f(15.0, "mechanical upper limit", unit="deg", lo=-90.0, hi=90.0)
    max_rate_deg_s: float = _f(30.0, "motor rate limit", unit="deg/s", lo=0.1, hi=360.0)
    mount_m: list[float] = _f(
        [0.25, 0.0, 0.15], "tilt axis position in the body frame (ours)", unit="m", lo=-2.0, hi=2.0, length=3
    )
    offset_m: list[float] = _f(
        [0.05, 0.0, 0.0],
        "sonar position from the tilt axis, in the head frame (ours)",
        unit="m",
        lo=-1.0,
        hi=1.0,
        length=3,
    )
    report_rate_hz: float = _f(20.0, "rate of the head's angle reports", unit="Hz", lo=0.5, hi=500.0)


@dataclass
class RaycastConfig:
    """The simulator's acoustic model: how ray hits become echo intensities (ours)."""

    elevation_rays: int = _f(
        32, "rays per beam across the vertical aperture (docs/architecture.md: why 32)", lo=1, hi=256
    )
    backend: RaycastBackend = _f(
        "embree",
        "who casts the sonar's rays: embree (open3d's RaycastingScene, Intel Embree, on the world's triangles; "
        "the default, several times faster) or pybullet (Bullet's rayTestBatch on the world's ray client: the "
        "reference, the same hits to float32)",
        choices=RAYCAST_BACKENDS,
    )
    incidence_exponent: float = _f(2.0, "backscatter ~ cos(incidence)^n (Lambert: 2)", lo=0.0, hi=20.0)
    spreading_exponent: float = _f(1.0, "residual spreading loss ~ r^-n after the sonar's TVG", lo=0.0, hi=4.0)
    absorption_db_per_m: float = _f(0.1, "two-way absorption", unit="dB/m", lo=0.0, hi=5.0)
    vertical_beam_sigma: float = _f(
        0.5, "vertical beam pattern: Gaussian sigma as a fraction of the half aperture", lo=0.05, hi=10.0
    )
    reflectivity: float = _f(1.0, "reflectivity of obstacles unless the scenario says otherwise", lo=0.0, hi=10.0)
    wall_reflectivity: float = _f(0.7, "reflectivity of pool walls", lo=0.0, hi=10.0)
    floor_reflectivity: float = _f(0.35, "reflectivity of the floor", lo=0.0, hi=10.0)
    gain: float = _f(
        1.0,
        "display gain: echo of a unit target at 1 m, facing the sonar, maps to gain*255 before compression",
        lo=0.0,
        hi=100.0,
    )
    speckle: bool = _f(True, "multiplicative Rayleigh speckle")
    background_level: float = _f(14.0, "mean of the additive background noise", unit="grey levels", lo=0.0, hi=255.0)
    background_std: float = _f(7.0, "std of the additive background noise", unit="grey levels", lo=0.0, hi=255.0)
    noise_bank: int = _f(
        4,
        "speckle and noise fields drawn once (each 2x the image per axis); a ping uses a random window of one (0: "
        "fresh fields every ping)",
        lo=0,
        hi=64,
    )
    azimuth_blur: bool = _f(True, "blur across beams standing in for the beam pattern (width = beam_width_deg)")
    range_blur_bins: float = _f(0.7, "Gaussian sigma of the pulse along range", unit="bins", lo=0.0, hi=20.0)
    multipath_gain: float = _f(
        0.0, "relative strength of a surface-bounce ghost (0 = off, as in the paper)", lo=0.0, hi=1.0
    )
    # The hard cases of real images (sim/sonar.py's docstring; all off by default).
    near_band_echo: float = _f(
        0.0,
        "near-field bright band just beyond the near range (range_min_m): its level, in the echo unit of a unit "
        "target facing the sonar at 1 m (0 = off; 0.0124 maps to grey 255 at gain 1)",
        lo=0.0,
        hi=10.0,
    )
    near_band_width_m: float = _f(
        0.3, "range extent of the near band's flat top beyond range_min_m", unit="m", lo=0.0, hi=50.0
    )
    near_band_falloff_m: float = _f(
        0.15, "e-folding length of the near band's exponential fall-off after its flat top", unit="m", lo=0.001, hi=50.0
    )
    tvg_db_per_decade: float = _f(
        0.0,
        "a real unit's time-varied gain left over after the model's spreading: the echo at range r is raised by "
        "tvg_db_per_decade * log10(r / 1 m) dB (0 = off; 10 undoes spreading_exponent 1, other values tilt the "
        "range profile)",
        unit="dB/decade",
        lo=-60.0,
        hi=60.0,
    )
    unit_gain_pct: float = _f(
        50.0,
        "a real unit's receiver gain as a percentage, linear in dB: (unit_gain_pct - 50) * 0.4 dB on the echo "
        "(0 %: -20 dB, 100 %: +20 dB; 50 = neutral, the default; a model, not the Oculus's own law)",
        unit="%",
        lo=0.0,
        hi=100.0,
    )
    floor_texture_db: float = _f(
        0.0,
        "rough floor: std of a log-normal texture multiplying the floor's reflectivity, fixed in the world (0 = off)",
        unit="dB",
        lo=0.0,
        hi=30.0,
    )
    floor_texture_m: float = _f(
        0.4, "rough floor: correlation length (Gaussian sigma) of its texture on the floor", unit="m", lo=0.01, hi=50.0
    )


@dataclass
class FrontierConfig:
    """Polar frontier extraction (Algorithm 1, eq. 4-5)."""

    method: FrontierMethod = _f(
        "threshold",
        "threshold: a fixed grey level (the paper); ca_cfar / soca_cfar: a CFAR detector along each ray; relative: "
        "above the image's own background at that range",
        choices=FRONTIER_METHODS,
    )
    threshold: int = _f(180, "I_th (paper: 180)", unit="grey level", lo=0, hi=255)
    angle_min_deg: float = _f(25.0, "first scan angle, image polar angle (paper: 25 deg)", unit="deg", lo=0.0, hi=180.0)
    angle_max_deg: float = _f(155.0, "last scan angle (paper: 155 deg)", unit="deg", lo=0.0, hi=180.0)
    angle_step_deg: float = _f(1.0, "scan angle step (paper: 1 deg)", unit="deg", lo=0.01, hi=10.0)
    min_range_m: float = _f(0.0, "skip returns nearer than this (near-field ring)", unit="m", lo=0.0, hi=100.0)
    smoothing: Smoothing = _f("none", "pre-smoothing of the image", choices=SMOOTHINGS)
    smoothing_kernel_px: int = _f(3, "pre-smoothing kernel size (odd)", unit="px", lo=1, hi=31)
    cfar_guard_px: int = _f(2, "CFAR guard cells on each side", unit="px", lo=0, hi=64)
    cfar_train_px: int = _f(10, "CFAR training cells on each side", unit="px", lo=1, hi=256)
    cfar_scale: float = _f(3.0, "CFAR threshold factor over the noise estimate", lo=0.1, hi=100.0)
    cfar_floor: int = _f(
        32,
        "grey-level floor of a CFAR or relative detection (keeps faint speckle in black areas out)",
        unit="grey level",
        lo=0,
        hi=255,
    )
    cfar_background: bool = _f(
        False, "CFAR: the noise estimate is at least the ring's background level (a dark training window cannot fire)"
    )
    skip_zero_px: bool = _f(
        False,
        "CFAR and relative modes: grey level 0 is no data (a cut near range, outside the fan) and is left out of "
        "training windows and ring backgrounds",
    )
    relative_factor: float = _f(
        2.0,
        "relative mode: a sample is bright above relative_factor x its ring's background level (+ relative_k x IQR)",
        lo=0.0,
        hi=100.0,
    )
    relative_k: float = _f(
        0.0, "relative mode: ring interquartile ranges added to that threshold", unit="grey IQR", lo=0.0, hi=100.0
    )
    background_percentile: float = _f(
        50.0,
        "a ring's background level: this percentile of its samples across all rays (low: robust to wide objects)",
        unit="%",
        lo=0.0,
        hi=100.0,
    )
    background_rings_px: int = _f(
        0, "rings pooled on each side into a ring's background (0: the ring alone)", unit="px", lo=0, hi=64
    )
    min_run_px: int = _f(
        1,
        "a detection needs this many consecutive bright samples along the ray; the point is the first (1: off)",
        unit="px",
        lo=1,
        hi=64,
    )
    shadow_m: float = _f(
        0.0,
        "relative mode: a bright sample is kept only if a shadow (a dark stretch of the ray) starts within this range "
        "behind it, or if it is strong (above strong_factor x its ring's level) (0: off)",
        unit="m",
        lo=0.0,
        hi=100.0,
    )
    shadow_len_px: int = _f(8, "shadow: samples of the dark stretch", unit="px", lo=1, hi=128)
    shadow_factor: float = _f(
        0.4, "shadow: the dark stretch's mean is below shadow_factor x the bright sample's ring level", lo=0.0, hi=10.0
    )
    strong_factor: float = _f(
        2.0, "shadow: a sample above strong_factor x its ring's level needs no shadow", lo=0.0, hi=100.0
    )
    strong_shadow_m: float = _f(
        0.0,
        "shadow: a strong sample is kept only with a shadow (the weak samples' one, or one dark against its own grey "
        "level within this range behind it) or the ray's end within reach (a lit floor is followed by more floor; "
        "0: a strong sample needs nothing)",
        unit="m",
        lo=0.0,
        hi=100.0,
    )
    lead_factor: float = _f(
        0.0,
        "relative mode: a bright sample must also be above lead_factor x the mean grey level of its own ray's "
        "samples from lead_guard_m to lead_guard_m + lead_m before it, what the beam saw just before "
        "(zeros count as dark; 0: off)",
        lo=0.0,
        hi=100.0,
    )
    lead_m: float = _f(0.4, "lead: the length of the leading window", unit="m", lo=0.0, hi=100.0)
    lead_guard_m: float = _f(0.05, "lead: the gap between a sample and its leading window", unit="m", lo=0.0, hi=100.0)
    consistency_beams: int = _f(
        0, "consistency across beams: neighbouring rays looked at on each side (0: off)", lo=0, hi=32
    )
    consistency_min: int = _f(
        1,
        "consistency: a point is kept when at least this many of those rays have a point within consistency_m",
        lo=1,
        hi=64,
    )
    consistency_m: float = _f(
        0.3, "consistency: range difference to a neighbour's point that still agrees", unit="m", lo=0.0, hi=100.0
    )


@dataclass
class FlareConfig:
    """The beam-width flare correction of silhouette edges (core.perception.flare; ours)."""

    enabled: bool = _f(False, "move each silhouette-flank frontier point to the beam pattern's half-power edge")
    jump_m: float = _f(
        0.3, "range step to the next scan angle that makes a silhouette edge", unit="m", lo=0.01, hi=50.0
    )
    max_shift_deg: float = _f(1.5, "largest bearing move of a flank point", unit="deg", lo=0.01, hi=20.0)
    db_per_grey: float = _f(
        45.0 / 255.0, "log display's scale (the simulator: 45 dB over 255 levels)", unit="dB", lo=0.01, hi=10.0
    )
    floor_grey: int = _f(
        50, "ring samples at or below this are background, not the edge", unit="grey level", lo=0, hi=254
    )
    ring_bins: int = _f(2, "range bins on each side of a point's ring averaged (speckle)", unit="bins", lo=0, hi=32)
    min_samples: int = _f(3, "least ring samples on the flank for an edge fit", lo=2, hi=64)


@dataclass
class SyncConfig:
    """Odometry smoothing and time synchronisation of images with poses (paper section 2.2)."""

    odom_smoothing_sigma_s: float = _f(
        0.15, "Gaussian smoothing of recent odometry (ours; the paper gives no width)", unit="s", lo=0.0, hi=10.0
    )
    odom_window_s: float = _f(2.0, "odometry history kept for smoothing and interpolation", unit="s", lo=0.1, hi=60.0)
    max_odom_gap_s: float = _f(
        0.1, "drop an image whose nearest odometry is further away in time", unit="s", lo=0.001, hi=10.0
    )
    max_tilt_gap_s: float = _f(
        0.1, "drop an image whose nearest tilt sample is further away in time", unit="s", lo=0.001, hi=10.0
    )
    elevation_model: ElevationModel = _f(
        "beam_centre",
        "elevation given to a frontier point: beam_centre (the paper's z = z0) or nearest_horizontal "
        "(the first echo of a vertical surface comes from the part of the beam nearest the horizontal)",
        choices=ELEVATION_MODELS,
    )


@dataclass
class MappingConfig:
    """The accumulated cloud and its filters (eq. 10-12)."""

    voxel_m: float = _f(0.1, "voxel edge of the point store", unit="m", lo=0.005, hi=5.0)
    max_points_per_voxel: int = _f(8, "cap of points kept per voxel", lo=1, hi=1000)
    outlier_k: int = _f(20, "k nearest neighbours of eq. 10", lo=1, hi=200)
    outlier_alpha: float = _f(1.0, "alpha of eq. 11: keep d_i < mu + alpha sigma", lo=0.0, hi=10.0)
    depth_filter: bool = _f(True, "apply eq. 12")
    depth_min_z_m: float = _f(-9.6, "eq. 12 threshold: keep points with z >= this", unit="m", lo=-1000.0, hi=0.0)


@dataclass
class PlannerConfig:
    """The EGO-style local planner (Table 4)."""

    map_size_m: list[float] = _f([30.0, 30.0, 15.0], "local map size (Table 4)", unit="m", lo=1.0, hi=1000.0, length=3)
    resolution_m: float = _f(0.2, "occupancy grid resolution (ours)", unit="m", lo=0.02, hi=2.0)
    inflation_m: float = _f(0.6, "obstacle inflation (Table 4)", unit="m", lo=0.0, hi=10.0)
    local_map_margin_m: float = _f(10.0, "local map margin (Table 4)", unit="m", lo=0.0, hi=100.0)
    ground_height_m: float = _f(-10.0, "ground height (Table 4)", unit="m", lo=-1000.0, hi=0.0)
    max_vel_m_s: float = _f(0.45, "velocity limit (Table 4)", unit="m/s", lo=0.01, hi=5.0)
    max_acc_m_s2: float = _f(0.2, "acceleration limit (Table 4)", unit="m/s^2", lo=0.01, hi=5.0)
    planning_horizon_m: float = _f(30.0, "planning horizon (Table 4)", unit="m", lo=1.0, hi=200.0)
    lambda_smooth: float = _f(1.0, "smoothness weight (Table 4)", lo=0.0, hi=100.0)
    lambda_collision: float = _f(0.7, "collision weight (Table 4)", lo=0.0, hi=100.0)
    lambda_feasibility: float = _f(0.1, "feasibility weight (Table 4)", lo=0.0, hi=100.0)
    replan_rate_hz: float = _f(2.0, "periodic replanning rate (ours)", unit="Hz", lo=0.05, hi=50.0)
    map_center_xy_m: list[float] = _f(
        [0.0, 0.0],
        "x, y of the map's centre in W; z spans ground_height_m .. ground_height_m + map_size_m[2] (ours; EGO "
        "centres its map on the origin)",
        unit="m",
        lo=-1e5,
        hi=1e5,
        length=2,
    )
    ceiling_z_m: float = _f(
        0.0,
        "virtual ceiling (the surface): nothing is planned within inflation_m below it (ours)",
        unit="m",
        lo=-1000.0,
        hi=1000.0,
    )
    control_point_spacing_m: float = _f(
        0.4,
        "B-spline control point spacing at max_vel: knot interval = spacing / max_vel (EGO's default)",
        unit="m",
        lo=0.05,
        hi=5.0,
    )
    clearance_m: float = _f(
        0.35,
        "distance beyond the inflated surface the collision term asks of control points (EGO's dist0; ours)",
        unit="m",
        lo=0.01,
        hi=5.0,
    )
    max_rebounds: int = _f(15, "optimisation rounds that may add {p, v} pairs for new collisions (ours)", lo=1, hi=50)
    optimizer_iterations: int = _f(20, "L-BFGS iterations per round (ours)", lo=5, hi=10000)
    max_time_reallocations: int = _f(
        3, "rounds of knot-interval stretching (with re-optimisation) when limits are exceeded (ours)", lo=0, hi=20
    )
    astar_max_nodes: int = _f(30000, "A* node expansion budget (ours)", lo=10, hi=10_000_000)
    astar_time_budget_ms: float = _f(30.0, "A* wall-time budget per search (ours)", unit="ms", lo=0.01, hi=60000.0)
    astar_heuristic_weight: float = _f(
        1.5, "A* heuristic weight; > 1 trades optimality of the guide path for speed (ours)", lo=1.0, hi=10.0
    )
    astar_near_margin_m: float = _f(
        0.2, "width of the shell outside the inflation where A* moves cost extra (ours)", unit="m", lo=0.0, hi=5.0
    )
    astar_near_cost: float = _f(
        3.0,
        "extra A* cost (times the move length) in that shell: guide paths avoid slots too narrow for a smooth curve "
        "(ours)",
        lo=0.0,
        hi=100.0,
    )
    plan_time_budget_ms: float = _f(
        200.0,
        "wall-time budget of one replan; past it the rebound stops and the plan fails (ours)",
        unit="ms",
        lo=1.0,
        hi=60000.0,
    )
    wall_budgets: bool = _f(
        True,
        "stop A* and a replan at their wall-time budgets; off, only the work budgets (expansions, rounds, "
        "iterations) bound them, so a run depends on its seeds alone, not on the machine's load (ours)",
    )
    goal_tolerance_m: float = _f(
        0.5,
        "a waypoint counts as reached within this distance (the scenario's mission tolerance_m; ours)",
        unit="m",
        lo=0.01,
        hi=100.0,
    )
    replan_start_tolerance_m: float = _f(
        1.0,
        "replan from the current trajectory's state while odometry is this close to it, else from odometry (ours)",
        unit="m",
        lo=0.0,
        hi=100.0,
    )
    yaw_min_speed_m_s: float = _f(
        0.05, "below this horizontal speed the trajectory keeps its previous yaw (ours)", unit="m/s", lo=0.0, hi=5.0
    )


@dataclass
class MpcConfig:
    """The nonlinear MPC (eq. 20, Table 5)."""

    horizon_s: float = _f(1.0, "prediction horizon (Table 5)", unit="s", lo=0.05, hi=20.0)
    steps: int = _f(100, "shooting intervals over the horizon (Table 5)", lo=2, hi=400)
    q_diag: list[float] = _f(
        [200.0, 200.0, 300.0, 0.0, 0.0, 150.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        "state weights (x, y, z, phi, theta, psi, u, v, w, p, q, r) (Table 5)",
        lo=0.0,
        hi=1e6,
        length=12,
    )
    r_diag: list[float] = _f([0.008, 0.008, 0.001, 0.008], "input weights (Table 5)", lo=0.0, hi=1e6, length=4)
    u_min: list[float] = _f(
        [-100.0, -100.0, -200.0, -150.0], "input lower bounds, N and N m (Table 5)", lo=-1e4, hi=0.0, length=4
    )
    u_max: list[float] = _f(
        [150.0, 150.0, 200.0, 150.0], "input upper bounds, N and N m (Table 5)", lo=0.0, hi=1e4, length=4
    )
    qp_solver: QpSolver = _f(
        "hpipm", "QP solver of the SQP-RTI step (hpipm measured fastest: core/control/nmpc.py)", choices=QP_SOLVERS
    )
    codegen: bool = _f(
        True,
        "compile the RTI step to C with gcc at first use, cached per user; off or on failure: CasADi's interpreted "
        "functions",
    )
    max_failures: int = _f(5, "consecutive solver failures before holding position", lo=1, hi=1000)
    rate_hz: float = _f(20.0, "control rate (ours)", unit="Hz", lo=1.0, hi=500.0)


@dataclass
class EstimatorConfig:
    """The Kalman filter fusing odometry with DVL velocity and yaw (ours)."""

    enabled: bool = _f(False, "use the filter as the pose source (off = the paper's smoothed raw odometry)")
    process_accel_std_m_s2: float = _f(
        0.5,
        "process noise: random acceleration (the MPC accelerates the vehicle at up to ~4 m/s^2; 0.05 gated the DVL "
        "during steps)",
        unit="m/s^2",
        lo=1e-6,
        hi=100.0,
    )
    position_std_m: float = _f(0.25, "assumed odometry position noise", unit="m", lo=1e-4, hi=100.0)
    velocity_std_m_s: float = _f(0.02, "assumed DVL velocity noise", unit="m/s", lo=1e-5, hi=10.0)
    gate_chi2: float = _f(16.0, "Mahalanobis gate (chi-square, 2 dof)", lo=0.1, hi=1e4)
    depth_std_m: float = _f(0.05, "assumed depth sensor noise", unit="m", lo=1e-4, hi=100.0)
    yaw_std_deg: float = _f(1.0, "assumed compass noise", unit="deg", lo=1e-3, hi=90.0)
    gyro_std_deg_s: float = _f(0.5, "yaw-rate noise integrated into the yaw prediction", unit="deg/s", lo=1e-4, hi=90.0)
    reset_after_s: float = _f(
        2.0,
        "re-initialise a measured quantity (position, depth, yaw, velocity) once all its fixes for this long were "
        "gated (a real jump)",
        unit="s",
        lo=0.1,
        hi=1e4,
    )


@dataclass
class OdometryConfig:
    """The navigation the vehicle reports (in the simulator: how it is corrupted)."""

    rate_hz: float = _f(20.0, "odometry rate (ours)", unit="Hz", lo=0.5, hi=500.0)
    noise: OdometryNoise = _f(
        "white",
        "white: independent Gaussian on x, y per sample (the paper); drift: Gauss-Markov",
        choices=ODOMETRY_NOISES,
    )
    sigma_m: float = _f(0.0, "std of the x and y error (paper: 0, 0.25, 0.5 m)", unit="m", lo=0.0, hi=20.0)
    correlation_s: float = _f(30.0, "correlation time of the drift model", unit="s", lo=0.01, hi=1e5)
    dvl_sigma_m_s: float = _f(0.01, "std of the body velocity noise (DVL-like)", unit="m/s", lo=0.0, hi=5.0)
    # dead_reckoning: the reported position integrates the DVL's velocity, rotated by a heading
    # that itself drifts; all errors start at 0 when the run starts (the pilot sets the origin).
    # The defaults give about 1 % of the distance travelled over the pool mission (median final
    # error); see sim/odometry.py
    dr_scale_std: float = _f(
        0.01, "dead_reckoning: std of the per-run velocity scale factor error (0.01 = 1 %)", lo=0.0, hi=0.5
    )
    dr_bias_std_m_s: float = _f(
        0.008,
        "dead_reckoning: stationary std of the slowly varying velocity bias (Gauss-Markov, per body axis)",
        unit="m/s",
        lo=0.0,
        hi=1.0,
    )
    dr_bias_correlation_s: float = _f(
        120.0, "dead_reckoning: correlation time of the velocity bias", unit="s", lo=0.1, hi=1e6
    )
    dr_heading_walk_deg_rt_s: float = _f(
        0.1,
        "dead_reckoning: heading error random walk (deg per square root of a second; starts at 0)",
        unit="deg/sqrt(s)",
        lo=0.0,
        hi=10.0,
    )


@dataclass
class RovConfig:
    """The ROV (Table 3) and the hydrodynamic coefficients the paper does not publish.

    Damping and added mass are our estimates for a 0.61 x 0.73 x 0.55 m open-frame box: quadratic
    drag 0.5 rho Cd A with Cd ~ 1.0 for a bluff open frame (Hoerner, Fluid-Dynamic Drag, ch. 3) on
    each face area; linear terms and added mass scaled from the BlueROV2 Heavy identification of
    von Benzon et al. (JMSE 2022, 10, 1898) by face area and volume. See core/control/rov_model.py.
    """

    mass_kg: float = _f(68.0, "dry mass (Table 3)", unit="kg", lo=0.1, hi=10000.0)
    length_m: float = _f(0.61, "hull length (Table 3)", unit="m", lo=0.05, hi=20.0)
    width_m: float = _f(0.73, "hull width (Table 3)", unit="m", lo=0.05, hi=20.0)
    height_m: float = _f(0.55, "hull height (Table 3)", unit="m", lo=0.05, hi=20.0)
    net_buoyancy_kg: float = _f(0.20, "buoyancy minus weight, as a mass (Table 3)", unit="kg", lo=-100.0, hi=100.0)
    gravity_m_s2: float = _f(9.81, "g (Table 3)", unit="m/s^2", lo=9.7, hi=9.9)
    water_density_kg_m3: float = _f(1025.0, "sea water density", unit="kg/m^3", lo=990.0, hi=1050.0)
    cg_m: list[float] = _f(
        [0.0, 0.0, -0.06],
        "centre of gravity in B (below the centre of buoyancy, for passive roll/pitch stability)",
        unit="m",
        lo=-1.0,
        hi=1.0,
        length=3,
    )
    cb_m: list[float] = _f([0.0, 0.0, 0.0], "centre of buoyancy in B", unit="m", lo=-1.0, hi=1.0, length=3)
    added_mass: list[float] = _f(
        [22.0, 38.0, 55.0, 2.0, 2.0, 2.0],
        "added mass -X_udot, -Y_vdot, -Z_wdot [kg], -K_pdot, -M_qdot, -N_rdot [kg m^2]",
        lo=0.0,
        hi=1e4,
        length=6,
    )
    linear_damping: list[float] = _f(
        [25.0, 30.0, 40.0, 8.0, 8.0, 6.0],
        "linear damping -X_u, -Y_v, -Z_w [N s/m], -K_p, -M_q, -N_r [N m s/rad]",
        lo=0.0,
        hi=1e5,
        length=6,
    )
    quadratic_damping: list[float] = _f(
        [205.0, 172.0, 228.0, 10.0, 10.0, 8.0],
        "quadratic damping -X_uu, -Y_vv, -Z_ww [N s^2/m^2], -K_pp, -M_qq, -N_rr [N m s^2/rad^2]",
        lo=0.0,
        hi=1e6,
        length=6,
    )
    thruster_max_n: float = _f(120.0, "per-thruster saturation, both directions (ours)", unit="N", lo=1.0, hi=10000.0)


@dataclass
class AutonomyConfig:
    """The composition of the stages and its failsafes (ArduSub's pilot-input and GCS timeouts
    are the model: each trips on its own cause, raises an event with its reason and clears when
    the cause clears)."""

    sonar_timeout_s: float = _f(
        3.0, "no sonar frame for this long: stop forward motion and hold position", unit="s", lo=0.1, hi=600.0
    )
    odometry_timeout_s: float = _f(1.0, "no odometry for this long: thrusters neutral", unit="s", lo=0.05, hi=600.0)
    map_rebuild_s: float = _f(
        10.0,
        "bring the planner's occupancy back in line with the filtered cloud this often (the filter also removes "
        "points; only what changed is recomputed)",
        unit="s",
        lo=0.5,
        hi=3600.0,
    )


@dataclass
class RegistrationConfig:
    """Scan-to-map registration (ours; the paper's future work): each completed tilt sweep is
    registered against the map built before it, and the correction of the horizontal position
    and heading (what dead reckoning drifts in; depth and attitude are measured absolutely) is
    fused into the navigation frame. See core/perception/registration.py."""

    enabled: bool = _f(False, "register each tilt sweep against the map and correct the pose with it")
    voxel_m: float = _f(
        0.15, "voxel size the scan and the map are thinned to before matching", unit="m", lo=0.02, hi=2.0
    )
    max_correspondence_m: float = _f(
        0.5, "a scan point farther than this from the map has no match", unit="m", lo=0.05, hi=5.0
    )
    vertical_scale: float = _f(
        1.0,
        "scan points are paired with map points with vertical distances multiplied by this (< 1: a point on a "
        "vertical wall, pier or pillar is paired with the same surface seen at another depth)",
        lo=0.01,
        hi=1.0,
    )
    max_iterations: int = _f(20, "Gauss-Newton iterations of the point-to-plane match", lo=1, hi=200)
    gate_m: float = _f(
        0.5,
        "refuse a registration that moves the pose by more than this from where odometry has it",
        unit="m",
        lo=0.01,
        hi=20.0,
    )
    gate_deg: float = _f(
        5.0, "refuse a registration that turns the heading by more than this", unit="deg", lo=0.1, hi=90.0
    )
    gate_sigmas: float = _f(
        3.0,
        "the gates widen by this many standard deviations of the correction's own uncertainty (gate_m by the "
        "position's, gate_deg by the heading's), and the match searches that much farther (coarse to fine)",
        lo=0.0,
        hi=20.0,
    )
    gate_chi2: float = _f(
        16.0,
        "refuse a registration whose step is this unlikely given the drift assumed since the last one and the "
        "match's own information (Mahalanobis distance squared; 16 = a 0.1 % tail over 3 dof)",
        lo=0.1,
        hi=1e6,
    )
    min_fitness: float = _f(
        0.5,
        "refuse a registration matching fewer than this share of the scan's points over the map's ground (an "
        "anchor within twice max_correspondence_m; the rest is new ground and counts neither way)",
        lo=0.0,
        hi=1.0,
    )
    min_scan_points: int = _f(100, "a sweep with fewer points (after thinning) is not registered", lo=3, hi=1000000)
    min_map_points: int = _f(300, "no registration until the map has this many points (thinned)", lo=3, hi=10000000)
    min_eigenvalue: float = _f(
        0.05,
        "a direction is constrained when the information per matched point along it is at least this "
        "(1 = every point's normal along it; heading scaled by the scan's radius)",
        lo=1e-6,
        hi=1.0,
    )
    min_std_m: float = _f(
        0.05,
        "the error a registration claims is at least this along each direction it constrains (heading in metres "
        "at the scan's radius): anchors laid with some drift and the sonar's viewpoint bias do not average away",
        unit="m",
        lo=0.0,
        hi=1.0,
    )
    drift_m_rt_m: float = _f(
        0.05,
        "how fast the odometry frame is assumed to drift with the distance travelled: a random walk, this std "
        "after 1 m (0.05: 0.35 m after 50 m)",
        unit="m/sqrt(m)",
        lo=1e-5,
        hi=1.0,
    )
    drift_m_rt_s: float = _f(
        0.0,
        "and with time, even at rest (a DVL's velocity bias): this std after 1 s, e.g. 0.01: 0.1 m after 100 s "
        "(0 by default: with 0.01 and looser priors, fewer pool missions were flown)",
        unit="m/sqrt(s)",
        lo=0.0,
        hi=1.0,
    )
    heading_drift_deg_rt_m: float = _f(
        0.05,
        "the heading's assumed drift, a random walk over the distance: std after 1 m",
        unit="deg/sqrt(m)",
        lo=1e-5,
        hi=10.0,
    )
    heading_drift_deg_rt_s: float = _f(
        0.1,
        "and with time, even at rest (a heading reference's walk): this std after 1 s (0.1: 1 deg after 100 s, the "
        "dead-reckoning model's heading walk)",
        unit="deg/sqrt(s)",
        lo=0.0,
        hi=10.0,
    )
    drift_rate_std_m_s: float = _f(
        0.008,
        "the odometry's velocity bias the correction follows between registrations (a drift-rate state, in the "
        "vehicle's axes, Gauss-Markov from 0 at the origin): its stationary std (0.008: the dead-reckoning "
        "model's DVL bias); 0 = no rate",
        unit="m/s",
        lo=0.0,
        hi=1.0,
    )
    drift_rate_correlation_s: float = _f(120.0, "the correlation time of that drift rate", unit="s", lo=0.1, hi=1e6)
    anchor_sigma_m: float = _f(
        0.1,
        "a refused sweep's points (they disagree with the anchors) become anchors only while the position is "
        "known to this std (at the start); any other sweep's do (a new place has no other reference)",
        unit="m",
        lo=0.0,
        hi=100.0,
    )


EstopAction = Literal["neutral_then_disarm", "neutral"]
ESTOP_ACTIONS: tuple[EstopAction, ...] = get_args(EstopAction)


@dataclass
class LiveConfig:
    """The link to a live vehicle: ArduSub over MAVLink and an Oculus sonar over its network
    protocol (:mod:`core.io.live`). The MAVLink ids and the stick scaling are ArduSub's; the
    full-stick forces are the vehicle's calibration (defaults: the simulated vehicle's six
    thrusters at ``rov.thruster_max_n``, which is what ``tiltscan emulate`` delivers)."""

    vehicle_system_id: int = _f(1, "the autopilot's MAVLink system id (SYSID_THISMAV)", lo=1, hi=255)
    vehicle_component_id: int = _f(1, "the autopilot's MAVLink component id", lo=0, hi=255)
    gcs_system_id: int = _f(
        255,
        "our MAVLink system id; ArduSub takes MANUAL_CONTROL only from SYSID_MYGCS / MAV_GCS_SYSID (default 255)",
        lo=1,
        hi=255,
    )
    gcs_component_id: int = _f(190, "our MAVLink component id (MAV_COMP_ID_MISSIONPLANNER)", lo=0, hi=255)
    pilot_gain: float = _f(
        0.5,
        "the vehicle's pilot gain until it reports its own (NAMED_VALUE_FLOAT PilotGain; JS_GAIN_DEFAULT 0.5)",
        lo=0.1,
        hi=1.0,
    )
    full_stick_force: list[float] = _f(
        [339.4, 339.4, 240.0, 141.1],
        "generalised force at full stick and pilot gain 1: surge N, sway N, heave N, yaw N m (the vehicle's "
        "calibration; defaults: the simulated vehicle's six thrusters at 120 N)",
        lo=1.0,
        hi=1e5,
        length=4,
    )
    manual_control_hz: float = _f(
        25.0, "MANUAL_CONTROL rate, sent all the time (neutral when autonomy is off)", unit="Hz", lo=20.0, hi=100.0
    )
    telemetry_hz: float = _f(
        20.0,
        "rate asked of ATTITUDE and LOCAL_POSITION_NED (MAV_CMD_SET_MESSAGE_INTERVAL)",
        unit="Hz",
        lo=1.0,
        hi=100.0,
    )
    heartbeat_timeout_s: float = _f(
        2.0, "no vehicle HEARTBEAT for this long: autonomy disengages", unit="s", lo=0.5, hi=60.0
    )
    sonar_timeout_s: float = _f(1.5, "no sonar ping for this long: autonomy disengages", unit="s", lo=0.2, hi=60.0)
    tilt_command_hz: float = _f(
        10.0,
        "rate of the mount pitch setpoints (MAV_CMD_DO_MOUNT_CONTROL) that sweep the head",
        unit="Hz",
        lo=1.0,
        hi=50.0,
    )
    estop: EstopAction = _f(
        "neutral_then_disarm",
        "the e-stop: neutral sticks at once, then disarm (or neutral only)",
        choices=ESTOP_ACTIONS,
    )
    estop_disarm_after_s: float = _f(0.5, "neutral this long before the e-stop disarms", unit="s", lo=0.0, hi=10.0)
    reconnect_min_s: float = _f(
        0.2, "first wait before the sonar's TCP stream is dialled again", unit="s", lo=0.01, hi=10.0
    )
    reconnect_max_s: float = _f(
        2.0, "longest wait between reconnection attempts (the wait doubles)", unit="s", lo=0.05, hi=60.0
    )
    oculus_master_mode: int = _f(1, "Oculus frequency mode: 1 = 750 kHz wide, 2 = 1.2 MHz narrow", lo=1, hi=2)
    oculus_ping_rate: int = _f(
        0, "Oculus pingRate code: 0 = 10 Hz, 1 = 15, 2 = 40, 3 = 5, 4 = 2, 5 = standby", lo=0, hi=5
    )
    oculus_gain_pct: float = _f(50.0, "Oculus receiver gain", unit="%", lo=0.0, hi=100.0)
    oculus_gamma: int = _f(127, "Oculus gammaCorrection byte", lo=0, hi=255)
    oculus_status_port: int = _f(
        52102,
        "UDP port of the sonar's status broadcast to listen on (its part number and address; 0: off)",
        lo=0,
        hi=65535,
    )


@dataclass
class SimConfig:
    """The simulator itself."""

    physics_hz: float = _f(200.0, "rigid-body integration rate", unit="Hz", lo=50.0, hi=5000.0)
    collision_hz: float = _f(50.0, "rate of hull collision checks", unit="Hz", lo=1.0, hi=1000.0)
    current_m_s: list[float] = _f([0.0, 0.0, 0.0], "constant water current in W", unit="m/s", lo=-5.0, hi=5.0, length=3)
    force_noise_n: float = _f(0.0, "std of a random disturbance force per axis, held 1 s", unit="N", lo=0.0, hi=1000.0)
    seed: int = _f(0, "seed of every random process of the simulator", lo=0, hi=2**63 - 1)


SECTIONS: dict[str, type] = {
    "sonar": SonarConfig,
    "pantilt": PanTiltConfig,
    "raycast": RaycastConfig,
    "frontier": FrontierConfig,
    "flare": FlareConfig,
    "sync": SyncConfig,
    "mapping": MappingConfig,
    "planner": PlannerConfig,
    "mpc": MpcConfig,
    "estimator": EstimatorConfig,
    "registration": RegistrationConfig,
    "odometry": OdometryConfig,
    "rov": RovConfig,
    "autonomy": AutonomyConfig,
    "live": LiveConfig,
    "sim": SimConfig,
}


def _check_value(where: str, f: dataclasses.Field[Any], value: Any) -> Any:
    """Type- and range-check one value against its field; return it normalised (ints to floats...)."""
    meta = f.metadata
    if f.default is not dataclasses.MISSING:
        default = f.default
    else:
        assert f.default_factory is not dataclasses.MISSING, f"{where}: every config field has a default"
        default = f.default_factory()
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        if meta["choices"] and value not in meta["choices"]:
            raise ConfigError(f"{where}: must be one of {list(meta['choices'])}, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list of {meta['length']} numbers, got {value!r}")
        if meta["length"] is not None and len(value) != meta["length"]:
            raise ConfigError(f"{where}: expected {meta['length']} numbers, got {len(value)}")
        return [_check_number(f"{where}[{i}]", meta, v, float) for i, v in enumerate(value)]
    kind = int if isinstance(default, int) else float
    return _check_number(where, meta, value, kind)


def _check_number(where: str, meta: Mapping[str, Any], value: object, kind: type) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if kind is int:
        if int(value) != value:
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
    if meta["lo"] is not None and value < meta["lo"]:
        raise ConfigError(f"{where}: must be >= {meta['lo']}, got {value}")
    if meta["hi"] is not None and value > meta["hi"]:
        raise ConfigError(f"{where}: must be <= {meta['hi']}, got {value}")
    return value


@dataclass
class Config:
    """All sections. Build with defaults, then override from TOML, a scenario or the console."""

    sonar: SonarConfig = field(default_factory=SonarConfig)
    pantilt: PanTiltConfig = field(default_factory=PanTiltConfig)
    raycast: RaycastConfig = field(default_factory=RaycastConfig)
    frontier: FrontierConfig = field(default_factory=FrontierConfig)
    flare: FlareConfig = field(default_factory=FlareConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    rov: RovConfig = field(default_factory=RovConfig)
    autonomy: AutonomyConfig = field(default_factory=AutonomyConfig)
    live: LiveConfig = field(default_factory=LiveConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def validate(self) -> Config:
        """Check every field's type and bounds and the cross-field rules; raise ConfigError naming
        the first bad ``section.field``. Returns self, so ``Config().validate()`` chains."""
        for section in SECTIONS:
            obj = getattr(self, section)
            for f in dataclasses.fields(obj):
                setattr(obj, f.name, _check_value(f"{section}.{f.name}", f, getattr(obj, f.name)))
        p = self.pantilt
        if p.sweep_min_deg > p.sweep_max_deg:
            raise ConfigError(
                f"pantilt.sweep_min_deg: must be <= sweep_max_deg ({p.sweep_min_deg} > {p.sweep_max_deg})"
            )
        if p.mech_min_deg >= p.mech_max_deg:
            raise ConfigError(f"pantilt.mech_min_deg: must be < mech_max_deg ({p.mech_min_deg} >= {p.mech_max_deg})")
        if self.sonar.range_min_m >= self.sonar.range_m:
            raise ConfigError(
                f"sonar.range_min_m: must be < sonar.range_m ({self.sonar.range_min_m} >= {self.sonar.range_m})"
            )
        fr = self.frontier
        if fr.angle_min_deg > fr.angle_max_deg:
            raise ConfigError(
                f"frontier.angle_min_deg: must be <= angle_max_deg ({fr.angle_min_deg} > {fr.angle_max_deg})"
            )
        if fr.consistency_beams and fr.consistency_min > 2 * fr.consistency_beams:
            raise ConfigError(
                f"frontier.consistency_min: must be <= 2 x consistency_beams ({fr.consistency_min} > "
                f"{2 * fr.consistency_beams})"
            )
        if fr.smoothing_kernel_px % 2 == 0:
            raise ConfigError(f"frontier.smoothing_kernel_px: must be odd, got {fr.smoothing_kernel_px}")
        for i, (lo, hi) in enumerate(zip(self.mpc.u_min, self.mpc.u_max, strict=True)):
            if lo >= hi:
                raise ConfigError(f"mpc.u_min[{i}]: must be < mpc.u_max[{i}] ({lo} >= {hi})")
        return self

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {section: dataclasses.asdict(getattr(self, section)) for section in SECTIONS}

    def copy(self) -> Config:
        return Config.from_dict(self.to_dict())

    def updated(self, overrides: dict[str, dict[str, Any]], *, source: str = "overrides") -> Config:
        """A validated copy with ``{section: {field: value}}`` applied; unknown names are errors
        that name ``source``, the section and the key."""
        data = self.to_dict()
        for section, values in overrides.items():
            if section not in SECTIONS:
                raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(SECTIONS)})")
            if not isinstance(values, dict):
                raise ConfigError(f"{source}: [{section}] must be a table, got {values!r}")
            known = {f.name for f in dataclasses.fields(SECTIONS[section])}
            for key, value in values.items():
                if key not in known:
                    raise ConfigError(f"{source}: [{section}] unknown key '{key}' (known: {', '.join(sorted(known))})")
                data[section][key] = value
        try:
            return Config.from_dict(data)
        except ConfigError as exc:
            message = str(exc)  # a field's own check names it: "section.field: ..."
            raise ConfigError(message if message.startswith(f"{source}:") else f"{source}: {message}") from None

    def set(self, path: str, value: Any) -> Config:
        """A validated copy with one ``"section.field"`` changed (what a console control does)."""
        section, _, key = path.partition(".")
        return self.updated({section: {key: value}}, source=path)

    @classmethod
    def from_dict(cls, data: dict[str, dict[str, Any]]) -> Config:
        unknown = set(data) - set(SECTIONS)
        if unknown:
            raise ConfigError(f"unknown section [{sorted(unknown)[0]}] (known: {', '.join(SECTIONS)})")
        sections = {}
        for name, kind in SECTIONS.items():
            values = dict(data.get(name, {}))
            known = {f.name for f in dataclasses.fields(kind)}
            bad = set(values) - known
            if bad:
                raise ConfigError(f"[{name}] unknown key '{sorted(bad)[0]}' (known: {', '.join(sorted(known))})")
            sections[name] = kind(**values)
        return cls(**sections).validate()

    @staticmethod
    def describe(path: str) -> dict[str, Any]:
        """The metadata of ``"section.field"``: doc, unit, lo, hi, choices, length."""
        section, _, key = path.partition(".")
        if section not in SECTIONS:
            raise ConfigError(f"{path}: unknown section '{section}'")
        for f in dataclasses.fields(SECTIONS[section]):
            if f.name == key:
                return dict(f.metadata)
        raise ConfigError(f"{path}: unknown field '{key}' in [{section}]")


def load_config(path: str | Path) -> Config:
    """Read a TOML file of ``[section] field = value`` overrides on top of the defaults."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return Config().updated(data, source=str(path))


def save_config(config: Config, path: str | Path) -> None:
    """Write every field of every section as TOML; :func:`load_config` reads it back equal."""
    config.validate()
    Path(path).write_text(tomli_w.dumps(config.to_dict()), encoding="utf-8")
