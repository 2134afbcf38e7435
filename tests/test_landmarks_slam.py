"""Landmark SLAM end to end on a simulated lap (2D LaserScan bag), localization in the saved map,
cone map files, and the Victoria Park reader."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import gtsam
import numpy as np
import pytest
from conftest import track_laps
from scipy.spatial import cKDTree

from graphloc.core.rejections import LogReadError

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "data" / "sim" / "small_track.csv"


@pytest.fixture(scope="module")
def lap(tmp_path_factory):
    return track_laps(tmp_path_factory.mktemp("lap") / "sim", 1)


def _run(bag: Path, **landmarks):
    from graphloc.config import GraphlocConfig
    from graphloc.config.landmarks import LandmarkConfig
    from graphloc.io.rosbag import RosbagSource
    from graphloc.pipeline import OfflinePipeline

    cfg = GraphlocConfig()
    cfg.sensors.landmarks = LandmarkConfig.model_validate({**cfg.sensors.landmarks.model_dump(), **landmarks})
    msgs = list(RosbagSource(bag, topics={"lidar": "/scan", "odom": "/wheel/odom"}))
    return OfflinePipeline(cfg, ["odom", "landmarks"]).run(msgs)


def _errors(res, out_dir: Path):
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.sim.cones import read_layout

    ref = read_trajectory(out_dir / "ground_truth.tum").interpolate(res.trajectory.timestamps)
    al, T, _ = res.trajectory.align_to(ref, "se3")
    pose = np.linalg.norm((al.positions - ref.positions)[:, :2], axis=1).mean()
    cm = res.frontends["landmarks"].cone_map(res.values)
    w = (T[:3, :3] @ cm.xyz.T).T + T[:3, 3]
    d, j = cKDTree(read_layout(LAYOUT).xy).query(w[:, :2])
    return pose, d, j, cm


def test_laserscan_read_as_planar_lidar(lap):
    from graphloc.io.rosbag import RosbagSource

    src = RosbagSource(lap.bag)
    assert src.topics_used["lidar"] == "/scan"  # no PointCloud2 in this bag: the 2D scanner feeds lidar
    scans = [m for m in src if m.kind == "lidar"]
    assert len(scans) == lap.stats["topics"]["/scan"]
    s = scans[10]
    assert s.ranges is not None and len(s.ranges) == s.n_points and np.all(s.points[:, 2] == 0)
    assert np.all(np.diff(s.point_times) > 0) and s.point_times[-1] - s.t < 1 / 15 + 1e-6
    assert np.allclose(np.hypot(s.points[:, 0], s.points[:, 1]), s.ranges)
    assert s.max_range == pytest.approx(12.0) and s.intensity is not None
    with pytest.raises(LogReadError, match="needs sensor_msgs/msg/PointCloud2"):
        RosbagSource(lap.bag, topics={"lidar": "/wheel/odom"})


def test_slam_lap_then_localize(lap, tmp_path):
    res = _run(lap.bag, map_out=str(tmp_path / "cones.csv"), datum=(49.3268, 8.5656, 100.0))
    pose, d, j, cm = _errors(res, lap.out_dir)
    fe = res.frontends["landmarks"]
    s = fe.summary()
    assert len(cm) == 77 and len(set(j[d < 0.5])) == 77  # every cone once, nothing spurious
    assert pose < 0.045 and d.mean() < 0.035
    assert s["landmarks"] == 77 and len(s["cone_map"]) == 77
    assert s["latency_ms"]["updates"] == len(res.trajectory)
    assert res.graph.count_by_tag()["landmarks"] == s["association"]["factors"]
    # colour from the 2D intensity (stripe height): yellow cones dark, blue/orange bright
    from graphloc.sim.cones import read_layout

    tags = read_layout(LAYOUT).tags[j]
    yellow_est = np.array([c == "yellow" for c in cm.colours])
    assert np.mean(yellow_est == (tags == "yellow")) > 0.95
    # size from the returns' width: the four big orange start cones are mapped big, no small cone is
    sizes = np.asarray(cm.sizes)
    assert set(sizes[tags == "big_orange"]) == {"big"} and (tags == "big_orange").sum() == 4
    assert "big" not in set(sizes[tags != "big_orange"])
    assert fe.stats["big_cones"] == 4
    # the map files
    from graphloc.io.cone_map_files import read_cone_map

    back = read_cone_map(tmp_path / "cones.csv")
    assert len(back) == 77 and np.allclose(back.xyz, cm.xyz, atol=1e-9)
    assert list(back.sizes) == list(cm.sizes)
    gj = read_cone_map(tmp_path / "cones.geojson")
    assert np.allclose(gj.xyz, cm.xyz, atol=1e-9) and gj.datum is not None
    doc = json.loads((tmp_path / "cones.geojson").read_text())
    lon, lat = doc["features"][0]["geometry"]["coordinates"]
    assert abs(lat - 49.3268) < 0.01 and abs(lon - 8.5656) < 0.01
    # localize in that map: no landmark is added, every factor is on a map landmark
    loc = _run(lap.bag, mode="localize", map_path=str(tmp_path / "cones.csv"))
    lf = loc.frontends["landmarks"]
    tags_loc = loc.graph.count_by_tag()
    assert tags_loc["landmarks:map"] == 77 and len(lf.lms) == 77
    assert lf.stats["tentative_started"] == 0 and lf.stats["confirmed"] == 0
    assert lf.stats["matched"] > 1000
    pose_loc, _, _, _ = _errors(loc, lap.out_dir)
    assert pose_loc < 0.045


def test_cone_map_errors(tmp_path):
    from graphloc.io.cone_map_files import read_cone_map

    p = tmp_path / "m.csv"
    p.write_text("id,x,y,z,cxx,cxy,cyy,czz\n1,0,0,0,0.01,0,0.01,0.01\n2,1,abc,0,0.01,0,0.01,0.01\n")
    with pytest.raises(LogReadError, match="line 3.*field y"):
        read_cone_map(p)
    p.write_text("id,x,y,z,cxx,cxy,cyy,czz\n1,0,0,0,-1,0,0.01,0.01\n")
    with pytest.raises(LogReadError, match="positive definite"):
        read_cone_map(p)
    p.write_text("id,x,y\n1,0,0\n")
    with pytest.raises(LogReadError, match="header lacks"):
        read_cone_map(p)
    with pytest.raises(LogReadError, match="no such"):
        read_cone_map(tmp_path / "none.csv")


def test_victoria_park_reader_and_given_ids(tmp_path):
    from graphloc.config.landmarks import LandmarkConfig
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.landmarks import LandmarkFrontend
    from graphloc.graph.pose_graph import PoseGraph, X
    from graphloc.io.victoria_park import read_victoria_park

    vp = read_victoria_park(gtsam.findExampleDataFile("victoria_park.txt"))
    assert len(vp.odometry) == 6968 and len(vp.obs_id) == 3640 and len(set(vp.obs_id)) == 151
    assert vp.n_poses == 6969 and vp.pose_ids[:3].tolist() == [0, 1, 2]
    bad = tmp_path / "vp.txt"
    bad.write_text("ODOMETRY 0 1 0.1 0 0 1e-4 0 0 4e-6 0 4e-6\nLANDMARK 1 7 3.0 x 0.4 0 0.4\n")
    with pytest.raises(LogReadError, match="line 2"):
        read_victoria_park(bad)
    bad.write_text("ODOMETRY 0 1 0.1 0 0 1e-4 0 0 4e-6 0 4e-6\nODOMETRY 3 4 0.1 0 0 1e-4 0 0 4e-6 0 4e-6\n")
    with pytest.raises(LogReadError, match="chain"):
        read_victoria_park(bad)
    # the first 400 poses with the ids given: one landmark per tree seen at least confirm_after times
    n = 400
    cfg = LandmarkConfig(inputs=["landmark"])
    cfg.association.method = "given"
    fe = LandmarkFrontend(cfg, FrontendContext())
    pg = PoseGraph()
    dr = vp.dead_reckoning()
    msgs = [m for m in vp.messages() if m.kind == "landmark" and m.t < n]
    for i in range(n):
        pg.add_keyframe(float(i), gtsam.Pose3(gtsam.Rot3.Yaw(dr[i, 2]), gtsam.Point3(dr[i, 0], dr[i, 1], 0)))
        if i:
            dx, dy, dth = vp.odometry[i - 1]
            pg.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(gtsam.Rot3.Yaw(dth), gtsam.Point3(dx, dy, 0)),
                                            gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 2e-3, 1e-2, 1e-2, 1e-3]))),
                   "odom")
        fe.on_keyframe(pg, i)
        for m in msgs:
            if int(m.t) == i:
                fe.push(m)
    fe.finalize(pg)
    seen = Counter(int(vp.obs_id[k]) for k in range(len(vp.obs_id)) if vp.obs_pose[k] < n - 1)
    assert len(fe.lms) == sum(1 for c in seen.values() if c >= cfg.association.confirm_after)
    w = fe.wrong_associations()
    assert w["wrong_sightings"] == 0 and w["split_landmarks"] == 0


def test_victoria_park_drift_factor_jacobians_and_bias_recovery():
    """The yaw drift-rate odometry factor: analytic Jacobians match numeric ones, and a chain whose
    true steps turn 5 mrad/m more than measured, pinned at both ends, recovers that rate."""
    from graphloc.graph.pose_graph import X
    from graphloc.landmarks.victoria_park import W, biased_odometry_factor

    f = biased_odometry_factor(0, 1, 0, np.array([0.6, 0.01, 0.05]), np.diag([1e-4, 4e-6, 4e-6]))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.01, -0.02), gtsam.Point3(1, 2, 0.1)))
    v.insert(X(1), gtsam.Pose3(gtsam.Rot3.Ypr(0.37, 0.0, 0.01), gtsam.Point3(1.5, 2.4, 0.1)))
    v.insert(W(0), np.array([0.02]))
    A, _ = f.linearize(v).jacobian()
    e0 = f.unwhitenedError(v)
    cols = []
    for key, dim in [(X(0), 6), (X(1), 6), (W(0), 1)]:
        for d in range(dim):
            vv = gtsam.Values(v)
            if dim == 6:
                dv = np.zeros(6)
                dv[d] = 1e-6
                vv.update(key, v.atPose3(key).retract(dv))
            else:
                vv.update(key, v.atVector(key) + 1e-6)
            cols.append((f.unwhitenedError(vv) - e0) / 1e-6)
    Rw = np.linalg.cholesky(np.linalg.inv(f.noiseModel().covariance())).T
    assert np.abs(Rw @ np.array(cols).T - A).max() < 1e-3 * np.abs(A).max()

    g = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    beta, step = 0.005, np.array([1.0, 0.0, 0.0])
    truth = gtsam.Pose3()
    for i in range(41):
        vals.insert(X(i), gtsam.Pose3())
        if i:
            truth = truth.compose(gtsam.Pose3(gtsam.Rot3.Yaw(beta * 1.0), gtsam.Point3(1.0, 0, 0)))
            g.add(biased_odometry_factor(i - 1, i, 0, step, np.diag([1e-4, 1e-4, 1e-6])))
        if i in (0, 40):
            g.add(gtsam.PriorFactorPose3(X(i), truth, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    vals.insert(W(0), np.zeros(1))
    res = gtsam.LevenbergMarquardtOptimizer(g, vals).optimize()
    assert abs(res.atVector(W(0))[0] - beta) < 2e-4


def test_revisited_cones_get_new_association_variables_not_new_landmarks(two_laps):
    """On the second lap every cone comes back into view: the frontend's own iSAM2 takes it as a new
    variable held at its estimate (so its update does not re-eliminate the first lap), while the graph
    keeps one variable per cone with all its sightings, and the result is that of one variable
    throughout."""
    on = _run(two_laps.bag, isam_window_keyframes=0)
    off = _run(two_laps.bag, isam_revisit_gap_keyframes=0, isam_window_keyframes=0)
    fon, foff = on.frontends["landmarks"], off.frontends["landmarks"]
    assert fon.stats["isam_revisits"] >= 77 and foff.stats["isam_revisits"] == 0
    for res in (on, off):
        n_landmarks = sum(1 for k in res.values.keys() if chr(gtsam.Symbol(k).chr()) == "l")
        assert n_landmarks == 77
        assert res.graph.count_by_tag()["landmarks"] == res.frontends["landmarks"].summary()["association"]["factors"]
    isam_points = [k for k in fon.estimate.isam.calculateEstimate().keys() if chr(gtsam.Symbol(k).chr()) == "r"]
    assert len(isam_points) == fon.stats["isam_revisits"]
    p_on, d_on, j_on, _ = _errors(on, two_laps.out_dir)
    p_off, d_off, _, _ = _errors(off, two_laps.out_dir)
    assert len(set(j_on[d_on < 0.5])) == 77
    assert p_on < 0.045 and abs(p_on - p_off) < 0.003
    assert abs(d_on.mean() - d_off.mean()) < 0.003


def test_frontend_isam_restarts_from_its_newest_pose_and_map_with_the_same_result(two_laps):
    """Every ``isam_window_keyframes`` the frontend's own iSAM2 starts afresh (its update cost has a part
    linear in what it holds): it then holds only the poses since, every cone is still one landmark in
    the graph with all its sightings, and the batch result is that of the run that never restarts."""
    win = 100
    on = _run(two_laps.bag, isam_window_keyframes=win)
    off = _run(two_laps.bag, isam_window_keyframes=0)
    fon = on.frontends["landmarks"]
    n_kf = len(on.trajectory)
    assert fon.stats["isam_rebases"] == (n_kf - 1) // win and off.frontends["landmarks"].stats["isam_rebases"] == 0
    poses = sorted(gtsam.Symbol(k).index() for k in fon.estimate.isam.calculateEstimate().keys()
                   if chr(gtsam.Symbol(k).chr()) == "x")
    # the newest pose at the last restart and the one its odometry factor reaches back to, then all since
    assert poses == list(range(fon.estimate.since - 1, n_kf))
    for res in (on, off):
        assert sum(1 for k in res.values.keys() if chr(gtsam.Symbol(k).chr()) == "l") == 77
        assert res.graph.count_by_tag()["landmarks"] == res.frontends["landmarks"].summary()["association"]["factors"]
    p_on, d_on, j_on, _ = _errors(on, two_laps.out_dir)
    p_off, d_off, _, _ = _errors(off, two_laps.out_dir)
    assert len(set(j_on[d_on < 0.5])) == 77
    assert p_on < 0.045 and abs(p_on - p_off) < 0.003
    assert abs(d_on.mean() - d_off.mean()) < 0.003


def _stiff_chain_batches(n: int):
    """A pose chain held absolutely only by a 1 km-wide prior and tied step to step at 0.1 mm: the
    condition number (1e14) that GTSAM's Cholesky reports as an indeterminate system and QR solves."""
    X = lambda i: gtsam.symbol("x", i)  # noqa: E731
    step = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), gtsam.Point3(1.0, 0.0, 0.0))
    f, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    f.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e3)))
    v.insert(X(0), gtsam.Pose3())
    yield f, v
    T = gtsam.Pose3()
    for i in range(1, n):
        T = T.compose(step)
        f, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        f.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), step, gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        v.insert(X(i), T)
        yield f, v


def test_frontend_isam_refactors_by_qr_where_cholesky_finds_the_system_indeterminate():
    from graphloc.config.landmarks import LandmarkConfig
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.landmarks import LandmarkFrontend

    # the same chain in a plain Cholesky iSAM2 throws: the case is real, not staged
    plain = gtsam.ISAM2()
    with pytest.raises(RuntimeError, match="Indeterminate"):
        for f, v in _stiff_chain_batches(20):
            plain.update(f, v)

    fe = LandmarkFrontend(LandmarkConfig(), FrontendContext())
    assert fe.estimate.isam.params().getFactorization() == "CHOLESKY"
    for f, v in _stiff_chain_batches(20):
        fe.estimate.new_f, fe.estimate.new_v = f, v
        fe.estimate.update()
    assert fe.stats["isam_qr_refactorizations"] == 1  # once: the window then stays on QR
    assert fe.estimate.isam.params().getFactorization() == "QR"
    assert len(fe.estimate.in_isam) == 20 and fe.estimate.new_f.size() == 0
    expect = gtsam.Pose3()
    for _ in range(19):
        expect = expect.compose(gtsam.Pose3(gtsam.Rot3.Yaw(0.1), gtsam.Point3(1.0, 0.0, 0.0)))
    got = fe.estimate.isam.calculateEstimatePose3(gtsam.symbol("x", 19))
    assert np.linalg.norm(got.translation() - expect.translation()) < 1e-6
    # every factor survived the refactorization (prior + 19 steps)
    assert sum(fe.estimate.isam.getFactorsUnsafe().at(k) is not None for k in range(fe.estimate.isam.getFactorsUnsafe().size())) == 20

    # a landmark seen by range alone is underdetermined for QR too: that error reaches the caller
    fe.estimate.new_f = gtsam.NonlinearFactorGraph()
    fe.estimate.new_v = gtsam.Values()
    lk = gtsam.symbol("l", 0)
    fe.estimate.new_f.add(gtsam.RangeFactor3D(gtsam.symbol("x", 19), lk, 5.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    fe.estimate.new_v.insert(lk, np.asarray(got.translation()) + np.array([5.0, 0.0, 0.0]))
    with pytest.raises(RuntimeError, match="Indeterminate"):
        fe.estimate.update()
