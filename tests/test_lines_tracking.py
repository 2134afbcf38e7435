"""Sequential line tracking (graphloc.lines.tracking): prediction as a prior, corridors, refused jumps."""

import gtsam
import numpy as np

from graphloc.lines.factor import LineMeasurements
from graphloc.lines.tracking import LineTracker, apply_correction, planar_alignment


def _corridor(pose_true: gtsam.Pose3, cross: bool, n: int = 10):
    """Points (body frame) on walls y = +-8 (and, with ``cross``, a wall x = 30), seen from the true pose."""
    walls = [(np.array([0.0, -1.0]), np.array([0.0, 8.0])), (np.array([0.0, 1.0]), np.array([0.0, -8.0]))]
    if cross:
        walls.append((np.array([-1.0, 0.0]), np.array([30.0, 0.0])))
    pts, nrm, anc = [], [], []
    Tinv = pose_true.inverse()
    for nv, a in walls:
        u = np.array([-nv[1], nv[0]])
        w = a + np.outer(np.linspace(-6, 6, n), u)  # 12 m of wall
        pts.append(np.stack([Tinv.transformFrom(np.array([p[0], p[1], 0.0])) for p in w]))
        nrm.append(np.repeat(nv[None], n, 0))
        anc.append(np.repeat(a[None], n, 0))
    N = n * len(walls)
    return LineMeasurements(np.concatenate(pts), np.concatenate(nrm), np.concatenate(anc), np.full(N, 0.1),
                            np.zeros(N, np.int64), np.repeat(np.arange(len(walls)), n))


def test_alignment_with_walls_all_round_recovers_the_displacement():
    truth = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), gtsam.Point3(5.0, 1.0, 0.0))
    m = _corridor(truth, cross=True)
    guess = gtsam.Pose3(gtsam.Rot3.Yaw(0.1 - 0.04), gtsam.Point3(5.8, 0.3, 0.0))
    x, A = planar_alignment(guess, [], np.zeros((0, 2)), m)
    fixed = apply_correction(guess, x)
    np.testing.assert_allclose(fixed.translation()[:2], [5.0, 1.0], atol=1e-3)
    assert abs(fixed.rotation().yaw() - 0.1) < 1e-4
    assert np.linalg.eigvalsh(A).min() > 1.0


def test_corridor_keeps_the_along_street_axis_from_the_prediction():
    truth = gtsam.Pose3(gtsam.Rot3.Yaw(0.0), gtsam.Point3(5.0, 1.0, 0.0))
    m = _corridor(truth, cross=False)
    guess = gtsam.Pose3(gtsam.Rot3.Yaw(0.03), gtsam.Point3(6.5, 0.2, 0.0))  # 1.5 m along, 0.8 m across
    assert planar_alignment(guess, [], np.zeros((0, 2)), m) is None  # two parallel walls: along-street is free
    P = np.diag([1.0, 1.0, 0.02 ** 2])
    x, A = planar_alignment(guess, [], np.zeros((0, 2)), m, prior_cov=P)
    fixed = apply_correction(guess, x)
    assert abs(fixed.translation()[1] - 1.0) < 0.02  # across: from the walls (0.8 m off before)
    assert abs(fixed.rotation().yaw()) < 3e-3  # from 0.03 rad
    # along: the yaw correction about the body origin moves it a little, the walls not at all
    assert abs(fixed.translation()[0] - 6.5) < 0.05
    cov = np.linalg.inv(A)
    assert cov[0, 0] > 0.9 and cov[1, 1] < 0.01


def test_tracker_carries_the_correction_and_refuses_a_jump():
    truth = gtsam.Pose3(gtsam.Rot3.Yaw(0.0), gtsam.Point3(5.0, 1.0, 0.0))
    m = _corridor(truth, cross=True)
    T = gtsam.Pose3(gtsam.Rot3.Yaw(0.02), gtsam.Point3(5.6, 0.4, 0.0))  # the drifted estimate
    tr = LineTracker(sigma_xy=2.0, sigma_yaw=0.05)
    tr.predict(T)
    assert tr.update(T, [], np.zeros((0, 2)), m, robust_k=2.0, max_step=2.5)
    np.testing.assert_allclose(tr.C.compose(T).translation()[:2], [5.0, 1.0], atol=1e-3)
    assert np.sqrt(tr.P[0, 0]) < 0.1
    # 10 m further on the same drifted estimate: the correction carries over, the covariance grew with distance
    T2 = T.compose(gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(10.0, 0.0, 0.0)))
    P0 = tr.P.copy()
    pred = tr.predict(T2)
    assert abs(pred.translation()[1] - 1.0) < 0.05  # the yaw correction carried too: no sideways drift
    assert np.all(np.diag(tr.P) > np.diag(P0))
    # walls that would need a 2 m, 6 deg jump now that the tracker is sure: refused and counted
    wrong = _corridor(gtsam.Pose3(gtsam.Rot3.Yaw(-0.1), gtsam.Point3(pred.x() - 2.0, pred.y() + 0.5, 0.0)), cross=True)
    assert not tr.update(T2, [], np.zeros((0, 2)), wrong, robust_k=2.0, max_step=2.5)
    assert tr.rejected == 1 and tr.updates == 1
