"""A keyframe's own sweep, and the sensor motion over it: shared by the frontends that re-read scans.

Building lines and scan-to-map matching both take the raw sweep of a LiDAR keyframe (KISS-ICP
keys a deskewed sweep at its last point, so the keyframe time is the sweep's end, not its
stamp) and move its points to the keyframe time with the motion the graph predicts.
"""

from __future__ import annotations

from typing import Optional

import gtsam
import numpy as np

from ..graph.pose_graph import PoseGraph, X
from ..types import LidarScan

__all__ = ["scan_at", "sensor_twist"]


def scan_at(scan: Optional[LidarScan], t: float, tol: float = 1e-4) -> Optional[LidarScan]:
    """``scan`` if keyframe time ``t`` is its stamp or lies within its sweep; None when another sensor made the keyframe."""
    if scan is None:
        return None
    if abs(scan.t - t) <= tol:
        return scan
    pt = scan.point_times
    if pt is not None and len(pt) and float(np.min(pt)) - tol <= t <= float(np.max(pt)) + tol:
        return scan
    return None


def sensor_twist(pg: PoseGraph, i: int, body_T_sensor: gtsam.Pose3, max_dt: float) -> Optional[np.ndarray]:
    """Constant sensor twist [omega, v] (sensor frame) over the step into keyframe i, from the predicted poses."""
    if i == 0 or not pg.values.exists(X(i - 1)):
        return None
    dt = pg.times[i] - pg.times[i - 1]
    if dt <= 0 or dt > max_dt:
        return None
    xi_b = gtsam.Pose3.Logmap(pg.values.atPose3(X(i - 1)).between(pg.values.atPose3(X(i)))) / dt
    return body_T_sensor.inverse().AdjointMap() @ xi_b
