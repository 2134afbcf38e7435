"""Config of the landmark frontend (cones, trees): detection, colour, association, SLAM or localization.

Every number that decides what becomes a landmark lives here (docs/architecture.md: numbers that matter live
in config). Defaults are tuned on the simulated Formula Student track (RPLidar-A2-like 2D scanner at
0.18 m, VLP-16 at 1.2 m) with FSG cone sizes; Victoria Park trees use ``data/configs``-style overrides
(``inputs: [landmark]``, wider gates).
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .extrinsic import Extrinsic

__all__ = ["LandmarkConfig", "DetectionConfig", "AssociationConfig", "ColourConfig", "ConeGeometry"]


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)


class ConeGeometry(_M):
    """A cone as a frustum: the centre lies this far behind the surface a beam hits at height z.

    FSG small cone: 228 mm base plate, body radius 0.096 m at the plate (20 mm) tapering to 0.018 m
    at 325 mm; the big orange one is 285 mm / 505 mm (graphloc.sim.cones, FSG rules D 8.1).
    """

    bottom_radius: float = Field(0.0958, gt=0, description="body radius just above the base plate, m")
    top_radius: float = Field(0.0182, ge=0)
    height: float = Field(0.325, gt=0)
    plate: float = Field(0.02, ge=0, description="base plate thickness, m (the body starts above it)")

    def radius_at(self, z):
        """Body radius at height ``z`` above the ground (array or float), clipped to the body."""
        import numpy as np

        f = np.clip((np.asarray(z, dtype=np.float64) - self.plate) / (self.height - self.plate), 0.0, 1.0)
        return self.bottom_radius + (self.top_radius - self.bottom_radius) * f


class DetectionConfig(_M):
    """Clustering and gates: what a cone looks like to the LiDAR."""

    mode: Literal["auto", "planar", "3d"] = Field("auto", description="auto: planar when the scan has ranges/angles or z == 0")
    min_range: float = Field(0.5, ge=0.0)
    max_range: float = Field(10.0, gt=0.0, description="cones beyond are too sparse to be worth a factor")
    cluster_tolerance_m: float = Field(0.3, gt=0.0, description="Euclidean clustering: neighbours closer than this join")
    min_points: int = Field(1, ge=1)
    max_points: int = Field(400, ge=1)
    max_width_m: float = Field(0.40, gt=0.0, description="largest horizontal extent of a cone cluster")
    isolation_m: float = Field(0.5, ge=0.0, description="no other return this close around the cluster (a cone stands alone)")
    scan_height_m: Optional[float] = Field(None, description="planar: height of the scan plane above ground; None: the mount z")
    # 3D
    ground_distance_m: float = Field(0.05, gt=0.0, description="RANSAC inlier distance of the ground plane")
    ground_iterations: int = Field(100, ge=10)
    ground_max_points: int = Field(2000, ge=10, description="ground plane fitted to at most this many of the candidate "
                                   "points (a random draw): RANSAC's cost is points x iterations")
    min_height_m: float = Field(0.03, ge=0.0, description="points lower than this above the ground are ground")
    max_height_m: float = Field(0.70, gt=0.0, description="cluster tops above this are not cones")
    # noise of one detection
    range_sigma_rel: float = Field(0.02, ge=0.0, description="per-point range noise, fraction of range (RPLidar A2: 1-2.5 %)")
    range_sigma_min: float = Field(0.015, gt=0.0)
    bearing_sigma_rad: float = Field(0.006, gt=0.0, description="per-point bearing noise (half an RPLidar column)")
    centroid_sigma_floor_m: float = Field(0.01, gt=0.0, description="model error of the surface-to-centre correction")
    z_sigma_m: float = Field(0.05, gt=0.0, description="height sigma of a cone's reference point")
    range_gate_sigmas: float = Field(3.0, ge=0.0, description="detections are kept to max_range plus this many "
                                     "per-point range sigmas; the landmark frontend then gates on the predicted range "
                                     "(a hard gate on the measured range keeps the returns that came back short)")

    def range_gate_m(self) -> float:
        """The detection-stage range gate: ``max_range`` widened by the range noise there."""
        return self.max_range + self.range_gate_sigmas * max(self.range_sigma_min, self.range_sigma_rel * self.max_range)

    @model_validator(mode="after")
    def _check(self) -> "DetectionConfig":
        if self.min_range >= self.max_range:
            raise ValueError("min_range must be < max_range")
        if self.min_points > self.max_points:
            raise ValueError("min_points must be <= max_points")
        return self


class AssociationConfig(_M):
    """Data association: which detection is which landmark."""

    method: Literal["icnn", "jcbb", "hybrid", "given"] = Field(
        "hybrid", description="icnn: nearest neighbour per detection; jcbb: joint compatibility branch and bound; "
        "hybrid: JCBB only when ICNN finds more than one candidate for some detection; given: the message's landmark_id")
    gate_probability: float = Field(0.99, gt=0.5, lt=1.0, description="chi-square gate of the Mahalanobis distance")
    pose_sigma_xy_m: float = Field(0.10, ge=0.0, description="pose uncertainty added to every innovation (relative to the map)")
    pose_sigma_yaw_rad: float = Field(0.01, ge=0.0)
    use_marginals: bool = Field(False, description="gate with the iSAM2 marginals of pose and landmark (long loops "
                                "with big drift, Victoria Park) instead of the fixed pose sigmas (cone tracks: fast)")
    refresh_candidates: bool = Field(False, description="read candidate landmark positions from iSAM2 at every "
                                     "association (loops that move the map by metres: Victoria Park) instead of the "
                                     "positions cached every 50 keyframes (cone tracks: fast)")
    refresh_margin_m: float = Field(3.0, ge=0.0, description="landmarks this far beyond max_range are candidates "
                                    "(their cached position may be stale by up to this much)")
    jcbb_max_nodes: int = Field(5000, ge=10, description="branch-and-bound budget per keyframe; best so far is kept")
    use_colour: bool = Field(True, description="colour is a constraint: incompatible colours never associate")
    min_colour_agreement: float = Field(0.2, ge=0.0, le=1.0, description="P(same colour) below this forbids a pairing")
    confirm_after: int = Field(3, ge=1, description="a new landmark becomes a variable after this many sightings")
    tentative_timeout_keyframes: int = Field(30, ge=1, description="a tentative landmark unseen this long is dropped")
    new_landmark_min_separation_m: float = Field(1.0, ge=0.0, description="no new landmark this close to an existing one")
    loop_closure_label: Optional[str] = Field("big_orange", description="class whose landmarks are re-found with the wider gate")
    loop_closure_gate_m: float = Field(3.0, gt=0.0, description="wider Euclidean gate for the loop-closure class")


class ColourConfig(_M):
    """Colour classifiers: camera CNN when a camera is present, LiDAR intensity profile when not."""

    lidar_intensity: bool = Field(True, description="classify cone colour from the intensity of its returns")
    intensity_weights: Optional[str] = Field(None, description="3D intensity-profile classifier weights; None: bundled")
    camera_weights: Optional[str] = Field(None, description="camera patch CNN weights; None: bundled")
    planar_dark_threshold: float = Field(30.0, ge=0.0, description="2D scan: stripe returns darker than this are "
                                         "yellow cones (black stripe)")
    planar_bright_threshold: float = Field(100.0, ge=0.0, description="2D scan: brighter than this are blue or "
                                           "orange (white stripe); in between: unknown")
    min_confidence: float = Field(0.6, ge=0.0, le=1.0, description="class probabilities below this count as unknown")
    camera: Optional[bool] = Field(None, description="colour LiDAR detections with the camera CNN as well (fused with "
                                   "the intensity classifier): None: whenever the log has camera frames and the "
                                   "weights load; False: never; True: the same, and a missing weights file is an error")
    camera_mount: Optional[Extrinsic] = Field(None, description="body_T_camera of the image's (optical: z forward, x "
                                              "right, y down) frame; None: from the log's /tf_static")
    camera_max_frame_dt_s: float = Field(0.25, gt=0.0, description="a detection is coloured by the nearest frame "
                                         "within this of its time, moved there by the odometry: a 5 Hz camera's period "
                                         "and a margin, since the frame after a sweep is often not in yet when the "
                                         "sweep's keyframe is processed")
    camera_min_window_px: float = Field(8.0, gt=0.0, description="windows smaller than this (far cones) are not classified")


class LandmarkConfig(_M):
    enabled: bool = True
    mode: Literal["slam", "localize"] = Field("slam", description="slam: build the map; localize: only associate "
                                              "with the landmarks of map_path, never add one")
    map_path: Optional[str] = Field(None, description="localize: cone map to read (.csv or .geojson)")
    map_out: Optional[str] = Field(None, description="slam: write the cone map here after optimising (.csv; a "
                                   ".geojson beside it when the datum is known)")
    map_sigma_floor_m: float = Field(0.01, gt=0.0, description="localize: floor on a map landmark's sigma")
    inputs: list[Literal["lidar", "landmark"]] = Field(
        default_factory=lambda: ["lidar"], description="message kinds consumed: lidar scans (detected here) and/or "
        "landmark observations (detected upstream: Victoria Park trees, another detector)")
    mount: Extrinsic = Field(default_factory=lambda: Extrinsic(xyz=(1.5, 0.0, 0.18)))
    observation_mount: Extrinsic = Field(default_factory=Extrinsic,
                                           description="body_T_sensor of LandmarkObservation positions (identity: body frame)")
    cone: ConeGeometry = Field(default_factory=ConeGeometry)
    big_cone: Optional[ConeGeometry] = Field(
        default_factory=lambda: ConeGeometry(bottom_radius=0.1197, top_radius=0.0228, height=0.505, plate=0.02),
        description="the loop-closure class's larger cone (FSG big orange: 285 mm base, 505 mm high); each detection "
        "is also placed as this cone, and a landmark that its returns' width or height (or its colour) shows is one "
        "uses that placement; None: every cone is ``cone``")
    detection: DetectionConfig = Field(default_factory=DetectionConfig)
    association: AssociationConfig = Field(default_factory=AssociationConfig)
    colour: ColourConfig = Field(default_factory=ColourConfig)
    max_keyframe_dt_s: float = Field(0.2, gt=0.0, description="a detection must lie within this of a keyframe")
    predict_step: bool = Field(True, description="place detections between keyframes by the step the new keyframe's "
                               "odometry factor predicts at the latest calibration estimate, where that factor holds "
                               "calibration states; off, or a plain between factor (the raw odometry, slip and all): "
                               "by the previous estimated step rescaled by the odometry")
    step_from_tag: str = Field("odom", description="tag of the odometry factors whose prediction places detections")
    bearing_sigma_floor_rad: float = Field(0.002, gt=0.0)
    range_sigma_floor_m: float = Field(0.01, gt=0.0)
    robust: Literal["none", "huber", "cauchy", "tukey"] = "huber"
    robust_k: float = Field(2.0, gt=0.0)
    anchor_sigma: float = Field(1e-3, gt=0.0, description="prior on the first pose of the frontend's own iSAM2 estimate")
    estimate_every: int = Field(5, ge=1, description="solve the frontend's iSAM2 for the newest pose every this many "
                                "keyframes, carry it by the predicted odometry step in between (1: every keyframe)")
    isam_revisit_gap_keyframes: int = Field(
        30, ge=0, description="a landmark seen again after this many keyframes out of view gets a new variable in the "
        "frontend's own iSAM2, held by a prior at its estimate (update cost flat over laps; the graph keeps one "
        "variable); 0: one variable throughout")
    isam_window_keyframes: int = Field(
        300, ge=0, description="every this many keyframes the frontend's own iSAM2 starts afresh from the newest pose, "
        "its calibration states and every landmark, held by priors at their estimates and marginals (iSAM2's update "
        "has a part linear in the variables it holds; figures in docs/config_notes.md); 0: never")
    isam_relinearize_threshold: float = Field(0.05, gt=0.0)
    isam_relinearize_skip: int = Field(10, ge=1, description="relinearize every this many updates: latency")
    isam_factorization: Literal["QR", "CHOLESKY"] = Field(
        "CHOLESKY", description="the frontend iSAM2's factorization: Cholesky, about twice as fast with the same "
        "associations (docs/config_notes.md); QR for graphs with near-degenerate steps")
    datum: Optional[tuple[float, float, float]] = Field(
        None, description="lat, lon, h of the world origin for the GeoJSON map when the run has no datum")

    @model_validator(mode="after")
    def _check(self) -> "LandmarkConfig":
        if self.mode == "localize" and not self.map_path:
            raise ValueError("mode 'localize' needs map_path (a cone map written by a slam run)")
        if not self.inputs:
            raise ValueError("inputs must name at least one of lidar, landmark")
        return self
