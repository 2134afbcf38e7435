"""Virtual scan and facade segments: synthetic street with a car and a person, 2D scans, real fast_gicp pair."""

from pathlib import Path

import numpy as np
import pytest

from graphloc.config.buildings import BuildingLinesConfig
from graphloc.lines.segments import extract_segments, fit_lines
from graphloc.lines.virtual_scan import ground_plane, virtual_scan

DATA = Path(__file__).resolve().parents[1] / "data" / "real"
PAIR = DATA / "lidar_scan_pair_fast_gicp"


def _street(rng, tilt=0.0):
    """A sensor 1.9 m above a road between facades at y = +9 and y = -7 (x in [-25, 25]),
    with a parked car (4.5 x 1.8 x 1.5 m) and a person in front of the left facade."""
    pts = []
    xs = np.linspace(-25, 25, 700)
    for y in (9.0, -7.0):
        for z in np.linspace(-1.9, 8.0, 12):
            pts.append(np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, z)]))
    g = rng.uniform(-20, 20, (6000, 2))
    pts.append(np.column_stack([g, np.full(len(g), -1.9)]))
    cx, cy = np.meshgrid(np.linspace(2, 6.5, 60), np.linspace(6.0, 7.8, 20))
    for z in np.linspace(-1.9, -0.4, 6):  # car: 1.5 m tall, below the band
        pts.append(np.column_stack([cx.ravel(), cy.ravel(), np.full(cx.size, z)]))
    a = np.linspace(0, 2 * np.pi, 60)
    for z in np.linspace(-1.9, -0.1, 8):  # person: 1.8 m
        pts.append(np.column_stack([-4 + 0.25 * np.cos(a), 6 + 0.25 * np.sin(a), np.full(60, z)]))
    p = np.vstack(pts) + rng.normal(0, 0.01, (sum(len(q) for q in pts), 3))
    if tilt:
        c, s = np.cos(tilt), np.sin(tilt)
        p = p @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T  # a pitched sensor
    return p


def test_facades_win_over_car_and_person():
    cfg = BuildingLinesConfig()
    vs = virtual_scan(_street(np.random.default_rng(0)), cfg.scan)
    assert vs.ground[2] == pytest.approx(-1.9, abs=0.05)
    # nothing of the car (y < 7.8 near x 2..6.5) or the person survives: every point is on a facade
    assert np.all(np.isclose(np.abs(vs.points[:, 1] - 1.0), 8.0, atol=0.05))
    seg = extract_segments(vs, cfg.segments)
    assert len(seg) == 2
    ys = sorted(np.round(seg.p0[:, 1]).tolist())
    assert ys == [-7.0, 9.0]
    assert np.all(seg.rms < 0.02)
    # the range cut (60 m) and the band bound the segments' extents; each is tens of metres long
    assert np.all(seg.length > 30)


def test_ground_plane_follows_a_pitched_sensor():
    cfg = BuildingLinesConfig()
    p = _street(np.random.default_rng(1), tilt=np.radians(4.0))
    plane = ground_plane(p, cfg.scan)
    assert plane[0] == pytest.approx(-np.tan(np.radians(4.0)), abs=0.01)  # z' = -x sin + z cos
    seg = extract_segments(virtual_scan(p, cfg.scan), cfg.segments)
    assert len(seg) == 2


def test_planar_scans_skip_the_virtual_scan():
    cfg = BuildingLinesConfig()
    th = np.linspace(-np.pi / 2, np.pi / 2, 181)
    r = 6.0 / np.maximum(np.cos(th), 1e-3)  # a wall at x = 6
    ok = r < 40
    pts = np.column_stack([r[ok] * np.cos(th[ok]), r[ok] * np.sin(th[ok]), np.zeros(ok.sum())])
    vs = virtual_scan(pts, cfg.scan)
    assert vs.ground is None and len(vs) == int((np.hypot(pts[:, 0], pts[:, 1]) <= cfg.scan.max_range).sum())
    seg = extract_segments(vs, cfg.segments)
    assert len(seg) == 1 and seg.p0[0, 0] == pytest.approx(6.0, abs=1e-6)


def test_fit_lines_matches_numpy_total_least_squares():
    rng = np.random.default_rng(2)
    xy = np.column_stack([np.linspace(0, 10, 50), 0.3 * np.linspace(0, 10, 50) + rng.normal(0, 0.05, 50)])
    f = fit_lines(xy, np.array([0]), np.array([49]))
    c = xy - xy.mean(0)
    w, v = np.linalg.eigh(c.T @ c / len(c))
    assert f["rms"][0] == pytest.approx(np.sqrt(w[0]), rel=1e-9)
    assert abs(abs(f["direction"][0] @ v[:, 1]) - 1) < 1e-12


def _pcd(path: Path) -> np.ndarray:
    b = path.read_bytes()
    i = b.index(b"DATA binary\n") + len(b"DATA binary\n")
    a = np.frombuffer(b[i:], np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    return a[np.linalg.norm(a, axis=1) > 0]


def test_fast_gicp_pair_segments_agree_under_the_reference_transform():
    from graphloc.lines.realscans import compare_pair

    # a sparse, facade-poor scene (few walls reach the band): the defaults find its longest wall (4.3 m, fit RMS
    # 0.146 m: a real facade is no plane, and max_rms 0.2 m is set from this pair), a relaxed setting (coarser
    # bins, shorter segments) the few walls there are
    d = compare_pair(_pcd(PAIR / "251370668.pcd"), _pcd(PAIR / "251371071.pcd"), np.eye(4), BuildingLinesConfig())
    assert d["segments_a"] == 1 and min(d["a"]["length_m"]) > 4.0
    cfg = BuildingLinesConfig()
    cfg.scan.azimuth_bins = 720
    cfg.segments.max_rms = 0.15
    cfg.segments.min_length = 3.0
    a = _pcd(PAIR / "251370668.pcd")
    b = _pcd(PAIR / "251371071.pcd")
    T = np.loadtxt(PAIR / "relative.txt")
    out = compare_pair(a, b, T, cfg)
    assert out["segments_a"] == 2 and out["segments_b"] == 1 and out["pairs"] == 1
    assert out["median_distance_m"] < 0.1
    assert min(out["a"]["length_m"]) > 4.0


def test_deskew_straightens_a_wall_swept_while_driving():
    # a wall across the road at x = 20, swept in 0.1 s by a sensor doing 10 m/s along x, turning at 0.5 rad/s:
    # each return is taken from where the sensor was at its own time
    from graphloc.lines.virtual_scan import deskew_points

    ys = np.linspace(-8, 8, 400)
    tp = 100.0 + np.linspace(0.0, 0.1, len(ys))
    t_ref = 100.05
    v, w = 10.0, 0.5
    pts = []
    for y, t in zip(ys, tp):
        dt = t - t_ref
        th = w * dt
        pos = np.array([v * dt, 0.0])  # sensor position at t in the t_ref frame (first order)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        q = R.T @ (np.array([20.0, y]) - pos)  # the wall point in the sensor frame at t
        pts.append([q[0], q[1], 1.0])
    pts = np.array(pts)
    raw_spread = np.ptp(pts[:, 0])
    fixed = deskew_points(pts, tp, t_ref, np.array([0.0, 0.0, w, v, 0.0, 0.0]))
    assert raw_spread > 0.9  # a metre of smear across the sweep
    assert np.abs(fixed[:, 0] - 20.0).max() < 0.02 and np.abs(fixed[:, 1] - ys).max() < 0.02
    assert deskew_points(pts, None, t_ref, np.zeros(6)) is pts


def test_frontend_takes_the_sweep_of_a_mid_sweep_keyframe():
    import gtsam

    from graphloc.frontend.base import FrontendContext
    from graphloc.frontend.buildings import BuildingLinesFrontend
    from graphloc.graph.pose_graph import PoseGraph
    from graphloc.types import LidarScan

    rng = np.random.default_rng(3)
    fe = BuildingLinesFrontend(BuildingLinesConfig(), FrontendContext())
    pg = PoseGraph()
    p = _street(rng)
    fe.push(LidarScan(t=10.0, points=p, point_times=np.linspace(10.0, 10.1, len(p))))
    pg.add_keyframe(10.05, gtsam.Pose3())  # KISS-ICP's deskewed pose: mid-sweep
    fe.on_keyframe(pg, 0)
    assert 0 in fe.keyframes and len(fe.keyframes[0].segments) >= 2
    fe.push(LidarScan(t=11.0, points=p, point_times=np.linspace(11.0, 11.1, len(p))))
    pg.add_keyframe(11.5, gtsam.Pose3())  # another sensor's keyframe after the sweep
    fe.on_keyframe(pg, 1)
    assert 1 not in fe.keyframes
