"""The rooms of the landmark frontend on their own: a landmark's life (tentative, confirmed, expired),
association through a read-only view of the estimate, and the frontend wiring them into the graph."""

from __future__ import annotations

from collections import Counter

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L

from graphloc.config.landmarks import LandmarkConfig
from graphloc.core.rejections import Rejections
from graphloc.landmarks.lifecycle import LandmarkBook
from graphloc.landmarks.observation import Obs
from graphloc.landmarks.sightings import SightingModel

SIGMA = 0.01  # detection sigma, m


def _book(**association) -> tuple[LandmarkBook, LandmarkConfig]:
    cfg = LandmarkConfig(inputs=["landmark"])
    for k, v in {"use_colour": False, **association}.items():
        setattr(cfg.association, k, v)
    return LandmarkBook(cfg, SightingModel(cfg), Counter(), Rejections()), cfg


def _obs(x: float, y: float, **kw) -> Obs:
    return Obs(0.0, np.array([x, y, 0.0]), np.eye(3) * SIGMA ** 2, None, kw.pop("truth", None), "test", **kw)


def test_a_tentative_landmark_seen_confirm_after_times_is_confirmed():
    book, cfg = _book(confirm_after=3)
    T = gtsam.Pose3()
    assert book.sight_unmatched(0, T, _obs(5.0, 0.0)) is None  # 1 sighting: tentative
    assert book.sight_unmatched(1, T, _obs(5.02, 0.0)) is None  # 2: still tentative
    assert book.sight_unmatched(1, T, _obs(5.0, 3.0)) is None  # 3 m away: a second tentative one
    lm = book.sight_unmatched(2, T, _obs(4.98, 0.0))  # 3rd sighting of the first: ready
    assert lm is not None and lm.n == 3 and lm.last_k == 2 and not lm.confirmed
    assert np.allclose(lm.xyz, [5.0, 0.0, 0.0])  # the mean of its sightings
    assert np.allclose(lm.info, np.eye(2) * 3 / SIGMA ** 2)  # three sightings' information
    assert book.stats["tentative_started"] == 2 and len(book.tentative) == 2 and not book.lms
    keep = book.confirm(lm)
    assert [k for k, _, _ in keep] == [0, 1, 2] and all(s is None for _, _, s in keep)  # no LiDAR terms
    assert lm.confirmed and lm.pending == [] and book.lms == {lm.j: lm} and list(book.tentative) == [1]
    lms, xyz = book.confirmed_array()
    assert lms == [lm] and np.allclose(xyz, [[5.0, 0.0, 0.0]])
    # a new detection within new_landmark_min_separation_m (1 m) of it starts nothing
    assert book.sight_unmatched(3, T, _obs(5.5, 0.0)) is None
    assert book.rejections["outside_gate_near_landmark"] == 1 and book.stats["tentative_started"] == 2


def test_a_tentative_landmark_unseen_for_the_timeout_expires():
    book, cfg = _book(confirm_after=3, tentative_timeout_keyframes=5)
    T = gtsam.Pose3()
    book.sight_unmatched(0, T, _obs(5.0, 0.0))
    book.sight_unmatched(1, T, _obs(5.0, 0.0))
    book.expire(6)  # last seen at keyframe 1: 5 keyframes ago, kept
    assert len(book.tentative) == 1
    book.expire(7)  # 6 keyframes: gone, its two sightings counted
    assert not book.tentative and not book.lms
    assert book.rejections["unconfirmed_sighting"] == 2 and book.stats["tentative_dropped"] == 1
    # seen again later, it starts afresh
    book.sight_unmatched(8, T, _obs(5.0, 0.0))
    assert book.stats["tentative_started"] == 2 and next(iter(book.tentative.values())).n == 1


def test_given_ids_confirm_by_id_and_never_expire():
    book, cfg = _book(method="given", confirm_after=2)
    T = gtsam.Pose3()
    lm, ready = book.sight_given(0, T, _obs(5.0, 0.0, truth=7))
    assert not ready and not lm.confirmed
    book.expire(1000)
    assert list(book.tentative) == [lm.j]
    other, _ = book.sight_given(1, T, _obs(5.0, 0.1, truth=8))  # a different id: a different landmark
    assert other is not lm
    again, ready = book.sight_given(1, T, _obs(5.1, 0.0, truth=7))
    assert again is lm and ready
    book.confirm(lm)
    same, ready = book.sight_given(2, T, _obs(5.0, 0.0, truth=7))
    assert same is lm and same.confirmed and not ready  # confirmed: the caller adds the sighting


def test_a_big_cone_whose_sightings_all_lie_beyond_the_range_is_dropped_not_confirmed():
    """Placed as the big cone (its returns said so three times), every sighting's predicted range is
    10.2 m > max_range 10 m: no factor would hold the variable."""
    book, cfg = _book(confirm_after=3)
    T, R, s0 = gtsam.Pose3(), np.eye(3), np.zeros(3)
    lm = None
    for k in range(3):
        lm = book.sight_unmatched(k, T, _obs(9.9, 0.0, n=1, R_s=R, s0=s0, p_big=np.array([10.2, 0.0, 0.0]), size="big"))
    assert lm is not None and book.is_big(lm)
    assert book.confirm(lm) == []
    assert not book.lms and not book.tentative and not lm.confirmed
    assert book.stats["tentative_dropped"] == 1 and book.rejections["beyond_max_range_predicted"] == 3


class _View:
    """A read-only estimate that says landmark 0 is at (6, 0, 0), and records what it was asked."""

    def __init__(self):
        self.asked = []

    def holds(self, key):
        self.asked.append(("holds", key))
        return key == L(0)

    def point(self, key):
        self.asked.append(("point", key))
        return np.array([6.0, 0.0, 0.0])

    def marginal(self, key):
        raise AssertionError("no marginals without use_marginals")


@pytest.mark.parametrize("refresh", [False, True])
def test_association_reads_candidates_from_the_view_it_is_given(refresh):
    """A map landmark cached at (5, 0) that the estimate has moved to (6, 0): a detection at (6, 0) is
    1 m off the cache (Mahalanobis ~98 against the 0.99 gate's 9.2) and matches only when the
    candidates are read from the view."""
    from graphloc.landmarks.matcher import KeyframeMatcher

    book, cfg = _book(method="icnn", refresh_candidates=refresh, loop_closure_label=None)
    book.add_from_map(0, np.array([5.0, 0.0, 0.0]), np.eye(3) * SIGMA ** 2, np.zeros(4), "")
    view = _View()
    o = _obs(6.0, 0.0)
    got = KeyframeMatcher(cfg, book.stats).associate(book, view, gtsam.Pose3(), np.array([[6.0, 0.0]]),
                                                     np.array([np.eye(2) * SIGMA ** 2]), [o], 0)
    assert got.tolist() == ([0] if refresh else [-1])
    assert view.asked == ([("holds", L(0)), ("point", L(0))] if refresh else [])
    assert np.allclose(book.confirmed_array()[1], [[6.0 if refresh else 5.0, 0.0, 0.0]])


def test_frontend_wires_detections_to_landmark_factors():
    """One tree seen from five keyframes 1 m apart (icnn, confirm_after 3): it becomes one variable at
    the third sighting with all three as factors, and each later sighting adds one."""
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.landmarks import LandmarkFrontend
    from graphloc.graph.pose_graph import PoseGraph, X
    from graphloc.types import LandmarkObservation

    cfg = LandmarkConfig(inputs=["landmark"])
    cfg.association.method = "icnn"
    cfg.association.loop_closure_label = None
    fe = LandmarkFrontend(cfg, FrontendContext())
    assert fe.consumes == ("motion_many",) and fe.consumed_kinds() == ("landmark",)
    pg = PoseGraph()
    tree = np.array([10.0, 2.0, 0.0])
    sigmas = gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)
    counts = []
    for i in range(6):
        pg.add_keyframe(float(i), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(float(i), 0.0, 0.0)))
        if i:
            pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(1.0, 0, 0)), sigmas),
                   "odom")
        fe.on_keyframe(pg, i)
        counts.append(pg.count_by_tag().get("landmarks", 0))
        if i < 5:  # seen at keyframe i, placed when keyframe i+1 exists
            fe.push(LandmarkObservation(t=float(i), origin=f"tree@{i}", position=tree - [i, 0.0, 0.0],
                                        covariance=np.eye(2) * 0.05 ** 2))
    fe.finalize(pg)
    assert counts == [0, 0, 0, 3, 4, 5] and pg.count_by_tag()["landmarks"] == 5
    assert list(fe.lms) == [0] and pg.values.exists(L(0))
    assert np.allclose(pg.values.atPoint3(L(0)), tree, atol=1e-6)
    s = fe.summary()["association"]
    assert s["confirmed"] == 1 and s["matched"] == 2 and s["factors"] == 5 and s["tentative_started"] == 1
    assert [(k, j) for k, j, _, _ in fe.associations] == [(0, 0), (1, 0), (2, 0), (3, 0), (4, 0)] and fe.accepted == 5
