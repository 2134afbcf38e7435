"""Wheel odometry with its systematic errors as states: speed scale, slip per acceleration, yaw-rate scale.

Why: a car's wheel odometry is wrong mostly by slowly varying factors, not by white noise. The
tyre's rolling radius sets a speed scale (+-1-2 %), the tyre's longitudinal slip stiffness makes the
wheels over-read while accelerating and under-read while braking (slip ratio proportional to the
traction force, so to the acceleration, in the tyre's linear region: ~1 % per m/s^2), and the
effective track width sets a yaw-rate scale. Modelled as white noise per metre, the steps must be
loose enough to cover 8 % of slip, and then the landmarks' own noise (a few cm per detection) shows
in every keyframe. With the factors as states the steps can be as tight as the encoders' white
noise, and the landmarks estimate the factors instead (like a gyro bias from GNSS).

State ``S(s)`` = (speed scale error ``c_v``, slip per acceleration ``k`` in 1/(m/s^2), yaw-rate
scale error ``c_w``) per segment of keyframes, a random walk between segments. The wheels read
``v (1 + c_v) (1 + k a)`` and ``w (1 + c_w)`` (the slip ratio is the relative over-read), so the true
step is the measured twist divided: rotation by ``1 + c_w``, translation by ``(1 + c_v)(1 + k a)``,
with ``a`` the step's mean acceleration weighted by the distance, integral(v a dt) / d (from the
accelerometer, or (v1^2 - v0^2) / (2 d)). Divided, not multiplied by ``1 - c_v - k a``: at the
track's 8 m/s^2 of braking k a is 8 %, and the first-order form leaves (k a)^2 = 0.64 % of every
braking metre to the landmarks, which bends the map.
"""

from __future__ import annotations

from typing import Optional

import gtsam
import numpy as np

from ..graph.pose_graph import X

__all__ = ["S", "calibrated_odometry_factor", "scale_jacobian"]

S = gtsam.symbol_shorthand.S  # wheel calibration (c_v, k_slip, c_w) of keyframe segment s, a Vector3


def _scales(accel: float, c: np.ndarray) -> tuple[float, float]:
    """(rotation, translation) factors that turn a measured twist into the true one."""
    return 1.0 / (1.0 + c[2]), 1.0 / ((1.0 + c[0]) * (1.0 + c[1] * accel))


def scale_jacobian(xi: np.ndarray, accel: float, c: np.ndarray) -> np.ndarray:
    """d(corrected twist)/d(c_v, k, c_w) at ``c``: 6x3, twist in GTSAM's [rot, trans] order."""
    s_r, s_t = _scales(accel, c)
    J = np.zeros((6, 3))
    J[3:, 0] = -xi[3:] * s_t / (1.0 + c[0])
    J[3:, 1] = -xi[3:] * s_t * accel / (1.0 + c[1] * accel)
    J[:3, 2] = -xi[:3] * s_r / (1.0 + c[2])
    return J


def corrected_twist(xi: np.ndarray, accel: float, c: np.ndarray) -> np.ndarray:
    """The measured step's twist with the calibration ``c`` = (c_v, k, c_w) taken out."""
    s_r, s_t = _scales(accel, c)
    out = np.array(xi, dtype=np.float64)
    out[:3] *= s_r
    out[3:] *= s_t
    return out


def calibrated_odometry_factor(k1: int, k2: int, ks: int, delta: gtsam.Pose3, accel: float,
                               model: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Between X(k1) and X(k2) from the measured step ``delta`` corrected by S(ks).

    Error: Logmap(Expmap(xi')^-1 * X1^-1 X2), xi' = corrected_twist(Logmap(delta)), in Pose3
    tangent order [rot, trans] (the order of BetweenFactorPose3, so the same noise model applies).
    """
    xi = np.asarray(gtsam.Pose3.Logmap(delta), dtype=np.float64)

    def err(this: gtsam.CustomFactor, values: gtsam.Values, H: Optional[list]) -> np.ndarray:
        keys = this.keys()
        x1, x2 = values.atPose3(keys[0]), values.atPose3(keys[1])
        c = np.asarray(values.atVector(keys[2]), dtype=np.float64)
        H1 = np.zeros((6, 6), order="F")
        H2 = np.zeros((6, 6), order="F")
        D = x1.between(x2, H1, H2)
        HZ = np.zeros((6, 6), order="F")
        Z = gtsam.Pose3.Expmap(corrected_twist(xi, accel, c), HZ)
        HZb = np.zeros((6, 6), order="F")
        HDb = np.zeros((6, 6), order="F")
        C = Z.between(D, HZb, HDb)
        HL = np.zeros((6, 6), order="F")
        e = gtsam.Pose3.Logmap(C, HL)
        if H is not None:
            H[0] = HL @ HDb @ H1
            H[1] = HL @ HDb @ H2
            H[2] = HL @ HZb @ HZ @ scale_jacobian(xi, accel, c)
        return e

    return gtsam.CustomFactor(model, [X(k1), X(k2), S(ks)], err)
