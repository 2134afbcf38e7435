"""ICNN, JCBB and hybrid on constructed cases where the right answer is known."""

from __future__ import annotations

import numpy as np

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
