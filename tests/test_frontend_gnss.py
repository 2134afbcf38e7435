"""GNSS frontend: every bad fix is rejected with its reason, exactly once; gating catches an NLOS jump."""

import numpy as np

from graphloc.config import GnssConfig, GraphlocConfig
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.gnss import GnssFrontend
from graphloc.geo import Datum
from graphloc.pipeline import OfflinePipeline
from graphloc.types import GnssFix, GnssStatus, WheelOdometry


def _fix(t, lat, lon, alt=10.0, status=GnssStatus.SINGLE, cov=None, i=0):
    return GnssFix(t=t, lat=lat, lon=lon, alt=alt, status=status, covariance_enu=cov, origin=f"test:{i}")


def test_rejection_reasons_are_counted_exactly():
    fe = GnssFrontend(GnssConfig(), FrontendContext(datum=Datum(42.0, -71.0, 0.0)))
    msgs = [
        _fix(100.0, 42.0, -71.0),                       # ok
        _fix(101.0, float("nan"), -71.0),               # nan_position
        _fix(102.0, 0.0, 0.0),                          # null_island_0_0
        _fix(103.0, 42.0, -71.0, status=GnssStatus.NO_FIX),
        _fix(104.0, 42.0, -71.0, status=GnssStatus.DEAD_RECKONING),
        _fix(105.0, 42.00001, -71.0),                   # ok
        _fix(105.0, 42.00001, -71.0),                   # duplicate_stamp
        _fix(104.5, 42.00001, -71.0),                   # time_backwards
        _fix(106.0, 42.00002, -71.0, cov=np.full((3, 3), np.nan)),  # covariance_not_finite
        _fix(107.0, 42.00002, -71.0, cov=-np.eye(3)),   # not positive after the floor? floor fixes diag -> ok
        _fix(-1e6, 42.00002, -71.0),                    # far in the past (also backwards)
    ]
    for m in msgs:
        fe.push(m)
    c = fe.rejections.counts
    assert c["nan_position"] == 1 and c["null_island_0_0"] == 1 and c["no_fix_status"] == 1
    assert c["dead_reckoning_status"] == 1 and c["duplicate_stamp"] == 1 and c["time_backwards"] == 2
    assert c["covariance_not_finite"] == 1
    assert fe.accepted == 3  # the floor turns the negative diagonal into sigma_min: accepted
    assert fe.accepted + fe.rejections.total() == len(msgs)


def test_far_past_fix_is_rejected():
    fe = GnssFrontend(GnssConfig(max_age_s=60.0), FrontendContext())
    fe.push(WheelOdometry(t=5000.0))  # the log starts at t=5000 (first message seen)
    fe.push(_fix(10.0, 42.0, -71.0))
    assert fe.rejections["far_past"] == 1 and fe.accepted == 0


def test_weak_vertical_and_covariance_floor():
    cfg = GnssConfig(vertical="weak", weak_vertical_sigma_m=25.0, sigma_min_m=0.1, covariance_scale=2.0)
    fe = GnssFrontend(cfg, FrontendContext(datum=Datum(42.0, -71.0, 0.0)))
    fe.push(_fix(1.0, 42.0, -71.0, cov=np.diag([0.001, 0.5, 1.0])))
    cov = fe.fixes[0].cov
    assert np.isclose(cov[0, 0], 0.01) and np.isclose(cov[1, 1], 1.0) and np.isclose(cov[2, 2], 625.0)


def _straight_log(n=200, jump_at=(120,), jump_m=25.0):
    """Odometry driving north at 1 m/s and 1 Hz fixes on the same line, with NLOS jumps."""
    d = Datum(42.0, -71.0, 0.0)
    msgs = []
    for k in range(n * 10):
        t = 0.1 * k
        msgs.append(WheelOdometry(t=t, twist=np.array([1.0, 0, 0, 0, 0, 0]), origin=f"odom:{k}"))
        if k % 10 == 0:
            north = t + (jump_m if k // 10 in jump_at else 0.0)
            lat, lon, _ = d.to_geodetic(0.0, north, 0.0)
            msgs.append(_fix(t, float(lat), float(lon), 0.0, cov=np.eye(3) * 0.25, i=k // 10))
    return msgs, d


def test_gating_rejects_the_nlos_jumps_only():
    msgs, d = _straight_log(jump_at=(60, 120, 150))
    cfg = GraphlocConfig()
    cfg.sensors.odom.use_rotation = True
    res = OfflinePipeline(cfg, ["odom", "gnss"], datum=d).run(msgs)
    g = res.frontends["gnss"]
    assert g.rejections["gated_chi2"] == 3
    assert sorted(e.split(":")[1] for e in g.rejections.examples["gated_chi2"]) == ["120", "150", "60"]
    tr = res.trajectory
    # heading from the GNSS course: the odometry frame said east, the fixes say north
    assert np.abs(tr.positions[:, 0]).max() < 0.5
    assert abs(tr.positions[-1, 1] - tr.timestamps[-1]) < 0.5


def test_online_refusals_get_one_second_look_against_the_smoothed_estimate():
    """Fixes refused against a prediction 6 m off come back when the estimate is right, and the count of
    refusals is withdrawn exactly; a keyframe gone from the window, or a fix still off, keeps its refusal."""
    import gtsam

    from graphloc.graph.pose_graph import PoseGraph

    d = Datum(42.0, -71.0, 0.0)
    fe = GnssFrontend(GnssConfig(), FrontendContext(datum=d))
    pg = PoseGraph()
    truth = [gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(0.0, float(k), 0.0)) for k in range(10)]
    for k in range(10):
        pg.add_keyframe(float(k), truth[k].compose(gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(6.0, 0.0, 0.0))))
        lla = d.to_geodetic(0.0, float(k) + (8.0 if k == 9 else 0.0), 0.0)  # the last fix is 8 m off for real
        fe.push(_fix(float(k), float(lla[0]), float(lla[1]), alt=0.0, cov=np.eye(3) * 0.25, i=k))
        fe.on_keyframe(pg, k)
    gone = fe.gate(pg, None, lambda k: None, 0.999, reason="gated_chi2_online", hold=True)
    assert gone == 10 and fe.rejections["gated_chi2_online"] == 10 and fe.accepted == 0
    # the smoothed estimate is right; keyframes 0 and 1 have left the window; fixes after t = 8 not yet due
    back = fe.readmit(pg, lambda k: truth[k] if k >= 2 else None, None, 0.999, until=8.0)
    assert back == 7 and fe.readmitted == 7 and fe.accepted == 7
    assert fe.rejections["gated_chi2_online"] == 3  # 0 and 1 out of the window, 9 not looked at yet
    assert all(pg.meta[f.factor].get("readmitted") for f in fe.attached())
    # fix 9 (8 m off) fails its look; a second call looks at nobody twice
    assert fe.readmit(pg, lambda k: truth[k], None, 0.999, until=100.0) == 0
    assert fe.rejections["gated_chi2_online"] == 3 and fe.summary()["readmitted"] == 7
    assert fe.readmit(pg, lambda k: truth[k], None, 0.999, until=100.0) == 0
