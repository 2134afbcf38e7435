"""The buildings frontend end to end on a small synthetic street: extraction, association, offset, drift."""

import gtsam
import numpy as np
import pytest
import shapely
from shapely import affinity

from graphloc.config.buildings import BuildingLinesConfig
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.buildings import BuildingLinesFrontend, O
from graphloc.geo import Datum
from graphloc.graph.pose_graph import PoseGraph, X
from graphloc.graph.smoother import BatchSmoother
from graphloc.lines.evaluation import prior_from_polygons
from graphloc.lines.export import matched_lines_geojson
from graphloc.types import GnssFix, LidarScan

DATUM = Datum(60.17, 24.94, 0.0)


def _blocks():
    """Two rows of buildings along a street on y = 0, with side streets between them."""
    out = []
    for x0 in (-20.0, 12.0, 45.0, 80.0, 112.0):
        w = 24.0 + (x0 % 7)
        out.append(shapely.box(x0, 7.0, x0 + w, 25.0))
        out.append(shapely.box(x0 + 6.0, -26.0, x0 + 6.0 + w, -8.0))
    return out


def _scan(prior, pose: gtsam.Pose3, t: float, rng) -> LidarScan:
    ang = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    r = prior.expected_scan(pose.x(), pose.y(), pose.rotation().yaw(), ang, 40.0)
    ok = np.isfinite(r)
    r = r[ok] + rng.normal(0, 0.01, ok.sum())
    pts = np.column_stack([r * np.cos(ang[ok]), r * np.sin(ang[ok]), np.zeros(ok.sum())])
    return LidarScan(t=t, points=pts)


def _gap_blocks():
    """The same street with no buildings from x = 45 to x = 200 (a park): past the scans' 40 m range,
    80 m of it with no facade in sight."""
    out = []
    for x0 in (-20.0, 12.0, 200.0, 232.0, 265.0):
        w = 24.0 + (x0 % 7)
        out.append(shapely.box(x0, 7.0, x0 + w, 25.0))
        out.append(shapely.box(x0 + 6.0, -26.0, x0 + 6.0 + w, -8.0))
    return out


ODO = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 5e-3, 0.08, 0.05, 1e-3]))


def _truth(n: int) -> list:
    """The drive along the street: 2 m a keyframe, weaving a little."""
    return [gtsam.Pose3(gtsam.Rot3.Yaw(0.02 * np.sin(k / 9)), gtsam.Point3(-10 + 2.0 * k, 0.5 * np.sin(k / 7), 0))
            for k in range(n)]


def _biased_step(truth: list, k: int, yaw_drift: float, scale: float, lateral: float) -> gtsam.Pose3:
    """The odometry from keyframe k-1 to k, biased (a scale, a slow yaw drift, a sideways slip per step), so
    dead reckoning wanders off."""
    d = truth[k - 1].between(truth[k])
    return gtsam.Pose3(d.rotation().compose(gtsam.Rot3.Yaw(yaw_drift)), d.translation() * scale + np.array([0, lateral, 0]))


def _run(use_lines: bool, shift=(1.5, -1.0), rot_deg=0.0, mode="point_to_line", rounds=4, gnss_after=True,
         track=True, yaw_drift=0.006, scale=1.03, building_sigma=None, blocks=None, n=60, recover_max=None,
         lateral=0.0, building_shifts=None):
    rng = np.random.default_rng(0)
    blocks = _blocks() if blocks is None else blocks
    true_prior = prior_from_polygons(blocks, DATUM)
    own = [(0.0, 0.0)] * len(blocks) if building_shifts is None else building_shifts
    pub = [affinity.translate(affinity.rotate(affinity.translate(b, *o), rot_deg, origin=(50, 0)), *shift)
           for b, o in zip(blocks, own)]
    cfg = BuildingLinesConfig()
    cfg.factor.mode = mode
    if building_sigma is not None:
        cfg.factor.building_sigma = building_sigma
    cfg.association.track_corrections = track
    if recover_max is not None:
        cfg.association.track_recover_max_distance = recover_max
    ctx = FrontendContext(datum=DATUM, prior=prior_from_polygons(pub, DATUM))
    fe = BuildingLinesFrontend(cfg, ctx)
    pg = PoseGraph()
    truth = _truth(n)
    est = truth[0]
    for k in range(n):
        if k:
            d = _biased_step(truth, k, yaw_drift, scale, lateral)
            est = est.compose(d)
            pg.add_keyframe(float(k), est)
            pg.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), d, ODO), "lidar")
        else:
            pg.add_keyframe(0.0, est)
        fe.push(_scan(true_prior, truth[k], float(k), rng))
        fe.on_keyframe(pg, k)
        if k < 12 or (gnss_after and k >= n - 2):  # "GNSS" before and after an outage
            pg.add(gtsam.GPSFactor(X(k), truth[k].translation() + rng.normal(0, 0.3, 3),
                                   gtsam.noiseModel.Isotropic.Sigma(3, 0.3)), "gnss")
    pg.add(gtsam.PriorFactorPose3(X(0), truth[0], gtsam.noiseModel.Diagonal.Sigmas(
        np.array([1e-3, 1e-3, 1.0, 10.0, 10.0, 1e-3]))), "prior")
    sm = BatchSmoother(50, 1e-8)
    res = sm.optimise(pg)
    changed = []
    if use_lines:
        for _ in range(rounds):
            c = fe.after_optimise(pg, res.values, None)
            changed.append(c)
            if not c:
                break
            res = sm.optimise(pg, res.values)
    err = np.array([np.linalg.norm(res.values.atPose3(X(k)).translation()[:2] - truth[k].translation()[:2]) for k in range(n)])
    return fe, pg, res.values, err, changed


@pytest.fixture(scope="module")
def runs():
    return {"base": _run(False), "lines": _run(True)}


def test_segments_are_extracted_for_every_keyframe(runs):
    fe = runs["lines"][0]
    s = fe.summary()
    assert s["keyframes_with_scan"] == 60 and s["accepted"] == 60
    assert s["segments"]["kept"] >= 60 * 3  # at least three facades seen from every pose
    assert s["matches"]["accepted"] >= 60 * 2


def test_building_lines_hold_the_outage(runs):
    err0 = runs["base"][3][12:58]
    err1 = runs["lines"][3][12:58]
    rms0, rms1 = np.sqrt(np.mean(err0 ** 2)), np.sqrt(np.mean(err1 ** 2))
    assert rms0 > 1.0  # dead reckoning drifts over the outage
    assert rms1 < 0.3 and rms1 < rms0 / 4
    assert runs["lines"][4][0] is True and runs["lines"][4][-1] is False  # re-association settled


def test_map_offset_is_recovered_not_absorbed_by_the_trajectory(runs):
    fe, pg, values = runs["lines"][:3]
    off = fe.offsets(values, pg)
    assert len(off) == 1
    np.testing.assert_allclose(off[0]["offset_m"], [1.5, -1.0], atol=0.25)
    cov = np.asarray(off[0]["covariance_xy_theta"])
    assert cov.shape == (3, 3) and 0 < cov[0, 0] < 0.05
    assert values.exists(O(0))


@pytest.mark.parametrize("mode", ["point_to_line", "aligned_pose"])
def test_rotated_map_offset_and_rotation_recovered(mode):
    """Both factor kinds on the shifted, rotated map; aligned_pose is a compiled BetweenFactorPose3 per keyframe
    (this map moves as a whole, so no building is off from its neighbours: building_sigma 0)."""
    fe, pg, values, err, _ = _run(True, shift=(2.0, 0.0), rot_deg=1.0, mode=mode, building_sigma=0.0)
    if mode == "aligned_pose":
        assert all(isinstance(pg.graph.at(i), gtsam.BetweenFactorPose3) for i in range(pg.graph.size())
                   if pg.tags[i] == "buildings" and pg.graph.at(i) is not None)
    off = fe.offsets(values, pg)[0]
    c = np.array(off["centre_enu"])
    # published - true at the area centre for a 1 deg rotation about (50, 0) then the shift
    R = np.array([[np.cos(np.radians(1.0)), -np.sin(np.radians(1.0))], [np.sin(np.radians(1.0)), np.cos(np.radians(1.0))]])
    expect = R @ (c - [50, 0]) + [50, 0] + [2.0, 0.0] - c
    np.testing.assert_allclose(off["offset_m"], expect, atol=0.2)
    assert off["rotation_deg"] == pytest.approx(1.0, abs=0.25)
    assert np.asarray(off["covariance_xy_theta"]).shape == (3, 3)
    assert np.sqrt(np.mean(err[12:58] ** 2)) < 0.35


def test_pose_correction_mode_runs_and_helps():
    # RIT's way on an exact map (it has no offset variable to absorb a shifted one)
    _, pg, _, err, _ = _run(True, shift=(0.0, 0.0), mode="pose_correction")
    assert "buildings" in pg.count_by_tag()
    assert np.sqrt(np.mean(err[12:58] ** 2)) < 0.5


def test_association_on_keyframe_when_the_world_is_anchored():
    blocks = _blocks()
    prior = prior_from_polygons(blocks, DATUM)
    ctx = FrontendContext(datum=DATUM, prior=prior, world_anchored=True)
    fe = BuildingLinesFrontend(BuildingLinesConfig(), ctx)
    pg = PoseGraph()
    pose = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(30.0, 0.0, 0.0))
    pg.add_keyframe(5.0, pose)
    fe.push(_scan(prior, pose, 5.0, np.random.default_rng(1)))
    fe.on_keyframe(pg, 0)
    assert pg.count_by_tag().get("buildings") == 1 and pg.count_by_tag().get("buildings_offset") == 1
    gj = matched_lines_geojson(fe, pg.values, DATUM)
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("scan_segment") == kinds.count("map_edge") == len(fe.keyframes[0].matches) >= 3
    lon, lat = gj["features"][0]["geometry"]["coordinates"][0]
    assert abs(lat - 60.17) < 0.01 and abs(lon - 24.94) < 0.01
    # a scan at another time than the keyframe is not used; a non-lidar message is counted
    fe.push(LidarScan(t=6.0, points=np.ones((5, 3))))
    pg.add_keyframe(7.0, pose)
    fe.on_keyframe(pg, 1)
    assert 1 not in fe.keyframes
    fe.push(GnssFix(t=7.0, lat=60.0, lon=24.0, alt=0.0))
    assert fe.rejections["not a LidarScan"] == 1


def test_prior_datum_must_be_the_world_datum():
    prior = prior_from_polygons(_blocks(), DATUM)
    fe = BuildingLinesFrontend(BuildingLinesConfig(), FrontendContext(datum=Datum(60.0, 24.0, 0.0), prior=prior))
    with pytest.raises(ValueError, match="not the world datum"):
        _ = fe.prior


def test_sequential_matching_holds_an_outage_batch_matching_loses():
    # GNSS only at the start, then a strong yaw drift: the drifted estimate leaves the 2.5 m gate within a few
    # keyframes, so matching every keyframe against it at once (track=False) keeps only the early matches;
    # walking the keyframes in order, each predicted from the corrected one before, never loses the walls
    base = _run(False, gnss_after=False, yaw_drift=0.015)[3][12:]
    batch = _run(True, gnss_after=False, yaw_drift=0.015, track=False)[3][12:]
    fe, pg, values, err, changed = _run(True, gnss_after=False, yaw_drift=0.015, track=True)
    def rms(e):
        return float(np.sqrt(np.mean(e ** 2)))

    assert rms(base) > 15.0
    assert rms(batch) > 3.0  # batch matching: metres off by the end
    assert rms(err[12:]) < 0.35 and np.abs(err[12:]).max() < 0.5
    assert changed[0] is True and changed[-1] is False
    s = fe.summary()
    assert s["matches"]["tracking: keyframes corrected"] >= 50
    assert s["keyframes_with_factor"] == 60


def test_tracking_recovers_the_walls_after_a_gap_with_a_wider_gate():
    # 155 m of park with no facade (80 m of it with none in the scans' range) while the odometry slips 3 cm
    # sideways per 2 m step: the walls that come back are 4-5 m off, past the fixed 2.5 m distance gate.
    # The tracker's gate (3 sigma of its grown prediction along each edge's normal) finds them again, and
    # narrows by itself once they correct it.
    kw = dict(gnss_after=False, yaw_drift=0.0005, lateral=0.06, blocks=_gap_blocks(), n=140)
    fe, _, _, err, _ = _run(True, **kw)
    fe0, _, _, err0, _ = _run(True, recover_max=2.5, **kw)  # the fixed gate only
    after = slice(110, 140)  # x >= 210: back among buildings

    def rms(e):
        return float(np.sqrt(np.mean(e ** 2)))

    m, m0 = fe.summary()["matches"], fe0.summary()["matches"]
    assert rms(err0[after]) > 3.0 and m0["distance gate"] > 100  # measured 4.94 m, 173 segments refused
    assert rms(err[after]) < 1.0 and np.abs(err[after]).max() < 1.2  # measured 0.65 / 0.72 m
    assert m.get("distance gate", 0) == 0
    widened = m["tracking: keyframes matched with a widened gate"]
    assert 5 <= widened < 0.25 * m["tracking: keyframes corrected"]  # wide at the gap's end only (27 of 306)


def _run_online(recover_max=None, n=140):
    """The gap street causally, as the daemon runs it: each keyframe seeded from the last smoothed pose by the
    odometry, matched at that pose (world anchored), then an iSAM2 fixed-lag update, whose estimate (pose and
    map offset) is written back before the next keyframe."""
    from graphloc.graph.incremental import IncrementalSmoother

    rng = np.random.default_rng(0)
    blocks = _gap_blocks()
    true_prior = prior_from_polygons(blocks, DATUM)
    pub = [affinity.translate(b, 1.5, -1.0) for b in blocks]
    cfg = BuildingLinesConfig()
    # GNSS over the first 22 m cannot give the map's rotation (1 deg is 4 m at the gap's end): the map is
    # shifted only, and its offset held to a shift, so the test sees the gate, not the map's unobservable yaw
    cfg.offset.rotation = False
    if recover_max is not None:
        cfg.association.track_recover_max_distance = recover_max
    fe = BuildingLinesFrontend(cfg, FrontendContext(datum=DATUM, prior=prior_from_polygons(pub, DATUM),
                                                    world_anchored=True))
    pg = PoseGraph()
    sm = IncrementalSmoother(lag_s=20.0, factorization="CHOLESKY")
    truth = _truth(n)
    err = np.zeros(n)
    for k in range(n):
        if k:
            d = _biased_step(truth, k, 0.0005, 1.03, 0.06)
            pg.add_keyframe(float(k), pg.values.atPose3(X(k - 1)).compose(d))
            pg.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), d, ODO), "lidar")
        else:
            pg.add_keyframe(0.0, truth[0])
            pg.add(gtsam.PriorFactorPose3(X(0), truth[0], gtsam.noiseModel.Diagonal.Sigmas(
                np.array([1e-3, 1e-3, 1.0, 10.0, 10.0, 1e-3]))), "prior")
        if k < 12:
            pg.add(gtsam.GPSFactor(X(k), truth[k].translation() + rng.normal(0, 0.3, 3),
                                   gtsam.noiseModel.Isotropic.Sigma(3, 0.3)), "gnss")
        fe.push(_scan(true_prior, truth[k], float(k), rng))
        fe.on_keyframe(pg, k)
        sm.sync(pg)
        pose = sm.pose(k)
        pg.values.update(X(k), pose)
        sm.write_back_map_frames(pg.values)
        err[k] = np.linalg.norm(pose.translation()[:2] - truth[k].translation()[:2])
    return fe, err


def test_online_matching_recovers_the_walls_after_a_gap():
    # the batch test's park, causally: each keyframe's error is the one published at its time. With the fixed
    # 2.5 m gate the walls after the gap are lost for good; the live tracker's per-edge gates find them again.
    fe, err = _run_online()
    fe0, err0 = _run_online(recover_max=2.5)
    after = slice(115, 140)  # x >= 220: among buildings again, a few keyframes after the first walls

    def rms(e):
        return float(np.sqrt(np.mean(e ** 2)))

    m, m0 = fe.summary()["matches"], fe0.summary()["matches"]
    assert rms(err0[after]) > 3.0 and m0["distance gate"] > 100
    assert rms(err[after]) < 1.0
    assert m["tracking: keyframes matched with a widened gate"] >= 3
