"""Config of the OSM building-line frontend (virtual 2D scan, RDP lines, matching, factors).

Defaults work on the simulator's VLP-16 / OS1-64 drives through real OSM geometry and on the real
Ouster / fast_gicp scans the tests and benches read (see tests/test_lines_*.py and bench/bench_lines_*.py).
Every threshold that decides whether a measurement is used lives here, never in the code.
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .extrinsic import Extrinsic

__all__ = ["BuildingLinesConfig", "VirtualScanConfig", "SegmentConfig", "AssociationConfig", "LineFactorConfig",
           "OffsetConfig"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)


class VirtualScanConfig(_Model):
    """3D sweep -> one range per azimuth bin: nearest return in a height band above the ground.

    The band starts above car roofs and heads (1.5-1.9 m) so facades win over traffic and people;
    the ground is a robust plane through the lowest return of each polar cell.
    """

    azimuth_bins: int = Field(1024, ge=36, le=16384, description="bins over 360 deg (0.35 deg). No finer than "
                              "the sensor's columns (an Ouster OS1 1024, a VLP-16 1800 at 10 Hz): deskewing "
                              "shifts a wall's returns by a fraction of a column, and a bin the wall leaves empty "
                              "takes a return behind it, which cuts the facade into pieces under min_length")
    min_range: float = Field(1.5, ge=0.0, description="returns nearer than this are the vehicle itself")
    max_range: float = Field(60.0, gt=0.0)
    band_min: float = Field(2.2, description="band bottom, m above the ground")
    band_max: float = Field(12.0, description="band top, m above the ground")
    ground_cell_sectors: int = Field(32, ge=4, le=720, description="polar cells for the ground estimate")
    ground_cell_m: float = Field(4.0, gt=0.0, description="radial size of a ground cell")
    ground_max_range: float = Field(30.0, gt=0.0, description="cells beyond this do not vote on the ground plane")
    ground_sample: int = Field(8000, ge=100, description="at most about this many returns vote on the ground")
    ground_inlier_m: float = Field(0.25, gt=0.0, description="cell minimum this close to the plane is ground")
    planar_z_tol: float = Field(1e-3, ge=0.0, description="all |z| below this: a 2D scan, no virtual-scan step")

    @model_validator(mode="after")
    def _check(self) -> "VirtualScanConfig":
        if self.band_max <= self.band_min:
            raise ValueError(f"band_max ({self.band_max}) must be > band_min ({self.band_min})")
        if self.max_range <= self.min_range:
            raise ValueError(f"max_range ({self.max_range}) must be > min_range ({self.min_range})")
        return self


class SegmentConfig(_Model):
    """Virtual scan -> polylines (split at gaps) -> RDP -> segments that pass length, count, linearity."""

    rdp_epsilon: float = Field(0.35, gt=0.0, description="Douglas-Peucker tolerance, m (facades are flat)")
    max_gap: float = Field(1.5, gt=0.0, description="break the polyline where neighbours are farther apart, m")
    max_gap_rel: float = Field(0.08, ge=0.0, description="... or farther than this fraction of their range")
    min_length: float = Field(4.0, gt=0.0, description="shortest kept segment, m")
    min_points: int = Field(10, ge=3)
    max_rms: float = Field(0.2, gt=0.0, description="RMS distance of its points to the fitted line, m: a real facade "
                           "is no plane (window recesses, sills, balconies): the one wall of the real fast_gicp scan "
                           "that reaches the band fits at 0.146 m with these bins, so 0.2 m with margin (0.08 m, a "
                           "simulated wall's, found no wall on either real scanner); curved outlines still fail it "
                           "and the association gates judge the rest")


class AssociationConfig(_Model):
    """Scan segment <-> prior edge, near the predicted pose: gates, one-to-one, ambiguity."""

    search_radius: float = Field(60.0, gt=0.0, description="prior edges this close to the pose are candidates")
    max_distance: float = Field(2.5, gt=0.0, description="segment endpoints to the edge line, m (gate)")
    max_angle_deg: float = Field(8.0, gt=0.0, le=90.0, description="segment vs edge direction (gate)")
    min_overlap: float = Field(0.5, ge=0.0, le=1.0, description="fraction of the segment that must lie along the edge")
    overlap_margin: float = Field(1.0, ge=0.0, description="edge extended by this much at both ends for the overlap")
    ambiguity_margin: float = Field(1.0, ge=0.0, description="a second, non-collinear candidate within this many "
                                                            "metres of the best one makes the match ambiguous")
    collinear_tol: float = Field(0.5, ge=0.0, description="two edges on one line within this: not ambiguous")
    check_facing: bool = Field(True, description="the sensor must be on the outward side of the edge")
    one_to_one: bool = Field(True, description="each prior edge takes at most one segment per keyframe")
    track_corrections: bool = Field(True, description="batch: walk the keyframes in time order, match each one "
                                                      "from the pose the previous keyframes' line alignments imply "
                                                      "(graphloc.lines.tracking), so drift never builds up past "
                                                      "the distance gate")
    track_sigma_xy: float = Field(2.0, gt=0.0, description="tracking: sigma of the estimate at the start, m")
    track_sigma_yaw_deg: float = Field(2.0, gt=0.0, description="tracking: its yaw sigma at the start, deg")
    track_drift_xy: float = Field(0.02, ge=0.0, description="tracking: position sigma growth per metre travelled "
                                                             "(LiDAR odometry drift, ~1 %, with margin)")
    track_drift_yaw_deg: float = Field(0.02, ge=0.0, description="tracking: yaw sigma growth per metre, deg "
                                                                 "(LiDAR odometry ~0.005 deg/m, with margin)")
    track_gate_chi2: float = Field(16.27, gt=0.0, description="tracking: a correction past this Mahalanobis "
                                                              "distance (3 dof; 16.27 = 99.9 %) from the "
                                                              "prediction is refused")
    track_recover_max_distance: float = Field(8.0, gt=0.0, description="tracking: each edge's distance gate is 3 "
                                                                       "sigma of the prediction along its normal, "
                                                                       "from max_distance up to this, m (about a "
                                                                       "street's half width: past it the other "
                                                                       "side's facades come into reach)")
    seed_from_tracking: bool = Field(True, description="batch, first round: start the next optimisation from the "
                                                       "tracked poses (a drifted estimate is too far for the "
                                                       "robust line factors to pull back on their own)")


class LineFactorConfig(_Model):
    """How matches become factors: point-to-line (one CustomFactor per keyframe) or RIT pose correction."""

    mode: Literal["point_to_line", "pose_correction", "aligned_pose"] = Field(
        "aligned_pose", description="point_to_line: residuals of segment points against the OSM lines (a Python "
                                     "factor per keyframe); pose_correction: align the lines (RIT study) and add "
                                     "the pose as a prior, map offset held; aligned_pose: the same alignment in the "
                                     "published map's frame, as a compiled between factor from the area's map frame "
                                     "to the keyframe (graphloc.lines.aligned_pose)")
    building_sigma: float = Field(0.5, ge=0.0, description="aligned_pose: how far one building's outline is off "
                                  "from its neighbours', per axis, m (OSM outlines traced from aerial imagery are "
                                  "0.5-3 m off; one shift for all of a building's walls)")
    free_sigma: float = Field(1e3, gt=0.0, description="aligned_pose: sigma of z, roll and pitch in the factor, "
                              "which facade lines do not measure (so large they leave them to the other sensors)")
    residual_points: Literal["endpoints", "points"] = Field("points")
    points_per_segment: int = Field(8, ge=2, le=200, description="'points': evenly chosen points of each segment")
    sigma: float = Field(0.3, gt=0.0, description="per-endpoint sigma, m: map tracing error + scan noise; "
                                                  "'points' inflate it by sqrt(n/2) (one wall, one error)")
    robust: Literal["none", "huber", "cauchy"] = Field("cauchy")
    robust_k: float = Field(2.0, gt=0.0, description="kernel width in sigmas")
    min_matches: int = Field(1, ge=1, description="fewer matched segments at a keyframe: no factor")
    correction_min_matches: int = Field(2, ge=1, description="pose_correction needs this many non-parallel lines")
    correction_loose_sigma: float = Field(10.0, gt=0.0, description="z, roll, pitch sigma of the correction prior")


class OffsetConfig(_Model):
    """The published map's offset from the true world: one Pose2 per area, with a prior."""

    enabled: bool = True
    tile_m: float = Field(0.0, ge=0.0, description="0: one variable for the whole prior; else square tiles")
    prior_sigma: float = Field(3.0, gt=0.0, description="offset prior sigma per axis, m")
    rotation: bool = Field(True, description="estimate a rotation about the area centre too")
    prior_sigma_rot_deg: float = Field(2.0, gt=0.0)
    fixed_rot_sigma_deg: float = Field(1e-4, gt=0.0, description="rotation off: held to 0 this tightly")


class BuildingLinesConfig(_Model):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)

    enabled: bool = True
    prior_path: Optional[str] = Field(None, description="prior file (priors.load_prior); a prior the driver gives "
                                      "(FrontendContext.prior) wins")
    extrinsic: Optional[Extrinsic] = Field(None, description="body_T_lidar of the sweeps the lines are cut from; "
                                           "None: the LiDAR odometry's (one LiDAR, one mount)")
    scan_time_tol_s: float = Field(1e-4, ge=0.0, description="keyframe time must equal the scan time (or lie "
                                                             "within its sweep) this closely")
    deskew: bool = Field(True, description="move each sweep's points to the keyframe time with the predicted "
                                           "motion (needs point_times)")
    deskew_max_dt_s: float = Field(0.5, gt=0.0, description="no deskew when the previous keyframe is older "
                                                            "(its motion says little about this sweep)")
    associate_on_keyframe: Literal["auto", "always", "never"] = Field(
        "auto", description="associate as each keyframe arrives (online daemon): 'auto' does it when "
                            "the driver says the graph is tied to the world (FrontendContext.world_anchored); "
                            "batch runs associate in after_optimise")
    reassociate: bool = Field(True, description="after each batch optimisation, redo every keyframe's matches")
    min_spacing_m: float = Field(
        1.0, ge=0.0, description="cut lines from a keyframe only this far (predicted travel) from the last one that "
        "was: sweeps a few tens of centimetres apart see the same walls with the same map error, one measurement "
        "rather than several (a keyframe every 10 Hz sweep would count each facade three times at 10 m/s and "
        "triple the cost); 0: every keyframe with a sweep")
    scan: VirtualScanConfig = Field(default_factory=VirtualScanConfig)
    segments: SegmentConfig = Field(default_factory=SegmentConfig)
    association: AssociationConfig = Field(default_factory=AssociationConfig)
    factor: LineFactorConfig = Field(default_factory=LineFactorConfig)
    offset: OffsetConfig = Field(default_factory=OffsetConfig)
