"""Where a detection made between two keyframes is placed: never by the raw odometry's slip.

A plain between factor of wheel odometry is the raw step, speed scale and slip included (the
simulator's wheels: 1 % scale, 1 % slip per m/s^2, 2 % track width). Placing detections by it puts
the same along-track error into every braking and accelerating zone of every lap, so only a factor
with calibration states predicts the step; otherwise the estimated step rescaled by the odometry is
used, in which the slip of two consecutive steps cancels.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from graphloc.config.landmarks import LandmarkConfig
from graphloc.core.rejections import Rejections
from graphloc.frontend.wheel_calibration import S, calibrated_odometry_factor
from graphloc.graph.pose_graph import PoseGraph, X
from graphloc.landmarks.observation import Obs
from graphloc.landmarks.placement import StepPlacement

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "data" / "sim" / "small_track.csv"


def _graph(true_steps: list[float], slip: float) -> PoseGraph:
    """Keyframes 0.1 s apart along x, seeded (as the driver seeds them) by odometry that over-reads by ``slip``."""
    pg = PoseGraph()
    x = 0.0
    for i, d in enumerate([0.0, *true_steps]):
        x += d * (1.0 + slip)
        pg.add_keyframe(0.1 * i, gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(x, 0.0, 0.0)))
    return pg


def _odometry_factor(i: int, pg: PoseGraph) -> gtsam.BetweenFactorPose3:
    return gtsam.BetweenFactorPose3(X(i - 1), X(i), pg.pose(i - 1).between(pg.pose(i)),
                                    gtsam.noiseModel.Isotropic.Sigma(6, 0.05))


def test_plain_odometry_factor_does_not_place_detections() -> None:
    """A between factor of the two poses alone predicts nothing (it is the raw odometry); one holding
    the wheel calibration states does."""
    cfg = LandmarkConfig()
    pg = _graph([1.0, 1.0], 0.06)
    sp = StepPlacement(cfg)
    for i in (1, 2):
        sp.on_keyframe(pg, i)
    sp.note_factor("odom", _odometry_factor(1, pg), [X(0), X(1)])
    assert not sp.predict_step(pg, 1) and 0 not in sp.step
    cal = calibrated_odometry_factor(1, 2, 0, pg.pose(1).between(pg.pose(2)), 0.0, gtsam.noiseModel.Unit.Create(6))
    sp.note_factor("odom", cal, list(cal.keys()))
    sp.calibration = {S(0): np.zeros(3)}
    assert sp.predict_step(pg, 2)
    assert abs(np.linalg.norm(sp.step[1].translation()) - 1.06) < 1e-9  # the factor's own (uncalibrated) step


def test_blend_cancels_the_slip_of_consecutive_steps() -> None:
    """Odometry 6 % long (slip at 6 m/s^2) in two consecutive 1 m steps; the frontend's estimate has
    the first step right. The detection made half-way through the second step is placed 0.5 m ahead
    of keyframe 1, not the 0.53 m the odometry says."""
    cfg = LandmarkConfig()
    pg = _graph([1.0, 1.0], 0.06)
    sp = StepPlacement(cfg)
    for i in (1, 2):
        sp.on_keyframe(pg, i)
        sp.note_factor("odom", _odometry_factor(i, pg), [X(i - 1), X(i)])
        assert not sp.predict_step(pg, i)
    sp.estimated(0, gtsam.Pose3())
    sp.estimated(1, gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(1.0, 0.0, 0.0)))
    o = Obs(t=0.15, p=np.array([5.0, 0.0, 0.0]), cov=np.eye(3) * 1e-4, probs=None, truth=None, origin="test")
    kept = sp.place(pg, 1, [o], None, Rejections())
    assert len(kept) == 1
    assert abs(kept[0].p[0] - 5.5) < 1e-9  # 5 m ahead of the car, which is 0.5 m past keyframe 1


def test_no_duplicate_or_spurious_cones_on_two_laps_with_defaults(two_laps) -> None:
    """Two small_track laps (2D scanner, white wheel noise, no IMU): every one of the 77 cones mapped
    exactly once, none spurious, and no step placed by the plain odometry factor."""
    from graphloc.config import GraphlocConfig
    from graphloc.io.rosbag import RosbagSource
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.pipeline import OfflinePipeline
    from graphloc.sim.cones import read_layout

    msgs = list(RosbagSource(two_laps.bag, topics={"lidar": "/scan", "odom": "/wheel/odom"}))
    res = OfflinePipeline(GraphlocConfig(), ["odom", "landmarks"]).run(msgs)
    fe = res.frontends["landmarks"]
    ref = read_trajectory(two_laps.out_dir / "ground_truth.tum").interpolate(res.trajectory.timestamps)
    al, T, _ = res.trajectory.align_to(ref, "se3")
    pose = float(np.linalg.norm((al.positions - ref.positions)[:, :2], axis=1).mean())
    cm = fe.cone_map(res.values)
    w = (T[:3, :3] @ cm.xyz.T).T + T[:3, 3]
    d, j = cKDTree(read_layout(LAYOUT).xy).query(w[:, :2])
    hits = Counter(j[d < 0.5].tolist())
    assert len(cm) == 77 and len(hits) == 77 and max(hits.values()) == 1 and int((d >= 0.5).sum()) == 0
    assert fe.stats["predicted_steps"] == 0
    assert pose < POSE_MAX_M and float(d.mean()) < CONE_MAX_M


# two laps with the blend placement measured 23.3 mm pose and 21.8 mm cone error; bounds with a margin
POSE_MAX_M = 0.030
CONE_MAX_M = 0.028
