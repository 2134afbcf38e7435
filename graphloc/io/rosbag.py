"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP, directory or bare file) as one time-ordered stream.

rosbags' ``AnyReader`` does the container and CDR/ROS1 deserialisation; this module only maps
the message types graphloc uses onto its Stamped types:

===========================  ===============  ==============================================
ROS type                     graphloc type    notes
===========================  ===============  ==============================================
sensor_msgs/PointCloud2      LidarScan        x,y,z (+intensity, ring, per-point time)
sensor_msgs/LaserScan        LidarScan        planar: z = 0, ranges/angles, per-beam time
sensor_msgs/NavSatFix        GnssFix          status -1 rejected as ``no_fix``
sensor_msgs/Imu              ImuSample        orientation kept unless cov[0] == -1
nav_msgs/Odometry            WheelOdometry    pose 4x4, twist [v, w], ROS-order covariances
sensor_msgs/Image            CameraFrame      rgb8 / bgr8; K from the CameraInfo beside it
===========================  ===============  ==============================================

A camera is an Image topic with a sensor_msgs/CameraInfo topic in the same namespace
(``/cam/image_raw`` + ``/cam/camera_info``): an image without intrinsics cannot be projected into,
so other Image topics are not candidates; of several in one namespace, those named ``image*`` (the
ROS camera drivers' image_raw / image_rect / image_color) win over the others (a debug strip, a
mask). Each frame carries the latest CameraInfo's K read before it (None before the first, so the consumer counts it) and the pose of
its frame id in ``base_frame`` from the bag's /tf_static.

Clock: ``header.stamp`` of each message (the driver's time of measurement), because the bag's
receive time adds transport latency that differs per topic (20-36 ms for the Husky IMU in
test1.bag, under 1 ms for its odometry). A zero header stamp (drivers that never fill it) falls
back to the receive time; those are counted in ``stamp_fallbacks`` per topic.

Order: the bag is read once in receive order. Within a topic, a stamp earlier than the previous
one is rejected as ``time_backwards`` and an equal one as ``duplicate_stamp``. Across topics the
stamps interleave with that latency jitter, so messages wait in a heap until the newest stamp
seen is ``reorder_window_s`` past them; a message that still arrives behind what was already
emitted is rejected as ``reorder_window_exceeded``.

Damage (ROS 1): a chunk that is overwritten or cut is skipped and the bag read on
(:mod:`.ros1_chunks`); its messages of the topics being read are counted as ``damaged_chunk``
(one example per chunk naming its byte position, receive-time range and losses per topic), and
``damaged_chunks`` / ``lost_time_ranges`` / ``read_report()`` give the same for a run's summary.
An index entry of an intact chunk that points at no message is one ``index_mismatch``. Any other
failure mid-file (ROS 2 / MCAP storage) ends the pass with what was read kept and one
``read_error``.
"""

from __future__ import annotations

import heapq
import logging
from collections import Counter, defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError
from ..rotations import matrix_from_xyzw
from ..types import CameraFrame, GnssFix, GnssStatus, ImuSample, LidarScan, Stamped, WheelOdometry
from .pointcloud2 import PointCloud2Error, decode_pointcloud2_msg
from .ros1_chunks import DamagedChunk, TolerantRos1Reader
from .source import LogSource, register_source
from .tf_tree import TfTree

__all__ = ["RosbagSource", "MSGTYPES", "POINT_TIME_FIELDS", "point_times_absolute"]

log = logging.getLogger(__name__)

# graphloc kind -> the ROS message type that feeds it (rosbags names ROS 1 types the ROS 2 way).
MSGTYPES: dict[str, str] = {
    "lidar": "sensor_msgs/msg/PointCloud2",
    "gnss": "sensor_msgs/msg/NavSatFix",
    "imu": "sensor_msgs/msg/Imu",
    "odom": "nav_msgs/msg/Odometry",
    "camera": "sensor_msgs/msg/Image",
}
CAMERAINFO = "sensor_msgs/msg/CameraInfo"
# Per-point time field names, first match wins: Ouster `t` (uint32 ns offset), Velodyne `time`
# (float32 s offset), Hesai `timestamp` (float64 absolute s), Livox `offset_time` (uint32 ns).
# A 2D scanner (sensor_msgs/LaserScan) also feeds "lidar": chosen when named in ``topics`` or
# when the bag has no PointCloud2 topic.
LASERSCAN = "sensor_msgs/msg/LaserScan"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
POINT_TIME_FIELDS: tuple[str, ...] = ("t", "time", "timestamp", "offset_time")
INTENSITY_FIELDS: tuple[str, ...] = ("intensity",)
RING_FIELDS: tuple[str, ...] = ("ring",)

# NavSatStatus.status -> GnssStatus. GBAS (2) is what nmea_navsat_driver reports for both RTK
# float and RTK fixed (GGA quality 4 and 5), so it cannot say which: the safer RTK_FLOAT is the
# default and the ``gbas_status`` option overrides it for receivers known to mean RTK fixed.
_NAVSAT_STATUS = {0: GnssStatus.SINGLE, 1: GnssStatus.SBAS}


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def point_times_absolute(values: np.ndarray, stamp_s: float) -> np.ndarray:
    """Per-point time field values -> absolute seconds on the header clock.

    Integer fields are nanoseconds (Ouster ``t``, Livox ``offset_time``); float fields are seconds,
    except magnitudes above 1e12, which only nanoseconds since the epoch reach. Whether the values
    are offsets from the header stamp or absolute times is decided by which they lie closer to:
    an offset is near 0 (|v| < 1 s for any spinning lidar), an absolute time is near the stamp.
    """
    v = np.asarray(values)
    if v.size == 0:
        return np.zeros(0)
    if v.dtype.kind in "iu":
        sec = v.astype(np.float64) * 1e-9
    else:
        sec = v.astype(np.float64)
        if np.nanmedian(np.abs(sec)) > 1e12:
            sec = sec * 1e-9
    med = float(np.nanmedian(sec))
    if abs(med - stamp_s) < abs(med):
        return sec
    return stamp_s + sec


def _first_field(names: tuple[str, ...], candidates: tuple[str, ...]) -> Optional[str]:
    for c in candidates:
        if c in names:
            return c
    return None


class _Reject(Exception):
    """A record that must be skipped, with its counted reason."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(reason)
        self.reason = reason
        self.detail = detail


@register_source("rosbag")
class RosbagSource(LogSource):
    """A ROS 1 ``.bag``, a ROS 2 bag directory (``metadata.yaml``) or a bare ``.mcap``/``.db3``.

    ``topics`` maps kind ("lidar", "gnss", "imu", "odom") to a topic and reads only those; with
    None every kind is found by message type (PointCloud2 before LaserScan for LiDAR). When several
    topics share a type, the one with more than twice the messages of any other is taken (the others
    are named in ``notes``); like counts are refused with a LogReadError naming ``input.topics``.
    ``topics_used`` says what was chosen.
    """

    clock = "header.stamp (receive time where the stamp is zero)"

    def __init__(
        self,
        path: str | Path,
        topics: Optional[dict[str, str]] = None,
        reorder_window_s: float = 0.5,
        gbas_status: GnssStatus = GnssStatus.RTK_FLOAT,
        lidar_frame: Optional[str] = None,
        base_frame: str = "base_link",
    ) -> None:
        super().__init__(path)
        self.reorder_window_s = float(reorder_window_s)
        self.gbas_status = GnssStatus(gbas_status)
        self.lidar_frame = lidar_frame
        self.base_frame = base_frame
        self.notes: list[str] = []
        self.stamp_fallbacks: Counter = Counter()
        self.per_topic: Counter = Counter()
        #: chunks lost to damage (ROS 1), each with its receive-time range and lost messages per topic
        self.damaged_chunks: list[DamagedChunk] = []
        self.index_mismatches: Counter = Counter()  # topic -> index entries that found no message (ROS 1)
        with self._open() as reader:
            by_topic: dict[str, list] = defaultdict(list)
            for conn in reader.connections:
                by_topic[conn.topic].append(conn)
            self._available = {t: (cs[0].msgtype, sum(c.msgcount for c in cs)) for t, cs in by_topic.items()}
        self.topics_used = self._resolve_topics(topics)

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def can_open(cls, path: Path) -> bool:
        path = Path(path)
        if path.is_dir():
            return (path / "metadata.yaml").exists()
        return path.suffix in (".bag", ".mcap", ".db3")

    @contextmanager
    def _open(self) -> Iterator[Any]:
        """An open AnyReader; every rosbags failure to open becomes a LogReadError naming the file."""
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        store = Stores.ROS1_NOETIC if self.path.suffix == ".bag" else Stores.ROS2_HUMBLE
        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(store))
            if not reader.is2:  # ROS 1: a damaged chunk is skipped and reported, not the end of the log
                reader.readers = [TolerantRos1Reader(p) for p in reader.paths]
            reader.open()
        except Exception as exc:  # rosbags raises several types (AnyReaderError, ReaderError, OSError)
            raise LogReadError(self.path, f"cannot open bag: {type(exc).__name__}: {exc}") from None
        try:
            yield reader
        finally:
            reader.close()

    def _available_text(self) -> str:
        return ", ".join(f"{t} ({ty}, {n} msgs)" for t, (ty, n) in sorted(self._available.items())) or "none"

    def _resolve_topics(self, topics: Optional[dict[str, str]]) -> dict[str, str]:
        if topics is not None:
            out = {}
            for kind, topic in topics.items():
                if kind not in MSGTYPES:
                    raise LogReadError(self.path, f"unknown sensor kind {kind!r}; known: {', '.join(MSGTYPES)}")
                if topic not in self._available:
                    raise LogReadError(
                        self.path, f"topic {topic!r} (wanted for {kind}) is not in the bag; available: {self._available_text()}"
                    )
                msgtype = self._available[topic][0]
                if msgtype != MSGTYPES[kind] and not (kind == "lidar" and msgtype == LASERSCAN):
                    raise LogReadError(
                        self.path, f"topic {topic!r} has type {msgtype}, but {kind} needs {MSGTYPES[kind]}"
                    )
                out[kind] = topic
            if not out:
                raise LogReadError(self.path, "topics is empty: name at least one topic to read")
            return out
        out = {}
        for kind, msgtype in MSGTYPES.items():
            cands = sorted(
                ((n, t) for t, (ty, n) in self._available.items() if ty == msgtype
                 and (kind != "camera" or self._info_topic(t) is not None)), key=lambda x: (-x[0], x[1])
            )
            if kind == "camera" and len(cands) > 1:
                # ROS camera drivers name the frames beside their CameraInfo image_raw / image_rect / image_color
                named = [c for c in cands if c[1].rsplit("/", 1)[-1].startswith("image")]
                if named and len(named) < len(cands):
                    self.notes.append(f"camera: {', '.join(t for _, t in named)} (named image*) beside a CameraInfo; "
                                      f"ignoring {', '.join(t for _, t in cands if (_, t) not in named)}")
                    cands = named
            if not cands and kind == "lidar":
                cands = sorted(((n, t) for t, (ty, n) in self._available.items() if ty == LASERSCAN),
                               key=lambda x: (-x[0], x[1]))
            if not cands:
                continue
            if len(cands) > 1 and 2 * cands[1][0] > cands[0][0]:
                # two streams of one type at a like rate (raw and filtered IMU, two GNSS receivers): which one the
                # user means is not in the bag; guessing would fuse the wrong one without a word
                names = ", ".join(f"{t} ({n} msgs)" for n, t in cands)
                raise LogReadError(
                    self.path, f"{len(cands)} {msgtype} topics could feed {kind}: {names}; name one "
                    f"in the config, e.g. `input: {{topics: {{{kind}: {cands[0][1]}}}}}` (graphloc ... --config FILE)")
            out[kind] = cands[0][1]
            if len(cands) > 1:
                note = (
                    f"{len(cands)} {msgtype} topics; using {cands[0][1]} ({cands[0][0]} msgs, more than twice any "
                    "other's), ignoring " + ", ".join(f"{t} ({n})" for n, t in cands[1:])
                    + "; `input.topics` in the config picks another"
                )
                self.notes.append(note)
                log.warning("%s: %s", self.path.name, note)
        if not out:
            raise LogReadError(
                self.path,
                f"no usable topic (needs one of {', '.join(MSGTYPES.values())}); available: {self._available_text()}",
            )
        return out

    def _info_topic(self, image_topic: str) -> Optional[str]:
        """The CameraInfo topic in an image topic's namespace, or None."""
        ns = image_topic.rsplit("/", 1)[0]
        hits = sorted(t for t, (ty, _) in self._available.items() if ty == CAMERAINFO and t.rsplit("/", 1)[0] == ns)
        return hits[0] if hits else None

    # -- sensor mounts ---------------------------------------------------------------------------
    def static_transforms(self) -> Optional[TfTree]:
        """Every ``tf2_msgs/TFMessage`` on a ``*tf_static`` topic, as one tree (None when the bag has none); read
        once per source (a second call, e.g. ``graphloc info`` printing the tree then resolving mounts, reuses it)."""
        if "_tf_static" in self.__dict__:
            return self._tf_static
        self._tf_static = self._read_static_transforms()
        return self._tf_static

    def _read_static_transforms(self) -> Optional[TfTree]:
        topics = [t for t, (ty, _) in self._available.items() if ty == TFMESSAGE and t.rstrip("/").endswith("tf_static")]
        if not topics:
            return None
        tree = TfTree()
        tree.source = f"{self.path.name}:{','.join(topics)}"
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            for conn, _, raw in self._raw_records(reader, conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # one bad record, not a dead run
                    self.rejections.add("deserialize_error", f"{conn.topic}: {exc}")
                    continue
                for tr in msg.transforms:
                    q, p = tr.transform.rotation, tr.transform.translation
                    T = np.eye(4)
                    try:
                        T[:3, :3] = matrix_from_xyzw([q.x, q.y, q.z, q.w])
                    except ValueError:  # a zero or non-finite quaternion: tree.add counts it as non-finite
                        T[:3, :3] = np.nan
                    T[:3, 3] = [p.x, p.y, p.z]
                    tree.add(tr.header.frame_id, tr.child_frame_id, T)
        return tree

    # -- reading -------------------------------------------------------------------------------
    def _raw_records(self, reader, conns) -> Iterator[tuple[Any, int, bytes]]:
        """rosbags' message iterator; a damaged ROS 1 chunk is skipped and counted, any other failure mid-file
        ends the pass with what was read kept and one ``read_error`` (ROS 2 / MCAP storage errors)."""
        tolerant = [r for r in getattr(reader, "readers", ()) if hasattr(r, "damaged")]
        seen = [len(r.damaged) for r in tolerant]
        it = reader.messages(connections=conns)
        n = 0
        try:
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    return
                except Exception as exc:  # not a chunk the reader could skip: what was read stays
                    self.rejections.add("read_error", f"{self.path.name} after {n} records: {type(exc).__name__}: {exc}")
                    return
                finally:
                    for k, r in enumerate(tolerant):
                        for d in r.damaged[seen[k]:]:
                            self._count_damage(d)
                        seen[k] = len(r.damaged)
                n += 1
                yield rec
        finally:
            it.close()

    def _count_damage(self, d: DamagedChunk) -> None:
        """One lost chunk (or index entry): its messages counted, its receive-time range kept for the report."""
        if d.pos < 0:  # one index entry of an intact chunk that points at no message of its connection
            self.rejections.add("index_mismatch", d.describe(self.path.name), n=d.n_lost)
            self.index_mismatches.update(d.lost)
            return
        self.damaged_chunks.append(d)
        self.rejections.add("damaged_chunk", d.describe(self.path.name), n=d.n_lost)
        log.warning("%s", d.describe(self.path.name))

    @property
    def lost_time_ranges(self) -> list[tuple[float, float]]:
        """Receive-time ranges [s, bag clock] of the chunks skipped as damaged, in time order (merged where they overlap)."""
        spans = sorted(d.time_range_s for d in self.damaged_chunks)
        out: list[tuple[float, float]] = []
        for a, b in spans:
            if out and a <= out[-1][1]:
                out[-1] = (out[-1][0], max(out[-1][1], b))
            else:
                out.append((a, b))
        return out

    def read_report(self) -> dict[str, Any]:
        """What a damaged bag cost, for the run's summary: chunks skipped, messages lost per topic, time ranges."""
        lost: Counter = Counter(self.index_mismatches)
        for d in self.damaged_chunks:
            lost.update(d.lost)
        return {
            "skipped_chunks": len({d.pos for d in self.damaged_chunks}),
            "lost_messages": dict(lost),
            "lost_time_ranges": [list(r) for r in self.lost_time_ranges],
            "read_error": self.rejections["read_error"],
        }

    def _messages(self) -> Iterator[Stamped]:
        kind_of = {topic: kind for kind, topic in self.topics_used.items()}
        # the camera's CameraInfo topic: read beside the frames for their K (one camera topic is read)
        info_topic = self._info_topic(self.topics_used["camera"]) if "camera" in self.topics_used else None
        self._camera_K: Optional[np.ndarray] = None
        self._camera_mounts: dict[str, Optional[np.ndarray]] = {}
        window_ns = int(round(self.reorder_window_s * 1e9))
        order = StampOrder()  # per topic
        heap: list[tuple[int, int, Stamped]] = []
        newest = None
        last_emitted = None
        seq = 0
        self.per_topic.clear()  # record indices (origins) restart with every pass over the bag
        self.stamp_fallbacks.clear()
        with self._open() as reader:
            conns = [c for c in reader.connections if c.topic in kind_of or c.topic == info_topic]
            for conn, recv_ns, raw in self._raw_records(reader, conns):
                topic = conn.topic
                idx = self.per_topic[topic]
                self.per_topic[topic] += 1
                origin = f"{self.path.name}:{topic}#{idx}"
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # rosbags' serde errors: one bad record, not a dead run
                    self.rejections.add("deserialize_error", f"{origin}: {exc}")
                    continue
                if topic == info_topic:
                    self._camera_info(msg, origin)
                    continue
                ns = _stamp_ns(msg.header.stamp)
                if ns == 0:
                    ns = int(recv_ns)
                    self.stamp_fallbacks[topic] += 1
                why = order.check(ns, topic)
                if why is not None:
                    self.rejections.add(why, origin)
                    continue
                try:
                    out = self._convert(kind_of[topic], msg, ns / 1_000_000_000, origin)
                except _Reject as rej:
                    self.rejections.add(rej.reason, f"{origin}{': ' + rej.detail if rej.detail else ''}")
                    continue
                if last_emitted is not None and ns < last_emitted:
                    self.rejections.add("reorder_window_exceeded", origin)
                    continue
                heapq.heappush(heap, (ns, seq, out))
                seq += 1
                newest = ns if newest is None else max(newest, ns)
                while heap and heap[0][0] <= newest - window_ns:
                    last_emitted, _, m = heapq.heappop(heap)
                    yield m
        while heap:
            _, _, m = heapq.heappop(heap)
            yield m

    # -- conversions ---------------------------------------------------------------------------
    def _convert(self, kind: str, msg: Any, t: float, origin: str) -> Stamped:
        if kind == "lidar":
            return self._laserscan(msg, t, origin) if hasattr(msg, "ranges") else self._lidar(msg, t, origin)
        if kind == "gnss":
            return self._gnss(msg, t, origin)
        if kind == "imu":
            return self._imu(msg, t, origin)
        if kind == "camera":
            return self._image(msg, t, origin)
        return self._odom(msg, t, origin)

    def _camera_info(self, msg: Any, origin: str) -> None:
        """Keep a CameraInfo's K for the frames that follow it; a K that is not a pinhole is counted."""
        K = np.asarray(msg.k, dtype=np.float64).reshape(-1)
        if K.shape != (9,) or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0 or K[8] != 1.0:
            self.rejections.add("bad_camera_info", f"{origin}: K {K.tolist()}")
            return
        self._camera_K = K.reshape(3, 3)

    def _camera_mount(self, frame: str) -> Optional[np.ndarray]:
        if frame not in self._camera_mounts:
            tf = self.static_transforms()
            self._camera_mounts[frame] = tf.lookup(self.base_frame, frame) if (tf is not None and frame) else None
        return self._camera_mounts[frame]

    def _image(self, msg: Any, t: float, origin: str) -> CameraFrame:
        enc = str(msg.encoding).lower()
        if enc not in ("rgb8", "bgr8"):
            raise _Reject("unsupported_image_encoding", enc)
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
        if h <= 0 or w <= 0 or step < 3 * w or len(data) < step * h:
            raise _Reject("bad_image_size", f"{w}x{h} step {step}, {len(data)} bytes")
        img = data[:step * h].reshape(h, step)[:, :3 * w].reshape(h, w, 3)
        img = img[:, :, ::-1] if enc == "bgr8" else img
        frame = str(msg.header.frame_id).strip("/")
        return CameraFrame(t, frame, origin, np.ascontiguousarray(img), self._camera_K,
                           self._camera_mount(frame))

    def _lidar(self, msg: Any, t: float, origin: str) -> LidarScan:
        try:
            cloud = decode_pointcloud2_msg(msg)
        except PointCloud2Error as exc:
            raise _Reject("bad_pointcloud", str(exc)) from None
        names = cloud.dtype.names or ()
        missing = [c for c in "xyz" if c not in names]
        if missing:
            raise _Reject("no_xyz_fields", f"fields {list(names)} lack {missing}")
        xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
        tf = _first_field(names, POINT_TIME_FIELDS)
        times = point_times_absolute(cloud[tf], t) if tf is not None and len(cloud) else None
        ok = np.all(np.isfinite(xyz), axis=1)
        if times is not None:
            ok &= np.isfinite(times)
        n_bad = int((~ok).sum())
        if n_bad:
            self.rejections.add("nan_points", origin)
            self.rejections.counts["nan_points"] += n_bad - 1  # counted per point, one example per scan
        if not ok.any():
            raise _Reject("empty_scan", f"{len(cloud)} points, none finite")
        fi = _first_field(names, INTENSITY_FIELDS)
        fr = _first_field(names, RING_FIELDS)
        return LidarScan(
            t=t,
            frame_id=self.lidar_frame or msg.header.frame_id,
            origin=origin,
            points=xyz[ok],
            point_times=None if times is None else times[ok],
            intensity=None if fi is None else cloud[fi][ok].astype(np.float64),
            ring=None if fr is None else cloud[fr][ok].astype(np.int32),
        )

    def _laserscan(self, msg: Any, t: float, origin: str) -> LidarScan:
        """A planar scan: beams with a finite range inside [range_min, range_max] as z = 0 points."""
        r = np.asarray(msg.ranges, dtype=np.float64)
        i = np.arange(len(r))
        ang = float(msg.angle_min) + i * float(msg.angle_increment)
        ok = np.isfinite(r) & (r >= float(msg.range_min)) & (r <= float(msg.range_max))
        if not ok.any():
            raise _Reject("empty_scan", f"{len(r)} beams, none in [{msg.range_min}, {msg.range_max}] m")
        inten = np.asarray(msg.intensities, dtype=np.float64)
        pts = np.column_stack([r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok]), np.zeros(int(ok.sum()))])
        return LidarScan(
            t=t, frame_id=self.lidar_frame or msg.header.frame_id, origin=origin, points=pts,
            point_times=t + i[ok] * float(msg.time_increment),
            intensity=inten[ok] if len(inten) == len(r) else None,
            ranges=r[ok], angles=ang[ok], max_range=float(msg.range_max),
        )

    def _gnss(self, msg: Any, t: float, origin: str) -> GnssFix:
        st = int(msg.status.status)
        if st < 0:
            raise _Reject("no_fix", f"status {st}")
        if st == 2:
            status = self.gbas_status
        elif st in _NAVSAT_STATUS:
            status = _NAVSAT_STATUS[st]
        else:
            raise _Reject("bad_fix_status", f"status {st}")
        lat, lon, alt = float(msg.latitude), float(msg.longitude), float(msg.altitude)
        if not (np.isfinite(lat) and np.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
            raise _Reject("bad_position", f"lat {lat} lon {lon}")
        cov = None
        if int(msg.position_covariance_type) > 0:  # REP-145: ENU, row-major, m^2
            cov = np.asarray(msg.position_covariance, dtype=np.float64).reshape(3, 3).copy()
            if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
                raise _Reject("bad_covariance", f"position_covariance {cov.ravel().tolist()}")
        return GnssFix(
            t=t, frame_id=msg.header.frame_id, origin=origin, lat=lat, lon=lon, alt=alt, status=status, covariance_enu=cov
        )

    def _imu(self, msg: Any, t: float, origin: str) -> ImuSample:
        acc = np.array([msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z], dtype=np.float64)
        gyro = np.array([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z], dtype=np.float64)
        if not (np.all(np.isfinite(acc)) and np.all(np.isfinite(gyro))):
            raise _Reject("nan_imu", f"accel {acc.tolist()} gyro {gyro.tolist()}")

        def cov3(c: Any) -> Optional[np.ndarray]:
            c = np.asarray(c, dtype=np.float64)
            return None if c[0] == -1 else c.reshape(3, 3).copy()  # -1: "no estimate" (sensor_msgs/Imu)

        q = None
        q_cov = cov3(msg.orientation_covariance)
        if q_cov is not None:
            q = np.array([msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w], dtype=np.float64)
            norm = float(np.linalg.norm(q))
            if not np.isfinite(norm) or abs(norm - 1.0) > 1e-3:
                raise _Reject("bad_quaternion", f"orientation norm {norm}")
        return ImuSample(
            t=t,
            frame_id=msg.header.frame_id,
            origin=origin,
            accel=acc,
            gyro=gyro,
            orientation_xyzw=q,
            orientation_covariance=q_cov,
            accel_covariance=cov3(msg.linear_acceleration_covariance),
            gyro_covariance=cov3(msg.angular_velocity_covariance),
        )

    def _odom(self, msg: Any, t: float, origin: str) -> WheelOdometry:
        from scipy.spatial.transform import Rotation

        p, o = msg.pose.pose.position, msg.pose.pose.orientation
        q = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
        norm = float(np.linalg.norm(q))
        if not np.isfinite(norm) or abs(norm - 1.0) > 1e-3:
            raise _Reject("bad_quaternion", f"pose orientation norm {norm}")
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
        pose[:3, 3] = [p.x, p.y, p.z]
        lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
        twist = np.array([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z], dtype=np.float64)
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(twist))):
            raise _Reject("nan_odom", "non-finite pose or twist")
        return WheelOdometry(
            t=t,
            frame_id=msg.header.frame_id,
            origin=origin,
            pose=pose,
            twist=twist,
            # ROS order [x y z rx ry rz] (REP-103 / nav_msgs), same as ``twist``; not GTSAM's [rot, trans]
            pose_covariance=np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6).copy(),
            twist_covariance=np.asarray(msg.twist.covariance, dtype=np.float64).reshape(6, 6).copy(),
            child_frame_id=msg.child_frame_id,
        )
