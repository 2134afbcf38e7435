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
from .estimator import GraphBuilder
from .frontend.base import Frontend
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

    def dense_trajectory(self) -> Trajectory:
        """A pose per LiDAR scan (keyframes plus the scans between them), or the keyframes when no LiDAR."""
        lidar = self.frontends.get("lidar")
        if lidar is None:
            return self.trajectory
        t, P = lidar.dense_poses(self.graph, self.values)  # type: ignore[attr-defined]
        if len(t) < 2:
            return self.trajectory
        return Trajectory(t, P, datum=self.trajectory.datum)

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
    """Batch fusion of a whole log: a GraphBuilder fed every message, then Levenberg-Marquardt."""

    def __init__(self, cfg: Optional[GraphlocConfig] = None, sensors: Optional[Sequence[str]] = None,
                 datum: Optional[Datum] = None) -> None:
        self.builder = GraphBuilder(cfg, sensors, datum)
        self.cfg = self.builder.cfg
        self.ctx = self.builder.ctx
        self.frontends = self.builder.frontends
        self.pg = self.builder.pg

    def _orientation(self, t: float) -> Optional[np.ndarray]:
        return self.builder._orientation(t)

    # -- run ---------------------------------------------------------------------------------

    def run(self, messages: Iterable[Stamped], progress: Optional[Callable[[int], None]] = None) -> PipelineResult:
        t_start = time.perf_counter()
        stream_rej = Rejections()
        guard = TimeOrderGuard(stream_rej, window_s=self.cfg.input.reorder_window_s)

        handle = self.builder.push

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
            raise ValueError(f"only {len(self.pg)} keyframes from {n} messages: is the {self.builder.trigger!r} sensor in the log?")
        self.builder.finish()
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
            if self.cfg.sensors.gnss.vertical == "off":
                sig[5] = 0.5  # no fix altitude: the start height (the datum's) is the only vertical anchor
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
        gyro_seed = self._gyro_heading_seed(t, vel)
        for i in range(len(pg)):
            R_ahrs = self._orientation(t[i])
            if R_ahrs is not None and any(fe.absolute_yaw() for fe in self.frontends.values()):
                R = gtsam.Rot3(R_ahrs)
            elif gyro_seed is not None:
                R = gyro_seed[i]
            else:
                v = vel[i]
                R = gtsam.Rot3.Yaw(float(np.arctan2(v[1], v[0]))) if np.linalg.norm(v[:2]) > 0.5 else (
                    pg.pose(i - 1).rotation() if i else gtsam.Rot3())
            pg.values.update(X(i), gtsam.Pose3(R, gtsam.Point3(*pos[i])))
            if pg.has_nav_states:
                pg.values.update(V(i), vel[i])

    def _gyro_heading_seed(self, t: np.ndarray, vel: np.ndarray, window_s: float = 30.0,
                           min_speed: float = 2.0) -> Optional[list]:
        """world_R_body per keyframe: the gyro's chained rotation, turned onto the GNSS course.

        Headings taken from the fixes' velocity alone flip at walking pace (the velocity of a noisy
        track points anywhere), and the gyro then sees half-turns between keyframes a fifth of a
        second apart: LM starts a billion error units away and stops at its iteration cap with the
        yaw still drifting (simulated canyon drive: 60 deg at the median). The gyro's rotation is
        good over seconds and drifts slowly with its bias; the course is good only when moving.
        So: chain the gyro, and at each keyframe rotate the chain about z by the speed-weighted
        circular mean of (course - chained yaw) over the fast keyframes within ``window_s``.
        """
        imu = self.frontends.get("imu")
        if imu is None or len(t) < 2:
            return None
        chain = [gtsam.Rot3()]
        for i in range(1, len(t)):
            dR = imu.gyro_rotation(float(t[i - 1]), float(t[i]))
            chain.append(chain[-1].compose(dR) if dR is not None else chain[-1])
        yaw_chain = np.array([R.yaw() for R in chain])
        speed = np.linalg.norm(vel[:, :2], axis=1)
        fast = speed > min_speed
        if fast.sum() < 3:
            return None
        d = np.arctan2(vel[:, 1], vel[:, 0]) - yaw_chain
        w = np.where(fast, speed, 0.0)
        c, s = w * np.cos(d), w * np.sin(d)
        # windowed sums by cumulative sums over time
        cc, cs, cw = (np.concatenate([[0.0], np.cumsum(x)]) for x in (c, s, w))
        lo = np.searchsorted(t, t - window_s, side="left")
        hi = np.searchsorted(t, t + window_s, side="right")
        out = []
        last = None
        for i in range(len(t)):
            wsum = cw[hi[i]] - cw[lo[i]]
            if wsum > 0:
                last = float(np.arctan2(cs[hi[i]] - cs[lo[i]], cc[hi[i]] - cc[lo[i]]))
            off = last if last is not None else float(np.arctan2(s[fast].sum(), c[fast].sum()))
            out.append(gtsam.Rot3.Yaw(off).compose(chain[i]))
        return out
