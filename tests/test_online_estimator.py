"""The causal estimator on the real Husky log (odom + IMU + GNSS): alignment, IMU-rate poses, flat memory, localization."""

import numpy as np
import pytest
from conftest import BUNDLED

from graphloc.config import load_config
from graphloc.config.online import OnlineConfig
from graphloc.io.saved_map import SavedMap
from graphloc.io.source import open_source
from graphloc.online.estimator import OnlineEstimator
from graphloc.types import GnssFix, ImuSample

BAG = BUNDLED / "bags" / "husky_test1.bag"
CFG = BUNDLED / "configs" / "husky.yaml"
N = 7000  # the first ~165 s of the drive


@pytest.fixture(scope="module")
def messages():
    return open_source(BAG).read_all()[:N]


@pytest.fixture(scope="module")
def run(messages):
    est = OnlineEstimator(load_config(CFG), ["odom", "imu", "gnss"], online=OnlineConfig(lag_s=5.0, prune_every=20))
    imu_poses, kf_poses, first_world = [], [], None
    est.early_poses = []  # the pre-smoother answers, in order with the keyframe poses
    for k, m in enumerate(messages):
        for p in est.push(m, early=lambda q: (est.early_poses.append(q), kf_poses.append(q))):
            (imu_poses if p.source == "imu" else kf_poses).append(p)
            if first_world is None and p.frame == "world":
                first_world = k
    return est, imu_poses, kf_poses, first_world


def test_aligns_causally_then_publishes_world_poses(run, messages):
    est, imu, kf, first_world = run
    assert est.aligned and est.frame == "world"
    # before alignment the poses are dead-reckoned in the odometry frame, flagged as such
    pre = [p for p in kf if p.frame == "odom"]
    assert pre and all(p.source == "dead_reckoning" and p.cov is None for p in pre)
    # alignment waits for a fix 5 m from the first one: well inside the first minute
    assert messages[first_world].t - messages[0].t < 60.0
    world = [p for p in kf if p.source == "keyframe"]
    assert len(world) == len(est.published) and len(world) > 1000
    # the fixes tie the causal trajectory to the world: keyframe positions near the fixes
    gnss = est.frontends["gnss"]
    fixes = [f for f in gnss.fixes if f.factor is not None]
    t_kf = np.array([p.t for p in world])
    xy = np.array([p.pose[:2, 3] for p in world])
    d = [np.linalg.norm(xy[np.argmin(abs(t_kf - f.t))] - f.enu[:2]) for f in fixes[-50:]]
    assert np.sqrt(np.mean(np.square(d))) < 2.0


def test_each_keyframe_answers_first_with_its_odometry_pose(run):
    """The pre-smoother answer: one per world keyframe, just before that keyframe's smoothed pose, and close to it."""
    est, _, kf, _ = run
    early = est.early_poses
    world = [p for p in kf if p.source == "keyframe"]
    assert len(early) >= len(world) - 1 and all(p.source == "odometry" and p.frame == "world" for p in early)
    order = [p for p in kf if p.source in ("odometry", "keyframe")]
    pairs = [(a, b) for a, b in zip(order, order[1:]) if a.source == "odometry"]
    assert len(pairs) == len(early) and all(b.source == "keyframe" and b.keyframe == a.keyframe and b.t == a.t for a, b in pairs)
    # one wheel-odometry step from the last smoothed pose: the smoother moves it by centimetres, not metres
    d = np.array([np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3]) for a, b in pairs])
    assert np.median(d) < 0.01 and np.percentile(d, 99) < 0.5


def test_imu_rate_poses_between_keyframes_with_covariance(run):
    est, imu, kf, _ = run
    world_imu = [p for p in imu if p.frame == "world"]
    assert len(world_imu) > 2000
    assert all(p.cov is not None and p.cov.shape == (6, 6) for p in world_imu[-100:])
    # a prediction's covariance is at least its keyframe's (preintegration only adds)
    last_kf = {p.keyframe: p for p in kf if p.source == "keyframe"}
    p = world_imu[-1]
    assert np.all(np.diag(p.cov) >= np.diag(last_kf[p.keyframe].cov) - 1e-12)
    # and it stays within a few decimetres of the keyframe it starts from (30 Hz IMU, 10 Hz keyframes)
    gaps = [np.linalg.norm(q.pose[:3, 3] - last_kf[q.keyframe].pose[:3, 3]) for q in world_imu[-500:] if q.keyframe in last_kf]
    assert np.median(gaps) < 0.3


def test_memory_stays_bounded_by_the_window(run):
    est, _, _, _ = run
    imu = est.frontends["imu"]
    odom = est.frontends["odom"]
    span_imu = imu.times[-1] - imu.times[0]
    assert span_imu < est.smoother.lag_s + 2.0 + 3.0 and len(imu.times) < 300
    assert odom.times[-1] - odom.times[0] < est.smoother.lag_s + 5.0
    # the smoother holds only the lag's keyframes (X, V? none here: no preintegration): ~10 Hz x 5 s
    assert len(est.smoother.window_keys()) < 80
    alive = sum(1 for i in range(est.pg.graph.size()) if est.pg.graph.at(i) is not None)
    assert alive < 400 < est.pg.graph.size()


def test_localization_mode_relocalizes_from_a_fix(run, messages):
    est, _, _, _ = run
    saved = SavedMap(est.trajectory(), est.builder.ctx.datum, "in-memory")
    loc = OnlineEstimator(load_config(CFG), ["odom", "imu", "gnss"], mode="localization", saved_map=saved,
                          online=OnlineConfig(lag_s=5.0))
    # start half-way along the mapped drive: the first fix places it, the map gives the heading
    start = len(messages) // 2
    out = []
    for m in messages[start:start + 1500]:
        out += [p for p in loc.push(m) if p.source == "keyframe"]
    assert loc.aligned and loc.frame == "world" and len(out) > 200
    ref = saved.trajectory
    err = [np.linalg.norm(ref.positions[np.argmin(abs(ref.timestamps - p.t)), :2] - p.pose[:2, 3]) for p in out]
    assert np.median(err) < 2.0


def test_rejects_bad_messages_and_never_raises():
    est = OnlineEstimator(load_config(CFG), ["odom", "imu", "gnss"])
    est.push(ImuSample(t=1.0, accel=np.array([np.nan, 0, 9.8]), gyro=np.zeros(3), origin="test#1"))
    est.push(GnssFix(t=1.0, lat=0.0, lon=0.0, alt=0.0, origin="test#2"))
    r = est.rejected()
    assert r["imu"] == {"not_finite": 1} and r["gnss"] == {"null_island_0_0": 1}
    with pytest.raises(ValueError):
        OnlineEstimator(load_config(CFG), ["odom"], mode="localization")
