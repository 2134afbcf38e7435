"""The causal estimator: the batch pipeline's GraphBuilder and frontends, an iSAM2 fixed-lag smoother.

Messages go in one at a time; at each keyframe the factors and values the frontends added since
the last update go to the smoother (graph/incremental.py), and the newest pose comes out with
its marginal covariance. What the batch pipeline does after the whole log, this does causally:

* world alignment (mapping mode): the dead-reckoned start is held in the odometry frame until
  the GNSS frontend can give ``initial_alignment`` (a first fix and one ``course_min_distance_m``
  away); then every pending value is rotated and translated into the world, the prior on X(0)
  is added with the pipeline's sigmas, and the smoother starts. With no GNSS the odometry frame
  is the world (the pipeline's unanchored prior).
* localization mode: the world is a saved map's (datum, trajectory); the start comes from a
  relocalization (a given pose, or a GNSS fix with the heading the map trajectory had there).
* GNSS gating: the pipeline gates fixes after optimising the whole log; online each new fix is
  gated once, before it enters, against the predicted pose and the last marginal covariance.
"""

from __future__ import annotations

import time
from typing import Callable, Optional, Sequence

import gtsam
import numpy as np

from ..anchoring import add_gauge_prior, apply_world_transform, gauge_prior_sigmas
from ..config import GraphlocConfig
from ..config.lidar_profiles import apply_lidar_profile
from ..config.online import OnlineConfig
from ..core.rejections import Rejections
from ..estimator import GraphBuilder
from ..frontend.registry import with_map_matching
from ..geo import Datum
from ..graph import noise
from ..graph.incremental import IncrementalSmoother
from ..graph.pose_graph import B, V, X
from ..io.saved_map import SavedMap
from ..types import GnssFix, ImuSample, LocalPositionFix, Stamped, Trajectory
from .propagator import ImuPropagator
from .retention import prune_history
from .state import PoseOut, TrajectoryLog

__all__ = ["OnlineEstimator"]


class OnlineEstimator:
    """GraphBuilder + IncrementalSmoother, with causal world alignment; ``push`` answers with poses."""

    def __init__(self, cfg: Optional[GraphlocConfig] = None, sensors: Optional[Sequence[str]] = None,
                 datum: Optional[Datum] = None, online: Optional[OnlineConfig] = None, mode: str = "mapping",
                 saved_map: Optional[SavedMap] = None, predict: bool = True, prior=None,
                 record_trajectory: bool = True) -> None:
        if mode not in ("mapping", "localization"):
            raise ValueError(f"mode must be mapping or localization, not {mode!r}")
        if mode == "localization" and saved_map is None:
            raise ValueError("localization mode needs a saved map (graphloc optimise output folder)")
        self.online = online or OnlineConfig()
        self.mode = mode
        self.saved_map = saved_map
        if datum is None and saved_map is not None:
            datum = saved_map.datum
        cfg = cfg or GraphlocConfig()
        sensors = list(sensors) if sensors is not None else list(cfg.sensors.default)
        if mode == "localization" and saved_map.points is not None:
            sensors = with_map_matching(sensors)
        cfg = apply_lidar_profile(cfg, self.online.lidar_profile)
        self.builder = GraphBuilder(cfg, sensors, datum)
        self.builder.ctx.prior = prior
        self.builder.ctx.defer_work = self.online.defer_keyframe_work
        if saved_map is not None:
            self.builder.ctx.point_map = saved_map.points
        self.cfg = self.builder.cfg
        self.pg = self.builder.pg
        self.frontends = self.builder.frontends
        self.smoother = self._new_smoother()
        self.rejections = Rejections()  # the estimator's own (smoother, gating, relocalization)
        self.aligned = False
        self.frame = "odom"
        # the daemon's server keeps the published trajectory; its worker need not hold a second copy
        self.published = TrajectoryLog(self.online.trajectory_keep if record_trajectory else 100)
        self.last: Optional[PoseOut] = None
        self._cov: Optional[np.ndarray] = None
        self._reloc: Optional[tuple[gtsam.Pose3, np.ndarray]] = None
        self._prune_i = 0
        self._prune_f = 0
        self._kf_since_prune = 0
        self.keyframe_s: list[float] = []
        fuses_imu = any("imu" in fe.consumed_kinds() for fe in self.frontends.values())
        self.propagator = ImuPropagator(self.cfg.sensors.imu) if (predict and fuses_imu) else None
        self.messages = 0
        # deferred keyframe work (building lines) done in idle time vs. forced before the next keyframe's update
        self.deferred_runs = {"idle": 0, "before_keyframe": 0}
        self._gated_run = [0.0, 0]  # (first fix time, count) of the fixes the online gate refused in a row
        self._ungated_until = -np.inf  # fixes up to this time skip the gate (after a release)

    def _new_smoother(self, qr: bool = False) -> IncrementalSmoother:
        o = self.online
        fac = o.factorization
        if fac == "auto":  # Cholesky only for a cone map without bias states (the config field says why)
            fac = "CHOLESKY" if ("landmarks" in self.frontends and not self.builder._nav_states()) else "QR"
        if qr:
            fac = "QR"
        return IncrementalSmoother(o.lag_s, o.relinearize_threshold, o.relinearize_skip, factorization=fac,
                                   keep_map_variables=o.keep_map_variables)

    # -- input -------------------------------------------------------------------------------

    def push(self, msg: Stamped, early: Optional[Callable[[PoseOut], None]] = None) -> list[PoseOut]:
        """One time-ordered message in; the poses it produced out (keyframe and/or IMU prediction).

        ``early``: called with the new keyframe's registered pose (the last smoothed pose moved by
        this scan's odometry) as soon as it is seeded, before the other frontends and the smoother
        run, so a caller can send it on meanwhile; the smoothed pose follows in the returned list.
        """
        self.messages += 1
        out: list[PoseOut] = []
        if self.mode == "localization" and not self.aligned and self._reloc is None and isinstance(msg, (GnssFix, LocalPositionFix)):
            self._relocalize_from_fix(msg)
        self.builder.on_seeded = (lambda k: self._early(k, early)) if early is not None else None
        i = self.builder.push(msg)
        if i is not None:
            t0 = time.perf_counter()
            while self._run_deferred(before=i):  # what the idle time did not do, at the latest now
                self.deferred_runs["before_keyframe"] += 1
            p = self._on_keyframe(i)
            self.keyframe_s.append(time.perf_counter() - t0)
            if len(self.keyframe_s) > 5000:
                del self.keyframe_s[:2500]
            if p is not None:
                out.append(p)
                if self.propagator is not None:
                    self.propagator.reset(p)
        if isinstance(msg, ImuSample) and self.propagator is not None:
            pr = self.propagator.add(msg)
            if pr is not None:
                out.append(pr)
        return out

    def idle(self) -> bool:
        """One unit of the keyframe work the frontends deferred (building lines); False when none waits.

        The worker calls it while no message is queued, so the work runs after the keyframe's pose went
        out; whatever is left runs before the next keyframe's smoother update, so its factors are at most
        one keyframe late whether or not the daemon had idle time.
        """
        ran = self._run_deferred(before=None)
        self.deferred_runs["idle"] += ran
        return ran

    def _run_deferred(self, before: Optional[int]) -> bool:
        for fe in self.frontends.values():
            if fe.run_deferred(self.pg, before):
                return True
        return False

    def relocalize(self, pose: np.ndarray, sigmas: Optional[Sequence[float]] = (0.05, 0.05, 0.2, 2.0, 2.0, 2.0)) -> None:
        """Start (or restart) from a given world_T_body at the next keyframe: a prior with these sigmas."""
        from .protocol import check_relocalization

        # the one rule for POST /relocalize and a journaled relocalization alike (RelocalizationError is a ValueError):
        # a finite rigid transform (orthonormal rotation, det +1, last row 0 0 0 1) and 6 finite positive sigmas
        P, sig = check_relocalization(pose, (0.05, 0.05, 0.2, 2.0, 2.0, 2.0) if sigmas is None else sigmas)
        self._reloc = (gtsam.Pose3(P), sig)

    def _relocalize_from_fix(self, msg: Stamped) -> None:
        anchor = self.builder.world_anchor()
        got = anchor.position_of(msg, self.builder.ctx.datum) if anchor is not None else None
        if got is None:
            return
        enu, sig = got
        yaw, dist = self.saved_map.heading_near(enu)
        if dist > 30.0:
            self.rejections.add("relocalization_fix_off_map", f"{msg.origin} {dist:.1f} m from the map trajectory")
            return
        P = gtsam.Pose3(gtsam.Rot3.Yaw(yaw), gtsam.Point3(*enu)).matrix()
        self.relocalize(P, (0.05, 0.05, 0.3, sig, sig, 3 * sig))

    # -- keyframes ---------------------------------------------------------------------------

    def _dead_reckoned(self, i: int) -> PoseOut:
        return PoseOut(self.pg.times[i], self.pg.pose(i).matrix(), None, source="dead_reckoning", frame="odom", keyframe=i)

    def _early(self, i: int, early: Callable[[PoseOut], None]) -> None:
        """The new keyframe's pose as the builder seeded it (the smoothed X(i-1) moved by this scan's
        odometry): what a LiDAR-odometry node publishes, sent before the other frontends and iSAM2
        run; the covariance is the last smoothed one's."""
        if self.aligned and self._reloc is None and self.last is not None and self.last.source == "keyframe" \
                and self.last.keyframe == i - 1:
            early(PoseOut(self.pg.times[i], self.pg.pose(i).matrix(), None if self._cov is None else self._cov.copy(),
                          self.last.velocity, self.last.bias, source="odometry", frame=self.frame, keyframe=i))

    def _on_keyframe(self, i: int) -> Optional[PoseOut]:
        if not self.aligned and not self._try_align(i):
            p = self._dead_reckoned(i)
            self.last = p
            return p
        if self.aligned and self._reloc is not None:
            P, sig = self._reloc
            self._reloc = None
            self.pg.add(gtsam.PriorFactorPose3(X(i), P, noise.from_sigmas(sig)), "relocalization")
            self.pg.values.update(X(i), P)
        self._gate_new_fixes()
        self._second_look()
        try:
            self.smoother.sync(self.pg)
        except RuntimeError as exc:  # IndeterminateSystem and friends: restart from the last estimate
            self.rejections.add("smoother_update_failed", f"keyframe {i}: {type(exc).__name__}: {str(exc)[:120]}")
            self._restart_smoother(i)
        return self._publish(i)

    def _publish(self, i: int) -> PoseOut:
        sm = self.smoother
        est = sm.estimate()
        pose = est.atPose3(X(i))
        self.pg.values.update(X(i), pose)  # the next keyframe is predicted from the estimate, not the guess
        sm.write_back_map_frames(self.pg.values)
        vel = np.zeros(3)
        bias = np.zeros(6)
        if self.pg.has_nav_states and est.exists(V(i)):
            vel = np.asarray(est.atVector(V(i)))
            self.pg.values.update(V(i), vel)
            if est.exists(B(i)):
                b = est.atConstantBias(B(i))
                self.pg.values.update(B(i), b)
                bias = np.asarray(b.vector())
        elif i > 0 and est.exists(X(i - 1)):
            dt = self.pg.times[i] - self.pg.times[i - 1]
            vel = (pose.translation() - est.atPose3(X(i - 1)).translation()) / dt
        if self._cov is None or i % self.online.covariance_every == 0:
            try:
                self._cov = sm.covariance(X(i))
            except RuntimeError:
                self.rejections.add("covariance_failed", f"keyframe {i}")
        p = PoseOut(self.pg.times[i], pose.matrix(), None if self._cov is None else self._cov.copy(), vel, bias,
                    source="keyframe", frame=self.frame, keyframe=i)
        self.last = p
        self.published.add(p)
        self._kf_since_prune += 1
        if self._kf_since_prune >= self.online.prune_every:
            self._prune(i)
        return p

    # -- alignment ---------------------------------------------------------------------------

    def _try_align(self, i: int) -> bool:
        """Tie the graph to the world once the anchor can give a heading (anchoring.py, shared with batch)."""
        pg = self.pg
        anchor = self.builder.world_anchor()
        absolute_yaw = self.builder.absolute_yaw()
        T: Optional[gtsam.Pose3] = None
        anchored = False
        if self.mode == "localization":
            if self._reloc is None:
                return False
            P, sig = self._reloc
            self._reloc = None
            T = P.compose(pg.pose(i).inverse())
            prior_i, prior_pose, prior_sig = i, P, list(sig)
            anchored = True
        else:
            if anchor is not None:
                fx = anchor.attached()
                ready = False
                if len(fx) >= 2:
                    f0 = fx[0]
                    ready = any(np.linalg.norm(f.enu[:2] - f0.enu[:2]) >= anchor.course_min_distance_m for f in fx[1:])
                timed_out = pg.times[i] - pg.times[0] >= self.online.align_timeout_s
                if not (ready or timed_out):
                    return False
                if len(fx) >= 1 and self.builder.hints.motion is not None:
                    if len(fx) < 2:
                        T = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*(fx[0].enu - pg.pose(fx[0].key_index).translation())))
                    else:
                        T = anchor.initial_alignment(pg, rotate=ready and not absolute_yaw)
                    anchored = T is not None
                if timed_out and not ready:
                    self.rejections.add("aligned_without_gnss_course", f"keyframe {i} after {self.online.align_timeout_s:g} s")
            ahrs = self.builder._orientation(pg.times[0]) is not None
            prior_i, prior_pose = 0, None
            prior_sig = gauge_prior_sigmas(self.cfg, anchored, absolute_yaw, ahrs,
                                           anchor.vertical if anchor is not None else "full")
        if T is not None:
            apply_world_transform(pg, T)
        add_gauge_prior(pg, self.cfg, prior_i, prior_pose if prior_pose is not None else pg.pose(prior_i), prior_sig)
        self.aligned = True
        self.frame = "world" if (anchored or anchor is None) else "odom"
        # frontends that match against world-frame maps (building lines) start once the graph is tied to the world
        self.builder.ctx.world_anchored = bool(anchored)
        self._batch_initialise()
        return True

    def _batch_initialise(self) -> None:
        """Levenberg-Marquardt over the window gathered before alignment, so iSAM2 starts near the optimum.

        iSAM2 takes Gauss-Newton steps from the initial values; from a dead-reckoned start with
        unknown attitude and velocities the first linear system can be indeterminate (GTSAM 4.3,
        as its own IMUKittiExampleGPS shows). The batch pipeline never meets this: it runs LM.
        """
        from ..graph.smoother import BatchSmoother

        sc = self.cfg.smoother
        res = BatchSmoother(sc.max_iterations, sc.relative_error_tol).optimise(self.pg)
        self.pg.values.update(res.values)

    # -- gating, restart, pruning ------------------------------------------------------------

    def _second_look(self) -> None:
        """Fixes the gate refused at least half the lag ago, tested again against the smoothed estimate
        (GnssFrontend.readmit); their keyframes are still in the window, so a fix that passes can enter."""
        anchor = self.builder.world_anchor()
        if anchor is None or not self.online.gate_second_look or self.online.gate_probability is None \
                or self._cov is None or not self.pg.times:
            return
        sm = self.smoother
        est = sm.estimate()

        def pose_of(k: int) -> Optional[gtsam.Pose3]:
            return est.atPose3(X(k)) if sm.has(X(k)) else None

        n = anchor.readmit(self.pg, pose_of, self._cov, self.online.gate_probability,
                           until=self.pg.times[-1] - 0.5 * self.online.lag_s)
        if n and self._gated_run[1]:
            self._gated_run = [self.pg.times[-1], 0]  # fixes are entering again: no lock-out to release

    def _gate_new_fixes(self) -> None:
        """The new fixes against the predicted pose and the newest marginal: the batch gate's rule, causally."""
        anchor = self.builder.world_anchor()
        if anchor is None or self.online.gate_probability is None or self._cov is None:
            return
        since = self.smoother.next_factor
        new = [f for f in anchor.attached() if f.factor is not None and f.factor >= since]
        if not new:
            return
        t_new = max(f.t for f in new)
        rel = self.online.gate_release_s
        if t_new <= self._ungated_until:
            return
        if rel is not None and self._gated_run[1] >= 5 and t_new - self._gated_run[0] >= rel:
            # half the lock-out's length of fixes enter ungated: enough of them to move the estimate back
            self.rejections.add("gnss_gate_released", f"{self._gated_run[1]} fixes refused in a row over "
                                f"{t_new - self._gated_run[0]:.1f} s: the next {rel / 2:g} s taken ungated")
            self._ungated_until = t_new + rel / 2
            self._gated_run = [t_new, 0]
            return
        cov = self._cov
        gone = anchor.gate(self.pg, None, lambda k: cov, self.online.gate_probability, since_factor=since,
                           reason="gated_chi2_online", hold=self.online.gate_second_look)
        if gone < len(new):
            self._gated_run = [t_new, 0]
        else:
            if self._gated_run[1] == 0:
                self._gated_run[0] = min(f.t for f in new)
            self._gated_run[1] += gone

    def _restart_smoother(self, i: int) -> None:
        """A fresh smoother anchored at the newest estimate; older factors are not re-sent."""
        self.smoother = self._new_smoother(qr=True)  # what failed may fail again under Cholesky
        self.smoother.next_factor = self.pg.graph.size()
        self.rejections.add("smoother_restarted", f"keyframe {i}")
        cov = self._cov if self._cov is not None else np.diag([0.05] * 3 + [1.0] * 3) ** 2
        sig = np.sqrt(np.maximum(np.diag(cov), 1e-8))
        self.pg.add(gtsam.PriorFactorPose3(X(i), self.pg.pose(i), noise.from_sigmas(sig)), "prior")
        if self.pg.has_nav_states:
            self.pg.add(gtsam.PriorFactorVector(V(i), self.pg.values.atVector(V(i)), noise.from_sigmas([1.0] * 3)), "prior")
            ic = self.cfg.sensors.imu
            self.pg.add(gtsam.PriorFactorConstantBias(B(i), self.pg.values.atConstantBias(B(i)),
                                                      noise.from_sigmas([ic.bias_prior_sigma_accel] * 3 + [ic.bias_prior_sigma_gyro] * 3)),
                        "prior")
        self.smoother.sync(self.pg)

    def _prune(self, i: int) -> None:
        self._kf_since_prune = 0
        window = self.smoother.window_keys()
        t_keep = self.pg.times[i] - self.smoother.lag_s - 2.0
        i_keep = max(0, next((k for k in range(self._prune_i, i + 1) if self.pg.times[k] >= t_keep), i) - 1)
        _, self._prune_f = prune_history(self.builder, t_keep, self._prune_i, i_keep, self._prune_f,
                                         self.smoother.next_factor, window)
        self._prune_i = i_keep

    # -- reading -----------------------------------------------------------------------------

    def rejected(self) -> dict[str, dict[str, int]]:
        out = {"estimator": dict(self.rejections.counts), "smoother": dict(self.smoother.rejections.counts)}
        for k, fe in self.frontends.items():
            out[k] = dict(fe.rejections.counts)
        return out

    def status(self) -> dict:
        return {"mode": self.mode, "aligned": self.aligned, "frame": self.frame, "keyframes": len(self.pg),
                "messages": self.messages, "window_keys": len(self.smoother.window_keys()),
                "smoother_updates": self.smoother.updates, "deferred_runs": dict(self.deferred_runs),
                "keyframe_ms_p50": float(np.median(self.keyframe_s) * 1e3) if self.keyframe_s else None,
                "stage_ms": self.stage_ms(),
                "datum": self.builder.ctx.datum.to_dict() if self.builder.ctx.datum is not None else None}

    def stage_ms(self) -> dict[str, dict[str, float]]:
        """Mean ms per call of each frontend's stages, and of the smoother's update (for /metrics)."""
        out = {name: got for name, fe in self.frontends.items() if (got := fe.stage_ms())}
        if self.smoother.updates:
            out["smoother"] = {"update": 1e3 * self.smoother.update_s / self.smoother.updates}
        return out

    def trajectory(self) -> Trajectory:
        """The causal trajectory: each keyframe's pose as published when it was made."""
        return self.published.trajectory(self.builder.ctx.datum)
