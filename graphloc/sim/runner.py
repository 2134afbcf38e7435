"""Run the sensors over a built scene and write the bag and the ground truth, in time order.

IMU, wheel and GNSS are cheap and computed for the whole drive at once (vectorised); LiDAR sweeps
and camera frames are made lazily when their turn comes, so memory stays bounded by one sweep on a
drive of thousands of scans. Messages go into the bag sorted by log time: a sweep is logged at the
end of its revolution (when a driver publishes it), stamped at its start; everything else is
logged at its stamp.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np

from .bagwriter import SimBagWriter, to_ns
from .lidar import LidarModel
from .outputs import bag_sha256, write_ground_truth
from .streams import rng_for

__all__ = ["run_sensors"]

_ORDER = {"tf": 0, "imu": 1, "odom": 2, "gnss": 3, "lidar": 4, "scan": 5, "camera": 6}


def run_sensors(cfg, sc, out: Path, outage: Optional[tuple[float, float, float]], progress,
                elapsed: dict, camera=None, lidars: Optional[list] = None) -> tuple[dict, dict]:
    """``lidars``: list of (LidarConfig, topic, frame_id); default the config's one ``lidar``.
    ``camera(t, world_T_camera) -> CameraShot`` (graphloc.sim.camera.TrackCamera): the full frame, published
    with its CameraInfo, and the strip of true-cone patches with their labels (the labels beside the bag)."""
    from .gnss import simulate_gnss
    from .imu import simulate_imu
    from .wheel import simulate_wheel

    drive, world, datum = sc.drive, sc.world, sc.datum
    T0 = cfg.start_time
    topics = cfg.topics
    lidars = lidars if lidars is not None else [(cfg.lidar, topics["lidar"], "lidar")]
    t_start = time.perf_counter()
    stats: dict = {}
    # ground truth
    gt_t = np.arange(0.0, drive.duration, 1.0 / cfg.route.rate_hz)
    gt_path = write_ground_truth(out / "ground_truth.tum", T0 + gt_t, drive.poses(gt_t), datum)
    events: list[tuple[int, int, str, int]] = []
    imu = wheel = gnss = None
    if cfg.imu.enabled:
        imu = simulate_imu(drive, cfg.imu, rng_for(cfg.seed, "imu"))
        events += [(to_ns(T0 + t), _ORDER["imu"], "imu", i) for i, t in enumerate(imu.t)]
    if cfg.wheel.enabled:
        wheel = simulate_wheel(drive, cfg.wheel, rng_for(cfg.seed, "wheel"))
        events += [(to_ns(T0 + t), _ORDER["odom"], "odom", i) for i, t in enumerate(wheel.t)]
    if cfg.gnss.enabled:
        M = cfg.gnss.mount.matrix()
        denied = None
        if outage is not None:
            s0, s1, _ = outage

            def _in_outage(t: np.ndarray) -> np.ndarray:
                s, _, _ = drive.arc_length(t)
                return (s >= s0) & (s <= s1)

            denied = _in_outage
        gnss = simulate_gnss(world, lambda t: drive.sensor_poses(t, M)[:, :3, 3], drive.duration, cfg.gnss,
                             rng_for(cfg.seed, "gnss"), denied)
        events += [(to_ns(T0 + t), _ORDER["gnss"], "gnss", i) for i, t in enumerate(gnss.t)]
    models = []
    for j, (lc, topic, frame) in enumerate(lidars):
        m = LidarModel(lc)
        n = int(np.floor((drive.duration - m.period) / m.period)) + 1 if drive.duration > m.period else 0
        models.append((m, lc, topic, frame, n, rng_for(cfg.seed, "lidar" if j == 0 else "lidar2d")))
        kind = "scan" if lc.planar else "lidar"
        events += [(to_ns(T0 + (i + 1) * m.period), _ORDER[kind] * 10 + j, f"L{j}", i) for i in range(n)]
    cam_labels = []
    if camera is not None:
        dtc = 1.0 / cfg.camera.rate_hz
        ncam = int(np.floor(drive.duration / dtc))
        events += [(to_ns(T0 + i * dtc), _ORDER["camera"] * 10, "camera", i) for i in range(ncam)]
    events.sort()
    elapsed["sensors_prep"] = time.perf_counter() - t_start
    bag_dir = out / "bag"
    n_lidar_total = sum(m[4] for m in models)
    done_lidar = 0
    lidar_time = 0.0
    pts_per_scan: list[int] = []
    with SimBagWriter(bag_dir) as bw:
        frames = {fr: lc.mount.matrix() for (lc, _, fr) in lidars}
        frames["imu"] = cfg.imu.mount.matrix()
        frames["gnss"] = cfg.gnss.mount.matrix()
        if camera is not None:
            frames["camera"] = cfg.camera.mount.matrix()
            if cfg.camera.frames:
                from .camera import optical_mount

                frames[cfg.camera.optical_frame] = optical_mount(frames["camera"])  # base_link_T_optical
        bw.tf_static(topics["tf_static"], to_ns(T0), "base_link", frames)
        av = cfg.imu.accel_noise_density ** 2 * cfg.imu.rate_hz
        gv = cfg.imu.gyro_noise_density ** 2 * cfg.imu.rate_hz
        dist = np.concatenate([[0.0], np.cumsum(np.abs(wheel.speed[:-1]) / cfg.wheel.rate_hz)]) if wheel else None
        for ns, _, kind, i in events:
            if kind == "imu":
                bw.imu(topics["imu"], ns, "imu", imu.accel[i], imu.gyro[i], av, gv)
            elif kind == "odom":
                d = dist[i]
                bw.odometry(topics["odom"], ns, "odom", "base_link", wheel.pose_xyyaw[i], wheel.speed[i],
                            wheel.yaw_rate[i], ((0.02 * d) ** 2 + 1e-4, (0.002 * d) ** 2 + 1e-6),
                            (cfg.wheel.speed_noise_sigma ** 2 + (cfg.wheel.scale_error * wheel.speed[i]) ** 2,
                             cfg.wheel.yaw_rate_noise_sigma ** 2))
            elif kind == "gnss":
                fix = bool(gnss.fix[i])
                lla = datum.to_geodetic(*gnss.enu[i]) if fix else (np.nan, np.nan, np.nan)
                bw.navsatfix(topics["gnss"], ns, "gnss", lla[0], lla[1], lla[2], gnss.cov[i] if fix else None, fix)
            elif kind == "camera":
                t = i / cfg.camera.rate_hz
                P = drive.sensor_poses(np.array([t]), cfg.camera.mount.matrix())[0]
                shot = camera(t, P)
                if cfg.camera.frames:
                    _camera_info(bw, cfg.camera, ns, camera.K)
                    bw.image(cfg.camera.image_topic, ns, cfg.camera.optical_frame, shot.frame)
                if shot.strip is not None:
                    bw.image(topics["camera"], ns, "camera", shot.strip)
                    cam_labels.append({"stamp_ns": ns, "patches": shot.labels})
            else:
                j = int(kind[1:])
                m, lc, topic, frame, n, rng = models[j]
                M = lc.mount.matrix()
                ts = time.perf_counter()
                sw = m.sweep(world, lambda tt: drive.sensor_poses(tt, M), i * m.period, rng)
                lidar_time += time.perf_counter() - ts
                stamp = to_ns(T0 + i * m.period)
                if lc.planar:
                    inten = np.zeros(lc.columns)
                    inten[sw.column] = sw.intensity
                    bw.laserscan(topic, stamp, ns, frame, sw.ranges_2d, inten, m.azimuth[0],
                                 2 * np.pi / lc.columns, m.column_dt, m.period, lc.min_range, lc.max_range)
                else:
                    bw.pointcloud(topic, stamp, ns, frame, sw.points, sw.intensity, sw.t_offset, sw.ring)
                pts_per_scan.append(len(sw.points))
                done_lidar += 1
                if done_lidar % 10 == 0 or done_lidar == n_lidar_total:
                    progress("lidar sweeps", done_lidar, n_lidar_total)
        counts = dict(bw.counts)
    elapsed["lidar_cast"] = lidar_time
    elapsed["bag"] = time.perf_counter() - t_start
    stats["topics"] = {k: int(v) for k, v in sorted(counts.items())}
    stats["lidar_points_per_scan_mean"] = float(np.mean(pts_per_scan)) if pts_per_scan else 0.0
    stats["ground_truth_poses"] = int(len(gt_t))
    if gnss is not None:
        err = np.linalg.norm((gnss.enu - gnss.truth)[gnss.fix, :2], axis=1)
        stats["gnss"] = {
            "epochs": int(len(gnss.t)), "fixes": int(gnss.fix.sum()),
            "no_fix": {r: int((gnss.reason == r).sum()) for r in sorted(set(gnss.reason.tolist()) - {""})},
            "epochs_with_nlos": int((gnss.n_nlos[gnss.fix] > 0).sum()),
            "horizontal_error_rms_m": float(np.sqrt(np.mean(err ** 2))) if len(err) else None,
            "horizontal_error_p95_m": float(np.percentile(err, 95)) if len(err) else None,
            "sky_view_mean": float(gnss.sky_view.mean()),
            "outage_window_m": None if outage is None else [outage[0], outage[1]],
            "outage_window_sky_view": None if outage is None else outage[2],
        }
    if imu is not None:
        stats["imu"] = {"initial_accel_bias": imu.accel_bias[0].tolist(), "initial_gyro_bias": imu.gyro_bias[0].tolist()}
    if wheel is not None:
        stats["wheel"] = {"slip_event_s": float(wheel.slipping.sum() / cfg.wheel.rate_hz)}
    stats["bag_sha256"] = bag_sha256(bag_dir)
    files = {"bag": bag_dir, "ground_truth": gt_path}
    if camera is not None:
        from .outputs import write_json

        files["camera_labels"] = write_json(out / "camera_patches.json", {"topic": topics["camera"], "frames": cam_labels})
    return stats, files


def _camera_info(bw: SimBagWriter, cc, stamp_ns: int, K: np.ndarray) -> None:
    """sensor_msgs/CameraInfo of a distortion-free pinhole (K, P = [K | 0], R = I), logged with each frame
    and before it, as camera drivers publish it."""
    T = bw.ts.types
    P = np.hstack([K, np.zeros((3, 1))])
    msg = T["sensor_msgs/msg/CameraInfo"](
        header=bw._header(stamp_ns, cc.optical_frame), height=cc.height, width=cc.width, distortion_model="plumb_bob",
        d=np.zeros(5), k=K.reshape(-1).astype(np.float64), r=np.eye(3).reshape(-1), p=P.reshape(-1).astype(np.float64),
        binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    bw._write(cc.info_topic, "sensor_msgs/msg/CameraInfo", msg, stamp_ns)
