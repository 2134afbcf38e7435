"""Raw-GNSS factors: analytic Jacobians against numerical ones, the per-row kernel, one evaluation per epoch."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphloc.rawgnss.factors import (
    clock_factor,
    cv_position_factor,
    kernel_sqrt,
    pseudorange_factor,
    range_rate_factor,
)


def _numerical(factor: gtsam.CustomFactor, values: gtsam.Values, eps: float = 1e-6) -> list[np.ndarray]:
    """Central differences of the whitened error in each variable's local coordinates."""
    out = []
    for key in factor.keys():
        try:
            p = values.atPose3(key)
            dim = 6
        except RuntimeError:
            p = values.atVector(key)
            dim = len(p)
        cols = []
        for j in range(dim):
            d = np.zeros(dim)
            d[j] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            if isinstance(p, gtsam.Pose3):
                vp.update(key, p.retract(d))
                vm.update(key, p.retract(-d))
            else:
                vp.update(key, p + d)
                vm.update(key, p - d)
            cols.append((factor.whitenedError(vp) - factor.whitenedError(vm)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


def _analytic(factor: gtsam.CustomFactor, values: gtsam.Values) -> list[np.ndarray]:
    lin = factor.linearize(values)
    A, _ = lin.jacobian()
    out, c = [], 0
    for key in factor.keys():
        dim = 6 if values.exists(key) and _is_pose(values, key) else len(values.atVector(key))
        out.append(A[:, c : c + dim])
        c += dim
    return out


def _is_pose(values: gtsam.Values, key: int) -> bool:
    try:
        values.atPose3(key)
        return True
    except RuntimeError:
        return False


def _scene(n: int = 8, seed: int = 1):
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(0.2, 1.4, n)
    r = 2.2e7
    sat = r * np.column_stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    vel = rng.normal(0, 2000.0, (n, 3))
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.05, 0.7), gtsam.Point3(3.0, -2.0, 1.0))
    return sat, vel, pose, rng


@pytest.mark.parametrize("kernel", ["none", "huber", "cauchy"])
def test_pseudorange_jacobians_match_numerical(kernel):
    sat, _, pose, rng = _scene()
    lever = np.array([0.8, -0.3, 1.2])
    col = np.array([0, 0, 1, 1, 0, 1, 0, 1])
    b = np.array([12.0, -40.0])
    a = pose.translation() + pose.rotation().matrix() @ lever
    rho = np.linalg.norm(sat - a, axis=1) + b[col] + rng.normal(0, 6.0, len(sat))
    rho[3] += 60.0  # one far outlier: the kernel's outer branch is tested too
    B0, B1 = gtsam.Symbol("c", 0).key(), gtsam.Symbol("c", 1).key()
    f = pseudorange_factor(gtsam.Symbol("x", 0).key(), [B0, B1], sat, rho, np.full(len(sat), 3.0), col, lever,
                           kernel, 1.5)
    v = gtsam.Values()
    v.insert(gtsam.Symbol("x", 0).key(), pose.retract(np.array([0.01, 0.02, -0.01, 0.5, -0.3, 0.2])))
    v.insert(B0, np.array([10.0]))
    v.insert(B1, np.array([-35.0]))
    # ranges are 2e7 m: a step of 1e-6 would drown in rounding; the model is flat over a millimetre
    for A, N in zip(_analytic(f, v), _numerical(f, v, eps=1e-3)):
        np.testing.assert_allclose(A, N, atol=1e-5, rtol=1e-4)


def test_range_rate_jacobians_match_numerical():
    sat, vel, pose, rng = _scene()
    lever = np.array([0.5, 0.2, 1.0])
    kx, kv, kd = gtsam.Symbol("x", 0).key(), gtsam.Symbol("u", 0).key(), gtsam.Symbol("d", 0).key()
    rr = rng.normal(0, 500.0, len(sat))
    f = range_rate_factor(kx, kv, kd, sat, vel, rr, np.full(len(sat), 0.5), lever, "huber", 1.5)
    v = gtsam.Values()
    v.insert(kx, pose)
    v.insert(kv, np.array([5.0, -1.0, 0.2]))
    v.insert(kd, np.array([30.0]))
    for A, N in zip(_analytic(f, v), _numerical(f, v, eps=1e-3)):
        np.testing.assert_allclose(A, N, atol=1e-6, rtol=1e-4)


def test_clock_and_motion_jacobians_match_numerical():
    keys = [gtsam.Symbol("c", i).key() for i in range(4)]
    f = clock_factor(*keys, dt=0.5, sigma_m=2.0)
    v = gtsam.Values()
    for k, x in zip(keys, (10.0, 14.0, 7.0, 9.0)):
        v.insert(k, np.array([x]))
    for A, N in zip(_analytic(f, v), _numerical(f, v)):
        np.testing.assert_allclose(A, N, atol=1e-8)
    x0, x1, v0, v1 = (gtsam.Symbol(c, 0).key() for c in "xyuw")
    g = cv_position_factor(x0, x1, v0, v1, dt=1.0, sigma_m=0.5)
    w = gtsam.Values()
    w.insert(x0, gtsam.Pose3(gtsam.Rot3.Yaw(0.3), gtsam.Point3(1, 2, 0)))
    w.insert(x1, gtsam.Pose3(gtsam.Rot3.Yaw(0.5), gtsam.Point3(3, 3, 0.1)))
    w.insert(v0, np.array([1.0, 1.0, 0.0]))
    w.insert(v1, np.array([2.0, 0.5, 0.0]))
    for A, N in zip(_analytic(g, w), _numerical(g, w)):
        np.testing.assert_allclose(A, N, atol=1e-6)


def test_kernel_cost_is_the_m_estimator():
    """0.5 e'^2 equals GTSAM's own Huber and Cauchy loss for every residual."""
    z = np.linspace(-20, 20, 81)
    for name, est in (("huber", gtsam.noiseModel.mEstimator.Huber.Create(1.5)),
                      ("cauchy", gtsam.noiseModel.mEstimator.Cauchy.Create(1.5))):
        e, _ = kernel_sqrt(z, name, 1.5)
        np.testing.assert_allclose(0.5 * e**2, [est.loss(float(x)) for x in z], rtol=1e-9, atol=1e-12)


def test_one_python_call_per_epoch_evaluation():
    """An epoch of 30 satellites is one factor: one error evaluation is one Python call, not 30."""
    sat, _, pose, _ = _scene(n=30, seed=3)
    calls = []
    kx, kb = gtsam.Symbol("x", 0).key(), gtsam.Symbol("c", 0).key()
    rho = np.linalg.norm(sat - pose.translation(), axis=1)
    f = pseudorange_factor(kx, [kb], sat, rho, np.full(30, 3.0), np.zeros(30, int), np.zeros(3))
    v = gtsam.Values()
    v.insert(kx, pose)
    v.insert(kb, np.array([0.0]))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(f)
    import graphloc.rawgnss.factors as fac

    orig = fac.pseudorange_error
    fac.pseudorange_error = lambda *a: calls.append(1) or orig(*a)
    try:
        graph.error(v)
    finally:
        fac.pseudorange_error = orig
    assert f.dim() == 30 and len(calls) == 1
    np.testing.assert_allclose(f.whitenedError(v), 0.0, atol=1e-6)
