"""ROS 2 bags: a bag written with the rosbags library itself (the real Oculus pings as
marine_acoustic_msgs/ProjectedSonarImage, nav_msgs/Odometry, sensor_msgs/JointState) replays
through the whole pipeline; the bags we export are read back by rosbags."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from core.io.replay import ReplayVehicle, run_replay
from core.io.rosbag import RosTopics, export_ros2_bag
from core.types import Odometry, Pose, SonarFrame, TiltAngle, Twist

REPO = Path(__file__).resolve().parents[3]
STAMP0 = 1_700_000_000  # bags carry wall-clock stamps; the replay's clock starts near 0


def _shared() -> Path:
    root = Path(os.environ.get("TILTSCAN_SHARED_DATA", REPO.parent / "shared" / "data"))
    if (
        not (root / "oculus" / "three_pings_8bit.raw").is_file()
        or not (root / "msgs" / "marine_acoustic_msgs").is_dir()
    ):
        pytest.skip(f"the real Oculus pings and ROS msg definitions are not under {root} (set TILTSCAN_SHARED_DATA)")
    return root


def _typestore_from_msg_files(msgs_dir: Path):
    """rosbags' Humble store plus marine_acoustic_msgs registered from the package's .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for f in sorted(msgs_dir.glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"marine_acoustic_msgs/msg/{f.stem}"))
    store.register(types)
    return store


def _header(store, t: float, frame: str):
    T = store.types
    sec = math.floor(t)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=STAMP0 + sec, nanosec=round((t - sec) * 1e9)), frame_id=frame
    )


def _write_real_ping_bag(path: Path, root: Path, *, sonar_topic="/oculus/sonar_image"):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from core.io.oculus import read_pings

    store = _typestore_from_msg_files(root / "msgs" / "marine_acoustic_msgs")
    T = store.types
    pings = read_pings(root / "oculus" / "three_pings_8bit.raw")
    ping_t = [0.5, 0.6, 0.7]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        sonar = w.add_connection(sonar_topic, "marine_acoustic_msgs/msg/ProjectedSonarImage", typestore=store)
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        joints = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=store)
        items = []
        for i in range(25):  # 20 Hz odometry and tilt over 1.2 s, the vehicle still at 3 m depth
            t = 0.05 * i
            cov = np.zeros(36)
            msg = T["nav_msgs/msg/Odometry"](
                header=_header(store, t, "world"),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=-3.0),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                    covariance=cov,
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    ),
                    covariance=cov,
                ),
            )
            items.append((t, odom, store.serialize_cdr(msg, odom.msgtype)))
            js = T["sensor_msgs/msg/JointState"](
                header=_header(store, t, "base_link"),
                name=["pan", "tilt_joint"],
                position=np.array([0.0, math.radians(-10.0)]),
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )
            items.append((t, joints, store.serialize_cdr(js, joints.msgtype)))
        for t, p in zip(ping_t, pings, strict=True):
            # The sonar's bearings are positive to starboard: direction (x up, y starboard, z forward).
            dirs = [
                T["geometry_msgs/msg/Vector3"](x=0.0, y=math.sin(math.radians(b)), z=math.cos(math.radians(b)))
                for b in p.bearings_deg
            ]
            msg = T["marine_acoustic_msgs/msg/ProjectedSonarImage"](
                header=_header(store, t, "sonar"),
                ping_info=T["marine_acoustic_msgs/msg/PingInfo"](
                    frequency=p.frequency_hz,
                    sound_speed=p.speed_of_sound_m_s,
                    tx_beamwidths=np.zeros(0, np.float32),
                    rx_beamwidths=np.zeros(0, np.float32),
                ),
                beam_directions=dirs,
                ranges=((np.arange(p.n_ranges) + 0.5) * p.range_resolution_m).astype(np.float32),
                image=T["marine_acoustic_msgs/msg/SonarImageData"](
                    is_bigendian=False, dtype=0, beam_count=p.n_beams, data=p.image.reshape(-1)
                ),
            )  # range-major
            items.append((t, sonar, store.serialize_cdr(msg, sonar.msgtype)))
        for t, conn, data in sorted(items, key=lambda x: x[0]):
            w.write(conn, round((STAMP0 + t) * 1e9), data)
    return pings


def test_rosbags_written_bag_of_real_pings_replays_through_the_pipeline(tmp_path):
    root = _shared()
    bag = tmp_path / "pings_bag"
    pings = _write_real_ping_bag(bag, root)

    vehicle = ReplayVehicle(bag)
    assert vehicle.kind == "ros2"
    messages = []
    while not vehicle.finished:
        messages += vehicle.step(0.1)
    frames = [m for m in messages if isinstance(m, SonarFrame)]
    tilts = [m for m in messages if isinstance(m, TiltAngle)]
    assert vehicle.decoder.chosen == {"sonar": "/oculus/sonar_image", "odometry": "/odom", "tilt": "/joint_states"}
    assert [round(f.t_s, 6) for f in frames] == [0.5, 0.6, 0.7]
    assert all(t == pytest.approx(math.radians(-10.0)) for t in (m.angle_rad for m in tilts))
    ts = [m.t_s for m in messages]
    assert ts == sorted(ts)
    # The polar image comes back as the ping's own, columns in port-positive order.
    assert np.array_equal(frames[0].polar, pings[0].image[:, ::-1])
    assert np.allclose(frames[0].spec.bearings_rad, -np.deg2rad(pings[0].bearings_deg[::-1]), atol=1e-6)

    result = run_replay(bag, structures=False)
    assert result["kind"] == "ros2" and result["frames"] == 3 and result["odometry"] == 25 and result["tilt"] == 25
    assert result["cloud_points"] > 30  # the real echoes became world points
    assert result["rejected_messages"] == 0 and result["decode_errors"] == []


def test_exported_bag_is_read_by_rosbags_and_replays(tmp_path):
    from rosbags.highlevel import AnyReader

    rng = np.random.default_rng(5)
    from core.types import SonarSpec

    spec = SonarSpec(n_beams=32, n_bins=40, range_max_m=5.0)
    msgs = []
    for i in range(10):
        t = 0.1 * i
        q = np.array([math.cos(0.05 * i), 0.0, 0.0, math.sin(0.05 * i)])
        msgs.append(Odometry(t, Pose(np.array([t, 1.0, -2.0]), q), Twist(np.array([0.1, 0, 0]), np.array([0, 0, 0.1]))))
        msgs.append(TiltAngle(t, -0.01 * i))
        msgs.append(
            SonarFrame(
                t + 0.05,
                rng.integers(0, 255, (30, 44), dtype=np.uint8),
                spec,
                polar=rng.integers(0, 255, (40, 32), dtype=np.uint8),
            )
        )
    for sonar_as in ("projected", "image"):
        bag = tmp_path / f"export_{sonar_as}"
        counts = export_ros2_bag(msgs, bag, stamp_offset_s=STAMP0, sonar_as=sonar_as)
        assert counts == {"/sonar/image": 10, "/odom": 10, "/joint_states": 10}
        with AnyReader([bag]) as reader:
            seen = {c.topic: c.msgtype for c in reader.connections}
            odoms = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/odom"]
        assert seen["/odom"] == "nav_msgs/msg/Odometry" and seen["/joint_states"] == "sensor_msgs/msg/JointState"
        assert seen["/sonar/image"] == (
            "marine_acoustic_msgs/msg/ProjectedSonarImage" if sonar_as == "projected" else "sensor_msgs/msg/Image"
        )
        assert odoms[3].pose.pose.position.x == pytest.approx(0.3) and odoms[
            3
        ].pose.pose.orientation.w == pytest.approx(math.cos(0.15))

        vehicle = ReplayVehicle(bag, spec=spec, ros_topics=RosTopics())
        back = []
        while not vehicle.finished:
            back += vehicle.step(0.25)
        frames = [m for m in back if isinstance(m, SonarFrame)]
        odo = [m for m in back if isinstance(m, Odometry)]
        assert len(frames) == 10 and len(odo) == 10
        assert np.allclose(odo[4].pose.position_m, msgs[12].pose.position_m)
        if sonar_as == "projected":
            assert np.array_equal(frames[2].polar, msgs[8].polar)
            assert np.allclose(frames[2].spec.bearings_rad, spec.bearings_rad, atol=1e-6)
        else:
            assert np.array_equal(frames[2].image, msgs[8].image)


def test_bag_without_a_usable_sonar_topic_choice_is_refused_clearly(tmp_path):
    rng = np.random.default_rng(2)
    from core.types import SonarSpec

    spec = SonarSpec(n_beams=8, n_bins=8)
    msgs = [SonarFrame(0.1, rng.integers(0, 255, (9, 9), dtype=np.uint8), spec)]
    export_ros2_bag(msgs, tmp_path / "a", topics=RosTopics(sonar="/a"), sonar_as="image")
    # Two image topics and neither named: the replay must not guess.
    from rosbags.rosbag2 import StoragePlugin, Writer

    from core.io.rosbag import ros2_typestore

    store = ros2_typestore()
    with Writer(tmp_path / "two", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        for topic in ("/left", "/right"):
            c = w.add_connection(topic, "sensor_msgs/msg/Image", typestore=store)
            img = store.types["sensor_msgs/msg/Image"](
                header=_header(store, 0.0, "s"),
                height=2,
                width=2,
                encoding="mono8",
                is_bigendian=0,
                step=2,
                data=np.zeros(4, np.uint8),
            )
            w.write(c, 1, store.serialize_cdr(img, c.msgtype))
    with pytest.raises(ValueError, match="several fit"):
        ReplayVehicle(tmp_path / "two")
