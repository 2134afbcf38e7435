"""Cone SLAM through the daemon's estimator (iSAM2 fixed-lag smoother), causally, on two simulated laps.

The landmarks must outlive the smoother's lag: a lap takes ~12 s, the lag is 10 s, so a cone seen
again on the next lap would otherwise be marginalised already and every later sighting refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "data" / "sim" / "small_track.csv"


@pytest.fixture(scope="module")
def laps(two_laps):
    return two_laps


def _causal(sim, keep_map_variables: bool):
    from graphloc.config import GraphlocConfig
    from graphloc.config.online import OnlineConfig
    from graphloc.io.rosbag import RosbagSource
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.online.estimator import OnlineEstimator
    from graphloc.types import Trajectory

    est = OnlineEstimator(GraphlocConfig(), ["odom", "landmarks"],
                          online=OnlineConfig(keep_map_variables=keep_map_variables))
    kf = []
    for m in RosbagSource(sim.bag, topics={"lidar": "/scan", "odom": "/wheel/odom"}):
        kf += [p for p in est.push(m) if p.source == "keyframe"]
    ts = np.array([p.t for p in kf])
    ref = read_trajectory(sim.out_dir / "ground_truth.tum").interpolate(ts)
    al, T, _ = Trajectory(ts, np.array([p.pose for p in kf])).align_to(ref, "se3")
    err = np.linalg.norm((al.positions - ref.positions)[:, :2], axis=1)
    return est, err, T


def test_cone_slam_online_keeps_its_landmarks(laps):
    from graphloc.sim.cones import read_layout

    est, err, T = _causal(laps, keep_map_variables=True)
    assert est.aligned and len(err) > 300
    assert est.rejected().get("smoother", {}).get("key_outside_lag", 0) == 0
    # the smoother's landmarks are the true cones, each once
    vals = est.smoother.estimate()
    fe = est.frontends["landmarks"]
    from gtsam.symbol_shorthand import L

    xyz = np.array([vals.atPoint3(L(j)) for j in fe.lms if vals.exists(L(j))])
    w = (T[:3, :3] @ xyz.T).T + T[:3, 3]
    d, j = cKDTree(read_layout(LAYOUT).xy).query(w[:, :2])
    assert len(xyz) == 77 and len(set(j[d < 0.5])) == 77
    # causal (each pose published before later scans), second lap against the first lap's cones
    assert err.mean() < 0.13, err.mean()  # 0.105 m measured (the batch smoother: ~0.03 m)

    # the same run with landmarks marginalised after the lag: the second lap's sightings are refused
    est2, err2, _ = _causal(laps, keep_map_variables=False)
    assert est2.rejected()["smoother"]["key_outside_lag"] > 500
    assert err2.mean() > 1.5 * err.mean()  # 0.195 m measured
