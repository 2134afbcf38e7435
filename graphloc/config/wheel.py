"""Wheel odometry: its noise per metre and radian, and the optional calibration states."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import RobustName, Section, Vec3

__all__ = ["WheelOdometryConfig"]


class WheelOdometryConfig(Section):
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
