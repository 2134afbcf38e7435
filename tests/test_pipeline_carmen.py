"""CARMEN 2D laser through the same LiDAR frontend: KISS-ICP as planar point sets, maps written."""

import bz2
import json

import numpy as np
import yaml
from conftest import BUNDLED
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.config import load_config
from graphloc.eval.evaluate import evaluate_relations
from graphloc.io.source import open_source
from graphloc.pipeline import OfflinePipeline

CFG = BUNDLED / "configs" / "carmen_2d.yaml"


def _aces_head(real_data, tmp_path, n_lines=3000):
    src = real_data / "radish_2d_laser" / "aces.clf.bz2"
    with bz2.open(src, "rt") as fh:
        lines = [next(fh) for _ in range(n_lines)]
    p = tmp_path / "aces_head.clf"
    p.write_text("".join(lines))
    return p


def test_laser_beats_wheel_odometry_on_the_relations(real_data):
    log = real_data / "radish_2d_laser" / "aces.clf.bz2"
    cfg = load_config(CFG)
    msgs = open_source(log, **cfg.input.options).read_all()
    res = OfflinePipeline(cfg, ["lidar", "odom"]).run(msgs)
    assert res.frontends["lidar"].summary()["planar"]
    dense = res.dense_trajectory()
    assert len(dense) == res.frontends["lidar"].accepted  # a pose for every scan, not only keyframes
    rel = evaluate_relations(dense, real_data / "radish_2d_laser" / "aces.relations")
    from graphloc.io.odometry_track import odometry_trajectory

    wheel = evaluate_relations(odometry_trajectory(open_source(log, **cfg.input.options)),
                               real_data / "radish_2d_laser" / "aces.relations")
    assert rel["n_used"] == 1279
    # measured: wheel odometry 0.549 m, laser + wheel 0.127 m (bench/bench_carmen.py)
    assert rel["translation_abs"]["mean"] < 0.2
    assert rel["translation_abs"]["mean"] < 0.3 * wheel["translation_abs"]["mean"]
    assert np.ptp(dense.positions[:, 2]) < 1e-6  # planar: z held by the plane


def test_optimise_writes_point_cloud_and_occupancy_grid(real_data, tmp_path):
    log = _aces_head(real_data, tmp_path, 1500)
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["optimise", str(log), "-c", str(CFG), "--sensors", "lidar,odom", "-o", str(out)])
    assert r.exit_code == 0, r.output
    meta = yaml.safe_load((out / "occupancy.yaml").read_text())
    assert meta["image"] == "occupancy.png" and meta["resolution"] == 0.05 and len(meta["origin"]) == 3
    import cv2

    img = cv2.imread(str(out / "occupancy.png"), cv2.IMREAD_GRAYSCALE)
    assert (img == 0).sum() > 500 and (img == 254).sum() > 5000  # walls and free space
    import open3d as o3d

    pc = o3d.t.io.read_point_cloud(str(out / "map.ply"))
    assert pc.point.positions.shape[0] > 1000
    s = json.loads((out / "summary.json").read_text())
    assert s["files"]["map_ply"].endswith("map.ply")
