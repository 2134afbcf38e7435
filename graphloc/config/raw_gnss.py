"""Raw GNSS (tightly coupled): per-satellite screening, noise, clock model, line of sight."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import Section, Vec3

__all__ = ["RawGnssConfig"]


class RawGnssConfig(Section):
    enabled: bool = True
    lever_arm: Vec3 = Field((0.0, 0.0, 0.0), description="antenna position in the body frame [m]")
    # screening, per satellite (each rejection counted with its reason)
    elevation_mask_deg: float = Field(10.0, ge=0.0, lt=90.0, description="satellites lower than this are rejected")
    cn0_min_dbhz: float = Field(20.0, ge=0.0, description="signals weaker than this are rejected (tracking noise)")
    consensus_m: float = Field(1000.0, gt=0.0, description="a pseudorange this far from the epoch's single-epoch "
                               "solution (iterated, worst first) is rejected as off by kilometres")
    min_satellites: int = Field(4, ge=1, description="an epoch with fewer usable satellites than its unknowns is "
                                "rejected; at least this many for the single-epoch solution")
    clock_jump_m: float = Field(3000.0, gt=0.0, description="a receiver clock step beyond what the drift predicts "
                                "(m, 10 us): the clock random walk restarts there, counted 'clock_jump'")
    # noise
    sigma_floor_m: float = Field(3.0, gt=0.0, description="least pseudorange sigma: phones report tracking noise "
                                 "only, multipath and model errors are metres")
    sigma_scale: float = Field(1.0, gt=0.0, description="scale on reported pseudorange sigmas")
    sigma_default_m: float = Field(5.0, gt=0.0, description="pseudorange sigma where the source reports none")
    elevation_weighting: bool = Field(True, description="sigma / sin(elevation): low satellites carry more multipath")
    doppler: bool = Field(True, description="add range-rate factors (velocity and clock drift) where the source has them")
    range_rate_sigma_floor_mps: float = Field(0.5, gt=0.0)
    robust: Literal["none", "huber", "cauchy"] = Field("huber", description="per-satellite kernel (inside the factor)")
    robust_k: float = Field(1.5, gt=0.0, description="kernel width in sigmas, per satellite")
    # receiver clock and motion model
    clock_bias_rw_mps: float = Field(10.0, gt=0.0, description="random walk of the clock bias around drift*dt [m/sqrt(s)]")
    clock_drift_rw_mps2: float = Field(1.0, gt=0.0, description="random walk of the clock drift [m/s/sqrt(s)]")
    velocity_accel_sigma_mps2: float = Field(3.0, gt=0.0, description="constant-velocity model between epochs when "
                                             "no IMU gives velocity states (only with Doppler)")
    iono_zenith_l1_m: float = Field(4.0, ge=0.0, description="vertical L1 ionospheric delay of the single-layer "
                                    "model, used where the source gives no iono correction")
    max_keyframe_dt_s: float = Field(0.06, gt=0.0, description="epochs this close to a keyframe attach to it directly")
    max_motion_dt_s: float = Field(1.0, gt=0.0, description="farther epochs attach through the predicted motion, up to this")
    # line of sight
    los_mode: Literal["map", "signal", "off"] = Field(
        "map", description="map: rays through the prior's extruded buildings (no prior: no test, counted); signal: "
        "the C/N0-and-elevation test, opt-in because its thresholds belong to one receiver and antenna (a phone's "
        "linear antenna reads ~10 dB-Hz below a patch: at 35 dB-Hz it calls two thirds of GSDC's satellites NLOS); "
        "off: every screened satellite is used")
    nlos_action: Literal["exclude", "downweight"] = Field("exclude", description="what a blocked satellite gets")
    nlos_sigma_scale: float = Field(5.0, ge=1.0, description="sigma multiplier for blocked (downweight) satellites")
    uncertain_sigma_scale: float = Field(2.0, ge=1.0, description="sigma multiplier where the ray passes within the "
                                         "map margin of a roof or corner")
    map_margin_m: float = Field(1.5, ge=0.0, description="the map's error: roof heights and outlines within this of "
                                "the ray make the decision 'uncertain' rather than LOS or blocked")
    los_max_range_m: float = Field(300.0, gt=0.0, description="buildings farther than this are not tested")
    nlos_cn0_dbhz: float = Field(35.0, ge=0.0, description="no map: below this C/N0 a satellite is taken as NLOS")
    nlos_elevation_deg: float = Field(20.0, ge=0.0, description="no map: below this elevation and below "
                                      "nlos_cn0_low_el_dbhz a satellite is taken as NLOS")
    nlos_cn0_low_el_dbhz: float = Field(40.0, ge=0.0)
    antenna_height_m: float = Field(1.5, description="antenna height above ground for the map test when the pose "
                                    "height is not trusted (the prior's ground is z = 0)")
