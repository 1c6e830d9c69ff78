"""The perception stage refuses bad messages by name and goes on with the next one."""

import numpy as np
import pytest

from core.config import Config
from core.geometry import quat_from_euler
from core.perception.pipeline import Perception
from core.types import Odometry, Pose, SonarFrame, TiltAngle, Twist

ZERO = Twist([0, 0, 0], [0, 0, 0])


def _frame(t, config, spec):
    h, w = spec.fan_size_px(config.sonar.fan_height_px)
    image = np.zeros((h, w), np.uint8)
    image[h // 2 - 3 : h // 2, :] = 255  # a bright band half way out: a wall at ~5 m
    return SonarFrame(t, image, spec)


def test_bad_messages_raise_and_the_stage_goes_on():
    config = Config()
    spec = config.sonar.spec()
    perception = Perception(config)
    q = quat_from_euler(0, 0, 0)
    for k in range(5):
        t = 0.05 * k
        perception.on_odometry(Odometry(t, Pose([0, 0, -3], q), ZERO))
        perception.on_tilt(TiltAngle(t, 0.0))
    with pytest.raises(ValueError, match=r"Odometry.t_s"):
        perception.on_odometry(Odometry(0.1, Pose([9, 9, -3], q), ZERO))  # goes back in time
    with pytest.raises(ValueError, match=r"Pose.position_m"):
        Odometry(0.3, Pose([np.nan, 0, -3], q), ZERO)  # a NaN pose never becomes a message
    with pytest.raises(ValueError, match=r"SonarFrame.image"):
        SonarFrame(0.2, np.zeros((10, 10), np.float32), spec)
    with pytest.raises(ValueError, match="image"):
        perception.extractor.extract(np.zeros((10, 10, 3), np.uint8), range_max_m=10.0)
    with pytest.raises(ValueError, match="frame"):
        perception.on_sonar(TiltAngle(0.2, 0.0))
    result = perception.on_sonar(_frame(0.2, config, spec))
    assert result.cloud_delta is not None and perception.map.counts["raw"] > 20
    assert not result.dropped and result.drop_reason == "" and len(result.frontier) == len(result.world_points_m)
    assert set(result.timings_ms) == {"frontier", "projection", "map"}
    ahead = result.world_points_m[:, 0] - 0.3  # the sonar sits 0.3 m ahead of the body origin
    assert np.median(ahead) == pytest.approx(5.0, abs=0.05)
    assert perception.projector.dropped_total == 0


def test_a_frame_without_a_pose_near_it_is_dropped_with_its_reason():
    config = Config()
    spec = config.sonar.spec()
    perception = Perception(config)
    perception.on_odometry(Odometry(0.0, Pose([0, 0, -3], quat_from_euler(0, 0, 0)), ZERO))
    perception.on_tilt(TiltAngle(0.0, 0.0))
    result = perception.on_sonar(_frame(1.0, config, spec))
    assert result.dropped and "odometry" in result.drop_reason
    assert len(result.frontier) > 20  # the frontier was found; only its projection failed
    assert result.world_points_m is None and result.cloud_delta is None and result.removed == 0
    assert set(result.timings_ms) == {"frontier", "projection"}
    assert perception.projector.dropped_total == 1 and perception.map.counts["raw"] == 0
