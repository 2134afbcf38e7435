"""What the daemon publishes: one pose estimate with its covariance, and the causal trajectory so far.

A PoseOut is the answer to a message: a keyframe estimate from the smoother, or an IMU-rate
prediction between keyframes. Its JSON form is the wire form of a pose (docs/online.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
from scipy.spatial.transform import Rotation

from ..rotations import matrix_from_xyzw, quat_xyzw
from ..types import Trajectory

__all__ = ["PoseOut", "PoseStore", "TrajectoryLog"]


@dataclass
class PoseOut:
    """world_T_body at ``t`` (4x4), covariance 6x6 in GTSAM's [rot, trans] tangent order (or None)."""

    t: float
    pose: np.ndarray
    cov: Optional[np.ndarray] = None
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(6))
    source: str = "keyframe"  # keyframe | odometry (a keyframe before its smoother update) | imu | dead_reckoning
    frame: str = "world"  # world once aligned; odom while waiting for the GNSS course
    keyframe: int = -1
    seq: Optional[int] = None  # the message this answers (set by the server)

    def to_json(self) -> dict[str, Any]:
        q = quat_xyzw(self.pose[:3, :3])
        return {
            "type": "pose", "t": float(self.t), "seq": self.seq, "source": self.source, "frame": self.frame,
            "keyframe": int(self.keyframe), "xyz": [float(v) for v in self.pose[:3, 3]],
            "q_xyzw": [float(v) for v in q], "velocity": [float(v) for v in self.velocity],
            "cov": None if self.cov is None else [float(v) for v in np.asarray(self.cov).reshape(-1)],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "PoseOut":
        T = np.eye(4)
        T[:3, :3] = matrix_from_xyzw(d["q_xyzw"])
        T[:3, 3] = d["xyz"]
        cov = None if d.get("cov") is None else np.asarray(d["cov"], float).reshape(6, 6)
        return cls(float(d["t"]), T, cov, np.asarray(d.get("velocity", [0, 0, 0]), float), source=d.get("source", ""),
                   frame=d.get("frame", "world"), keyframe=int(d.get("keyframe", -1)), seq=d.get("seq"))


class TrajectoryLog:
    """Published keyframe poses (t, xyz, quaternion) in compact float arrays, capped at ``keep`` rows.

    Kept small on purpose: the stamp as float64, position and quaternion as float32 (1 mm steps
    10 km from the datum, enough for /map and the live page): 36 bytes a keyframe, about 1.3 MB an
    hour at 10 Hz. The smoother itself forgets everything older than its lag.
    """

    def __init__(self, keep: int = 200_000) -> None:
        self.keep = int(keep)
        self._t = np.zeros(0)
        self._pq = np.zeros((0, 7), np.float32)
        self._buf: list[np.ndarray] = []
        self.frames: list[str] = []

    def add(self, p: PoseOut) -> None:
        q = quat_xyzw(p.pose[:3, :3])
        self._buf.append(np.concatenate([[p.t], p.pose[:3, 3], q]))
        if len(self._buf) >= 256:
            self._flush()

    def _flush(self) -> None:
        if self._buf:
            b = np.asarray(self._buf)
            self._t = np.concatenate([self._t, b[:, 0]])[-self.keep:]
            self._pq = np.concatenate([self._pq, b[:, 1:].astype(np.float32)])[-self.keep:]
            self._buf = []

    @property
    def rows(self) -> np.ndarray:
        return np.column_stack([self._t, self._pq.astype(np.float64)]) if len(self._t) else np.zeros((0, 8))

    def array(self) -> np.ndarray:
        self._flush()
        return self.rows

    def __len__(self) -> int:
        return len(self._t) + len(self._buf)

    def tail(self, n: int) -> np.ndarray:
        """The newest ``n`` rows (t, xyz, quaternion), without joining the whole log: a viewer polling at 10 Hz
        must not copy an hour of keyframes each time."""
        n = max(0, int(n))
        buf = np.asarray(self._buf[-n:]).reshape(-1, 8) if self._buf and n else np.zeros((0, 8))
        k = n - len(buf)
        old = (np.column_stack([self._t[-k:], self._pq[-k:].astype(np.float64)])
               if k > 0 and len(self._t) else np.zeros((0, 8)))
        return np.vstack([old, buf])

    def trajectory(self, datum=None) -> Trajectory:
        a = self.array()
        T = np.tile(np.eye(4), (len(a), 1, 1))
        if len(a):
            T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
            T[:, :3, 3] = a[:, 1:4]
        return Trajectory(a[:, 0].copy(), T, datum=datum)

    def reset_to(self, rows: np.ndarray) -> None:
        self._buf = []
        r = np.asarray(rows, float).reshape(-1, 8)
        self._t, self._pq = r[:, 0].copy(), r[:, 1:].astype(np.float32)


_SOURCES = ("keyframe", "odometry", "imu", "dead_reckoning", "")


class PoseStore:
    """Every pose a client received, in columns: a sequence of PoseOut to read, numbers to hold.

    A replay client gets an IMU-rate pose per IMU sample, hundreds of thousands an hour. As
    PoseOut objects each was two GC-tracked objects and four arrays (~1 kB): the heap grew
    without end and Python's full collections, which walk all of it, grew with it. One paused a
    15-minute soak's client for tens of milliseconds; the burst of overdue messages it sent
    afterwards queued at the daemon and showed up as the daemon's latency drifting. Here a pose
    is one row of preallocated arrays (~160 bytes, covariance as float32), nothing tracked.
    """

    def __init__(self, capacity: int = 4096) -> None:
        self._n = 0
        self._t = np.zeros(capacity)
        self._seq = np.full(capacity, -1, np.int64)
        self._kf = np.zeros(capacity, np.int64)
        self._code = np.zeros(capacity, np.int8)  # source index in _SOURCES, and 8 * (frame == "odom")
        self._pose = np.zeros((capacity, 12))  # rotation rows then translation
        self._vel = np.zeros((capacity, 3), np.float32)
        self._cov = np.full((capacity, 36), np.nan, np.float32)

    def _grow(self) -> None:
        for name in ("_t", "_seq", "_kf", "_code", "_pose", "_vel", "_cov"):
            a = getattr(self, name)
            b = np.full((2 * len(a),) + a.shape[1:], np.nan if name == "_cov" else 0, a.dtype)
            b[: len(a)] = a
            setattr(self, name, b)

    def append(self, p: PoseOut) -> None:
        if self._n == len(self._t):
            self._grow()
        i = self._n
        self._t[i] = p.t
        self._seq[i] = -1 if p.seq is None else int(p.seq)
        self._kf[i] = p.keyframe
        src = _SOURCES.index(p.source) if p.source in _SOURCES else len(_SOURCES) - 1
        self._code[i] = src + (8 if p.frame == "odom" else 0)
        self._pose[i, :9] = p.pose[:3, :3].reshape(-1)
        self._pose[i, 9:] = p.pose[:3, 3]
        self._vel[i] = p.velocity
        if p.cov is not None:
            self._cov[i] = np.asarray(p.cov).reshape(-1)
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def _get(self, i: int) -> PoseOut:
        T = np.eye(4)
        T[:3, :3] = self._pose[i, :9].reshape(3, 3)
        T[:3, 3] = self._pose[i, 9:]
        cov = None if np.isnan(self._cov[i, 0]) else self._cov[i].astype(float).reshape(6, 6)
        code = int(self._code[i])
        return PoseOut(float(self._t[i]), T, cov, self._vel[i].astype(float), source=_SOURCES[code % 8],
                       frame="odom" if code >= 8 else "world", keyframe=int(self._kf[i]),
                       seq=None if self._seq[i] < 0 else int(self._seq[i]))

    def __getitem__(self, i: int) -> PoseOut:
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(i)
        return self._get(i)

    def __iter__(self):
        return (self._get(i) for i in range(self._n))

    def count(self, source: str) -> int:
        """How many poses came from ``source`` (keyframe, odometry, imu, dead_reckoning)."""
        return int(np.count_nonzero(self._code[: self._n] % 8 == _SOURCES.index(source)))

    def of(self, source: str) -> list[PoseOut]:
        return [self._get(int(i)) for i in np.flatnonzero(self._code[: self._n] % 8 == _SOURCES.index(source))]
