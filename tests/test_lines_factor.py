"""Point-to-line factor (Jacobians vs numerical differences, recovery), RIT pose correction, association gates."""

import gtsam
import numpy as np
import pytest

from graphloc.config.buildings import AssociationConfig
from graphloc.lines.association import associate
from graphloc.lines.factor import LineMeasurements, line_error, line_factor, pose_correction, robust_residual

X, O = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.O


def _meas(rng, n=12):
    # points on two perpendicular walls (x = 10 facing -x, y = 6 facing -y), body frame near the origin
    ys = rng.uniform(-5, 5, n // 2)
    xs = rng.uniform(-4, 8, n - n // 2)
    pts = np.vstack([np.column_stack([np.full(n // 2, 10.0), ys, rng.uniform(0.5, 3, n // 2)]),
                     np.column_stack([xs, np.full(n - n // 2, 6.0), rng.uniform(0.5, 3, n - n // 2)])])
    normal = np.vstack([np.tile([-1.0, 0.0], (n // 2, 1)), np.tile([0.0, -1.0], (n - n // 2, 1))])
    anchor = np.vstack([np.tile([10.0, 0.0], (n // 2, 1)), np.tile([0.0, 6.0], (n - n // 2, 1))])
    area = (np.arange(n) % 2).astype(np.int64)
    return LineMeasurements(pts, normal, anchor, np.full(n, 0.3), area, np.arange(n) // 2)


@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
def test_jacobians_match_numerical_differences(robust):
    rng = np.random.default_rng(3)
    m = _meas(rng)
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.05, -0.03, 0.4), gtsam.Point3(0.7, -0.4, 0.2))
    offs = [gtsam.Pose2(0.8, -0.5, 0.02), gtsam.Pose2(-0.3, 0.2, -0.01)]
    centres = np.array([[5.0, 2.0], [-3.0, 1.0]])
    e, Hp, Ho = line_error(pose, offs, centres, m, robust, 1.0, jacobians=True)
    assert np.abs(e).max() > 1.0  # residuals large enough that the kernels are non-linear
    h = 1e-6
    num = np.zeros_like(Hp)
    for j in range(6):
        d = np.zeros(6)
        d[j] = h
        num[:, j] = (line_error(pose.retract(d), offs, centres, m, robust, 1.0)
                     - line_error(pose.retract(-d), offs, centres, m, robust, 1.0)) / (2 * h)
    np.testing.assert_allclose(Hp, num, atol=1e-6)
    for a in range(2):
        numo = np.zeros((len(m), 3))
        for j in range(3):
            d = np.zeros(3)
            d[j] = h
            op = list(offs)
            op[a] = offs[a].retract(d)
            om = list(offs)
            om[a] = offs[a].retract(-d)
            numo[:, j] = (line_error(pose, op, centres, m, robust, 1.0) - line_error(pose, om, centres, m, robust, 1.0)) / (2 * h)
        np.testing.assert_allclose(Ho[a], numo, atol=1e-6)


def test_robust_residual_is_the_exact_kernel_cost():
    u = np.linspace(-6, 6, 25)
    e, _ = robust_residual(u, "cauchy", 2.0)
    np.testing.assert_allclose(0.5 * e ** 2, 0.5 * 4.0 * np.log1p((u / 2.0) ** 2))
    e, _ = robust_residual(u, "huber", 1.5)
    a = np.abs(u)
    np.testing.assert_allclose(0.5 * e ** 2, np.where(a <= 1.5, 0.5 * u * u, 1.5 * a - 0.5 * 1.5 ** 2))


def test_factor_pulls_a_displaced_pose_onto_the_walls():
    rng = np.random.default_rng(0)
    m = _meas(rng, 40)
    m = LineMeasurements(m.points, m.normal, m.anchor, m.sigma, np.zeros(len(m), np.int64), m.segment)
    truth = gtsam.Pose3()
    g = gtsam.NonlinearFactorGraph()
    g.add(line_factor(X(0), [], np.zeros((0, 2)), m, "cauchy", 2.0))
    # z, roll, pitch are not seen by vertical walls: hold them with a prior that says nothing about x, y, yaw
    g.add(gtsam.PriorFactorPose3(X(0), truth, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e3, 1e3, 1e3, 1e-3]))))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Yaw(0.05), gtsam.Point3(0.8, -0.6, 0.0)))
    out = gtsam.LevenbergMarquardtOptimizer(g, v).optimize().atPose3(X(0))
    assert np.linalg.norm(out.translation()[:2]) < 1e-6
    assert abs(out.rotation().yaw()) < 1e-7


def test_pose_correction_recovers_a_planar_displacement():
    rng = np.random.default_rng(1)
    m = _meas(rng, 40)
    m = LineMeasurements(m.points, m.normal, m.anchor, m.sigma, np.zeros(len(m), np.int64), m.segment)
    wrong = gtsam.Pose3(gtsam.Rot3.Yaw(-0.04), gtsam.Point3(0.5, 0.9, 0.0))
    # the body-frame points of the true pose (identity) seen from the wrong pose: re-express them
    pts = np.array([wrong.transformTo(p) for p in m.points])
    m2 = LineMeasurements(pts, m.normal, m.anchor, m.sigma, m.area, m.segment)
    corrected, cov = pose_correction(wrong, [], np.zeros((0, 2)), m2, loose_sigma=10.0)
    # from the wrong pose, the points already sit on the walls: no correction is needed
    assert np.linalg.norm(corrected.translation() - wrong.translation()) < 1e-9
    # and from the truth with the wrong pose's points, the correction moves it onto the wrong pose
    back, cov = pose_correction(gtsam.Pose3(), [], np.zeros((0, 2)), m2, loose_sigma=10.0)
    np.testing.assert_allclose(back.translation()[:2], wrong.translation()[:2], atol=1e-6)
    assert back.rotation().yaw() == pytest.approx(-0.04, abs=1e-7)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    # one wall only (all lines parallel): x along the wall is not fixed -> no correction
    one = LineMeasurements(m.points[:20], m.normal[:20], m.anchor[:20], m.sigma[:20], m.area[:20], m.segment[:20])
    assert pose_correction(gtsam.Pose3(), [], np.zeros((0, 2)), one, loose_sigma=10.0) is None


def _edges_street():
    # a street along x between two facades 16 m apart; left block material at y > 8, right at y < -8.
    # material on the left of each edge: the left facade runs +x (y = 8), the right one -x (y = -8).
    return np.array([[-30.0, 8.0, 30.0, 8.0], [30.0, -8.0, -30.0, -8.0]])


def test_parallel_facades_a_street_apart_are_not_confused():
    cfg = AssociationConfig(max_distance=10.0)  # a gate wide enough to reach across the street
    e = _edges_street()
    # a segment seen on the left facade, 1 m off (drift), and one on the right facade
    a = np.array([[-5.0, 9.0], [-4.0, -8.3]])
    b = np.array([[5.0, 9.0], [6.0, -8.3]])
    res = associate(a, b, np.array([0.0, 0.0]), e, np.array([7, 9]), cfg)
    assert res.pairs() == ((0, 7), (1, 9))
    assert res.counts["accepted"] == 2 and res.counts["facing away"] == 0
    # the sensor on the far side of a wall (inside the block) sees no facade: facing gate, counted
    res = associate(a[:1], b[:1], np.array([0.0, 20.0]), e, np.array([7, 9]), cfg)
    assert len(res) == 0 and res.counts["facing away"] == 1


def test_gates_ambiguity_and_one_to_one_are_counted():
    cfg = AssociationConfig(max_distance=2.5, max_angle_deg=8.0, ambiguity_margin=1.0)
    e = np.array([[30.0, -8.0, -30.0, -8.0],   # facade (material at y < -8)
                  [30.0, -9.2, -30.0, -9.2]])  # a parallel facade set back 1.2 m: ambiguous
    a = np.array([[-4.0, -8.5], [0.0, -3.0], [0.0, -8.0]])
    b = np.array([[6.0, -8.5], [10.0, -3.0], [3.0, -3.0]])
    res = associate(a, b, np.zeros(2), e, np.arange(2), cfg)
    assert len(res) == 0
    assert res.counts["ambiguous"] == 1 and res.counts["distance gate"] == 1 and res.counts["angle gate"] == 1
    # one facade, two segments along it: one-to-one keeps the nearer one
    e1 = e[:1]
    a = np.array([[-10.0, -8.3], [2.0, -8.1]])
    b = np.array([[-2.0, -8.3], [9.0, -8.1]])
    res = associate(a, b, np.zeros(2), e1, np.array([4]), cfg)
    assert res.pairs() == ((1, 4),) and res.counts["edge already matched"] == 1
    res = associate(a, b, np.zeros(2), e1, np.array([4]), AssociationConfig(one_to_one=False))
    assert res.pairs() == ((0, 4), (1, 4))
    # collinear pieces of one straight facade are not ambiguous
    e2 = np.array([[30.0, -8.0, 0.0, -8.0], [0.0, -8.0, -30.0, -8.0]])
    res = associate(np.array([[-3.0, -8.2]]), np.array([[4.0, -8.2]]), np.zeros(2), e2, np.arange(2), cfg)
    assert len(res) == 1 and res.counts["ambiguous"] == 0
