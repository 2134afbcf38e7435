"""Cone SLAM on simulated Formula Student tracks: pose and cone error, ICNN vs JCBB vs hybrid, 2D and 3D LiDAR.

    .venv/bin/python bench/bench_landmarks_sim.py [--laps 10] [--layouts small_track,FSDS_Training] [--out out/bench_landmarks]

Per layout: ``simulate_track`` (real eufs layouts from ../shared/data/fs_cone_tracks_eufs; RPLidar-A2-like
2D scanner on /scan and a VLP-16 on /points, wheel odometry; camera off), then the offline pipeline
with sensors odom + landmarks (+ imu for --wheel calibrated: the slip per acceleration) for each
association method and each LiDAR. Pose error: mean 2D
distance of the keyframe poses to the ground truth after an SE(3) (Umeyama) alignment; cone error:
mean distance of each map cone (same alignment) to its true cone. Bags are cached in --out.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
LAYOUTS = REPO.parent / "shared" / "data" / "fs_cone_tracks_eufs" / "csv"


def simulate(layout: str, laps: int, out: Path) -> Path:
    from graphloc.config.sim import CameraConfig, TrackSimConfig
    from graphloc.sim.track import simulate_track

    d = out / f"{layout}_{laps}laps"
    if not (d / "manifest.json").exists():
        t = time.perf_counter()
        simulate_track(d, LAYOUTS / f"{layout}.csv", TrackSimConfig(laps=laps, camera=CameraConfig(enabled=False)))
        print(f"simulated {layout} x{laps} in {time.perf_counter() - t:.1f} s", flush=True)
    return d


def run(d: Path, layout: str, lidar: str, method: str, odom: tuple[float, float] | None = None,
        marginals: bool = False, wheel_calibration: bool = False, camera: bool | None = False,
        lidar_intensity: bool = True) -> dict:
    """One pipeline run scored against the layout. ``camera``: ``landmarks.colour.camera`` (None: the camera
    frames in the bag colour the cones; False: not read); ``lidar_intensity``: the intensity classifier."""
    from graphloc.config import GraphlocConfig
    from graphloc.io.rosbag import RosbagSource
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.landmarks import CLASSES
    from graphloc.pipeline import OfflinePipeline
    from graphloc.sim.cones import read_layout

    cfg = GraphlocConfig()
    if odom is not None:  # (translation per m, yaw per rad): the wheel frontend's noise model
        cfg.sensors.odom.sigma_translation_per_m, cfg.sensors.odom.sigma_rotation_per_rad = odom
    # speed scale, slip per acceleration and yaw-rate scale as states (graphloc.frontend.wheel_calibration)
    cfg.sensors.odom.calibration = wheel_calibration
    lm = cfg.sensors.landmarks
    lm.association.method = method
    lm.colour.camera = camera
    lm.colour.lidar_intensity = lidar_intensity
    if marginals:  # gate with iSAM2 marginals and fresh candidate positions (long laps, big drift)
        lm.association.use_marginals = True
        lm.association.refresh_candidates = True
    topic = "/scan" if lidar == "2d" else "/points"
    if lidar == "3d":
        lm.mount.xyz = (0.0, 0.0, 1.2)  # TrackSimConfig's VLP-16 mount
    topics, sensors = {"lidar": topic, "odom": "/wheel/odom"}, ["odom", "landmarks"]
    if wheel_calibration:
        # the accelerometer sees the traction force that makes the tyres slip (slip per acceleration);
        # only that: no gyro factors (its bias is not estimated without preintegration)
        from graphloc.config.sim import TrackSimConfig

        topics["imu"], sensors = "/imu/data", ["odom", "imu", "landmarks"]
        cfg.sensors.imu.extrinsic.xyz = tuple(TrackSimConfig().imu.mount.xyz)
        cfg.sensors.imu.gyro_between = "off"
    if camera is not False:
        topics["camera"] = "/camera/image_raw"
    msgs = list(RosbagSource(d / "bag", topics=topics))
    t0 = time.perf_counter()
    res = OfflinePipeline(cfg, sensors).run(msgs)
    wall = time.perf_counter() - t0
    ref = read_trajectory(d / "ground_truth.tum").interpolate(res.trajectory.timestamps)
    al, T, _ = res.trajectory.align_to(ref, "se3")
    e = np.linalg.norm((al.positions - ref.positions)[:, :2], axis=1)
    fe = res.frontends["landmarks"]
    cm = fe.cone_map(res.values)
    lay = read_layout(LAYOUTS / f"{layout}.csv")
    w = (T[:3, :3] @ cm.xyz.T).T + T[:3, 3]
    dist, j = cKDTree(lay.xy).query(w[:, :2])
    ok = dist < 0.5
    # wrong associations: a factor whose detection (placed with the true pose) is nearest to another
    # true cone than the one its landmark is
    gt_T = read_trajectory(d / "ground_truth.tum").interpolate(res.trajectory.timestamps).poses
    tree = cKDTree(lay.xy)
    lm_true = {int(i): int(jj) for i, jj, o in zip(cm.ids, j, ok) if o}
    wrong = 0
    for k, jl, xy, _ in fe.associations:
        p = gt_T[k] @ np.array([xy[0], xy[1], 0.0, 1.0])
        wrong += int(tree.query(p[:2])[1] != lm_true.get(int(jl), -1))
    s = fe.summary()
    # colour of each matched map cone (argmax of its evidence; orange and big orange as one colour)
    pred = np.array([CLASSES[int(np.argmax(p))] if np.sum(p) > 0 else "unknown" for p in cm.probs], dtype=object)
    pred = np.where(pred == "big_orange", "orange", pred)
    truth = np.where(lay.tags[j] == "big_orange", "orange", lay.tags[j]).astype(object)
    colour_acc = {c: [int((ok & (truth == c) & (pred == c)).sum()), int((ok & (truth == c)).sum())]
                  for c in ("blue", "yellow", "orange")}
    colour_acc["all"] = [int((ok & (pred == truth)).sum()), int(ok.sum())]
    return {"layout": layout, "lidar": lidar, "method": method, "keyframes": len(res.trajectory),
            "pose_err_mean_mm": 1e3 * float(e.mean()), "pose_err_p95_mm": 1e3 * float(np.percentile(e, 95)),
            "cone_err_mean_mm": 1e3 * float(dist[ok].mean()) if ok.any() else None,
            "landmarks": len(cm), "true_cones": len(lay.xy), "cones_found": len(set(j[ok])), "spurious": int((~ok).sum()),
            "factors": len(fe.associations), "wrong_associations": wrong, "jcbb_runs": s["association"].get("jcbb_runs", 0),
            "update_ms_p50": s["latency_ms"]["update_p50"], "update_ms_p99": s["latency_ms"]["update_p99"],
            "wall_s": wall, "colour_accuracy": colour_acc, "camera": s.get("camera")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--laps", type=int, default=10)
    ap.add_argument("--layouts", default="small_track,FSDS_Training")
    ap.add_argument("--lidars", default="2d,3d")
    ap.add_argument("--methods", default="icnn,jcbb,hybrid")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_landmarks")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--marginals", action="store_true", help="association gates from the iSAM2 marginals")
    ap.add_argument("--odom-sigma", default="", help="PER_M,PER_RAD: wheel odometry noise in the graph (default: "
                    "the config's 0.05,0.1; the simulator's wheels are 1 %% speed scale, 2 %% yaw-rate scale, 0.02 m/s noise)")
    ap.add_argument("--wheel", choices=["white", "calibrated"], default="calibrated",
                    help="wheel odometry model: white noise per metre (the old default), or speed scale, slip and "
                    "yaw-rate scale as states with steps at the encoders' white noise")
    a = ap.parse_args()
    if not LAYOUTS.is_dir():
        raise SystemExit(f"{LAYOUTS} absent")
    rows = []
    hdr = f"{'layout':15s} {'lidar':5s} {'method':7s} {'kf':>5s} {'pose mm':>8s} {'p95':>6s} {'cone mm':>8s} {'cones':>9s} " \
          f"{'spur':>4s} {'wrong':>6s} {'jcbb':>5s} {'p50 ms':>7s} {'p99 ms':>7s} {'wall s':>7s}"
    print(hdr, flush=True)
    for layout in a.layouts.split(","):
        d = simulate(layout, a.laps, a.out)
        for lidar in a.lidars.split(","):
            for method in a.methods.split(","):
                r = run(d, layout, lidar, method, tuple(float(x) for x in a.odom_sigma.split(",")) if a.odom_sigma else None,
                      a.marginals, a.wheel == "calibrated")
                rows.append(r)
                print(f"{layout:15s} {lidar:5s} {method:7s} {r['keyframes']:5d} {r['pose_err_mean_mm']:8.1f} "
                      f"{r['pose_err_p95_mm']:6.1f} {r['cone_err_mean_mm']:8.1f} {r['cones_found']:4d}/{r['true_cones']:<4d} "
                      f"{r['spurious']:4d} {r['wrong_associations']:6d} {r['jcbb_runs']:5d} {r['update_ms_p50']:7.2f} "
                      f"{r['update_ms_p99']:7.2f} {r['wall_s']:7.1f}", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
