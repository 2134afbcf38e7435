"""LiDAR odometry: KISS-ICP as a library, one between factor per keyframe pair.

KISS-ICP registers every scan against its local map (deskewed with per-point times); this
frontend keeps the pose history KISS-ICP does not, predicts motion for keyframing, and gives
each between factor a covariance from the registration geometry (registration_covariance.py),
so degenerate places are uncertain along their axis. 2D laser scans (CARMEN) go through the same
code as planar point sets: z, roll and pitch are then held by the plane.
"""

from __future__ import annotations

import bisect
import functools
from pathlib import Path
from typing import Optional

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from ..config import LidarConfig
from ..geo import Datum
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..types import LidarScan, ScanOdometry, Stamped
from .base import Export, Frontend, FrontendContext, Hints
from .registration_covariance import point_to_plane_information

__all__ = ["LidarOdometryFrontend", "first_point_per_voxel"]


def first_point_per_voxel(map_points: np.ndarray, voxel_size: float) -> np.ndarray:
    """KISS-ICP's local map thinned to its first point in each of its voxels.

    The same points as ``kiss_icp.voxelization.voxel_down_sample(map_points, voxel_size)`` when
    ``map_points`` is ``VoxelHashMap.point_cloud()`` at the map's own voxel size: that cloud lists
    each voxel's points together, so a voxel starts wherever the voxel index changes. One
    vectorised pass instead of a hash-map insert per point (and two copies through pybind's point
    vector): 4 ms instead of 9 on a 143k-point VLP-16 map.
    """
    pts = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return pts
    v = np.floor(pts / voxel_size)
    first = np.empty(len(pts), dtype=bool)
    first[0] = True
    np.any(v[1:] != v[:-1], axis=1, out=first[1:])
    return pts[first]


@functools.lru_cache(maxsize=1)
def _kiss_keeping_frame():
    """KissICP that keeps the frame it thinned at half a voxel (its local map's input).

    The registration covariance and the maps need those points; thinning the frame a second time
    here cost ~1 ms a scan on a VLP-16 sweep, on the hot path of every scan.
    """
    from kiss_icp.kiss_icp import KissICP

    class _KissICP(KissICP):
        frame_downsample: Optional[np.ndarray] = None

        def voxelize(self, iframe):
            source, self.frame_downsample = super().voxelize(iframe)
            return source, self.frame_downsample

    return _KissICP


class LidarOdometryFrontend(Frontend):
    kind = "lidar"
    kinds = ("lidar", "scan_odom")  # a scan record's own odometry pose (CARMEN) seeds its registration
    tag = "lidar"
    consumes = ("motion", "rotation")  # wheel motion and gyro rotation: KISS-ICP's deskew and initial guess
    hint_rank = 0  # scan registration is the best motion a run has

    def __init__(self, cfg: LidarConfig, context: FrontendContext) -> None:
        super().__init__(context)
        from kiss_icp.config import load_config as kiss_load_config

        self.cfg = cfg
        kc = kiss_load_config(None)
        kc.data.max_range = cfg.max_range
        kc.data.min_range = cfg.min_range
        kc.data.deskew = cfg.deskew
        kc.mapping.voxel_size = cfg.voxel_size or cfg.max_range / 100.0
        kc.mapping.max_points_per_voxel = cfg.max_points_per_voxel
        kc.registration.max_num_iterations = cfg.max_iterations
        if cfg.fixed_threshold is not None:
            kc.adaptive_threshold.fixed_threshold = cfg.fixed_threshold
        self.kiss_config = kc
        self.odom = _kiss_keeping_frame()(kc)
        self._map_cache: Optional[tuple] = None
        self.body_T_lidar = cfg.extrinsic.pose3()
        self._T_bl = self.body_T_lidar.matrix()
        self._T_lb = np.linalg.inv(self._T_bl)
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []  # KISS-ICP world_T_lidar per registered scan
        self.keyframe_points: dict[int, np.ndarray] = {}  # keyframe index -> keypoints (sensor frame, float32)
        self._last_msg: Optional[LidarScan] = None
        self._scan_odom: Optional[tuple[float, np.ndarray]] = None  # the newest ScanOdometry (t, pose)
        self._last_odom: Optional[np.ndarray] = None  # the one of the last registered scan
        self._last_source: Optional[np.ndarray] = None
        self._planar: Optional[bool] = None
        self.register_s = 0.0
        self.covariance_s = 0.0

    # -- registration ------------------------------------------------------------------------

    def _use_odometry_prior(self) -> bool:
        mp = self.cfg.motion_prior
        return mp == "odometry" or (mp == "auto" and (self.hints.motion is not None or self.hints.rotation is not None))

    def _prior_delta(self, msg: LidarScan, t1: float) -> Optional[np.ndarray]:
        """Motion since the last scan, in the lidar frame, for KISS-ICP's deskew and initial guess.

        Translation from the wheel odometry (or the scan's own odometry pose), rotation from the gyro
        when there is one: KISS-ICP's constant-velocity guess misses the start of a sharp turn, and
        on a 16-beam sensor in a junction with little structure it then never catches up.
        """
        if self._last_msg is None:
            return None
        t0 = self.times[-1]
        d_body = None
        prev_odom, cur_odom = self._last_odom, self._odom_of(msg)
        if prev_odom is not None and cur_odom is not None:
            d_body = np.linalg.inv(prev_odom) @ cur_odom
        elif self.hints.motion is not None:
            d = self.hints.motion(t0, t1)
            d_body = None if d is None else d.matrix()
        R = self.hints.rotation(t0, t1) if self.hints.rotation is not None else None
        if d_body is None and R is None:
            return None
        if d_body is None:
            # keep KISS-ICP's constant-velocity translation, in the body frame
            d_body = self._T_bl @ self.odom.last_delta @ self._T_lb
        if R is not None:
            d_body = d_body.copy()
            d_body[:3, :3] = R.matrix()
        return self._T_lb @ d_body @ self._T_bl

    def push(self, msg: Stamped) -> None:
        import time

        if isinstance(msg, ScanOdometry):
            self._scan_odom = (msg.t, msg.pose)
            return
        if not isinstance(msg, LidarScan):
            return
        pts = msg.points
        finite = None
        # one sum is ~5x cheaper than a per-point isfinite on a 30k-point sweep; NaN or inf anywhere
        # makes it non-finite, and only then are the bad points found and dropped
        if not np.isfinite(pts.sum()):
            finite = np.all(np.isfinite(pts), axis=1)
            self.rejections.add("nan_points_dropped", msg.origin)
            pts = pts[finite]
        if len(pts) < 10:
            self.rejections.add("empty_scan", msg.origin)
            return
        pt = self._point_times(msg, finite)
        t_pose = self._pose_time(msg, finite, pt)
        if self.times and t_pose <= self.times[-1]:
            self.rejections.add("time_not_increasing", msg.origin)
            return
        if self._planar is None:
            self._planar = self.cfg.planar == "yes" or (self.cfg.planar == "auto" and bool(np.all(pts[:, 2] == 0.0)))
        ts = np.zeros(0)
        if pt is not None:
            span = pt.max() - pt.min()
            ts = (pt - pt.min()) / span if span > 0 else np.zeros(0)  # KISS-ICP wants [0, 1] within the sweep
        if self._use_odometry_prior():
            d = self._prior_delta(msg, t_pose)
            if d is not None:
                self.odom.last_delta = d
        t0 = time.perf_counter()
        _, source = self.odom.register_frame(pts, ts)
        self.register_s += time.perf_counter() - t0
        # the registration keypoints are few on a 2D scan: the covariance uses the denser frame
        dense = self.odom.frame_downsample
        self.times.append(t_pose)
        self.poses.append(self.odom.last_pose.copy())
        self._last_msg = msg
        self._last_odom = self._odom_of(msg)
        self._last_source = np.asarray(source)
        self._last_dense = np.asarray(dense)
        self.accepted += 1

    def _odom_of(self, scan: LidarScan) -> Optional[np.ndarray]:
        """The odometry pose the log recorded with this scan (a ScanOdometry at its stamp), if any."""
        if self._scan_odom is not None and self._scan_odom[0] == scan.t:
            return self._scan_odom[1]
        return None

    def _point_times(self, msg: LidarScan, finite: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
        """The kept points' times when the sweep is deskewed, else None."""
        if not self.cfg.deskew or msg.point_times is None or not len(msg.point_times):
            return None
        pt = np.asarray(msg.point_times, dtype=np.float64)
        return pt if finite is None else pt[finite]

    def _pose_time(self, msg: LidarScan, finite: Optional[np.ndarray] = None,
                   point_times: Optional[np.ndarray] = None) -> float:
        """KISS-ICP 1.3 deskews a sweep to its last point (normalised time 1: tests/test_lidar_frontend.py
        checks it), so the pose it registers is the pose at the sweep's end. Half a sweep off, a 10 Hz
        sensor at 8 m/s puts every keyframe 0.4 m behind where the other sensors see it."""
        pt = point_times if point_times is not None else self._point_times(msg, finite)
        return msg.t if pt is None else float(pt.max())

    def keyframe_time(self, msg: Stamped) -> Optional[float]:
        if isinstance(msg, LidarScan) and self.times and self._last_msg is msg:
            return self.times[-1]
        return None

    def offers(self) -> Hints:
        return Hints(motion=self.predict)

    # -- motion and factors ------------------------------------------------------------------

    def _lidar_pose_at(self, t: float) -> Optional[np.ndarray]:
        if not self.times or t < self.times[0] or t > self.times[-1]:
            return None
        k = bisect.bisect_left(self.times, t)
        if k < len(self.times) and self.times[k] == t:
            return self.poses[k]
        a, b = gtsam.Pose3(self.poses[k - 1]), gtsam.Pose3(self.poses[k])
        alpha = (t - self.times[k - 1]) / (self.times[k] - self.times[k - 1])
        return a.slerp(alpha, b).matrix()

    def predict(self, t0: float, t1: float) -> Optional[gtsam.Pose3]:
        a, b = self._lidar_pose_at(t0), self._lidar_pose_at(t1)
        if a is None or b is None:
            return None
        return gtsam.Pose3(self._T_bl @ np.linalg.inv(a) @ b @ self._T_lb)

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        import time

        t = pg.times[i]
        if not self.times or self.times[-1] != t or self._last_source is None:
            return  # keyframe made by another sensor: this frontend has no scan exactly here
        dense = self._last_dense
        if len(dense) > 5000:  # bounded memory on long drives: maps need shape, not every point
            dense = dense[np.linspace(0, len(dense) - 1, 5000).astype(int)]
        self.keyframe_points[i] = dense.astype(np.float32)
        self._keyframe_scan = getattr(self, "_keyframe_scan", {})
        self._keyframe_scan[i] = len(self.times) - 1
        if i == 0:
            return
        prev_kf = next((k for k in range(i - 1, -1, -1) if k in self._keyframe_scan), None)
        if prev_kf is None:
            return
        j = self._keyframe_scan[prev_kf]
        t_start = time.perf_counter()
        # one point per voxel: a neighbourhood of k then spans several voxels and shows the surface,
        # not the blob of up to max_points_per_voxel repeated hits of one spot
        # the local map changes slowly between keyframes: thin it again only every few keyframes
        cache = self._map_cache
        if cache is None or i - cache[0] >= self.cfg.cov_map_refresh:
            pts = first_point_per_voxel(self.odom.local_map.point_cloud(), self.kiss_config.mapping.voxel_size)
            # an unbalanced tree builds in half the time and finds the same neighbours
            cache = (i, pts, cKDTree(pts[:, :2] if self._planar else pts, balanced_tree=False, compact_nodes=False))
            self._map_cache = cache
        map_pts, map_tree = cache[1], cache[2]
        geo = point_to_plane_information(self._last_dense, self.poses[-1], map_pts, map_tree=map_tree,
                                         k=self.cfg.cov_neighbours, max_points=self.cfg.cov_max_points,
                                         max_distance=4.0 * self.kiss_config.mapping.voxel_size,
                                         sigma_floor=self.cfg.cov_sigma_floor_m, planar=bool(self._planar))
        self.covariance_s += time.perf_counter() - t_start
        delta_l = np.linalg.inv(self.poses[j]) @ self.poses[-1]
        delta_b = gtsam.Pose3(self._T_bl @ delta_l @ self._T_lb)
        self.n_used_hist = getattr(self, "n_used_hist", [])
        self.n_used_hist.append(geo.n_used)
        if geo.n_used < 6:
            self.rejections.add("degenerate_registration", f"keyframe {i} t={t:.3f}")
            cov_l = np.diag([0.1] * 3 + [1.0] * 3) ** 2
        else:
            cov_l = self.cfg.cov_scale * geo.covariance()
        # lidar tangent -> body tangent: Ad(body_T_lidar) cov Ad^T
        Ad = self.body_T_lidar.AdjointMap()
        cov_b = Ad @ cov_l @ Ad.T
        if self._planar:
            for k in (0, 1, 5):  # roll, pitch, z
                cov_b[k, :] = cov_b[:, k] = 0.0
                cov_b[k, k] = self.cfg.planar_sigma**2
        cov_b = 0.5 * (cov_b + cov_b.T) + np.eye(6) * 1e-10
        model = noise.robust(noise.from_covariance(cov_b), self.cfg.robust, self.cfg.robust_k)
        pg.add(gtsam.BetweenFactorPose3(X(prev_kf), X(i), delta_b, model), self.tag, t=t,
               residual_rms=geo.residual_rms, n_points=geo.n_used)

    def dense_poses(self, pg: PoseGraph, values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
        """world_T_body at every registered scan: each placed relative to the last keyframe before it.

        Keyframes keep the graph small; users and benchmarks still want a pose per scan.
        """
        kf_scans = sorted((scan_idx, kf) for kf, scan_idx in getattr(self, "_keyframe_scan", {}).items())
        if not kf_scans:
            return np.zeros(0), np.zeros((0, 4, 4))
        out_t, out_p = [], []
        c = 0
        for j, t in enumerate(self.times):
            while c + 1 < len(kf_scans) and kf_scans[c + 1][0] <= j:
                c += 1
            sj, kf = kf_scans[c]
            if sj > j:
                continue  # scans before the first keyframe
            rel = self._T_bl @ np.linalg.inv(self.poses[sj]) @ self.poses[j] @ self._T_lb
            out_t.append(t)
            out_p.append(values.atPose3(X(kf)).matrix() @ rel)
        return np.asarray(out_t), np.asarray(out_p)

    def world_T_sensor(self, values: gtsam.Values) -> dict[int, np.ndarray]:
        """Optimised sensor poses of the keyframes that hold a scan."""
        return {k: values.atPose3(X(k)).matrix() @ self._T_bl for k in self.keyframe_points}

    def forget_before(self, t: float, i_keep: int) -> int:
        """Scan poses before ``t`` and keyframe clouds before ``i_keep`` (the newest keyframe's stays: the
        next between factor starts there)."""
        n = max(0, bisect.bisect_left(self.times, t) - 1)
        ks = getattr(self, "_keyframe_scan", {})  # keyframe -> scan index: it shifts with the trimmed pose list
        latest = max(ks) if ks else None
        for k in [k for k in ks if k < i_keep and k != latest]:
            del ks[k]
        if ks:
            n = min(n, min(ks.values()))
        del self.times[:n]
        del self.poses[:n]
        for k in ks:
            ks[k] -= n
        for k in [k for k in self.keyframe_points if k < i_keep and k != latest]:
            del self.keyframe_points[k]
        return n

    def export(self, pg: PoseGraph, values: gtsam.Values, out_dir: Path, datum: Optional[Datum]) -> Export:
        """The point-cloud map and occupancy grid from the keyframe scans at their optimised poses."""
        if not self.keyframe_points:
            return Export()
        from ..io.map_files import write_keyframe_maps

        poses = self.world_T_sensor(values)
        files = write_keyframe_maps(self.keyframe_points, poses, Path(out_dir), datum, planar=bool(self._planar),
                                    voxel=0.5 * float(self.kiss_config.mapping.voxel_size))
        return Export(files=files)

    def summary(self) -> dict:
        s = super().summary()
        s.update({"register_s": self.register_s, "covariance_s": self.covariance_s, "scans": len(self.times),
                  "planar": bool(self._planar)})
        return s
