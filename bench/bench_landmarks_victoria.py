"""Victoria Park (real: a car in a Sydney park, tree trunks from a laser): association with the ids hidden.

    .venv/bin/python bench/bench_landmarks_victoria.py [--methods icnn,jcbb,hybrid] [--poses N]

The file gives landmark ids; the landmark frontend is run with them hidden (ICNN, JCBB, hybrid)
and scored against them: pairwise precision and recall of "these two sightings are the same tree",
landmark count, and the trajectory difference to a GTSAM batch solution that uses the given ids
(``gtsam.load2D`` of the same file: its own noise models) and to the same frontend fed the given ids
(method ``given``: isolates the effect of association from that of the noise model).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import gtsam
import numpy as np

from graphloc.frontend.base import FrontendContext
from graphloc.frontend.landmarks import LandmarkFrontend
from graphloc.frontend.landmarks_config import LandmarkConfig
from graphloc.graph import noise
from graphloc.graph.pose_graph import PoseGraph, X
from graphloc.landmarks.victoria_park import read_victoria_park


ODOM_COV_SCALE = 1.0  # the file's own odometry covariances (scaling them up did not help: x25 diverged)


def vp_config(method: str) -> LandmarkConfig:
    """Trees: no colour, sightings up to ~80 m, odometry good for a few metres only."""
    cfg = LandmarkConfig(inputs=["landmark"])
    cfg.association.method = method
    cfg.association.pose_sigma_xy_m = 0.3
    cfg.association.pose_sigma_yaw_rad = 0.01
    cfg.association.use_marginals = True
    cfg.association.confirm_after = 2
    cfg.association.tentative_timeout_keyframes = 300
    cfg.association.new_landmark_min_separation_m = 1.5
    cfg.association.loop_closure_label = None
    cfg.detection.max_range = 80.0
    cfg.detection.z_sigma_m = 0.5
    cfg.robust = "huber"
    return cfg


def run_frontend(vp, method: str, n_poses: int) -> tuple[np.ndarray, LandmarkFrontend, float, gtsam.Values]:
    """PoseGraph with the file's odometry (its covariances), the frontend on the tree sightings, then LM."""
    fe = LandmarkFrontend(vp_config(method), FrontendContext())
    pg = PoseGraph()
    dr = vp.dead_reckoning()
    obs_by_pose: dict[int, list] = {}
    for m in vp.messages():
        if m.kind == "landmark":
            obs_by_pose.setdefault(int(round(m.t)), []).append(m)
    t0 = time.perf_counter()
    for i in range(n_poses):
        x, y, th = dr[i]
        pg.add_keyframe(float(i), gtsam.Pose3(gtsam.Rot3.Yaw(th), gtsam.Point3(x, y, 0.0)))
        if i > 0:
            dx, dy, dth = vp.odometry[i - 1]
            c = vp.odometry_cov[i - 1] * ODOM_COV_SCALE
            cov6 = np.diag([1e-6, 1e-6, c[2, 2], c[0, 0], c[1, 1], 1e-6])
            cov6[3, 4] = cov6[4, 3] = c[0, 1]
            pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(gtsam.Rot3.Yaw(dth), gtsam.Point3(dx, dy, 0.0)),
                                            noise.from_covariance(cov6)), "odom")
        fe.on_keyframe(pg, i)
        for m in obs_by_pose.get(i, []):
            fe.push(m)
    fe.finalize(pg)
    wall = time.perf_counter() - t0
    pg.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), noise.from_sigmas([1e-3] * 6)), "prior")
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    values = gtsam.LevenbergMarquardtOptimizer(pg.graph, pg.values, params).optimize()
    xy = np.array([values.atPose3(X(i)).translation()[:2] for i in range(n_poses)])
    return xy, fe, wall, values


def gtsam_reference(path: str, pose_ids: np.ndarray) -> np.ndarray:
    """GTSAM's own reading of the file (load2D: its noise models, the given ids), batch LM."""
    g, v = gtsam.load2D(path)
    poses = set(int(p) for p in pose_ids)
    keep = gtsam.NonlinearFactorGraph()
    for i in range(g.size()):
        f = g.at(i)
        if all(k in poses for k in f.keys() if gtsam.Symbol(k).chr() != ord("l")):
            keep.add(f)
    keep.add(gtsam.PriorFactorPose2(int(pose_ids[0]), gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3] * 3))))
    init = gtsam.Values()
    used = set(k for i in range(keep.size()) for k in keep.at(i).keys())
    for k in used:
        if gtsam.Symbol(k).chr() == ord("l"):
            init.insert(k, v.atPoint2(k))
        else:
            init.insert(k, v.atPose2(k))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    res = gtsam.LevenbergMarquardtOptimizer(keep, init, params).optimize()
    return np.array([[res.atPose2(int(i)).x(), res.atPose2(int(i)).y()] for i in pose_ids])


def pairwise_pr(truth: list[int], est: list[int]) -> tuple[float, float]:
    """Precision and recall of 'same landmark' over all pairs of sightings (contingency counts)."""
    def pairs(c: Counter) -> int:
        return sum(n * (n - 1) // 2 for n in c.values())

    both = pairs(Counter(zip(truth, est)))
    pe, pt = pairs(Counter(est)), pairs(Counter(truth))
    return (both / pe if pe else 1.0), (both / pt if pt else 1.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--methods", default="icnn,jcbb,hybrid")
    ap.add_argument("--poses", type=int, default=0, help="first N poses only (0: all)")
    a = ap.parse_args()
    path = gtsam.findExampleDataFile("victoria_park.txt")
    vp = read_victoria_park(path)
    n = a.poses or vp.n_poses
    in_range = vp.obs_pose < n
    n_true = len(set(vp.obs_id[in_range]))
    print(f"Victoria Park: {n} poses, {int(in_range.sum())} tree sightings of {n_true} trees (ids given)")
    ref = gtsam_reference(path, vp.pose_ids[:n])
    given_xy, given_fe, _, _ = run_frontend(vp, "given", n)
    print(f"given ids, same frontend: {len(given_fe.lms)} landmarks; vs GTSAM load2D batch: mean "
          f"{np.linalg.norm(given_xy - ref, axis=1).mean():.3f} m, max {np.linalg.norm(given_xy - ref, axis=1).max():.3f} m")
    print(f"{'method':7s} {'landmarks':>9s} {'precision':>9s} {'recall':>7s} {'used':>6s} {'vs GTSAM mean/max m':>20s} "
          f"{'vs given mean/max m':>20s} {'p50 ms':>7s} {'p99 ms':>7s} {'wall s':>7s}")
    for method in a.methods.split(","):
        xy, fe, wall, _ = run_frontend(vp, method, n)
        truth = [int(tr) for (_, _, _, tr) in fe.associations]
        est = [int(j) for (_, j, _, _) in fe.associations]
        # sightings that never became a factor are singletons in the estimate
        n_unused = int(in_range.sum()) - len(truth)
        truth_all = truth + [-(i + 1) for i in range(n_unused)]
        est_all = est + [-(i + 1) for i in range(n_unused)]
        p, r = pairwise_pr(truth_all, est_all)
        dg = np.linalg.norm(xy - ref, axis=1)
        dv = np.linalg.norm(xy - given_xy, axis=1)
        lat = fe.summary()["latency_ms"]
        print(f"{method:7s} {len(fe.lms):9d} {p:9.4f} {r:7.4f} {len(truth):6d} {dg.mean():9.3f}/{dg.max():<9.3f} "
              f"{dv.mean():9.3f}/{dv.max():<9.3f} {lat['update_p50']:7.2f} {lat['update_p99']:7.2f} {wall:7.1f}", flush=True)


if __name__ == "__main__":
    main()
