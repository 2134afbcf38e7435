"""When the graph gets a new pose variable."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import Section

__all__ = ["KeyframeConfig"]


class KeyframeConfig(Section):
    """When a new pose variable is made: on messages of ``trigger`` kind, at most every ``min_interval_s``."""

    trigger: Literal["auto", "lidar", "odom", "gnss", "imu", "raw_gnss"] = "auto"
    also_on: list[Literal["gnss", "odom", "lidar"]] = Field(
        default_factory=list, description="also make a keyframe at each message of these kinds (e.g. gnss: fixes land exactly on a pose)")
    min_interval_s: float = Field(0.0, ge=0.0)
    min_distance_m: float = Field(0.0, ge=0.0, description="with lidar: new keyframe after this much motion")
    min_angle_rad: float = Field(0.0, ge=0.0)
    max_interval_s: float = Field(1.0, gt=0.0, description="a keyframe at least this often while moving or not")
