"""Sensor mounts from the log's /tf_static: the tree, precedence (config > log > default), and a simulated bag."""

import numpy as np
import pytest

from graphloc.config import GraphlocConfig, load_config
from graphloc.frontend.registry import apply_log_extrinsics
from graphloc.io.source import open_source
from graphloc.io.tf_tree import TfTree
from graphloc.optimise_run import kinds_in


def _T(x, y, z, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def test_tree_chains_inverts_and_counts_conflicts():
    tf = TfTree()
    tf.add("base_link", "roof", _T(0.5, 0.0, 1.5, np.pi / 2))
    tf.add("roof", "velodyne", _T(0.0, 0.2, 0.3))
    tf.add("/base_link", "gps", _T(-0.3, 0.0, 1.8))
    np.testing.assert_allclose(tf.lookup("base_link", "velodyne")[:3, 3], [0.5 - 0.2, 0.0, 1.8], atol=1e-12)
    # the other way round, and between two leaves
    np.testing.assert_allclose(tf.lookup("velodyne", "base_link") @ tf.lookup("base_link", "velodyne"), np.eye(4),
                               atol=1e-12)
    np.testing.assert_allclose(tf.lookup("gps", "velodyne")[:3, 3], [0.6, 0.0, 0.0], atol=1e-12)
    assert tf.lookup("base_link", "camera") is None
    tf.add("odom", "roof", _T(0, 0, 0))  # a second parent
    tf.add("roof", "velodyne", _T(9, 9, 9))  # the same edge, another value
    tf.add("velodyne", "base_link", _T(0, 0, 0))  # a loop
    assert len(tf.conflicts) == 3 and tf.lookup("base_link", "velodyne")[2, 3] == pytest.approx(1.8)


def test_config_wins_over_the_log_and_the_log_over_the_default(tmp_path):
    tf = TfTree()
    tf.add("base_link", "lidar", _T(0.0, 0.0, 1.9))
    tf.add("base_link", "gnss", _T(0.3, 0.0, 1.7))
    p = tmp_path / "c.yaml"
    p.write_text("sensors:\n  lidar:\n    max_range: 50\n  imu:\n    extrinsic: {xyz: [1.0, 0.0, 0.5]}\n")
    cfg = load_config(p)
    frames = {"lidar": "lidar", "gnss": "gnss", "imu": "imu_link"}
    out, rep = apply_log_extrinsics(cfg, ["lidar", "imu", "gnss"], frames, tf)
    assert out.sensors.lidar.extrinsic.xyz == pytest.approx((0.0, 0.0, 1.9)) and rep["lidar"]["source"].startswith("log")
    assert out.sensors.lidar.max_range == 50  # the rest of the section as the file says
    assert out.sensors.imu.extrinsic.xyz == (1.0, 0.0, 0.5) and rep["imu"]["source"] == "config"
    assert out.sensors.gnss.lever_arm == pytest.approx((0.3, 0.0, 1.7))
    # no tree: defaults, each said with why
    out, rep = apply_log_extrinsics(GraphlocConfig(), ["lidar", "gnss"], frames, None)
    assert rep["lidar"]["source"] == "default" and "no /tf_static" in rep["lidar"]["why"]
    assert out.sensors.lidar.extrinsic.xyz == (0.0, 0.0, 0.0)


def test_the_simulators_bag_gives_its_own_mounts(two_laps):
    src = open_source(two_laps.bag)
    tf = src.static_transforms()
    assert tf is not None and not tf.conflicts
    frames: dict = {}
    kinds_in(two_laps.bag, GraphlocConfig(), frames=frames)  # what `graphloc optimise` reads them from
    out, rep = apply_log_extrinsics(GraphlocConfig(), ["odom", "landmarks"], frames, tf)
    # the track simulator's 2D scanner sits at (1.5, 0, 0.18) on base_link (graphloc/config/sim.py)
    assert rep["landmarks"]["source"].startswith("log")
    assert out.sensors.landmarks.mount.xyz == pytest.approx((1.5, 0.0, 0.18), abs=1e-9)


def test_info_prints_topics_tree_and_mounts(two_laps):
    """`graphloc info BAG`: which topic feeds which sensor, the /tf_static tree, and each mount's source."""
    from typer.testing import CliRunner

    from graphloc.cli import app

    r = CliRunner().invoke(app, ["info", str(two_laps.bag)], terminal_width=200)
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())  # the console wraps at its width
    assert "topics: " in out and "lidar <- /scan (frame laser)" in out
    assert "/tf_static (3 transforms):" in out and "base_link -> laser: xyz 1.500, 0.000, 0.180 m" in out
    assert "lidar mount from log bag:/tf_static: base_link_T_laser xyz 1.500, 0.000, 0.180 m" in out


def test_serve_mounts_come_from_a_log_and_the_config_still_wins(two_laps, tmp_path):
    """`graphloc serve --mounts LOG`: the daemon's config with the log's mounts, written whole and loaded back."""
    from graphloc.config.online import OnlineConfig, load_daemon_config
    from graphloc.online.cli import config_with_log_mounts

    p = tmp_path / "car.yaml"
    p.write_text("sensors:\n  odom:\n    sigma_translation_per_m: 0.07\nonline:\n  lag_s: 7.5\n")
    cfg, online = load_daemon_config(p)
    path = config_with_log_mounts(cfg, online, two_laps.bag, ["odom", "landmarks"], tmp_path / "state")
    assert path == tmp_path / "state" / "config.resolved.yaml"
    cfg2, online2 = load_daemon_config(path)
    assert cfg2.sensors.landmarks.mount.xyz == pytest.approx((1.5, 0.0, 0.18), abs=1e-9)  # from /tf_static
    assert cfg2.sensors.odom.sigma_translation_per_m == 0.07 and online2.lag_s == 7.5  # the file's own fields
    assert online2 == OnlineConfig(lag_s=7.5)
    # a mount the config names is kept over the log's
    p.write_text("sensors:\n  landmarks:\n    mount: {xyz: [1.0, 0.0, 0.3]}\n")
    cfg, online = load_daemon_config(p)
    cfg3, _ = load_daemon_config(config_with_log_mounts(cfg, online, two_laps.bag, ["landmarks"], tmp_path / "s2"))
    assert cfg3.sensors.landmarks.mount.xyz == pytest.approx((1.0, 0.0, 0.3))
    # a state folder another daemon holds keeps the resolved config that daemon runs with
    from graphloc.online.journal import StateLock, StateLocked

    held = StateLock(tmp_path / "s2")
    before = (tmp_path / "s2" / "config.resolved.yaml").read_text()
    with pytest.raises(StateLocked):
        config_with_log_mounts(GraphlocConfig(), online, two_laps.bag, ["landmarks"], tmp_path / "s2")
    held.release()
    assert (tmp_path / "s2" / "config.resolved.yaml").read_text() == before
