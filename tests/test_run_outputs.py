"""What `graphloc optimise` leaves in its folder: a pose at every scan (keyframes apart), the resolved config
that repeats the run bit for bit, and an ATE against a ground truth in the ground truth's frame."""

import bz2
import json

import numpy as np
import pytest
import yaml
from conftest import BUNDLED, bavaria_drive
from pyproj import Transformer
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.config import GraphlocConfig, load_config
from graphloc.eval.evaluate import evaluate_relations
from graphloc.eval.frames import express_in
from graphloc.frontend.registry import resolve_config
from graphloc.io.trajectory_files import read_trajectory, write_trajectory
from graphloc.pipeline import OfflinePipeline
from graphloc.run_outputs import config_yaml
from graphloc.types import WheelOdometry

runner = CliRunner()
CARMEN = BUNDLED / "configs" / "carmen_2d.yaml"


def _aces_head(real_data, tmp_path, n_lines):
    with bz2.open(real_data / "radish_2d_laser" / "aces.clf.bz2", "rt") as fh:
        lines = [next(fh) for _ in range(n_lines)]
    p = tmp_path / "aces_head.clf"
    p.write_text("".join(lines))
    return p


# --- C: config.yaml ----------------------------------------------------------------------------

@pytest.mark.parametrize("path", [None, *sorted((BUNDLED / "configs").glob("*.yaml"))], ids=lambda p: getattr(p, "stem", "defaults"))
def test_config_yaml_holds_every_field_and_loads_back(tmp_path, path):
    cfg = resolve_config(load_config(path), ["lidar", "odom", "imu", "gnss"])
    text = config_yaml(cfg, ["lidar", "odom"])
    (tmp_path / "c.yaml").write_text(text)
    back = load_config(tmp_path / "c.yaml")
    data = yaml.safe_load(text)

    def keys(model, d, prefix=""):  # every field of every section is written, defaults included
        from pydantic import BaseModel

        for name in type(model).model_fields:
            assert name in d, f"{prefix}{name} missing"
            v = getattr(model, name)
            if isinstance(v, BaseModel):
                keys(v, d[name], f"{prefix}{name}.")

    keys(cfg, data)
    assert back.sensors.default == ["lidar", "odom"]
    assert back.sensors.imu.orientation == cfg.sensors.imu.orientation != "auto"  # what the run resolved
    for section in ("input", "keyframes", "smoother", "eval"):
        assert getattr(back, section) == getattr(cfg, section)
    for sensor in ("lidar", "odom", "imu", "gnss", "landmarks", "map"):
        assert getattr(back.sensors, sensor) == getattr(cfg.sensors, sensor)


def test_config_yaml_repeats_the_run_bit_for_bit(real_data, tmp_path, monkeypatch):
    """``optimise LOG -c OUT/config.yaml`` repeats the run that wrote it: the same config bytes, the same stamps,
    the same poses to 1e-9.

    KISS-ICP is asked for one registration thread here, but once TBB has run on every core in this process (an
    earlier test) two runs of the *same* config can still differ in their last printed digits (7 of 14 916
    KITTI numbers on this log, by up to 1e-11; odometry-only runs are identical), so the poses are compared
    as numbers; graphloc's lidar section has no field for the thread count yet.
    """
    import kiss_icp.config as kiss_config

    load = kiss_config.load_config

    def one_thread(*a, **k):
        c = load(*a, **k)
        c.registration.max_num_threads = 1
        return c

    monkeypatch.setattr(kiss_config, "load_config", one_thread)
    log = _aces_head(real_data, tmp_path, 2500)
    a, b = tmp_path / "a", tmp_path / "b"
    r = runner.invoke(app, ["optimise", str(log), "-c", str(CARMEN), "--sensors", "lidar,odom", "-o", str(a)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["optimise", str(log), "-c", str(a / "config.yaml"), "-o", str(b)])
    assert r.exit_code == 0, r.output
    for name in ("trajectory.kitti.times.txt", "config.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("trajectory.tum", "trajectory.kitti", "keyframes.tum"):
        pa, pb = (np.loadtxt(d / name) for d in (a, b))
        assert pa.shape == pb.shape and np.abs(pa - pb).max() < 1e-9, name
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["sensors"] == sb["sensors"] == ["lidar", "odom"] and sa["factors"] == sb["factors"]
    assert sa["config_not_round_tripped"] == [] or all(f.startswith("sensors.buildings.") for f in sa["config_not_round_tripped"])
    written = load_config(a / "config.yaml")
    assert written.keyframes.trigger == "lidar" and written.sensors.lidar.voxel_size == 0.25  # carmen_2d's own values
    assert written.sensors.gnss == GraphlocConfig().sensors.gnss  # and the defaults of what it did not name


# --- B: a pose at every scan ----------------------------------------------------------------------

def test_trajectory_at_every_scan_scores_as_the_bench(real_data, tmp_path):
    """`graphloc eval OUT/trajectory.tum aces.relations` is the bench's figure (laser + wheel with its loops closed,
    bench/bench_loop_closure.py: 0.0612 m; 0.0951 m without the closures)."""
    d = real_data / "radish_2d_laser"
    out = tmp_path / "aces"
    r = runner.invoke(app, ["optimise", str(d / "aces.clf.bz2"), "-c", str(CARMEN), "--sensors", "lidar,odom", "-o", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    dense, kf = read_trajectory(out / "trajectory.tum"), read_trajectory(out / "keyframes.tum")
    assert len(dense) == s["n_poses"] == s["frontends"]["lidar"]["accepted"] > 5 * len(kf)
    assert len(kf) == s["n_keyframes"]
    assert len(read_trajectory(out / "trajectory.kitti")) == len(dense)
    r = runner.invoke(app, ["eval", str(out / "trajectory.tum"), str(d / "aces.relations"), "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["n_used"] == 1279 and res["n_missing"] == 0
    # bench/bench_loop_closure.py on the dense trajectory: 0.0612 m; KISS-ICP's threads make it vary by ~1e-4
    assert abs(res["translation_abs"]["mean"] - 0.0612) < 0.002
    assert f"{res['translation_abs']['mean']:.4f} ±" in r.output
    assert s["loops"]["accepted"] >= 15
    # the keyframes alone miss most relations: why trajectory.tum holds every scan
    assert evaluate_relations(kf, d / "aces.relations")["n_used"] < 100


def test_without_lidar_a_pose_at_every_odometry_message():
    n, dt = 1000, 0.02  # 20 s of odometry at 50 Hz; a keyframe at most every 0.5 s
    t = 100.0 + dt * np.arange(n)
    yaw = 0.05 * np.arange(n) * dt * 2
    xy = np.cumsum(2.0 * dt * np.column_stack([np.cos(yaw), np.sin(yaw)]), axis=0)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    P[:, :2, 3] = xy
    msgs = [WheelOdometry(t=float(t[i]), pose=P[i], origin=f"odom#{i}") for i in range(n)]
    cfg = GraphlocConfig()
    cfg.sensors.odom.use = "pose"
    cfg.keyframes.min_interval_s = 0.5
    res = OfflinePipeline(cfg, ["odom"]).run(msgs)
    dense = res.dense_trajectory()
    assert len(res.trajectory) < n / 20 and len(dense) == n
    assert np.array_equal(dense.timestamps, t)
    want = np.linalg.inv(P[0]) @ P  # odometry alone: the optimised track is the odometry from its first pose
    assert np.max(np.abs(dense.poses - want)) < 1e-6
    on_kf = np.isin(dense.timestamps, res.trajectory.timestamps)
    assert np.max(np.abs(dense.poses[on_kf] - res.trajectory.poses)) < 1e-12


# --- A: ATE in the ground truth's frame ----------------------------------------------------------

_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)


def _enu_axes(lat, lon):
    la, lo = np.radians(lat), np.radians(lon)
    return np.array([[-np.sin(lo), np.cos(lo), 0.0],
                     [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                     [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])


def _tum(path):
    """Numbers and datum of a TUM file, read with numpy and json only."""
    rows = np.loadtxt(path, comments="#")
    head = next(ln for ln in path.read_text().splitlines() if ln.startswith("# graphloc-datum "))
    d = json.loads(head.split(" ", 2)[2])
    return rows[:, 0], rows[:, 1:4], (d["lat0"], d["lon0"], d["h0"])


def _to_ecef(datum, enu):
    lat, lon, h = datum
    return np.array(_TO_ECEF.transform(lon, lat, h)) + enu @ _enu_axes(lat, lon)


def _from_ecef(datum, ecef):
    lat, lon, h = datum
    return (ecef - np.array(_TO_ECEF.transform(lon, lat, h))) @ _enu_axes(lat, lon).T


def _independent(est_path, gt_path, max_dt):
    et, ep, ed = _tum(est_path)
    rt, rp, rd = _tum(gt_path)
    e_all = _from_ecef(rd, _to_ecef(ed, ep))
    k = np.clip(np.searchsorted(rt, et), 1, len(rt) - 1)
    k = np.where(np.abs(rt[k - 1] - et) <= np.abs(rt[k] - et), k - 1, k)
    ok = np.abs(rt[k] - et) <= max_dt
    e, r = e_all[ok], rp[k[ok]]
    d = e - r
    out = {"absolute": np.sqrt(np.mean(np.sum(d**2, 1))), "absolute_h": np.sqrt(np.mean(np.sum(d[:, :2] ** 2, 1))),
           "absolute_v": np.sqrt(np.mean(d[:, 2] ** 2))}
    me, mr = e.mean(0), r.mean(0)
    U, _, Vt = np.linalg.svd((r - mr).T @ (e - me))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    d = (R @ (e - me).T).T + mr - r
    out["se3"] = np.sqrt(np.mean(np.sum(d**2, 1)))
    out["naive"] = np.sqrt(np.mean(np.sum((ep[ok] - r) ** 2, 1)))  # the numbers compared as if in one frame
    return out


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """200 m simulated through data/sim/bavaria_small.osm: ground truth at the OSM datum, not the first fix's."""
    return bavaria_drive(tmp_path_factory.mktemp("bavaria") / "sim", 200.0, columns=180)


def _printed(output: str, label: str) -> float:
    line = next(ln for ln in output.splitlines() if ln.startswith(label))
    return float(line.split(":")[1].split()[0])


def test_optimise_gt_in_another_datum(drive, tmp_path):
    """The run's datum is its first fix, the ground truth's the map's: compared in one frame, they agree with
    an independent pyproj + numpy computation from the written files."""
    out = tmp_path / "run"
    r = runner.invoke(app, ["optimise", str(drive.bag), "--sensors", "odom,imu,gnss", "--gt", str(drive.ground_truth),
                            "-o", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["datum"] != json.loads((drive.out_dir / "manifest.json").read_text())["datum"]
    ind = _independent(out / "trajectory.tum", drive.ground_truth, 0.05)
    assert ind["naive"] > 40.0  # what the old code printed: the distance between the two datums, mostly
    assert ind["absolute"] < 30.0 and ind["absolute_h"] < 10.0
    printed_abs = _printed(r.output, "ATE absolute (no alignment) RMSE")
    printed_se3 = _printed(r.output, "ATE SE3-aligned RMSE")
    assert abs(printed_abs - ind["absolute"]) < 0.01 and abs(printed_se3 - ind["se3"]) < 0.01
    assert abs(s["ate_absolute_rmse_m"] - ind["absolute"]) < 1e-4 and abs(s["ate_se3_rmse_m"] - ind["se3"]) < 1e-4
    assert abs(s["ate"]["absolute"]["horizontal"]["rmse"] - ind["absolute_h"]) < 1e-4
    assert abs(s["ate"]["absolute"]["vertical"]["rmse"] - ind["absolute_v"]) < 1e-4
    assert s["ate_headline"] == "absolute" and s["ate"]["absolute"]["lateral"] is not None
    assert r.output.index("ATE absolute") < r.output.index("ATE SE3-aligned")
    html = (out / "report.html").read_text()
    assert "ATE absolute (no alignment) RMSE" in html and "ATE SE3-aligned RMSE" in html
    assert "longitudinal / lateral" in html

    # the same ground truth written at the run's datum: the same figures (within 1 mm)
    gt = read_trajectory(drive.ground_truth)
    moved = tmp_path / "gt_at_run_datum"
    moved.mkdir()
    from graphloc.geo import Datum

    write_trajectory(express_in(gt, Datum.from_dict(s["datum"])), moved / "gt.tum")
    r2 = runner.invoke(app, ["eval", str(out / "trajectory.tum"), str(moved / "gt.tum"), "--max-dt", "0.05",
                             "--json", str(tmp_path / "r2.json")])
    assert r2.exit_code == 0, r2.output
    e2 = json.loads((tmp_path / "r2.json").read_text())["ate"]
    assert not e2["frames"]["estimate_re_expressed_in_reference_datum"]
    assert abs(e2["absolute"]["rmse"] - s["ate_absolute_rmse_m"]) < 1e-3
    assert abs(e2["se3"]["rmse"] - s["ate_se3_rmse_m"]) < 1e-3

    # a ground truth with no datum anywhere: refused before the run, in one line
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "gt.tum").write_text("".join(ln + "\n" for ln in drive.ground_truth.read_text().splitlines()
                                         if not ln.startswith("# graphloc-datum")))
    r3 = runner.invoke(app, ["optimise", str(drive.bag), "--sensors", "odom,imu,gnss", "--gt", str(bare / "gt.tum"),
                             "-o", str(tmp_path / "run3")])
    assert r3.exit_code == 2 and "--gt-datum" in r3.output and not (tmp_path / "run3").exists()
