"""Position fixes: noise, robust kernel, gate, and how the first fixes turn the start onto the world."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import RobustName, Section, Vec3

__all__ = ["GnssConfig"]


class GnssConfig(Section):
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
