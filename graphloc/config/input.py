"""Where messages come from: the reader, its topics, how late a message may be and still be reordered."""

from __future__ import annotations

from typing import Any, Optional

from pydantic import Field

from .base import Section

__all__ = ["TopicsConfig", "InputConfig"]


class TopicsConfig(Section):
    """Bag topics per sensor kind; None means detect by message type."""

    lidar: Optional[str] = None
    gnss: Optional[str] = None
    imu: Optional[str] = None
    odom: Optional[str] = None

    def as_dict(self) -> dict[str, str]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class InputConfig(Section):
    format: Optional[str] = Field(None, description="reader name (rosbag, kitti_raw, carmen, nmea); None = detect")
    topics: TopicsConfig = TopicsConfig()
    options: dict[str, Any] = Field(default_factory=dict, description="reader options, e.g. carmen scan_odometry")
    base_frame: str = Field("base_link", description="the vehicle's frame in the log's /tf_static: sensor mounts "
                            "the config does not give are read from the log as base_frame_T_sensor")
    reorder_window_s: float = Field(0.05, ge=0.0, le=10.0, description="messages later than this are rejected, not reordered")
