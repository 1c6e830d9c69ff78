"""Recording every message to MCAP, and reading recordings back, whole or damaged.

A recording is one MCAP file: chunked, each chunk compressed (zstd by default, or lz4) with a
CRC-32 of its uncompressed content, plus a CRC of the whole data section, message indexes and a
summary at the end. Every message is JSON (MCAP message encoding ``json``, schema encoding
``jsonschema``). Where one of Foxglove's well-known schemas fits, the channel uses it under its
well-known name, so Foxglove Studio shows the file as it is: the sonar fan as an image, the map as
a point cloud, the vehicle's pose as a transform, the plan and the MPC's prediction as lines.
Everything the autonomy needs to run again from the file is also stored losslessly (images as
PNG, floats as JSON numbers, which round-trip float64 exactly), so a replay sees bit-identical
inputs.

Topics (``TOPICS`` lists them with their schema names):

=========================  ==========================  =============================================
topic                      schema                      content
=========================  ==========================  =============================================
/sonar/image               foxglove.CompressedImage    the fan image, PNG (lossless)
/sonar/frame               tiltscan.SonarFrame         exact time, frame id, spec id, polar PNG
/sonar/spec                tiltscan.SonarSpec          the geometry, written when it changes
/odometry                  tiltscan.Odometry           pose and body twist, exact
/tf                        foxglove.FrameTransform     world -> base_link, for display
/tilt                      tiltscan.TiltAngle          the head's measured angle
/vehicle/events            tiltscan.VehicleEvent       collisions, link losses, ...
/command/thrust            tiltscan.ThrustCommand      u (4,) and the six thruster forces
/command/tilt              tiltscan.TiltCommand        what the head was told to do
/map/cloud_delta           foxglove.PointCloud         points the map gained in one step
/map/cloud                 foxglove.PointCloud         a whole-map snapshot
/planner/trajectory        tiltscan.Trajectory         the B-spline, exact
/viz/trajectory            foxglove.SceneUpdate        the same, sampled as a LinePrimitive
/mpc/prediction            tiltscan.MpcPrediction      the NMPC's (N+1, 12) predicted states
/viz/prediction            foxglove.SceneUpdate        its positions as a LinePrimitive
/autonomy/events           tiltscan.AutonomyEvent      failsafes, planner events, rejections
/autonomy/timings          tiltscan.StageTimings       per-stage wall times of one step
/config                    tiltscan.Config             the whole configuration, on every change
/mission                   tiltscan.Mission            waypoints or a hold point
=========================  ==========================  =============================================

Point clouds are packed little-endian, 21 bytes a point: x, y, z float32 at offsets 0, 4, 8,
the time seen float64 (field ``t_s``) at 12 and the intensity uint8 at 20.

Writer API (stable; the console's record toggle uses it too)::

    with Recorder("run.mcap", compression="zstd") as rec:
        rec.write_config(config, t_s=0.0)
        rec.write(Mission(0.0, waypoints_m=wps))
        rec.write(message)        # SonarFrame, Odometry, TiltAngle, VehicleEvent, ThrustCommand,
                                  # TiltCommand, Mission, ConfigChange, MpcPrediction, StageTimings
        rec.write_step(out)       # a core.types.StepOutput
        rec.write_cloud(cloud, t_s=t, snapshot=True)

Durability: the recorder closes a chunk and hands it to the operating system at least every
``flush_interval_s`` of recorded time or ``chunk_bytes`` of messages, so a process killed at any
moment (kill -9) leaves a file whose every closed chunk is readable. :func:`scan` reads any MCAP
file front to back without needing its summary, checks every CRC, and stops at the first damage
with the byte offset where it lies; :func:`check_recording` reports it.
"""

from __future__ import annotations

import base64
import json
import math
import os
import queue
import struct
import threading
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from core.types import (
    Cloud,
    ConfigChange,
    Message,
    Mission,
    MpcPrediction,
    Odometry,
    Pose,
    SonarFrame,
    SonarSpec,
    StageTimings,
    StepOutput,
    ThrustCommand,
    TiltAngle,
    TiltCommand,
    Trajectory,
    Twist,
    VehicleEvent,
    AutonomyEvent,
)

__all__ = [
    "Recorder",
    "RecordingError",
    "RecordedMessage",
    "ScanReport",
    "TOPICS",
    "COMPRESSIONS",
    "scan",
    "read_recording",
    "check_recording",
    "encode_cloud",
    "decode_cloud",
]

COMPRESSIONS = ("zstd", "lz4", "none")
MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = "tiltscan"
FORMAT_VERSION = 1


class RecordingError(ValueError):
    """A recording could not be written or read; ``offset`` is the byte offset of the damage
    (None when the problem is not at a place in the file)."""

    def __init__(self, message: str, *, offset: int | None = None):
        super().__init__(message)
        self.offset = offset


# ------------------------------------------------------------------------------ JSON schemas
# Written for this project from the field lists Foxglove documents for its well-known schemas
# (JSON encoding: bytes as base64 strings, times as {sec, nsec}).

def _obj(props: dict, required=None, title: str | None = None) -> dict:
    out = {"type": "object", "properties": props}
    if title:
        out["title"] = title
    if required:
        out["required"] = list(required)
    return out


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_B64 = {"type": "string", "contentEncoding": "base64"}
_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
             ["sec", "nsec"], "time")
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, ["x", "y", "z"], "foxglove.Vector3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, ["x", "y", "z", "w"], "foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, ["position", "orientation"], "foxglove.Pose")
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, ["r", "g", "b", "a"], "foxglove.Color")
_NUMS = {"type": "array", "items": _NUM}
_NULLABLE_NUMS = {"type": ["array", "null"], "items": _NUMS}


def _arr(items) -> dict:
    return {"type": "array", "items": items}


_LINE = _obj({
    "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL,
    "points": _arr(_obj({"x": _NUM, "y": _NUM, "z": _NUM}, ["x", "y", "z"], "foxglove.Point3")),
    "color": _COLOR, "colors": _arr(_COLOR), "indices": _arr(_INT),
}, title="foxglove.LinePrimitive")

SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": _obj({"timestamp": _TIME, "frame_id": _STR, "data": _B64, "format": _STR},
                                     ["timestamp", "frame_id", "data", "format"]),
    "foxglove.FrameTransform": _obj({"timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
                                     "translation": _VEC3, "rotation": _QUAT}),
    "foxglove.PointCloud": _obj({
        "timestamp": _TIME, "frame_id": _STR, "pose": _POSE, "point_stride": _INT,
        "fields": _arr(_obj({"name": _STR, "offset": _INT,
                             "type": {"type": "integer", "description": "1 UINT8 ... 7 FLOAT32, 8 FLOAT64"}},
                            ["name", "offset", "type"], "foxglove.PackedElementField")),
        "data": _B64,
    }),
    "foxglove.SceneUpdate": _obj({
        "deletions": _arr(_obj({"timestamp": _TIME, "type": _INT, "id": _STR})),
        "entities": _arr(_obj({"timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _TIME,
                               "frame_locked": _BOOL, "metadata": _arr(_obj({"key": _STR, "value": _STR})),
                               "lines": _arr(_LINE)}, title="foxglove.SceneEntity")),
    }),
    "tiltscan.SonarSpec": _obj({
        "spec_id": _INT, "range_max_m": _NUM, "range_min_m": _NUM, "hfov_rad": _NUM, "vfov_rad": _NUM,
        "n_beams": _INT, "n_bins": _INT, "beam_width_rad": _NUM, "sound_speed_m_s": _NUM, "bearings_rad": _NUMS,
    }),
    "tiltscan.SonarFrame": _obj({"t_s": _NUM, "frame_id": _INT, "spec_id": _INT,
                                 "polar_png": {"type": ["string", "null"], "contentEncoding": "base64"}},
                                ["t_s", "frame_id", "spec_id"]),
    "tiltscan.Odometry": _obj({"t_s": _NUM, "position_m": _NUMS, "quaternion_wxyz": _NUMS, "linear_m_s": _NUMS,
                               "angular_rad_s": _NUMS}),
    "tiltscan.TiltAngle": _obj({"t_s": _NUM, "angle_rad": _NUM}),
    "tiltscan.VehicleEvent": _obj({"t_s": _NUM, "kind": _STR, "detail": _STR}),
    "tiltscan.ThrustCommand": _obj({"t_s": _NUM, "u": _NUMS, "thrusts_n": _NUMS}),
    "tiltscan.TiltCommand": _obj({"t_s": _NUM, "mode": _STR, "min_rad": _NUM, "max_rad": _NUM, "rate_rad_s": _NUM,
                                  "target_rad": _NUM}),
    "tiltscan.Trajectory": _obj({"t_s": _NUM, "control_points_m": _arr(_NUMS), "dt_s": _NUM, "t0_s": _NUM,
                                 "yaw0_rad": _NUM, "yaw_min_speed_m_s": _NUM, "hold_reason": _STR}),
    "tiltscan.MpcPrediction": _obj({"t_s": _NUM, "rows": _INT, "states_f64": _B64}),
    "tiltscan.AutonomyEvent": _obj({"t_s": _NUM, "kind": _STR, "detail": _STR, "active": {"type": ["boolean", "null"]}}),
    "tiltscan.StageTimings": _obj({"t_s": _NUM, "timings_ms": {"type": "object", "additionalProperties": _NUM}}),
    "tiltscan.Config": _obj({"t_s": _NUM, "config": {"type": "object", "description": "section -> field -> value"}}),
    "tiltscan.Mission": _obj({"t_s": _NUM, "waypoints_m": _NULLABLE_NUMS, "hold_m": {"type": ["array", "null"], "items": _NUM},
                              "hold_yaw_rad": _NUM}),
}

TOPICS: dict[str, str] = {
    "/sonar/image": "foxglove.CompressedImage",
    "/sonar/frame": "tiltscan.SonarFrame",
    "/sonar/spec": "tiltscan.SonarSpec",
    "/odometry": "tiltscan.Odometry",
    "/tf": "foxglove.FrameTransform",
    "/tilt": "tiltscan.TiltAngle",
    "/vehicle/events": "tiltscan.VehicleEvent",
    "/command/thrust": "tiltscan.ThrustCommand",
    "/command/tilt": "tiltscan.TiltCommand",
    "/map/cloud_delta": "foxglove.PointCloud",
    "/map/cloud": "foxglove.PointCloud",
    "/planner/trajectory": "tiltscan.Trajectory",
    "/viz/trajectory": "foxglove.SceneUpdate",
    "/mpc/prediction": "tiltscan.MpcPrediction",
    "/viz/prediction": "foxglove.SceneUpdate",
    "/autonomy/events": "tiltscan.AutonomyEvent",
    "/autonomy/timings": "tiltscan.StageTimings",
    "/config": "tiltscan.Config",
    "/mission": "tiltscan.Mission",
}
"""Every topic a recording may hold, and its schema name."""

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
SONAR_FRAME = "sonar"

# ------------------------------------------------------------------------------ encoding


def _ns(t_s: float) -> int:
    """Seconds -> MCAP log time [ns] (clamped at 0: MCAP times are unsigned)."""
    return max(0, int(round(float(t_s) * 1e9)))


def _stamp(t_s: float) -> dict:
    ns = _ns(t_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


# Run-length deflate without PNG row filters: on speckled sonar images about 3x faster than
# OpenCV's default filtering and no larger (measured on simulated fans: 1.2 ms, 94 kB a frame).
_PNG_FAST = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def _png(image: np.ndarray, level: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, int(level), *_PNG_FAST])
    if not ok:
        raise RecordingError(f"PNG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def _unpng(data: bytes, what: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint8:
        raise RecordingError(f"{what}: not a single-channel 8-bit PNG")
    return image


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text, what: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{what}: not base64 ({exc})") from None


_CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t_s", "<f8"), ("intensity", "u1")])
_CLOUD_FIELDS = [{"name": "x", "offset": 0, "type": 7}, {"name": "y", "offset": 4, "type": 7},
                 {"name": "z", "offset": 8, "type": 7}, {"name": "t_s", "offset": 12, "type": 8},
                 {"name": "intensity", "offset": 20, "type": 1}]
_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def encode_cloud(cloud: Cloud, *, t_s: float) -> dict:
    """A ``Cloud`` as a foxglove.PointCloud JSON object (lossless, 21 bytes a point)."""
    packed = np.empty(len(cloud), _CLOUD_DTYPE)
    packed["x"], packed["y"], packed["z"] = cloud.points_m[:, 0], cloud.points_m[:, 1], cloud.points_m[:, 2]
    packed["t_s"] = cloud.t_s
    packed["intensity"] = cloud.intensity
    return {"timestamp": _stamp(t_s), "frame_id": WORLD_FRAME, "pose": _IDENTITY_POSE,
            "point_stride": _CLOUD_DTYPE.itemsize, "fields": _CLOUD_FIELDS, "data": _b64(packed.tobytes())}


def decode_cloud(obj: dict, *, what: str = "cloud") -> Cloud:
    """The inverse of :func:`encode_cloud`; any other layout is refused, naming the field."""
    if obj.get("point_stride") != _CLOUD_DTYPE.itemsize or obj.get("fields") != _CLOUD_FIELDS:
        raise RecordingError(f"{what}: point_stride/fields: not the x,y,z float32 + t_s float64 + intensity uint8 layout")
    data = _unb64(obj.get("data", ""), f"{what}.data")
    if len(data) % _CLOUD_DTYPE.itemsize:
        raise RecordingError(f"{what}.data: {len(data)} bytes is not a whole number of {_CLOUD_DTYPE.itemsize}-byte points")
    packed = np.frombuffer(data, _CLOUD_DTYPE)
    points = np.column_stack([packed["x"], packed["y"], packed["z"]]).astype(np.float32)
    return Cloud(points, packed["t_s"].astype(np.float64), packed["intensity"].copy())


def _spec_json(spec: SonarSpec, spec_id: int) -> dict:
    return {"spec_id": spec_id, "range_max_m": spec.range_max_m, "range_min_m": spec.range_min_m,
            "hfov_rad": spec.hfov_rad, "vfov_rad": spec.vfov_rad, "n_beams": spec.n_beams, "n_bins": spec.n_bins,
            "beam_width_rad": spec.beam_width_rad, "sound_speed_m_s": spec.sound_speed_m_s,
            "bearings_rad": spec.bearings_rad.tolist()}


def _line_entity(entity_id: str, t_s: float, points: np.ndarray, rgba) -> dict:
    r, g, b, a = rgba
    return {"deletions": [], "entities": [{
        "timestamp": _stamp(t_s), "frame_id": WORLD_FRAME, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": [],
        "lines": [{"type": 0, "pose": _IDENTITY_POSE, "thickness": 0.05, "scale_invariant": False,
                   "points": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in points],
                   "color": {"r": r, "g": g, "b": b, "a": a}, "colors": [], "indices": []}],
    }]}


def _list(a) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


class _Encoder:
    """Turns messages into (topic, log_time_ns, JSON object) items. Holds the sonar spec state."""

    def __init__(self, *, polar: bool, png_level: int, viz_interval_s: float):
        self.polar = polar
        self.png_level = png_level
        self.viz_interval_ns = int(viz_interval_s * 1e9)
        self._last_viz_ns: dict[str, int] = {}
        self._specs: list[SonarSpec] = []

    def _viz_due(self, topic: str, ns: int) -> bool:
        """Display-only topics are thinned to one message per ``viz_interval_s``."""
        last = self._last_viz_ns.get(topic)
        if last is not None and 0 <= ns - last < self.viz_interval_ns:
            return False
        self._last_viz_ns[topic] = ns
        return True

    def _spec_id(self, spec: SonarSpec, out: list, t_s: float) -> int:
        for i, known in enumerate(self._specs):
            if known is spec or known == spec:
                if i == len(self._specs) - 1:
                    return i
                break
        self._specs.append(spec)
        i = len(self._specs) - 1
        out.append(("/sonar/spec", _ns(t_s), _spec_json(spec, i)))
        return i

    def encode(self, m) -> list:
        out: list = []
        if isinstance(m, SonarFrame):
            spec_id = self._spec_id(m.spec, out, m.t_s)
            out.append(("/sonar/image", _ns(m.t_s), {"timestamp": _stamp(m.t_s), "frame_id": SONAR_FRAME,
                                                     "data": _b64(_png(m.image, self.png_level)), "format": "png"}))
            polar = _b64(_png(m.polar, self.png_level)) if (self.polar and m.polar is not None) else None
            out.append(("/sonar/frame", _ns(m.t_s), {"t_s": m.t_s, "frame_id": m.frame_id, "spec_id": spec_id,
                                                     "polar_png": polar}))
        elif isinstance(m, Odometry):
            p, q = m.pose.position_m, m.pose.quaternion_wxyz
            out.append(("/odometry", _ns(m.t_s), {"t_s": m.t_s, "position_m": _list(p), "quaternion_wxyz": _list(q),
                                                  "linear_m_s": _list(m.twist.linear_m_s),
                                                  "angular_rad_s": _list(m.twist.angular_rad_s)}))
            out.append(("/tf", _ns(m.t_s), {
                "timestamp": _stamp(m.t_s), "parent_frame_id": WORLD_FRAME, "child_frame_id": BASE_FRAME,
                "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                "rotation": {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}}))
        elif isinstance(m, TiltAngle):
            out.append(("/tilt", _ns(m.t_s), {"t_s": m.t_s, "angle_rad": m.angle_rad}))
        elif isinstance(m, VehicleEvent):
            out.append(("/vehicle/events", _ns(m.t_s), {"t_s": m.t_s, "kind": m.kind, "detail": m.detail}))
        elif isinstance(m, ThrustCommand):
            out.append(("/command/thrust", _ns(m.t_s), {"t_s": m.t_s, "u": _list(m.u), "thrusts_n": _list(m.thrusts_n)}))
        elif isinstance(m, TiltCommand):
            out.append(("/command/tilt", _ns(m.t_s), {"t_s": m.t_s, "mode": m.mode, "min_rad": m.min_rad,
                                                      "max_rad": m.max_rad, "rate_rad_s": m.rate_rad_s,
                                                      "target_rad": m.target_rad}))
        elif isinstance(m, Mission):
            out.append(("/mission", _ns(m.t_s), {
                "t_s": m.t_s, "waypoints_m": None if m.waypoints_m is None else _list(m.waypoints_m),
                "hold_m": None if m.hold_m is None else _list(m.hold_m), "hold_yaw_rad": m.hold_yaw_rad}))
        elif isinstance(m, ConfigChange):
            out.append(("/config", _ns(m.t_s), {"t_s": m.t_s, "config": m.config.to_dict()}))
        elif isinstance(m, MpcPrediction):
            states = np.ascontiguousarray(m.states, dtype="<f8")
            out.append(("/mpc/prediction", _ns(m.t_s), {"t_s": m.t_s, "rows": int(states.shape[0]),
                                                        "states_f64": _b64(states.tobytes())}))
            if self._viz_due("/viz/prediction", _ns(m.t_s)):
                out.append(("/viz/prediction", _ns(m.t_s), _line_entity("mpc_prediction", m.t_s, states[:, 0:3],
                                                                        (1.0, 0.6, 0.0, 1.0))))
        elif isinstance(m, StageTimings):
            out.append(("/autonomy/timings", _ns(m.t_s), {"t_s": m.t_s, "timings_ms": m.timings_ms}))
        elif isinstance(m, AutonomyEvent):
            out.append(("/autonomy/events", _ns(m.t_s), {"t_s": m.t_s, "kind": m.kind, "detail": m.detail,
                                                         "active": m.active}))
        elif isinstance(m, tuple) and len(m) == 3 and m[0] in ("trajectory", "cloud_delta", "cloud"):
            kind, t_s, value = m
            if kind == "trajectory":
                tr: Trajectory = value
                out.append(("/planner/trajectory", _ns(t_s), {
                    "t_s": t_s, "control_points_m": tr.control_points_m.tolist(), "dt_s": tr.dt_s, "t0_s": tr.t0_s,
                    "yaw0_rad": tr.yaw0_rad, "yaw_min_speed_m_s": tr.yaw_min_speed_m_s, "hold_reason": tr.hold_reason}))
                samples = tr.sample_many(tr.t0_s + np.linspace(0.0, tr.duration_s, 8 * (tr.control_points_m.shape[0] - 3) + 1))[0]
                out.append(("/viz/trajectory", _ns(t_s), _line_entity("trajectory", t_s, samples, (0.1, 0.8, 0.2, 1.0))))
            else:
                out.append(("/map/cloud" if kind == "cloud" else "/map/cloud_delta", _ns(t_s), encode_cloud(value, t_s=t_s)))
        else:
            raise RecordingError(f"message: cannot record a {type(m).__name__}")
        return out


# ------------------------------------------------------------------------------ the writer


class Recorder:
    """Writes every message it is given to an MCAP file at ``path``.

    ``compression`` is one of :data:`COMPRESSIONS`. A chunk is closed and written through to the
    operating system when it holds ``chunk_bytes`` of messages or spans ``flush_interval_s`` of
    recorded time, whichever comes first; ``fsync=True`` also forces each to the disk. With
    ``polar`` the raw polar image of each sonar frame is kept too (PNG, beside the fan).
    ``png_level`` is the PNG (zlib) effort, 0..9. The display-only copy of the MPC prediction
    (/viz/prediction) is written at most once per ``viz_interval_s`` (the exact prediction on
    /mpc/prediction at every control tick). With ``threaded`` (the default) encoding and
    writing run on a background thread, so a caller's loop only pays for handing the message
    over; an error there is raised by the next call.

    Use as a context manager, or call :meth:`close`: only a closed file has its summary (the
    chunks written before are readable either way).
    """

    def __init__(self, path, *, compression: str = "zstd", chunk_bytes: int = 1 << 20, flush_interval_s: float = 1.0,
                 polar: bool = False, png_level: int = 1, threaded: bool = True, fsync: bool = False,
                 viz_interval_s: float = 0.2):
        from mcap.writer import CompressionType, Writer

        if compression not in COMPRESSIONS:
            raise ValueError(f"compression: must be one of {COMPRESSIONS}, got {compression!r}")
        if isinstance(chunk_bytes, bool) or not isinstance(chunk_bytes, int) or chunk_bytes < 1024:
            raise ValueError(f"chunk_bytes: must be an integer >= 1024, got {chunk_bytes!r}")
        if not (isinstance(flush_interval_s, (int, float)) and math.isfinite(flush_interval_s) and flush_interval_s > 0):
            raise ValueError(f"flush_interval_s: must be a finite number > 0 [s], got {flush_interval_s!r}")
        if isinstance(png_level, bool) or not isinstance(png_level, int) or not 0 <= png_level <= 9:
            raise ValueError(f"png_level: must be an integer 0..9, got {png_level!r}")
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open for writing ({exc})") from None
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        # Chunks are closed by this class (see _maybe_flush), not by the library's size rule.
        self._writer = Writer(self._file, chunk_size=1 << 40, compression=kind, enable_data_crcs=True)
        self._writer.start(profile=PROFILE, library=f"tiltscan recording v{FORMAT_VERSION}")
        self.compression = compression
        self.chunk_bytes = chunk_bytes
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = bool(fsync)
        if not (isinstance(viz_interval_s, (int, float)) and math.isfinite(viz_interval_s) and viz_interval_s >= 0):
            raise ValueError(f"viz_interval_s: must be a finite number >= 0 [s], got {viz_interval_s!r}")
        self._encoder = _Encoder(polar=polar, png_level=png_level, viz_interval_s=float(viz_interval_s))
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._pending_bytes = 0
        self._chunk_t0_ns: int | None = None
        self._sequence = 0
        self.messages = 0
        self.chunks_flushed = 0
        self._closed = False
        self._error: BaseException | None = None
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if threaded:
            self._queue = queue.Queue(maxsize=256)
            self._thread = threading.Thread(target=self._run, name="tiltscan-recorder", daemon=True)
            self._thread.start()

    # -- public API --------------------------------------------------------------------------

    def write(self, message) -> None:
        """Record one message: any ``core.types`` message a Vehicle emits or accepts
        (SonarFrame, Odometry, TiltAngle, VehicleEvent, ThrustCommand, TiltCommand) or Mission,
        ConfigChange, MpcPrediction, StageTimings, AutonomyEvent."""
        allowed = (SonarFrame, Odometry, TiltAngle, VehicleEvent, ThrustCommand, TiltCommand, Mission, ConfigChange,
                   MpcPrediction, StageTimings, AutonomyEvent)
        if not isinstance(message, allowed):
            raise RecordingError(f"message: cannot record a {type(message).__name__}")
        self._submit(message)

    def write_step(self, out: StepOutput) -> None:
        """Record what one ``Autonomy.step`` produced: cloud delta, trajectory, prediction,
        thrust and tilt commands, events and stage timings (the parts that are not None)."""
        if not isinstance(out, StepOutput):
            raise RecordingError(f"out: expected a StepOutput, got {type(out).__name__}")
        t = out.t_s
        if not math.isfinite(t):
            return  # a step on a message without a usable time produced nothing to place in time
        if out.cloud_delta is not None and len(out.cloud_delta):
            self._submit(("cloud_delta", t, out.cloud_delta))
        if out.trajectory is not None:
            self._submit(("trajectory", t, out.trajectory))
        if out.prediction is not None:
            self._submit(MpcPrediction(t, out.prediction))
        if out.thrust is not None:
            self._submit(out.thrust)
        if out.tilt is not None:
            self._submit(out.tilt)
        for e in out.events:
            self._submit(e)
        if out.timings_ms:
            self._submit(StageTimings(t, out.timings_ms))

    def write_config(self, config, *, t_s: float) -> None:
        """Record the configuration in force from ``t_s`` on (the whole of it)."""
        self._submit(ConfigChange(t_s, config.copy()))

    def write_cloud(self, cloud: Cloud, *, t_s: float, snapshot: bool = True) -> None:
        """Record a whole-map snapshot (``snapshot``) on /map/cloud, or a delta on /map/cloud_delta."""
        if not isinstance(cloud, Cloud):
            raise RecordingError(f"cloud: expected a Cloud, got {type(cloud).__name__}")
        self._submit(("cloud" if snapshot else "cloud_delta", float(t_s), cloud))

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the operating system now."""
        if self._queue is not None:
            self._submit(("__flush__", 0.0, None))
            self._queue.join()
            self._raise_pending()
        else:
            self._flush_chunk()

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._queue is not None and self._thread is not None:
                self._queue.put(None)
                self._thread.join()
            if self._error is None:
                self._writer.finish()
        finally:
            self._file.close()
        self._raise_pending()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _raise_pending(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise RecordingError(f"{self.path}: recording failed ({err})") from err

    def _submit(self, item) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: the recorder is closed")
        self._raise_pending()
        if self._queue is None:
            self._handle(item)
        else:
            self._queue.put(item)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    self._handle(item)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's next call
                self._error = exc
            finally:
                self._queue.task_done()

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = TOPICS[topic]
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._writer.register_schema(schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode())
                self._schemas[schema] = sid
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def _handle(self, item) -> None:
        if isinstance(item, tuple) and item[0] == "__flush__":
            self._flush_chunk()
            return
        for topic, log_ns, obj in self._encoder.encode(item):
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
            cid = self._channel(topic)
            self._writer.add_message(cid, log_time=log_ns, data=data, publish_time=log_ns, sequence=self._sequence)
            self._sequence += 1
            self.messages += 1
            self._pending_bytes += len(data)
            if self._chunk_t0_ns is None:
                self._chunk_t0_ns = log_ns
            if (self._pending_bytes >= self.chunk_bytes
                    or abs(log_ns - self._chunk_t0_ns) >= self.flush_interval_s * 1e9):
                self._flush_chunk()

    def _flush_chunk(self) -> None:
        if self._pending_bytes == 0:
            return
        self._writer.flush()  # closes the chunk, writes it and its indexes, flushes the stream
        if self.fsync:
            os.fsync(self._file.fileno())
        self._pending_bytes = 0
        self._chunk_t0_ns = None
        self.chunks_flushed += 1


# ------------------------------------------------------------------------------ reading


@dataclass
class ScanReport:
    """What :func:`scan` found in a file."""

    path: str
    size_bytes: int
    complete: bool = False  # footer and closing magic present, nothing damaged
    profile: str = ""
    writer_library: str = ""
    chunks: int = 0
    bad_chunks: int = 0
    messages: int = 0
    messages_by_topic: dict = field(default_factory=dict)
    schemas_by_topic: dict = field(default_factory=dict)
    compressions: dict = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    readable_bytes: int = 0  # the data up to here was read without damage
    error: str | None = None
    error_offset: int | None = None
    problems: list = field(default_factory=list)
    has_summary: bool = False
    bad_messages: int = 0  # messages that were read but did not decode (each one in problems)

    def to_dict(self) -> dict:
        dur = None if self.start_ns is None else round((self.end_ns - self.start_ns) / 1e9, 6)
        return {"path": self.path, "size_bytes": self.size_bytes, "complete": self.complete, "profile": self.profile,
                "writer_library": self.writer_library, "chunks": self.chunks, "bad_chunks": self.bad_chunks,
                "compressions": self.compressions, "messages": self.messages,
                "messages_by_topic": dict(sorted(self.messages_by_topic.items())),
                "schemas_by_topic": dict(sorted(self.schemas_by_topic.items())),
                "start_s": None if self.start_ns is None else self.start_ns / 1e9,
                "end_s": None if self.end_ns is None else self.end_ns / 1e9, "duration_s": dur,
                "has_summary": self.has_summary, "bad_messages": self.bad_messages, "readable_bytes": self.readable_bytes, "error": self.error,
                "error_offset": self.error_offset, "problems": list(self.problems)}


@dataclass(frozen=True)
class RawMessage:
    """One MCAP message as stored: its topic, schema name and encoding, log time and bytes."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    log_time_ns: int
    data: bytes


def scan(path, *, report: ScanReport | None = None) -> Iterator[RawMessage]:
    """Yield every message of the MCAP file at ``path`` in file order, reading records front to
    back (no summary needed) and checking every chunk's CRC. At the first damage (a truncated
    record, a bad CRC, an undecodable chunk) the damage is described in ``report.error`` with
    its byte offset, and reading goes on after a damaged chunk whose framing is intact, or stops
    when the framing itself is broken. ``report`` is filled in as reading goes.

    A file that is not MCAP at all raises :class:`RecordingError`.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema, Statistics

    path = Path(path)
    try:
        size = path.stat().st_size
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open ({exc})") from None
    rep = report if report is not None else ScanReport(str(path), size)
    rep.size_bytes = size
    schemas: dict[int, tuple] = {}
    channels: dict[int, tuple] = {}

    def fail(msg: str, offset: int) -> None:
        if rep.error is None:
            rep.error, rep.error_offset = msg, offset
        rep.problems.append(f"offset {offset}: {msg}")

    def emit(rec, where: int):
        ch = channels.get(rec.channel_id)
        if ch is None:
            fail(f"message on unknown channel id {rec.channel_id}", where)
            return None
        topic, sid, enc = ch
        sname, sencoding, sdata = schemas.get(sid, ("", "", b""))
        rep.messages += 1
        rep.messages_by_topic[topic] = rep.messages_by_topic.get(topic, 0) + 1
        rep.start_ns = rec.log_time if rep.start_ns is None else min(rep.start_ns, rec.log_time)
        rep.end_ns = rec.log_time if rep.end_ns is None else max(rep.end_ns, rec.log_time)
        return RawMessage(topic, sname, sencoding, sdata, enc, rec.log_time, bytes(rec.data))

    def inner(content: bytes, where: int):
        """Schemas, channels and messages of a chunk's (or the file's) record stream."""
        stream = ReadDataStream(BytesIO(content))
        pos = 0
        while pos < len(content):
            opcode, length = struct.unpack_from("<BQ", content, pos)
            body = content[pos + 9: pos + 9 + length]
            if len(body) != length:
                raise RecordingError("record runs past the end of the chunk", offset=where)
            rs = ReadDataStream(BytesIO(body))
            if opcode == 0x03:
                s = Schema.read(rs)
                schemas[s.id] = (s.name, s.encoding, bytes(s.data))
            elif opcode == 0x04:
                c = Channel.read(rs)
                channels[c.id] = (c.topic, c.schema_id, c.message_encoding)
                rep.schemas_by_topic[c.topic] = schemas.get(c.schema_id, ("",))[0]
            elif opcode == 0x05:
                out = emit(Message.read(rs, length), where)
                if out is not None:
                    yield out
            pos += 9 + length
        del stream

    with f:
        magic = f.read(8)
        if magic != MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (the first 8 bytes are {magic!r}, expected the MCAP magic)",
                                 offset=0)
        offset = 8
        rep.readable_bytes = 8
        footer_seen = False
        while True:
            head = f.read(9)
            if not head:
                if not footer_seen:
                    fail(f"file ends at offset {offset} without a footer (the recording was not closed; "
                         "every chunk before it is readable)", offset)
                break
            if len(head) < 9:
                fail(f"truncated record header at offset {offset} ({len(head)} of 9 bytes)", offset)
                break
            opcode, length = struct.unpack("<BQ", head)
            if offset + 9 + length > size:
                fail(f"truncated record at offset {offset}: opcode 0x{opcode:02x} claims {length} bytes, "
                     f"the file ends {size - offset - 9} bytes later", offset)
                break
            body = f.read(length)
            rs = ReadDataStream(BytesIO(body))
            try:
                if opcode == 0x01:
                    h = Header.read(rs)
                    rep.profile, rep.writer_library = h.profile, getattr(h, "library")  # the writer that made the file
                elif opcode == 0x06:
                    chunk = Chunk.read(rs)
                    rep.chunks += 1
                    rep.compressions[chunk.compression or "none"] = rep.compressions.get(chunk.compression or "none", 0) + 1
                    try:
                        data = _decompress(chunk)
                        if len(data) != chunk.uncompressed_size:
                            raise RecordingError(f"uncompressed size {len(data)} != {chunk.uncompressed_size}")
                        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                            raise RecordingError(f"CRC mismatch: stored 0x{chunk.uncompressed_crc:08x}, "
                                                 f"computed 0x{zlib.crc32(data):08x}")
                    except Exception as exc:  # noqa: BLE001 - any damage inside one chunk
                        rep.bad_chunks += 1
                        fail(f"corrupt chunk at offset {offset} ({exc}); skipped", offset)
                    else:
                        yield from inner(data, offset)
                elif opcode in (0x03, 0x04, 0x05):
                    yield from inner(head + body, offset)
                elif opcode == 0x0F:
                    DataEnd.read(rs)
                elif opcode == 0x0B:
                    Statistics.read(rs)
                    rep.has_summary = True
                elif opcode == 0x02:
                    Footer.read(rs)
                    footer_seen = True
                    tail = f.read(8)
                    if tail != MCAP_MAGIC:
                        fail(f"footer at offset {offset} is not followed by the closing magic", offset + 9 + length)
                    offset += 9 + length + len(tail)
                    rep.readable_bytes = offset
                    break
                elif opcode == 0x00 or opcode > 0x7F:
                    raise RecordingError(f"invalid opcode 0x{opcode:02x}")
            except (McapError, RecordingError, struct.error, UnicodeDecodeError, ValueError, EOFError) as exc:
                fail(f"corrupt record at offset {offset} (opcode 0x{opcode:02x}: {exc})", offset)
                if opcode == 0x06:
                    rep.bad_chunks += 1
                    offset += 9 + length  # the framing held: read on after this chunk
                    continue
                break
            offset += 9 + length
            if rep.error is None:
                rep.readable_bytes = offset
        rep.complete = footer_seen and rep.error is None


def _decompress(chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return bytes(chunk.data)
    raise RecordingError(f"unknown chunk compression {chunk.compression!r}")


@dataclass(frozen=True)
class RecordedMessage:
    """One decoded message of a recording: its ``topic``, MCAP log time and the value, a
    ``core.types`` message (or a ``Cloud`` / ``Trajectory`` for the map and plan topics)."""

    topic: str
    log_time_ns: int
    value: object


def _decode(raw: RawMessage, state: dict):
    topic = raw.topic
    try:
        obj = json.loads(raw.data)
    except ValueError as exc:
        raise RecordingError(f"{topic}: message at log time {raw.log_time_ns} ns is not JSON ({exc})") from None
    try:
        if topic == "/sonar/spec":
            spec = SonarSpec(range_max_m=obj["range_max_m"], hfov_rad=obj["hfov_rad"], vfov_rad=obj["vfov_rad"],
                             n_beams=obj["n_beams"], beam_width_rad=obj["beam_width_rad"], n_bins=obj["n_bins"],
                             range_min_m=obj["range_min_m"], bearings_rad=np.array(obj["bearings_rad"]),
                             sound_speed_m_s=obj["sound_speed_m_s"])
            state.setdefault("specs", {})[obj["spec_id"]] = spec
            return spec
        if topic == "/sonar/image":
            state["image"] = (raw.log_time_ns, _unb64(obj["data"], "/sonar/image.data"), obj.get("format"))
            return None
        if topic == "/sonar/frame":
            pending = state.pop("image", None)
            if pending is None or pending[0] != raw.log_time_ns:
                raise RecordingError("/sonar/frame: no /sonar/image at the same log time precedes it")
            if pending[2] != "png":
                raise RecordingError(f"/sonar/image.format: expected 'png', got {pending[2]!r}")
            spec = state.get("specs", {}).get(obj["spec_id"])
            if spec is None:
                raise RecordingError(f"/sonar/frame.spec_id: spec {obj['spec_id']} was not recorded before the frame")
            polar = None if obj.get("polar_png") is None else _unpng(_unb64(obj["polar_png"], "polar_png"), "polar_png")
            return SonarFrame(t_s=obj["t_s"], image=_unpng(pending[1], "/sonar/image.data"), spec=spec, polar=polar,
                              frame_id=obj["frame_id"])
        if topic == "/odometry":
            return Odometry(obj["t_s"], Pose(np.array(obj["position_m"]), np.array(obj["quaternion_wxyz"])),
                            Twist(np.array(obj["linear_m_s"]), np.array(obj["angular_rad_s"])))
        if topic == "/tilt":
            return TiltAngle(obj["t_s"], obj["angle_rad"])
        if topic == "/vehicle/events":
            return VehicleEvent(obj["t_s"], obj["kind"], obj.get("detail", ""))
        if topic == "/command/thrust":
            return ThrustCommand(obj["t_s"], np.array(obj["u"]), np.array(obj["thrusts_n"]))
        if topic == "/command/tilt":
            return TiltCommand(obj["t_s"], obj["mode"], obj["min_rad"], obj["max_rad"], obj["rate_rad_s"], obj["target_rad"])
        if topic == "/mission":
            return Mission(obj["t_s"], None if obj["waypoints_m"] is None else np.array(obj["waypoints_m"]).reshape(-1, 3),
                           None if obj["hold_m"] is None else np.array(obj["hold_m"]), obj["hold_yaw_rad"])
        if topic == "/config":
            from core.config import Config

            return ConfigChange(obj["t_s"], Config.from_dict(obj["config"]))
        if topic == "/mpc/prediction":
            states = np.frombuffer(_unb64(obj["states_f64"], "/mpc/prediction.states_f64"), "<f8").reshape(obj["rows"], 12)
            return MpcPrediction(obj["t_s"], states.astype(np.float64))
        if topic == "/autonomy/timings":
            return StageTimings(obj["t_s"], obj["timings_ms"])
        if topic == "/autonomy/events":
            return AutonomyEvent(obj["t_s"], obj["kind"], obj.get("detail", ""), obj.get("active"))
        if topic == "/planner/trajectory":
            return Trajectory(np.array(obj["control_points_m"]), obj["dt_s"], obj["t0_s"], obj["yaw0_rad"],
                              obj["yaw_min_speed_m_s"], obj["hold_reason"])
        if topic in ("/map/cloud", "/map/cloud_delta"):
            return decode_cloud(obj, what=topic)
        return None  # display-only topics (/tf, /viz/...) and topics of other programs
    except KeyError as exc:
        raise RecordingError(f"{topic}: message at log time {raw.log_time_ns} ns lacks the field {exc}") from None


def read_recording(path, *, topics=None, report: ScanReport | None = None, strict: bool = False) -> Iterator[RecordedMessage]:
    """Decode the tiltscan messages of a recording in the order they were written.

    ``topics`` limits the output to those topics (the sonar's image, frame and spec topics are
    read together). Display-only topics are skipped. A damaged file yields what is readable and
    describes the damage in ``report``; with ``strict`` it raises :class:`RecordingError`
    naming the offset instead, after yielding what came before it.
    """
    rep = report if report is not None else ScanReport(str(path), 0)
    wanted = None if topics is None else set(topics)
    if wanted is not None and "/sonar/frame" in wanted:
        wanted |= {"/sonar/image", "/sonar/spec"}
    state: dict = {}
    for raw in scan(path, report=rep):
        if wanted is not None and raw.topic not in wanted:
            continue
        if raw.message_encoding != "json" or raw.topic not in TOPICS:
            continue
        try:
            value = _decode(raw, state)
        except (RecordingError, ValueError) as exc:
            if strict:
                raise RecordingError(f"{path}: {exc}") from None
            rep.bad_messages += 1
            rep.problems.append(f"{raw.topic} at log time {raw.log_time_ns} ns: {exc}")
            continue
        if value is not None and raw.topic != "/sonar/spec":
            yield RecordedMessage(raw.topic, raw.log_time_ns, value)
    if strict and rep.error is not None:
        raise RecordingError(f"{path}: {rep.error}", offset=rep.error_offset)


def check_recording(path) -> dict:
    """Read the whole file and report what it holds and whether it is complete: chunks,
    messages per topic, time span, and the first damage with its byte offset. Decodes every
    tiltscan message too, so a message that does not parse is reported as well."""
    rep = ScanReport(str(path), 0)
    decoded = 0
    for _ in read_recording(path, report=rep):
        decoded += 1
    if rep.bad_messages:
        rep.complete = False
    out = rep.to_dict()
    out["decoded_messages"] = decoded
    return out
