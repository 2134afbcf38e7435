"""Localization in a saved map: `graphloc optimise` writes map.ply, the daemon's estimator registers each sweep against it.

A relocalization given 1 m and 2 deg off must be pulled onto the map, and stay on it, where LiDAR
odometry alone keeps the error and drifts on (no GNSS in either run).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import bavaria_drive


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    from test_online_server import SIM_YAML

    from graphloc.config.online import load_daemon_config
    from graphloc.io.source import open_source
    from graphloc.pipeline import OfflinePipeline
    from graphloc.run_outputs import write_run_outputs
    from priors import load_prior

    d = tmp_path_factory.mktemp("maploc")
    bavaria_drive(d / "sim", 150.0, 450)
    (d / "daemon.yaml").write_text(SIM_YAML)
    cfg, _ = load_daemon_config(d / "daemon.yaml")
    msgs = open_source(d / "sim" / "bag").read_all()
    res = OfflinePipeline(cfg, ["lidar", "imu", "gnss"], datum=load_prior(d / "sim" / "map_published.prior").datum).run(msgs)
    write_run_outputs(res, d / "map")
    return d, msgs


def _localize(d, msgs, use_map: bool):
    import gtsam

    from graphloc.config.online import load_daemon_config
    from graphloc.io.saved_map import load_saved_map
    from graphloc.online.estimator import OnlineEstimator

    sm = load_saved_map(d / "map")
    assert sm.datum is not None and sm.points is not None  # summary.json's datum, and map.ply
    cfg, online = load_daemon_config(d / "daemon.yaml")
    cfg.sensors.map.enabled = use_map
    est = OnlineEstimator(cfg, ["lidar", "imu"], online=online, mode="localization", saved_map=sm)
    est.relocalize(sm.trajectory.poses[0] @ gtsam.Pose3(gtsam.Rot3.Yaw(np.radians(2.0)), gtsam.Point3(0, 1.0, 0)).matrix())
    kf = [p for m in msgs for p in est.push(m) if p.source == "keyframe"]
    ts = np.array([p.t for p in kf])
    ok = (ts >= sm.trajectory.timestamps[0]) & (ts <= sm.trajectory.timestamps[-1]) & (ts > ts[0] + 3.0)
    ref = sm.trajectory.interpolate(ts[ok])
    P = np.array([p.pose for p in kf])[ok]
    err = np.linalg.norm(P[:, :2, 3] - ref.positions[:, :2], axis=1)
    yaw = np.degrees([np.arctan2(a[1, 0], a[0, 0]) - np.arctan2(b[1, 0], b[0, 0]) for a, b in zip(P, ref.poses)])
    return est, err, np.abs((yaw + 180) % 360 - 180)


def test_saved_map_holds_the_pose(mapped):
    d, msgs = mapped
    est, err, yaw = _localize(d, msgs, use_map=True)
    fe = est.frontends["map"]  # added by localization mode because the folder has a map.ply
    s = fe.summary()
    assert s["matched_keyframes"] > 0.95 * len(est.published) and sum(fe.rejections.counts.values()) <= 2
    # measured 0.32 m mean, 0.95 m max (along plain facades the map cannot pin the along-street position)
    assert err.mean() < 0.5 and err.max() < 1.3 and np.percentile(yaw, 95) < 0.5
    est0, err0, yaw0 = _localize(d, msgs, use_map=False)
    assert "map" not in est0.frontends
    assert err0.mean() > 2.0 and err0.mean() > 6 * err.mean()  # measured 4.3 m: the 1 m, 2 deg start error and drift


def test_bad_map_files_fail_clearly(tmp_path):
    from graphloc.core.rejections import LogReadError
    from graphloc.io.map_files import read_point_map

    with pytest.raises(LogReadError, match="no such point-cloud map"):
        read_point_map(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 5\n")  # truncated header
    with pytest.raises(LogReadError):
        read_point_map(bad)


def test_serve_map_replay_and_pose_from_the_command_line(mapped, tmp_path):
    """The same localization through the programs a user runs: `graphloc serve --map`, a relocalization
    posted over HTTP, `graphloc replay` streaming the drive, and `/pose` answering on the map."""
    import subprocess
    import sys

    import gtsam
    import httpx
    from conftest import REPO
    from test_online_server import TOKEN, Daemon

    from graphloc.io.saved_map import load_saved_map
    from graphloc.io.trajectory_files import read_trajectory

    d, _ = mapped
    sm = load_saved_map(d / "map")
    daemon = Daemon(tmp_path / "state", "--map", str(d / "map"), "--config", str(d / "daemon.yaml"),
                    "--sensors", "lidar,imu", token=TOKEN).start()
    try:
        r = daemon.get("/pose")
        assert r.status_code == 503 and r.json()["detail"] == "no pose yet"
        start = sm.trajectory.poses[0] @ gtsam.Pose3(gtsam.Rot3.Yaw(np.radians(2.0)), gtsam.Point3(0, 1.0, 0)).matrix()
        r = httpx.post(f"http://127.0.0.1:{daemon.port}/relocalize", json={"pose": start.reshape(-1).tolist()},
                       headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)
        assert r.status_code == 200 and r.json()["journaled"] is True
        out = tmp_path / "poses.tum"
        rep = subprocess.run([sys.executable, "-m", "graphloc.online.cli", "replay", str(d / "sim" / "bag"), "--port",
                              str(daemon.port), "--token", TOKEN, "--rate", "0", "-o", str(out)],
                             cwd=REPO, capture_output=True, text=True, timeout=600)
        assert rep.returncode == 0, rep.stderr
        assert " 0 rejected" in rep.stdout, rep.stdout
        got = daemon.get("/pose")
        assert got.status_code == 200
        p = got.json()
        assert p["frame"] == "world" and p["t"] <= sm.trajectory.timestamps[-1] + 1.0
        ref = sm.trajectory.interpolate(np.array([min(p["t"], sm.trajectory.timestamps[-1])]))
        assert np.linalg.norm(np.array(p["xyz"][:2]) - ref.positions[0, :2]) < 1.3
        kf = read_trajectory(out)
        ok = (kf.timestamps > kf.timestamps[0] + 3.0) & (kf.timestamps <= sm.trajectory.timestamps[-1])
        err = np.linalg.norm(kf.positions[ok, :2] - sm.trajectory.interpolate(kf.timestamps[ok]).positions[:, :2], axis=1)
        # the library run of the same drive measured 0.32 m mean; odometry alone keeps the 1 m start error (4.3 m mean)
        assert ok.sum() > 50 and err.mean() < 0.5 and err.max() < 1.3
    finally:
        daemon.stop()
