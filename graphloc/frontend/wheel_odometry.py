"""Wheel odometry: relative motion between keyframes from body velocities or odometry poses.

Why both modes: robot_localization-style setups trust only the velocities (the controller's
integrated pose has its own drift and frame), while CARMEN logs carry only poses.
Noise grows with distance travelled and angle turned, as wheel slip does; roll and pitch are
left loose because wheels know nothing of tilt (the IMU's attitude factors fix them).
With ``calibration`` on, the systematic errors (speed scale, slip per acceleration, yaw-rate scale)
are states and the steps only carry the encoders' white noise (graphloc.frontend.wheel_calibration).
"""

from __future__ import annotations

import bisect
from typing import Optional, Sequence

import gtsam
import numpy as np

from ..config import WheelOdometryConfig
from ..graph import noise
from ..graph.pose_graph import PoseGraph, X
from ..types import Stamped, WheelOdometry
from .base import Frontend, FrontendContext, Hints
from .wheel_calibration import S, calibrated_odometry_factor
from .wheel_spin import SpinDetector

__all__ = ["WheelOdometryFrontend", "integrate_twist", "integrate_twist_to"]


_WV = np.array([3, 4, 5, 0, 1, 2])  # a twist [v, w] in GTSAM's tangent order [w, v]


def integrate_twist_to(times: list[float], twists: list[np.ndarray], t0: float, ends: Sequence[float],
                       linear: bool = False) -> list[gtsam.Pose3]:
    """body(t0)_T_body(t) for each t of the ascending ``ends``, in one pass over the stamps: the
    pieces up to a stamp are shared, so each end costs its last partial piece only (the landmark
    frontend asks for every detection of a sweep inside one keyframe step).

    Twists [v, w] are held constant from each stamp to the next, or (``linear``) interpolated linearly
    between stamps, each piece at its midpoint twist: the second-order rule for samples of the
    instantaneous velocity (holding them lags by half a sample period: 1.6 mrad of yaw over a 15 Hz
    step entering a curve at 2.4 rad/s^2)."""
    if not times:
        return [gtsam.Pose3() for _ in ends]

    def piece(k: int, a: float, b: float) -> gtsam.Pose3:
        tw = twists[k]
        if linear and k + 1 < len(times) and times[k + 1] > times[k]:
            f = min(1.0, max(0.0, (0.5 * (a + b) - times[k]) / (times[k + 1] - times[k])))
            tw = (1.0 - f) * twists[k] + f * twists[k + 1]
        return gtsam.Pose3.Expmap(tw[_WV] * (b - a))

    out = []
    T, t = gtsam.Pose3(), t0
    k = max(0, bisect.bisect_right(times, t0) - 1)
    for t1 in ends:
        if t1 <= t0:
            out.append(gtsam.Pose3())
            continue
        while k + 1 < len(times) and times[k + 1] <= t1:  # whole pieces up to the last stamp before t1
            if times[k + 1] > t:
                T = T.compose(piece(k, t, times[k + 1]))
                t = times[k + 1]
            k += 1
        out.append(T.compose(piece(k, t, t1)) if t1 > t else T)
    return out


def integrate_twist(times: list[float], twists: list[np.ndarray], t0: float, t1: float,
                    linear: bool = False) -> gtsam.Pose3:
    """body(t0)_T_body(t1): :func:`integrate_twist_to` for one end."""
    return integrate_twist_to(times, twists, t0, [t1], linear)[0]


class WheelOdometryFrontend(Frontend):
    kind = "odom"
    tag = "odom"
    consumes = ("forward_accel",)  # wheel slip follows the traction force the accelerometer sees (calibration)
    hint_rank = 10  # after the LiDAR's registration, before anything else

    def __init__(self, cfg: WheelOdometryConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.times: list[float] = []
        self.twists: list[np.ndarray] = []
        self.poses: list[gtsam.Pose3] = []
        if cfg.calibration and cfg.use != "twist":
            raise ValueError("wheel odometry calibration needs use='twist' (speeds give the step's acceleration)")
        ti = cfg.twist_integration
        self._linear = ti == "linear" or (ti == "auto" and cfg.calibration)
        self._seg_m: dict[int, float] = {}  # metres driven per calibration segment
        # mean forward acceleration over [t0, t1] from an accelerometer (the IMU frontend's forward_accel):
        # what makes the tyres slip; without it the step's acceleration comes from the speeds
        # wheel spin against the accelerometer (calibrated steps only: loose steps absorb a spin anyway)
        self.spin = SpinDetector(cfg.speed_noise_sigma, cfg.spin_accel_sigma, cfg.spin_gate_sigmas,
                                 cfg.spin_max_spell_s) if cfg.calibration and cfg.spin_detection else None
        self.spin_steps = 0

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
        return self.predict_many(t0, [t1])[0]

    def predict_many(self, t0: float, ends: Sequence[float]) -> list[Optional[gtsam.Pose3]]:
        """:meth:`predict` from t0 to each of the ascending ``ends`` (None where the odometry cannot tell)."""
        if not self.times or t0 < self.times[0] - self.cfg.max_gap_s:
            return [None] * len(ends)
        if self.cfg.use == "twist":
            known = []
            for t1 in ends:
                k = bisect.bisect_right(self.times, t1) - 1
                known.append(k >= 0 and t1 - self.times[k] <= self.cfg.max_gap_s)
            poses = integrate_twist_to(self.times, self.twists, t0, [t for t, ok in zip(ends, known) if ok], self._linear)
            it = iter(poses)
            return [next(it) if ok else None for ok in known]
        a = self._pose_at(t0)
        out: list[Optional[gtsam.Pose3]] = []
        for t1 in ends:
            b = self._pose_at(t1)
            out.append(None if a is None or b is None else a.between(b))
        return out

    def offers(self) -> Hints:
        return Hints(motion=self.predict, motion_many=self.predict_many)

    def dense_poses(self, pg: PoseGraph, values: gtsam.Values) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """world_T_body at each accepted message from the first keyframe on, each placed from the keyframe
        before it by this odometry's own motion; None when the messages are the keyframes already."""
        times = np.asarray(self.times, dtype=np.float64)
        kf_t = np.asarray(pg.times, dtype=np.float64)
        if len(times) == 0 or len(kf_t) == 0:
            return None
        times = times[times >= kf_t[0]]
        if len(times) == len(kf_t) and np.array_equal(times, kf_t):
            return None
        owner = np.searchsorted(kf_t, times, side="right") - 1  # the keyframe at or before each message
        out_t, out_p = [], []
        for k in np.unique(owner):
            sel = times[owner == k]
            base = values.atPose3(X(int(k)))
            on_kf = sel == kf_t[k]
            rel = iter(self.predict_many(float(kf_t[k]), [float(t) for t in sel[~on_kf]]) if (~on_kf).any() else [])
            for t, same in zip(sel, on_kf):
                d = None if same else next(rel)
                if same:
                    out_t.append(float(t))
                    out_p.append(base.matrix())
                elif d is not None:  # the odometry cannot tell across a gap: no pose there
                    out_t.append(float(t))
                    out_p.append(base.compose(d).matrix())
        return np.asarray(out_t), np.asarray(out_p).reshape(-1, 4, 4)

    def forget_before(self, t: float, i_keep: int) -> int:
        n = max(0, bisect.bisect_left(self.times, t) - 1)  # the sample before t still holds at t
        del self.times[:n]
        if self.twists:
            del self.twists[:n]
        if self.poses:
            del self.poses[:n]
        if self.spin is not None:
            self.spin.samples_dropped(n)
        return n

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
        if self.cfg.calibration:
            self._calibrated_step(pg, i, t0, t1, delta)
            return
        pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), delta, self._noise(delta)), self.tag, t=t1)

    # -- calibrated steps ----------------------------------------------------------------------
    def _speed_at(self, t: float) -> tuple[float, int]:
        """Mean forward speed of the samples within +- accel_window_s of t, and how many there were."""
        w = self.cfg.accel_window_s
        a, b = bisect.bisect_left(self.times, t - w), bisect.bisect_right(self.times, t + w)
        if b <= a:
            k = max(0, min(len(self.times) - 1, bisect.bisect_right(self.times, t) - 1))
            return float(self.twists[k][0]), 1
        return float(np.mean([tw[0] for tw in self.twists[a:b]])), b - a

    def _held(self, t0: float, t1: float) -> list[tuple[int, float, float]]:
        """(sample, start, end) of each held twist sample within [t0, t1], as integrate_twist holds them."""
        k = max(0, bisect.bisect_right(self.times, t0) - 1)
        out, t = [], t0
        while t < t1:
            t_next = self.times[k + 1] if k + 1 < len(self.times) else t1
            end = min(t1, t_next)
            if end > t:
                out.append((k, t, end))
            t = end
            if k + 1 >= len(self.times):
                break
            k += 1
        return out

    def _slip_distance(self, t0: float, t1: float, v0: float, v1: float) -> tuple[float, bool]:
        """integral of v * a dt over the step: the distance the slip adds, per unit of k.

        From the accelerometer when there is one (it sees a change of traction at once); else
        d(v^2/2) from the end speeds, which a jump of slip inside the step corrupts."""
        if self.hints.forward_accel is not None:
            q = 0.0
            for k, a, b in self._held(t0, t1):
                acc = self.hints.forward_accel(a, b)
                if acc is None:
                    break
                q += float(self.twists[k][0]) * acc * (b - a)
            else:
                return q, True
            self.rejections.add("no_accel_for_slip", f"{t0:.3f}..{t1:.3f}")
        return 0.5 * (v1 * v1 - v0 * v0), False

    def _sample_dt2(self, t0: float, t1: float) -> float:
        """Sum of the squared spans each held sample covers within [t0, t1]: white noise of one
        sample integrates to sigma * sqrt(this)."""
        return float(sum((b - a) ** 2 for _, a, b in self._held(t0, t1)))

    def _calibrated_noise(self, delta: gtsam.Pose3, t0: float, t1: float, v0: float, v1: float, n_w: int,
                          from_accel: bool, spin_m: float = 0.0):
        c = self.cfg
        dist = float(np.linalg.norm(delta.translation()))
        root = np.sqrt(self._sample_dt2(t0, t1))
        # forward: the encoders' white noise, and, without an accelerometer, the noise of the slip
        # term k * d(v^2/2) from the averaged end speeds (k at its prior sigma)
        s_q = 0.0 if from_accel else (c.calibration_prior_sigma[1] * np.hypot(v0, v1) * c.speed_noise_sigma
                                      / np.sqrt(max(n_w, 1)))
        s_fwd = max(c.calibrated_sigma_min_m, float(np.hypot(c.speed_noise_sigma * root, s_q)), spin_m)
        s_lat = max(c.calibrated_sigma_min_m, c.calibrated_lateral_per_m * dist)
        s_yaw = max(c.calibrated_sigma_min_rad, c.yaw_rate_noise_sigma * root)
        base = noise.from_sigmas([c.sigma_roll_pitch, c.sigma_roll_pitch, s_yaw, s_fwd, s_lat, s_lat])
        return noise.robust(base, c.calibration_robust, c.robust_k)

    def _spin_distance(self, t0: float, t1: float) -> float:
        """Metres the wheels over- or under-read within [t0, t1] by the accelerometer (0: none flagged):
        the step's forward sigma, so that the other sensors place the keyframe."""
        if self.spin is None or self.hints.forward_accel is None:
            return 0.0
        self.spin.feed(self.times, lambda k: self.twists[k][0], self.hints.forward_accel, t1)
        n, d = self.spin.excess_distance(t0, t1)
        self.spin.forget_before(t0)
        if n:
            self.spin_steps += 1
        return d

    def _calibrated_step(self, pg: PoseGraph, i: int, t0: float, t1: float, delta: gtsam.Pose3) -> None:
        c = self.cfg
        s = (i - 1) // c.calibration_segment
        dist = float(np.linalg.norm(delta.translation()))
        if not pg.values.exists(S(s)):
            pg.values.insert(S(s), np.zeros(3))
            if s == 0 or not pg.values.exists(S(s - 1)):
                pg.add(gtsam.PriorFactorVector(S(s), np.zeros(3), noise.from_sigmas(c.calibration_prior_sigma)),
                       self.tag + "_calibration", t=t1)
            else:
                seg = max(self._seg_m.get(s - 1, 0.0), 1.0)
                walk = np.asarray(c.calibration_walk_per_sqrt_m) * np.sqrt(seg)
                pg.add(gtsam.BetweenFactorVector(S(s - 1), S(s), np.zeros(3), noise.from_sigmas(walk)),
                       self.tag + "_calibration", t=t1)
        self._seg_m[s] = self._seg_m.get(s, 0.0) + dist
        v0, n0 = self._speed_at(t0)
        v1, n1 = self._speed_at(t1)
        q, from_accel = self._slip_distance(t0, t1, v0, v1)
        accel = q / dist if dist > 1e-3 else 0.0
        spin_m = self._spin_distance(t0, t1) if from_accel else 0.0
        model = self._calibrated_noise(delta, t0, t1, v0, v1, min(n0, n1), from_accel, spin_m)
        pg.add(calibrated_odometry_factor(i - 1, i, s, delta, accel, model), self.tag, t=t1)

    def summary(self) -> dict:
        out = super().summary()
        if self.spin is not None:
            out["wheel_spin"] = {"steps_loosened": self.spin_steps, "spells": self.spin.spells,
                                 "restarts": self.spin.restarts}
        return out
