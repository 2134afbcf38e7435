"""Tightly coupled GNSS factors: one gtsam.CustomFactor per epoch, its error the vector over satellites.

Why one factor per epoch: GTSAM calls a Python factor under the GIL, so a factor per satellite costs
a Python call per satellite per iteration; here the satellites of an epoch are one numpy evaluation.
Why the kernel is inside: GTSAM's robust noise models weight the whole error vector by its norm, so
one NLOS satellite would down-weight its whole epoch. Each row is instead whitened and mapped
through the kernel's square root (e' = sign(z) sqrt(2 rho(z)), Jacobian rho'(z)/e'), so that the
factor's cost is exactly the sum of per-satellite M-estimator costs under Gauss-Newton.

Models (ENU at the run's datum, satellite positions already rotated into the reception frame):

* pseudorange  rho_i = |s_i - a| + b_g(i),  a = t + R l  (pose X, lever arm l in the body frame),
  b_g one clock-bias variable (metres) per clock group (constellation, or constellation:band);
* range rate   rr_i = -u_i . (v_s,i - v) + d,  u_i = (a - s_i)/|a - s_i|, v the world velocity,
  d the receiver clock drift (m/s); the lever arm's rotation-induced velocity is neglected;
* clock        b_k+1 - b_k - dt (d_k + d_k+1)/2,  and d_k+1 - d_k, random walks (BetweenFactorVector);
* motion       t_k+1 - t_k - dt (v_k + v_k+1)/2 (constant velocity, where nothing else gives velocity).
"""

from __future__ import annotations

from typing import Sequence

import gtsam
import numpy as np

from ..lines.factor import robust_residual

__all__ = ["kernel_sqrt", "pseudorange_factor", "range_rate_factor", "clock_factor", "cv_position_factor",
           "pseudorange_error"]

def kernel_sqrt(z: np.ndarray, kernel: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Robustified whitened residual and its derivative d e'/d z, per row (the line factor's per-residual kernel)."""
    return robust_residual(z, kernel, k)

def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])

def pseudorange_error(pose: gtsam.Pose3, biases: np.ndarray, sat: np.ndarray, rho: np.ndarray, col: np.ndarray,
                      lever: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unwhitened residual (predicted - measured) per row, its pose Jacobian (N x 6) and unit vectors."""
    Rm = pose.rotation().matrix()
    a = pose.translation() + Rm @ lever
    d = a - sat
    r = np.linalg.norm(d, axis=1)
    u = d / r[:, None]
    err = r + biases[col] - rho
    uR = u @ Rm
    H = np.hstack([-uR @ _skew(lever), uR])  # d a / d rot = -R [l]x, d a / d trans = R
    return err, H, u

def pseudorange_factor(pose_key: int, bias_keys: Sequence[int], sat_enu: np.ndarray, rho: np.ndarray,
                       sigma: np.ndarray, col: np.ndarray, lever: np.ndarray, kernel: str = "huber",
                       k: float = 1.5) -> gtsam.CustomFactor:
    """All satellites of one epoch: error rows e'(z_i), z_i = (|s_i - a| + b_col(i) - rho_i) / sigma_i."""
    sat = np.ascontiguousarray(sat_enu, dtype=np.float64)
    rho = np.asarray(rho, dtype=np.float64)
    w = 1.0 / np.asarray(sigma, dtype=np.float64)
    col = np.asarray(col, dtype=np.int64)
    lever = np.asarray(lever, dtype=np.float64)
    nb = len(bias_keys)
    onehot = np.zeros((len(rho), nb))
    onehot[np.arange(len(rho)), col] = 1.0

    def fn(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose3(pose_key)
        b = np.array([values.atVector(kk)[0] for kk in bias_keys])
        err, Hp, _ = pseudorange_error(pose, b, sat, rho, col, lever)
        e, de = kernel_sqrt(err * w, kernel, k)
        if H is not None:
            s = (de * w)[:, None]
            H[0] = s * Hp
            for j in range(nb):
                H[1 + j] = s * onehot[:, j : j + 1]
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(rho)), [pose_key, *bias_keys], fn)

def range_rate_factor(pose_key: int, vel_key: int, drift_key: int, sat_enu: np.ndarray, sat_vel_enu: np.ndarray,
                      rr: np.ndarray, sigma: np.ndarray, lever: np.ndarray, kernel: str = "huber",
                      k: float = 1.5) -> gtsam.CustomFactor:
    """All Doppler rows of one epoch: e'(z_i), z_i = (-u_i . (v_s,i - v) + d - rr_i) / sigma_i."""
    sat = np.ascontiguousarray(sat_enu, dtype=np.float64)
    vs = np.ascontiguousarray(sat_vel_enu, dtype=np.float64)
    rr = np.asarray(rr, dtype=np.float64)
    w = 1.0 / np.asarray(sigma, dtype=np.float64)
    lever = np.asarray(lever, dtype=np.float64)

    def fn(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose3(pose_key)
        v = values.atVector(vel_key)
        dr = values.atVector(drift_key)[0]
        Rm = pose.rotation().matrix()
        a = pose.translation() + Rm @ lever
        dvec = a - sat
        r = np.linalg.norm(dvec, axis=1)
        u = dvec / r[:, None]
        dv = vs - v
        err = -np.einsum("ij,ij->i", u, dv) + dr - rr
        e, de = kernel_sqrt(err * w, kernel, k)
        if H is not None:
            s = (de * w)[:, None]
            # d err / d a = -(dv^T (I - u u^T)) / r
            g = -(dv - u * np.einsum("ij,ij->i", u, dv)[:, None]) / r[:, None]
            gR = g @ Rm
            H[0] = s * np.hstack([-gR @ _skew(lever), gR])
            H[1] = s * u
            H[2] = s * np.ones((len(rr), 1))
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(rr)), [pose_key, vel_key, drift_key], fn)

def clock_factor(b0: int, b1: int, d0: int, d1: int, dt: float, sigma_m: float) -> gtsam.CustomFactor:
    """Clock bias random walk around the mean drift: b1 - b0 - dt (d0 + d1) / 2."""
    J = np.array([[-1.0]]), np.array([[1.0]]), np.array([[-0.5 * dt]]), np.array([[-0.5 * dt]])

    def fn(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        x = [values.atVector(kk)[0] for kk in (b0, b1, d0, d1)]
        if H is not None:
            for i in range(4):
                H[i] = J[i]
        return np.array([x[1] - x[0] - 0.5 * dt * (x[2] + x[3])])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma_m), [b0, b1, d0, d1], fn)

def cv_position_factor(x0: int, x1: int, v0: int, v1: int, dt: float, sigma_m: float) -> gtsam.CustomFactor:
    """Constant velocity between epochs: t1 - t0 - dt (v0 + v1) / 2 (positions in the world frame)."""

    def fn(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        p0, p1 = values.atPose3(x0), values.atPose3(x1)
        va, vb = values.atVector(v0), values.atVector(v1)
        if H is not None:
            H[0] = np.hstack([np.zeros((3, 3)), -p0.rotation().matrix()])
            H[1] = np.hstack([np.zeros((3, 3)), p1.rotation().matrix()])
            H[2] = -0.5 * dt * np.eye(3)
            H[3] = -0.5 * dt * np.eye(3)
        return p1.translation() - p0.translation() - 0.5 * dt * (va + vb)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma_m), [x0, x1, v0, v1], fn)
