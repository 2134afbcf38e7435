"""Scan-to-map localization: each LiDAR keyframe registered against a saved point-cloud map, as an absolute pose factor.

What the daemon's localization mode needs from ``graphloc optimise``'s ``map.ply``: the map is in
the world frame of the run that wrote it, so a sweep registered against it says where the vehicle
is in that frame, without GNSS, and pulls a rough relocalization (a fix, a pose typed in) onto
the map within a few keyframes (what hdl_localization does with NDT).

Per keyframe whose own sweep this is (``sweep.scan_at``), once the graph is tied to the world
(``context.world_anchored``):

1. a stride of ``max_points`` sweep points, deskewed to the keyframe time with the predicted motion;
2. open3d point-to-plane ICP (Tukey kernel) against the map around the predicted pose
   ``pg.values[X(i)]`` (normals estimated once for the whole map);
3. gates: the fraction of points within ``inlier_m`` of the map after registration, and the size
   of the correction against the prediction; every rejection counted with its reason;
4. ``PriorFactorPose3`` on X(i) with the covariance of the point-to-plane geometry at the solution
   (``registration_covariance``: a corridor in the map is uncertain along its axis), under Huber.
"""

from __future__ import annotations

import time
from typing import Any, Optional

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from ..config.extrinsic import Extrinsic
from ..config.map_matching import MapMatchingConfig
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..io.map_files import read_point_map
from ..lines.virtual_scan import deskew_points
from ..types import LidarScan, Stamped
from .base import Frontend, FrontendContext
from .registration_covariance import point_to_plane_information
from .sweep import scan_at, sensor_twist

__all__ = ["MapMatchingFrontend"]


class MapMatchingFrontend(Frontend):
    kind = "lidar"
    tag = "map"
    is_absolute = True

    def __init__(self, cfg: MapMatchingConfig, context: FrontendContext, mount: Optional[Extrinsic] = None) -> None:
        """``mount``: body_T_lidar of the sweeps (the registry passes the LiDAR odometry's)."""
        super().__init__(context)
        self.cfg = cfg
        self.body_T_sensor = (mount or Extrinsic()).pose3()
        self._last: Optional[LidarScan] = None
        self._map: Optional[tuple[np.ndarray, np.ndarray, cKDTree, bool]] = None
        self._kf_seen = 0
        self._attempts = 0  # keyframes registered (timed), matched or not
        self.matched: dict[int, dict[str, float]] = {}  # keyframe -> inlier fraction, correction, rms
        self.timing_s = 0.0

    # -- the map -----------------------------------------------------------------------------

    def _load(self):
        """Map normals (what the point-to-plane ICP needs) and a KD-tree (crop, inliers, covariance), built once."""
        if self._map is None:
            pts = self.context.point_map
            if pts is None:
                if self.cfg.map_path is None:
                    return None
                pts = read_point_map(self.cfg.map_path)
            import open3d as o3d

            pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
            planar = bool(np.all(pts[:, 2] == 0.0))
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            # normals once for the whole map (a planar map's lie in the plane: fitted to xy neighbours)
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * self.cfg.map_voxel_m, max_nn=16))
            normals = np.asarray(pc.normals)
            tree = cKDTree(pts[:, :2] if planar else pts, balanced_tree=False, compact_nodes=False)
            self._map = (normals, pts, tree, planar)
        return self._map

    def _register(self, src: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """open3d point-to-plane ICP (Tukey kernel) of the sweep against the map within ``crop_radius_m``.

        Point-to-plane converges in a few iterations against a thinned map, where point-to-point
        (KISS-ICP's) crawls along the ground plane for a hundred. open3d builds its KD-tree on the
        target at every call, hence the crop. Returns world_T_sensor (the prediction when the crop is empty).
        """
        import open3d as o3d

        normals, pts, tree, planar = self._map
        idx = tree.query_ball_point(pred[:2, 3] if planar else pred[:3, 3], self.cfg.crop_radius_m)
        if len(idx) < 100:
            return pred
        idx = np.asarray(idx)
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[idx]))
        tgt.normals = o3d.utility.Vector3dVector(normals[idx])
        srcp = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
        reg = o3d.pipelines.registration
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=self.cfg.kernel_m))
        res = reg.registration_icp(srcp, tgt, self.cfg.max_correspondence_m, pred, est,
                                   reg.ICPConvergenceCriteria(max_iteration=self.cfg.max_iterations))
        return np.asarray(res.transformation)

    # -- stream ------------------------------------------------------------------------------

    def push(self, msg: Stamped) -> None:
        if not isinstance(msg, LidarScan):
            self.rejections.add("not_a_lidar_scan", msg.origin)
            return
        if msg.n_points == 0:
            self.rejections.add("empty_scan", msg.origin)
            return
        self._last = msg

    def _sweep_points(self, pg: PoseGraph, i: int, s: LidarScan) -> np.ndarray:
        pts = np.asarray(s.points, dtype=np.float64)
        ok = np.all(np.isfinite(pts), axis=1) & (np.linalg.norm(pts, axis=1) >= self.cfg.min_range)
        idx = np.flatnonzero(ok)
        if len(idx) > self.cfg.max_points:
            idx = idx[np.linspace(0, len(idx) - 1, self.cfg.max_points).astype(int)]
        times = None if s.point_times is None else np.asarray(s.point_times)[idx]
        return deskew_points(pts[idx], times, pg.times[i],
                             sensor_twist(pg, i, self.body_T_sensor, self.cfg.deskew_max_dt_s))

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        s = scan_at(self._last, pg.times[i])
        if s is None:
            return  # keyframe made by another sensor
        self._last = None
        if not self.context.world_anchored:
            self.rejections.add("not_in_map_frame_yet", f"keyframe {i}")
            return
        self._kf_seen += 1
        if (self._kf_seen - 1) % self.cfg.every:
            return
        m = self._load()
        if m is None:
            self.rejections.add("no_map", f"keyframe {i}")
            return
        t0 = time.perf_counter()
        _, map_pts, tree, planar = m
        src = self._sweep_points(pg, i, s)
        if len(src) < 50:
            self.rejections.add("too_few_points", f"keyframe {i}: {len(src)}")
            return
        pred = pg.values.atPose3(X(i)).compose(self.body_T_sensor)
        T = self._register(src, pred.matrix())
        self._attempts += 1
        pw = src @ T[:3, :3].T + T[:3, 3]
        d, _ = tree.query(pw[:, :2] if planar else pw, k=1, distance_upper_bound=self.cfg.inlier_m)
        inl = float(np.mean(np.isfinite(d)))
        corr = pred.between(gtsam.Pose3(T))
        dt_m, dr = float(np.linalg.norm(corr.translation())), float(np.linalg.norm(gtsam.Rot3.Logmap(corr.rotation())))
        self.timing_s += time.perf_counter() - t0
        if inl < self.cfg.min_inlier_fraction:
            self.rejections.add("few_inliers", f"keyframe {i}: {inl:.2f} of the sweep on the map")
            return
        if dt_m > self.cfg.max_correction_m or dr > self.cfg.max_correction_rad:
            self.rejections.add("correction_too_large", f"keyframe {i}: {dt_m:.2f} m, {np.degrees(dr):.1f} deg")
            return
        geo = point_to_plane_information(src, T, map_pts, map_tree=tree, k=self.cfg.cov_neighbours,
                                         max_points=self.cfg.cov_max_points,
                                         max_distance=4.0 * self.cfg.map_voxel_m,
                                         sigma_floor=self.cfg.cov_sigma_floor_m, planar=planar)
        if geo.n_used < 6:
            self.rejections.add("degenerate_geometry", f"keyframe {i}: {geo.n_used} planar points")
            return
        # sensor tangent -> body tangent; the prior is on world_T_body = world_T_sensor * sensor_T_body
        Ad = self.body_T_sensor.AdjointMap()
        cov_b = Ad @ (self.cfg.cov_scale * geo.covariance()) @ Ad.T
        floor = np.array([self.cfg.floor_sigma_rad] * 3 + [self.cfg.floor_sigma_m] * 3) ** 2
        cov_b = 0.5 * (cov_b + cov_b.T) + np.diag(floor)
        world_T_body = gtsam.Pose3(T).compose(self.body_T_sensor.inverse())
        model = noise.robust(noise.from_covariance(cov_b), "huber", self.cfg.robust_k)
        pg.add(gtsam.PriorFactorPose3(X(i), world_T_body, model), self.tag, t=pg.times[i], inliers=inl,
               correction_m=dt_m)
        self.matched[i] = {"inliers": inl, "correction_m": dt_m, "correction_rad": dr, "residual_rms": geo.residual_rms}
        self.accepted += 1

    def summary(self) -> dict[str, Any]:
        s = super().summary()
        c = np.array([m["correction_m"] for m in self.matched.values()]) if self.matched else np.zeros(0)
        s.update({"matched_keyframes": len(self.matched), "correction_m_p50": float(np.median(c)) if len(c) else None,
                  "ms_per_match": 1e3 * self.timing_s / max(1, self._attempts)})
        return s
