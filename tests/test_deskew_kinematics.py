"""Deskew sign and frame conventions against exact kinematics: the pose graph's twist, the simulator's skew.

A wall swept by a sensor that drives and turns while it spins: every return is expressed in the
sensor frame of its own instant (exact SE(3) motion, lever arm and mount rotation included), the
twist comes from two keyframe poses through ``sensor_twist`` as the frontends take it, and
``deskew_points`` must put the returns back where the sensor at the keyframe time sees them; the
negated twist (the wrong sign) must not.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphloc.frontend.sweep import sensor_twist
from graphloc.graph.pose_graph import PoseGraph
from graphloc.lines.virtual_scan import deskew_points

XI_BODY = np.array([0.02, 0.05, 0.5, 10.0, 0.3, 0.1])  # [omega rad/s, v m/s] in the body frame
BODY_T_SENSOR = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.02, -0.01), np.array([1.2, 0.1, 1.9]))
T0 = 100.0  # keyframe time = the sweep's end, as KISS-ICP keys a deskewed sweep
WORLD_T_BODY0 = gtsam.Pose3(gtsam.Rot3.Yaw(0.7), np.array([5.0, -3.0, 0.2]))


def _body(t: float) -> gtsam.Pose3:
    return WORLD_T_BODY0.compose(gtsam.Pose3.Expmap(XI_BODY * (t - T0)))


def _sensor_poses(t: np.ndarray) -> np.ndarray:
    """world_T_sensor (N, 4, 4) at times t under the constant body twist."""
    return np.stack([_body(float(ti)).compose(BODY_T_SENSOR).matrix() for ti in np.atleast_1d(t)])


def _graph_twist() -> np.ndarray:
    pg = PoseGraph()
    pg.add_keyframe(T0 - 0.1, _body(T0 - 0.1))
    pg.add_keyframe(T0, _body(T0))
    tw = sensor_twist(pg, 1, BODY_T_SENSOR, 0.5)
    assert tw is not None
    return tw


def _line_rms(xy: np.ndarray) -> float:
    c = xy - xy.mean(axis=0)
    return float(np.sqrt(np.linalg.eigvalsh(c.T @ c / len(c))[0]))


def test_sensor_twist_is_the_sensor_frame_motion():
    # Exp(twist dt) carries the sensor frame at T0 - 0.1 onto the one at T0: the same motion, not its inverse
    tw = _graph_twist()
    a, b = _sensor_poses(np.array([T0 - 0.1, T0]))
    np.testing.assert_allclose(gtsam.Pose3.Expmap(tw * 0.1).matrix(), np.linalg.inv(a) @ b, atol=1e-9)


def test_deskew_straightens_a_wall_swept_while_driving_and_turning():
    # a facade 20 m ahead of the sensor at T0, 30 m long, 4 heights; one sweep of 0.1 s ending at T0,
    # each point taken at a time that grows with its azimuth (a spinning sensor), in its own sensor frame
    ref = _sensor_poses(np.array([T0]))[0]
    ys, zs = np.linspace(-15.0, 15.0, 600), np.array([2.0, 4.0, 6.0, 8.0])
    wall_s = np.column_stack([np.full(ys.size * zs.size, 20.0), np.repeat(ys, zs.size), np.tile(zs, ys.size)])
    wall_w = wall_s @ ref[:3, :3].T + ref[:3, 3]
    az = np.arctan2(wall_s[:, 1], wall_s[:, 0])
    t = T0 - 0.1 + 0.1 * (np.pi - az) / (2 * np.pi)  # clockwise from behind, as an Ouster spins
    S = _sensor_poses(t)
    meas = np.einsum("nji,nj->ni", S[:, :3, :3], wall_w - S[:, :3, 3])  # inv(world_T_sensor(t)) @ wall
    tw = _graph_twist()
    fixed = deskew_points(meas, t, T0, tw)
    wrong = deskew_points(meas, t, T0, -tw)
    err = np.linalg.norm(fixed - wall_s, axis=1)
    assert np.linalg.norm(meas - wall_s, axis=1).max() > 0.5  # the skew is real: half a metre and more
    assert err.max() < 1e-3  # exact SE(3) motion: the first-order rule is 8 mm off here (4 cm at 20 m a sweep back)
    assert np.linalg.norm(wrong - wall_s, axis=1).max() > 1.0
    for z in zs:
        row = np.isclose(wall_s[:, 2], z)
        assert _line_rms(fixed[row, :2]) < 0.01
        assert _line_rms(wrong[row, :2]) > 0.03  # bent, and 1-2 m off


def test_deskew_undoes_the_simulated_lidar_skew():
    # graphloc/sim/lidar.py casts every column from the sensor pose at its own time: deskewing with the
    # graph's twist to the sweep's end must give the points the sensor sees from its pose at that time
    pytest.importorskip("open3d", reason="the simulator's ray caster (Embree)")
    from graphloc.config.sim import lidar_preset
    from graphloc.sim.lidar import LidarModel
    from graphloc.sim.meshes import Mesh, box, material
    from graphloc.sim.world import World

    cfg = lidar_preset("vlp16", range_noise_sigma=0.0, dropout_prob=0.0, columns=900)
    model = LidarModel(cfg)
    ref = _sensor_poses(np.array([T0]))[0]
    parts = []
    for k, (x, y) in enumerate(((25.0, 0.0), (0.0, 18.0), (-20.0, -12.0))):  # boxes around the sensor at T0
        c = ref[:3, :3] @ np.array([x, y, -1.5]) + ref[:3, 3]
        parts.append(box(c, (8.0, 8.0, 12.0), 0.2 * k, material("facade"), 1 + k))
    world = World(Mesh.concat(parts))
    sw = model.sweep(world, _sensor_poses, T0 - model.period, np.random.default_rng(0), noise=False)
    t = sw.stamp + sw.t_offset
    assert len(t) > 1000
    S = _sensor_poses(t)
    truth_w = np.einsum("nij,nj->ni", S[:, :3, :3], sw.points) + S[:, :3, 3]
    truth = (truth_w - ref[:3, 3]) @ ref[:3, :3]  # in the sensor frame at T0
    tw = _graph_twist()
    err = np.linalg.norm(deskew_points(sw.points, t, T0, tw) - truth, axis=1)
    err_wrong = np.linalg.norm(deskew_points(sw.points, t, T0, -tw) - truth, axis=1)
    assert np.linalg.norm(sw.points - truth, axis=1).max() > 0.5
    assert err.max() < 1e-3
    assert np.median(err_wrong) > 0.5
