"""Camera cone colour: projection, the camera frames in the bag, counted misses, and the map's colours with it."""

from pathlib import Path

import gtsam
import numpy as np
import pytest

from graphloc.config.sim import CameraConfig, TrackSimConfig
from graphloc.landmarks import CLASSES
from graphloc.landmarks.camera_colour import CameraColour, camera_to_classes, fuse, project, window_boxes

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "data" / "sim" / "small_track.csv"
# optical frame (z forward, x right, y down) in a camera body frame (x forward, y left, z up)
BODY_R_OPT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _body_T_optical(xyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = BODY_R_OPT
    T[:3, 3] = xyz
    return T


def test_projection_of_a_known_point():
    K = np.array([[450.0, 0.0, 320.0], [0.0, 450.0, 180.0], [0.0, 0.0, 1.0]])
    M = _body_T_optical((0.5, 0.0, 1.0))
    # 10 m ahead of the camera, 1 m to its left, 0.5 m above it: x_opt = -1, y_opt = -0.5, z_opt = 10
    uv, z = project(K, M, np.array([[10.5, 1.0, 1.5], [0.5 + 4.0, -2.0, 1.0]]))
    assert z == pytest.approx([10.0, 4.0], abs=1e-12)
    assert uv[0] == pytest.approx([320.0 - 45.0, 180.0 - 22.5], abs=1e-6)
    assert uv[1] == pytest.approx([320.0 + 450.0 * 2.0 / 4.0, 180.0], abs=1e-6)
    box = window_boxes(uv, z, np.array([0.325, 0.505]), 450.0)
    assert box[:, 2] == pytest.approx([1.4 * 0.325 * 45.0, 1.4 * 0.505 * 112.5], abs=1e-9)


def test_projection_matches_the_simulated_camera():
    """The simulator's window around a true cone and the estimator's projection of that cone agree to 1e-6 px."""
    from graphloc.sim.camera import ConeCamera, intrinsics
    from graphloc.sim.track import build_track_scene

    cfg = TrackSimConfig(laps=1)
    sc, lay, heights = build_track_scene(LAYOUT, cfg)
    xyz = np.column_stack([lay.xy, sc.terrain.height(lay.xy)])
    cam = ConeCamera(cfg.camera, sc.world, xyz, lay.tags, heights, np.random.default_rng(0))
    t = 3.0
    W = sc.drive.poses(np.array([t]))[0]
    M = cfg.camera.mount.matrix()
    _, labels = cam(t, W @ M)
    assert len(labels) >= 3
    centre_body = (np.linalg.inv(W) @ np.column_stack([xyz[:, :2], xyz[:, 2] + 0.5 * heights, np.ones(len(xyz))]).T).T
    opt = M @ _body_T_optical((0.0, 0.0, 0.0))
    for lab in labels:
        uv, z = project(intrinsics(cfg.camera), opt, centre_body[lab["cone"], :3])
        u0, v0, side, _ = lab["bbox_px"]
        assert uv[0] == pytest.approx([u0 + side / 2, v0 + side / 2], abs=1e-6)
        assert z[0] == pytest.approx(lab["distance_m"], abs=1e-9)


def test_reader_round_trips_a_frame(tmp_path):
    from graphloc.io.rosbag import RosbagSource
    from graphloc.sim.bagwriter import SimBagWriter, to_ns
    from graphloc.sim.runner import _camera_info

    cc = CameraConfig(width=64, height=48, fx=50.0, fy=52.0)
    K = np.array([[50.0, 0.0, 32.0], [0.0, 52.0, 24.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    M = cc.mount.matrix()
    with SimBagWriter(tmp_path / "bag") as bw:
        bw.tf_static("/tf_static", to_ns(10.0), "base_link", {"camera": M, "camera_optical": M @ _body_T_optical((0, 0, 0))})
        for k in range(3):
            ns = to_ns(10.0 + 0.2 * k)
            _camera_info(bw, cc, ns, K)
            bw.image(cc.image_topic, ns, cc.optical_frame, np.roll(img, k, axis=1))
            bw.image("/camera/cone_patches", ns, "camera", img[:8])  # an Image beside it with another name
    src = RosbagSource(tmp_path / "bag")
    assert src.topics_used == {"camera": "/camera/image_raw"}
    frames = list(src)
    assert [f.kind for f in frames] == ["camera"] * 3
    assert np.array_equal(frames[2].image, np.roll(img, 2, axis=1)) and frames[2].image.dtype == np.uint8
    assert np.array_equal(frames[0].K, K) and frames[0].frame_id == "camera_optical"
    assert frames[0].body_T_camera == pytest.approx(M @ _body_T_optical((0, 0, 0)), abs=1e-9)
    assert frames[1].t == pytest.approx(10.2, abs=1e-9)


def test_fusion_rule():
    q = camera_to_classes(np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]), ("blue", "yellow", "orange", "none"))
    assert q[0] == pytest.approx([0.0, 0.0, 0.5, 0.5]) and q[1] == pytest.approx([0.25] * 4)
    planar_bright = np.array([0.45, 0.05, 0.40, 0.10])  # the 2D stripe rule cannot tell blue from orange
    p = fuse(planar_bright, q[0])
    assert CLASSES[int(np.argmax(p))] == "orange" and p.sum() == pytest.approx(1.0)
    assert np.array_equal(fuse(None, q[0]), q[0])


def _stationary(t0, ts):
    return [gtsam.Pose3() for _ in ts]  # a vehicle standing still: no motion between any two times


def test_candidates_that_cannot_be_cut_are_counted():
    from graphloc.landmarks.camera_classifier import CameraConeClassifier
    from graphloc.landmarks.observation import Obs
    from graphloc.sim.camera import TrackCamera, intrinsics
    from graphloc.sim.track import build_track_scene
    from graphloc.types import CameraFrame

    cfg = TrackSimConfig(laps=1)
    sc, lay, heights = build_track_scene(LAYOUT, cfg)
    xyz = np.column_stack([lay.xy, sc.terrain.height(lay.xy)])
    cam = TrackCamera(cfg.camera, sc.world, xyz, lay.tags, heights, sc.terrain.height, np.random.default_rng(0))
    t = 3.0
    W = sc.drive.poses(np.array([t]))[0]
    M = cfg.camera.mount.matrix()
    shot = cam(t, W @ M)
    assert shot.frame.shape == (360, 640, 3)
    body = (np.linalg.inv(W) @ np.column_stack([xyz, np.ones(len(xyz))]).T).T[:, :3]
    ahead = np.where((body[:, 0] > 3.0) & (body[:, 0] < 9.0) & (np.abs(body[:, 1]) < 0.5 * (body[:, 0] - 0.5)))[0]
    assert len(ahead) >= 1
    cone = ahead[np.argmin(body[ahead, 0])]
    cov = np.eye(3) * 1e-4

    def obs(p, tt=t):
        return Obs(tt, np.array([p[0], p[1], 0.0]), cov, None, None, "test")

    cases = [obs(body[cone]), obs((-3.0, 0.0)), obs((3.0, 6.0)), obs((40.0, 0.0)), obs(body[cone], t + 1.0)]
    cc = CameraColour(CameraConeClassifier(), 0.325, 0.505, None, 0.25, 8.0, 0.6)
    opt = M @ _body_T_optical((0.0, 0.0, 0.0))
    assert cc.push(CameraFrame(t, "camera_optical", "test", shot.frame, intrinsics(cfg.camera), opt))
    assert not cc.push(CameraFrame(t + 0.2, "camera_optical", "test", shot.frame, None, opt))  # no CameraInfo
    cc.colour(cases, _stationary)
    assert dict(cc.counts) == {"frames": 1, "frame_no_intrinsics": 1, "coloured": 1, "behind_camera": 1,
                               "outside_image": 1, "too_small": 1, "no_frame_near": 1}
    tag = "orange" if lay.tags[cone] == "big_orange" else str(lay.tags[cone])
    assert CLASSES[int(np.argmax(cases[0].probs))] in ((tag,) if tag != "orange" else ("orange", "big_orange"))
    assert all(o.probs is None for o in cases[1:])


@pytest.fixture(scope="module")
def camera_lap(tmp_path_factory):
    from graphloc.sim.track import simulate_track

    out = tmp_path_factory.mktemp("camera_lap")
    return simulate_track(out / "run", LAYOUT, TrackSimConfig(laps=1, lidar_3d=None))


def _map_colours(bag: Path, gt: Path, camera) -> tuple[dict, dict, float]:
    """Per colour (orange and big orange as one) [right, matched] of the final map's cones, the camera
    counts and the mean pose error; the ground truth aligns and scores, the run never sees it."""
    from scipy.spatial import cKDTree

    from graphloc.config import GraphlocConfig
    from graphloc.io.rosbag import RosbagSource
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.pipeline import OfflinePipeline
    from graphloc.sim.cones import read_layout

    cfg = GraphlocConfig()
    cfg.sensors.landmarks.colour.camera = camera
    topics = {"lidar": "/scan", "odom": "/wheel/odom", "camera": "/camera/image_raw"}
    res = OfflinePipeline(cfg, ["odom", "landmarks"]).run(list(RosbagSource(bag, topics=topics)))
    ref = read_trajectory(gt).interpolate(res.trajectory.timestamps)
    al, T, _ = res.trajectory.align_to(ref, "se3")
    fe = res.frontends["landmarks"]
    cm = fe.cone_map(res.values)
    lay = read_layout(LAYOUT)
    w = (T[:3, :3] @ cm.xyz.T).T + T[:3, 3]
    dist, j = cKDTree(lay.xy).query(w[:, :2])
    one = {"big_orange": "orange"}
    pred = np.array([one.get(CLASSES[int(np.argmax(p))], CLASSES[int(np.argmax(p))]) if np.sum(p) > 0 else "none"
                     for p in cm.probs])
    truth = np.array([one.get(str(t), str(t)) for t in lay.tags[j]])
    ok = dist < 0.5
    acc = {c: [int((ok & (truth == c) & (pred == c)).sum()), int((ok & (truth == c)).sum())]
           for c in ("blue", "yellow", "orange")}
    err = float(np.linalg.norm((al.positions - ref.positions)[:, :2], axis=1).mean())
    return acc, fe.summary()["camera"], err


def test_camera_colours_the_map_at_least_as_well(camera_lap):
    bag, gt = camera_lap.bag, camera_lap.ground_truth
    with_cam, counts, err_cam = _map_colours(bag, gt, None)
    without, none_counts, err = _map_colours(bag, gt, False)
    assert none_counts is None and counts["coloured"] > 100 and counts["frames"] == camera_lap.stats["topics"]["/camera/image_raw"]
    right_cam = sum(a for a, _ in with_cam.values())
    right = sum(a for a, _ in without.values())
    assert sum(n for _, n in with_cam.values()) == sum(n for _, n in without.values()) == 77
    # the 2D stripe rule tells yellow from the others, not blue from orange (the four big orange cones): the
    # camera does; and the map is at least as right as the CNN's held-out accuracy (0.96) says a window is
    assert with_cam["orange"][0] > without["orange"][0]
    assert right_cam >= right and right_cam >= 0.95 * 77
    assert err_cam < err + 0.005  # the colour does not cost pose accuracy (5 mm)
