"""GNSS: datum to local ENU, noise from the reported covariance, a robust kernel, chi-square gating.

Why each piece: receivers report optimistic covariances (a floor and a scale), multipath gives
outliers (an M-estimator keeps one bad fix from pulling the route), and NLOS jumps that survive
the kernel are caught by gating each fix's innovation against the current estimate. Fix altitude
is often far worse than the horizontal fix (the Husky bag's wanders 40 m): a weak or absent
vertical channel keeps it from dragging z.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Optional

import gtsam
import numpy as np

from ..config import GnssConfig
from ..core.ordering import DUPLICATE_STAMP, TIME_BACKWARDS, StampOrder
from ..geo import Datum, haversine_bearing
from ..graph import noise
from ..graph.gating import chi2_threshold, mahalanobis2
from ..graph.pose_graph import PoseGraph, X
from ..types import GnssFix, GnssStatus, LocalPositionFix, Stamped
from .base import Export, Frontend, FrontendContext

__all__ = ["GnssFrontend"]


class _Fix:
    __slots__ = ("t", "enu", "cov", "origin", "latlon", "factor", "key_index", "lever", "held")

    def __init__(self, t: float, enu: np.ndarray, cov: np.ndarray, origin: str, latlon: Optional[tuple[float, float]]):
        self.t, self.enu, self.cov, self.origin, self.latlon = t, enu, cov, origin, latlon
        self.factor: Optional[int] = None
        self.key_index: Optional[int] = None
        self.lever: Optional[np.ndarray] = None  # antenna in the keyframe's body frame, motion to the fix time included
        self.held = None  # (factor, reason) of a fix the online gate refused, kept for its one second look


class GnssFrontend(Frontend):
    kind = "gnss"
    tag = "gnss"
    is_absolute = True
    consumes = ("motion",)  # to place a fix between keyframes

    def __init__(self, cfg: GnssConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.fixes: list[_Fix] = []  # accepted, in time order
        self._pending: list[_Fix] = []
        self._order = StampOrder()  # checked before the far-past and covariance tests, recorded once accepted
        self._t_first_msg: Optional[float] = None
        self.lever = np.asarray(cfg.lever_arm, dtype=np.float64)
        self.course_min_distance_m = cfg.course_min_distance_m
        self.vertical = cfg.vertical
        self.readmitted = 0  # fixes the online gate refused and its second look took back (readmit)

    # -- input -------------------------------------------------------------------------------

    def _covariance(self, reported: Optional[np.ndarray]) -> np.ndarray:
        c = self.cfg
        if reported is None:
            cov = np.diag([c.sigma_default_m**2, c.sigma_default_m**2, (2 * c.sigma_default_m) ** 2])
        else:
            cov = np.asarray(reported, dtype=np.float64).reshape(3, 3) * c.covariance_scale
        cov = 0.5 * (cov + cov.T)
        floor = c.sigma_min_m**2
        for k in range(3):
            cov[k, k] = max(cov[k, k], floor)
        if c.vertical == "weak":
            cov[2, :2] = cov[:2, 2] = 0.0
            cov[2, 2] = max(cov[2, 2], c.weak_vertical_sigma_m**2)
        return cov

    def push(self, msg: Stamped) -> None:
        if self._t_first_msg is None:
            self._t_first_msg = msg.t
        if isinstance(msg, GnssFix):
            vals = (msg.lat, msg.lon, msg.alt)
            if not all(math.isfinite(v) for v in vals[:2]):
                self.rejections.add("nan_position", msg.origin)
                return
            if abs(msg.lat) < 1e-7 and abs(msg.lon) < 1e-7:
                self.rejections.add("null_island_0_0", msg.origin)
                return
            if msg.status == GnssStatus.NO_FIX:
                self.rejections.add("no_fix_status", msg.origin)
                return
            if msg.status == GnssStatus.DEAD_RECKONING:
                self.rejections.add("dead_reckoning_status", msg.origin)
                return
            alt = msg.alt if math.isfinite(msg.alt) else 0.0
            if self.context.datum is None:
                self.context.datum = Datum(msg.lat, msg.lon, alt)
            enu = self.context.datum.to_enu(msg.lat, msg.lon, alt)
            if not math.isfinite(msg.alt):
                enu[2] = 0.0
            reported = msg.covariance_enu
            latlon = (msg.lat, msg.lon)
        elif isinstance(msg, LocalPositionFix):
            enu = np.asarray(msg.position, dtype=np.float64)
            if enu.shape != (3,) or not np.all(np.isfinite(enu)):
                self.rejections.add("nan_position", msg.origin)
                return
            reported = msg.covariance
            latlon = None
        else:
            return
        if reported is not None and not np.all(np.isfinite(np.asarray(reported, dtype=np.float64))):
            self.rejections.add("covariance_not_finite", msg.origin)
            return
        last = self._order.last()
        if last is not None and msg.t <= last:
            self.rejections.add(DUPLICATE_STAMP if msg.t == last else TIME_BACKWARDS, msg.origin)
            return
        if self._t_first_msg is not None and msg.t < self._t_first_msg - self.cfg.max_age_s:
            self.rejections.add("far_past", msg.origin)
            return
        try:
            cov = self._covariance(reported)
            np.linalg.cholesky(cov)
        except (ValueError, np.linalg.LinAlgError):
            self.rejections.add("covariance_not_positive", msg.origin)
            return
        self._order.check(msg.t)
        fx = _Fix(msg.t, enu, cov, msg.origin, latlon)
        self.fixes.append(fx)
        self._pending.append(fx)
        self.accepted += 1

    # -- factors -----------------------------------------------------------------------------

    def _noise_model(self, cov: np.ndarray) -> gtsam.noiseModel.Base:
        c = cov.copy()
        if self.cfg.vertical == "off":
            c[2, :2] = c[:2, 2] = 0.0
            c[2, 2] = 1e8
        return noise.robust(noise.from_covariance(c), self.cfg.robust, self.cfg.robust_k)

    def _attach(self, pg: PoseGraph, fx: _Fix) -> None:
        """Tie a fix to the nearest keyframe; between keyframes, through the predicted motion to the fix time.

        The antenna at the fix time is X(k) * delta * lever, so the factor is a GPSFactorArm on X(k)
        with lever arm delta.transformFrom(lever): exact up to the few centimetres delta is off.
        """
        k, dt = pg.nearest(fx.t)
        lever = self.lever
        if abs(dt) > self.cfg.max_keyframe_dt_s:
            delta = None
            motion = self.hints.motion
            if motion is not None and abs(dt) <= self.cfg.max_motion_dt_s:
                tk = pg.times[k]
                d = motion(tk, fx.t) if dt > 0 else motion(fx.t, tk)
                if d is not None:
                    delta = d if dt > 0 else d.inverse()
            if delta is None:
                self.rejections.add("no_keyframe_within_dt", fx.origin)
                self.accepted -= 1
                return
            lever = np.asarray(delta.transformFrom(self.lever))
        model = self._noise_model(fx.cov)
        if np.any(lever != 0):
            f = gtsam.GPSFactorArm(X(k), fx.enu, lever, model)
        else:
            f = gtsam.GPSFactor(X(k), fx.enu, model)
        fx.factor = pg.add(f, self.tag, t=fx.t, origin=fx.origin)
        fx.key_index = k
        fx.lever = lever

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        t = pg.times[i]
        keep = []
        for fx in self._pending:
            if fx.t <= t:
                self._attach(pg, fx)
            else:
                keep.append(fx)
        self._pending = keep

    def finalize(self, pg: PoseGraph) -> None:
        for fx in self._pending:
            self._attach(pg, fx)
        self._pending = []

    def attached(self) -> list[_Fix]:
        return [f for f in self.fixes if f.factor is not None]

    # -- initial alignment: heading from the GNSS course -------------------------------------

    def initial_alignment(self, pg: PoseGraph, rotate: bool = True) -> Optional[gtsam.Pose3]:
        """world_T_odom that puts the dead-reckoned start on the first fix, headed along the GNSS course.

        The course is the haversine bearing from the first attached fix to the first one at least
        ``course_min_distance_m`` away (the RIT shuttle's heading correction), compared with the
        dead-reckoned heading between the same keyframes.
        """
        fx = self.attached()
        if len(fx) < 2:
            return None
        f0 = fx[0]
        f1 = next((f for f in fx[1:] if np.linalg.norm(f.enu[:2] - f0.enu[:2]) >= self.cfg.course_min_distance_m), None)
        p0 = pg.pose(f0.key_index).translation()
        if f1 is None:
            yaw_fix = None
        elif f0.latlon is not None and f1.latlon is not None:
            course = haversine_bearing(f0.latlon[0], f0.latlon[1], f1.latlon[0], f1.latlon[1])
            yaw_fix = math.pi / 2 - course  # compass course -> ENU yaw
        else:
            d = f1.enu - f0.enu
            yaw_fix = math.atan2(d[1], d[0])
        dyaw = 0.0
        if yaw_fix is not None and rotate and self.cfg.initial_heading_from_course:
            p1 = pg.pose(f1.key_index).translation()
            dp = p1 - p0
            if np.linalg.norm(dp[:2]) > 0.5 * self.cfg.course_min_distance_m:
                dyaw = yaw_fix - math.atan2(dp[1], dp[0])
        R = gtsam.Rot3.Yaw(dyaw)
        t = f0.enu - R.rotate(p0)
        if self.cfg.vertical == "off":
            t[2] = 0.0  # fix altitude not trusted: keep the dead-reckoned height
        elif self.cfg.vertical == "weak":
            z_dr = np.array([pg.pose(f.key_index).transformFrom(f.lever)[2] for f in fx])
            t[2] = float(np.median(np.array([f.enu[2] for f in fx]) - z_dr))  # one bad first fix must not set it
        T = gtsam.Pose3(R, gtsam.Point3(*t))
        if rotate and self.cfg.initial_alignment == "robust_fit" and len(fx) >= 10:
            T = self._robust_fit(pg, fx, T)
        return T

    def _robust_fit(self, pg: PoseGraph, fx: list, T0: gtsam.Pose3) -> gtsam.Pose3:
        """Refine world_T_odom on every fix: planar Procrustes, Cauchy-reweighted (NLOS fixes lose weight).

        Over a long drive one heading from two fixes tens of metres apart can be off by tens of
        degrees in a canyon; the whole track pins it. Starts from the course-based guess.
        """
        src = np.stack([pg.pose(f.key_index).transformFrom(f.lever) for f in fx])[:, :2]
        dst = np.stack([f.enu for f in fx])[:, :2]
        yaw = T0.rotation().yaw()
        tr = np.asarray(T0.translation())[:2]
        w = np.ones(len(src))
        for _ in range(30):
            c = np.cos(yaw), np.sin(yaw)
            Rm = np.array([[c[0], -c[1]], [c[1], c[0]]])
            r = np.linalg.norm(src @ Rm.T + tr - dst, axis=1)
            scale = max(1.0, 1.4826 * float(np.median(r)))
            w = 1.0 / (1.0 + (r / (2.385 * scale)) ** 2)  # Cauchy weights
            ms, md = (w[:, None] * src).sum(0) / w.sum(), (w[:, None] * dst).sum(0) / w.sum()
            H = ((src - ms) * w[:, None]).T @ (dst - md)
            yaw_new = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
            c = np.cos(yaw_new), np.sin(yaw_new)
            Rm = np.array([[c[0], -c[1]], [c[1], c[0]]])
            tr_new = md - Rm @ ms
            done = abs(yaw_new - yaw) < 1e-7 and np.linalg.norm(tr_new - tr) < 1e-5
            yaw, tr = yaw_new, tr_new
            if done:
                break
        z = float(np.asarray(T0.translation())[2])
        return gtsam.Pose3(gtsam.Rot3.Yaw(yaw), gtsam.Point3(float(tr[0]), float(tr[1]), z))

    # -- gating (one rule for both drivers) ---------------------------------------------------

    def _gate_dof(self) -> int:
        return 3 if self.cfg.vertical == "full" else 2

    def gate(self, pg: PoseGraph, values: Optional[gtsam.Values], pose_cov: Callable[[int], Optional[np.ndarray]],
             probability: float, since_factor: int = 0, reason: str = "gated_chi2", hold: bool = False) -> int:
        """Remove attached fixes whose innovation fails the chi-square gate; how many went.

        The innovation is the antenna predicted by the estimate (``values``, or the graph's current
        values) minus the fix, with covariance the fix's plus the pose's position marginal
        (``pose_cov(k)``, 6x6 in GTSAM's rotation-first order, or None: the fix's alone). Only fixes
        whose factor index is at least ``since_factor`` are looked at (the daemon gates the new ones).
        ``hold``: keep each refused fix's factor for one second look (:meth:`readmit`).
        """
        dof = self._gate_dof()
        thr = chi2_threshold(probability, dof)
        gated = 0
        for fx in reversed(self.fixes):
            if fx.factor is None:
                continue  # not attached (pending, too far from a keyframe) or already gated
            if fx.factor < since_factor:
                break
            pose = values.atPose3(X(fx.key_index)) if values is not None else pg.pose(fx.key_index)
            r = pose.transformFrom(fx.lever) - fx.enu
            S = fx.cov
            P = pose_cov(fx.key_index)
            if P is not None:
                Rm = pose.rotation().matrix()
                S = S + Rm @ P[3:, 3:] @ Rm.T
            if mahalanobis2(r, S, dof) > thr:
                if hold:
                    fx.held = (pg.graph.at(fx.factor), reason)
                pg.remove(fx.factor)
                fx.factor = None
                self.rejections.add(reason, fx.origin)
                self.accepted -= 1
                gated += 1
        return gated

    def summary(self) -> dict:
        out = super().summary()
        if self.readmitted:
            out["readmitted"] = self.readmitted
        return out

    def readmit(self, pg: PoseGraph, pose_of: Callable[[int], Optional[gtsam.Pose3]],
                pose_cov: Optional[np.ndarray], probability: float, until: float) -> int:
        """The held fixes up to time ``until`` looked at once more, against the smoothed estimate; how many
        came back.

        Why: the daemon gates a fix against the prediction of the moment it arrives. In a street canyon
        that prediction may be the one that is off (a drifted heading, a map offset not yet settled), and a
        refusal kept for good then shuts out the very fixes that would correct it, which the batch, gating
        against the smoothed estimate, keeps. A few seconds later the fix's keyframe has been smoothed by
        the odometry and lines that came after it; the same chi-square test at the same probability is
        run on that estimate (``pose_of(k)``; None: the keyframe left the window, the refusal stands).
        A fix that passes re-enters with its original factor and its refusal is withdrawn from the count
        (``gnss_readmitted`` counts it in the summary); one that fails stays refused. Each fix gets one look.
        """
        dof = self._gate_dof()
        thr = chi2_threshold(probability, dof)
        back = 0
        for fx in self.fixes:
            if fx.t > until:
                break
            if fx.held is None:
                continue
            factor, reason = fx.held
            fx.held = None
            pose = pose_of(fx.key_index)
            if pose is None:
                continue
            r = pose.transformFrom(fx.lever) - fx.enu
            S = fx.cov
            if pose_cov is not None:
                Rm = pose.rotation().matrix()
                S = S + Rm @ pose_cov[3:, 3:] @ Rm.T
            if mahalanobis2(r, S, dof) > thr:
                continue
            fx.factor = pg.add(factor, self.tag, t=fx.t, origin=fx.origin, readmitted=True)
            self.rejections.withdraw(reason)
            self.accepted += 1
            self.readmitted += 1
            back += 1
        return back

    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        cov = (lambda k: covariances[k]) if covariances is not None else (lambda k: None)
        return self.gate(pg, values, cov, self.cfg.gate_probability) > 0

    # -- what the shared initialisation and the report read ---------------------------------

    def world_anchor(self) -> "GnssFrontend":
        return self

    def position_of(self, msg: Stamped, datum: Optional[Datum]) -> Optional[tuple[np.ndarray, float]]:
        """A fix message's ENU position and horizontal sigma (this frontend's noise rules), or None if unusable."""
        if isinstance(msg, GnssFix):
            if datum is None or not (math.isfinite(msg.lat) and math.isfinite(msg.lon)):
                return None
            enu = datum.to_enu(msg.lat, msg.lon, msg.alt if math.isfinite(msg.alt) else 0.0)
            reported = msg.covariance_enu
        elif isinstance(msg, LocalPositionFix):
            enu = np.asarray(msg.position, float)
            reported = msg.covariance
        else:
            return None
        if not np.all(np.isfinite(enu)):
            return None
        return enu, float(np.sqrt(self._covariance(reported)[0, 0]))

    def forget_before(self, t: float, i_keep: int) -> int:
        pending = set(id(f) for f in self._pending)
        keep = [f for f in self.fixes if f.t >= t or id(f) in pending]
        n = len(self.fixes) - len(keep)
        self.fixes = keep
        return n

    def export(self, pg: PoseGraph, values: gtsam.Values, out_dir: Path, datum: Optional[Datum]) -> Export:
        """The fixes for the report's map (used, and refused by the gate), every accepted fix's time (the report
        marks the stretches with none as GNSS outages), and how far the estimate passes from the fixes used."""
        fx = self.attached()
        if not fx:
            return Export()
        r = self.residuals(values)
        refused = [f.enu for f in self.fixes if f.factor is None and f.key_index is not None]
        return Export(summary={"gnss_residual_horizontal_rms_m": float(np.sqrt(np.mean(np.sum(r[:, :2] ** 2, axis=1))))},
                      report={"fixes": np.stack([f.enu for f in fx]),
                              "fixes_refused": np.stack(refused) if refused else None,
                              "fix_times": np.array([f.t for f in self.fixes])})

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """Per attached fix: east, north, up residual (estimate - fix) in metres."""
        rows = [values.atPose3(X(f.key_index)).transformFrom(f.lever) - f.enu for f in self.attached()]
        return np.asarray(rows).reshape(-1, 3)
