"""The pose sources: the filter's noise reduction, gating of NaN and jumps, reset, yaw wrap, the
paper's smoother, the config switch, and a closed loop where corrupted odometry never reaches
the MPC."""

import math

import numpy as np
import pytest

from core.config import Config
from core.control.estimator import Estimator, OdometrySmoother, make_pose_source, state_from_odometry, world_velocity
from core.geometry import quat_from_euler
from core.types import Odometry, Pose, Twist
from sim.odometry import OdometrySensor

RATE_HZ = 20.0


def _truth(t: float, *, speed=0.3, yaw=0.4, yaw_rate=0.0) -> np.ndarray:
    """A straight (or steadily turning) run at constant body speed, depth 4 m."""
    s = np.zeros(12)
    psi = yaw + yaw_rate * t
    if yaw_rate == 0.0:
        s[0:2] = speed * t * math.cos(yaw), speed * t * math.sin(yaw)
    else:
        radius = speed / yaw_rate
        s[0:2] = radius * (math.sin(psi) - math.sin(yaw)), -radius * (math.cos(psi) - math.cos(yaw))
    s[2] = -4.0
    s[5] = math.remainder(psi, 2.0 * math.pi)
    s[6] = speed
    s[11] = yaw_rate
    return s


def _forged(message: Odometry, position) -> Odometry:
    """A message from a sloppy source that bypassed Odometry's own checks."""
    pose = object.__new__(Pose)
    object.__setattr__(pose, "position_m", np.asarray(position, dtype=float))
    object.__setattr__(pose, "quaternion_wxyz", message.pose.quaternion_wxyz)
    out = object.__new__(Odometry)
    object.__setattr__(out, "t_s", message.t_s)
    object.__setattr__(out, "pose", pose)
    object.__setattr__(out, "twist", message.twist)
    return out


def _rms(errors) -> float:
    e = np.asarray(errors)
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


@pytest.mark.parametrize("seed", [1, 2])
def test_filter_cuts_white_odometry_error_on_a_straight_run_at_least_3x(seed):
    config = Config().updated({"odometry": {"sigma_m": 0.25, "noise": "white"}, "estimator": {"enabled": True}})
    sensor = OdometrySensor(config.odometry, seed=seed)
    est = make_pose_source(config)
    smoother = make_pose_source(config.set("estimator.enabled", False))
    raw, filt, smooth = [], [], []
    for k in range(int(60.0 * RATE_HZ)):
        t = k / RATE_HZ
        truth = _truth(t)
        msg = sensor.measure(t, truth)
        a, b = est.on_odometry(msg).odometry, smoother.on_odometry(msg).odometry
        assert b is not None
        if t >= 5.0 and a is not None:
            raw.append(msg.pose.position_m - truth[0:3])
            filt.append(a.pose.position_m - truth[0:3])
            smooth.append(b.pose.position_m - truth[0:3])
    assert _rms(raw) == pytest.approx(0.25 * math.sqrt(2.0), rel=0.1)
    assert _rms(raw) / _rms(filt) >= 3.0
    assert _rms(smooth) < _rms(raw)  # the paper's smoothing helps too, less
    # a gate at chi2 16 (2 dof, tail 3e-4 per group and message) refuses a genuine fix now and then
    assert est.gated <= 0.005 * 60 * RATE_HZ and est.accepted + est.gated == 60 * RATE_HZ


def test_nan_and_jumps_are_gated_counted_and_do_not_move_the_estimate():
    config = Config().set("odometry.sigma_m", 0.25)
    sensor = OdometrySensor(config.odometry, seed=4)
    est = Estimator(config.estimator)
    out = []
    injected = {"nonfinite": 0, "position": 0, "depth": 0}
    for k in range(400):
        t = k / RATE_HZ
        truth = _truth(t)
        msg = sensor.measure(t, truth)
        if k > 100 and k % 37 == 0:
            msg = _forged(msg, [np.nan, msg.pose.position_m[1], msg.pose.position_m[2]])
            injected["nonfinite"] += 1
        elif k > 100 and k % 23 == 0:
            msg = _forged(msg, msg.pose.position_m + np.array([6.0, -3.0, 0.0]))
            injected["position"] += 1
        elif k > 100 and k % 41 == 0:
            msg = _forged(msg, msg.pose.position_m + np.array([0.0, 0.0, 2.0]))
            injected["depth"] += 1
        result = est.on_odometry(msg)
        got = result.odometry
        if got is None:
            assert result.refusal in ("nonfinite", "gated: position", "gated: depth"), result.refusal
            assert result.estimate is not None and np.all(np.isfinite(result.estimate.pose.position_m))
            continue
        assert result.accepted and result.refusal == "" and result.estimate is None
        assert np.all(np.isfinite(got.pose.position_m))
        out.append((t, got.pose.position_m - truth[0:3]))
    for reason, n in injected.items():
        assert est.gate_counts[reason] == n, (reason, est.gate_counts)
    assert est.gated == sum(injected.values()) and est.accepted == 400 - est.gated
    errors = np.array([e for t, e in out if t > 5.0])
    assert np.max(np.linalg.norm(errors, axis=1)) < 0.3  # no jump ever came through
    assert est.resets == 0


def test_a_sustained_jump_is_taken_after_reset_after_s():
    config = Config()
    est = Estimator(config.estimator)
    sensor = OdometrySensor(config.odometry, seed=0)  # sigma 0: exact
    t = 0.0
    for k in range(100):
        t = k / RATE_HZ
        assert est.on_odometry(sensor.measure(t, _truth(t, speed=0.0))).odometry is not None
    moved = _truth(0.0, speed=0.0)
    moved[0] += 8.0  # the vehicle was put elsewhere (a console reset)
    results = []
    for k in range(100, 200):
        t = k / RATE_HZ
        results.append(est.on_odometry(sensor.measure(t, moved)).odometry)
    n_gated = next(i for i, r in enumerate(results) if r is not None)
    assert n_gated * (1.0 / RATE_HZ) == pytest.approx(config.estimator.reset_after_s, abs=0.06)
    assert est.resets == 1
    assert results[-1].pose.position_m[0] == pytest.approx(8.0, abs=0.01)


def test_out_of_order_messages_are_refused():
    est = Estimator(Config().estimator)
    sensor = OdometrySensor(Config().odometry, seed=0)
    assert est.on_odometry(sensor.measure(1.0, _truth(1.0))).odometry is not None
    same = est.on_odometry(sensor.measure(1.0, _truth(1.0)))
    assert same.odometry is None and same.refusal == "out of order" and same.t_s == 1.0
    assert same.estimate is not None and same.estimate.t_s == 1.0  # the filter's estimate stays at its last time
    assert est.on_odometry(sensor.measure(0.5, _truth(0.5))).odometry is None
    assert est.gate_counts["out_of_order"] == 2


def test_yaw_through_plus_minus_pi_stays_continuous_and_is_not_gated():
    config = Config().set("odometry.sigma_m", 0.1)
    sensor = OdometrySensor(config.odometry, seed=5)
    est = Estimator(config.estimator)
    worst = 0.0
    for k in range(int(40.0 * RATE_HZ)):  # 0.2 rad/s from 2.5 rad: crosses pi after ~3 s, twice round
        t = k / RATE_HZ
        truth = _truth(t, speed=0.3, yaw=2.5, yaw_rate=0.2)
        got = est.on_odometry(sensor.measure(t, truth)).odometry
        assert got is not None
        psi = state_from_odometry(got)[5]
        worst = max(worst, abs(math.remainder(psi - truth[5], 2.0 * math.pi)))
    assert worst < math.radians(1.0) and est.gated == 0


def test_smoother_averages_positions_and_passes_the_rest():
    config = Config()
    smoother = OdometrySmoother(config.sync)
    quat = quat_from_euler(0.0, 0.0, 0.7)
    rng = np.random.default_rng(0)
    outs = []
    for k in range(200):
        msg = Odometry(
            k / RATE_HZ,
            Pose(np.array([1.0, 2.0, -3.0]) + rng.normal(0, 0.2, 3), quat),
            Twist([0.1, 0.0, 0.0], [0.0, 0.0, 0.05]),
        )
        got = smoother.on_odometry(msg).odometry
        outs.append(got.pose.position_m)
        np.testing.assert_array_equal(got.pose.quaternion_wxyz, quat)
        np.testing.assert_array_equal(got.twist.linear_m_s, msg.twist.linear_m_s)
    spread = np.std(np.asarray(outs[50:]), axis=0)
    assert np.all(spread < 0.2 / 1.5)  # sigma 0.15 s at 20 Hz averages ~5 samples
    off = OdometrySmoother(config.sync.__class__(odom_smoothing_sigma_s=0.0))
    msg = Odometry(0.0, Pose([1.0, 2.0, 3.0], quat), Twist([0, 0, 0], [0, 0, 0]))
    np.testing.assert_array_equal(off.on_odometry(msg).odometry.pose.position_m, [1.0, 2.0, 3.0])
    refused = off.on_odometry(_forged(msg, [np.nan, 0.0, 0.0]))
    assert refused.odometry is None and refused.refusal == "nonfinite" and refused.estimate is None and off.gated == 1
    assert off.on_odometry(msg).refusal == "out of order"


def test_smoother_lag_and_its_velocity_propagation():
    config = Config()
    plain, propagated = OdometrySmoother(config.sync), OdometrySmoother(config.sync, propagate=True)
    sensor = OdometrySensor(config.odometry, seed=0)
    for k in range(100):
        t = k / RATE_HZ
        msg = sensor.measure(t, _truth(t, speed=0.4, yaw=0.0))
        a, b = plain.on_odometry(msg).odometry, propagated.on_odometry(msg).odometry
    true_x = 0.4 * t
    sigma = config.sync.odom_smoothing_sigma_s
    assert true_x - a.pose.position_m[0] == pytest.approx(0.4 * sigma * math.sqrt(2.0 / math.pi), rel=0.25)
    assert abs(b.pose.position_m[0] - true_x) < 0.005


def test_the_config_switch_picks_the_source():
    assert isinstance(make_pose_source(Config()), OdometrySmoother)
    assert isinstance(make_pose_source(Config().set("estimator.enabled", True)), Estimator)


@pytest.mark.slow
def test_closed_loop_never_feeds_nan_or_jumps_to_the_mpc():
    from sim.bench.control import open_water_scenario, run_closed_loop

    scenario = open_water_scenario(overrides={"odometry": {"sigma_m": 0.25}, "estimator": {"enabled": True}})
    config = scenario.config()
    start = np.array(scenario.start_m)
    target = np.array([start[0] + 2.0, start[1], start[2], 0.0])
    count = {"n": 0, "bad": 0}

    def corrupt(msg):
        count["n"] += 1
        if count["n"] > 40 and count["n"] % 29 == 0:
            count["bad"] += 1
            return _forged(msg, [np.nan, np.nan, np.nan])
        if count["n"] > 40 and count["n"] % 17 == 0:
            count["bad"] += 1
            return _forged(msg, msg.pose.position_m + np.array([5.0, 5.0, 0.0]))
        return msg

    run = run_closed_loop(
        config=config,
        scenario=scenario,
        reference=lambda t: target,
        seconds=15.0,
        pose="odometry",
        odometry_hook=corrupt,
    )
    fed, truth = run["fed"], run["truth"]
    est = run["pose_source"]
    assert count["bad"] > 10 and est.gated == count["bad"]
    assert np.all(np.isfinite(fed))
    assert np.max(np.linalg.norm(np.diff(fed[:, 0:3], axis=0), axis=1)) < 0.2  # no jump per tick
    assert np.max(np.linalg.norm(fed[:, 0:3] - truth[:, 0:3], axis=1)) < 0.5
    assert run["mpc"].failures == 0
    assert np.linalg.norm(truth[-1, 0:3] - target[0:3]) < 0.15


def test_state_from_odometry_turns_the_body_velocity_into_the_world():
    q = quat_from_euler(0.0, 0.0, math.pi / 2)
    odo = Odometry(1.0, Pose([1.0, 2.0, -3.0], q), Twist([0.3, 0.0, 0.1], [0.0, 0.0, 0.2]))
    state = state_from_odometry(odo)
    assert state.shape == (12,)
    np.testing.assert_allclose(state[0:3], [1.0, 2.0, -3.0])
    assert state[5] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(state[6:12], [0.3, 0.0, 0.1, 0.0, 0.0, 0.2])  # the twist stays in B
    np.testing.assert_allclose(world_velocity(state), [0.0, 0.3, 0.1], atol=1e-12)
