"""The real Husky log (robot_localization test1.bag): the EKF regression anchor, then GNSS fusion."""

import json

import numpy as np
import pytest
from conftest import BUNDLED
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.config import load_config
from graphloc.io.source import open_source
from graphloc.pipeline import OfflinePipeline

BAG = BUNDLED / "bags" / "husky_test1.bag"
CFG = BUNDLED / "configs" / "husky.yaml"
EKF_FINAL = np.array([-40.0454, -76.9988, -2.6974])  # robot_localization test_ekf_localization_node_bag1
EKF_TOL = 1.0452


@pytest.fixture(scope="module")
def messages():
    return open_source(BAG).read_all()


def test_odom_imu_matches_robot_localization_ekf(messages):
    res = OfflinePipeline(load_config(CFG), ["odom", "imu"]).run(messages)
    final = res.trajectory.positions[-1]
    assert np.linalg.norm(final - EKF_FINAL) < EKF_TOL
    # the z drop comes from the IMU's pitch through the extrinsic; yaw-only fusion would leave z at 0
    assert -3.5 < final[2] < -1.5
    assert len(res.graph) == 3952


def test_wrong_extrinsic_lands_far_off(messages):
    cfg = load_config(CFG)
    cfg.sensors.imu.extrinsic.rpy = (0.0, 0.0, 0.0)  # identity: the common mistake
    res = OfflinePipeline(cfg, ["odom", "imu"]).run(messages)
    assert np.linalg.norm(res.trajectory.positions[-1] - EKF_FINAL) > 10.0


def test_gnss_fusion_closes_the_loop_and_ignores_fix_altitude(messages):
    res = OfflinePipeline(load_config(CFG), ["odom", "imu", "gnss"]).run(messages)
    tr = res.trajectory
    gnss = res.frontends["gnss"]
    closure = np.linalg.norm(tr.positions[-1, :2] - tr.positions[0, :2])
    assert abs(closure - 13.45) < 2.0  # the fixes put the end 13.45 m from the start
    r = gnss.residuals(res.values)
    assert np.sqrt(np.mean(np.sum(r[:, :2] ** 2, axis=1))) < 1.5
    fix_z = np.array([f.enu[2] for f in gnss.fixes])
    assert np.ptp(fix_z) > 35.0 and np.ptp(tr.positions[:, 2]) < 5.0
    # every one of the 989 fixes is accounted for: attached, gated, or rejected with a reason
    assert gnss.accepted == len(gnss.attached())
    assert len(gnss.attached()) + gnss.rejections.total() == 989


def test_optimise_cli_writes_outputs(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["optimise", str(BAG), "-c", str(CFG), "--sensors", "odom,imu", "-o", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert np.linalg.norm(np.array(s["final_position_enu"]) - EKF_FINAL) < EKF_TOL
    for f in ("trajectory.tum", "trajectory.kitti", "report.html"):
        assert (out / f).stat().st_size > 1000
    from graphloc.io.trajectory_files import read_trajectory

    assert len(read_trajectory(out / "trajectory.tum")) == 3952


def test_optimise_cli_bad_input(tmp_path):
    r = CliRunner().invoke(app, ["optimise", str(tmp_path / "nope.bag"), "-o", str(tmp_path)])
    assert r.exit_code == 2 and "no such file" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("sensors:\n  gnss:\n    robust_k: -1\n")
    r = CliRunner().invoke(app, ["optimise", str(BAG), "-c", str(bad), "-o", str(tmp_path)])
    assert r.exit_code == 2 and "sensors.gnss.robust_k" in r.output
