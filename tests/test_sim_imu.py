"""Integrating the simulated IMU from a ground-truth state reproduces the ground truth over 1 s."""

import gtsam
import numpy as np
import pytest

from graphloc.config.sim import ImuConfig, RouteConfig, TerrainConfig, WheelConfig
from graphloc.sim.imu import simulate_imu
from graphloc.sim.route import Drive, PlannedPath
from graphloc.sim.terrain import Terrain
from graphloc.sim.wheel import simulate_wheel


@pytest.fixture(scope="module")
def drive():
    terrain = Terrain(TerrainConfig(relief_amplitude=2.0, relief_min_wavelength=30, relief_max_wavelength=90), seed=5)
    a = np.linspace(0, 2 * np.pi, 400)
    xy = np.column_stack([60 * np.cos(a) + 20 * np.cos(3 * a), 40 * np.sin(a)])
    return Drive(PlannedPath(xy, np.full(len(xy), 14.0)), RouteConfig(lane_offset=0.0, stop_prob=0.0), terrain.height)


def _preintegrate(imu, cfg, k0, k1, bias_acc, bias_gyro, sigmas=True):
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg.gravity)
    na = max(cfg.accel_noise_density, 1e-9) ** 2
    ng = max(cfg.gyro_noise_density, 1e-9) ** 2
    p.setAccelerometerCovariance(np.eye(3) * na)
    p.setGyroscopeCovariance(np.eye(3) * ng)
    p.setIntegrationCovariance(np.eye(3) * 1e-12)
    p.setBiasAccCovariance(np.eye(3) * max(cfg.accel_bias_rw, 1e-9) ** 2)
    p.setBiasOmegaCovariance(np.eye(3) * max(cfg.gyro_bias_rw, 1e-9) ** 2)
    pim = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias(bias_acc, bias_gyro))
    dt = 1.0 / cfg.rate_hz
    for k in range(k0, k1):
        pim.integrateMeasurement(imu.accel[k], imu.gyro[k], dt)
    return pim


@pytest.mark.parametrize("noisy", [False, True])
def test_preintegration_reproduces_ground_truth(drive, noisy):
    cfg = ImuConfig(mount={"xyz": (0.8, 0.3, 0.5), "rpy": (0.02, -0.03, 0.1)})
    if not noisy:
        cfg = cfg.noiseless()
    imu = simulate_imu(drive, cfg, np.random.default_rng(11))
    M = cfg.mount.matrix()
    worst = []
    for t0 in (5.0, 11.3, 17.7):
        k0 = int(round(t0 * cfg.rate_hz))
        k1 = k0 + int(cfg.rate_hz)  # 1 s
        P = drive.sensor_poses(imu.t[[k0, k1]], M)
        V = drive.sensor_velocity(imu.t[[k0, k1]], M)
        pim = _preintegrate(imu, cfg, k0, k1, imu.accel_bias[k0], imu.gyro_bias[k0])
        state = gtsam.NavState(gtsam.Rot3(P[0, :3, :3]), P[0, :3, 3], V[0])
        pred = pim.predict(state, gtsam.imuBias.ConstantBias(imu.accel_bias[k0], imu.gyro_bias[k0]))
        dp = np.linalg.norm(pred.position() - P[1, :3, 3])
        dR = np.linalg.norm(gtsam.Rot3.Logmap(pred.attitude().between(gtsam.Rot3(P[1, :3, :3]))))
        if not noisy:
            assert dp < 2e-3, dp  # 0.02 % of the 1 s distance: discretisation only
            assert dR < 1e-6, dR
        else:
            cov = pim.preintMeasCov()  # [rot, pos, vel, ...] 15x15
            sig_p = np.sqrt(np.trace(cov[3:6, 3:6]))
            sig_r = np.sqrt(np.trace(cov[0:3, 0:3]))
            assert dp < 4 * sig_p + 2e-3, (dp, sig_p)
            assert dR < 4 * sig_r + 1e-6, (dR, sig_r)
        worst.append(dp)
    assert drive.arc_length(np.array([11.3]))[1][0] > 3.0  # the car is really moving


def test_noise_statistics(drive):
    cfg = ImuConfig(accel_bias_rw=0.0, gyro_bias_rw=0.0)
    imu = simulate_imu(drive, cfg, np.random.default_rng(2))
    wa = imu.accel - imu.accel_true - imu.accel_bias
    wg = imu.gyro - imu.gyro_true - imu.gyro_bias
    sa = cfg.accel_noise_density * np.sqrt(cfg.rate_hz)
    sg = cfg.gyro_noise_density * np.sqrt(cfg.rate_hz)
    assert abs(wa.std() / sa - 1) < 0.05 and abs(wg.std() / sg - 1) < 0.05
    # the car starts from rest at full acceleration: |f| = sqrt(g^2 + a^2)
    a0 = RouteConfig().max_accel
    assert abs(np.linalg.norm(imu.accel_true[0]) - np.hypot(cfg.gravity, a0)) < 0.05


def test_wheel_scale_error(drive):
    cfg = WheelConfig(scale_error=0.03, speed_noise_sigma=0.0, slip_per_accel=0.0, slip_event_rate_hz=0.0)
    w = simulate_wheel(drive, cfg, np.random.default_rng(0))
    moving = w.speed_true > 1.0
    ratio = w.speed[moving] / w.speed_true[moving]
    assert np.allclose(ratio, 1.03, atol=1e-9)
    dist_true = np.sum(w.speed_true) / cfg.rate_hz
    dist_odo = np.sum(w.speed) / cfg.rate_hz
    assert abs(dist_odo / dist_true - 1.03) < 1e-3
