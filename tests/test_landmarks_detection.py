"""Cone detection from 2D and 3D scans: clusters, gates, centroid behind the surface, ground removal."""

from __future__ import annotations

import numpy as np
import pytest

from graphloc.config.landmarks import ConeGeometry, DetectionConfig, LandmarkConfig
from graphloc.core.rejections import Rejections
from graphloc.landmarks.detection import detect, detect_3d, detect_planar, euclidean_clusters
from graphloc.types import LidarScan

CONE = ConeGeometry()


def _planar_scan(cones: list[tuple[float, float]], radius: float, wall_y: float | None = None, n: int = 2000) -> LidarScan:
    """Exact ray casting of circles (and a wall y = wall_y) from the origin."""
    ang = -np.pi + 2 * np.pi * np.arange(n) / n
    d = np.column_stack([np.cos(ang), np.sin(ang)])
    r = np.full(n, np.inf)
    for cx, cy in cones:
        c = np.array([cx, cy])
        b = d @ c
        disc = b ** 2 - (c @ c - radius ** 2)
        hit = (disc >= 0) & (b > 0)
        r = np.where(hit, np.minimum(r, b - np.sqrt(np.where(hit, disc, 0))), r)
    if wall_y is not None:
        t = wall_y / np.where(np.abs(d[:, 1]) > 1e-9, d[:, 1], np.nan)
        ok = (t > 0) & (np.abs(t * d[:, 0]) < 4)
        r = np.where(ok, np.minimum(r, t), r)
    ok = np.isfinite(r) & (r < 12)
    pts = np.column_stack([r[ok] * d[ok, 0], r[ok] * d[ok, 1], np.zeros(ok.sum())])
    return LidarScan(t=10.0, points=pts, point_times=10.0 + np.arange(n)[ok] * 1e-4, ranges=r[ok], angles=ang[ok],
                     intensity=np.full(ok.sum(), 200.0), origin="synthetic")


def test_euclidean_clusters_counts_blobs():
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(c, 0.03, (20, 2)) for c in ((0, 0), (1, 0), (0, 1.5))])
    lab = euclidean_clusters(pts, 0.3)
    assert len(np.unique(lab)) == 3
    assert sorted(np.bincount(lab).tolist()) == [20, 20, 20]
    assert len(euclidean_clusters(np.zeros((0, 2)), 0.3)) == 0


def test_planar_cones_found_wall_rejected():
    h = 0.18
    rad = float(CONE.radius_at(h))
    cones = [(3.0, 1.5), (4.0, -1.5), (6.0, 2.0), (2.0, -3.0)]
    scan = _planar_scan(cones, rad, wall_y=-6.0)
    rej = Rejections()
    dets = detect_planar(scan, DetectionConfig(), CONE, h, rej)
    assert len(dets) == 4
    assert rej["too_wide"] == 1  # the wall
    found = np.array([d.position[:2] for d in dets])
    for c in cones:
        err = np.min(np.linalg.norm(found - c, axis=1))
        assert err < 0.012, err  # the centre, not the surface (which is rad = 5.5 cm in front)
        assert np.min(np.linalg.norm(found - c, axis=1)) < 0.5 * rad
    for d in dets:
        assert 10.0 <= d.t <= 10.2 and d.covariance.shape == (3, 3)
        assert np.all(np.linalg.eigvalsh(d.covariance) > 0)


def test_planar_isolation_and_range_gates():
    h = 0.18
    rad = float(CONE.radius_at(h))
    rej = Rejections()
    # two cones 0.45 m apart: two clusters, each with the other inside its isolation radius
    dets = detect_planar(_planar_scan([(3.0, 0.0), (3.0, 0.45)], rad), DetectionConfig(), CONE, h, rej)
    assert len(dets) == 0 and rej["not_isolated"] == 2
    rej = Rejections()
    # the detection-stage gate is max_range plus 3 range sigmas (10 m + 3 * 2 % = 10.6 m)
    dets = detect_planar(_planar_scan([(10.5, 0.0)], rad), DetectionConfig(max_range=10.0), CONE, h, rej)
    assert len(dets) == 1 and rej["beyond_max_range"] == 0
    dets = detect_planar(_planar_scan([(10.8, 0.0)], rad), DetectionConfig(max_range=10.0), CONE, h, rej)
    assert len(dets) == 0 and rej["beyond_max_range"] == 1


def test_range_gate_keeps_no_short_returns():
    """A cone 9.9 m away seen through 2 % range noise (RPLidar A2): a hard gate at 10 m on the measured
    range keeps the returns that came back short (-75 mm); the widened gate leaves the mean unbiased."""
    h = 0.18
    rad = float(CONE.radius_at(h))
    rng = np.random.default_rng(0)
    bias = {}
    for sigmas in (3.0, 0.0):
        cfg = DetectionConfig(range_gate_sigmas=sigmas)
        errs = []
        for _ in range(300):
            a = rng.uniform(-np.pi, np.pi)
            sc = _planar_scan([(9.9 * np.cos(a), 9.9 * np.sin(a))], rad, n=533)
            f = 1 + 0.02 * rng.standard_normal(sc.n_points)
            noisy = LidarScan(t=sc.t, points=sc.points * f[:, None], point_times=sc.point_times, ranges=sc.ranges * f,
                              angles=sc.angles, intensity=sc.intensity, origin="synthetic")
            errs += [float(np.hypot(*d.position[:2])) - 9.9 for d in detect_planar(noisy, cfg, CONE, h, Rejections())]
        bias[sigmas] = float(np.mean(errs))
    assert abs(bias[3.0]) < 0.025
    assert bias[0.0] < -0.05


def test_3d_ground_removed_cone_centred():
    rng = np.random.default_rng(1)
    mount_z = 1.2
    # ground grid in the sensor frame (z = -1.2), tilted 1 %
    g = np.stack(np.meshgrid(np.linspace(-12, 12, 120), np.linspace(-12, 12, 120)), -1).reshape(-1, 2)
    ground = np.column_stack([g, -mount_z + 0.01 * g[:, 0] + rng.normal(0, 0.005, len(g))])
    cone_c = np.array([6.0, -1.0])
    zc = -mount_z + 0.01 * cone_c[0]
    pts = []
    for zz in np.linspace(0.05, 0.30, 6):
        r = float(CONE.radius_at(zz))
        phi = np.linspace(-np.pi / 2, np.pi / 2, 15) + np.arctan2(-cone_c[1], -cone_c[0])  # side facing the sensor
        pts.append(np.column_stack([cone_c[0] + r * np.cos(phi), cone_c[1] + r * np.sin(phi), np.full(15, zc + zz)]))
    cone = np.vstack(pts)
    inten = np.concatenate([np.full(len(ground), 20.0), np.full(len(cone), 150.0)])
    scan = LidarScan(t=0.0, points=np.vstack([ground, cone]), intensity=inten)
    rej = Rejections()
    dets = detect_3d(scan, DetectionConfig(min_height_m=0.03), CONE, rej)
    assert len(dets) == 1
    d = dets[0]
    assert np.linalg.norm(d.position[:2] - cone_c) < 0.02
    assert d.position[2] == pytest.approx(zc, abs=0.02)  # reference point: the cone's base on the ground
    assert d.n_points == len(cone) and np.all(d.heights > 0.03)
    assert detect(scan, DetectionConfig(min_height_m=0.03), CONE, 0.0, Rejections())[0].n_points == len(cone)


def test_empty_scan_counted():
    rej = Rejections()
    assert detect(LidarScan(t=0.0, origin="x#1"), DetectionConfig(), CONE, 0.18, rej) == []
    assert rej["empty_scan"] == 1


def test_config_validation():
    with pytest.raises(ValueError, match="map_path"):
        LandmarkConfig(mode="localize")
    with pytest.raises(ValueError, match="min_range"):
        DetectionConfig(min_range=5.0, max_range=2.0)
    with pytest.raises(ValueError):
        LandmarkConfig(inputs=[])
    assert LandmarkConfig().association.method == "hybrid"
    assert CONE.radius_at(0.0) == pytest.approx(0.0958) and CONE.radius_at(1.0) == pytest.approx(0.0182)


def test_factor_covariance_at_the_predicted_range():
    """A sighting's factor weighs it by the range its landmark estimate predicts, not by the range it
    measured (2 % long here), and the max-range gate is on the predicted range too."""
    import gtsam

    from graphloc.config.landmarks import LandmarkConfig
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.landmarks import LandmarkFrontend
    from graphloc.landmarks.detection import centroid_covariance
    from graphloc.landmarks.observation import Obs

    cfg = LandmarkConfig()
    fe = LandmarkFrontend(cfg, FrontendContext(datum=None))
    M = cfg.mount.matrix()
    R, t = M[:3, :3], M[:3, 3]
    o = Obs(0.0, R @ np.array([10.2, 0.0, 0.0]) + t, np.eye(3), None, None, "synthetic", 1, R.copy(), t.copy())
    s = fe.sightings.predicted(o, gtsam.Pose3(), R @ np.array([10.0, 0.0, 0.0]) + t)
    assert np.allclose(s, [10.0, 0.0, 0.0])
    assert np.allclose(fe.sightings.factor_cov(o, s), R @ centroid_covariance(np.array([10.0, 0.0]), 1, cfg.detection) @ R.T)
    assert not fe.sightings.beyond_range(s)
    assert fe.sightings.beyond_range(fe.sightings.predicted(o, gtsam.Pose3(), R @ np.array([10.3, 0.0, 0.0]) + t))
    given = Obs(0.0, np.array([5.0, 0.0, 0.0]), np.eye(3) * 0.01, None, None, "msg")  # covariance given: kept
    assert fe.sightings.predicted(given, gtsam.Pose3(), np.array([5.0, 0.0, 0.0])) is None
    assert np.allclose(fe.sightings.factor_cov(given, None), np.eye(3) * 0.01)


def test_factor_bearing_sigma_from_the_predicted_point():
    """Two sightings of one landmark at 8 m, measured 2 % long and 2 % short, get the same bearing/range
    noise: the detection covariance is carried into bearing/range space by the Jacobian at the predicted
    point. At the measured point the long one's bearing weighed 8 % more than the short one's (the
    bearing sigma is the tangential sigma over the measured range): weights correlated with the range
    noise, which expanded the simulated FSDS map by 2.2e-4 with exact, noise-only detections."""
    from graphloc.config.landmarks import LandmarkConfig
    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.landmarks import LandmarkFrontend
    from graphloc.landmarks.observation import Obs

    cfg = LandmarkConfig()
    fe = LandmarkFrontend(cfg, FrontendContext(datum=None))
    M = cfg.mount.matrix()
    R, t = M[:3, :3], M[:3, 3]
    lm = R @ np.array([8.0, 1.0, 0.0]) + t
    models = {}
    for f in (1.02, 0.98):
        o = Obs(0.0, R @ (f * np.array([8.0, 1.0, 0.0])) + t, np.eye(3), None, None, "synthetic", 1, R.copy(), t.copy())
        s = fe.sightings.predicted(o, gtsam_pose(), lm)
        cov = fe.sightings.factor_cov(o, s)
        at = fe.sightings.factor(0, 0, o.p, cov, fe.sightings.predicted_body(o, s)).noiseModel().noise().R()
        legacy = fe.sightings.factor(0, 0, o.p, cov).noiseModel().noise().R()
        models[f] = (at, legacy)
    assert np.allclose(models[1.02][0], models[0.98][0], rtol=1e-3, atol=1e-3)  # (the measured directions differ a little)
    # at the measured point: the whitening of the bearing rows differs by the ratio of the measured ranges
    ratio = np.abs(np.diag(models[1.02][1]))[:2] / np.abs(np.diag(models[0.98][1]))[:2]
    assert np.all(ratio > 1.02)


def gtsam_pose():
    import gtsam

    return gtsam.Pose3()


def test_big_cone_told_by_its_width_and_placed_as_one():
    """RPLidar-like scan (533 beams) of small and big orange cones at 1.5-8 m: placed as small cones the
    big ones come out ~25 mm short (their body is 88 mm in radius at 0.18 m, not 55); every big cone
    within 2 m is told big by its returns' extent and every small one small, none of either the wrong
    way, and the big placement of a big cone is within 3 mm on average."""
    # within 2 m every cone's extent decides its size (the bearing tolerance blurs them beyond)
    h = 0.18
    big = LandmarkConfig().big_cone
    r_small, r_big = float(CONE.radius_at(h)), float(big.radius_at(h))
    rng = np.random.default_rng(3)
    verdicts = {"small": [], "big": []}
    short, placed = [], []
    for kind, rad in (("small", r_small), ("big", r_big)):
        for _ in range(150):
            dist, a = rng.uniform(1.5, 8.0), rng.uniform(-np.pi, np.pi)
            c = np.array([dist * np.cos(a), dist * np.sin(a)])
            # a ring of far posts so the beam spacing is known from neighbouring returns
            posts = [(11.0 * np.cos(b), 11.0 * np.sin(b)) for b in np.linspace(0, 2 * np.pi, 24, endpoint=False)]
            sc = _planar_scan([tuple(c)], rad, n=533)
            far = _planar_scan(posts, 0.3, n=533)
            scan = LidarScan(t=sc.t, points=np.vstack([sc.points, far.points]),
                             point_times=np.concatenate([sc.point_times, far.point_times]),
                             ranges=np.concatenate([sc.ranges, far.ranges]), angles=np.concatenate([sc.angles, far.angles]),
                             origin="synthetic")
            dets = [d for d in detect_planar(scan, DetectionConfig(max_range=10.0), CONE, h, Rejections(), big)
                    if np.linalg.norm(d.position[:2] - c) < 0.2]
            assert len(dets) == 1
            d = dets[0]
            verdicts[kind].append((dist, d.size))
            if kind == "big":
                u = c / dist
                short.append(float((d.position[:2] - c) @ u))
                placed.append(float((d.position_big[:2] - c) @ u))
    near = lambda kind: [s for dd, s in verdicts[kind] if dd < 2.0]  # noqa: E731
    assert near("small") and set(near("small")) == {"small"}
    assert near("big") and set(near("big")) == {"big"}
    assert not any(s == "big" for _, s in verdicts["small"]) and not any(s == "small" for _, s in verdicts["big"])
    assert np.mean(short) < -0.02  # the small-cone placement of a big cone: short by the radius difference
    assert abs(np.mean(placed)) < 0.003


def test_detection_placed_inside_a_step_by_the_odometry_shape():
    """Braking at 8 m/s^2 from 12 m/s while turning in at 5 rad/s^2 over a 0.1 s step: the step
    interpolated at the time fraction puts the car 8-10 mm and 6 mrad off at mid-step; the odometry's
    own motion up to that time, rescaled to the step the graph predicts (2 % slip here), is exact."""
    import gtsam

    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.landmarks import LandmarkFrontend
    from graphloc.graph.pose_graph import PoseGraph

    v0, a, w_dot = 12.0, -8.0, 5.0

    def truth(t0: float, t1: float) -> gtsam.Pose3:  # planar motion integrated finely
        T = gtsam.Pose3()
        ts = np.linspace(t0, t1, 400)
        for ta, tb in zip(ts[:-1], ts[1:]):
            tm, dt = 0.5 * (ta + tb), tb - ta
            T = T.compose(gtsam.Pose3.Expmap(np.array([0, 0, w_dot * tm * dt, (v0 + a * tm) * dt, 0, 0])))
        return T

    def odometry(t0: float, ends: list[float]) -> list[gtsam.Pose3]:  # the wheels over-read by 2 % (slip)
        return [gtsam.Pose3(d.rotation(), d.translation() * 1.02) for d in (truth(t0, t1) for t1 in ends)]

    pg = PoseGraph()
    pg.add_keyframe(0.0, gtsam.Pose3())
    pg.add_keyframe(0.1, truth(0.0, 0.1))
    fe = LandmarkFrontend(LandmarkConfig(), FrontendContext(datum=None))
    step = truth(0.0, 0.1)  # what the calibrated odometry factor predicts
    ts = [0.05, 0.02, 0.08]
    # no odometry wired: the caller interpolates in time
    assert fe.placement.within_step(pg, 0, step, ts, fe.hints.motion_many) == [None] * 3
    fe.hints.motion_many = odometry
    for t, D in zip(ts, fe.placement.within_step(pg, 0, step, ts, fe.hints.motion_many)):
        exact = truth(0.0, t)
        assert np.linalg.norm(D.translation() - exact.translation()) < 2e-4
        assert abs(D.rotation().yaw() - exact.rotation().yaw()) < 2e-5
    lin = gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(step) * 0.5)
    mid = truth(0.0, 0.05)
    assert np.linalg.norm(lin.translation() - mid.translation()) > 0.006
    assert abs(lin.rotation().yaw() - mid.rotation().yaw()) > 0.005


def test_column_step_from_the_clusters_rings_equals_the_sweeps():
    """The azimuth step read off the gated clusters' rings is the one a whole ring gives, missed beams
    and a cluster across +-pi included; too few gaps in the clusters give None (the caller then reads
    a whole ring)."""
    from graphloc.landmarks.detection import _cluster_ring_step, _ring_step, _rows

    step = np.radians(0.2)
    cols = np.arange(1800)
    ring_pts, rings = [], []
    for rg in range(4):  # four rings, each a circle of returns 8 m out, one beam in 7 missed
        az = -np.pi + (cols + 0.3 * rg) * step
        keep = cols % 7 != 3
        ring_pts.append(np.column_stack([8 * np.cos(az[keep]), 8 * np.sin(az[keep]), np.full(keep.sum(), -1.0)]))
        rings.append(np.full(keep.sum(), rg))
    pts, ring = np.vstack(ring_pts), np.concatenate(rings)
    whole = _ring_step(pts, ring, np.arange(len(pts)))
    assert whole == pytest.approx(step, rel=1e-9)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    members = [np.flatnonzero(np.abs(az - a0) < np.radians(1.1)) for a0 in (0.3, -2.0)]
    members.append(np.flatnonzero(np.abs(np.abs(az) - np.pi) < np.radians(0.9)))  # across +-pi
    idx, valid = _rows(members)
    Q, Rg = pts[idx, :2], ring[idx]
    assert _cluster_ring_step(Q, Rg, valid) == pytest.approx(step, rel=1e-9)
    one, v1 = _rows([members[0][:3]])
    assert _cluster_ring_step(pts[one, :2], ring[one], v1) is None


def test_ground_sample_takes_one_index_from_each_run():
    from graphloc.landmarks.detection import _spread_sample

    s = _spread_sample(8918, 2000, 0)
    assert len(s) == 2000 == len(np.unique(s)) and s.min() >= 0 and s.max() < 8918
    edges = (np.arange(2001) * 8918) // 2000
    assert np.all((s >= edges[:-1]) & (s < edges[1:]))
    np.testing.assert_array_equal(s, _spread_sample(8918, 2000, 0))


def test_rows_of_a_label_array_are_the_rows_of_its_groups():
    from graphloc.landmarks.detection import _rows, _rows_of_labels

    g = np.array([2, 0, 1, 2, 2, 0, 3, 1, 2])
    idx, valid = _rows_of_labels(g)
    ref_idx, ref_valid = _rows([np.flatnonzero(g == a) for a in range(4)])
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_array_equal(idx, ref_idx)  # padding too: each row's first index
