"""Loop closure: place recognition over local maps, verified registrations, robust closure factors.

Defaults follow rules tied to the LiDAR section (so the same file serves a 2D laser and a 3D sensor):
local maps split every third of the sensor's range, density maps at half the LiDAR voxel (map-closures'
own default pairs its 0.5 m density map with KISS-ICP's 1.0 m voxel), and the verification thresholds
of map-closures (at least 5 RANSAC inliers); the overlap test counts points, not KISS-SLAM's voxels
(graphloc/loops/verify.py says why), with 0.3 the lower edge of the gap between right and wrong
registrations on ACES (measured against the odometry, not against the ground-truth relations).
"""

from __future__ import annotations

from typing import Optional

from pydantic import Field

from .base import RobustName, Section

__all__ = ["LoopsConfig"]


class LoopsConfig(Section):
    """Batch loop closing after the first optimisation, where the log has LiDAR or laser scans."""

    enabled: bool = Field(True, description="close loops where the run has LiDAR / laser keyframe scans")
    split_m: Optional[float] = Field(None, gt=0.0, description="a new local map after this displacement from the "
                                     "last one's origin; None: a third of the LiDAR max range")
    density_resolution_m: Optional[float] = Field(None, gt=0.0, description="map-closures density-map cell; None: "
                                                  "half the LiDAR voxel")
    inliers_threshold: int = Field(5, ge=3, description="fewest RANSAC inliers of a map-closures candidate "
                                   "(map-closures / KISS-SLAM default)")
    hamming_distance_threshold: int = Field(50, ge=1, description="ORB descriptor match distance (map-closures default)")
    top_k: int = Field(3, ge=1, description="candidates kept per new local map (best by inliers)")
    window_m: Optional[float] = Field(None, gt=0.0, description="verification maps: keyframes within this path length "
                                      "either side of a local map's origin; None: split_m")
    distance_candidates: bool = Field(True, description="also propose local maps whose origins lie within "
                                      "distance_gate_sigma of each other by the pose marginals (a revisit the "
                                      "place recognition missed); their guess is the current estimate")
    distance_gate_sigma: float = Field(3.0, gt=0.0, description="how many marginal sigmas two origins may differ by")
    distance_gate_floor_m: Optional[float] = Field(None, gt=0.0, description="smallest radius of that gate; None: "
                                                   "window_m / 2")
    max_distance_candidates: int = Field(2, ge=0, description="distance candidates per local map (nearest first)")
    overlap_threshold: float = Field(0.3, gt=0.0, le=1.0, description="accepted only if this fraction of the smaller "
                                     "registered map's points lie within the fine correspondence distance of the other")
    residual_threshold: Optional[float] = Field(None, gt=0.0, description="accepted only if the inlier RMS distance is "
                                                "at most this (m); None: the density-map cell")
    max_correspondence_m: Optional[float] = Field(None, gt=0.0, description="fine registration's correspondence "
                                                  "distance; None: sqrt(3) x density cell (KISS-SLAM's ICP threshold)")
    coarse_factor: float = Field(8.0, ge=1.0, description="coarse registration first, at this many times the fine "
                                 "correspondence distance: a place-recognition guess is only cell-accurate")
    max_iterations: int = Field(50, ge=1, description="registration iterations per stage")
    cov_scale: float = Field(1.0, gt=0.0, description="closure covariance = scale x registration covariance")
    sigma_floor_m: Optional[float] = Field(None, gt=0.0, description="floor on a closure's translation sigma; None: "
                                           "half the density-map cell")
    sigma_floor_rad: float = Field(0.005, gt=0.0, description="floor on a closure's rotation sigma")
    robust: RobustName = Field("cauchy", description="kernel on the closure factors")
    robust_k: float = Field(1.0, gt=0.0, description="kernel width in sigmas")
    chi2_quantile: float = Field(0.999, gt=0.5, lt=1.0, description="after optimising, a closure whose Gaussian "
                                 "residual exceeds this chi-square quantile is removed and the graph re-optimised")
    rounds: int = Field(1, ge=1, description="loop-closing passes; each after the first works on the closed "
                        "estimate (straighter local maps, nearer distance candidates) and stops when one adds nothing")
    gate_rounds: int = Field(10, ge=0, description="optimise, remove inconsistent closures, re-optimise: this many times")
