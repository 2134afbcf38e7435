"""Victoria Park (real: a car in a Sydney park, tree trunks from a laser): association with the ids hidden.

    .venv/bin/python bench/bench_landmarks_victoria.py [--methods icnn,jcbb,hybrid] [--poses 2000]
        [--no-drift] [--file-noise | --obs-sigma M] [--gate P]

The file gives landmark ids; the landmark frontend is run with them hidden (ICNN, JCBB, hybrid)
and scored against them: pairwise precision and recall of "these two sightings are the same tree",
landmark count, and the trajectory difference to a GTSAM batch solution that uses the given ids
(``gtsam.load2D`` of the same file: its own noise models) and to the same frontend fed the given ids
(method ``given``: isolates the effect of association from that of the noise model).

What decides the figures (measured on the first 2000 poses):
- the file's odometry turns a few mrad per metre too little for hundreds of metres: a yaw
  drift-rate state (``DriftModel``) makes the frontend's filtered marginals consistent (NEES of
  the given-id run against its smoothed solution 62 -> 2);
- each new keyframe starts at the current estimate moved by the odometry, not at the global dead
  reckoning (70 m off), and candidate landmarks are read from iSAM2 at every association;
- the sighting sigma (file: 0.63 m) and the gate; with 1 tree per pose JCBB equals ICNN.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from typing import Optional

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from graphloc.config.landmarks import LandmarkConfig
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.landmarks import LandmarkFrontend
from graphloc.graph import noise
from graphloc.graph.pose_graph import PoseGraph, X
from graphloc.io.victoria_park import read_victoria_park
from graphloc.landmarks.victoria_park import DriftModel


def vp_config(method: str, gate: float = 0.999) -> LandmarkConfig:
    """Trees: no colour, sightings up to ~20 m (the file's), odometry good for a few metres only.

    Gate 0.999: one tree per pose is the rule here, so JCBB has nothing to check jointly and a
    re-sighting missed after a loop becomes a duplicate for good (recall 0.43 at 0.99, 0.96 at 0.999)."""
    cfg = LandmarkConfig(inputs=["landmark"])
    cfg.association.method = method
    cfg.association.pose_sigma_xy_m = 0.3
    cfg.association.pose_sigma_yaw_rad = 0.01
    cfg.association.use_marginals = True
    cfg.association.refresh_candidates = True
    cfg.association.refresh_margin_m = 20.0
    cfg.association.confirm_after = 2
    cfg.association.tentative_timeout_keyframes = 300
    cfg.association.new_landmark_min_separation_m = 1.5
    cfg.association.gate_probability = gate
    cfg.association.loop_closure_label = None
    cfg.detection.max_range = 80.0
    cfg.detection.z_sigma_m = 0.5
    cfg.robust = "huber"
    # odometry that drifts by metres, and loops that close on it: the frontend's iSAM2 is solved for
    # every keyframe and keeps one variable per tree with its history (with the cone-track defaults,
    # newest pose every 5 keyframes, revisit variables and restarts, iSAM2 stops on an indeterminate
    # system at pose 1465)
    cfg.estimate_every = 1
    cfg.isam_revisit_gap_keyframes = 0
    cfg.isam_window_keyframes = 0
    return cfg


def run_frontend(vp, method: str, n_poses: int, drift: Optional[DriftModel], obs_scale: float = 1.0,
                 gate: float = 0.999) -> tuple[np.ndarray, LandmarkFrontend, float, gtsam.Values]:
    """PoseGraph with the file's odometry (its covariances; with ``drift``: plus a yaw drift-rate
    state), the frontend on the tree sightings (covariance x ``obs_scale``), then batch LM."""
    fe = LandmarkFrontend(vp_config(method, gate), FrontendContext())
    pg = PoseGraph()
    obs_by_pose: dict[int, list] = {}
    for m in vp.messages():
        if m.kind == "landmark":
            m = dataclasses.replace(m, covariance=m.covariance * obs_scale)
            obs_by_pose.setdefault(int(round(m.t)), []).append(m)
    t0 = time.perf_counter()
    for i in range(n_poses):
        if i == 0:
            guess = gtsam.Pose3()
        else:  # the current estimate moved by the odometry step, as a live driver predicts (not the
            # global dead reckoning: 70 m off after 2000 poses, a linearisation point iSAM2 never recovers from)
            dx, dy, dth = vp.odometry[i - 1]
            guess = pg.pose(i - 1).compose(gtsam.Pose3(gtsam.Rot3.Yaw(dth), gtsam.Point3(dx, dy, 0.0)))
        pg.add_keyframe(float(i), guess)
        if i > 0:
            if drift is not None:
                drift.add_step(pg, vp, i)
            else:
                dx, dy, dth = vp.odometry[i - 1]
                c = vp.odometry_cov[i - 1]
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


def calibrate_obs_scale(vp, drift: Optional[DriftModel], n_poses: int = 600, inlier_m: float = 2.0) -> tuple[float, float]:
    """Sighting noise from our own id-free solution: ICNN over the first ``n_poses`` with the file's
    covariance, then the RMS scatter (per axis) of the associated sightings about their optimised
    trees, sightings off by more than ``inlier_m`` left out (wrong associations of that run: the MAD,
    0.10-0.14 m, is too tight a gate on these heavy tails). The scatter is about trees fitted to those
    same sightings, so each tree's 2 coordinates absorb 2 of its 2m residual dimensions: the variance is
    the residual sum of squares over (2 x sightings - 2 x trees), as for any least-squares fit. Returns
    (covariance scale, sigma m). No ids are read."""
    _, fe, _, values = run_frontend(vp, "icnn", n_poses, drift, 1.0, gate=0.99)
    rows = [(j, values.atPose3(X(k)).transformTo(values.atPoint3(L(j)))[:2] - p)
            for k, j, p, _ in fe.associations if values.exists(L(j))]
    res = np.array([r for _, r in rows])
    keep = np.linalg.norm(res, axis=1) < inlier_m
    trees = np.array([j for j, _ in rows])[keep]
    ids, counts = np.unique(trees, return_counts=True)
    seen = counts[counts >= 2]  # a tree seen once fits its sighting exactly: no information on the noise
    ss = float(np.sum(res[keep][np.isin(trees, ids[counts >= 2])] ** 2))
    sigma = float(np.sqrt(ss / (2 * seen.sum() - 2 * len(seen))))
    return sigma ** 2 / float(np.median(vp.obs_cov[:, 0, 0])), sigma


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
    ap.add_argument("--poses", type=int, default=2000, help="first N poses only (0: all 6969)")
    ap.add_argument("--no-drift", action="store_true", help="the file's odometry alone (no yaw drift-rate state)")
    ap.add_argument("--file-noise", action="store_true", help="the file's sighting covariance, not the calibrated one")
    ap.add_argument("--obs-sigma", type=float, default=0.0, help="sighting sigma (m) instead of the calibration")
    ap.add_argument("--gate", type=float, default=0.999, help="chi-square gate probability")
    a = ap.parse_args()
    path = gtsam.findExampleDataFile("victoria_park.txt")
    vp = read_victoria_park(path)
    n = a.poses or vp.n_poses
    in_range = vp.obs_pose < n
    n_true = len(set(vp.obs_id[in_range]))
    n_multi = int(sum(1 for c in Counter(vp.obs_id[in_range]).values() if c >= 2))
    print(f"Victoria Park: {n} poses, {int(in_range.sum())} tree sightings of {n_true} trees ({n_multi} seen twice or more; "
          "ids given, hidden from icnn/jcbb/hybrid)")
    drift = None if a.no_drift else DriftModel()
    if drift is not None:
        print(f"odometry: file covariances + yaw drift rate per {drift.segment} poses (prior {drift.prior_sigma} rad/m, "
              f"walk {drift.walk_sigma_per_sqrt_m} rad/m/sqrt(m))")
    scale = 1.0
    if a.obs_sigma > 0:
        scale = a.obs_sigma ** 2 / float(np.median(vp.obs_cov[:, 0, 0]))
        print(f"sighting noise: {a.obs_sigma:.3f} m (given) -> covariance x {scale:.3f}")
    elif not a.file_noise:
        scale, sigma = calibrate_obs_scale(vp, drift)
        print(f"sighting noise: file sigma {np.sqrt(np.median(vp.obs_cov[:, 0, 0])):.3f} m; id-free calibration (icnn, "
              f"first 600 poses, inlier scatter over its degrees of freedom) {sigma:.3f} m -> covariance x {scale:.3f}")
    print(f"gate probability {a.gate}")
    ref = gtsam_reference(path, vp.pose_ids[:n])
    given_xy, given_fe, _, _ = run_frontend(vp, "given", n, drift, scale, a.gate)
    dgr = np.linalg.norm(given_xy - ref, axis=1)
    print(f"given ids, same frontend: {len(given_fe.lms)} landmarks; vs GTSAM load2D batch (its own noise: bearing "
          f"sigma 0.2 rad): mean {dgr.mean():.3f} m, max {dgr.max():.3f} m")
    print(f"{'method':7s} {'landmarks':>9s} {'precision':>9s} {'recall':>7s} {'used':>6s} {'vs GTSAM mean/max m':>20s} "
          f"{'vs given mean/max m':>20s} {'p50 ms':>7s} {'p99 ms':>7s} {'wall s':>7s}")
    for method in a.methods.split(","):
        xy, fe, wall, _ = run_frontend(vp, method, n, drift, scale, a.gate)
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
