"""IMU measurements derived from the ground-truth motion, with a consumer MEMS noise model.

Sample k at time t_k stands for the interval [t_k, t_k + dt] (the convention of GTSAM's
preintegration): the angular rate is the exact rotation over the interval, ``Log(R_k^T R_k+1) / dt``,
and the specific force is ``R_mid^T (a_k - g)`` with ``a_k`` the mean acceleration over the interval,
``(v_k+1 - v_k) / dt``, and ``R_mid`` the attitude at mid-interval (the average of a force held in
the rotating sensor frame). Integrating noise-free samples therefore reproduces the ground truth up to
the curvature of the path inside one 5 ms interval. The IMU frame is ``world_T_body @ body_T_imu``,
so a lever arm adds its centripetal and tangential terms by construction, not by formula.

Noise: white noise of density ``n`` gives per-sample sigma ``n * sqrt(rate)``; biases start at a
seeded draw and random-walk with ``sigma_rw * sqrt(dt)`` per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..config.sim import ImuConfig

__all__ = ["ImuData", "simulate_imu"]


@dataclass
class ImuData:
    t: np.ndarray  # (N,) s from the start of the drive
    accel: np.ndarray  # (N, 3) measured specific force, m/s^2, IMU frame
    gyro: np.ndarray  # (N, 3) measured rate, rad/s, IMU frame
    accel_bias: np.ndarray  # (N, 3) true bias
    gyro_bias: np.ndarray  # (N, 3)
    accel_true: np.ndarray
    gyro_true: np.ndarray


def simulate_imu(drive, cfg: ImuConfig, rng: np.random.Generator, duration: float | None = None) -> ImuData:
    dt = 1.0 / cfg.rate_hz
    T = drive.duration if duration is None else duration
    t = np.arange(0.0, T, dt)
    tt = np.append(t, t[-1] + dt)
    M = cfg.mount.matrix()
    P = drive.sensor_poses(tt, M)
    V = drive.sensor_velocity(tt, M)
    R = P[:, :3, :3]
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    gyro = Rotation.from_matrix(dR).as_rotvec() / dt
    a = (V[1:] - V[:-1]) / dt
    g = np.array([0.0, 0.0, cfg.gravity])
    # a real accelerometer averages the specific force in its own (rotating) frame over the interval:
    # the mid-interval attitude makes that average second-order exact, as preintegration assumes
    R_mid = np.einsum("nij,njk->nik", R[:-1], Rotation.from_rotvec(0.5 * gyro * dt).as_matrix())
    acc = np.einsum("nji,nj->ni", R_mid, a + g)
    n = len(t)
    ba0 = rng.standard_normal(3) * cfg.accel_bias_sigma
    bg0 = rng.standard_normal(3) * cfg.gyro_bias_sigma
    ba = ba0 + np.cumsum(rng.standard_normal((n, 3)) * cfg.accel_bias_rw * np.sqrt(dt), axis=0)
    bg = bg0 + np.cumsum(rng.standard_normal((n, 3)) * cfg.gyro_bias_rw * np.sqrt(dt), axis=0)
    wa = rng.standard_normal((n, 3)) * cfg.accel_noise_density * np.sqrt(cfg.rate_hz)
    wg = rng.standard_normal((n, 3)) * cfg.gyro_noise_density * np.sqrt(cfg.rate_hz)
    return ImuData(t, acc + ba + wa, gyro + bg + wg, ba, bg, acc, gyro)
