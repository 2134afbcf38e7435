"""The odometry track of a log as a Trajectory: the baseline every fusion result is judged against."""

from __future__ import annotations

import numpy as np

from ..types import Trajectory, WheelOdometry
from .source import LogSource

__all__ = ["odometry_trajectory"]


def odometry_trajectory(source: LogSource, frame: str = "odom") -> Trajectory:
    """Poses of every WheelOdometry message that carries one, in file order.

    Stamps that do not increase are skipped and counted on the source (``odom_track_not_increasing``):
    a trajectory must be strictly time-ordered to be interpolated or evaluated.
    """
    ts, poses = [], []
    for msg in source:
        if isinstance(msg, WheelOdometry) and msg.pose is not None:
            if ts and msg.t <= ts[-1]:
                source.rejections.add("odom_track_not_increasing", msg.origin)
                continue
            ts.append(msg.t)
            poses.append(msg.pose)
    if len(ts) < 2:
        raise ValueError(f"{source.path}: fewer than two odometry poses in the log")
    return Trajectory(np.asarray(ts), np.asarray(poses), frame=frame)
