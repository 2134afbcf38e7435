import json
from pathlib import Path

import numpy as np
import pytest
from conftest import make_drive

from graphloc.core.rejections import LogReadError
from graphloc.geo import Datum
from graphloc.io.trajectory_files import detect_format, read_trajectory, write_trajectory
from graphloc.types import Trajectory


@pytest.fixture
def traj():
    gt, _ = make_drive(120)
    cov = np.tile(np.diag([1e-4, 1e-4, 4e-4, 0.04, 0.09, 0.25]), (len(gt), 1, 1))
    cov[:, 3, 4] = cov[:, 4, 3] = 0.01
    return Trajectory(gt.timestamps, gt.poses, cov, datum=Datum(42.3758, -71.1474, 12.0))


@pytest.mark.parametrize("name,fmt", [("a.tum", "tum"), ("a.kitti", "kitti"), ("a.csv", "csv"), ("a.geojson", "geojson")])
def test_round_trip(tmp_path, traj, name, fmt):
    p = write_trajectory(traj, tmp_path / name)
    assert detect_format(p) == fmt
    back = read_trajectory(p)
    assert len(back) == len(traj)
    assert np.max(np.abs(back.timestamps - traj.timestamps)) < 1e-6
    tol = 2e-5 if fmt == "geojson" else 1e-5
    assert np.max(np.abs(back.positions - traj.positions)) < tol
    assert np.max(np.abs(back.rotations - traj.rotations)) < 1e-6
    assert back.datum == traj.datum  # every local-coordinate file records its datum
    if fmt in ("csv", "geojson"):
        assert np.allclose(back.covariances, traj.covariances, atol=1e-9)


def test_geojson_is_wgs84(tmp_path, traj):
    p = write_trajectory(traj, tmp_path / "a.geojson")
    doc = json.loads(p.read_text())
    line = doc["features"][0]["geometry"]
    assert line["type"] == "LineString"
    lon, lat, _ = line["coordinates"][0]
    assert abs(lat - 42.3758) < 0.01 and abs(lon + 71.1474) < 0.01
    pts = [f for f in doc["features"] if f["geometry"]["type"] == "Point"]
    assert len(pts) == len(traj) and "covariance" in pts[0]["properties"]


def test_tum_readable_by_evo(tmp_path, traj):
    from evo.tools import file_interface

    p = write_trajectory(traj, tmp_path / "a.tum")
    e = file_interface.read_tum_trajectory_file(str(p))
    assert np.allclose(e.positions_xyz, traj.positions, atol=1e-5)


def test_kitti_without_times_uses_frame_index(tmp_path, traj):
    p = write_trajectory(traj, tmp_path / "b.kitti")
    (tmp_path / "b.kitti.times.txt").unlink()
    back = read_trajectory(p)
    assert np.array_equal(back.timestamps, np.arange(len(traj)))


def test_bad_files_name_the_line(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("0 0 0 0 0 0 0 1\n1 0 0 nan 0 0 0 1\n")
    with pytest.raises(LogReadError, match="line 2"):
        read_trajectory(p)
    p.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n")
    with pytest.raises(LogReadError, match="line 2"):
        read_trajectory(p, "tum")
    p.write_text("0 0 0 0 0 0 0 0\n")
    with pytest.raises(LogReadError, match="quaternion"):
        read_trajectory(p)
    q = tmp_path / "pos.csv"
    q.write_text("a,b\n1,2\n")
    with pytest.raises(LogReadError, match="'t' column"):
        read_trajectory(q)


def test_gtsam_gps_csv():
    import gtsam

    tr = read_trajectory(Path(gtsam.findExampleDataFile("KittiGps_converted.txt")), "csv")
    assert len(tr) == 470
    assert -115 < tr.positions[:, 0].min() < -113 and 409 < tr.positions[:, 0].max() < 411


def test_kitti_without_datum_drops_a_stale_sidecar(tmp_path, traj):
    p = write_trajectory(traj, tmp_path / "c.kitti")
    assert (tmp_path / "c.kitti.datum.json").exists()
    write_trajectory(Trajectory(traj.timestamps, traj.poses), p)  # the same name again, no datum this time
    assert not (tmp_path / "c.kitti.datum.json").exists() and read_trajectory(p).datum is None
