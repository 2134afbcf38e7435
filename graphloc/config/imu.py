"""The IMU: mount, how a reported orientation is used, preintegration noise."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import Field

from .base import Section
from .extrinsic import Extrinsic

__all__ = ["ImuConfig"]


class ImuConfig(Section):
    enabled: bool = True
    extrinsic: Extrinsic = Extrinsic()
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
