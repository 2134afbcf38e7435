"""Config of scan-to-map localization: each keyframe's sweep registered against a saved point-cloud map.

Defaults suit the VLP-16-class drives of the simulator and the ``map.ply`` that ``graphloc optimise``
writes (half-voxel thinned keyframe points). Every threshold that decides whether a match is used
lives here.
"""

from __future__ import annotations

from typing import Optional

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["MapMatchingConfig"]


class MapMatchingConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)

    enabled: bool = True
    map_path: Optional[str] = Field(None, description="PLY map (graphloc optimise's map.ply); "
                                                       "a map the driver gives (FrontendContext.point_map) wins")
    every: int = Field(1, ge=1, description="match every N-th LiDAR keyframe (odometry carries the ones between)")
    max_points: int = Field(1500, ge=50, description="sweep points registered (a stride through the sweep)")
    min_range: float = Field(1.5, ge=0.0, description="nearer returns are the vehicle itself")
    map_voxel_m: float = Field(1.0, gt=0.0, description="scale of the map's surfaces: normals from neighbours within "
                                                        "3 voxels, covariance neighbourhoods within 4 (KISS-ICP's voxel "
                                                        "for 100 m sensors)")
    crop_radius_m: float = Field(40.0, gt=0.0, description="map points within this of the prediction are the ICP target")
    max_correspondence_m: float = Field(1.5, gt=0.0, description="ICP correspondence distance; also the largest "
                                                                 "prediction error the match can pull in")
    kernel_m: float = Field(0.5, gt=0.0, description="Tukey kernel scale of the ICP, m")
    max_iterations: int = Field(15, ge=1, description="ICP iterations (point-to-plane from a prediction within "
                                                      "decimetres converges in a few)")
    inlier_m: float = Field(0.5, gt=0.0, description="a registered point this close to a map point is an inlier "
                                                      "(the map is thinned to one point per half voxel)")
    min_inlier_fraction: float = Field(0.5, gt=0.0, le=1.0, description="fewer inliers: the place is not in the map")
    max_correction_m: float = Field(2.0, gt=0.0, description="a match moving the prediction more is rejected")
    max_correction_rad: float = Field(0.1, gt=0.0)
    cov_scale: float = Field(2.0, gt=0.0, description="factor covariance = scale x point-to-plane covariance "
                                                      "(as the LiDAR odometry's)")
    cov_max_points: int = Field(600, ge=50)
    cov_neighbours: int = Field(8, ge=3)
    cov_sigma_floor_m: float = Field(0.05, gt=0.0, description="floor on the residual RMS (a map is older than the scan)")
    floor_sigma_m: float = Field(0.02, gt=0.0, description="added to the factor's translation sigma: a map is only "
                                                            "as good as the run that wrote it, whatever the point count says")
    floor_sigma_rad: float = Field(0.002, gt=0.0)
    robust_k: float = Field(1.345, gt=0.0, description="Huber kernel on the map factor")
    deskew_max_dt_s: float = Field(0.5, gt=0.0, description="no deskew when the previous keyframe is older")
