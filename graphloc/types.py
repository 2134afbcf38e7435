"""Time-stamped messages that flow from sources to frontends, and the Trajectory they end in.

Every source (KITTI raw, rosbag, CARMEN, NMEA, simulator, daemon socket) yields these and only
these, so a frontend never knows which file format a measurement came from. Units are SI,
angles radians, time float64 seconds on the source's one clock (docs/architecture.md, Conventions).
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import ClassVar, Optional

import numpy as np

__all__ = [
    "Stamped",
    "LidarScan",
    "GnssStatus",
    "GnssFix",
    "LocalPositionFix",
    "ImuSample",
    "WheelOdometry",
    "LandmarkObservation",
    "Trajectory",
]


@dataclass(frozen=True)
class Stamped:
    """Base of every message: a time and where it came from.

    ``origin`` names the file and record ("test1.bag:/fix#12") so an error or a rejection
    raised far downstream still points at the input that caused it.
    """

    t: float
    frame_id: str = ""
    origin: str = ""

    kind: ClassVar[str] = "stamped"


@dataclass(frozen=True)
class LidarScan(Stamped):
    """One sweep in the sensor frame.

    ``point_times`` are absolute seconds per point (same clock as ``t``), so deskewing needs no
    knowledge of the sensor model; ``t`` is the sweep's reference stamp. Planar 2D scans
    (CARMEN) are point sets with z = 0 and ``ranges``/``angles`` kept for range-scan uses.
    """

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    point_times: Optional[np.ndarray] = None
    intensity: Optional[np.ndarray] = None
    ring: Optional[np.ndarray] = None
    ranges: Optional[np.ndarray] = None
    angles: Optional[np.ndarray] = None
    max_range: float = float("inf")

    kind: ClassVar[str] = "lidar"

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{self.origin or 'LidarScan'}: points must be Nx3, got shape {pts.shape}")
        object.__setattr__(self, "points", pts)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


class GnssStatus(enum.IntEnum):
    """Fix quality, mapped from NMEA GGA quality and sensor_msgs/NavSatStatus alike."""

    NO_FIX = 0
    SINGLE = 1
    SBAS = 2  # also DGPS
    RTK_FLOAT = 3
    RTK_FIXED = 4
    DEAD_RECKONING = 5  # GGA quality 6: the receiver is guessing, never a measurement


@dataclass(frozen=True)
class GnssFix(Stamped):
    """A geodetic fix: degrees at the geodetic edge, metres of covariance in local ENU.

    ``covariance_enu`` is 3x3 (east, north, up) in m^2, or None when the receiver reported none;
    the GNSS frontend then falls back to the configured noise.
    """

    lat: float = float("nan")
    lon: float = float("nan")
    alt: float = float("nan")
    status: GnssStatus = GnssStatus.SINGLE
    covariance_enu: Optional[np.ndarray] = None
    num_satellites: Optional[int] = None
    hdop: Optional[float] = None
    speed_mps: Optional[float] = None
    course_rad: Optional[float] = None  # over ground, clockwise from north, as NMEA gives it

    kind: ClassVar[str] = "gnss"


@dataclass(frozen=True)
class LocalPositionFix(Stamped):
    """A position already in the world frame (metres): converted GPS tracks, UWB, motion capture.

    Goes through the same GNSS frontend (gating, robust kernel) as a geodetic fix, minus the datum.
    """

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    covariance: Optional[np.ndarray] = None

    kind: ClassVar[str] = "gnss"


@dataclass(frozen=True)
class ImuSample(Stamped):
    """Specific force and angular rate in the IMU frame; orientation when an AHRS reports one.

    ``orientation_xyzw`` is the sensor's world_T_imu rotation as the driver gives it; the IMU
    frontend decides which world (ENU, NED, magnetic) through config, not here.
    """

    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro: np.ndarray = field(default_factory=lambda: np.zeros(3))
    orientation_xyzw: Optional[np.ndarray] = None
    orientation_covariance: Optional[np.ndarray] = None
    accel_covariance: Optional[np.ndarray] = None
    gyro_covariance: Optional[np.ndarray] = None

    kind: ClassVar[str] = "imu"


@dataclass(frozen=True)
class WheelOdometry(Stamped):
    """Wheel (or any dead-reckoning) odometry: a pose in the odometry frame and/or body twist.

    Either part may be missing: CARMEN ODOM gives a planar pose and speeds, nav_msgs/Odometry
    gives both with covariance, some drivers fill only the twist.
    ``pose`` is 4x4 odom_T_body; ``twist`` is [vx, vy, vz, wx, wy, wz] in the body frame.
    """

    pose: Optional[np.ndarray] = None
    twist: Optional[np.ndarray] = None
    pose_covariance: Optional[np.ndarray] = None
    twist_covariance: Optional[np.ndarray] = None
    child_frame_id: str = ""

    kind: ClassVar[str] = "odom"


@dataclass(frozen=True)
class ScanOdometry(Stamped):
    """The robot's odometry pose that a laser scan record carries, at the scan's own stamp.

    CARMEN FLASER / ROBOTLASER1 lines log it with every scan; the LiDAR frontend takes the step
    between two scans' poses as the registration's initial guess (on logs with irregular timing and
    turns on the spot, KISS-ICP's constant velocity misses). A message of its own, so no frontend
    asks a scan for a field only one format has. ``pose`` is 4x4 odom_T_body.
    """

    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    kind: ClassVar[str] = "scan_odom"


@dataclass(frozen=True)
class LandmarkObservation(Stamped):
    """A landmark seen from the body: position in the sensor frame, class and its confidence.

    ``landmark_id`` is set only when the source knows the association (Victoria Park, a
    simulator); otherwise data association is the landmark frontend's job.
    """

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    covariance: Optional[np.ndarray] = None
    label: str = "unknown"
    confidence: float = 1.0
    landmark_id: Optional[int] = None

    kind: ClassVar[str] = "landmark"

    @property
    def bearing(self) -> float:
        return float(np.arctan2(self.position[1], self.position[0]))

    @property
    def range(self) -> float:
        return float(np.hypot(self.position[0], self.position[1]))


def _as_pose_array(poses: np.ndarray) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"poses must be Nx4x4, got shape {arr.shape}")
    return arr


@dataclass
class Trajectory:
    """Time-stamped world_T_body poses, with optional 6x6 covariances and the datum they live in.

    Covariances are in the Pose3 tangent order [rot, trans], GTSAM's convention, so marginals
    from the smoother drop in unchanged. ``datum`` is a ``graphloc.geo.Datum`` or None for
    trajectories with no geodetic anchor (wheel odometry frame, a KITTI sequence).
    """

    timestamps: np.ndarray
    poses: np.ndarray
    covariances: Optional[np.ndarray] = None
    datum: Optional[object] = None
    frame: str = "world"

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = _as_pose_array(self.poses) if len(self.timestamps) else np.zeros((0, 4, 4))
        if len(self.timestamps) != len(self.poses):
            raise ValueError(f"{len(self.timestamps)} timestamps but {len(self.poses)} poses")
        if self.covariances is not None:
            self.covariances = np.asarray(self.covariances, dtype=np.float64)
            if self.covariances.shape != (len(self.timestamps), 6, 6):
                raise ValueError(f"covariances must be Nx6x6, got {self.covariances.shape}")

    def __len__(self) -> int:
        return len(self.timestamps)

    @classmethod
    def from_positions(cls, timestamps: np.ndarray, xyz: np.ndarray, **kw) -> "Trajectory":
        """Position-only trajectory (GNSS tracks): identity rotations."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        poses = np.tile(np.eye(4), (len(xyz), 1, 1))
        poses[:, :3, 3] = xyz
        return cls(np.asarray(timestamps, dtype=np.float64), poses, **kw)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        return self.poses[:, :3, :3]

    def path_length(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def is_time_sorted(self) -> bool:
        return bool(np.all(np.diff(self.timestamps) > 0))

    def subset(self, mask: np.ndarray) -> "Trajectory":
        cov = None if self.covariances is None else self.covariances[mask]
        return Trajectory(self.timestamps[mask], self.poses[mask], cov, self.datum, self.frame)

    def interpolate(self, times: np.ndarray) -> "Trajectory":
        """Poses at ``times``: linear in translation, slerp in rotation.

        Times outside the span raise: extrapolating a trajectory silently is how evaluation
        figures end up wrong without anyone noticing.
        """
        from scipy.spatial.transform import Rotation, Slerp

        times = np.asarray(times, dtype=np.float64).reshape(-1)
        if len(self) < 2:
            raise ValueError("need at least two poses to interpolate")
        if not self.is_time_sorted():
            raise ValueError("trajectory timestamps must be strictly increasing to interpolate")
        lo, hi = self.timestamps[0], self.timestamps[-1]
        if np.any(times < lo - 1e-9) or np.any(times > hi + 1e-9):
            raise ValueError(f"times outside the trajectory span [{lo:.6f}, {hi:.6f}]")
        times_c = np.clip(times, lo, hi)
        slerp = Slerp(self.timestamps, Rotation.from_matrix(self.rotations))
        out = np.tile(np.eye(4), (len(times_c), 1, 1))
        out[:, :3, :3] = slerp(times_c).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(times_c, self.timestamps, self.positions[:, k])
        return Trajectory(times, out, None, self.datum, self.frame)

    def transformed(self, T: np.ndarray, scale: float = 1.0) -> "Trajectory":
        """Apply a similarity T (4x4 rotation+translation) with scale to every pose: T * s * pose."""
        out = self.poses.copy()
        out[:, :3, 3] = scale * (T[:3, :3] @ self.positions.T).T + T[:3, 3]
        out[:, :3, :3] = np.einsum("ij,njk->nik", T[:3, :3], self.rotations)
        return Trajectory(self.timestamps.copy(), out, None, self.datum, self.frame)

    def align_to(self, reference: "Trajectory", mode: str = "se3") -> tuple["Trajectory", np.ndarray, float]:
        """Align this trajectory's positions onto ``reference`` (same length, matched poses).

        Uses evo's Umeyama implementation (Umeyama 1991) so our figures match evo's exactly.
        Returns the aligned trajectory, the 4x4 transform and the scale (1 for se3/none).
        """
        from evo.core.geometry import umeyama_alignment

        if mode == "none":
            return self, np.eye(4), 1.0
        if mode not in ("se3", "sim3"):
            raise ValueError(f"unknown alignment {mode!r}: use se3, sim3 or none")
        if len(self) != len(reference):
            raise ValueError("alignment needs matched trajectories of equal length")
        r, t, s = umeyama_alignment(self.positions.T, reference.positions.T, with_scale=(mode == "sim3"))
        T = np.eye(4)
        T[:3, :3] = r
        T[:3, 3] = t
        return self.transformed(T, s), T, float(s)


@dataclass(frozen=True)
class RawGnssEpoch(Stamped):
    """One receiver epoch of raw GNSS: per-satellite arrays, all of length N (one row per signal).

    Below the fix: the tightly coupled frontend weighs each satellite itself (and the building map
    says which are in sight), so one NLOS satellite costs one row, not the whole fix. ``t`` is on the
    log's clock (UTC POSIX seconds for phone and receiver logs, like their fixes); ``gps_time_s``
    is the same instant in GPS seconds, which ephemeris and satellite clocks need. ECEF is WGS84
    metres. Where the source gives no value a row is NaN (satellite states without ephemeris,
    Doppler a logger did not report); ``iono_m``/``tropo_m`` NaN means "use the frontend's model".
    ``sat_clock_m`` is added to the pseudorange (c * dt_sv); ``isrb_m`` (inter-signal bias) is
    subtracted. ``receiver_ecef`` is the receiver's or the file's own position solution, kept for
    comparison only (never an input to an estimate).
    """

    gps_time_s: float = float("nan")
    constellation: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    sv_id: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    signal: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=object))
    pseudorange_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pseudorange_sigma_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    range_rate_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    range_rate_sigma_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cn0_dbhz: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sat_pos_ecef: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sat_vel_ecef: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sat_clock_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sat_clock_drift_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    iono_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tropo_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    isrb_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    receiver_ecef: Optional[np.ndarray] = None
    clock_discontinuity: Optional[int] = None

    kind: ClassVar[str] = "raw_gnss"

    def __post_init__(self) -> None:
        n = len(np.asarray(self.pseudorange_m).reshape(-1))
        where = self.origin or "RawGnssEpoch"
        for name in ("constellation", "signal"):
            a = np.asarray(getattr(self, name), dtype=object).reshape(-1)
            if len(a) != n:
                raise ValueError(f"{where}: {name} has {len(a)} rows, pseudorange_m {n}")
            object.__setattr__(self, name, a)
        sv = np.asarray(self.sv_id, dtype=np.int64).reshape(-1)
        if len(sv) != n:
            raise ValueError(f"{where}: sv_id has {len(sv)} rows, pseudorange_m {n}")
        object.__setattr__(self, "sv_id", sv)
        for name in ("pseudorange_m", "pseudorange_sigma_m", "range_rate_mps", "range_rate_sigma_mps", "cn0_dbhz",
                     "sat_clock_m", "sat_clock_drift_mps", "iono_m", "tropo_m", "isrb_m"):
            a = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if len(a) != n:
                raise ValueError(f"{where}: {name} has {len(a)} rows, pseudorange_m {n}")
            object.__setattr__(self, name, a)
        for name in ("sat_pos_ecef", "sat_vel_ecef"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (n, 3):
                raise ValueError(f"{where}: {name} must be ({n}, 3), got {a.shape}")
            object.__setattr__(self, name, a)
        if self.receiver_ecef is not None:
            object.__setattr__(self, "receiver_ecef", np.asarray(self.receiver_ecef, dtype=np.float64).reshape(3))

    @property
    def n_sat(self) -> int:
        return int(len(self.pseudorange_m))

    def subset(self, keep: np.ndarray) -> "RawGnssEpoch":
        """The same epoch with only the rows where ``keep`` is true (a reader's or a gate's choice)."""
        keep = np.asarray(keep, dtype=bool)
        rows = {f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(self)
                if isinstance(getattr(self, f.name), np.ndarray) and f.name != "receiver_ecef"}
        return dataclasses.replace(self, **rows)


@dataclass(frozen=True)
class CameraFrame(Stamped):
    """One camera image with what is needed to project into it.

    ``image`` is (height, width, 3) uint8 RGB; ``K`` the 3x3 pinhole intrinsics of the CameraInfo
    published beside it (None when the log has none yet); ``body_T_camera`` the 4x4 pose of the
    image's frame (``frame_id``, the optical frame: z forward, x right, y down) in the vehicle frame,
    from the log's /tf_static (None when the log does not give it: the consumer's config must).
    """

    image: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), dtype=np.uint8))
    K: Optional[np.ndarray] = None
    body_T_camera: Optional[np.ndarray] = None

    kind: ClassVar[str] = "camera"
