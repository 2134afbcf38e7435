"""Loop closure over the keyframe scans: map-closures candidates, small-gicp verification, a gated robust back end.

Reads only what a frontend already keeps for its maps (``keyframe_points`` and ``world_T_sensor``, the
LiDAR frontend's), so nothing here names a frontend; the pipeline calls :func:`close_loops` after its
first optimisation.
"""

from __future__ import annotations

from typing import Iterable, Optional

import gtsam
import numpy as np

from ..graph.pose_graph import X
from .closer import Closure, LoopClosureResult, close_loops, gate_and_add, merge_summaries, resolve_settings
from .local_maps import KeyframeScans

__all__ = ["Closure", "KeyframeScans", "LoopClosureResult", "close_loops", "gate_and_add", "keyframe_scans",
           "merge_summaries", "resolve_settings"]


def keyframe_scans(frontends: Iterable, values: gtsam.Values) -> Optional[KeyframeScans]:
    """The keyframe scans of the first frontend that keeps them (points in its sensor frame and the sensor poses),
    re-expressed in each keyframe's body frame; None when no frontend keeps scans or fewer than two."""
    for fe in frontends:
        pts = getattr(fe, "keyframe_points", None)
        world_T_sensor = getattr(fe, "world_T_sensor", None)
        if not pts or world_T_sensor is None or len(pts) < 2:
            continue
        ws = world_T_sensor(values)
        body_T_sensor = {k: np.linalg.inv(values.atPose3(X(k)).matrix()) @ ws[k] for k in pts}
        return KeyframeScans.from_sensor_frame(pts, body_T_sensor)
    return None
