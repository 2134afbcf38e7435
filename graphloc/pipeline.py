"""Offline run: time-ordered messages -> frontends -> pose graph -> batch smoother -> trajectory.

It reads nothing and writes nothing itself (the CLI's optimise command and io/ writers do), so
the same object serves tests, benchmarks and notebooks.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Optional, Sequence

import gtsam
import numpy as np

from .config import GraphlocConfig
from .frontend.base import Frontend, FrontendContext
from .frontend.registry import build_frontends
from .geo import Datum
from .graph import noise
from .graph.pose_graph import B, PoseGraph, V, X
from .graph.smoother import BatchSmoother
from .io.errors import Rejections
from .io.source import TimeOrderGuard
from .types import Stamped, Trajectory

__all__ = ["OfflinePipeline", "PipelineResult"]


@dataclass
class PipelineResult:
    trajectory: Trajectory
    graph: PoseGraph
    values: gtsam.Values
    frontends: dict[str, Frontend]
    stream_rejections: Rejections
    timings: dict[str, float] = field(default_factory=dict)
    smoother: dict[str, Any] = field(default_factory=dict)

    def rejected(self) -> dict[str, dict[str, int]]:
        out = {"stream": dict(self.stream_rejections.counts)}
        for kind, fe in self.frontends.items():
            out[kind] = dict(fe.rejections.counts)
        return out

    def summary(self) -> dict[str, Any]:
        p = self.trajectory.positions[-1]
        return {
            "n_keyframes": len(self.graph),
            "factors": self.graph.count_by_tag(),
            "final_position_enu": [float(v) for v in p],
            "rejected": self.rejected(),
            "accepted": {k: fe.accepted for k, fe in self.frontends.items()},
            "smoother": self.smoother,
            "timings_s": self.timings,
            "datum": self.trajectory.datum.to_dict() if self.trajectory.datum is not None else None,
        }


class OfflinePipeline:
    """Batch fusion of a whole log."""

    def __init__(self, cfg: Optional[GraphlocConfig] = None, sensors: Optional[Sequence[str]] = None,
                 datum: Optional[Datum] = None) -> None:
        self.cfg = (cfg or GraphlocConfig()).model_copy(deep=True)
        sensors = tuple(sensors or ("lidar", "odom", "imu", "gnss"))
        imu = self.cfg.sensors.imu
        if imu.orientation == "auto":
            imu.orientation = "attitude_relative_yaw" if "gnss" in sensors and self.cfg.sensors.gnss.enabled else "full"
        self.sensors = sensors
        self.ctx = FrontendContext(datum=datum)
        self.frontends = build_frontends(self.cfg, self.ctx, sensors)
        if not self.frontends:
            raise ValueError("no sensor enabled: nothing to fuse")
        if "lidar" in self.frontends and "odom" in self.frontends:
            self.frontends["lidar"].motion_hint = self.frontends["odom"].predict  # type: ignore[attr-defined]
        self.trigger = self._trigger_kind()
        self.pg = PoseGraph()

    # -- keyframing --------------------------------------------------------------------------

    def _trigger_kind(self) -> str:
        want = self.cfg.keyframes.trigger
        if want != "auto":
            if want not in self.frontends:
                raise ValueError(f"keyframes.trigger={want!r} but that sensor is not enabled")
            return want
        for kind in ("lidar", "odom", "imu", "gnss"):
            if kind in self.frontends:
                return kind
        raise ValueError("no sensor can trigger keyframes")

    def _motion(self, t0: float, t1: float) -> Optional[gtsam.Pose3]:
        for kind in ("lidar", "odom"):
            fe = self.frontends.get(kind)
            if fe is not None:
                d = fe.predict(t0, t1)
                if d is not None:
                    return d
        return None

    def _orientation(self, t: float) -> Optional[np.ndarray]:
        imu = self.frontends.get("imu")
        return imu.initial_rotation(t) if imu is not None else None  # type: ignore[attr-defined]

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
        return any(getattr(fe, "needs_nav_states", False) for fe in self.frontends.values())

    def _add_keyframe(self, t: float) -> None:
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
        for fe in self.frontends.values():
            fe.on_keyframe(pg, i)

    # -- run ---------------------------------------------------------------------------------

    def run(self, messages: Iterable[Stamped], progress: Optional[Callable[[int], None]] = None) -> PipelineResult:
        t_start = time.perf_counter()
        stream_rej = Rejections()
        guard = TimeOrderGuard(stream_rej, window_s=self.cfg.input.reorder_window_s)

        def handle(msg: Stamped) -> None:
            fe = self.frontends.get(msg.kind)
            if fe is None:
                return
            fe.push(msg)
            if msg.kind == self.trigger and self._want_keyframe(msg.t):
                self._add_keyframe(msg.t)
            elif msg.kind in self.cfg.keyframes.also_on and (not self.pg.times or msg.t > self.pg.times[-1]):
                self._add_keyframe(msg.t)

        n = 0
        for raw in messages:
            for msg in guard.feed(raw):
                handle(msg)
            n += 1
            if progress is not None and n % 500 == 0:
                progress(n)
        for msg in guard.flush():
            handle(msg)
        if len(self.pg) < 2:
            raise ValueError(f"only {len(self.pg)} keyframes from {n} messages: is the {self.trigger!r} sensor in the log?")
        for fe in self.frontends.values():
            fe.finalize(self.pg)
        t_front = time.perf_counter()

        self._seed_and_anchor()
        smoother = BatchSmoother(self.cfg.smoother.max_iterations, self.cfg.smoother.relative_error_tol)
        res = smoother.optimise(self.pg)
        rounds = []
        cov = None
        for _ in range(self.cfg.smoother.gating_rounds):
            cov = smoother.pose_covariances(self.pg, res.values) if self.cfg.smoother.marginals else None
            changed = False
            for fe in self.frontends.values():
                changed |= fe.after_optimise(self.pg, res.values, cov)
            rounds.append(bool(changed))
            if not changed:
                break
            res = smoother.optimise(self.pg, res.values)
            cov = None
        if cov is None and self.cfg.smoother.marginals:
            cov = smoother.pose_covariances(self.pg, res.values)
        t_end = time.perf_counter()
        traj = res.trajectory(self.pg, cov, datum=self.ctx.datum)
        return PipelineResult(
            traj, self.pg, res.values, self.frontends, stream_rej,
            timings={"frontends_s": t_front - t_start, "optimise_s": t_end - t_front, "total_s": t_end - t_start,
                     "messages": n},
            smoother={"initial_error": res.initial_error, "final_error": res.final_error,
                      "iterations": res.iterations, "gating_rounds_changed": rounds},
        )

    def _seed_and_anchor(self) -> None:
        """Put the dead-reckoned guess into the world frame, and fix the gauge with a prior on X(0)."""
        pg, sc = self.pg, self.cfg.smoother
        gnss = self.frontends.get("gnss")
        has_relative = any(k in self.frontends for k in ("lidar", "odom"))
        absolute_yaw = any(fe.absolute_yaw() for fe in self.frontends.values())
        anchored = gnss is not None and len(gnss.attached()) >= 2  # type: ignore[attr-defined]
        if anchored and has_relative:
            T = gnss.initial_alignment(pg, rotate=not absolute_yaw)  # type: ignore[attr-defined]
            if T is not None:
                for i in range(len(pg)):
                    pg.values.update(X(i), T.compose(pg.pose(i)))
                    if pg.has_nav_states:
                        pg.values.update(V(i), T.rotation().rotate(pg.values.atVector(V(i))))
        elif anchored:
            self._seed_from_fixes(gnss)
        if anchored:
            # the world is tied by the fixes: only a weak prior to keep the system determined
            sig = [0.5, 0.5, np.pi if not absolute_yaw else 0.5, 100.0, 100.0, 100.0]
        else:
            sig = [sc.prior_sigma_rot] * 3 + [sc.prior_sigma_trans] * 3
            if "imu" in self.frontends and self._orientation(pg.times[0]) is not None:
                sig[:3] = [0.5, 0.5, 0.5 if absolute_yaw else sc.prior_sigma_rot]  # the AHRS sets the attitude
        pg.add(gtsam.PriorFactorPose3(X(0), pg.pose(0), noise.from_sigmas(sig)), "prior")
        if pg.has_nav_states:
            pg.add(gtsam.PriorFactorVector(V(0), pg.values.atVector(V(0)),
                                           noise.from_sigmas([self.cfg.sensors.imu.velocity_prior_sigma] * 3)), "prior")

    def _seed_from_fixes(self, gnss) -> None:
        """With no odometry, seed positions, headings and velocities from the fixes themselves."""
        pg = self.pg
        fx = gnss.attached()
        tf = np.array([f.t for f in fx])
        pf = np.stack([f.enu for f in fx])
        t = np.asarray(pg.times)
        # a smooth curve through the fixes: its velocity agrees with the IMU far better than
        # piecewise-linear interpolation, whose velocity jumps at every fix
        from scipy.interpolate import make_smoothing_spline

        if len(tf) >= 5:
            splines = [make_smoothing_spline(tf, pf[:, k]) for k in range(3)]
            tc = np.clip(t, tf[0], tf[-1])
            pos = np.column_stack([sp(tc) for sp in splines])
            vel = np.column_stack([sp.derivative()(tc) for sp in splines])
        else:
            pos = np.column_stack([np.interp(t, tf, pf[:, k]) for k in range(3)])
            vel = np.gradient(pos, t, axis=0) if len(t) > 1 else np.zeros_like(pos)
        for i in range(len(pg)):
            R_ahrs = self._orientation(t[i])
            if R_ahrs is not None and any(fe.absolute_yaw() for fe in self.frontends.values()):
                R = gtsam.Rot3(R_ahrs)
            else:
                v = vel[i]
                R = gtsam.Rot3.Yaw(float(np.arctan2(v[1], v[0]))) if np.linalg.norm(v[:2]) > 0.5 else (
                    pg.pose(i - 1).rotation() if i else gtsam.Rot3())
            pg.values.update(X(i), gtsam.Pose3(R, gtsam.Point3(*pos[i])))
            if pg.has_nav_states:
                pg.values.update(V(i), vel[i])
