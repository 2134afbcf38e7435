"""Wheel odometry: forward speed and yaw rate as wheel encoders give them, and their dead reckoning.

Errors a real car has: a speed scale error (tyre radius), a yaw-rate scale error (effective track
width), white noise, slip proportional to the longitudinal acceleration (spin when accelerating,
under-read when braking) and seeded wheel-spin events. The pose is the planar integral of the
measured speed and yaw rate in the ``odom`` frame, so it drifts as real wheel odometry does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config.sim import WheelConfig

__all__ = ["WheelData", "simulate_wheel"]


@dataclass
class WheelData:
    t: np.ndarray
    speed: np.ndarray  # measured forward speed, m/s
    yaw_rate: np.ndarray  # measured, rad/s
    pose_xyyaw: np.ndarray  # (N, 3) dead-reckoned in the odom frame
    speed_true: np.ndarray
    slipping: np.ndarray  # bool, a spin event is active


def simulate_wheel(drive, cfg: WheelConfig, rng: np.random.Generator) -> WheelData:
    dt = 1.0 / cfg.rate_hz
    t = np.arange(0.0, drive.duration, dt)
    _, sdot, sddot = drive.arc_length(t)
    # body yaw rate from the heading of the ground truth (central difference of a C2 function)
    h = 1e-3
    P1, P0 = drive.poses(t + h), drive.poses(t - h)
    yaw1 = np.arctan2(P1[:, 1, 0], P1[:, 0, 0])
    yaw0 = np.arctan2(P0[:, 1, 0], P0[:, 0, 0])
    wz = np.angle(np.exp(1j * (yaw1 - yaw0))) / (2 * h)
    wz[(t - h) < 0] = 0.0
    n = len(t)
    slip = cfg.slip_per_accel * sddot
    events = np.zeros(n, bool)
    n_ev = rng.poisson(cfg.slip_event_rate_hz * drive.duration)
    for t0 in rng.uniform(0, drive.duration, n_ev):
        events |= (t >= t0) & (t < t0 + cfg.slip_event_duration_s)
    slip = slip + np.where(events & (sdot > 0.5), cfg.slip_event_ratio, 0.0)
    v = sdot * (1 + cfg.scale_error) * (1 + slip) + rng.standard_normal(n) * cfg.speed_noise_sigma
    v = np.where(sdot < 1e-3, 0.0, v)  # encoders read zero at standstill
    w = wz * (1 + cfg.yaw_rate_scale_error) + rng.standard_normal(n) * cfg.yaw_rate_noise_sigma
    w = np.where(sdot < 1e-3, 0.0, w)
    yaw = np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(yaw[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(yaw[:-1]) * dt)])
    return WheelData(t, v, w, np.column_stack([x, y, yaw]), sdot, events)
