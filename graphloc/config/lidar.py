"""KISS-ICP as the LiDAR odometry, plus what graphloc adds (registration covariance, planar mode)."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import Field

from .base import RobustName, Section
from .extrinsic import Extrinsic

__all__ = ["LidarConfig"]


class LidarConfig(Section):
    """KISS-ICP as a library; defaults are KISS-ICP's own for 3D sensors."""

    enabled: bool = True
    extrinsic: Extrinsic = Extrinsic()
    max_range: float = Field(100.0, gt=0.0)
    min_range: float = Field(0.0, ge=0.0)
    voxel_size: Optional[float] = Field(None, gt=0.0, description="None: max_range / 100, KISS-ICP's rule")
    deskew: bool = True
    fixed_threshold: Optional[float] = Field(None, gt=0.0, description="None: KISS-ICP's adaptive threshold")
    max_points_per_voxel: int = Field(20, ge=1)
    max_iterations: int = Field(500, ge=1, description="KISS-ICP's ICP iteration cap (its default 500 means until "
                                "converged); a real-time caller bounds it: the slow scans are the ones that iterate")
    motion_prior: Literal["auto", "constant_velocity", "odometry"] = Field(
        "auto", description="initial guess per scan: odometry when the driver has one (needed on 2D logs with "
        "irregular timing and turns on the spot), else KISS-ICP's constant velocity")
    planar: Literal["auto", "yes", "no"] = Field("auto", description="2D scans: z, roll, pitch held by the plane")
    cov_max_points: int = Field(600, ge=50, description="points used for the registration covariance (cost is linear)")
    cov_neighbours: int = Field(8, ge=3)
    cov_map_refresh: int = Field(5, ge=1, description="re-thin the local map for the covariance every N keyframes")
    cov_sigma_floor_m: float = Field(0.02, gt=0.0, description="floor on the point-to-plane residual RMS")
    cov_scale: float = Field(2.0, gt=0.0, description="between-keyframe covariance = scale x scan-to-map covariance")
    planar_sigma: float = Field(1e-3, gt=0.0, description="sigma of z, roll, pitch between planar keyframes")
    robust: RobustName = Field("none", description="kernel against failed registrations")
    robust_k: float = Field(3.0, gt=0.0)
