"""CARMEN reader against the real Radish/Freiburg logs (counts from the dataset notes in data/SOURCES.md)."""

from __future__ import annotations

import bz2
import math
from pathlib import Path

import numpy as np
import pytest

from graphloc.core.rejections import LogReadError
from graphloc.io.carmen import CarmenLog, CarmenScan, planar_pose, read_relations
from graphloc.io.source import open_source
from graphloc.types import WheelOdometry

DATA = Path(__file__).resolve().parents[1] / "data" / "real" / "radish_2d_laser"


@pytest.fixture(scope="module")
def aces() -> tuple[CarmenLog, list]:
    src = CarmenLog(DATA / "aces.clf.bz2")
    return src, src.read_all()


@pytest.fixture(scope="module")
def intel() -> tuple[CarmenLog, list]:
    src = CarmenLog(DATA / "intel.clf.bz2")
    return src, src.read_all()


def test_aces_counts_and_max_range(aces):
    src, msgs = aces
    assert src.lines["FLASER"] == 7374 and src.lines["ODOM"] == 7375
    assert src.counts["lidar"] == 7374 and src.counts["odom"] == 7375  # no scan odometry: ODOM lines exist
    assert src.rejections.total() == 0
    assert src.max_range == 50.0 and src.max_range_source == "inferred"
    assert src.params["simulator_num_readings"] == "180"
    assert src.params["robot_frontlaser_offset"] == "0.0"
    assert src.time_backwards.total() == 0
    assert src.duplicate_stamps["ODOM"] == 1
    scans = [m for m in msgs if isinstance(m, CarmenScan)]
    # every no-return beam is out of the points, kept in the ranges
    n_sat = sum(int(np.count_nonzero(s.ranges >= 49.9)) for s in scans)
    assert n_sat == src.beams_no_return and n_sat >= 11139
    assert sum(s.n_points for s in scans) == 180 * len(scans) - n_sat
    assert max(float(np.hypot(s.points[:, 0], s.points[:, 1]).max()) for s in scans if s.n_points) < 49.9


def test_flaser_points_are_planar_polar(aces):
    _, msgs = aces
    scan = next(m for m in msgs if isinstance(m, CarmenScan))
    assert scan.origin == "aces.clf.bz2:15"
    # first FLASER line of aces.clf, beams 0..2 and its poses, read here independently
    with bz2.open(DATA / "aces.clf.bz2", "rt") as fh:
        line = next(ln for ln in fh if ln.startswith("FLASER"))
    tok = line.split()
    ranges = np.array(tok[2:182], dtype=float)
    assert scan.t == float(tok[-3]) == 70.2899
    np.testing.assert_array_equal(scan.ranges, ranges)
    angles = -math.pi / 2 + np.arange(180) * math.pi / 180  # CARMEN: 1 deg steps from -90 deg
    np.testing.assert_allclose(scan.angles, angles, atol=1e-15)
    keep = ranges < 49.9
    expect = np.column_stack([ranges * np.cos(angles), ranges * np.sin(angles), np.zeros(180)])[keep]
    np.testing.assert_allclose(scan.points, expect, atol=1e-12)
    assert scan.n_points == 178  # this line has two 50.00 (no-return) readings
    assert np.count_nonzero(ranges == 50.0) == 2
    np.testing.assert_allclose(scan.odom_pose, planar_pose(*map(float, tok[185:188])), atol=1e-15)
    assert scan.odom_pose[2, 3] == 0.0 and scan.points[:, 2].max() == 0.0


def test_odom_message(aces):
    _, msgs = aces
    od = msgs[0]
    assert isinstance(od, WheelOdometry) and od.origin == "aces.clf.bz2:14"
    # ODOM -0.000602 0.012727 -1.570796 0 0 0 70.179699
    assert od.t == 70.179699
    np.testing.assert_allclose(od.pose[:2, 3], [-0.000602, 0.012727])
    assert math.isclose(math.atan2(od.pose[1, 0], od.pose[0, 0]), -1.570796, abs_tol=1e-12)
    np.testing.assert_array_equal(od.twist, np.zeros(6))
    # ACES and Intel log tv = rv = 0 throughout; the fr-clinic test checks non-zero speeds


def test_relations_match_scan_stamps(aces):
    _, msgs = aces
    rel = read_relations(DATA / "aces.relations")
    assert len(rel) == 1279 and rel.delta.shape == (1279, 6)
    stamps = np.array([m.t for m in msgs if isinstance(m, CarmenScan)])
    assert 90.239599 in stamps
    assert np.isin(rel.t1, stamps).all() and np.isin(rel.t2, stamps).all()
    assert rel.t1[0] == 90.239599 and rel.t2[0] == 90.719599
    np.testing.assert_allclose(rel.delta[0], [0.422330, -0.000750, 0, 0, 0, 0.017260])


def test_relations_bad_row_names_line_and_field(tmp_path):
    p = tmp_path / "bad.relations"
    p.write_text("1 2 0 0 0 0 0 0\n3 4 0 x 0 0 0 0\n")
    with pytest.raises(LogReadError, match=r"line 2, field dy"):
        read_relations(p)


def test_intel_counts_and_backwards_stamps(intel):
    src, msgs = intel
    assert src.lines["FLASER"] == 13631 and src.lines["ODOM"] == 26915
    assert src.counts["lidar"] == 13631 and src.counts["odom"] == 26915
    assert src.time_backwards["FLASER"] == 631
    assert src.time_backwards["ODOM"] == 602
    assert src.rejections.total() == 0
    assert src.max_range == 81.83
    # file order kept: origins increase even where the stamps go back
    lines = [int(m.origin.rsplit(":", 1)[1]) for m in msgs]
    assert lines == sorted(lines)
    st = np.array([m.t for m in msgs if m.kind == "lidar"])
    assert int(np.count_nonzero(np.diff(st) < 0)) == 631


def test_intel_reject_mode_counts_time_backwards():
    src = CarmenLog(DATA / "intel.clf.bz2", time_order="reject")
    msgs = src.read_all()
    # a message older than the last kept one of its kind is dropped, and every drop is counted
    assert src.rejections["time_backwards"] >= 631
    # each scan's odometry pose is a message of its own (ScanOdometry), ordered and counted like its scan
    assert len(msgs) + src.rejections.total() == 2 * 13631 + 26915
    assert src.counts["scan_odom"] == src.counts["lidar"]
    for kind in ("lidar", "odom", "scan_odom"):
        st = np.array([m.t for m in msgs if m.kind == kind])
        assert np.all(np.diff(st) > 0)


def test_robotlaser1_fr_clinic():
    src = CarmenLog(DATA / "fr-clinic_robotlaser.clf.bz2")
    msgs = src.read_all()
    assert src.lines["ROBOTLASER1"] == 6917
    assert src.counts["lidar"] == 6917 and src.counts["odom"] == 6917  # no ODOM lines: robot pose yielded
    assert src.rejections.total() == 0
    scans = [m for m in msgs if isinstance(m, CarmenScan)]
    s0, s1 = scans[0], scans[1]
    assert len(s0.ranges) == 181 and len(s1.ranges) == 180
    assert s0.angles[0] == -1.570796 and math.isclose(s0.angles[-1], -1.570796 + 180 * 0.017453)
    assert s1.angles[0] == -1.566433
    assert s0.max_range == 81.9 and src.max_range_source == "line"
    # 81.83 and 81.91 are the SICK no-return codes here: none of them becomes a point
    assert max(float(np.hypot(s.points[:, 0], s.points[:, 1]).max(initial=0)) for s in scans) < 81.81
    assert src.beams_no_return == sum(int(np.count_nonzero(s.ranges >= 81.8 + 1e-9)) for s in scans)
    # the laser sits 0.22 m ahead of the robot centre (laser_pose vs robot pose, second line)
    body_T_laser = np.linalg.inv(s1.odom_pose) @ s1.laser_pose
    np.testing.assert_allclose(body_T_laser[:2, 3], [0.22, 0.0], atol=1e-5)
    odo = [m for m in msgs if isinstance(m, WheelOdometry)]
    assert odo[0].t == s0.t and odo[0].origin == s0.origin
    # a line away from the start, read here independently: robot pose and tv/rv after the remissions
    # (this log has tv = rv = 0 throughout; the synthetic test below checks non-zero speeds)
    with bz2.open(DATA / "fr-clinic_robotlaser.clf.bz2", "rt") as fh:
        rows = [ln.split() for ln in fh]
    k = next(i for i, tok in enumerate(rows) if abs(float(tok[-10])) > 1.0)  # robot y beyond 1 m
    tok = rows[k]
    n = int(tok[8])
    m = int(tok[9 + n])
    robot = [float(v) for v in tok[13 + n + m : 16 + n + m]]
    assert odo[k].t == float(tok[-3]) and odo[k].origin == f"fr-clinic_robotlaser.clf.bz2:{k + 1}"
    np.testing.assert_allclose(odo[k].pose, planar_pose(*robot), atol=1e-15)
    np.testing.assert_allclose(odo[k].twist, [float(tok[-8]), 0, 0, 0, 0, float(tok[-7])])
    np.testing.assert_allclose(scans[k].odom_pose, odo[k].pose)


def test_truncated_bz2_is_counted_not_fatal(tmp_path):
    raw = (DATA / "aces.clf.bz2").read_bytes()
    p = tmp_path / "aces_cut.clf.bz2"
    p.write_bytes(raw[:300_000])
    src = CarmenLog(p)
    msgs = src.read_all()
    assert src.rejections["truncated_stream"] == 1
    assert "aces_cut.clf.bz2" in src.stream_error and src.rejections.examples["truncated_stream"]
    assert src.rejections["truncated_line"] == 1
    assert 0 < len(msgs) < 7374 + 7375
    full_lines = [int(m.origin.rsplit(":", 1)[1]) for m in msgs]
    assert full_lines == sorted(full_lines)


def test_malformed_lines_are_counted(tmp_path):
    good_odom = "ODOM 1.0 2.0 0.5 0.1 -0.2 0.0 10.0 nohost 0.0"
    beams = " ".join(["1.00"] * 180)
    good_scan = f"FLASER 180 {beams} 1 2 0.5 1 2 0.5 10.05 nohost 0.05"
    lines = [
        "# comment",
        "PARAM robot_front_laser_max 30.0 nohost 0",
        good_odom,
        good_scan,
        "ODOM 1.0 2.0 0.5 0.1 0.0 10.1 nohost 0.1",  # one field short
        good_odom.replace("2.0", "abc"),  # non-numeric
        f"FLASER 180 {beams} 1 2 nan 1 2 0.5 10.2 nohost 0.2",  # non-finite pose
        f"FLASER 181 {beams} 1 2 0.5 1 2 0.5 10.3 nohost 0.3",  # count disagrees with fields
        "TRUEPOS 1 2 3 1 2 3 10.4 nohost 0.4",
        good_scan.replace("10.05", "10.5"),
    ]
    p = tmp_path / "small.clf"
    p.write_text("\n".join(lines) + "\n")
    assert CarmenLog.can_open(p)
    src = open_source(p)
    msgs = src.read_all()
    assert isinstance(src, CarmenLog)
    assert [m.kind for m in msgs] == ["odom", "scan_odom", "lidar", "scan_odom", "lidar"]
    assert src.rejections.counts == {
        "wrong_field_count": 2, "non_numeric": 1, "non_finite": 1, "unsupported_message": 1,
    }
    assert src.max_range == 30.0 and src.max_range_source == "param"
    assert msgs[2].origin == "small.clf:4" and msgs[2].n_points == 180
    assert msgs[1].origin == "small.clf:4" and msgs[1].t == msgs[2].t  # the scan record's odometry pose
    np.testing.assert_array_equal(msgs[0].twist, [0.1, 0, 0, 0, 0, -0.2])
    np.testing.assert_allclose(msgs[0].pose, planar_pose(1.0, 2.0, 0.5))


def test_missing_file_is_a_log_read_error(tmp_path):
    with pytest.raises(LogReadError, match="no such file"):
        CarmenLog(tmp_path / "nope.clf")
