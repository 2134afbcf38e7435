"""Every tunable of the simulator as pydantic models with validated fields and working defaults.

Numbers that matter (noise densities, ranges, rates) live here, with the datasheet they came from,
never inside the sensor code. A run's manifest is ``UrbanSimConfig.model_dump()`` plus the seed, so
any bag can be regenerated from its manifest alone.
"""

from __future__ import annotations

import math
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .extrinsic import Extrinsic

__all__ = [
    "LidarConfig",
    "LIDAR_PRESETS",
    "lidar_preset",
    "ImuConfig",
    "WheelConfig",
    "GnssConfig",
    "TerrainConfig",
    "FurnitureConfig",
    "DiscrepancyConfig",
    "RouteConfig",
    "CameraConfig",
    "Extrinsic",
    "UrbanSimConfig",
    "TrackSimConfig",
    "parse_length",
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)


def parse_length(text: str | float | int) -> float:
    """'3km', '500m', '300', '2.5 km' -> metres (a command-line length)."""
    if isinstance(text, (int, float)):
        return float(text)
    s = str(text).strip().lower().replace(" ", "")
    scale = 1.0
    if s.endswith("km"):
        s, scale = s[:-2], 1000.0
    elif s.endswith("m"):
        s = s[:-1]
    try:
        v = float(s) * scale
    except ValueError:
        raise ValueError(f"length must look like 3km, 500m or 300, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"length must be positive, got {text!r}")
    return v


class LidarConfig(_Model):
    """A spinning LiDAR: beam elevations, columns per sweep, rate, range model and dropouts.

    ``elevations_deg`` lists the beams explicitly when the datasheet gives them (VLP-16); otherwise
    ``n_beams`` spread evenly over [min, max] (HDL-64E, OS1-64, both near-uniform). ``columns`` is the
    number of firings per revolution; each column is cast from the pose at its own time, so the sweep
    shows the motion distortion a real sensor has. A 2D sensor is one beam at 0 deg.
    """

    name: str = "vlp16"
    n_beams: int = Field(16, ge=1, le=256)
    min_elevation_deg: float = Field(-15.0, ge=-90, le=90)
    max_elevation_deg: float = Field(15.0, ge=-90, le=90)
    elevations_deg: Optional[list[float]] = None
    columns: int = Field(1800, ge=8, le=8192)
    rate_hz: float = Field(10.0, gt=0, le=100)
    min_range: float = Field(0.5, ge=0)
    max_range: float = Field(100.0, gt=0)
    range_noise_sigma: float = Field(0.015, ge=0, description="1-sigma range noise, m (VLP-16: +-3 cm accuracy)")
    range_noise_rel: float = Field(0.0, ge=0, description="extra sigma proportional to range (RPLidar: 1-2.5 %)")
    dropout_prob: float = Field(0.01, ge=0, le=1, description="chance a return is lost regardless of target")
    low_reflectivity_dropout: float = Field(
        0.05, ge=0, le=1, description="reflectivity below which returns beyond half max range are lost"
    )
    intensity_noise_sigma: float = Field(2.0, ge=0, description="intensity noise, 0..255 units")
    mount: Extrinsic = Field(default_factory=lambda: Extrinsic(xyz=(0.0, 0.0, 1.9)))
    planar: bool = Field(False, description="publish as sensor_msgs/LaserScan (2D sensors)")

    @model_validator(mode="after")
    def _check(self) -> "LidarConfig":
        if self.max_elevation_deg < self.min_elevation_deg:
            raise ValueError("max_elevation_deg must be >= min_elevation_deg")
        if self.elevations_deg is not None and len(self.elevations_deg) != self.n_beams:
            raise ValueError(f"elevations_deg has {len(self.elevations_deg)} entries, n_beams is {self.n_beams}")
        if self.min_range >= self.max_range:
            raise ValueError("min_range must be < max_range")
        return self

    def beam_elevations_rad(self):
        import numpy as np

        if self.elevations_deg is not None:
            return np.radians(np.asarray(self.elevations_deg, dtype=np.float64))
        if self.n_beams == 1:
            return np.radians(np.array([0.5 * (self.min_elevation_deg + self.max_elevation_deg)]))
        return np.radians(np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.n_beams))


# Datasheet presets. VLP-16: 16 beams at 2 deg steps over +-15 deg, 0.2 deg azimuth at 10 Hz (1800
# columns), 100 m, +-3 cm. OS1-64 (rev. 6 datasheet): 45 deg vertical (+-22.5), 1024 columns at 10 Hz,
# 120 m (80 % lambertian), +-3 cm precision (1-sigma ~1.5 cm). HDL-64E S2: +2..-24.8 deg, ~0.17 deg
# azimuth at 10 Hz (2048 columns here), 120 m, < 2 cm. RPLidar A2M8: 360 deg, 8000 samples/s, 5-15 Hz
# (15 Hz -> 533 samples per turn), 0.15-12 m, accuracy 1 % of range <= 3 m and 2.5 % beyond.
_VLP16_ELEV = [-15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0]
LIDAR_PRESETS: dict[str, dict] = {
    "vlp16": dict(name="vlp16", n_beams=16, elevations_deg=sorted(_VLP16_ELEV), min_elevation_deg=-15.0,
                  max_elevation_deg=15.0, columns=1800, rate_hz=10.0, min_range=0.5, max_range=100.0,
                  range_noise_sigma=0.015),
    "os1-64": dict(name="os1-64", n_beams=64, min_elevation_deg=-22.5, max_elevation_deg=22.5, columns=1024,
                   rate_hz=10.0, min_range=0.3, max_range=120.0, range_noise_sigma=0.015),
    "hdl64": dict(name="hdl64", n_beams=64, min_elevation_deg=-24.8, max_elevation_deg=2.0, columns=2048,
                  rate_hz=10.0, min_range=0.9, max_range=120.0, range_noise_sigma=0.01),
    "rplidar-a2": dict(name="rplidar-a2", n_beams=1, min_elevation_deg=0.0, max_elevation_deg=0.0, columns=533,
                       rate_hz=15.0, min_range=0.15, max_range=12.0, range_noise_sigma=0.0, range_noise_rel=0.02,
                       dropout_prob=0.02, planar=True),
}


def lidar_preset(name: str, **overrides) -> LidarConfig:
    """A LidarConfig from a preset name (vlp16, os1-64, hdl64, rplidar-a2) with field overrides."""
    key = name.lower()
    if key not in LIDAR_PRESETS:
        raise ValueError(f"unknown lidar preset {name!r}; choose one of {', '.join(LIDAR_PRESETS)}")
    return LidarConfig(**{**LIDAR_PRESETS[key], **overrides})


class ImuConfig(_Model):
    """A consumer MEMS IMU; defaults from the Bosch BMI088 datasheet (BST-BMI088-DS001).

    Noise densities: accelerometer 175 ug/sqrt(Hz) (1.72e-3 m/s^2/sqrt(Hz)), gyroscope 0.014 deg/s/sqrt(Hz)
    (2.44e-4 rad/s/sqrt(Hz)). The datasheet gives no bias random walk; the values are typical Allan
    variance figures for this class of part. Initial biases are drawn once per run with the given sigma
    (datasheet zero offsets are +-20 mg and +-1 deg/s before calibration).
    """

    rate_hz: float = Field(200.0, ge=50, le=2000)
    accel_noise_density: float = Field(1.72e-3, ge=0)
    gyro_noise_density: float = Field(2.44e-4, ge=0)
    accel_bias_rw: float = Field(4.0e-4, ge=0, description="m/s^3/sqrt(Hz)")
    gyro_bias_rw: float = Field(3.9e-5, ge=0, description="rad/s^2/sqrt(Hz)")
    accel_bias_sigma: float = Field(0.05, ge=0, description="initial bias 1-sigma, m/s^2")
    gyro_bias_sigma: float = Field(0.003, ge=0, description="initial bias 1-sigma, rad/s")
    gravity: float = Field(9.80665, gt=0)
    mount: Extrinsic = Field(default_factory=lambda: Extrinsic(xyz=(0.8, 0.2, 0.6)))
    enabled: bool = True

    def noiseless(self) -> "ImuConfig":
        return self.model_copy(update=dict(accel_noise_density=0.0, gyro_noise_density=0.0, accel_bias_rw=0.0,
                                           gyro_bias_rw=0.0, accel_bias_sigma=0.0, gyro_bias_sigma=0.0))


class WheelConfig(_Model):
    """Wheel odometry (nav_msgs/Odometry): speed with a scale error, noise, and slip under traction."""

    rate_hz: float = Field(50.0, gt=0, le=1000)
    scale_error: float = Field(0.01, ge=-0.2, le=0.2, description="speed scale error (tyre radius), +1 %")
    speed_noise_sigma: float = Field(0.02, ge=0, description="m/s")
    yaw_rate_noise_sigma: float = Field(0.005, ge=0, description="rad/s")
    yaw_rate_scale_error: float = Field(0.02, ge=-0.5, le=0.5, description="track width error")
    slip_per_accel: float = Field(0.01, ge=0, description="longitudinal slip ratio per m/s^2 of acceleration")
    slip_event_rate_hz: float = Field(0.01, ge=0, description="random wheel-spin events per second")
    slip_event_ratio: float = Field(0.15, ge=0, le=1, description="speed over-read during an event")
    slip_event_duration_s: float = Field(0.5, gt=0)
    enabled: bool = True


class GnssConfig(_Model):
    """A consumer single-frequency receiver (u-blox NEO-M8N class: 2.5 m CEP in open sky) with an
    urban-canyon model: satellites whose line of sight buildings block are either lost or received
    by reflection (NLOS) with a positive pseudorange bias; fewer than ``min_satellites`` gives an outage.
    """

    rate_hz: float = Field(5.0, ge=0.1, le=20)
    n_satellites: int = Field(18, ge=4, le=60, description="satellites above the horizon (GPS+Galileo)")
    elevation_mask_deg: float = Field(10.0, ge=0, le=45)
    pseudorange_sigma: float = Field(1.0, ge=0, description="white pseudorange noise (UERE), m")
    pseudorange_gm_sigma: float = Field(1.5, ge=0, description="Gauss-Markov pseudorange error, m (atmosphere, orbit)")
    pseudorange_gm_tau_s: float = Field(60.0, gt=0)
    nlos_receive_prob: float = Field(0.5, ge=0, le=1, description="chance a blocked satellite is tracked via reflection")
    nlos_bias_mean: float = Field(3.0, ge=0, description="mean extra path beyond the facade geometry, m (exponential)")
    min_satellites: int = Field(5, ge=4, le=60, description="receiver needs this many to output a fix")
    sky_azimuths: int = Field(36, ge=4, le=360, description="azimuth samples for the sky-view factor")
    sky_elevations: int = Field(8, ge=1, le=90)
    mount: Extrinsic = Field(default_factory=lambda: Extrinsic(xyz=(0.3, 0.0, 1.7)))
    outage_length: Optional[float] = Field(None, gt=0, description="deny GNSS over this many metres (densest canyon)")
    enabled: bool = True


class TerrainConfig(_Model):
    """Ground relief (sum of seeded smooth waves), road camber and curbs."""

    relief_amplitude: float = Field(1.5, ge=0, description="peak relief, m")
    relief_min_wavelength: float = Field(80.0, gt=1)
    relief_max_wavelength: float = Field(600.0, gt=1)
    relief_waves: int = Field(6, ge=0, le=64)
    camber: float = Field(0.025, ge=0, le=0.1, description="cross slope from the crown, 2.5 %")
    curb_height: float = Field(0.15, ge=0, le=0.5)
    resolution: float = Field(0.5, gt=0.05, le=5.0, description="ground mesh cell, m")
    corridor: float = Field(70.0, gt=5, description="ground is meshed this far either side of the route, m")


class FurnitureConfig(_Model):
    """Street furniture along the streets: poles, trees and parked cars (vertical structure)."""

    spacing: float = Field(12.0, gt=1, description="one slot per this many metres per side")
    p_pole: float = Field(0.35, ge=0, le=1)
    p_tree: float = Field(0.3, ge=0, le=1)
    p_car: float = Field(0.2, ge=0, le=1)
    pole_height: float = Field(6.0, gt=0)
    pole_radius: float = Field(0.08, gt=0)
    tree_trunk_height: float = Field(2.5, gt=0)
    tree_crown_radius: float = Field(2.0, gt=0)
    enabled: bool = True

    @model_validator(mode="after")
    def _check(self) -> "FurnitureConfig":
        if self.p_pole + self.p_tree + self.p_car > 1 + 1e-9:
            raise ValueError("p_pole + p_tree + p_car must be <= 1")
        return self


class DiscrepancyConfig(_Model):
    """How the published map (what OSM says) differs from the true world (what the LiDAR sees).

    Real OSM outlines are often 0.5-3 m off; a global shift/rotation models a mis-registered import,
    per-building shifts model tracing error; ``missing`` buildings exist but are not mapped (new),
    ``extra`` buildings are mapped but gone (demolished).
    """

    global_shift: tuple[float, float] = (1.0, -0.5)
    global_rotation_deg: float = Field(0.3, ge=-10, le=10)
    building_shift_sigma: float = Field(0.7, ge=0, description="per-building shift 1-sigma per axis, m")
    missing_fraction: float = Field(0.05, ge=0, le=0.5)
    extra_fraction: float = Field(0.05, ge=0, le=0.5)
    seed: Optional[int] = Field(None, ge=0, description="the published map's own seed (None: the run's). Give "
                                "several drives the same one to drive them through one published map")


class RouteConfig(_Model):
    """A drive along the drivable street graph with a speed profile and junction stops."""

    length: float = Field(3000.0, gt=10, description="m")
    mode: Literal["ab", "loop"] = "ab"
    max_speed: float = Field(13.9, gt=0.5, description="m/s (50 km/h), lowered by maxspeed tags")
    max_lateral_accel: float = Field(2.0, gt=0)
    max_accel: float = Field(1.5, gt=0)
    max_brake: float = Field(2.5, gt=0)
    stop_prob: float = Field(0.5, ge=0, le=1, description="chance the car stops at a junction it crosses")
    stop_duration_s: float = Field(2.0, ge=0)
    lane_offset: float = Field(1.5, ge=0, description="drive this far right of the centre line, m")
    turn_radius: float = Field(7.0, gt=2, description="radius of the balloon loop at dead ends, m")
    smoothing: float = Field(4.0, gt=0, description="path smoothing length, m")
    rate_hz: float = Field(200.0, ge=100, le=2000, description="ground-truth rate")
    wheelbase: float = Field(2.7, gt=0)
    track_width: float = Field(1.6, gt=0)
    suspension_length: float = Field(1.0, ge=0, description="low-pass (m of travel) on height/pitch/roll from the terrain")


class CameraConfig(_Model):
    """A pinhole camera: full frames with their CameraInfo, and square patches around the true cones.

    640x360 at 5 Hz (70 degrees across, as the 1280x720 / fx 900 it replaces): a raw rgb8 frame is
    0.69 MB, so 3.5 MB per second of bag; a cone inside the 2D LiDAR's 10 m detection range is at
    least 1.4 x 0.325 x 450 / 10 = 20 px tall, and at 5 Hz every sweep has a frame within 0.1 s.
    """

    width: int = Field(640, ge=16)
    height: int = Field(360, ge=16)
    fx: float = Field(450.0, gt=0)
    fy: float = Field(450.0, gt=0)
    rate_hz: float = Field(5.0, gt=0, le=60)
    patch_size: int = Field(32, ge=8, le=256)
    max_range: float = Field(20.0, gt=0)
    pixel_noise_sigma: float = Field(3.0, ge=0, description="0..255 units")
    sun_direction: tuple[float, float, float] = (0.3, 0.2, 0.93)
    mount: Extrinsic = Field(default_factory=lambda: Extrinsic(xyz=(0.5, 0.0, 1.0)))
    frames: bool = Field(True, description="publish full frames (image_topic) and their CameraInfo (info_topic)")
    image_topic: str = "/camera/image_raw"
    info_topic: str = "/camera/camera_info"
    optical_frame: str = Field("camera_optical", description="frame id of the frames: z forward, x right, y down "
                               "(ROS REP 103), child of the mount's frame 'camera' (x forward) in /tf_static")
    enabled: bool = True


class _SimBase(_Model):
    seed: int = Field(0, ge=0)
    start_time: float = Field(1_700_000_000.0, ge=0, description="clock of the first sample, s (fixed: bags reproduce)")
    imu: ImuConfig = Field(default_factory=ImuConfig)
    wheel: WheelConfig = Field(default_factory=WheelConfig)
    gnss: GnssConfig = Field(default_factory=GnssConfig)
    topics: dict[str, str] = Field(default_factory=lambda: {
        "lidar": "/points", "imu": "/imu/data", "gnss": "/gnss/fix", "odom": "/wheel/odom",
        "scan": "/scan", "camera": "/camera/cone_patches", "tf_static": "/tf_static"})


class UrbanSimConfig(_SimBase):
    """A drive through a real OSM area: world, discrepancy, route and sensors."""

    lidar: LidarConfig = Field(default_factory=lambda: lidar_preset("vlp16"))
    terrain: TerrainConfig = Field(default_factory=TerrainConfig)
    furniture: FurnitureConfig = Field(default_factory=FurnitureConfig)
    discrepancy: DiscrepancyConfig = Field(default_factory=DiscrepancyConfig)
    route: RouteConfig = Field(default_factory=RouteConfig)
    default_building_height: float = Field(9.0, gt=0, description="when OSM has no height or levels")
    level_height: float = Field(3.0, gt=0)


class TrackSimConfig(_SimBase):
    """Laps of a Formula Student cone track at racing speeds."""

    laps: int = Field(2, ge=1, le=1000)
    lidar_2d: Optional[LidarConfig] = Field(default_factory=lambda: lidar_preset(
        "rplidar-a2", mount=Extrinsic(xyz=(1.5, 0.0, 0.18))))
    lidar_3d: Optional[LidarConfig] = Field(default_factory=lambda: lidar_preset(
        "vlp16", mount=Extrinsic(xyz=(0.0, 0.0, 1.2))))
    camera: CameraConfig = Field(default_factory=CameraConfig)
    terrain: TerrainConfig = Field(default_factory=lambda: TerrainConfig(
        relief_amplitude=0.15, relief_min_wavelength=30.0, relief_max_wavelength=200.0, camber=0.0,
        curb_height=0.0, resolution=1.0, corridor=30.0))
    route: RouteConfig = Field(default_factory=lambda: RouteConfig(
        max_speed=15.0, max_lateral_accel=8.0, max_accel=6.0, max_brake=8.0, stop_prob=0.0, lane_offset=0.0,
        smoothing=1.5, wheelbase=1.53, track_width=1.2, suspension_length=0.3))
    datum: tuple[float, float, float] = Field(
        (49.3268, 8.5656, 100.0), description="lat, lon, h of the layout origin (default: Hockenheimring, FSG)")
    gnss: GnssConfig = Field(default_factory=lambda: GnssConfig(rate_hz=10.0))

    @field_validator("datum")
    @classmethod
    def _datum(cls, v):
        if not (-90 <= v[0] <= 90 and -180 <= v[1] <= 180):
            raise ValueError(f"datum {v} outside lat/lon range")
        return v
