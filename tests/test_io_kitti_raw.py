"""KittiRawSource on tiny drives written here in the exact KITTI raw layout (no KITTI data is bundled)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from graphloc.core.rejections import LogReadError
from graphloc.io.kitti_raw import KittiRawSource, parse_kitti_timestamp, sweep_fraction
from graphloc.io.source import open_source
from graphloc.types import GnssStatus

EPOCH_13_02_25 = 1317042145  # `date -u -d "2011-09-26 13:02:25" +%s`

# first oxts line of 2011_09_26_drive_0001 as the KITTI raw file has it (lat..yaw), rest real-looking
OXTS0 = (
    "49.015003823272 8.4342971002335 116.43032836914 0.035752 0.00903 -0.6811 "
    "-4.1567339331213 3.4075022437197 5.3724070485364 -0.15108528284848 0.1029187002778 "
    "-0.3000066593 0.1217869218 9.8271538213 -0.3014049735 0.0983765311 9.8187089082 "
    "-0.0052087658 0.0073398044 0.0013064966 -0.0050720419 0.0068853812 0.0024101536 "
    "0.43116328494542 0.11040594831681 4 10 4 4 0"
)
OXTS3 = OXTS0.replace("49.015003823272", "49.015010000000").replace(" 4 10 4 4 0", " 4 11 6 6 6")
CALIB_IMU_TO_VELO = """calib_time: 25-May-2012 16:47:16
R: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 2.024406e-03 1.482454e-02 9.998881e-01
T: -8.086759e-01 3.195559e-01 -7.997231e-01
"""
CALIB_VELO_TO_CAM = """calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""

# frame 0: points at known azimuths (front, left, right, rear-left, ...)
FRAME0 = np.array(
    [[10, 0, 0.5, 0.1], [0, 10, -1, 0.2], [0, -10, -1.5, 0.3], [-10, 10, 0.25, 0.4], [3, -3, 0, 0.5]], dtype="<f4"
)
FRAME1 = np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 0.1], [4, 5, 6, 0.7], [7, np.inf, 1, 0.2], [8, 9, 1, 0.9]], dtype="<f4")
FRAME3 = np.array([[5, 5, 0, 0.25], [-5, -5, 0, 0.75]], dtype="<f4")
VELO_TS = ["2011-09-26 13:02:25.951199337", "2011-09-26 13:02:26.051018477", "2011-09-26 13:02:26.150850512",
           "2011-09-26 13:02:26.250682137", "2011-09-26 13:02:26.200000000"]  # frame 4 goes backwards
VELO_START = ["2011-09-26 13:02:25.899669806", "2011-09-26 13:02:25.999431909", "2011-09-26 13:02:26.099281321",
              "2011-09-26 13:02:26.199099474", "2011-09-26 13:02:26.298931250"]
VELO_END = ["2011-09-26 13:02:26.002981006", "2011-09-26 13:02:26.102773214", "2011-09-26 13:02:26.202603461",
            "2011-09-26 13:02:26.302420823", "2011-09-26 13:02:26.402253211"]
OXTS_TS = ["2011-09-26 13:02:25.964389445", "2011-09-26 13:02:26.064258133", "2011-09-26 13:02:26.164120154",
           "2011-09-26 13:02:26.263976598"]


def _drive(root: Path, name: str = "2011_09_26_drive_0001_sync") -> Path:
    date = root / "2011_09_26"
    drive = date / name
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    (drive / "oxts" / "data").mkdir(parents=True)
    (date / "calib_imu_to_velo.txt").write_text(CALIB_IMU_TO_VELO)
    (date / "calib_velo_to_cam.txt").write_text(CALIB_VELO_TO_CAM)
    v = drive / "velodyne_points"
    for fn, lines in (("timestamps.txt", VELO_TS), ("timestamps_start.txt", VELO_START), ("timestamps_end.txt", VELO_END)):
        (v / fn).write_text("\n".join(lines) + "\n")
    FRAME0.tofile(v / "data" / "0000000000.bin")
    FRAME1.tofile(v / "data" / "0000000001.bin")
    (v / "data" / "0000000002.bin").write_bytes(FRAME3.tobytes() + b"\x00" * 8)  # 40 bytes: truncated
    FRAME3.tofile(v / "data" / "0000000003.bin")
    FRAME3.tofile(v / "data" / "0000000004.bin")
    o = drive / "oxts"
    (o / "timestamps.txt").write_text("\n".join(OXTS_TS) + "\n")
    (o / "data" / "0000000000.txt").write_text(OXTS0 + "\n")
    (o / "data" / "0000000001.txt").write_text(OXTS0.rsplit(" ", 1)[0] + "\n")  # 29 fields
    (o / "data" / "0000000002.txt").write_text(OXTS0.replace("-0.6811", "abc") + "\n")  # yaw not a number
    (o / "data" / "0000000003.txt").write_text(OXTS3 + "\n")
    return drive


def _ns(text: str) -> int:
    hms, frac = text.split(".")
    sec = EPOCH_13_02_25 + (int(hms[-2:]) - 25) + 60 * (int(hms[-5:-3]) - 2)
    return sec * 1_000_000_000 + int(frac)


def test_timestamp_parsing_is_exact():
    assert parse_kitti_timestamp("2011-09-26 13:02:25.964389445") == 1317042145964389445
    assert parse_kitti_timestamp("2011-09-26 13:02:25.5") == 1317042145500000000
    assert parse_kitti_timestamp("2011-09-26 13:02:25") == 1317042145000000000
    assert parse_kitti_timestamp("2011-09-26 13:02:25.964389445") / 10**9 == 1317042145.964389445
    with pytest.raises(ValueError):
        parse_kitti_timestamp("2011-09-26T13:02:25")


def test_sweep_fraction_convention():
    pts = np.array([[-1.0, 1e-9], [0, 1], [1, 0], [0, -1], [-1, -1e-9]])
    np.testing.assert_allclose(sweep_fraction(pts, "cw"), [0, 0.25, 0.5, 0.75, 1], atol=1e-9)
    np.testing.assert_allclose(sweep_fraction(pts, "ccw"), [1, 0.75, 0.5, 0.25, 0], atol=1e-9)


def test_sync_drive_exact_readback(tmp_path):
    drive = _drive(tmp_path)
    src = open_source(drive)
    assert isinstance(src, KittiRawSource)
    msgs = src.read_all()
    assert dict(src.counts) == {"lidar": 3, "gnss": 2, "imu": 2}
    r = src.rejections
    assert r.to_dict().keys() == {"truncated_bin", "nan_points", "malformed_oxts", "time_backwards"}
    assert r["truncated_bin"] == 1 and r["nan_points"] == 2 and r["malformed_oxts"] == 2 and r["time_backwards"] == 1
    assert r.examples["truncated_bin"] == [
        "2011_09_26_drive_0001_sync/velodyne_points/data/0000000002.bin:2: 40 bytes is not a multiple of 16"
    ]
    assert r.examples["time_backwards"] == ["2011_09_26_drive_0001_sync/velodyne_points/data/0000000004.bin:4"]
    assert r.examples["nan_points"] == ["2011_09_26_drive_0001_sync/velodyne_points/data/0000000001.bin:1"]
    bad = r.examples["malformed_oxts"]
    assert bad[0] == "2011_09_26_drive_0001_sync/oxts/data/0000000001.txt:1: 29 fields, expected 30"
    assert bad[1] == "2011_09_26_drive_0001_sync/oxts/data/0000000002.txt:2, field yaw: 'abc' is not a number"

    t = [m.t for m in msgs]
    assert t == sorted(t)
    assert [m.kind for m in msgs] == ["lidar", "gnss", "imu", "lidar", "lidar", "gnss", "imu"]

    scans = [m for m in msgs if m.kind == "lidar"]
    s0, s1, s3 = scans
    assert s0.frame_id == "velo" and s0.t == _ns(VELO_TS[0]) / 10**9 and s3.t == _ns(VELO_TS[3]) / 10**9
    np.testing.assert_array_equal(s0.points, FRAME0[:, :3].astype(np.float64))
    np.testing.assert_array_equal(s0.intensity, FRAME0[:, 3].astype(np.float64))
    t0, t1 = _ns(VELO_START[0]) / 10**9, _ns(VELO_END[0]) / 10**9
    frac = np.array([0.5, 0.25, 0.75, 0.125, 0.625])  # front, left, right, rear-left, front-right (clockwise)
    np.testing.assert_allclose(s0.point_times, t0 + frac * (t1 - t0), atol=1e-6)
    assert s0.point_times.min() >= t0 and s0.point_times.max() <= t1
    assert s1.n_points == 3
    np.testing.assert_array_equal(s1.points, [[1, 2, 3], [4, 5, 6], [8, 9, 1]])
    np.testing.assert_array_equal(s1.intensity, FRAME1[[0, 2, 4], 3].astype(np.float64))
    assert s1.origin == "2011_09_26_drive_0001_sync/velodyne_points/data/0000000001.bin:1"

    fixes = [m for m in msgs if m.kind == "gnss"]
    f0, f3 = fixes
    assert f0.t == 1317042145.964389445 and f0.origin.endswith("oxts/data/0000000000.txt:0")
    assert (f0.lat, f0.lon, f0.alt) == (49.015003823272, 8.4342971002335, 116.43032836914)
    assert f0.status == GnssStatus.SBAS and f3.status == GnssStatus.RTK_FIXED  # posmode 4 and 6
    assert f0.num_satellites == 10 and f3.num_satellites == 11
    s = 0.43116328494542
    np.testing.assert_allclose(f0.covariance_enu, np.diag([s**2, s**2, (2 * s) ** 2]))
    assert f0.speed_mps == pytest.approx(np.hypot(-4.1567339331213, 3.4075022437197))
    assert f0.course_rad == pytest.approx(np.arctan2(3.4075022437197, -4.1567339331213))

    imus = [m for m in msgs if m.kind == "imu"]
    i0 = imus[0]
    assert i0.frame_id == "imu" and i0.t == f0.t
    np.testing.assert_array_equal(i0.accel, [-0.3000066593, 0.1217869218, 9.8271538213])
    np.testing.assert_array_equal(i0.gyro, [-0.0052087658, 0.0073398044, 0.0013064966])
    roll, pitch, yaw = 0.035752, 0.00903, -0.6811
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(Rotation.from_quat(i0.orientation_xyzw).as_matrix(), Rz @ Ry @ Rx, atol=1e-12)

    T = src.calibration["velo_T_imu"]
    np.testing.assert_array_equal(T[:3, 3], [-8.086759e-01, 3.195559e-01, -7.997231e-01])
    assert T[0, 0] == 9.999976e-01 and T[2, 1] == 1.482454e-02 and np.array_equal(T[3], [0, 0, 0, 1])
    assert src.calibration["cam0_T_velo"][0, 1] == -9.999714e-01


def test_sensor_selection(tmp_path):
    drive = _drive(tmp_path)
    src = KittiRawSource(drive, sensors=("gnss",))
    src.read_all()
    assert dict(src.counts) == {"gnss": 2} and src.rejections.total() == 2  # the two malformed oxts lines


def test_extract_layout_ascii_without_start_end(tmp_path):
    drive = tmp_path / "2011_09_26" / "2011_09_26_drive_0001_extract"
    v, o = drive / "velodyne_points", drive / "oxts"
    (v / "data").mkdir(parents=True)
    (o / "data").mkdir(parents=True)
    (v / "timestamps.txt").write_text("2011-09-26 13:02:25.951199337\n2011-09-26 13:02:26.051018477\n\n")
    np.savetxt(v / "data" / "0000000000.txt", FRAME0, fmt="%.6f")
    (v / "data" / "0000000001.txt").write_text("1.0 2.0 3.0\n")  # 3 columns
    (v / "data" / "0000000005.txt").write_text("1.0 2.0 3.0 0.5\n")  # no stamp line 5
    stamps = [f"2011-09-26 13:02:25.{k:02d}0000000" for k in range(95, 100)] + ["2011-09-26 13:02:25.990000000"]
    (o / "timestamps.txt").write_text("\n".join(stamps) + "\n")  # 100 Hz, last one duplicates #4
    for k in range(6):
        (o / "data" / f"{k:010d}.txt").write_text(OXTS0 + "\n")
    src = KittiRawSource(drive)
    msgs = src.read_all()
    assert dict(src.counts) == {"lidar": 1, "gnss": 5, "imu": 5}
    r = src.rejections
    assert r["malformed_velodyne_txt"] == 1 and r["malformed_timestamp"] == 1 and r["no_timestamp"] == 1
    assert r["duplicate_stamp"] == 1 and r.total() == 4
    assert r.examples["no_timestamp"] == ["2011_09_26_drive_0001_extract/velodyne_points/data/0000000005.txt:5"]
    (scan,) = [m for m in msgs if m.kind == "lidar"]
    assert scan.point_times is None and scan.t == 1317042145.951199337
    np.testing.assert_allclose(scan.points, FRAME0[:, :3], atol=1e-6)
    imu_t = [m.t for m in msgs if m.kind == "imu"]
    np.testing.assert_allclose(np.diff(imu_t), 0.01, atol=1e-6)


def test_missing_frame_and_missing_timestamps(tmp_path):
    drive = _drive(tmp_path)
    (drive / "velodyne_points" / "data" / "0000000003.bin").unlink()
    src = KittiRawSource(drive, sensors=("lidar",))
    src.read_all()
    assert src.rejections["missing_frame"] == 1 and dict(src.counts) == {"lidar": 3}  # frame 4 is no longer behind
    (drive / "oxts" / "timestamps.txt").unlink()
    with pytest.raises(LogReadError) as exc:
        KittiRawSource(drive)
    assert str(drive / "oxts" / "timestamps.txt") in str(exc.value)
    with pytest.raises(LogReadError, match="no velodyne_points/ or oxts/"):
        KittiRawSource(tmp_path)


def test_bad_calibration_names_file_and_field(tmp_path):
    drive = _drive(tmp_path)
    (drive.parent / "calib_imu_to_velo.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0\n")
    with pytest.raises(LogReadError) as exc:
        KittiRawSource(drive)
    assert "calib_imu_to_velo.txt" in str(exc.value) and "field T" in str(exc.value)
