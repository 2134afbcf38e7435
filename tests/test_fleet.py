"""``graphloc optimise-many`` on a local Ray with 2 workers: three logs of three kinds and a corrupt one.

Each good log's folder must be what ``graphloc optimise`` writes for it alone (the same trajectories to 1e-9,
the same config.yaml bytes), the corrupt log must be listed with the reader's reason while the others finish,
and a second call must skip the three (same bytes, same config) and rerun none.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import yaml
from conftest import BUNDLED, bavaria_drive
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.fleet.ledger import Ledger, log_sha256, may_skip
from graphloc.fleet.runner import FleetError, log_names

runner = CliRunner()
HUSKY = BUNDLED / "bags" / "husky_test1.bag"
CARMEN_CFG = BUNDLED / "configs" / "carmen_2d.yaml"
SIM_CFG = BUNDLED / "configs" / "sim_urban.yaml"

# a 16 x 10 m room with two pillars: (x0, y0, x1, y1) wall segments
_BOX = [(0, 0, 16, 0), (16, 0, 16, 10), (16, 10, 0, 10), (0, 10, 0, 0)]
_PILLARS = [(5, 3, 6, 4), (10, 6, 11.5, 7)]
WALLS = np.array(_BOX + [s for (a, b, c, d) in _PILLARS for s in ((a, b, c, b), (c, b, c, d), (c, d, a, d), (a, d, a, b))],
                 dtype=float)


def carmen_room_log(path, n: int = 150, seed: int = 3):
    """A CARMEN log (FLASER lines, 180 beams over 180 deg, 5 Hz) of a robot circling in a room: ranges cast
    against the walls, the logged odometry drifting from the true path."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.2
    a = 2 * math.pi * t / t[-1]
    x, y = 8 + 5 * np.cos(a), 5 + 3 * np.sin(a)
    th = a + math.pi / 2
    beams = -math.pi / 2 + np.radians(np.arange(180))
    ox, oy, oth = x * 1.02 + 0.01 * t, y * 1.02, th + 0.002 * t  # scale error and drift of the odometry
    lines = []
    for i in range(n):
        ang = th[i] + beams
        dx, dy = np.cos(ang)[:, None], np.sin(ang)[:, None]
        ax, ay = WALLS[:, 0] - x[i], WALLS[:, 1] - y[i]
        sx, sy = WALLS[:, 2] - WALLS[:, 0], WALLS[:, 3] - WALLS[:, 1]
        den = dx * sy - dy * sx
        with np.errstate(divide="ignore", invalid="ignore"):
            r = (ax * sy - ay * sx) / den
            u = (ax * dy - ay * dx) / den
        ok = (np.abs(den) > 1e-12) & (r > 0) & (u >= 0) & (u <= 1)
        ranges = np.where(ok, r, np.inf).min(axis=1) + rng.normal(0, 0.01, 180)
        pose = f"{ox[i]:.6f} {oy[i]:.6f} {oth[i]:.6f}"
        lines.append(f"FLASER 180 {' '.join(f'{v:.3f}' for v in ranges)} {pose} {pose} {100 + t[i]:.6f} sim {t[i]:.6f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_names_are_unique_by_rule(tmp_path):
    a, b = tmp_path / "d1" / "bag", tmp_path / "d2" / "bag"
    assert log_names([HUSKY, tmp_path / "aces.clf.bz2", a, b]) == ["husky_test1", "aces", "d1-bag", "d2-bag"]
    with pytest.raises(FleetError, match="given twice"):
        log_names([a, a])


def test_log_hash_reads_the_bytes_not_the_stamps(tmp_path):
    import os

    p = tmp_path / "a.clf"
    p.write_bytes(b"FLASER 0 0 0 0 0 0 0 1.0 h 1.0\n")
    h0, st = log_sha256(p), p.stat()
    p.write_bytes(b"FLASER 0 0 0 0 0 0 0 2.0 h 1.0\n")  # same size
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))  # and the same mtime
    assert log_sha256(p) != h0
    d = tmp_path / "bag"
    d.mkdir()
    (d / "x.mcap").write_bytes(b"12")
    h1 = log_sha256(d)
    (d / "x.mcap").rename(d / "y.mcap")
    assert log_sha256(d) != h1  # a folder's hash covers its file names


def _table(out):
    with open(out / "fleet.csv") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}


def test_three_logs_and_a_corrupt_one_on_two_workers(tmp_path):
    husky_cfg = yaml.safe_load((BUNDLED / "configs" / "husky.yaml").read_text())
    husky_cfg["sensors"]["default"] = ["odom", "imu"]
    (tmp_path / "husky_fast.yaml").write_text(yaml.safe_dump(husky_cfg))
    # the drive without its 3D LiDAR: KISS-ICP registers on every core (TBB, no thread-count field in graphloc's
    # lidar section), so two plain `graphloc optimise` runs of a 3D LiDAR log differ in the KITTI file's last digits
    # (measured: up to 1e-8 on this drive); without it, and with the 2D CARMEN scans, a run repeats to 1e-9
    sim_cfg = yaml.safe_load(SIM_CFG.read_text())
    sim_cfg["sensors"]["default"] = ["odom", "imu", "gnss"]
    sim_cfg["keyframes"] = {"trigger": "odom", "min_distance_m": 1.0, "max_interval_s": 1.0}
    (tmp_path / "sim_no_lidar.yaml").write_text(yaml.safe_dump(sim_cfg))
    sim = bavaria_drive(tmp_path / "drive", 60.0)
    carmen = carmen_room_log(tmp_path / "room.clf")
    broken = tmp_path / "broken.bag"
    broken.write_bytes(np.random.default_rng(0).bytes(4000))
    rules = [f"*husky*={tmp_path / 'husky_fast.yaml'}", f"*.clf={CARMEN_CFG}", f"*/bag={tmp_path / 'sim_no_lidar.yaml'}"]
    args = ["optimise-many", str(HUSKY), str(carmen), str(sim.bag), str(broken), "-o", str(tmp_path / "fleet"),
            "--gt-beside", "ground_truth.tum", "--local-cpus", "2", "--cpus-per-log", "1"]
    for r in rules:
        args += ["--config-for", r]
    r = runner.invoke(app, args)
    assert r.exit_code == 1, r.output  # one log failed; the others ran
    rows = _table(tmp_path / "fleet")
    assert {k: v["status"] for k, v in rows.items()} == {"husky_test1": "ok", "room": "ok", "bag": "ok",
                                                         "broken": "failed"}
    assert rows["broken"]["reason"].startswith(f"{broken}: cannot open bag")
    assert not (tmp_path / "fleet" / "broken").exists()  # a failed run leaves no folder
    assert float(rows["bag"]["ate_se3_rmse_m"]) < 1.0 and rows["husky_test1"]["ate_se3_rmse_m"] == ""
    assert "broken.bag: cannot open bag" in (tmp_path / "fleet" / "fleet.html").read_text()

    # each folder is the single command's: same poses, same resolved config
    singles = {"husky_test1": (HUSKY, tmp_path / "husky_fast.yaml", []), "room": (carmen, CARMEN_CFG, []),
               "bag": (sim.bag, tmp_path / "sim_no_lidar.yaml", ["--gt", str(sim.ground_truth)])}
    for name, (log, cfg, extra) in singles.items():
        one = tmp_path / "single" / name
        r = runner.invoke(app, ["optimise", str(log), "-c", str(cfg), "-o", str(one), *extra])
        assert r.exit_code == 0, r.output
        many = tmp_path / "fleet" / name
        assert (many / "config.yaml").read_bytes() == (one / "config.yaml").read_bytes(), name
        assert (many / "trajectory.kitti.times.txt").read_bytes() == (one / "trajectory.kitti.times.txt").read_bytes()
        for f in ("trajectory.tum", "trajectory.kitti", "keyframes.tum"):  # (KITTI: 4 near-zero entries of the
            a, b = np.loadtxt(many / f), np.loadtxt(one / f)  # planar log's rotations differ by 1e-21 between runs)
            assert a.shape == b.shape and len(a) > 20 and np.abs(a - b).max() < 1e-9, (name, f)
        sa, sb = (json.loads((d / "summary.json").read_text()) for d in (many, one))
        assert sa["factors"] == sb["factors"] and sa["n_keyframes"] == sb["n_keyframes"] == int(rows[name]["keyframes"])
        assert sorted(p.name for p in many.iterdir()) == sorted(p.name for p in one.iterdir())

    # the second call: the three skipped, the corrupt one tried again and listed again
    r = runner.invoke(app, args)
    assert r.exit_code == 1, r.output
    again = _table(tmp_path / "fleet")
    assert {k: v["status"] for k, v in again.items()} == {"husky_test1": "skipped", "room": "skipped",
                                                          "bag": "skipped", "broken": "failed"}
    assert again["bag"]["keyframes"] == rows["bag"]["keyframes"]
    assert "0 run, 3 skipped, 1 failed" in r.output
    ledger = Ledger.load(tmp_path / "fleet")
    for name in singles:  # a skipped entry keeps what the next call needs to skip again
        e = ledger.entries[name]
        assert may_skip(e, e["fingerprint"], tmp_path / "fleet" / name)
    (tmp_path / "fleet" / "room" / "config.yaml").write_text("changed by hand\n")
    e = ledger.entries["room"]
    assert not may_skip(e, e["fingerprint"], tmp_path / "fleet" / "room")  # a folder changed by hand is rerun
