"""GNSS: datum to local ENU, noise from the reported covariance, a robust kernel, chi-square gating.

Why each piece: receivers report optimistic covariances (a floor and a scale), multipath gives
outliers (an M-estimator keeps one bad fix from pulling the route), and NLOS jumps that survive
the kernel are caught by gating each fix's innovation against the current estimate. Fix altitude
is often far worse than the horizontal fix (the Husky bag's wanders 40 m): a weak or absent
vertical channel keeps it from dragging z.
"""

from __future__ import annotations

import math
from typing import Optional

import gtsam
import numpy as np
from scipy.stats import chi2

from ..config import GnssConfig
from ..geo import Datum, haversine_bearing
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..types import GnssFix, GnssStatus, LocalPositionFix, Stamped
from .base import Frontend, FrontendContext

__all__ = ["GnssFrontend"]


class _Fix:
    __slots__ = ("t", "enu", "cov", "origin", "latlon", "factor", "key_index", "lever")

    def __init__(self, t: float, enu: np.ndarray, cov: np.ndarray, origin: str, latlon: Optional[tuple[float, float]]):
        self.t, self.enu, self.cov, self.origin, self.latlon = t, enu, cov, origin, latlon
        self.factor: Optional[int] = None
        self.key_index: Optional[int] = None
        self.lever: Optional[np.ndarray] = None  # antenna in the keyframe's body frame, motion to the fix time included


class GnssFrontend(Frontend):
    kind = "gnss"
    tag = "gnss"
    is_absolute = True

    def __init__(self, cfg: GnssConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.fixes: list[_Fix] = []  # accepted, in time order
        self._pending: list[_Fix] = []
        self._last_t: Optional[float] = None
        self._t_first_msg: Optional[float] = None
        self.lever = np.asarray(cfg.lever_arm, dtype=np.float64)
        # set by the driver: body(t0)_T_body(t1) from the best motion source, to place fixes between keyframes
        self.motion_hint = None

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
        if self._last_t is not None:
            if msg.t == self._last_t:
                self.rejections.add("duplicate_stamp", msg.origin)
                return
            if msg.t < self._last_t:
                self.rejections.add("time_backwards", msg.origin)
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
        self._last_t = msg.t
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
            if self.motion_hint is not None and abs(dt) <= self.cfg.max_motion_dt_s:
                tk = pg.times[k]
                d = self.motion_hint(tk, fx.t) if dt > 0 else self.motion_hint(fx.t, tk)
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

    # -- gating ------------------------------------------------------------------------------

    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        dof = 3 if self.cfg.vertical == "full" else 2
        thr = float(chi2.ppf(self.cfg.gate_probability, dof))
        changed = False
        for fx in self.attached():
            pose = values.atPose3(X(fx.key_index))
            pred = pose.transformFrom(fx.lever)
            r = pred - fx.enu
            S = fx.cov.copy()
            if covariances is not None:
                Rm = pose.rotation().matrix()
                S = S + Rm @ covariances[fx.key_index][3:, 3:] @ Rm.T
            if dof == 2:
                d2 = float(r[:2] @ np.linalg.solve(S[:2, :2], r[:2]))
            else:
                d2 = float(r @ np.linalg.solve(S, r))
            if d2 > thr:
                pg.remove(fx.factor)
                fx.factor = None
                self.rejections.add("gated_chi2", fx.origin)
                self.accepted -= 1
                changed = True
        return changed

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """Per attached fix: east, north, up residual (estimate - fix) in metres."""
        rows = [values.atPose3(X(f.key_index)).transformFrom(f.lever) - f.enu for f in self.attached()]
        return np.asarray(rows).reshape(-1, 3)
