"""ROS 2 bag (MCAP storage) writer for simulated sensors, with standard message types only.

One class, one job: turn simulator arrays into ``sensor_msgs``/``nav_msgs``/``tf2_msgs`` messages
(ROS 2 Humble definitions from rosbags' typestore) and write them through
``rosbag2.Writer(version=8, storage_plugin=MCAP)``. Every stamp (header and log time) comes from
the simulation clock, nothing from the wall clock, so the same seed gives the same bytes.
PointCloud2 bytes are made by :func:`graphloc.io.pointcloud2.encode_pointcloud2`, the same module
the project's reader decodes with, with fields ``x y z intensity`` (float32), ``t`` (uint32 ns
after the header stamp, Ouster's convention, which KISS-ICP and graphloc's reader both take) and
``ring`` (uint16).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..io.pointcloud2 import encode_pointcloud2, pointcloud2_msg

__all__ = ["SimBagWriter", "to_ns"]


def to_ns(t: float) -> int:
    """Seconds -> integer nanoseconds, rounded (not truncated: 0.1 s must be 100000000 ns)."""
    return int(round(float(t) * 1e9))


class SimBagWriter:
    """Context manager writing one bag directory ``path`` (must not exist)."""

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
        self._conns: dict[str, object] = {}
        self.counts: dict[str, int] = {}
        T = self.ts.types
        self._Time = T["builtin_interfaces/msg/Time"]
        self._Header = T["std_msgs/msg/Header"]

    def __enter__(self) -> "SimBagWriter":
        self._writer.open()
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    # --- plumbing ---------------------------------------------------------------------------------
    def _header(self, stamp_ns: int, frame_id: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self._Header(stamp=self._Time(sec=sec, nanosec=nsec), frame_id=frame_id)

    def _write(self, topic: str, msgtype: str, msg, log_ns: int) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.ts)
            self._conns[topic] = conn
        self._writer.write(conn, int(log_ns), self.ts.serialize_cdr(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _vec3(self, v):
        return self.ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _quat(self, q):
        return self.ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))

    # --- messages -----------------------------------------------------------------------------------
    def pointcloud(self, topic: str, stamp_ns: int, log_ns: int, frame_id: str, points: np.ndarray,
                   intensity: np.ndarray, t_offset_s: np.ndarray, ring: np.ndarray) -> None:
        cols = {
            "x": points[:, 0].astype(np.float32),
            "y": points[:, 1].astype(np.float32),
            "z": points[:, 2].astype(np.float32),
            "intensity": intensity.astype(np.float32),
            "t": np.round(np.asarray(t_offset_s) * 1e9).astype(np.uint32),
            "ring": ring.astype(np.uint16),
        }
        msg = pointcloud2_msg(self.ts, encode_pointcloud2(cols), stamp_ns, frame_id)
        self._write(topic, "sensor_msgs/msg/PointCloud2", msg, log_ns)

    def laserscan(self, topic: str, stamp_ns: int, log_ns: int, frame_id: str, ranges: np.ndarray,
                  intensities: np.ndarray, angle_min: float, angle_increment: float, time_increment: float,
                  scan_time: float, range_min: float, range_max: float) -> None:
        LS = self.ts.types["sensor_msgs/msg/LaserScan"]
        msg = LS(header=self._header(stamp_ns, frame_id), angle_min=float(angle_min),
                 angle_max=float(angle_min + angle_increment * (len(ranges) - 1)), angle_increment=float(angle_increment),
                 time_increment=float(time_increment), scan_time=float(scan_time), range_min=float(range_min),
                 range_max=float(range_max), ranges=np.asarray(ranges, np.float32),
                 intensities=np.asarray(intensities, np.float32))
        self._write(topic, "sensor_msgs/msg/LaserScan", msg, log_ns)

    def imu(self, topic: str, stamp_ns: int, frame_id: str, accel, gyro, accel_var: float, gyro_var: float) -> None:
        Imu = self.ts.types["sensor_msgs/msg/Imu"]
        no_orient = np.zeros(9)
        no_orient[0] = -1.0  # REP 145: no orientation estimate
        msg = Imu(header=self._header(stamp_ns, frame_id), orientation=self._quat([0, 0, 0, 1]),
                  orientation_covariance=no_orient, angular_velocity=self._vec3(gyro),
                  angular_velocity_covariance=np.diag([gyro_var] * 3).ravel(),
                  linear_acceleration=self._vec3(accel),
                  linear_acceleration_covariance=np.diag([accel_var] * 3).ravel())
        self._write(topic, "sensor_msgs/msg/Imu", msg, stamp_ns)

    def navsatfix(self, topic: str, stamp_ns: int, frame_id: str, lat: float, lon: float, alt: float,
                  cov_enu: Optional[np.ndarray], fix: bool) -> None:
        T = self.ts.types
        St = T["sensor_msgs/msg/NavSatStatus"]
        status = St(status=0 if fix else -1, service=1 | 8)  # GPS | Galileo
        cov = np.zeros(9) if cov_enu is None or not fix else np.asarray(cov_enu, dtype=np.float64).ravel()
        msg = T["sensor_msgs/msg/NavSatFix"](
            header=self._header(stamp_ns, frame_id), status=status,
            latitude=float(lat) if fix else float("nan"), longitude=float(lon) if fix else float("nan"),
            altitude=float(alt) if fix else float("nan"), position_covariance=cov,
            position_covariance_type=3 if fix else 0)
        self._write(topic, "sensor_msgs/msg/NavSatFix", msg, stamp_ns)

    def odometry(self, topic: str, stamp_ns: int, frame_id: str, child: str, xyyaw, v: float, w: float,
                 pose_var: tuple[float, float], twist_var: tuple[float, float]) -> None:
        T = self.ts.types
        x, y, yaw = (float(a) for a in xyyaw)
        pc = np.zeros((6, 6))
        pc[0, 0] = pc[1, 1] = pose_var[0]
        pc[5, 5] = pose_var[1]
        pc[2, 2] = pc[3, 3] = pc[4, 4] = 1e6  # not measured
        tc = np.zeros((6, 6))
        tc[0, 0] = twist_var[0]
        tc[5, 5] = twist_var[1]
        tc[1, 1] = tc[2, 2] = tc[3, 3] = tc[4, 4] = 1e-4  # non-holonomic: no side or vertical speed
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                           orientation=self._quat([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)]))
        twist = T["geometry_msgs/msg/Twist"](linear=self._vec3([v, 0, 0]), angular=self._vec3([0, 0, w]))
        msg = T["nav_msgs/msg/Odometry"](
            header=self._header(stamp_ns, frame_id), child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=pc.ravel()),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=tc.ravel()))
        self._write(topic, "nav_msgs/msg/Odometry", msg, stamp_ns)

    def image(self, topic: str, stamp_ns: int, frame_id: str, rgb: np.ndarray) -> None:
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        h, w = rgb.shape[:2]
        msg = self.ts.types["sensor_msgs/msg/Image"](header=self._header(stamp_ns, frame_id), height=h, width=w,
                                                      encoding="rgb8", is_bigendian=0, step=3 * w,
                                                      data=rgb.reshape(-1))
        self._write(topic, "sensor_msgs/msg/Image", msg, stamp_ns)

    def tf_static(self, topic: str, stamp_ns: int, parent: str, transforms: dict[str, np.ndarray]) -> None:
        """body_T_sensor extrinsics as tf2 static transforms (parent -> each child frame)."""
        from scipy.spatial.transform import Rotation

        T = self.ts.types
        out = []
        for child, M in transforms.items():
            q = Rotation.from_matrix(M[:3, :3]).as_quat()
            out.append(T["geometry_msgs/msg/TransformStamped"](
                header=self._header(stamp_ns, parent), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](translation=self._vec3(M[:3, 3]), rotation=self._quat(q))))
        self._write(topic, "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=out), stamp_ns)
