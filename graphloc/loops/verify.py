"""Verification of a loop candidate: register the two maps from the guess, then test residual and overlap.

small-gicp registers the query map (source) onto the reference map (target) from the candidate's
``ref_T_query``: GICP for 3D maps, point-to-point ICP for planar ones (a 2D wall has no defined 3D
covariance, so GICP's plane model is arbitrary there). A coarse stage at ``coarse_factor`` x the fine
correspondence distance (on maps thinned to 4x the voxel) first, because a place-recognition guess is
only as good as its density cell.

Accepted only if (stated rule): the registration converged; the inlier RMS point distance is at most
``residual_threshold`` (default: one density cell); at least ``overlap_threshold`` of the smaller map's points
have a partner in the other within the fine correspondence distance. (KISS-SLAM counts shared voxels instead;
on planar maps, whose walls are one voxel thin, a 3 cm offset moves a wall across voxel borders, and on
ACES that count put right and wrong registrations on one continuum, where the point fraction left a gap:
0.37 and above for registrations that agree with the odometry to a metre, 0.18 and below for the rest.)
The covariance comes from the registration geometry:
the point-to-plane information the LiDAR frontend computes for its own between factors
(frontend/registration_covariance.py), of the query map's pose in the reference map's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ..frontend.registration_covariance import point_to_plane_information

__all__ = ["PreparedMap", "Verification", "VerifySettings", "point_overlap", "prepare", "verify"]


@dataclass(frozen=True)
class VerifySettings:
    resolution: float  # voxel of the verification maps and the overlap test (m)
    max_correspondence: float  # fine stage (m)
    coarse_factor: float
    max_iterations: int
    overlap_threshold: float
    residual_threshold: float
    planar: bool
    cov_neighbours: int = 8
    cov_max_points: int = 1500
    cov_sigma_floor: float = 0.02


@dataclass
class Verification:
    ok: bool
    reason: str  # "accepted" or the rejection reason
    ref_T_query: np.ndarray
    overlap: float = 0.0
    residual_rms: float = float("nan")
    covariance: Optional[np.ndarray] = None  # 6x6, [rot, trans] tangent at the query's pose


@dataclass
class PreparedMap:
    """A verification map downsampled once, with what every registration against it needs: small-gicp's cloud
    (with per-point covariances) and KD-tree, and scipy's tree for the overlap test. A window serves several
    candidates; preparing it per call was most of the cost (1.5 s a call on a 3D map)."""

    points: np.ndarray  # Nx3, the downsampled points
    cloud: object  # small_gicp.PointCloud
    tree: object  # small_gicp.KdTree
    kdtree: cKDTree
    coarse: tuple  # (PointCloud, KdTree) at COARSE_VOXELS x the resolution, for the coarse stage
    tree_xy: Optional[cKDTree] = None  # over the points' xy: a planar registration's covariance, built at first use

    def planar_tree(self) -> cKDTree:
        if self.tree_xy is None:
            self.tree_xy = cKDTree(self.points[:, :2])
        return self.tree_xy


#: the coarse stage's voxel, in fine voxels: its correspondence distance is coarse_factor times the fine one, and
#: searching that far in the fine cloud cost 1.4 s a registration on a 3D map
COARSE_VOXELS = 4.0


def prepare(points: np.ndarray, resolution: float) -> Optional[PreparedMap]:
    """``points`` downsampled at ``resolution`` (and coarser) with covariances and trees; None when there are none."""
    import small_gicp

    if len(points) == 0:
        return None
    p = np.ascontiguousarray(points, dtype=np.float64)
    cloud, tree = small_gicp.preprocess_points(p, float(resolution), num_neighbors=10, num_threads=1)
    coarse = small_gicp.preprocess_points(p, float(COARSE_VOXELS * resolution), num_neighbors=10, num_threads=1)
    pts = np.asarray(cloud.points())[:, :3]
    return PreparedMap(pts, cloud, tree, cKDTree(pts), coarse)


def point_overlap(source: np.ndarray, target: np.ndarray, target_tree: cKDTree, radius: float) -> tuple[float, float]:
    """(overlap, inlier RMS): the fraction of the smaller map's points within ``radius`` of the other map (both in
    one frame), and the RMS distance of those inliers."""
    if not len(source) or not len(target):
        return 0.0, float("inf")
    if len(source) <= len(target):
        d, _ = target_tree.query(source, distance_upper_bound=radius)
    else:
        d, _ = cKDTree(source).query(target, distance_upper_bound=radius)
    inl = np.isfinite(d)
    return float(inl.mean()), (float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf"))


def _planar(T: np.ndarray) -> np.ndarray:
    """Keep x, y and yaw: a 2D registration lives in the plane."""
    yaw = np.arctan2(T[1, 0], T[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:2, 3] = T[:2, 3]
    return out


def verify(ref: Optional[PreparedMap], query: Optional[PreparedMap], guess: np.ndarray,
           s: VerifySettings) -> Verification:
    """Register ``query`` (query anchor frame) onto ``ref`` (reference anchor frame) from ``guess`` (ref_T_query) and
    apply the acceptance rule of the module docstring. Both maps come from :func:`prepare` at ``s.resolution``."""
    import small_gicp

    if ref is None or query is None or len(ref.points) < 20 or len(query.points) < 20:
        return Verification(False, "too_few_points", guess)
    kind = "ICP" if s.planar else "GICP"
    T = np.asarray(guess, dtype=np.float64)
    converged = False
    stages = ((ref.coarse[0], query.coarse[0], ref.coarse[1], s.coarse_factor * s.max_correspondence),
              (ref.cloud, query.cloud, ref.tree, s.max_correspondence))
    for tgt, src, tree, dist in stages:
        # one thread: the same closures, bit for bit, on every run
        r = small_gicp.align(tgt, src, tree, T, registration_type=kind,
                             max_correspondence_distance=float(dist), max_iterations=int(s.max_iterations),
                             num_threads=1)
        T = np.asarray(r.T_target_source)
        converged = bool(r.converged)
    if s.planar:
        T = _planar(T)
    if not converged:
        return Verification(False, "not_converged", T)
    src = query.points
    moved = src @ T[:3, :3].T + T[:3, 3]
    ov, rms = point_overlap(moved, ref.points, ref.kdtree, s.max_correspondence)
    if ov < s.overlap_threshold:
        return Verification(False, "low_overlap", T, ov, rms)
    if not rms <= s.residual_threshold:
        return Verification(False, "high_residual", T, ov, rms)
    geo = point_to_plane_information(src, T, ref.points, k=s.cov_neighbours, max_points=s.cov_max_points,
                                     max_distance=4.0 * s.resolution, sigma_floor=s.cov_sigma_floor, planar=s.planar,
                                     map_tree=ref.planar_tree() if s.planar else ref.kdtree)
    if geo.n_used < 6:
        return Verification(False, "degenerate_registration", T, ov, rms)
    return Verification(True, "accepted", T, ov, rms, geo.covariance())
