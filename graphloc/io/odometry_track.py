"""The odometry track of a log as a Trajectory: the baseline every fusion result is judged against."""

from __future__ import annotations

import numpy as np

from ..types import ScanOdometry, Trajectory, WheelOdometry
from .source import LogSource

__all__ = ["odometry_trajectory"]


def odometry_trajectory(source: LogSource, frame: str = "odom") -> Trajectory:
    """The odometry poses of a log, in file order.

    Where scans carry the odometry pose at their own stamp (CARMEN FLASER), those are used:
    benchmark relations are keyed on scan times. Otherwise every WheelOdometry pose is.
    Stamps that do not increase are skipped and counted on the source (``odom_track_not_increasing``):
    a trajectory must be strictly time-ordered to be interpolated or evaluated.
    """
    tracks: dict[str, tuple[list[float], list[np.ndarray]]] = {"scan": ([], []), "odom": ([], [])}
    for msg in source:
        if isinstance(msg, WheelOdometry) and msg.pose is not None:
            which, pose = "odom", msg.pose
        elif isinstance(msg, ScanOdometry):
            which, pose = "scan", msg.pose
        else:
            continue
        ts, poses = tracks[which]
        if ts and msg.t <= ts[-1]:
            source.rejections.add("odom_track_not_increasing", msg.origin)
            continue
        ts.append(msg.t)
        poses.append(pose)
    ts, poses = tracks["scan"] if len(tracks["scan"][0]) >= 2 else tracks["odom"]
    if len(ts) < 2:
        raise ValueError(f"{source.path}: fewer than two odometry poses in the log")
    return Trajectory(np.asarray(ts), np.asarray(poses), frame=frame)
