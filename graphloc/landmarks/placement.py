"""Where inside a keyframe step each detection was made, and the detection moved there.

Detections wait until the keyframe after their own time exists, then are moved into the frame of
the keyframe before it: a sweep spans a metre at racing speed, so the sweep stamp is not the
detection's time. The step between the two keyframes is the one the new keyframe's odometry factor
predicts at the latest calibration estimate (:meth:`StepPlacement.predict_step`), else a blend of
the estimate and the odometry (:meth:`StepPlacement.motion_after`); inside the step the detection
follows the raw odometry's own motion (a ``motion_many`` hint: braking and turning in are not
linear in time), rescaled to that step, else the step at the time fraction.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import gtsam
import numpy as np

from ..config.landmarks import LandmarkConfig
from ..core.rejections import Rejections
from ..graph.pose_graph import PoseGraph, X
from .observation import Obs

__all__ = ["StepPlacement", "MotionMany"]

# body(t0)_T_body(t) for each t of a sorted list (None where it cannot tell): the raw odometry
MotionMany = Callable[[float, Sequence[float]], list]

# Guards of the blend (:meth:`StepPlacement.motion_after`), which otherwise feeds the frontend's own
# estimate back into where its detections go, and can run away: from standstill the steps are a few
# cm and their ratio is the encoders' noise (track_created, no guard: the estimate metres off within
# the first second). Below BLEND_MIN_STEP_M the odometry's slip moves a detection by under 6 mm (6 % at 6 m/s^2),
# so the raw step is used; a blended step longer or shorter than the odometry's by more than a tyre's
# slip can be (MAX_SLIP_RATIO: the simulator's wheel spin over-reads by 15 %) is the estimate's error,
# not slip, and the raw step is used too.
BLEND_MIN_STEP_M = 0.1
MAX_SLIP_RATIO = 0.2


class StepPlacement:
    """The motion of each keyframe step, and detections carried by it to the keyframe before them."""

    def __init__(self, cfg: LandmarkConfig) -> None:
        self.cfg = cfg
        self.odom_rel: dict[int, gtsam.Pose3] = {}  # i -> X(i-1)^-1 X(i) as the driver seeded it (odometry)
        self.est_hist: dict[int, gtsam.Pose3] = {}  # k -> the frontend's estimate of X(k), the last few
        self.step: dict[int, gtsam.Pose3] = {}  # k -> X(k)^-1 X(k+1) as the odometry factor predicts it
        self._odo_f: dict[int, gtsam.NonlinearFactor] = {}  # i -> the odometry factor X(i-1) -> X(i)
        # the odometry factor's other variables (wheel calibration) at the latest estimate, and those of
        # the last factor used (the frontend reads them from its estimate when it solves)
        self.calibration: dict[int, np.ndarray] = {}
        self.calibration_keys: list[int] = []

    # -- what the step is ----------------------------------------------------------------------------
    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        """Keyframe i exists: remember the driver's prediction of its step (the odometry)."""
        if i > 0:
            self.odom_rel[i] = pg.pose(i - 1).between(pg.pose(i))

    def note_factor(self, tag: str, f: gtsam.NonlinearFactor, keys: list[int]) -> None:
        """Remember an odometry factor (``step_from_tag``) between consecutive keyframes that holds
        vector states such as the wheel calibration (what it can be evaluated at without poses).

        A factor between the two poses alone is the raw odometry step: its prediction carries the
        wheels' speed scale (1 %), slip (1 % per m/s^2) and track-width error (2 % of the turn) into
        every detection it moves, the same way at every braking point of every lap (ten small_track
        laps, white wheel noise, VLP-16: pose error 22.9 mm, 0.46 mm along-track per m/s of speed times
        m/s^2 of acceleration, the slip over the 46 ms a detection is moved on average). Such a step is
        left to :meth:`motion_after`'s blend, in which the slip cancels (11.9 mm)."""
        if not self.cfg.predict_step or tag != self.cfg.step_from_tag:
            return
        poses = sorted(gtsam.Symbol(k).index() for k in keys if chr(gtsam.Symbol(k).chr()) == "x")
        others = [k for k in keys if chr(gtsam.Symbol(k).chr()) != "x"]
        if (len(poses) == 2 and poses[1] == poses[0] + 1 and others
                and all(chr(gtsam.Symbol(k).chr()) in "sw" for k in others)):
            self._odo_f[poses[1]] = f

    def predict_step(self, pg: PoseGraph, i: int) -> bool:
        """The step X(i-1) -> X(i) that keyframe i's odometry factor predicts at the latest estimate of
        its calibration, for placing the detections made in between; whether there was one.

        Why: a detection made between two keyframes is carried to the first by the motion in between
        (up to a metre at racing speed). Every other estimate of that motion is worse: the raw
        odometry step is off by the slip (6 % at 6 m/s^2), and the previous estimated step, rescaled,
        carries the noise of two pose estimates (noise-free FSDS_Training, VLP-16: 13 mm sd at half a
        sweep, 25 mm at a whole one, against 4-6 mm of the detector itself). The factor's own
        prediction is the odometry with its calibrated speed scale, slip and yaw-rate scale. A
        between-type error at identity poses is Logmap(Z^-1), so Z = Expmap(-error): no solve.
        """
        f = self._odo_f.pop(i, None)
        if f is None:
            return False
        v = gtsam.Values()
        v.insert(X(i - 1), gtsam.Pose3())
        v.insert(X(i), gtsam.Pose3())
        for key in f.keys():
            if key in (X(i - 1), X(i)):
                continue
            sym = gtsam.Symbol(key)
            # a new calibration segment starts where the last one's estimate is (a random walk between them)
            c = self.calibration.get(key, self.calibration.get(gtsam.Symbol(chr(sym.chr()), max(sym.index(), 1) - 1).key()))
            if c is None:
                if not pg.values.exists(key):
                    return False
                c = np.asarray(pg.values.atVector(key), dtype=np.float64)
            v.insert(key, c)
        e = np.asarray(f.unwhitenedError(v), dtype=np.float64)
        if e.shape != (6,) or not np.all(np.isfinite(e)):
            return False
        self.step[i - 1] = gtsam.Pose3.Expmap(-e)
        self.calibration_keys = [k for k in f.keys() if k not in (X(i - 1), X(i))]
        return True

    def motion_after(self, pg: PoseGraph, k: int) -> gtsam.Pose3:
        """Body motion from keyframe k to k+1 for placing detections made in between: the odometry
        factor's prediction (:meth:`predict_step`) where there is one, else the blend below.

        The odometry's own step is wrong by its slip (6 % at 6 m/s^2 in the simulator: 5 cm over a
        sweep); the previous step of the estimate is right but one step old. Their blend: the
        estimated step, scaled by how much longer the odometry says this step is than the last one
        (slip is nearly the same in consecutive steps, so it cancels), with the odometry's rotation.
        """
        step = self.step.get(k)
        if step is not None:
            return step
        odo = self.odom_rel.get(k + 1)
        if odo is None:
            return pg.pose(k).between(pg.pose(k + 1))
        prev_odo = self.odom_rel.get(k)
        a, b = self.est_hist.get(k - 1), self.est_hist.get(k)
        if prev_odo is None or a is None or b is None:
            return odo
        est_prev = a.between(b)
        n_prev = float(np.linalg.norm(prev_odo.translation()))
        n_odo = float(np.linalg.norm(odo.translation()))
        if min(n_prev, n_odo) < BLEND_MIN_STEP_M:
            return odo
        t = est_prev.translation() * (n_odo / n_prev)
        if abs(float(np.linalg.norm(t)) / n_odo - 1.0) > MAX_SLIP_RATIO:
            return odo
        return gtsam.Pose3(odo.rotation(), t)

    def estimated(self, i: int, est: gtsam.Pose3) -> None:
        """The frontend's estimate of the newest pose X(i) (the blend's estimated step); older history goes."""
        self.est_hist[i] = est
        self.est_hist.pop(i - 3, None)
        self.odom_rel.pop(i - 3, None)

    def forget(self, i: int) -> None:
        """Keyframe i's detections are placed: the step before the last is no longer needed."""
        self.step.pop(i - 2, None)

    # -- inside the step -----------------------------------------------------------------------------
    def within_step(self, pg: PoseGraph, k: int, step: gtsam.Pose3, ts: list[float],
                    motion: Optional[MotionMany]) -> list[Optional[gtsam.Pose3]]:
        """body(t_k)_T_body(t) for each t of ``ts`` inside the step k -> k+1: the odometry's own motion
        (``motion``) up to t, its distance and turn rescaled to match ``step`` (None: no odometry, or t
        not after t_k).

        Why not ``step`` at the time fraction: at 6-8 m/s^2 of braking or acceleration the car is not
        halfway along a 0.1 s step at its midpoint but dt^2 a / 8 = 7.5-10 mm off, and entering a turn
        its heading is not half-turned either; both repeat at every braking point of every lap. Slip
        scales the odometry's distance and the track width its turn, not their shape within one step.
        """
        none: list[Optional[gtsam.Pose3]] = [None] * len(ts)
        if motion is None:
            return none
        t0, t1 = pg.times[k], pg.times[k + 1]
        inside = sorted(set(t for t in ts if t > t0))
        got = motion(t0, inside + [t1])  # one pass over the odometry for the whole sweep
        full = got[-1]
        if full is None:
            return none
        d_full = float(np.linalg.norm(full.translation()))
        a_full = float(np.linalg.norm(gtsam.Rot3.Logmap(full.rotation())))
        if d_full < 1e-3:
            return none
        s_t = float(np.linalg.norm(step.translation())) / d_full
        s_r = float(np.linalg.norm(gtsam.Rot3.Logmap(step.rotation()))) / a_full if a_full > 1e-6 else 1.0
        at = {t: None if part is None else gtsam.Pose3(gtsam.Rot3.Expmap(gtsam.Rot3.Logmap(part.rotation()) * s_r),
                                                       part.translation() * s_t)
              for t, part in zip(inside, got[:-1])}
        return [at.get(t) for t in ts]

    def place(self, pg: PoseGraph, k: int, obs: list[Obs], motion: Optional[MotionMany],
              rejections: Rejections) -> list[Obs]:
        """Keyframe k's detections moved into its body frame (in place: point, big-cone point,
        covariance, sensor origin and rotation); those further than ``max_keyframe_dt_s`` from both
        keyframes of their step are rejected. Returns the ones kept, in order."""
        if k + 1 < len(pg):
            rel = self.motion_after(pg, k)
            span = pg.times[k + 1] - pg.times[k]
        elif k > 0:
            rel = pg.pose(k - 1).between(pg.pose(k))
            span = pg.times[k] - pg.times[k - 1]
        else:
            rel, span = gtsam.Pose3(), 1.0
        xi = gtsam.Pose3.Logmap(rel)
        keep = []
        along = self.within_step(pg, k, rel, [o.t for o in obs], motion) if k + 1 < len(pg) else [None] * len(obs)
        for o, D in zip(obs, along):
            dt = o.t - pg.times[k]
            if min(abs(dt), abs(pg.times[min(k + 1, len(pg) - 1)] - o.t)) > self.cfg.max_keyframe_dt_s:
                rejections.add("far_from_keyframe", o.origin)
                continue
            if D is None:
                D = gtsam.Pose3.Expmap(xi * (dt / span)) if span > 0 else gtsam.Pose3()
            Rd = D.rotation().matrix()
            o.p = D.transformFrom(o.p)
            if o.p_big is not None:
                o.p_big = D.transformFrom(o.p_big)
            o.cov = Rd @ o.cov @ Rd.T
            if o.n:
                o.R_s, o.s0 = Rd @ o.R_s, D.transformFrom(o.s0)
            keep.append(o)
        return keep
