"""The daemon's GNSS gate must not lock the fixes out for good when the estimate is the outlier.

The real Husky log (odom + IMU + GNSS). A smoother restart (what the daemon does when an update
fails: a fresh smoother anchored at the newest estimate with its marginal) from an estimate 30 m
off: the estimate is wrong and sure of itself, so the chi-square gate refuses every fix that would
bring it back. After ``gate_release_s`` of refusals the fixes enter ungated and the estimate
returns; with the release off it stays off until its marginal has grown past the error.
"""

import gtsam
import numpy as np
import pytest
from conftest import BUNDLED

from graphloc.config import load_config
from graphloc.config.online import OnlineConfig
from graphloc.graph.pose_graph import X
from graphloc.io.source import open_source
from graphloc.online.estimator import OnlineEstimator

BAG = BUNDLED / "bags" / "husky_test1.bag"
CFG = BUNDLED / "configs" / "husky.yaml"


@pytest.fixture(scope="module")
def messages():
    return open_source(BAG).read_all()[:6000]


def _run(messages, release):
    """The error against the newest fix 20 s after the jump, and the estimator."""
    cfg = load_config(CFG)
    # odometry as sure of itself as a LiDAR's registration (a few mm per metre): the marginal then stays far
    # smaller than the 30 m error, as it does on the LiDAR chain, and nothing but the fixes can show the error
    cfg.sensors.odom.sigma_translation_per_m = cfg.sensors.odom.sigma_lateral_per_m = 0.003
    est = OnlineEstimator(cfg, ["odom", "imu", "gnss"],
                          online=OnlineConfig(lag_s=5.0, prune_every=20, gate_release_s=release))
    t0 = messages[0].t
    t_jump = None
    for m in messages:
        est.push(m)
        if t_jump is None and est.aligned and est.frame == "world" and m.t - t0 > 60.0 and est.last is not None:
            i = len(est.pg) - 1
            P = est.pg.pose(i)
            est.pg.values.update(X(i), gtsam.Pose3(P.rotation(), P.translation() + np.array([30.0, 0.0, 0.0])))
            est._restart_smoother(i)
            t_jump = m.t
        if t_jump is not None and m.t - t_jump >= 20.0:
            break
    f = est.frontends["gnss"].fixes[-1]
    return est, float(np.linalg.norm(est.last.pose[:2, 3] - f.enu[:2]))


def test_fixes_bring_a_wrong_confident_estimate_back(messages):
    est_off, err_off = _run(messages, None)
    est_on, err_on = _run(messages, 10.0)
    # without the release: still 30 m off 20 s later (it took 28 s here, until the marginal had grown enough)
    assert err_off > 20.0 and est_off.frontends["gnss"].rejections["gated_chi2_online"] >= 40
    assert err_on < 3.0  # released after 10 s of refusals
    assert est_on.rejections["gnss_gate_released"] == 1
