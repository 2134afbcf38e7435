"""KITTI raw drives (``<date>_drive_<nnnn>_sync`` or ``_extract``) as one time-ordered stream.

Layout (Geiger et al., KITTI raw data readme)::

    <date>/calib_imu_to_velo.txt, calib_velo_to_cam.txt
    <date>/<date>_drive_<nnnn>_sync/velodyne_points/data/0000000000.bin   float32 x y z reflectance
                                   /velodyne_points/timestamps.txt        (+ _start.txt, _end.txt)
                                   /oxts/data/0000000000.txt              30 fields, see OXTS_FIELDS
                                   /oxts/timestamps.txt

``_extract`` drives hold the same folders with ASCII ``velodyne_points/data/*.txt`` (x y z r per
line) and unsynchronised 100 Hz oxts. Line i of a timestamps file belongs to data file i.

Clock: the timestamps files (``2011-09-26 13:02:25.964389445``), read as UTC to the nanosecond;
KITTI does not state the zone, the recording PC's clock is the one clock of the drive.

Per-point time: the HDL-64E spins clockwise seen from above (azimuth atan2(y, x) decreasing
with time). KITTI cuts the sweep at the rear: ``timestamps_start`` is the rear at the start,
the laser faces forward (and triggers the cameras) at ``timestamps.txt`` around mid-sweep, and
``timestamps_end`` is the rear again. A point at azimuth a therefore has the sweep fraction
(pi - a) / 2pi. This is the convention KISS-ICP's KITTI loader uses for deskewing
(``0.5 * (-atan2(y, x) / pi + 1)``); ``spin="ccw"`` mirrors it for data that needs it. Without
start/end files, ``point_times`` stays None and ``t`` is the timestamps.txt stamp.

Rejections (counted with file and frame): ``truncated_bin`` (size not a multiple of 16 bytes),
``nan_points`` (per point), ``malformed_velodyne_txt``, ``malformed_oxts`` (wrong field count or
non-numeric field, named), ``malformed_timestamp``, ``missing_frame`` (a stamp without data file),
``no_timestamp`` (a data file without stamp), ``time_backwards``, ``duplicate_stamp``, ``no_fix``
and ``ins_not_ready``.
"""

from __future__ import annotations

import heapq
import math
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError
from ..types import GnssFix, GnssStatus, ImuSample, LidarScan, Stamped
from .source import LogSource, register_source

__all__ = ["KittiRawSource", "OXTS_FIELDS", "parse_kitti_timestamp", "read_kitti_calib", "sweep_fraction"]

OXTS_FIELDS: tuple[str, ...] = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
_IDX = {name: i for i, name in enumerate(OXTS_FIELDS)}

# OXTS RT3000 position modes (NCOM manual) -> GnssStatus; None = no position (rejected "no_fix").
# Post-processed variants (12..19) map like their real-time counterparts (2..9).
_POSMODE: dict[int, Optional[GnssStatus]] = {
    0: None,  # none
    1: None,  # searching
    2: GnssStatus.DEAD_RECKONING,  # Doppler only
    3: GnssStatus.SINGLE,  # SPS
    4: GnssStatus.SBAS,  # differential
    5: GnssStatus.RTK_FLOAT,
    6: GnssStatus.RTK_FIXED,  # RTK integer
    7: GnssStatus.SBAS,  # WAAS
    8: GnssStatus.SBAS,  # OmniSTAR VBS
    9: GnssStatus.RTK_FLOAT,  # OmniSTAR HP (decimetre)
    10: None,  # no data
    11: None,  # blanked
}
for _m in range(2, 10):
    _POSMODE[_m + 10] = _POSMODE[_m]
_NAVSTAT_NOT_READY = (0, 1, 2)  # invalid, raw IMU only, initialising: no navigation solution yet

_TS_RE = re.compile(r"^(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?$")


def parse_kitti_timestamp(text: str) -> int:
    """``2011-09-26 13:02:25.964389445`` -> integer nanoseconds since the epoch (read as UTC).

    Integer nanoseconds keep the stamp exact (a float64 of 1.3e9 s holds only ~0.2 us); the float
    seconds the messages carry are ``ns / 10**9``, an int/int division Python rounds correctly
    (``ns / 1e9`` would round ns to a float first and be off by up to 0.2 us). Raises ValueError.
    """
    m = _TS_RE.match(text.strip())
    if not m:
        raise ValueError(f"not a KITTI timestamp: {text.strip()!r}")
    whole = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").replace(tzinfo=timezone.utc)
    frac = (m.group(2) or "").ljust(9, "0")
    return int(whole.timestamp()) * 1_000_000_000 + int(frac or 0)


def sweep_fraction(points: np.ndarray, spin: str = "cw") -> np.ndarray:
    """Fraction of the sweep (0 at the rear start, 0.5 facing forward, 1 at the rear end) per point."""
    a = np.arctan2(points[:, 1], points[:, 0])
    if spin == "cw":
        return (np.pi - a) / (2 * np.pi)
    if spin == "ccw":
        return (a + np.pi) / (2 * np.pi)
    raise ValueError(f"spin must be 'cw' or 'ccw', got {spin!r}")


def read_kitti_calib(path: Path) -> np.ndarray:
    """A KITTI ``R: 9 values`` / ``T: 3 values`` calibration file as a 4x4 transform.

    ``calib_imu_to_velo.txt`` maps IMU coordinates into velodyne ones (velo_T_imu);
    ``calib_velo_to_cam.txt`` maps velodyne into camera 0 (cam0_T_velo).
    """
    entries: dict[str, str] = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, _, val = line.partition(":")
            entries[key.strip()] = val
    T = np.eye(4)
    for key, n in (("R", 9), ("T", 3)):
        if key not in entries:
            raise LogReadError(path, "calibration entry missing", field=key)
        try:
            vals = np.array([float(v) for v in entries[key].split()])
        except ValueError:
            raise LogReadError(path, f"non-numeric values {entries[key].strip()!r}", field=key) from None
        if vals.size != n:
            raise LogReadError(path, f"expected {n} values, got {vals.size}", field=key)
        if key == "R":
            T[:3, :3] = vals.reshape(3, 3)
        else:
            T[:3, 3] = vals
    return T


@register_source("kitti_raw")
class KittiRawSource(LogSource):
    """One KITTI raw drive folder: velodyne sweeps (frame ``velo``) and OXTS as GNSS + IMU (``imu``).

    ``calibration`` holds ``velo_T_imu`` and ``cam0_T_velo`` (4x4) when the date folder has them.
    ``vertical_accuracy_factor`` scales OXTS ``pos_accuracy`` (horizontal, 1 sigma) to the
    vertical sigma it does not report.
    """

    clock = "KITTI timestamps files (recording PC clock, read as UTC)"

    def __init__(
        self,
        path: str | Path,
        sensors: tuple[str, ...] = ("lidar", "gnss", "imu"),
        spin: str = "cw",
        vertical_accuracy_factor: float = 2.0,
    ) -> None:
        super().__init__(path)
        if not self.path.is_dir():
            raise LogReadError(self.path, "a KITTI raw drive is a folder (<date>_drive_<nnnn>_sync)")
        unknown = set(sensors) - {"lidar", "gnss", "imu"}
        if unknown:
            raise LogReadError(self.path, f"unknown sensors {sorted(unknown)}; known: lidar, gnss, imu")
        if spin not in ("cw", "ccw"):
            raise LogReadError(self.path, f"spin must be 'cw' or 'ccw', got {spin!r}")
        self.sensors = tuple(sensors)
        self.spin = spin
        self.vertical_accuracy_factor = float(vertical_accuracy_factor)
        self.velo_dir = self.path / "velodyne_points"
        self.oxts_dir = self.path / "oxts"
        want_velo = "lidar" in self.sensors and self.velo_dir.is_dir()
        want_oxts = bool({"gnss", "imu"} & set(self.sensors)) and self.oxts_dir.is_dir()
        if not (want_velo or want_oxts):
            raise LogReadError(self.path, f"no velodyne_points/ or oxts/ folder for sensors {list(self.sensors)}")
        for d, on in ((self.velo_dir, want_velo), (self.oxts_dir, want_oxts)):
            if on and not (d / "timestamps.txt").is_file():
                raise LogReadError(d / "timestamps.txt", "missing: frames cannot be timed without it")
            if on and not (d / "data").is_dir():
                raise LogReadError(d / "data", "missing data folder")
        self.has_velodyne, self.has_oxts = want_velo, want_oxts
        self.calibration: dict[str, np.ndarray] = {}
        for key, name in (("velo_T_imu", "calib_imu_to_velo.txt"), ("cam0_T_velo", "calib_velo_to_cam.txt")):
            f = self.path.parent / name
            if f.is_file():
                self.calibration[key] = read_kitti_calib(f)

    @classmethod
    def can_open(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and ((path / "velodyne_points").is_dir() or (path / "oxts").is_dir())

    # -- helpers -------------------------------------------------------------------------------
    def _rel(self, p: Path) -> str:
        return f"{self.path.name}/{p.relative_to(self.path)}"

    def _stamps(self, file: Path, reject: bool = True) -> list[Optional[int]]:
        """Nanosecond stamps per line; a malformed line is None (and counted when ``reject``)."""
        out: list[Optional[int]] = []
        for i, line in enumerate(file.read_text().splitlines()):
            try:
                out.append(parse_kitti_timestamp(line))
            except ValueError as exc:
                out.append(None)
                if reject:
                    self.rejections.add("malformed_timestamp", f"{self._rel(file)} line {i + 1}: {exc}")
        return out

    def _frames(self, stream_dir: Path, suffix: str) -> Iterator[tuple[int, int, Path]]:
        """(index, stamp_ns, data file) in file order, with gaps, orphans and disorder counted."""
        stamps = self._stamps(stream_dir / "timestamps.txt")
        files = {}
        for f in (stream_dir / "data").iterdir():
            if f.suffix == suffix and f.stem.isdigit():
                files[int(f.stem)] = f
        for i in sorted(k for k in files if k >= len(stamps)):
            self.rejections.add("no_timestamp", f"{self._rel(files[i])}:{i}")
        order = StampOrder()
        for i, ns in enumerate(stamps):
            if ns is None:
                continue
            if i not in files:
                self.rejections.add("missing_frame", f"{self._rel(stream_dir / 'data')}/{i:010d}{suffix}:{i}")
                continue
            where = f"{self._rel(files[i])}:{i}"
            why = order.check(ns)
            if why is not None:
                self.rejections.add(why, where)
                continue
            yield i, ns, files[i]

    # -- velodyne ------------------------------------------------------------------------------
    def _lidar(self) -> Iterator[Stamped]:
        suffix = ".bin"
        if not any(f.suffix == ".bin" for f in (self.velo_dir / "data").iterdir()):
            suffix = ".txt"  # the _extract layout
        starts = ends = None
        if (self.velo_dir / "timestamps_start.txt").is_file() and (self.velo_dir / "timestamps_end.txt").is_file():
            starts = self._stamps(self.velo_dir / "timestamps_start.txt", reject=False)
            ends = self._stamps(self.velo_dir / "timestamps_end.txt", reject=False)
        for i, ns, f in self._frames(self.velo_dir, suffix):
            where = f"{self._rel(f)}:{i}"
            if suffix == ".bin":
                size = f.stat().st_size
                if size % 16:
                    self.rejections.add("truncated_bin", f"{where}: {size} bytes is not a multiple of 16")
                    continue
                pts = np.fromfile(f, dtype="<f4").reshape(-1, 4)
            else:
                try:
                    pts = np.loadtxt(f, dtype=np.float64, ndmin=2)
                except ValueError as exc:
                    self.rejections.add("malformed_velodyne_txt", f"{where}: {exc}")
                    continue
                if pts.size and pts.shape[1] != 4:
                    self.rejections.add("malformed_velodyne_txt", f"{where}: {pts.shape[1]} columns, expected 4")
                    continue
                pts = pts.reshape(-1, 4)
            ok = np.all(np.isfinite(pts), axis=1)
            n_bad = int((~ok).sum())
            if n_bad:
                self.rejections.add("nan_points", where)
                self.rejections.counts["nan_points"] += n_bad - 1  # counted per point, one example per frame
                pts = pts[ok]
            xyz = pts[:, :3].astype(np.float64)
            times = None
            t0 = starts[i] if starts is not None and i < len(starts) else None
            t1 = ends[i] if ends is not None and i < len(ends) else None
            if t0 is not None and t1 is not None and t1 > t0:
                times = t0 / 1_000_000_000 + sweep_fraction(xyz, self.spin) * ((t1 - t0) / 1_000_000_000)
            yield LidarScan(
                t=ns / 1_000_000_000,
                frame_id="velo",
                origin=where,
                points=xyz,
                point_times=times,
                intensity=pts[:, 3].astype(np.float64),
            )

    # -- oxts ----------------------------------------------------------------------------------
    def _parse_oxts(self, f: Path, where: str) -> Optional[np.ndarray]:
        text = f.read_text().split()
        if len(text) != len(OXTS_FIELDS):
            self.rejections.add("malformed_oxts", f"{where}: {len(text)} fields, expected {len(OXTS_FIELDS)}")
            return None
        vals = np.empty(len(OXTS_FIELDS))
        for k, tok in enumerate(text):
            try:
                vals[k] = float(tok)
            except ValueError:
                self.rejections.add("malformed_oxts", f"{where}, field {OXTS_FIELDS[k]}: {tok!r} is not a number")
                return None
            if not math.isfinite(vals[k]):
                self.rejections.add("malformed_oxts", f"{where}, field {OXTS_FIELDS[k]}: {tok!r} is not finite")
                return None
        return vals

    def _oxts(self) -> Iterator[Stamped]:
        from scipy.spatial.transform import Rotation

        for i, ns, f in self._frames(self.oxts_dir, ".txt"):
            where = f"{self._rel(f)}:{i}"
            v = self._parse_oxts(f, where)
            if v is None:
                continue
            t = ns / 1_000_000_000
            g = lambda name: float(v[_IDX[name]])  # noqa: E731
            navstat = int(g("navstat"))
            if navstat in _NAVSTAT_NOT_READY:
                self.rejections.add("ins_not_ready", f"{where}: navstat {navstat}")
                continue
            if "gnss" in self.sensors:
                posmode = int(g("posmode"))
                status = _POSMODE.get(posmode, GnssStatus.SINGLE)
                if status is None:
                    self.rejections.add("no_fix", f"{where}: posmode {posmode}")
                else:
                    sigma = g("pos_accuracy")
                    cov = None
                    if sigma > 0:
                        cov = np.diag([sigma**2, sigma**2, (self.vertical_accuracy_factor * sigma) ** 2])
                    yield GnssFix(
                        t=t,
                        frame_id="imu",  # the OXTS solution is for the IMU's origin
                        origin=where,
                        lat=g("lat"),
                        lon=g("lon"),
                        alt=g("alt"),
                        status=status,
                        covariance_enu=cov,
                        num_satellites=int(g("numsats")),
                        speed_mps=math.hypot(g("vn"), g("ve")),
                        course_rad=math.atan2(g("ve"), g("vn")),  # clockwise from north
                    )
            if "imu" in self.sensors:
                # roll (left side up +), pitch (front down +), yaw (0 = east, CCW +): ENU_R_imu = Rz Ry Rx
                q = Rotation.from_euler("xyz", [g("roll"), g("pitch"), g("yaw")]).as_quat()
                yield ImuSample(
                    t=t,
                    frame_id="imu",
                    origin=where,
                    accel=np.array([g("ax"), g("ay"), g("az")]),
                    gyro=np.array([g("wx"), g("wy"), g("wz")]),
                    orientation_xyzw=np.asarray(q, dtype=np.float64),
                )

    def _messages(self) -> Iterator[Stamped]:
        streams = []
        if self.has_velodyne:
            streams.append(self._lidar())
        if self.has_oxts:
            streams.append(self._oxts())
        # each stream is time-ordered already (disorder rejected in _frames): a k-way merge suffices
        yield from heapq.merge(*streams, key=lambda m: m.t)
