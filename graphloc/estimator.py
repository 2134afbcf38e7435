"""The streaming core shared by the offline pipeline and the daemon: frontends, keyframes, one pose graph.

Messages go in one at a time (time-ordered); when the keyframe policy fires, a pose variable is
made with a predicted initial value and every frontend adds its factors for the interval that
closed. Which smoother then runs (batch LM, iSAM2, fixed-lag) is the driver's business.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import gtsam
import numpy as np

from .config import GraphlocConfig
from .frontend.base import Frontend, FrontendContext, Hints, WorldAnchor
from .frontend.capabilities import wire
from .frontend.registry import build_frontends, resolve_config
from .geo import Datum
from .graph.pose_graph import PoseGraph
from .types import Stamped

__all__ = ["GraphBuilder"]


class GraphBuilder:
    """Frontends (by sensor name) feeding one PoseGraph, with the keyframe policy of the config.

    The frontends are wired by capability (frontend/capabilities.py); this class never names one.
    ``hints`` is its own view of every offer: motion to seed and space keyframes, rotation and
    orientation for the shared initialisation.
    """

    def __init__(self, cfg: Optional[GraphlocConfig] = None, sensors: Optional[Sequence[str]] = None,
                 datum: Optional[Datum] = None) -> None:
        cfg = cfg or GraphlocConfig()
        sensors = tuple(sensors or cfg.sensors.default)
        self.cfg = resolve_config(cfg, sensors)
        self.sensors = sensors
        self.ctx = FrontendContext(datum=datum)
        self.frontends: dict[str, Frontend] = build_frontends(self.cfg, self.ctx, sensors)
        if not self.frontends:
            raise ValueError("no sensor enabled: nothing to fuse")
        self._by_kind: dict[str, list[Frontend]] = {}
        for fe in self.frontends.values():
            for kind in fe.consumed_kinds():
                self._by_kind.setdefault(kind, []).append(fe)
        self.hints: Hints = wire(list(self.frontends.values()))
        self.trigger = self._trigger_kind()
        self.pg = PoseGraph()
        # called with a new keyframe's index once its pose is seeded, before any frontend's on_keyframe
        self.on_seeded: Optional[Callable[[int], None]] = None

    def world_anchor(self) -> Optional[WorldAnchor]:
        """The first frontend's absolute positions (GNSS), or None when nothing ties the run to the world."""
        return next((a for a in (fe.world_anchor() for fe in self.frontends.values()) if a is not None), None)

    def absolute_yaw(self) -> bool:
        return any(fe.absolute_yaw() for fe in self.frontends.values())

    def push(self, msg: Stamped) -> Optional[int]:
        """Hand one message to its frontends; the index of the keyframe it made, if it made one."""
        fes = self._by_kind.get(msg.kind)
        if not fes:
            return None
        for fe in fes:
            fe.push(msg)
        if msg.kind == self.trigger:
            t_kf = next((t for t in (fe.keyframe_time(msg) for fe in fes) if t is not None), msg.t)
            if self._want_keyframe(t_kf):
                return self._add_keyframe(t_kf)
            return None
        if msg.kind in self.cfg.keyframes.also_on and (not self.pg.times or msg.t > self.pg.times[-1]):
            return self._add_keyframe(msg.t)
        return None

    def finish(self) -> None:
        for fe in self.frontends.values():
            fe.finalize(self.pg)

    # -- keyframing --------------------------------------------------------------------------

    def _trigger_kind(self) -> str:
        want = self.cfg.keyframes.trigger
        if want != "auto":
            if want not in self._by_kind:
                raise ValueError(f"keyframes.trigger={want!r} but that sensor is not enabled")
            return want
        for kind in ("lidar", "odom", "imu", "gnss", "raw_gnss"):
            if kind in self._by_kind:
                return kind
        raise ValueError("no sensor can trigger keyframes")

    def _motion(self, t0: float, t1: float) -> Optional[gtsam.Pose3]:
        return self.hints.motion(t0, t1) if self.hints.motion is not None else None

    def _orientation(self, t: float) -> Optional[np.ndarray]:
        return self.hints.orientation(t) if self.hints.orientation is not None else None

    def _want_keyframe(self, t: float) -> bool:
        kc = self.cfg.keyframes
        if not self.pg.times:
            return True
        dt = t - self.pg.times[-1]
        if dt <= 0 or dt < kc.min_interval_s:
            return False
        if dt >= kc.max_interval_s or (kc.min_distance_m <= 0 and kc.min_angle_rad <= 0):
            return True
        d = self._motion(self.pg.times[-1], t)
        if d is None:
            return True
        return (np.linalg.norm(d.translation()) >= kc.min_distance_m > 0) or (
            np.linalg.norm(gtsam.Rot3.Logmap(d.rotation())) >= kc.min_angle_rad > 0)

    def _nav_states(self) -> bool:
        return any(fe.needs_nav_states for fe in self.frontends.values())

    def _add_keyframe(self, t: float) -> int:
        pg = self.pg
        R_ahrs = self._orientation(t)
        if not pg.times:
            R = gtsam.Rot3(R_ahrs) if R_ahrs is not None else gtsam.Rot3()
            pose = gtsam.Pose3(R, gtsam.Point3(0, 0, 0))
            vel = np.zeros(3)
        else:
            prev = pg.pose(len(pg) - 1)
            d = self._motion(pg.times[-1], t)
            step = d.translation() if d is not None else np.zeros(3)
            if R_ahrs is not None:
                R_prev_ahrs = self._orientation(pg.times[-1])
                dR = gtsam.Rot3(R_prev_ahrs.T @ R_ahrs) if R_prev_ahrs is not None else (d.rotation() if d else gtsam.Rot3())
            else:
                dR = d.rotation() if d is not None else gtsam.Rot3()
            pose = gtsam.Pose3(prev.rotation().compose(dR), prev.transformFrom(step))
            vel = (pose.translation() - prev.translation()) / (t - pg.times[-1])
        nav = self._nav_states()
        i = pg.add_keyframe(t, pose, vel if nav else None, gtsam.imuBias.ConstantBias() if nav else None)
        if self.on_seeded is not None:  # the daemon answers with the seeded pose before the frontends' work
            self.on_seeded(i)
        for fe in self.frontends.values():
            fe.on_keyframe(pg, i)
        return i

