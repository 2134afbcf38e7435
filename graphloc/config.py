"""Every tunable as data: one pydantic model per section, loaded from YAML, defaults that work.

As in KISS-ICP's config package, a user's file only names what differs from the defaults; an
unknown key or a value out of range is an error that names the field, never a silent default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .extrinsic import Extrinsic
from .frontend.buildings_config import BuildingLinesConfig
from .frontend.map_matching_config import MapMatchingConfig
from .frontend.landmarks_config import LandmarkConfig

__all__ = ["GraphlocConfig", "load_config", "ConfigError"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TopicsConfig(_Section):
    """Bag topics per sensor kind; None means detect by message type."""

    lidar: Optional[str] = None
    gnss: Optional[str] = None
    imu: Optional[str] = None
    odom: Optional[str] = None

    def as_dict(self) -> dict[str, str]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class InputConfig(_Section):
    format: Optional[str] = Field(None, description="reader name (rosbag, kitti_raw, carmen, nmea); None = detect")
    topics: TopicsConfig = TopicsConfig()
    options: dict[str, Any] = Field(default_factory=dict, description="reader options, e.g. carmen scan_odometry")
    reorder_window_s: float = Field(0.05, ge=0.0, le=10.0, description="messages later than this are rejected, not reordered")


Vec3 = tuple[float, float, float]
RobustName = Literal["none", "huber", "cauchy", "tukey", "dcs", "geman_mcclure"]


ExtrinsicConfig = Extrinsic  # body_T_sensor, shared with the simulator (graphloc/extrinsic.py)


class KeyframeConfig(_Section):
    """When a new pose variable is made: on messages of ``trigger`` kind, at most every ``min_interval_s``."""

    trigger: Literal["auto", "lidar", "odom", "gnss", "imu"] = "auto"
    also_on: list[Literal["gnss", "odom", "lidar"]] = Field(
        default_factory=list, description="also make a keyframe at each message of these kinds (e.g. gnss: fixes land exactly on a pose)")
    min_interval_s: float = Field(0.0, ge=0.0)
    min_distance_m: float = Field(0.0, ge=0.0, description="with lidar: new keyframe after this much motion")
    min_angle_rad: float = Field(0.0, ge=0.0)
    max_interval_s: float = Field(1.0, gt=0.0, description="a keyframe at least this often while moving or not")


class WheelOdometryConfig(_Section):
    enabled: bool = True
    use: Literal["twist", "pose"] = Field("twist", description="integrate body velocities, or difference the odometry poses")
    sigma_translation_per_m: float = Field(0.05, gt=0.0, description="1-sigma translation noise per metre travelled")
    sigma_translation_min: float = Field(0.005, gt=0.0)
    sigma_lateral_per_m: float = Field(0.02, gt=0.0, description="sideways and vertical slip of a wheeled base, per metre")
    sigma_rotation_per_rad: float = Field(0.1, gt=0.0, description="yaw noise per radian turned")
    sigma_rotation_per_m: float = Field(0.0, ge=0.0, description="yaw noise per metre travelled (uneven wheels); "
                                        "gmapping's str")
    sigma_translation_per_rad: float = Field(0.0, ge=0.0, description="translation noise per radian turned; gmapping's srt")
    sigma_rotation_min: float = Field(0.002, gt=0.0)
    sigma_roll_pitch: float = Field(0.05, gt=0.0, description="wheels know nothing of tilt: loose per step")
    use_rotation: bool = Field(True, description="False: translation only (skid-steer yaw rates are poor; let the IMU turn)")
    robust: RobustName = Field("none", description="kernel for slip and bumps (huber, cauchy, ...)")
    robust_k: float = Field(3.0, gt=0.0)
    max_gap_s: float = Field(1.0, gt=0.0, description="longer gaps in odometry are rejected, not bridged")
    twist_integration: Literal["auto", "hold", "linear"] = Field(
        "auto", description="twist between stamps: held (zero order) or interpolated (second order, for samples of "
        "the instantaneous velocity); auto: linear with calibration (steps tight to a mm), else hold")
    # systematic errors as states (graphloc.frontend.wheel_calibration); twist mode only
    calibration: bool = Field(False, description="estimate speed scale, slip per acceleration and yaw-rate scale as "
                              "random-walk states, with steps as tight as the encoders' white noise (a car on a cone "
                              "track: slip is 1 % per m/s^2, the white noise 0.1 %)")
    calibration_segment: int = Field(15, ge=1, description="keyframes sharing one calibration state")
    calibration_prior_sigma: Vec3 = Field(
        (0.05, 0.02, 0.05), description="(speed scale, slip per m/s^2, yaw-rate scale): tyre radius and track width "
        "are known to a few %; slip 2 % per m/s^2 is twice a road tyre's (slip stiffness ~15 x load)")
    calibration_walk_per_sqrt_m: Vec3 = Field(
        (2e-4, 2e-4, 2e-4), description="random walk of the three per sqrt(metre) driven: tyres warming change the "
        "rolling radius by ~0.5 % over the first km (0.005 / sqrt(1000 m))")
    speed_noise_sigma: float = Field(0.02, gt=0.0, description="white noise of one speed sample, m/s (the simulator's "
                                     "encoder model; a 2048-tick encoder at 50 Hz is ~0.01)")
    yaw_rate_noise_sigma: float = Field(0.005, gt=0.0, description="white noise of one yaw-rate sample, rad/s")
    accel_window_s: float = Field(0.06, gt=0.0, description="speeds at a step's ends are averaged over +- this "
                                  "(for the step's mean acceleration)")
    calibrated_sigma_min_m: float = Field(
        0.002, gt=0.0, description="floor of a calibrated step's forward sigma: gravity along a 3 % grade reads as "
        "0.3 m/s^2 of acceleration, 0.3 % of slip at 1 % per m/s^2, 2.4 mm over a 0.8 m step")
    calibrated_lateral_per_m: float = Field(
        0.02, gt=0.0, description="sideways sigma of a calibrated step per metre: the body origin's sideslip angle "
        "(0.02: 1.1 deg, a car near its grip limit; a kinematic vehicle, as the track simulator's, has none)")
    calibrated_sigma_min_rad: float = Field(2e-4, gt=0.0, description="floor of a calibrated step's yaw sigma")
    calibration_robust: RobustName = Field("huber", description="kernel of a calibrated step: wheel-spin events "
                                           "(15 % over-read for 0.5 s) are outliers of the slip model")
    spin_detection: bool = Field(True, description="calibrated steps with an accelerometer: flag wheel-speed samples "
                                 "the accelerometer contradicts (graphloc.frontend.wheel_spin) and loosen the step "
                                 "by the distance they over- or under-read")
    spin_accel_sigma: float = Field(1.0, gt=0.0, description="unmodelled forward acceleration between two wheel "
                                    "samples, m/s^2: accelerometer noise and bias, grade")
    spin_gate_sigmas: float = Field(6.0, gt=0.0, description="innovation gate of the speed check, sigmas")
    spin_max_spell_s: float = Field(2.0, gt=0.0, description="a flagged spell longer than this is a real change: "
                                    "the check restarts at the wheel speed")


class ImuConfig(_Section):
    enabled: bool = True
    extrinsic: ExtrinsicConfig = ExtrinsicConfig()
    orientation: Literal["auto", "none", "attitude", "attitude_relative_yaw", "full"] = Field(
        "auto", description="how a reported AHRS orientation is used: none, roll/pitch only, roll/pitch + yaw "
        "change, or absolute roll/pitch/yaw; auto: full without GNSS, attitude_relative_yaw with it (an AHRS's yaw "
        "reference is rarely ENU north)")
    orientation_sigma_rad: Optional[float] = Field(None, gt=0.0, description="override the message's orientation covariance")
    orientation_sigma_min_rad: float = Field(0.005, gt=0.0)
    preintegration: bool = Field(False, description="CombinedImuFactor between keyframes (velocity and bias states)")
    gyro_between: Literal["auto", "on", "off"] = Field(
        "auto", description="rotation between keyframes from the integrated gyro; auto: only when nothing better "
        "(no reported yaw, no preintegration), since an uncompensated gyro bias (0.01 rad/s on the Husky's) drifts")
    gravity: float = 9.80665
    accel_noise_density: float = Field(0.01, gt=0.0, description="m/s^2/sqrt(Hz)")
    gyro_noise_density: float = Field(1.75e-4, gt=0.0, description="rad/s/sqrt(Hz)")
    accel_bias_random_walk: float = Field(1.67e-4, gt=0.0)
    gyro_bias_random_walk: float = Field(2.91e-6, gt=0.0)
    integration_sigma: float = Field(1e-4, ge=0.0)
    bias_prior_sigma_accel: float = Field(0.1, gt=0.0)
    bias_prior_sigma_gyro: float = Field(5e-3, gt=0.0)
    velocity_prior_sigma: float = Field(1.0, gt=0.0)
    max_gap_s: float = Field(0.5, gt=0.0)
    sample_hold: Literal["forward", "backward"] = Field(
        "forward", description="a sample's reading holds until the next (forward) or since the previous one "
        "(backward: logs whose dt column is the interval before the sample, as GTSAM's KITTI file)")


class GnssConfig(_Section):
    enabled: bool = True
    lever_arm: Vec3 = Field((0.0, 0.0, 0.0), description="antenna position in the body frame [m]")
    sigma_default_m: float = Field(3.0, gt=0.0, description="horizontal sigma when a fix reports no covariance")
    sigma_min_m: float = Field(0.05, gt=0.0)
    covariance_scale: float = Field(1.0, gt=0.0, description="drivers are often optimistic: scale reported variances")
    vertical: Literal["full", "weak", "off"] = Field("full", description="weak or off where fix altitude is unreliable")
    weak_vertical_sigma_m: float = Field(30.0, gt=0.0)
    robust: RobustName = "huber"
    robust_k: float = Field(1.345, gt=0.0)
    gate_probability: float = Field(0.999, gt=0.5, lt=1.0, description="chi-square innovation gate; fixes outside are rejected")
    max_keyframe_dt_s: float = Field(0.06, gt=0.0, description="fixes this close to a keyframe attach to it directly")
    max_motion_dt_s: float = Field(1.0, gt=0.0, description="farther fixes attach through the predicted motion, up to this")
    max_age_s: float = Field(3600.0, gt=0.0, description="fixes this far before the log start are rejected as 'far past'")
    initial_heading_from_course: bool = Field(True, description="rotate the dead-reckoned start onto the GNSS course (haversine)")
    course_min_distance_m: float = Field(5.0, gt=0.0)
    initial_alignment: Literal["course", "robust_fit"] = Field(
        "robust_fit", description="course: heading from the first fixes only; robust_fit: then refined on every fix "
        "(Cauchy-weighted planar Procrustes), for canyons where the first fixes are off")


class LidarConfig(_Section):
    """KISS-ICP as a library; defaults are KISS-ICP's own for 3D sensors."""

    enabled: bool = True
    extrinsic: ExtrinsicConfig = ExtrinsicConfig()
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


class SensorsConfig(_Section):
    lidar: LidarConfig = LidarConfig()
    odom: WheelOdometryConfig = WheelOdometryConfig()
    imu: ImuConfig = ImuConfig()
    gnss: GnssConfig = GnssConfig()
    buildings: BuildingLinesConfig = BuildingLinesConfig()
    landmarks: LandmarkConfig = LandmarkConfig()
    map: MapMatchingConfig = MapMatchingConfig()


class SmootherConfig(_Section):
    kind: Literal["batch"] = "batch"
    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(1e-6, gt=0.0)
    gating_rounds: int = Field(2, ge=0, description="optimise, gate GNSS, re-optimise: this many times")
    marginals: bool = True
    prior_sigma_rot: float = Field(1e-3, gt=0.0)
    prior_sigma_trans: float = Field(1e-3, gt=0.0)


class EvalConfig(_Section):
    align: Literal["se3", "sim3", "none"] = "se3"
    max_dt_s: float = Field(0.01, gt=0.0, description="time tolerance when pairing estimate and reference poses")
    rpe_delta: float = Field(1.0, gt=0.0)
    rpe_unit: Literal["frames", "m"] = "frames"


class GraphlocConfig(_Section):
    input: InputConfig = InputConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    sensors: SensorsConfig = SensorsConfig()
    smoother: SmootherConfig = SmootherConfig()
    eval: EvalConfig = EvalConfig()


class ConfigError(ValueError):
    pass


def load_config(path: Optional[str | Path] = None) -> GraphlocConfig:
    """Defaults when ``path`` is None; otherwise the YAML merged over them, validated."""
    if path is None:
        return GraphlocConfig()
    p = Path(path)
    return validate_section(GraphlocConfig, read_yaml_mapping(p), p)


def read_yaml_mapping(p: Path) -> dict:
    """The top-level mapping of a YAML config file, or a ConfigError naming the file."""
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping of sections")
    return data


def validate_section(model, data: dict, p: Path, prefix: str = ""):
    """``model`` validated from ``data``; the first error names the file and the dotted field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = prefix + ".".join(str(x) for x in first["loc"])
        raise ConfigError(f"{p}: {where}: {first['msg']} ({exc.error_count()} error(s))") from None
