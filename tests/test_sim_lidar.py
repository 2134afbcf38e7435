"""LiDAR sweeps lie on the world's surfaces within the configured noise, with real motion distortion."""

import numpy as np
import pytest

from graphloc.config.sim import RouteConfig, TerrainConfig, lidar_preset
from graphloc.sim.lidar import LidarModel
from graphloc.sim.meshes import Mesh, box, material
from graphloc.sim.route import Drive, PlannedPath
from graphloc.sim.terrain import Terrain
from graphloc.sim.world import World


@pytest.fixture(scope="module")
def scene():
    terrain = Terrain(TerrainConfig(relief_amplitude=0.8, relief_min_wavelength=40, relief_max_wavelength=150,
                                    resolution=1.0), seed=3)
    xs = np.linspace(0, 120, 241)
    path = PlannedPath(np.column_stack([xs, 8 * np.sin(xs / 25.0)]), np.full(len(xs), 12.0))
    drive = Drive(path, RouteConfig(lane_offset=0.0, stop_prob=0.0, smoothing=1.0), terrain.height)
    parts = [terrain.mesh((-40, -50, 160, 50), None, obj=0)]
    for i, x in enumerate(range(0, 130, 20)):
        for side in (-1, 1):
            z = float(terrain.height(np.array([[x, side * 18.0]]))[0]) - 1
            parts.append(box(np.array([x, side * 18.0, z]), (12.0, 8.0, 15.0), 0.1 * i, material("facade"), 1 + i))
    return World(Mesh.concat(parts)), drive


def _world_points(sw, model, drive, M):
    T = drive.sensor_poses(sw.stamp + sw.t_offset, M)
    return np.einsum("nij,nj->ni", T[:, :3, :3], sw.points) + T[:, :3, 3]


def test_noise_free_hits_lie_on_mesh(scene):
    world, drive = scene
    cfg = lidar_preset("vlp16", range_noise_sigma=0.0, dropout_prob=0.0, columns=900)
    m = LidarModel(cfg)
    M = cfg.mount.matrix()
    sw = m.sweep(world, lambda t: drive.sensor_poses(t, M), 4.0, np.random.default_rng(0), noise=True)
    assert len(sw.points) > 5000
    d = world.distance(_world_points(sw, m, drive, M))
    assert np.max(d) < 1e-3, np.max(d)


def test_range_noise_matches_sigma(scene):
    world, drive = scene
    sigma = 0.03
    cfg = lidar_preset("hdl64", range_noise_sigma=sigma, columns=512)
    m = LidarModel(cfg)
    M = cfg.mount.matrix()
    sw = m.sweep(world, lambda t: drive.sensor_poses(t, M), 2.0, np.random.default_rng(1))
    resid = np.linalg.norm(sw.points, axis=1) - sw.true_range
    assert len(resid) > 20000
    assert abs(np.std(resid) / sigma - 1) < 0.2
    assert abs(np.mean(resid)) < 0.1 * sigma
    # and the truth it is compared with is a second, independent cast along the same rays
    T = drive.sensor_poses(sw.stamp + sw.t_offset, M)
    u = sw.points / np.linalg.norm(sw.points, axis=1, keepdims=True)
    again = world.cast(T[:, :3, 3], np.einsum("nij,nj->ni", T[:, :3, :3], u)).t
    assert np.max(np.abs(again - sw.true_range)) < 1e-3


def test_motion_distortion_is_real(scene):
    """Each column is cast from its own pose: mapping all points with the sweep-start pose is wrong
    by about speed x sweep time, mapping each with its own time is exact."""
    world, drive = scene
    cfg = lidar_preset("vlp16", range_noise_sigma=0.0, dropout_prob=0.0, columns=900)
    m = LidarModel(cfg)
    M = cfg.mount.matrix()
    t0 = 6.0
    sw = m.sweep(world, lambda t: drive.sensor_poses(t, M), t0, np.random.default_rng(0))
    T0 = drive.sensor_poses(np.array([t0]), M)[0]
    rigid = sw.points @ T0[:3, :3].T + T0[:3, 3]
    own = _world_points(sw, m, drive, M)
    late = sw.t_offset > 0.09
    shift = np.linalg.norm(rigid[late] - own[late], axis=1)
    speed = drive.arc_length(np.array([t0 + 0.095]))[1][0]
    assert speed > 3.0
    assert abs(np.median(shift) - speed * 0.095) < 0.25 * speed * 0.095
    assert np.max(world.distance(own)) < 1e-3


def test_intensity_follows_material(scene):
    world, drive = scene
    cfg = lidar_preset("vlp16", columns=900, intensity_noise_sigma=0.0)
    m = LidarModel(cfg)
    M = cfg.mount.matrix()
    sw = m.sweep(world, lambda t: drive.sensor_poses(t, M), 3.0, np.random.default_rng(0))
    asphalt = sw.intensity[sw.material == material("asphalt")]
    concrete = sw.intensity[sw.material == material("concrete")]
    facade = sw.intensity[sw.material == material("facade")]
    assert len(facade) > 1000 and len(concrete) > 1000
    assert np.median(facade) > np.median(concrete) * 0.9 > 0
    assert len(asphalt) == 0  # no streets in this world: all ground is concrete
    assert np.all((sw.intensity >= 0) & (sw.intensity <= 255))


def test_planar_preset():
    cfg = lidar_preset("rplidar-a2")
    m = LidarModel(cfg)
    assert m.rays_per_sweep == 533 and cfg.rate_hz == 15.0 and cfg.planar
    assert np.allclose(m.dirs[:, 0, 2], 0.0)
