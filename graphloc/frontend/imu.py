"""IMU: attitude (and yaw) factors from an AHRS orientation, gyro rotation, and preintegrated factors.

Most IMUs on ground robots are AHRS units that report an orientation: using its roll and pitch
is what fixes the z drift of wheel odometry on slopes, and only through the right extrinsic
(body_T_imu) does it come out as the body's attitude. Absolute yaw is used only when asked,
because an AHRS's yaw reference (magnetic north, a drifting gyro) is rarely the world's.
"""

from __future__ import annotations

import bisect
from typing import Optional

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from ..config import ImuConfig
from ..graph import noise
from ..graph.pose_graph import B, PoseGraph, V, X
from ..rotations import exp_so3, matrix_from_xyzw
from ..types import ImuSample, Stamped
from .base import Frontend, FrontendContext, Hints

__all__ = ["ImuFrontend"]

_HUGE = 1e4  # sigma for what a factor leaves unconstrained


class ImuFrontend(Frontend):
    kind = "imu"
    tag = "imu"
    hint_rank = 20

    def __init__(self, cfg: ImuConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.body_T_imu = cfg.extrinsic.pose3()
        self.R_bi = self.body_T_imu.rotation().matrix()
        self.times: list[float] = []
        self.acc: list[np.ndarray] = []
        self.gyro: list[np.ndarray] = []
        self.orient: list[Optional[np.ndarray]] = []  # world_R_body per sample (after extrinsic)
        self.orient_sigma: list[float] = []
        self._orientations_seen = 0  # samples that carried a usable orientation (an AHRS), whole run
        self.needs_nav_states = bool(cfg.preintegration)  # type: ignore[misc]
        self._pim_params = self._make_params() if cfg.preintegration else None

    # -- input -------------------------------------------------------------------------------

    def push(self, msg: Stamped) -> None:
        if not isinstance(msg, ImuSample):
            return
        acc, gyr = np.asarray(msg.accel, float), np.asarray(msg.gyro, float)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr))):
            self.rejections.add("not_finite", msg.origin)
            return
        if self.times and msg.t <= self.times[-1]:
            self.rejections.add("time_not_increasing", msg.origin)
            return
        R_wb = None
        sig = float("nan")
        if msg.orientation_xyzw is not None and self.cfg.orientation != "none":
            q = np.asarray(msg.orientation_xyzw, float)
            n = np.linalg.norm(q)
            if not np.isfinite(n) or n < 0.5:
                self.rejections.add("bad_orientation", msg.origin)
            else:
                R_wb = matrix_from_xyzw(q) @ self.R_bi.T  # world_R_imu * imu_R_body
                sig = self._orientation_sigma(msg)
                self._orientations_seen += 1
        self.times.append(msg.t)
        self.acc.append(acc)
        self.gyro.append(gyr)
        self.orient.append(R_wb)
        self.orient_sigma.append(sig)
        self.accepted += 1

    def _orientation_sigma(self, msg: ImuSample) -> float:
        if self.cfg.orientation_sigma_rad is not None:
            return self.cfg.orientation_sigma_rad
        c = msg.orientation_covariance
        if c is not None:
            d = np.diag(np.asarray(c, float).reshape(3, 3))
            if np.all(np.isfinite(d)) and np.all(d > 0):
                return max(self.cfg.orientation_sigma_min_rad, float(np.sqrt(d.max())))
        return 0.02

    # -- helpers -----------------------------------------------------------------------------

    def _orientation_at(self, t: float) -> Optional[tuple[np.ndarray, float]]:
        k = bisect.bisect_left(self.times, t)
        best = None
        for c in (k - 1, k):
            if 0 <= c < len(self.times) and self.orient[c] is not None:
                if best is None or abs(self.times[c] - t) < abs(self.times[best] - t):
                    best = c
        if best is None or abs(self.times[best] - t) > self.cfg.max_gap_s:
            return None
        # rotate by the gyro over the small offset to land exactly on t
        R = self.orient[best]
        dt = t - self.times[best]
        w_body = self.R_bi @ self.gyro[best]
        R = R @ exp_so3(w_body * dt)
        return R, self.orient_sigma[best]

    def forward_accel(self, t0: float, t1: float) -> Optional[float]:
        """Mean forward specific force of the body origin over [t0, t1], m/s^2 (gravity left in).

        For wheel slip (graphloc.frontend.wheel_calibration): the accelerometer sees the traction
        force that makes the tyres slip. The lever arm r of the mount is taken out: the sensor feels
        w x (w x r) + dw/dt x r more than the body origin does (1 m/s^2 at 1.2 rad/s and r = 0.8 m).
        """
        if not self.times or t1 <= t0 or t0 < self.times[0] or t1 > self.times[-1] + self.cfg.max_gap_s:
            return None
        a = max(0, bisect.bisect_right(self.times, t0) - 1)
        b = max(a + 1, bisect.bisect_left(self.times, t1))
        if self.times[min(b, len(self.times) - 1)] - self.times[a] > (t1 - t0) + 2 * self.cfg.max_gap_s:
            return None
        r = np.asarray(self.body_T_imu.translation(), dtype=np.float64)
        # the mean of the rotated samples is the rotated mean; only the forward (x) component is needed
        e = min(b, len(self.acc))  # acc, gyro and times are parallel lists
        f_x = float(self.R_bi[0] @ (sum(self.acc[a:e]) / max(1, e - a)))
        w = self.R_bi @ (sum(self.gyro[a:e]) / max(1, e - a))
        lo, hi = a, min(b, len(self.gyro) - 1)
        span = self.times[hi] - self.times[lo]
        wdot = (self.R_bi @ (self.gyro[hi] - self.gyro[lo])) / span if span > 0 else np.zeros(3)
        # x components of w x (w x r) = w (w . r) - r |w|^2, and of wdot x r (np.cross is ~40 us a call)
        centripetal_x = w[0] * float(w @ r) - r[0] * float(w @ w)
        euler_x = wdot[1] * r[2] - wdot[2] * r[1]
        return f_x - centripetal_x - euler_x

    def gyro_rotation(self, t0: float, t1: float) -> Optional[gtsam.Rot3]:
        """body(t0)_R_body(t1) from the gyro alone, zero-order hold between samples (gyro factors, and
        other frontends' initial guesses)."""
        if not self.times or t0 < self.times[0] - self.cfg.max_gap_s or t1 > self.times[-1] + self.cfg.max_gap_s:
            return None
        k = max(0, bisect.bisect_right(self.times, t0) - 1)
        steps: list[np.ndarray] = []
        t = t0
        while t < t1:
            t_next = self.times[k + 1] if k + 1 < len(self.times) else t1
            if t_next - t > self.cfg.max_gap_s and t_next < t1:
                return None
            seg = min(t1, t_next) - t
            if seg > 0:
                steps.append(self.gyro[k] * seg)
            t = min(t1, t_next)
            if k + 1 < len(self.times) and t >= t_next:
                k += 1
            else:
                break
        R = np.eye(3)
        if steps:  # one batched exponential map (it runs for every LiDAR scan): then the products in order
            for Rk in Rotation.from_rotvec(np.asarray(steps) @ self.R_bi.T).as_matrix():
                R = R @ Rk
        return gtsam.Rot3(R)

    def _use_gyro_between(self) -> bool:
        g = self.cfg.gyro_between
        if g == "auto":
            return not self.cfg.preintegration and self.cfg.orientation in ("none", "attitude")
        return g == "on"

    def offers(self) -> Hints:
        # no motion: an IMU alone predicts translation badly; its rotation and attitude go to others
        return Hints(rotation=self.gyro_rotation, forward_accel=self.forward_accel, orientation=self.initial_rotation)

    def forget_before(self, t: float, i_keep: int) -> int:
        n = max(0, bisect.bisect_left(self.times, t) - 1)  # the sample before t still holds at t
        for lst in (self.times, self.acc, self.gyro, self.orient, self.orient_sigma):
            del lst[:n]
        return n

    def summary(self) -> dict:
        out = super().summary()
        out["orientations_reported"] = self._orientations_seen  # 0: a bare IMU (no AHRS), nothing to use
        return out

    def absolute_yaw(self) -> bool:
        return self.cfg.orientation == "full" and any(o is not None for o in self.orient)

    def initial_rotation(self, t: float) -> Optional[np.ndarray]:
        """world_R_body at t from the AHRS, for seeding the first pose."""
        got = self._orientation_at(t)
        return None if got is None else got[0]

    def _bias_prior_sigmas(self) -> list[float]:
        return [self.cfg.bias_prior_sigma_accel] * 3 + [self.cfg.bias_prior_sigma_gyro] * 3

    def _make_params(self):
        c = self.cfg
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(c.gravity)
        p.setAccelerometerCovariance(np.eye(3) * c.accel_noise_density**2)
        p.setGyroscopeCovariance(np.eye(3) * c.gyro_noise_density**2)
        p.setIntegrationCovariance(np.eye(3) * max(c.integration_sigma, 1e-9) ** 2)
        p.setBiasAccCovariance(np.eye(3) * c.accel_bias_random_walk**2)
        p.setBiasOmegaCovariance(np.eye(3) * c.gyro_bias_random_walk**2)
        if not self.body_T_imu.equals(gtsam.Pose3(), 1e-12):
            p.setBodyPSensor(self.body_T_imu)
        return p

    def _sample_for(self, k_interval: int) -> int:
        """Which sample's reading holds over [times[k], times[k+1]): forward hold uses k, backward k+1."""
        if self.cfg.sample_hold == "backward":
            return min(k_interval + 1, len(self.times) - 1)
        return k_interval

    def _preintegrate(self, t0: float, t1: float, bias: gtsam.imuBias.ConstantBias):
        pim = gtsam.PreintegratedCombinedMeasurements(self._pim_params, bias)
        k = max(0, bisect.bisect_right(self.times, t0) - 1)
        t = t0
        n = 0
        while t < t1 and k < len(self.times):
            t_next = self.times[k + 1] if k + 1 < len(self.times) else t1
            seg = min(t1, t_next) - t
            if seg > self.cfg.max_gap_s:
                return None, n
            if seg > 0:
                j = self._sample_for(k)
                pim.integrateMeasurement(self.acc[j], self.gyro[j], seg)
                n += 1
            t = min(t1, t_next)
            k += 1
        return (pim if n else None), n

    # -- factors -----------------------------------------------------------------------------

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        t = pg.times[i]
        mode = self.cfg.orientation
        got = self._orientation_at(t) if mode != "none" else None
        if mode != "none" and got is None and self._orientations_seen:
            # a gap in an AHRS stream; a bare IMU that never reports one is no rejection (summary: orientations 0)
            self.rejections.add("no_orientation_near_keyframe", f"keyframe {i} t={t:.3f}")
        if got is not None:
            R_wb, sig = got
            if mode == "full":
                pg.add(gtsam.PoseRotationPrior3D(X(i), gtsam.Rot3(R_wb), noise.from_sigmas([sig] * 3)), "imu_orientation", t=t)
            else:
                b_up = gtsam.Unit3(R_wb.T @ np.array([0.0, 0.0, 1.0]))
                pg.add(gtsam.AttitudeFactorPose3(X(i), gtsam.Unit3(np.array([0.0, 0.0, 1.0])), noise.from_sigmas([sig, sig]), b_up),
                       "imu_attitude", t=t)
            if mode == "attitude_relative_yaw" and i > 0:
                prev = self._orientation_at(pg.times[i - 1])
                if prev is not None:
                    dR = gtsam.Rot3(prev[0].T @ R_wb)
                    s = np.sqrt(2.0) * sig
                    pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(dR, gtsam.Point3(0, 0, 0)),
                                                    noise.from_sigmas([s, s, s, _HUGE, _HUGE, _HUGE])), "imu_relative_rotation", t=t)
        if i == 0:
            if self.cfg.preintegration:
                pg.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(),
                                                     noise.from_sigmas(self._bias_prior_sigmas())),
                       "imu_prior")
            return
        t0 = pg.times[i - 1]
        if self._use_gyro_between():
            dR = self.gyro_rotation(t0, t)
            if dR is None:
                self.rejections.add("imu_gap_over_interval", f"keyframes {i - 1}->{i}")
            else:
                dt = t - t0
                s = max(1e-4, self.cfg.gyro_noise_density * np.sqrt(dt) + self.cfg.bias_prior_sigma_gyro * dt)
                pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(dR, gtsam.Point3(0, 0, 0)),
                                                noise.from_sigmas([s, s, s, _HUGE, _HUGE, _HUGE])), "imu_gyro", t=t)
        if self.cfg.preintegration:
            pim, n = self._preintegrate(t0, t, pg.values.atConstantBias(B(i - 1)))
            if pim is None:
                self.rejections.add("imu_gap_over_interval", f"keyframes {i - 1}->{i}")
                # keep the bias chain connected so the system stays determined
                pg.add(gtsam.BetweenFactorConstantBias(B(i - 1), B(i), gtsam.imuBias.ConstantBias(),
                                                       noise.from_sigmas(self._bias_prior_sigmas())),
                       "imu_bias")
                pg.add(gtsam.PriorFactorVector(V(i), pg.values.atVector(V(i)), noise.from_sigmas([10.0] * 3)), "imu_prior")
                return
            pg.add(gtsam.CombinedImuFactor(X(i - 1), V(i - 1), X(i), V(i), B(i - 1), B(i), pim), "imu_preintegrated", t=t, n=n)
