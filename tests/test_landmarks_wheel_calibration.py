"""Wheel calibration states (speed scale, slip per acceleration, yaw-rate scale) for the cone-track odometry."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphloc.config import ImuConfig, WheelOdometryConfig
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.imu import ImuFrontend
from graphloc.frontend.wheel_calibration import S, calibrated_odometry_factor, corrected_twist
from graphloc.frontend.wheel_odometry import WheelOdometryFrontend, integrate_twist
from graphloc.graph.pose_graph import PoseGraph, X
from graphloc.types import ImuSample, WheelOdometry


def _numeric_jacobians(f: gtsam.CustomFactor, values: gtsam.Values, eps: float = 1e-6) -> list[np.ndarray]:
    keys = list(f.keys())
    e0 = f.unwhitenedError(values)
    out = []
    for n, key in enumerate(keys):
        dim = 6 if n < 2 else 3
        J = np.zeros((6, dim))
        for d in range(dim):
            v = gtsam.Values(values)
            delta = np.zeros(dim)
            delta[d] = eps
            if n < 2:
                v.update(key, values.atPose3(key).retract(delta))
            else:
                v.update(key, values.atVector(key) + delta)
            J[:, d] = (f.unwhitenedError(v) - e0) / eps
        out.append(J)
    return out


def test_calibrated_factor_jacobians_match_numeric() -> None:
    delta = gtsam.Pose3(gtsam.Rot3.Ypr(0.08, 0.01, -0.02), gtsam.Point3(0.8, 0.03, 0.01))
    f = calibrated_odometry_factor(0, 1, 0, delta, 4.0, gtsam.noiseModel.Unit.Create(6))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.02, 0.01), gtsam.Point3(1, 2, 0)))
    v.insert(X(1), v.atPose3(X(0)).compose(gtsam.Pose3(gtsam.Rot3.Ypr(0.07, 0.0, 0.0), gtsam.Point3(0.78, 0.02, 0))))
    v.insert(S(0), np.array([0.01, 0.012, 0.02]))
    lin = f.linearize(v)
    A, _ = lin.jacobian()
    num = np.hstack(_numeric_jacobians(f, v))
    assert np.allclose(A, num, atol=1e-4)


def test_true_calibration_gives_zero_error() -> None:
    """A step measured with scale, slip and yaw-rate errors is exactly the truth once corrected."""
    true = gtsam.Pose3.Expmap(np.array([0, 0, 0.08, 0.8, 0, 0]))
    c = np.array([0.01, 0.01, 0.02])
    accel = 5.0
    xi = gtsam.Pose3.Logmap(true)
    meas = np.array(xi)
    meas[:3] *= 1 + c[2]  # the wheels read w (1 + c_w) and v (1 + c_v)(1 + k a)
    meas[3:] *= (1 + c[0]) * (1 + c[1] * accel)
    f = calibrated_odometry_factor(0, 1, 0, gtsam.Pose3.Expmap(meas), accel, gtsam.noiseModel.Unit.Create(6))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3())
    v.insert(X(1), true)
    v.insert(S(0), c)
    assert np.abs(f.unwhitenedError(v)).max() < 1e-9
    assert np.allclose(corrected_twist(meas, accel, c), xi)


def test_linear_twist_integration_has_no_half_sample_lag() -> None:
    """Yaw rate ramping at 2.4 rad/s^2, sampled at 50 Hz: holding lags, interpolating does not."""
    t = np.arange(0, 1.0, 0.02)
    tw = [np.array([10.0, 0, 0, 0, 0, 2.4 * ti]) for ti in t]
    t0, t1 = 0.3, 0.3 + 1 / 15
    true_yaw = 1.2 * (t1 ** 2 - t0 ** 2)
    hold = integrate_twist(list(t), tw, t0, t1).rotation().yaw()
    lin = integrate_twist(list(t), tw, t0, t1, linear=True).rotation().yaw()
    assert abs(hold - true_yaw) > 1e-3
    assert abs(lin - true_yaw) < 1e-5


def test_imu_forward_accel_removes_lever_arm() -> None:
    """Turning at 1.2 rad/s at constant speed: the mount 0.8 m ahead feels 1.15 m/s^2 backwards, the body origin nothing."""
    cfg = ImuConfig()
    cfg.extrinsic.xyz = (0.8, 0.2, 0.6)
    fe = ImuFrontend(cfg, FrontendContext())
    w = np.array([0.0, 0.0, 1.2])
    r = np.array([0.8, 0.2, 0.6])
    v = 12.0
    for k in range(100):
        # specific force at the mount: centripetal of the origin's circle (v * w sideways) + lever arm term
        a_origin = np.array([0.0, v * w[2], 0.0])
        f = a_origin + np.cross(w, np.cross(w, r)) + np.array([0, 0, 9.81])
        fe.push(ImuSample(t=k * 0.005, origin="t", accel=f, gyro=w))
    assert fe.forward_accel(0.1, 0.2) == pytest.approx(0.0, abs=1e-9)


def test_calibration_states_recover_simulated_errors() -> None:
    """A straight drive with speed changes: steps from wheels with 1 % scale, 1 %/(m/s^2) slip and
    accelerometer-seen acceleration, position fixes every 10 keyframes: the states find the errors."""
    cfg = WheelOdometryConfig(calibration=True, calibration_segment=1000)
    fe = WheelOdometryFrontend(cfg, FrontendContext())
    rng = np.random.default_rng(3)
    dt = 0.02
    t = np.arange(0, 20.0, dt)
    acc = np.where((t % 4.0) < 2.0, 3.0, -3.0)
    v_true = 8.0 + np.cumsum(acc) * dt
    x_true = np.concatenate([[0.0], np.cumsum(0.5 * (v_true[1:] + v_true[:-1]) * dt)])
    v_meas = v_true * 1.01 * (1 + 0.01 * acc) + rng.standard_normal(len(t)) * 0.005
    for ti, vi in zip(t, v_meas):
        fe.push(WheelOdometry(t=float(ti), origin="t", twist=np.array([vi, 0, 0, 0, 0, 0.0])))
    fe.hints.forward_accel = lambda a, b: float(np.interp(0.5 * (a + b), t, acc))
    pg = PoseGraph()
    kt = np.arange(0.1, 19.5, 1 / 15)
    for i, tk in enumerate(kt):
        pg.add_keyframe(float(tk), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(float(np.interp(tk, t, x_true)) * 1.05, 0, 0)))
        fe.on_keyframe(pg, i)
        if i % 10 == 0:
            p = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(float(np.interp(tk, t, x_true)), 0, 0))
            pg.add(gtsam.PriorFactorPose3(X(i), p, gtsam.noiseModel.Isotropic.Sigma(6, 0.02)), "fix")
    res = gtsam.LevenbergMarquardtOptimizer(pg.graph, pg.values).optimize()
    c = res.atVector(S(0))
    assert c[0] == pytest.approx(0.01, abs=0.002)
    assert c[1] == pytest.approx(0.01, abs=0.002)
    err = [abs(res.atPose3(X(i)).x() - np.interp(tk, t, x_true)) for i, tk in enumerate(kt)]
    assert np.mean(err) < 0.01


def test_twist_integration_to_many_ends_matches_one_at_a_time() -> None:
    """One pass to every detection time of a sweep gives what each integration from t0 alone gives:
    the same pieces, so the same poses to the last bit (ends before t0, past the last stamp and
    exactly on a stamp included)."""
    from graphloc.frontend.wheel_odometry import integrate_twist_to

    rng = np.random.default_rng(3)
    t = list(np.cumsum(rng.uniform(0.005, 0.03, 40)))
    tw = [rng.normal(size=6) for _ in t]
    for linear in (False, True):
        t0 = float(t[5] + 0.004)
        ends = sorted([t0 - 0.01, t0 + 0.001, float(t[9]), float(t[12]) + 0.002, float(t[-1]) + 0.05])
        many = integrate_twist_to(t, tw, t0, ends, linear)
        assert len(many) == len(ends)
        for e, m in zip(ends, many):
            assert np.array_equal(m.matrix(), integrate_twist(t, tw, t0, e, linear).matrix())
        assert np.array_equal(many[0].matrix(), np.eye(4))  # an end before t0: no motion
        assert not np.allclose(many[-1].matrix(), many[-2].matrix())
