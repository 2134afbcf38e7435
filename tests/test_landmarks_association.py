"""ICNN, JCBB and hybrid on constructed cases where the right answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from graphloc.landmarks.association import AssociationProblem, associate, hybrid, icnn, jcbb

LMS = np.array([[5.0, 0.0], [5.0, 0.5], [8.0, 3.0], [8.0, -3.0], [3.0, -2.0]])


def _problem(z, allowed=None, pose_sigma=0.5, R=0.02):
    k, m = len(z), len(LMS)
    return AssociationProblem(np.asarray(z, float), np.tile(np.eye(2) * R ** 2, (k, 1, 1)), LMS,
                              np.tile(np.eye(2) * 1e-4, (m, 1, 1)),
                              np.diag([pose_sigma ** 2, pose_sigma ** 2, 0.01 ** 2]),
                              np.ones((k, m), bool) if allowed is None else allowed)


def test_joint_compatibility_beats_nearest_neighbour():
    # the car is 0.45 m off in y: every detection shifts by +0.45; cone 0 then looks like cone 1
    shift = np.array([0.0, 0.45])
    truth = [0, 2, 3, 4]
    z = LMS[truth] + shift
    pb = _problem(z)
    assert pb.candidates()[0] == 2  # both cone 0 and cone 1 are in its individual gate
    assert icnn(pb).tolist() == [1, 2, 3, 4]  # nearest neighbour takes the wrong one
    a, nodes = jcbb(pb)
    assert a.tolist() == truth and nodes > 0
    h, ran = hybrid(pb)
    assert ran and h.tolist() == truth
    # the joint NIS of the truth is small, of ICNN's answer large
    assert pb.joint_nis([(0, 0), (1, 2), (2, 3), (3, 4)]) < 3.0 < pb.joint_nis([(0, 1), (1, 2), (2, 3), (3, 4)])


def test_unambiguous_case_hybrid_is_icnn():
    z = LMS[[2, 3, 4]] + [0.01, -0.01]
    pb = _problem(z, pose_sigma=0.05)
    assert pb.candidates().tolist() == [1, 1, 1]
    a, ran = hybrid(pb)
    assert not ran and a.tolist() == [2, 3, 4]
    assert associate(pb, "jcbb")[0].tolist() == [2, 3, 4]


def test_gate_and_colour_constraint():
    z = np.array([[5.0, 0.0], [20.0, 20.0]])  # second: nothing near
    allowed = np.ones((2, 5), bool)
    allowed[0, 0] = False  # colour says detection 0 is not cone 0
    pb = _problem(z, allowed=allowed, pose_sigma=0.05)
    assert icnn(pb).tolist() == [-1, -1]  # cone 1 is 0.5 m away: outside the 0.05 m gate; cone 0 forbidden
    pb2 = _problem(z, pose_sigma=0.05)
    assert icnn(pb2).tolist() == [0, -1]


def test_one_landmark_claimed_twice_goes_to_nearer():
    z = np.array([[5.02, 0.0], [5.1, 0.0]])
    pb = _problem(z, pose_sigma=0.2)
    a = icnn(pb)
    assert a[0] == 0 and a[1] != 0


def test_empty_inputs():
    pb = AssociationProblem(np.zeros((0, 2)), np.zeros((0, 2, 2)), LMS, np.tile(np.eye(2), (5, 1, 1)), np.eye(3),
                            np.zeros((0, 5), bool))
    assert icnn(pb).tolist() == [] and jcbb(pb)[0].tolist() == []


def test_pairwise_nis_is_the_full_innovation_covariance_one():
    """The closed form (Woodbury, 2x2 and 3x3 by hand) against nu^T S^-1 nu with S = R + P + J C J^T
    built and inverted in full, and the joint NIS of two pairings against the stacked 4x4 one."""
    rng = np.random.default_rng(3)
    k, m = 4, 6
    z, h = rng.uniform(-8, 8, (k, 2)), rng.uniform(-8, 8, (m, 2))
    A = rng.normal(size=(k, 2, 2)) * 0.1
    R = A @ A.transpose(0, 2, 1) + np.eye(2) * 1e-3
    Bm = rng.normal(size=(m, 2, 2)) * 0.05
    P = Bm @ Bm.transpose(0, 2, 1) + np.eye(2) * 1e-4
    G = rng.normal(size=(3, 3)) * 0.05
    C = G @ G.T + np.diag([1e-3, 1e-3, 1e-4])
    pb = AssociationProblem(z, R, h, P, C, np.ones((k, m), bool))
    J = [np.array([[-1.0, 0.0, hj[1]], [0.0, -1.0, -hj[0]]]) for hj in h]
    for i in range(k):
        for j in range(m):
            nu = z[i] - h[j]
            S = R[i] + P[j] + J[j] @ C @ J[j].T
            assert pb.d2[i, j] == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-9)
    pairs = [(0, 2), (3, 5)]
    nu = np.concatenate([z[i] - h[j] for i, j in pairs])
    Js = np.vstack([J[j] for _, j in pairs])
    S = np.zeros((4, 4))
    for a, (i, j) in enumerate(pairs):
        S[2 * a:2 * a + 2, 2 * a:2 * a + 2] = R[i] + P[j]
    S += Js @ C @ Js.T
    assert pb.joint_nis(pairs) == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-9)
