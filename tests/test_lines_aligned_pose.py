"""Building lines as a compiled between factor: the map-frame algebra, the alignment, and what it leaves free."""

import gtsam
import numpy as np

from graphloc.lines.aligned_pose import aligned_pose, map_frame_prior_covariance, offset_about_centre
from graphloc.lines.factor import LineMeasurements

X, M = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.M


def _walls(pose_pub: gtsam.Pose3, rng, n=40):
    """Points seen from the body at ``pose_pub`` on two published walls (x = 10 and y = 6), in the body frame."""
    ys = rng.uniform(-5, 5, n // 2)
    xs = rng.uniform(-4, 8, n - n // 2)
    z = rng.uniform(1.5, 4.0, n)
    world = np.vstack([np.column_stack([np.full(n // 2, 10.0), ys]), np.column_stack([xs, np.full(n - n // 2, 6.0)])])
    wp = np.column_stack([world, z])
    T = pose_pub.inverse().matrix()
    body = wp @ T[:3, :3].T + T[:3, 3]
    normal = np.vstack([np.tile([-1.0, 0.0], (n // 2, 1)), np.tile([0.0, -1.0], (n - n // 2, 1))])
    anchor = np.vstack([np.tile([10.0, 0.0], (n // 2, 1)), np.tile([0.0, 6.0], (n - n // 2, 1))])
    building = np.r_[np.zeros(n // 2, int), np.ones(n - n // 2, int)]
    m = LineMeasurements(body, normal, anchor, np.full(n, 0.3), np.zeros(n, np.int64), np.arange(n) // 4)
    return m, building


def test_offset_about_centre_inverts_the_map_frame():
    c = np.array([350.0, -120.0])
    D = gtsam.Pose2(1.2, -0.7, np.radians(0.8))  # published minus true about c
    C = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(c[0], c[1], 0.0))
    D3 = gtsam.Pose3(gtsam.Rot3.Yaw(D.theta()), gtsam.Point3(D.x(), D.y(), 0.0))
    Mw = C.compose(D3.inverse()).compose(C.inverse())  # world_T_published
    got, _ = offset_about_centre(Mw, c)
    assert abs(got.x() - 1.2) < 1e-9 and abs(got.y() + 0.7) < 1e-9 and abs(got.theta() - np.radians(0.8)) < 1e-12
    # the prior's covariance, mapped back about the centre, is the diagonal it was built from
    cov = map_frame_prior_covariance(c, 3.0, np.radians(2.0), 1e-4)
    _, c3 = offset_about_centre(gtsam.Pose3(), c, cov)
    np.testing.assert_allclose(np.sqrt(np.diag(c3)), [3.0, 3.0, np.radians(2.0)], rtol=1e-9)
    assert abs(c3[0, 1]) < 1e-9 and abs(c3[0, 2]) < 1e-9


def test_alignment_recovers_the_published_pose_and_frees_z_roll_pitch():
    rng = np.random.default_rng(5)
    truth = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.01, -0.02), gtsam.Point3(2.0, -1.0, 0.4))
    m, building = _walls(truth, rng)
    start = gtsam.Pose3(gtsam.Rot3.Ypr(0.3 + np.radians(2.0), 0.01, -0.02), gtsam.Point3(2.6, -1.4, 0.4))
    Z, cov = aligned_pose(start, m, building, building_sigma=0.0, free_sigma=1e3)
    assert np.linalg.norm(Z.translation()[:2] - truth.translation()[:2]) < 1e-6
    assert abs(Z.rotation().yaw() - truth.rotation().yaw()) < 1e-7
    assert abs(Z.translation()[2] - 0.4) < 1e-12  # height untouched
    # world-axes sigmas: z and the tilt free, x / y / yaw tight
    G = np.zeros((6, 6))
    Rn = Z.rotation().matrix()
    G[:3, :3], G[3:, 3:] = Rn, Rn
    Cw = G @ cov @ G.T
    s = np.sqrt(np.diag(Cw))
    assert s[0] > 900 and s[1] > 900 and s[5] > 900
    assert s[2] < 0.03 and s[3] < 0.1 and s[4] < 0.1


def test_one_shift_per_building_is_not_averaged_away():
    rng = np.random.default_rng(6)
    truth = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), gtsam.Point3(1.0, 0.5, 0.0))
    m, building = _walls(truth, rng, n=200)
    _, c0 = aligned_pose(truth, m, building, building_sigma=0.0, free_sigma=1e3)
    _, c1 = aligned_pose(truth, m, building, building_sigma=0.5, free_sigma=1e3)
    s0, s1 = np.sqrt(np.diag(c0))[3:5], np.sqrt(np.diag(c1))[3:5]
    # 200 points make the fit's own sigma small; two buildings each 0.5 m off keep it near 0.5 m per axis
    assert s0.max() < 0.06
    assert np.all(s1 > 0.45) and np.all(s1 < 0.55)


def test_between_factor_moves_the_pose_not_its_height():
    """In a graph: a keyframe pulled by the factor to the walls keeps its z, roll and pitch from its prior."""
    rng = np.random.default_rng(7)
    truth = gtsam.Pose3(gtsam.Rot3.Ypr(0.2, 0.0, 0.0), gtsam.Point3(1.0, 2.0, 0.0))
    m, building = _walls(truth, rng)
    drifted = gtsam.Pose3(gtsam.Rot3.Ypr(0.2 + np.radians(3), 0.002, -0.001), gtsam.Point3(2.5, 1.0, 3.0))
    Z, cov = aligned_pose(drifted, m, building, building_sigma=0.0, free_sigma=1e3)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    v.insert(M(0), gtsam.Pose3())
    v.insert(X(0), drifted)
    g.add(gtsam.PriorFactorPose3(M(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    g.add(gtsam.BetweenFactorPose3(M(0), X(0), Z, gtsam.noiseModel.Gaussian.Covariance(cov)))
    # the other sensors' say: tight on roll, pitch and z, loose on x, y and yaw
    g.add(gtsam.PriorFactorPose3(X(0), drifted, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1.0, 5.0, 5.0, 0.01]))))
    out = gtsam.LevenbergMarquardtOptimizer(g, v).optimize().atPose3(X(0))
    # the alignment projects the points with the drifted tilt (2 mrad at 1.5-4 m above the body origin)
    assert np.linalg.norm(out.translation()[:2] - truth.translation()[:2]) < 0.02
    assert abs(out.rotation().yaw() - truth.rotation().yaw()) < 2e-3
    assert abs(out.translation()[2] - 3.0) < 5e-3  # the lines did not move z (2 mrad tilt x 1.5 m moved: 3 mm)
    assert abs(out.rotation().roll() - drifted.rotation().roll()) < 5e-4  # the tilt, decomposed at another yaw
    assert abs(out.rotation().pitch() - drifted.rotation().pitch()) < 5e-4


def test_one_wall_constrains_its_distance_and_leaves_the_rest_free():
    """A single facade (x = 10) fixes the distance to it; along it the estimate stays, with ~free_sigma."""
    rng = np.random.default_rng(8)
    truth = gtsam.Pose3(gtsam.Rot3.Yaw(0.0), gtsam.Point3(1.0, 0.5, 0.0))
    m, building = _walls(truth, rng, n=40)
    keep = m.normal[:, 0] != 0  # the x = 10 wall only
    one = LineMeasurements(m.points[keep], m.normal[keep], m.anchor[keep], m.sigma[keep], m.area[keep], m.segment[keep])
    start = gtsam.Pose3(gtsam.Rot3.Yaw(0.0), gtsam.Point3(1.4, 0.9, 0.0))
    Z, cov = aligned_pose(start, one, building[keep], building_sigma=0.0, free_sigma=1e3)
    assert abs(Z.translation()[0] - 1.0) < 1e-6  # across the wall: onto it
    assert abs(Z.translation()[1] - 0.9) < 1e-3  # along the wall: where it was
    s = np.sqrt(np.diag(cov))
    assert s[3] < 0.1 and s[4] > 100  # body x tight, body y (along the wall) free
