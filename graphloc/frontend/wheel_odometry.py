"""Wheel odometry: relative motion between keyframes from body velocities or odometry poses.

Why both modes: robot_localization-style setups trust only the velocities (the controller's
integrated pose has its own drift and frame), while CARMEN logs carry only poses.
Noise grows with distance travelled and angle turned, as wheel slip does; roll and pitch are
left loose because wheels know nothing of tilt (the IMU's attitude factors fix them).
"""

from __future__ import annotations

import bisect
from typing import Optional

import gtsam
import numpy as np

from ..config import WheelOdometryConfig
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..types import Stamped, WheelOdometry
from .base import Frontend, FrontendContext

__all__ = ["WheelOdometryFrontend", "integrate_twist"]


def integrate_twist(times: list[float], twists: list[np.ndarray], t0: float, t1: float) -> gtsam.Pose3:
    """body(t0)_T_body(t1) from body twists [v, w] held constant from each stamp to the next."""
    T = gtsam.Pose3()
    if t1 <= t0 or not times:
        return T
    k = max(0, bisect.bisect_right(times, t0) - 1)
    t = t0
    while t < t1:
        t_next = times[k + 1] if k + 1 < len(times) else t1
        seg_end = min(t1, t_next)
        dt = seg_end - t
        if dt > 0:
            v, w = twists[k][:3], twists[k][3:]
            T = T.compose(gtsam.Pose3.Expmap(np.concatenate([w * dt, v * dt])))
        t = seg_end
        if k + 1 < len(times) and t >= t_next:
            k += 1
        elif t_next >= t1:
            break
    return T


class WheelOdometryFrontend(Frontend):
    kind = "odom"
    tag = "odom"
    is_motion_source = True

    def __init__(self, cfg: WheelOdometryConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.times: list[float] = []
        self.twists: list[np.ndarray] = []
        self.poses: list[gtsam.Pose3] = []

    def push(self, msg: Stamped) -> None:
        if not isinstance(msg, WheelOdometry):
            return
        if self.cfg.use == "twist":
            if msg.twist is None:
                self.rejections.add("no_twist", msg.origin)
                return
            tw = np.asarray(msg.twist, dtype=np.float64)
            if tw.shape != (6,) or not np.all(np.isfinite(tw)):
                self.rejections.add("twist_not_finite", msg.origin)
                return
        else:
            if msg.pose is None:
                self.rejections.add("no_pose", msg.origin)
                return
            P = np.asarray(msg.pose, dtype=np.float64)
            if not np.all(np.isfinite(P)):
                self.rejections.add("pose_not_finite", msg.origin)
                return
        if self.times and msg.t <= self.times[-1]:
            self.rejections.add("time_not_increasing", msg.origin)
            return
        self.times.append(msg.t)
        if self.cfg.use == "twist":
            self.twists.append(tw)
        else:
            self.poses.append(gtsam.Pose3(P))
        self.accepted += 1

    def _pose_at(self, t: float) -> Optional[gtsam.Pose3]:
        """Odometry pose at t, interpolated on SE(3) between neighbouring messages."""
        if not self.times or t < self.times[0] - self.cfg.max_gap_s or t > self.times[-1] + self.cfg.max_gap_s:
            return None
        k = bisect.bisect_right(self.times, t)
        if k == 0:
            return self.poses[0]
        if k >= len(self.times):
            return self.poses[-1]
        ta, tb = self.times[k - 1], self.times[k]
        if tb - ta > self.cfg.max_gap_s:
            return None
        a = (t - ta) / (tb - ta)
        return self.poses[k - 1].slerp(a, self.poses[k])

    def predict(self, t0: float, t1: float) -> Optional[gtsam.Pose3]:
        if not self.times or t0 < self.times[0] - self.cfg.max_gap_s:
            return None
        if self.cfg.use == "twist":
            k = bisect.bisect_right(self.times, t1) - 1
            if k < 0 or t1 - self.times[max(k, 0)] > self.cfg.max_gap_s:
                return None
            return integrate_twist(self.times, self.twists, t0, t1)
        a, b = self._pose_at(t0), self._pose_at(t1)
        if a is None or b is None:
            return None
        return a.between(b)

    def _noise(self, delta: gtsam.Pose3) -> gtsam.noiseModel.Base:
        c = self.cfg
        dist = float(np.linalg.norm(delta.translation()))
        dyaw = abs(float(delta.rotation().yaw()))
        # the motion model of gmapping/AMCL: each noise grows with both distance and angle
        s_fwd = max(c.sigma_translation_min, c.sigma_translation_per_m * dist + c.sigma_translation_per_rad * dyaw)
        s_lat = max(c.sigma_translation_min, c.sigma_lateral_per_m * dist + c.sigma_translation_per_rad * dyaw)
        s_yaw = max(c.sigma_rotation_min, c.sigma_rotation_per_rad * dyaw + c.sigma_rotation_per_m * dist)
        if not c.use_rotation:
            base = noise.from_sigmas([1e3, 1e3, 1e3, s_fwd, s_lat, s_lat])
        else:
            base = noise.from_sigmas([c.sigma_roll_pitch, c.sigma_roll_pitch, s_yaw, s_fwd, s_lat, s_lat])
        return noise.robust(base, c.robust, c.robust_k)

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        if i == 0:
            return
        t0, t1 = pg.times[i - 1], pg.times[i]
        delta = self.predict(t0, t1)
        if delta is None:
            self.rejections.add("no_odometry_over_interval", f"keyframes {i - 1}->{i} ({t0:.3f}..{t1:.3f})")
            return
        pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), delta, self._noise(delta)), self.tag, t=t1)
