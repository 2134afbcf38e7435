"""The client's pose store: what goes in comes out, and an hour of poses adds nothing for the GC to walk."""

from __future__ import annotations

import gc

import numpy as np
from scipy.spatial.transform import Rotation

from graphloc.online.state import PoseOut, PoseStore


def _pose(k: int, rng: np.random.Generator) -> PoseOut:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, 100, 3)
    A = rng.normal(0, 0.1, (6, 6))
    cov = A @ A.T if k % 3 else None
    src = ("keyframe", "odometry", "imu", "dead_reckoning")[k % 4]
    return PoseOut(1.7e9 + 0.01 * k, T, cov, rng.normal(0, 5, 3), source=src, frame="odom" if k % 5 == 0 else "world",
                   keyframe=k // 4, seq=None if k == 7 else k + 1)


def test_poses_round_trip_through_the_store():
    rng = np.random.default_rng(0)
    ps = [_pose(k, rng) for k in range(10_000)]  # past the initial capacity: the arrays grow
    st = PoseStore(capacity=16)
    for p in ps:
        st.append(p)
    assert len(st) == 10_000 and st.count("imu") == 2500 and len(st.of("keyframe")) == 2500
    for k in (0, 7, 15, 9_999):
        a, b = ps[k], st[k]
        assert (a.t, a.source, a.frame, a.keyframe, a.seq) == (b.t, b.source, b.frame, b.keyframe, b.seq)
        assert np.abs(a.pose - b.pose).max() < 1e-12
        assert np.abs(a.velocity - b.velocity).max() < 1e-5  # float32
        assert (a.cov is None) == (b.cov is None)
        if a.cov is not None:
            assert np.abs(a.cov - b.cov).max() < 1e-6 * np.abs(a.cov).max()
    assert st[-1].seq == 10_000 and [p.seq for p in st][:3] == [1, 2, 3]


def test_storing_poses_leaves_the_gc_nothing_to_walk():
    rng = np.random.default_rng(1)
    ps = [_pose(k, rng) for k in range(20_000)]
    st = PoseStore()
    gc.collect()
    before = len(gc.get_objects())
    for p in ps:
        st.append(p)
    gc.collect()
    grown = len(gc.get_objects()) - before
    assert grown < 20, grown  # a list of PoseOut would add 40 000 tracked objects (instance + __dict__)
