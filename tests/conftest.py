"""Shared fixtures: where the real public data lives, and small generated trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data"
REAL_DATA = BUNDLED / "real"  # copies of the public logs the tests check against (data/SOURCES.md)


@pytest.fixture(scope="session")
def real_data() -> Path:
    return REAL_DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The older name of `real_data`."""
    return REAL_DATA


def make_drive(n: int = 400, seed: int = 0, dt: float = 0.1, speed: float = 8.0):
    """A smooth 3D drive (curving, gentle hills) and a noisy, drifting copy of it."""
    from scipy.spatial.transform import Rotation

    from graphloc.types import Trajectory

    rng = np.random.default_rng(seed)
    t = 1000.0 + dt * np.arange(n)
    yaw = 0.3 * np.sin(t / 9.0) + 0.002 * np.arange(n)
    pitch = 0.02 * np.sin(t / 5.0)
    xy = np.cumsum(speed * dt * np.column_stack([np.cos(yaw), np.sin(yaw)]), axis=0)
    z = 2.0 * np.sin(t / 20.0)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("zyx", np.column_stack([yaw, pitch, np.zeros(n)])).as_matrix()
    poses[:, :3, 3] = np.column_stack([xy, z])
    gt = Trajectory(t, poses)
    noisy = poses.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.3, (n, 3)) + np.linspace(0, 1, n)[:, None] * np.array([3.0, -2.0, 0.5])
    noisy[:, :3, :3] = noisy[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))).as_matrix()
    return gt, Trajectory(t, noisy)


def bavaria_drive(out: Path, length: float, columns: int = 450):
    """A short simulated drive (VLP-16 at ``columns``, 10 Hz; IMU 100 Hz; canyon GNSS 5 Hz) through data/sim/bavaria_small.osm."""
    from graphloc.config.sim import ImuConfig, RouteConfig, UrbanSimConfig, lidar_preset
    from graphloc.sim.urban import simulate_urban

    cfg = UrbanSimConfig(route=RouteConfig(length=length), lidar=lidar_preset("vlp16", columns=columns),
                         imu=ImuConfig(rate_hz=100.0))
    return simulate_urban(out, osm=REPO / "data" / "sim" / "bavaria_small.osm", config=cfg)


def sim_urban_config():
    """The default config with the urban simulator's own mounts (LiDAR, IMU, GNSS antenna) and IMU preintegration."""
    from graphloc.config import GraphlocConfig

    cfg = GraphlocConfig()
    cfg.sensors.lidar.extrinsic.xyz = (0.0, 0.0, 1.9)
    cfg.sensors.imu.extrinsic.xyz = (0.8, 0.2, 0.6)
    cfg.sensors.imu.orientation = "none"
    cfg.sensors.imu.preintegration = True
    cfg.sensors.gnss.lever_arm = (0.3, 0.0, 1.7)
    return cfg


SMALL_TRACK = REPO / "data" / "sim" / "small_track.csv"


def track_laps(out: Path, laps: int):
    """Laps of the bundled small_track layout: the 2D RPLidar-class scanner and wheel odometry, no 3D LiDAR or camera."""
    from graphloc.config.sim import CameraConfig, ImuConfig, TrackSimConfig
    from graphloc.sim.track import simulate_track

    cfg = TrackSimConfig(laps=laps, lidar_3d=None, camera=CameraConfig(enabled=False), imu=ImuConfig(rate_hz=50.0))
    return simulate_track(out, SMALL_TRACK, cfg)


@pytest.fixture(scope="session")
def two_laps(tmp_path_factory):
    """Two laps of small_track (shared: the online and the batch cone SLAM tests both drive them)."""
    return track_laps(tmp_path_factory.mktemp("two_laps") / "sim", 2)
