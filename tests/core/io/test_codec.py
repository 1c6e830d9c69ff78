"""The bytes of each channel: every message type round-trips through a recording exactly, and
the point-cloud layout is lossless."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.io.codec import decode_cloud, encode_cloud
from core.io.reader import check_recording, read_recording
from core.io.schemas import TOPICS
from core.io.snapshot import StartSnapshot
from core.io.writer import Recorder
from core.types import (
    AutonomyEvent,
    Cloud,
    ConfigChange,
    Pose,
    SonarSpec,
    StepOutput,
    ThrustCommand,
    TiltCommand,
    Twist,
)


def _same(a, b) -> bool:
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, ConfigChange):
        return a.t_s == b.t_s and a.config.to_dict() == b.config.to_dict()
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, (Pose, Twist, SonarSpec)):
            if isinstance(x, SonarSpec):
                assert x == y
            else:
                assert _same(x, y)
        elif isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None, name
            assert x.dtype == y.dtype and np.array_equal(x, y), name
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y)
        else:
            assert x == y, (name, x, y)
    return True


@pytest.mark.parametrize("compression,threaded", [("zstd", True), ("lz4", False), ("none", True)])
def test_every_message_type_round_trips_exactly(tmp_path, all_messages, compression, threaded):
    rng = np.random.default_rng(7)
    _spec, messages, cloud, traj, hold = all_messages(rng)
    path = tmp_path / "all.mcap"
    with Recorder(path, compression=compression, threaded=threaded, polar=True) as rec:
        for m in messages:
            rec.write(m)
        rec.write_step(
            StepOutput(
                t_s=1.2,
                cloud_delta=cloud,
                trajectory=traj,
                prediction=rng.normal(size=(3, 12)),
                thrust=ThrustCommand(1.2, np.ones(4), np.arange(6.0)),
                tilt=TiltCommand(1.2),
                events=[AutonomyEvent(1.2, "replanned", "periodic")],
                timings_ms={"planner": 3.5},
            )
        )
        rec.write_step(StepOutput(t_s=1.3, trajectory=hold))
        rec.write_cloud(cloud, t_s=1.4, snapshot=True)
        start = StartSnapshot(t_s=1.5, cloud=cloud, emergency_stop=True, waypoint_index=3)
        rec.write_snapshot(start)
    got = list(read_recording(path, strict=True))
    values = [r.value for r in got]
    for original, back in zip(messages, values[: len(messages)], strict=True):
        assert _same(original, back)
    rest = values[len(messages) :]
    kinds = [type(v).__name__ for v in rest]
    assert kinds == [
        "Cloud",
        "Trajectory",
        "MpcPrediction",
        "ThrustCommand",
        "TiltCommand",
        "AutonomyEvent",
        "StageTimings",
        "Trajectory",
        "Cloud",
        "StartSnapshot",
    ]
    assert _same(rest[0], cloud) and _same(rest[-2], cloud)
    assert _same(rest[1], traj) and _same(rest[7], hold) and rest[7].is_hold
    assert _same(rest[-1].cloud, cloud) and rest[-1].emergency_stop and rest[-1].waypoint_index == 3
    assert got[-2].topic == "/map/cloud" and got[-1].topic == "/snapshot/state" and got[0].topic == "/config"
    report = check_recording(path)
    assert report["complete"] and report["error"] is None and report["compressions"] == {compression: report["chunks"]}
    assert set(report["messages_by_topic"]) == set(TOPICS)  # every topic was exercised


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float32, st.tuples(st.integers(0, 30), st.just(3)), elements=st.floats(-1e6, 1e6, width=32)),
    st.floats(-1e9, 1e9),
)
def test_cloud_encoding_is_lossless(points, t0):
    n = points.shape[0]
    cloud = Cloud(points, t0 + np.arange(n) / 3.0, (np.arange(n) * 37 % 256).astype(np.uint8))
    back = decode_cloud(encode_cloud(cloud, t_s=1.0))
    assert np.array_equal(back.points_m, cloud.points_m) and back.points_m.dtype == np.float32
    assert np.array_equal(back.t_s, cloud.t_s) and np.array_equal(back.intensity, cloud.intensity)
