"""RosbagSource on the real robot_localization bags (ROS 1) and on a ROS 2 MCAP bag written here."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from graphloc.core.rejections import LogReadError
from graphloc.io.pointcloud2 import (
    PointCloud2Error,
    PointField,
    decode_pointcloud2,
    encode_pointcloud2,
    pointcloud2_msg,
)
from graphloc.io.rosbag import RosbagSource, point_times_absolute
from graphloc.io.source import open_source
from graphloc.types import GnssStatus

BAGS = Path(__file__).resolve().parents[1] / "data" / "real" / "ros1bags_robot_localization"
REPO = Path(__file__).resolve().parents[1]
TEST1_SHA256 = "fd759aa942a3ef549412ff724d15e7280a347a366996a012cf9079329ec28f4a"


def _bag(name: str) -> Path:
    """robot_localization's test bags: test1 is the bundled demo bag, test2 a copy under data/real."""
    return REPO / "data" / "bags" / "husky_test1.bag" if name == "test1.bag" else BAGS / name


@pytest.fixture(scope="module")
def test1():
    src = open_source(_bag("test1.bag"))
    return src, src.read_all()


# ---------------------------------------------------------------- real ROS 1 bags
def test_test1_counts_and_order(test1):
    src, msgs = test1
    assert isinstance(src, RosbagSource)
    assert src.topics_used == {"gnss": "/fix", "imu": "/imu/data", "odom": "/husky_velocity_controller/odom"}
    assert dict(src.counts) == {"imu": 11865, "odom": 3952, "gnss": 989}
    assert src.rejections.total() == 0  # SOURCE.md: all 989 fixes have status 1 (SBAS), stamps monotone per topic
    assert src.notes == [] and sum(src.stamp_fallbacks.values()) == 0
    t = np.array([m.t for m in msgs])
    assert np.all(np.diff(t) >= 0)
    assert t[0] == pytest.approx(1432235497.988949, abs=1e-6)  # first IMU header stamp, before its receive time
    assert msgs[0].origin == "husky_test1.bag:/imu/data#0"


def test_test1_values(test1):
    _, msgs = test1
    fixes = [m for m in msgs if m.kind == "gnss"]
    assert fixes[0].lat == pytest.approx(42.375812, abs=1e-6)
    assert fixes[0].lon == pytest.approx(-71.1473947, abs=1e-6)
    assert fixes[0].origin == "husky_test1.bag:/fix#0" and fixes[-1].origin == "husky_test1.bag:/fix#988"
    assert {f.status for f in fixes} == {GnssStatus.SBAS}
    cxx = np.array([f.covariance_enu[0, 0] for f in fixes])
    assert cxx.min() == pytest.approx(0.64) and cxx.max() == pytest.approx(2.89)  # SOURCE.md range
    np.testing.assert_allclose(fixes[0].covariance_enu, np.diag([0.81, 0.81, 3.24]))
    imus = [m for m in msgs if m.kind == "imu"]
    assert all(m.orientation_xyzw is not None for m in imus)
    assert all(abs(np.linalg.norm(m.orientation_xyzw) - 1) < 1e-3 for m in imus)
    assert imus[0].frame_id == "imu_link"
    assert np.linalg.norm(imus[0].accel) == pytest.approx(9.63, abs=0.02)  # gravity, at rest
    odo = [m for m in msgs if m.kind == "odom"]
    assert odo[-1].frame_id == "odom" and odo[-1].child_frame_id == "base_link"
    np.testing.assert_allclose(odo[-1].pose[:2, 3], [-15.7929, -19.6731], atol=1e-4)  # SOURCE.md final odom
    assert np.allclose(odo[-1].pose[:3, :3] @ odo[-1].pose[:3, :3].T, np.eye(3))
    assert odo[-1].pose_covariance.shape == (6, 6) and odo[-1].pose_covariance[5, 5] == pytest.approx(0.03)


def test_test2_counts():
    src = RosbagSource(_bag("test2.bag"))
    msgs = src.read_all()
    assert dict(src.counts) == {"imu": 3061, "odom": 3060}
    assert src.rejections.total() == 0
    assert msgs[0].t == pytest.approx(47.58)


def test_topic_selection_and_missing_topic():
    src = RosbagSource(_bag("test1.bag"), topics={"gnss": "/fix"})
    src.read_all()
    assert dict(src.counts) == {"gnss": 989}
    with pytest.raises(LogReadError) as exc:
        RosbagSource(_bag("test1.bag"), topics={"gnss": "/gps/fix"})
    text = str(exc.value)
    assert "'/gps/fix'" in text and "test1.bag" in text and "/fix (sensor_msgs/msg/NavSatFix, 989 msgs)" in text
    with pytest.raises(LogReadError, match="has type sensor_msgs/msg/Imu"):
        RosbagSource(_bag("test1.bag"), topics={"gnss": "/imu/data"})
    with pytest.raises(LogReadError, match="unknown sensor kind 'radar'"):
        RosbagSource(_bag("test1.bag"), topics={"radar": "/fix"})


def test_truncated_bag_is_a_log_read_error(tmp_path):
    data = _bag("test1.bag").read_bytes()
    cut = tmp_path / "half.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogReadError) as exc:
        RosbagSource(cut).read_all()
    assert str(cut) in str(exc.value) and "cannot open bag" in str(exc.value)


def test_corrupt_chunk_is_counted_not_raised(tmp_path):
    """Index intact, one bz2 chunk (the 5th of 10) overwritten: it is skipped with its 1763 messages counted,
    the chunks before and after it are read (16806 - 1763 = 15043 messages)."""
    data = bytearray(_bag("test1.bag").read_bytes())
    data[700_000:705_000] = b"\xff" * 5000
    bad = tmp_path / "corrupt.bag"
    bad.write_bytes(bytes(data))
    src = RosbagSource(bad)
    msgs = src.read_all()
    assert dict(src.counts) == {"imu": 10619, "odom": 3539, "gnss": 885}
    assert src.rejections.total() == 1763 and src.rejections["damaged_chunk"] == 1763
    assert src.rejections.examples["damaged_chunk"][0].startswith("corrupt.bag: chunk at byte 613625, receive time")
    assert len(msgs) == 15043
    (t0, t1), = src.lost_time_ranges
    assert t0 == pytest.approx(1432235663.238, abs=1e-3) and t1 == pytest.approx(1432235704.733, abs=1e-3)
    assert sum(m.t > t1 for m in msgs) > 8000  # the five chunks after the damaged one


def test_bundled_demo_bag_is_test1():
    bundled = REPO / "data" / "bags" / "husky_test1.bag"
    assert bundled.stat().st_size == 1470835
    # sha256 of robot_localization's test/test1.bag at the commit data/SOURCES.md names
    assert hashlib.sha256(bundled.read_bytes()).hexdigest() == TEST1_SHA256


# ---------------------------------------------------------------- ROS 2 + MCAP written here
T0 = 1_700_000_000_000_000_000  # ns


def _write_mcap(root: Path, extra_topic: bool = True) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V3, Q, P = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Point"]

    def hdr(ns: int, frame: str):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def imu(ns: int, k: float, with_q: bool = True):
        return T["sensor_msgs/msg/Imu"](
            header=hdr(ns, "imu_link"),
            orientation=Q(x=0.0, y=0.0, z=np.sin(0.25), w=np.cos(0.25)),
            orientation_covariance=np.array([0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.02]) if with_q else np.array([-1.0] + [0.0] * 8),
            angular_velocity=V3(x=0.1 * k, y=0.0, z=-0.2),
            angular_velocity_covariance=np.eye(3).ravel() * 1e-4,
            linear_acceleration=V3(x=0.5, y=-0.1 * k, z=9.81),
            linear_acceleration_covariance=np.eye(3).ravel() * 1e-2,
        )

    def fix(ns: int, status: int, lat: float):
        return T["sensor_msgs/msg/NavSatFix"](
            header=hdr(ns, "gps"),
            status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
            latitude=lat, longitude=8.4342971002335, altitude=116.43,
            position_covariance=np.array([4.0, 0.5, 0, 0.5, 9.0, 0, 0, 0, 16.0]), position_covariance_type=3,
        )

    def odom(ns: int, x: float):
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=P(x=x, y=2.0, z=0.0),
                                             orientation=Q(x=0.0, y=0.0, z=np.sin(np.pi / 4), w=np.cos(np.pi / 4))),
            covariance=np.arange(36, dtype=np.float64),
        )
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V3(x=1.5, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.3)),
            covariance=np.eye(6).ravel() * 0.1,
        )
        return T["nav_msgs/msg/Odometry"](header=hdr(ns, "odom"), child_frame_id="base_link", pose=pose, twist=twist)

    def cloud(ns: int, k: int, nan: bool = False):
        n = 8
        x = np.arange(n, dtype=np.float32) + 10 * k
        y = np.full(n, 2.0, np.float32)
        z = np.linspace(-1, 1, n).astype(np.float32)
        if nan:
            x[1] = np.nan
            y[4] = np.inf
        cols = {"x": x, "y": y, "z": z, "intensity": np.arange(n, dtype=np.float32) * 3,
                "t": (np.arange(n, dtype=np.uint32) * 12_500_000), "ring": (np.arange(n) % 4).astype(np.uint16)}
        return pointcloud2_msg(ts, encode_pointcloud2(cols), ns, "os_lidar")

    ms = 1_000_000
    # (receive ns, topic, msg): receive order is file order; header stamps jitter across topics
    recs = [
        (T0 + 5 * ms, "/imu", imu(T0, 0)),
        (T0 + 6 * ms, "/points", cloud(T0 - 90 * ms, 0)),  # lidar stamped at sweep start, arrives late
        (T0 + 7 * ms, "/fix", fix(T0 + 1 * ms, 0, 49.015003823272)),
        (T0 + 15 * ms, "/imu", imu(T0 + 10 * ms, 1)),
        (T0 + 16 * ms, "/odom", odom(T0 + 12 * ms, 1.0)),
        (T0 + 25 * ms, "/imu", imu(T0 + 20 * ms, 2, with_q=False)),
        (T0 + 26 * ms, "/imu", imu(T0 + 20 * ms, 3)),  # duplicate stamp
        (T0 + 27 * ms, "/imu", imu(T0 + 15 * ms, 4)),  # backwards
        (T0 + 30 * ms, "/fix", fix(T0 + 30 * ms, -1, 49.0)),  # no fix
        (T0 + 35 * ms, "/fix", fix(T0 + 34 * ms, 2, 49.015003823272)),  # GBAS
        (T0 + 40 * ms, "/points", cloud(T0 + 10 * ms, 1, nan=True)),
        (T0 + 45 * ms, "/odom", odom(0, 2.0)),  # zero header stamp: receive time is used
        (T0 + 50 * ms, "/points", cloud(T0 + 20 * ms, 2)),
    ]
    path = root / "synthetic_bag"
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        types = {"/imu": "sensor_msgs/msg/Imu", "/points": "sensor_msgs/msg/PointCloud2",
                 "/fix": "sensor_msgs/msg/NavSatFix", "/odom": "nav_msgs/msg/Odometry"}
        conns = {t: w.add_connection(t, ty, typestore=ts) for t, ty in types.items()}
        if extra_topic:  # a second, shorter Imu topic: auto-detection must pick /imu and say so
            conns["/imu_slow"] = w.add_connection("/imu_slow", "sensor_msgs/msg/Imu", typestore=ts)
            recs.append((T0 + 60 * ms, "/imu_slow", imu(T0 + 60 * ms, 9)))
        for recv, topic, msg in recs:
            w.write(conns[topic], recv, ts.serialize_cdr(msg, types.get(topic, "sensor_msgs/msg/Imu")))
    return path


@pytest.fixture(scope="module")
def mcap_bag(tmp_path_factory):
    return _write_mcap(tmp_path_factory.mktemp("mcap"))


def test_mcap_roundtrip(mcap_bag):
    assert (mcap_bag / "metadata.yaml").exists() and list(mcap_bag.glob("*.mcap"))
    src = open_source(mcap_bag)
    assert isinstance(src, RosbagSource)
    assert src.topics_used == {"lidar": "/points", "gnss": "/fix", "imu": "/imu", "odom": "/odom"}
    assert len(src.notes) == 1 and "/imu_slow (1)" in src.notes[0]
    msgs = src.read_all()
    assert dict(src.counts) == {"lidar": 3, "gnss": 2, "imu": 3, "odom": 2}
    assert src.rejections["duplicate_stamp"] == 1 and src.rejections["time_backwards"] == 1
    assert src.rejections["no_fix"] == 1 and src.rejections["nan_points"] == 2
    assert src.rejections.total() == 5
    assert src.rejections.examples["time_backwards"] == ["synthetic_bag:/imu#4"]
    assert src.rejections.examples["nan_points"] == ["synthetic_bag:/points#1"]
    assert src.stamp_fallbacks == {"/odom": 1}
    t = [m.t for m in msgs]
    assert t == sorted(t)
    assert [m.kind for m in msgs][:3] == ["lidar", "imu", "gnss"]  # lidar stamp (T0-90ms) first though read second

    scans = [m for m in msgs if m.kind == "lidar"]
    s0 = scans[0]
    assert s0.frame_id == "os_lidar" and s0.origin == "synthetic_bag:/points#0"
    np.testing.assert_array_equal(s0.points[:, 0], np.arange(8))
    np.testing.assert_allclose(s0.points[:, 2], np.linspace(-1, 1, 8).astype(np.float32))
    np.testing.assert_array_equal(s0.intensity, np.arange(8) * 3.0)
    np.testing.assert_array_equal(s0.ring, np.arange(8) % 4)
    # Ouster-style uint32 ns offsets -> absolute seconds from the header stamp
    np.testing.assert_allclose(s0.point_times - s0.t, np.arange(8) * 0.0125, atol=1e-6)
    assert s0.t == pytest.approx((T0 - 90_000_000) / 1e9)
    s1 = scans[1]
    assert s1.n_points == 6  # x[1] NaN and y[4] inf dropped
    np.testing.assert_array_equal(s1.points[:, 0], [10, 12, 13, 15, 16, 17])
    np.testing.assert_array_equal(s1.ring, [0, 2, 3, 1, 2, 3])

    fixes = [m for m in msgs if m.kind == "gnss"]
    assert [f.status for f in fixes] == [GnssStatus.SINGLE, GnssStatus.RTK_FLOAT]
    assert fixes[0].lat == 49.015003823272 and fixes[0].lon == 8.4342971002335 and fixes[0].alt == 116.43
    np.testing.assert_array_equal(fixes[0].covariance_enu, [[4, 0.5, 0], [0.5, 9, 0], [0, 0, 16]])
    assert fixes[1].origin == "synthetic_bag:/fix#2"

    imus = [m for m in msgs if m.kind == "imu"]
    assert imus[0].orientation_xyzw is not None and imus[2].orientation_xyzw is None
    np.testing.assert_allclose(imus[0].orientation_xyzw, [0, 0, np.sin(0.25), np.cos(0.25)])
    np.testing.assert_array_equal(imus[1].gyro, [0.1, 0, -0.2])
    np.testing.assert_array_equal(imus[1].accel, [0.5, -0.1, 9.81])
    np.testing.assert_array_equal(imus[0].orientation_covariance, np.diag([0.01, 0.01, 0.02]))

    odo = [m for m in msgs if m.kind == "odom"]
    np.testing.assert_allclose(odo[0].pose[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_array_equal(odo[0].pose[:3, 3], [1, 2, 0])
    np.testing.assert_array_equal(odo[0].twist, [1.5, 0, 0, 0, 0, 0.3])
    np.testing.assert_array_equal(odo[0].pose_covariance, np.arange(36.0).reshape(6, 6))
    assert odo[1].t == pytest.approx((T0 + 45_000_000) / 1e9)  # receive-time fallback


def test_bare_mcap_file_and_topic_filter(mcap_bag):
    mcap = next(mcap_bag.glob("*.mcap"))
    src = RosbagSource(mcap, topics={"lidar": "/points", "imu": "/imu_slow"})
    msgs = src.read_all()
    assert dict(src.counts) == {"lidar": 3, "imu": 1}
    assert src.rejections.total() == 2  # only the NaN/inf points of scan 1
    assert msgs[-1].origin == f"{mcap.name}:/imu_slow#0"


def test_bag_without_usable_topic(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    path = tmp_path / "strings"
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        w.write(c, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    with pytest.raises(LogReadError) as exc:
        RosbagSource(path)
    assert "no usable topic" in str(exc.value) and "/chatter (std_msgs/msg/String, 1 msgs)" in str(exc.value)


# ---------------------------------------------------------------- PointCloud2 codec
def test_pointcloud2_layouts():
    cols = {"x": np.array([1.5, -2.0], np.float32), "y": np.array([3.0, 4.0], np.float32),
            "z": np.array([0.25, 0.5], np.float64), "tag": np.array([-3, 7], np.int8)}
    for big in (False, True):
        enc = encode_pointcloud2(cols, is_bigendian=big)
        assert enc.point_step == 4 + 4 + 8 + 1 and [f.datatype for f in enc.fields] == [7, 7, 8, 1]
        dec = decode_pointcloud2(enc.data.tobytes(), enc.fields, enc.point_step, enc.width, 1, enc.row_step, big)
        for k, v in cols.items():
            np.testing.assert_array_equal(dec[k], v)
    # a padded layout as drivers write it: x,y,z at 0,4,8, 4 pad bytes, intensity at 16, point_step 32,
    # organised 2 rows x 2 points with 8 bytes of row padding
    fields = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7), PointField("intensity", 16, 7)]
    rows = np.zeros((2, 2 * 32 + 8), np.uint8)
    vals = np.arange(16, dtype="<f4").reshape(4, 4)
    for i in range(4):
        r, c = divmod(i, 2)
        rows[r, c * 32 : c * 32 + 12] = vals[i, :3].view(np.uint8)
        rows[r, c * 32 + 16 : c * 32 + 20] = vals[i, 3:].view(np.uint8)
    dec = decode_pointcloud2(rows.tobytes(), fields, 32, 2, 2, 72)
    np.testing.assert_array_equal(dec["intensity"], vals[:, 3])
    np.testing.assert_array_equal(dec["z"], vals[:, 2])
    with pytest.raises(PointCloud2Error, match="needs 144"):
        decode_pointcloud2(rows.tobytes()[:100], fields, 32, 2, 2, 72)
    with pytest.raises(PointCloud2Error, match="unknown PointField datatype 9"):
        decode_pointcloud2(rows.tobytes(), [PointField("x", 0, 9)], 32, 2, 2, 72)
    with pytest.raises(PointCloud2Error, match="exceeds point_step"):
        decode_pointcloud2(rows.tobytes(), [PointField("x", 30, 7)], 32, 2, 2, 72)


def test_point_time_normalisation():
    stamp = 1_700_000_000.5
    np.testing.assert_allclose(point_times_absolute(np.array([0, 50_000_000], np.uint32), stamp), [stamp, stamp + 0.05])
    np.testing.assert_allclose(point_times_absolute(np.array([-0.05, 0.0], np.float32), stamp), [stamp - 0.05, stamp])
    np.testing.assert_allclose(point_times_absolute(np.array([stamp, stamp + 0.1]), stamp), [stamp, stamp + 0.1])
    ns = np.array([1_700_000_000_500_000_000, 1_700_000_000_600_000_000], dtype=np.float64)
    np.testing.assert_allclose(point_times_absolute(ns, stamp), [stamp, stamp + 0.1], atol=1e-6)
    # sim-time bags: a stamp of 47 s and offsets of 0.05 s are still offsets
    np.testing.assert_allclose(point_times_absolute(np.array([0.0, 0.05], np.float32), 47.0), [47.0, 47.05], atol=1e-7)


def test_ros1_velodyne_layout(tmp_path):
    """A ROS 1 bag with velodyne_pointcloud's padded PointXYZIRT (time: float32 s after the stamp)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                   "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                   "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})
    pts = np.zeros(4, dt)
    pts["x"], pts["y"], pts["z"] = [1, 2, 3, 4], [0, 1, 0, -1], [0.5, 0, 0, 0]
    pts["intensity"], pts["ring"], pts["time"] = [5, 6, 7, 8], [0, 15, 3, 7], [-0.1, -0.05, -0.025, 0.0]
    F = ts.types["sensor_msgs/msg/PointField"]
    fields = [F(name=n, offset=o, datatype=d, count=1)
              for n, o, d in (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4), ("time", 24, 7))]
    Time, Header = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    msg = ts.types["sensor_msgs/msg/PointCloud2"](
        header=Header(seq=0, stamp=Time(sec=100, nanosec=500_000_000), frame_id="velodyne"),
        height=1, width=4, fields=fields, is_bigendian=False, point_step=32, row_step=128,
        data=pts.view(np.uint8).copy(), is_dense=True)
    bag = tmp_path / "velodyne.bag"
    with Writer(bag) as w:
        c = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.write(c, 100_600_000_000, ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    src = open_source(bag)
    (scan,) = src.read_all()
    assert src.topics_used == {"lidar": "/velodyne_points"} and scan.frame_id == "velodyne"
    np.testing.assert_array_equal(scan.points, np.stack([pts["x"], pts["y"], pts["z"]], 1).astype(np.float64))
    np.testing.assert_array_equal(scan.intensity, [5, 6, 7, 8])
    np.testing.assert_array_equal(scan.ring, [0, 15, 3, 7])
    np.testing.assert_allclose(scan.point_times, 100.5 + np.array([-0.1, -0.05, -0.025, 0.0]), atol=1e-7)


def test_not_a_bag(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_text("this is not a rosbag\n")
    with pytest.raises(LogReadError, match="junk.bag: cannot open bag"):
        open_source(junk)


def _two_imu_bag(path: Path, n_a: int, n_b: int) -> Path:
    """A ROS 2 bag with two sensor_msgs/Imu topics of n_a and n_b messages."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        for topic, n in (("/imu/data", n_a), ("/imu/data_raw", n_b)):
            c = w.add_connection(topic, "sensor_msgs/msg/Imu", typestore=ts)
            for k in range(n):
                ns = T0 + k * 10_000_000
                hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                               frame_id="imu_link")
                v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.81)
                m = T["sensor_msgs/msg/Imu"](header=hdr, orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                                             orientation_covariance=np.array([-1.0] + [0.0] * 8), angular_velocity=v,
                                             angular_velocity_covariance=np.zeros(9), linear_acceleration=v,
                                             linear_acceleration_covariance=np.zeros(9))
                w.write(c, ns, ts.serialize_cdr(m, "sensor_msgs/msg/Imu"))
    return path


def test_two_like_imu_topics_are_refused_naming_the_config_field(tmp_path):
    """Raw and filtered IMU at one rate: the reader does not guess; it names both and input.topics."""
    bag = _two_imu_bag(tmp_path / "two_imus", 20, 20)
    with pytest.raises(LogReadError) as exc:
        RosbagSource(bag)
    msg = str(exc.value)
    assert "/imu/data (20 msgs)" in msg and "/imu/data_raw (20 msgs)" in msg and "input: {topics: {imu:" in msg
    src = RosbagSource(bag, topics={"imu": "/imu/data_raw"})  # named: read, and only that one
    assert len(src.read_all()) == 20 and src.topics_used == {"imu": "/imu/data_raw"}


def test_a_clearly_busier_topic_is_picked_and_the_choice_said(tmp_path):
    bag = _two_imu_bag(tmp_path / "busy_imu", 30, 10)  # 30 > 2 x 10: the busier stream is the sensor
    src = RosbagSource(bag)
    assert src.topics_used == {"imu": "/imu/data"}
    assert len(src.notes) == 1 and "more than twice" in src.notes[0] and "/imu/data_raw (10)" in src.notes[0]
