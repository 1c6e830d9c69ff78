"""ROS 2 bags (MCAP storage): sonar, odometry and tilt messages to and from ``core.types``.

Reading decodes CDR with the ``rosbags`` library. The message definitions come from the bag
itself (every ROS 2 MCAP bag carries them in its schemas), so a bag with
``marine_acoustic_msgs/msg/ProjectedSonarImage`` needs nothing installed. Writing
(:func:`export_ros2_bag`) uses the ``rosbags`` writer; the three marine_acoustic_msgs types it
needs are declared below (their field lists, as the ROS package defines them).

What is read, and how it maps (ROS REP-103 frames are the project's frames: world z up, body x
forward, y left, z up, so poses and twists pass through unchanged):

- sonar, one of
  - ``marine_acoustic_msgs/msg/ProjectedSonarImage``: the polar image. Bearings from
    ``beam_directions`` (the message's sonar frame has z forward and x up, so y points to
    starboard; bearing, positive to port, is ``atan2(-y, z)``), range bins from ``ranges``
    (even spacing required), ``image.data`` uint8 or uint16 (scaled to 8 bits). The data layout
    is range-major by default (``data[range * beam_count + beam]``, as the widely used reader
    sonar_image_proc has it; the .msg comment says beam-major): ``sonar_layout`` chooses.
    The fan image is rendered from it with the real bearing table.
  - ``sensor_msgs/msg/Image`` (mono8 / 8UC1) or ``sensor_msgs/msg/CompressedImage`` (PNG or
    JPEG, read as grey): a fan image as sonar software shows it; its geometry is the
    ``spec`` given to the reader.
- ``nav_msgs/msg/Odometry``: pose in W, twist in the body frame.
- ``sensor_msgs/msg/JointState``: the head's angle, the position of joint ``tilt_joint``
  (or the only joint), times ``tilt_sign`` (+1: a positive joint angle looks up).

Times: the header stamps, minus the first stamp of the bag (``time_offset_s``), so a replay's
clock starts near 0 as the simulator's does.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import cv2
import numpy as np

from core.types import Odometry, Pose, SonarFrame, SonarSpec, TiltAngle, Twist

if TYPE_CHECKING:
    from core.perception.fan import FanRenderer

__all__ = [
    "EXPORT_SONAR_AS",
    "MARINE_ACOUSTIC_MSGS",
    "SONAR_LAYOUTS",
    "SONAR_TYPES",
    "ExportSonarAs",
    "RosDecoder",
    "RosTopics",
    "SonarLayout",
    "export_ros2_bag",
    "find_bag_mcap",
    "ros2_typestore",
]

SonarLayout = Literal["range_major", "beam_major"]
"""How a ProjectedSonarImage's data is ordered: range-major (all beams of range bin 0 first) or
beam-major."""
SONAR_LAYOUTS: tuple[SonarLayout, ...] = get_args(SonarLayout)
ExportSonarAs = Literal["projected", "image"]
"""What an exported bag carries sonar frames as: ProjectedSonarImage or a fan sensor_msgs/Image."""
EXPORT_SONAR_AS: tuple[ExportSonarAs, ...] = get_args(ExportSonarAs)

logger = logging.getLogger(__name__)

SONAR_TYPES = (
    "marine_acoustic_msgs/msg/ProjectedSonarImage",
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
)
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
JOINT_TYPE = "sensor_msgs/msg/JointState"
_SEPARATOR = "=" * 80

# The three marine_acoustic_msgs 2.0 types a projected sonar image needs: field types and names.
MARINE_ACOUSTIC_MSGS = {
    "marine_acoustic_msgs/msg/PingInfo": (
        "float32 frequency\nfloat32 sound_speed\nfloat32[] tx_beamwidths\nfloat32[] rx_beamwidths\n"
    ),
    "marine_acoustic_msgs/msg/SonarImageData": (
        "uint32 DTYPE_UINT8=0\nuint32 DTYPE_INT8=1\nuint32 DTYPE_UINT16=2\nuint32 DTYPE_INT16=3\n"
        "uint32 DTYPE_UINT32=4\nuint32 DTYPE_INT32=5\nuint32 DTYPE_UINT64=6\nuint32 DTYPE_INT64=7\n"
        "uint32 DTYPE_FLOAT32=8\nuint32 DTYPE_FLOAT64=9\n"
        "bool is_bigendian\nuint32 dtype\nuint32 beam_count\nuint8[] data\n"
    ),
    "marine_acoustic_msgs/msg/ProjectedSonarImage": (
        "std_msgs/Header header\nmarine_acoustic_msgs/PingInfo ping_info\n"
        "geometry_msgs/Vector3[] beam_directions\nfloat32[] ranges\nmarine_acoustic_msgs/SonarImageData image\n"
    ),
}


def ros2_typestore(*, extra_msgs: dict[str, str] | None = None) -> Any:  # a rosbags Typestore (rosbags is untyped)
    """A rosbags type store of ROS 2 Humble's messages plus the marine_acoustic_msgs above
    (and ``extra_msgs``: type name -> .msg text)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in {**MARINE_ACOUSTIC_MSGS, **(extra_msgs or {})}.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _register_schema(store: Any, name: str, text: str) -> None:
    """Register ``name`` and its dependencies from a ROS 2 MCAP schema (ros2msg text with
    ``MSG: pkg/Type`` sections after 80-character ``=`` lines) unless already known."""
    from rosbags.typesys import get_types_from_msg

    parts = text.split(_SEPARATOR + "\n")
    types: dict[str, Any] = {}
    for i, part in enumerate(parts):
        if i == 0:
            typename, body = name, part
        else:
            first, _, body = part.partition("\n")
            if not first.startswith("MSG: "):
                continue
            typename = first[5:].strip()
        if "/msg/" not in typename and typename.count("/") == 1:
            pkg, short = typename.split("/")
            typename = f"{pkg}/msg/{short}"
        if typename not in store.fielddefs:
            types.update(get_types_from_msg(body, typename))
    if types:
        store.register(types)


def find_bag_mcap(path: str | os.PathLike[str]) -> Path:
    """The MCAP file of a ROS 2 bag: ``path`` itself, or the one .mcap file in a bag directory."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if len(files) != 1:
            raise ValueError(f"{path}: a ROS 2 bag directory must hold exactly one .mcap file, found {len(files)}")
        return files[0]
    return path


@dataclass(frozen=True)
class RosTopics:
    """Which topics of a ROS 2 bag carry what. A topic that is not in the bag is looked up by
    its type instead: when exactly one topic has a fitting type, it is used."""

    sonar: str = "/sonar/image"
    odometry: str = "/odom"
    joint_states: str = "/joint_states"
    tilt_joint: str = "tilt_joint"
    tilt_sign: float = 1.0
    sonar_layout: SonarLayout = "range_major"

    def __post_init__(self) -> None:
        if self.sonar_layout not in SONAR_LAYOUTS:
            raise ValueError(f"RosTopics.sonar_layout: must be one of {SONAR_LAYOUTS}, got {self.sonar_layout!r}")
        if self.tilt_sign not in (1.0, -1.0):
            raise ValueError(f"RosTopics.tilt_sign: must be +1 or -1, got {self.tilt_sign!r}")


def _stamp_s(header: Any) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


class RosDecoder:
    """Decodes raw CDR messages of one bag into ``core.types`` messages.

    ``spec`` is the geometry of fan images that arrive as Image / CompressedImage;
    ``fan_height_px`` the height of fans rendered from ProjectedSonarImage.
    """

    def __init__(self, *, topics: RosTopics | None = None, spec: SonarSpec | None = None, fan_height_px: int = 512):
        self.topics = topics or RosTopics()
        self.spec = spec or SonarSpec()
        self.fan_height_px = int(fan_height_px)
        self.store = ros2_typestore()
        self.time_offset_s: float | None = None
        self._renderers: dict[tuple[bytes, float, float, int], FanRenderer] = {}
        self.chosen: dict[str, str] = {}
        self.frames = 0

    def choose_topics(self, topic_types: dict[str, str]) -> dict[str, str]:
        """Pick the sonar, odometry and joint-state topics among ``topic -> ROS type``."""
        wanted = {
            "sonar": (self.topics.sonar, SONAR_TYPES),
            "odometry": (self.topics.odometry, (ODOMETRY_TYPE,)),
            "tilt": (self.topics.joint_states, (JOINT_TYPE,)),
        }
        chosen = {}
        for role, (topic, types) in wanted.items():
            if topic in topic_types and topic_types[topic] in types:
                chosen[role] = topic
                continue
            fits = sorted(t for t, ty in topic_types.items() if ty in types)
            if len(fits) == 1:
                logger.info(
                    "ROS 2 bag: no topic %r for %s; using %r, the one topic of a fitting type", topic, role, fits[0]
                )
                chosen[role] = fits[0]
            elif not fits:
                logger.info(
                    "ROS 2 bag: no topic for %s (none named %r, none of type %s)", role, topic, " or ".join(types)
                )
            else:
                raise ValueError(
                    f"ROS 2 bag: no topic {topic!r} for {role}, and several fit ({', '.join(fits)}): name one"
                )
        self.chosen = chosen
        return chosen

    def register(self, typename: str, schema_text: str) -> None:
        _register_schema(self.store, typename, schema_text)

    def _time(self, t: float) -> float:
        if self.time_offset_s is None:
            self.time_offset_s = t
        return t - self.time_offset_s

    def decode(self, topic: str, typename: str, data: bytes) -> SonarFrame | Odometry | TiltAngle | None:
        """The ``core.types`` message of one raw message, or None for a topic not chosen."""
        role = next((r for r, t in self.chosen.items() if t == topic), None)
        if role is None:
            return None
        try:
            msg = self.store.deserialize_cdr(data, typename)
        except Exception as exc:
            raise ValueError(f"{topic}: cannot decode {typename} ({exc})") from None
        if role == "odometry":
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            tw = msg.twist.twist
            quat = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
            norm = float(np.linalg.norm(quat))
            if not math.isfinite(norm) or norm < 1e-9:
                raise ValueError(f"{topic}: pose.pose.orientation is not a rotation (norm {norm})")
            return Odometry(
                self._time(_stamp_s(msg.header)),
                Pose(np.array([p.x, p.y, p.z]), quat / norm),
                Twist(
                    np.array([tw.linear.x, tw.linear.y, tw.linear.z]),
                    np.array([tw.angular.x, tw.angular.y, tw.angular.z]),
                ),
            )
        if role == "tilt":
            names = list(msg.name)
            if self.topics.tilt_joint in names:
                i = names.index(self.topics.tilt_joint)
            elif len(msg.position) == 1:
                i = 0
            else:
                raise ValueError(f"{topic}: no joint named {self.topics.tilt_joint!r} among {names}")
            if i >= len(msg.position):
                raise ValueError(f"{topic}: joint {names[i]!r} has no position")
            return TiltAngle(self._time(_stamp_s(msg.header)), self.topics.tilt_sign * float(msg.position[i]))
        return self._sonar(topic, typename, msg)

    def _sonar(self, topic: str, typename: str, msg: Any) -> SonarFrame:
        t = self._time(_stamp_s(msg.header))
        self.frames += 1
        if typename == "sensor_msgs/msg/Image":
            if msg.encoding not in ("mono8", "8UC1"):
                raise ValueError(f"{topic}: encoding {msg.encoding!r} is not supported (mono8 or 8UC1)")
            data = np.frombuffer(bytes(msg.data), np.uint8)
            if msg.step < msg.width or data.size < msg.step * msg.height:
                raise ValueError(f"{topic}: data holds {data.size} bytes, step {msg.step} x height {msg.height} needed")
            image = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, : msg.width]
            return SonarFrame(t, image.copy(), self.spec, frame_id=self.frames)
        if typename == "sensor_msgs/msg/CompressedImage":
            grey = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_GRAYSCALE)
            if grey is None:
                raise ValueError(f"{topic}: data ({msg.format!r}) does not decode as an image")
            return SonarFrame(t, grey, self.spec, frame_id=self.frames)
        return self._projected(topic, t, msg)

    def _projected(self, topic: str, t: float, msg: Any) -> SonarFrame:
        img = msg.image
        n_beams = int(img.beam_count)
        dirs = msg.beam_directions
        if n_beams < 2 or len(dirs) != n_beams:
            raise ValueError(f"{topic}: image.beam_count {n_beams} and {len(dirs)} beam_directions disagree")
        ranges = np.asarray(msg.ranges, dtype=np.float64)
        n_bins = ranges.size
        if n_bins < 2:
            raise ValueError(f"{topic}: ranges: need >= 2 range bins, got {n_bins}")
        steps = np.diff(ranges)
        res = float(np.mean(steps))
        if res <= 0 or np.max(np.abs(steps - res)) > 0.01 * res:
            raise ValueError(
                f"{topic}: ranges: bins must be evenly spaced and increasing "
                f"(steps {steps.min():.6g} .. {steps.max():.6g} m)"
            )
        if img.dtype == 0:
            values = np.frombuffer(bytes(img.data), np.uint8)
        elif img.dtype == 2:
            values = (np.frombuffer(bytes(img.data), ">u2" if img.is_bigendian else "<u2") >> 8).astype(np.uint8)
        else:
            raise ValueError(f"{topic}: image.dtype {img.dtype} is not supported (0 uint8 or 2 uint16)")
        if values.size != n_beams * n_bins:
            raise ValueError(
                f"{topic}: image.data holds {values.size} samples, {n_bins} ranges x {n_beams} beams = "
                f"{n_beams * n_bins} expected"
            )
        polar = (
            values.reshape(n_bins, n_beams)
            if self.topics.sonar_layout == "range_major"
            else values.reshape(n_beams, n_bins).T
        )
        bearings = np.array([math.atan2(-d.y, d.z) for d in dirs])
        order = np.argsort(bearings)
        bearings, polar = bearings[order], np.ascontiguousarray(polar[:, order])
        key = (bearings.tobytes(), ranges[0], res, n_bins)
        renderer = self._renderers.get(key)
        if renderer is None:
            from core.perception.fan import FanRenderer

            range_min = max(0.0, float(ranges[0]) - res / 2.0)
            widths = list(msg.ping_info.rx_beamwidths)
            spec = SonarSpec(
                range_max_m=float(ranges[-1]) + res / 2.0,
                hfov_rad=float(bearings[-1] - bearings[0]),
                vfov_rad=self.spec.vfov_rad,
                n_beams=n_beams,
                beam_width_rad=float(widths[0]) if widths and widths[0] > 0 else self.spec.beam_width_rad,
                n_bins=n_bins,
                range_min_m=range_min,
                bearings_rad=bearings,
                sound_speed_m_s=float(msg.ping_info.sound_speed) if msg.ping_info.sound_speed > 0 else 1500.0,
            )
            renderer = FanRenderer(spec, height_px=self.fan_height_px)
            self._renderers[key] = renderer
        return SonarFrame(t, renderer.render(polar), renderer.spec, polar=polar, frame_id=self.frames)


# ------------------------------------------------------------------------------ writing


def _header(store: Any, t_s: float, frame_id: str) -> Any:
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    ns = max(0, round(t_s * 1e9))
    return Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame_id)


def export_ros2_bag(
    messages: Iterable[object],
    out_dir: str | os.PathLike[str],
    *,
    topics: RosTopics | None = None,
    stamp_offset_s: float = 0.0,
    sonar_as: ExportSonarAs = "projected",
) -> dict[str, int]:
    """Write ``core.types`` messages (SonarFrame, Odometry, TiltAngle; others are skipped) as a
    ROS 2 bag (MCAP storage) in the new directory ``out_dir``, using the rosbags writer.

    Sonar frames become ``ProjectedSonarImage`` (``sonar_as="projected"``, needs the frame's polar
    image; range-major data) or ``sensor_msgs/Image`` mono8 of the fan (``"image"``). Stamps are
    ``t_s + stamp_offset_s``. Returns the counts per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    if sonar_as not in EXPORT_SONAR_AS:
        raise ValueError(f"sonar_as: must be one of {EXPORT_SONAR_AS}, got {sonar_as!r}")
    topics = topics or RosTopics()
    store = ros2_typestore()
    T = store.types
    counts: dict[str, int] = {}
    skipped = 0
    with Writer(Path(out_dir), version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        sonar_type = (
            "marine_acoustic_msgs/msg/ProjectedSonarImage" if sonar_as == "projected" else "sensor_msgs/msg/Image"
        )
        conns = {
            "sonar": writer.add_connection(topics.sonar, sonar_type, typestore=store),
            "odometry": writer.add_connection(topics.odometry, ODOMETRY_TYPE, typestore=store),
            "tilt": writer.add_connection(topics.joint_states, JOINT_TYPE, typestore=store),
        }
        for m in messages:
            if isinstance(m, SonarFrame):
                t = m.t_s + stamp_offset_s
                if sonar_as == "projected":
                    if m.polar is None:
                        raise ValueError(
                            f"SonarFrame at t_s={m.t_s}: has no polar image to export as ProjectedSonarImage"
                        )
                    s = m.spec
                    b = s.bearings_rad
                    assert b is not None  # SonarSpec.__post_init__ always sets it
                    dirs = [T["geometry_msgs/msg/Vector3"](x=0.0, y=-math.sin(a), z=math.cos(a)) for a in b]
                    ranges = (s.range_min_m + (np.arange(s.n_bins) + 0.5) * s.range_resolution_m).astype(np.float32)
                    msg = T[sonar_type](
                        header=_header(store, t, "sonar"),
                        ping_info=T["marine_acoustic_msgs/msg/PingInfo"](
                            frequency=np.float32(0.0),
                            sound_speed=np.float32(s.sound_speed_m_s),
                            tx_beamwidths=np.zeros(0, np.float32),
                            rx_beamwidths=np.full(s.n_beams, s.beam_width_rad, np.float32),
                        ),
                        beam_directions=dirs,
                        ranges=ranges,
                        image=T["marine_acoustic_msgs/msg/SonarImageData"](
                            is_bigendian=False,
                            dtype=0,
                            beam_count=s.n_beams,
                            data=np.ascontiguousarray(m.polar).reshape(-1),
                        ),
                    )
                else:
                    h, w = m.image.shape
                    msg = T[sonar_type](
                        header=_header(store, t, "sonar"),
                        height=h,
                        width=w,
                        encoding="mono8",
                        is_bigendian=0,
                        step=w,
                        data=np.ascontiguousarray(m.image).reshape(-1),
                    )
                role = "sonar"
            elif isinstance(m, Odometry):
                t = m.t_s + stamp_offset_s
                p, q = m.pose.position_m, m.pose.quaternion_wxyz
                lin, ang = m.twist.linear_m_s, m.twist.angular_rad_s
                cov = np.zeros(36)
                msg = T[ODOMETRY_TYPE](
                    header=_header(store, t, "world"),
                    child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](
                        pose=T["geometry_msgs/msg/Pose"](
                            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                            orientation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
                        ),
                        covariance=cov,
                    ),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](
                            linear=T["geometry_msgs/msg/Vector3"](x=lin[0], y=lin[1], z=lin[2]),
                            angular=T["geometry_msgs/msg/Vector3"](x=ang[0], y=ang[1], z=ang[2]),
                        ),
                        covariance=cov,
                    ),
                )
                role = "odometry"
            elif isinstance(m, TiltAngle):
                t = m.t_s + stamp_offset_s
                msg = T[JOINT_TYPE](
                    header=_header(store, t, "base_link"),
                    name=[topics.tilt_joint],
                    position=np.array([topics.tilt_sign * m.angle_rad]),
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                )
                role = "tilt"
            else:
                skipped += 1
                continue
            conn = conns[role]
            ns = max(0, round(t * 1e9))
            writer.write(conn, ns, store.serialize_cdr(msg, conn.msgtype))
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    logger.info(
        "%s: ROS 2 bag written (%s); %d messages of other types skipped",
        out_dir,
        ", ".join(f"{n} on {t}" for t, n in counts.items()) or "empty",
        skipped,
    )
    return counts
