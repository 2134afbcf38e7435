"""Victoria Park's odometry error model: a heading drift-rate state per segment of keyframes.

The file's reader (odometry and tree sightings as messages) is ``graphloc.io.victoria_park``; this
module holds the factors the landmark benchmark adds for its drifting dead reckoning.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import gtsam
import numpy as np

from ..graph.pose_graph import X

if TYPE_CHECKING:  # pragma: no cover
    from ..io.victoria_park import VictoriaPark

__all__ = ["DriftModel", "biased_odometry_factor", "drift_walk_factor", "W"]


# -- odometry with a yaw-rate bias -------------------------------------------------------------------
#
# The file's odometry is dead reckoning from wheel speed and steering angle. Its per-step covariance
# (yaw sigma 2 mrad) is right for the step-to-step scatter but the errors are not white: the steering
# offset turns the car a few mrad per metre in one direction for hundreds of metres. A random walk of
# the file's sigma then claims ~20 mrad of heading uncertainty after 100 steps where the chained
# steps are off by ~180 mrad, so every gate built from the marginals is too small when the car comes
# back to old trees (low recall), and inflating the white noise instead lets the trees pull the
# heading anywhere (low precision). The standard remedy is a state for the systematic error: a
# heading drift rate beta (rad per metre driven), one value per segment of keyframes, a random walk
# between segments, estimated from the trees like a gyro bias is from GNSS.

W = gtsam.symbol_shorthand.W  # yaw drift rate (rad/m) of odometry segment s, a Vector1


def _ez_adjoint(C: gtsam.Pose3) -> np.ndarray:
    """d Logmap-argument / d beta for C = Yaw(-beta) * M, in C's right tangent: -Ad(C^-1) e_yaw."""
    return -C.inverse().AdjointMap()[:, 2]


def biased_odometry_factor(k1: int, k2: int, kb: int, step: np.ndarray, cov3: np.ndarray,
                           flat_sigma: float = 1e-3) -> gtsam.CustomFactor:
    """Between X(k1) and X(k2) with measured planar step (dx, dy, dyaw) whose true yaw is
    dyaw + beta * |(dx, dy)|, beta = W(kb). ``cov3`` is the file's covariance of (dx, dy, dyaw);
    roll, pitch and z (the graph is Pose3) get ``flat_sigma``.

    Error: Logmap((Z0 * Yaw(beta*ds))^-1 * X1^-1 X2) in Pose3 tangent order [rot, trans]."""
    dx, dy, dth = (float(v) for v in step)
    ds = float(np.hypot(dx, dy))
    Z0inv = gtsam.Pose3(gtsam.Rot3.Yaw(dth), gtsam.Point3(dx, dy, 0.0)).inverse()
    c = np.asarray(cov3, dtype=np.float64)
    cov6 = np.diag([flat_sigma ** 2, flat_sigma ** 2, c[2, 2], c[0, 0], c[1, 1], flat_sigma ** 2])
    cov6[3, 4] = cov6[4, 3] = c[0, 1]
    cov6[2, 3] = cov6[3, 2] = c[0, 2]
    cov6[2, 4] = cov6[4, 2] = c[1, 2]

    def err(this: gtsam.CustomFactor, values: gtsam.Values, H: Optional[list]) -> np.ndarray:
        x1, x2 = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
        beta = float(values.atVector(this.keys()[2])[0])
        H1 = np.zeros((6, 6), order="F")
        H2 = np.zeros((6, 6), order="F")
        D = x1.between(x2, H1, H2)
        C = gtsam.Pose3(gtsam.Rot3.Yaw(-beta * ds), gtsam.Point3(0, 0, 0)).compose(Z0inv.compose(D))
        HL = np.zeros((6, 6), order="F")
        e = gtsam.Pose3.Logmap(C, HL)
        if H is not None:
            H[0] = HL @ H1
            H[1] = HL @ H2
            H[2] = (HL @ _ez_adjoint(C) * ds).reshape(6, 1)
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov6), [X(k1), X(k2), W(kb)], err)


def drift_walk_factor(s: int, sigma: float) -> gtsam.CustomFactor:
    """W(s+1) - W(s) ~ N(0, sigma^2): the drift rate wanders slowly (tyre wear, load, road camber)."""

    def err(this: gtsam.CustomFactor, values: gtsam.Values, H: Optional[list]) -> np.ndarray:
        a, b = values.atVector(this.keys()[0]), values.atVector(this.keys()[1])
        if H is not None:
            H[0] = -np.eye(1)
            H[1] = np.eye(1)
        return np.asarray(b - a, dtype=np.float64).reshape(1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [W(s), W(s + 1)], err)


@dataclass
class DriftModel:
    """Yaw drift rate per ``segment`` keyframes: prior N(0, prior_sigma) on the first, random walk of
    ``walk_sigma_per_sqrt_m`` * sqrt(segment length in metres) between segments."""

    segment: int = 20
    prior_sigma: float = 0.01  # rad/m: 0.6 deg per metre, far above any calibrated car
    walk_sigma_per_sqrt_m: float = 3e-4

    def add_step(self, pg, vp: "VictoriaPark", i: int) -> None:
        """Factors for odometry step i-1 -> i (and the drift state it needs) into PoseGraph ``pg``."""
        s = (i - 1) // self.segment
        if not pg.values.exists(W(s)):
            pg.values.insert(W(s), np.zeros(1))
            if s == 0:
                pg.add(gtsam.PriorFactorVector(W(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, self.prior_sigma)),
                       "odom_drift")
            else:
                lo = (s - 1) * self.segment
                seg_m = float(np.hypot(vp.odometry[lo:lo + self.segment, 0], vp.odometry[lo:lo + self.segment, 1]).sum())
                pg.add(drift_walk_factor(s - 1, self.walk_sigma_per_sqrt_m * np.sqrt(max(seg_m, 1.0))), "odom_drift")
        pg.add(biased_odometry_factor(i - 1, i, s, vp.odometry[i - 1], vp.odometry_cov[i - 1]), "odom")
