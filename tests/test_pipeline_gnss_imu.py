"""GNSS with a bare IMU (no AHRS, no odometry): the heading must come out right, and the fused track beat the fixes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import REPO, bavaria_drive

from graphloc.config import load_config
from graphloc.eval import metrics as M
from graphloc.io.source import open_source
from graphloc.io.trajectory_files import read_trajectory
from graphloc.pipeline import OfflinePipeline


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return bavaria_drive(tmp_path_factory.mktemp("sim_gnss_imu"), 300.0)


def _yaw_deg(P: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(P[:, 1, 0], P[:, 0, 0]))


def test_gnss_and_bare_imu_hold_heading_through_stops(drive):
    from priors import load_prior

    man = json.loads(drive.manifest.read_text())
    raw_rms = man["stats"]["gnss"]["horizontal_error_rms_m"]
    msgs = [m for m in open_source(drive.bag).read_all() if m.kind in ("imu", "gnss")]
    cfg = load_config(REPO / "data" / "configs" / "sim_urban.yaml")  # orientation: none, preintegration
    cfg.keyframes.trigger = "gnss"
    res = OfflinePipeline(cfg, ["gnss", "imu"], datum=load_prior(drive.files["map_published_prior"]).datum).run(msgs)
    gt = read_trajectory(drive.ground_truth)
    e, g = M.associate(res.trajectory, gt, 0.003)
    yaw_err = np.abs((_yaw_deg(e.poses) - _yaw_deg(g.poses) + 180) % 360 - 180)
    # headings from the fixes' velocity alone flipped at junction stops: 31 deg median, 111 deg p90 here
    assert np.percentile(yaw_err, 50) < 8.0 and np.percentile(yaw_err, 90) < 15.0
    d = e.positions[:, :2] - g.positions[:, :2]
    horiz = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    # the IMU smooths the canyon fixes (6.8 m RMS on this drive): 4.5 m here, 6.5 m with the old seed
    assert horiz < 0.8 * raw_rms
