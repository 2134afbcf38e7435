"""GTSAM's Victoria Park file (``gtsam.findExampleDataFile("victoria_park.txt")``) as graphloc messages.

Lines (GTSAM's 2D text format, parsed by ``gtsam::load2D``):
``ODOMETRY i j dx dy dtheta c11 c12 c13 c22 c23 c33`` (relative pose i -> j, its covariance's upper
triangle) and ``LANDMARK pose_id landmark_id lx ly v1 v2 v3`` (tree position in the robot frame, its
xy covariance upper triangle). Poses and landmarks share one id space in the file (pose 4 -> pose 6:
landmark 5 sits between), so poses are renumbered 0..n in chain order and pose n is "time" n s
here, as the file has no clock. Landmark ids are kept on the observations (``landmark_id``) so a run
can hide them from association and still score it. Registered as the log format ``victoria_park``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import gtsam
import numpy as np

from ..core.rejections import LogReadError
from ..types import LandmarkObservation, Stamped, WheelOdometry
from .source import LogSource, register_source

__all__ = ["VictoriaPark", "VictoriaParkLog", "read_victoria_park"]


@dataclass
class VictoriaPark:
    """Odometry steps (n, 3) with covariances (n, 3, 3) from pose i to i+1, and tree sightings."""

    odometry: np.ndarray
    odometry_cov: np.ndarray
    pose_ids: np.ndarray  # (n+1,) the file's pose ids (ids are shared with landmarks: not contiguous)
    obs_pose: np.ndarray  # (m,) pose index (0..n), not the file's id
    obs_id: np.ndarray  # (m,) landmark id
    obs_xy: np.ndarray  # (m, 2)
    obs_cov: np.ndarray  # (m, 2, 2)
    path: str

    @property
    def n_poses(self) -> int:
        return len(self.odometry) + 1

    def dead_reckoning(self) -> np.ndarray:
        """Pose2 (x, y, theta) per pose id by chaining the odometry from the origin."""
        out = np.zeros((self.n_poses, 3))
        p = gtsam.Pose2()
        for i, (dx, dy, dt) in enumerate(self.odometry):
            p = p.compose(gtsam.Pose2(dx, dy, dt))
            out[i + 1] = [p.x(), p.y(), p.theta()]
        return out

    def messages(self, dt: float = 1.0) -> list:
        """WheelOdometry (odom_T_body poses, one per pose id) and LandmarkObservation messages, time ordered.

        The true id stays on each observation as ground truth for scoring: the landmark frontend
        reads it only with association method ``given``; ICNN, JCBB and hybrid never see it.
        """
        poses = self.dead_reckoning()
        msgs = []
        by_pose: dict[int, list[int]] = {}
        for k, pid in enumerate(self.obs_pose):
            by_pose.setdefault(int(pid), []).append(k)
        for i, (x, y, th) in enumerate(poses):
            T = np.eye(4)
            T[:2, :2] = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
            T[:2, 3] = [x, y]
            t = i * dt
            msgs.append(WheelOdometry(t=t, origin=f"{Path(self.path).name}:pose {i}", pose=T))
            for k in by_pose.get(i, []):
                msgs.append(LandmarkObservation(
                    t=t, origin=f"{Path(self.path).name}:LANDMARK #{k}", position=np.array([*self.obs_xy[k], 0.0]),
                    covariance=self.obs_cov[k], landmark_id=int(self.obs_id[k])))
        return msgs


def _floats(path: Path, lineno: int, parts: list[str], n: int, tag: str) -> list[float]:
    if len(parts) != n:
        raise LogReadError(path, f"{tag} needs {n - 1} values, got {len(parts) - 1}", record=f"line {lineno}")
    try:
        vals = [float(p) for p in parts[1:]]
    except ValueError:
        raise LogReadError(path, f"not a number in {' '.join(parts[1:])!r}", record=f"line {lineno}", field=tag) from None
    if not all(np.isfinite(vals)):
        raise LogReadError(path, "non-finite value", record=f"line {lineno}", field=tag)
    return vals


def read_victoria_park(path: Path | str) -> VictoriaPark:
    """Parse the file; odometry must chain 0->1->2...; anything else is a LogReadError with its line."""
    path = Path(path)
    if not path.is_file():
        raise LogReadError(path, "no such file")
    odo, odo_cov, op, oid, oxy, ocov = [], [], [], [], [], []
    pose_ids: list[int] = []
    with path.open() as fh:
        for lineno, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            if tag == "ODOMETRY":
                v = _floats(path, lineno, parts, 12, tag)
                i, j = int(v[0]), int(v[1])
                if not pose_ids:
                    pose_ids.append(i)
                if i != pose_ids[-1] or j <= i:
                    raise LogReadError(path, f"odometry {i}->{j} does not continue the chain at pose {pose_ids[-1]}",
                                       record=f"line {lineno}", field="i,j")
                pose_ids.append(j)
                odo.append(v[2:5])
                c11, c12, c13, c22, c23, c33 = v[5:]
                odo_cov.append([[c11, c12, c13], [c12, c22, c23], [c13, c23, c33]])
            elif tag == "LANDMARK":
                v = _floats(path, lineno, parts, 8, tag)
                op.append((int(v[0]), lineno))
                oid.append(int(v[1]))
                oxy.append(v[2:4])
                ocov.append([[v[4], v[5]], [v[5], v[6]]])
            else:
                raise LogReadError(path, f"unknown record {tag!r} (want ODOMETRY or LANDMARK)", record=f"line {lineno}")
    if not odo:
        raise LogReadError(path, "no ODOMETRY lines")
    index = {pid: n for n, pid in enumerate(pose_ids)}
    op_idx = []
    for pid, lineno in op:
        if pid not in index:
            raise LogReadError(path, f"LANDMARK refers to pose {pid}, which no ODOMETRY line reaches",
                               record=f"line {lineno}", field="pose_id")
        op_idx.append(index[pid])
    op_a = np.array(op_idx, dtype=int)
    return VictoriaPark(np.array(odo), np.array(odo_cov), np.array(pose_ids, dtype=int), op_a, np.array(oid, dtype=int),
                        np.array(oxy).reshape(-1, 2), np.array(ocov).reshape(-1, 2, 2), str(path))


@register_source("victoria_park")
class VictoriaParkLog(LogSource):
    """The file as a log: one WheelOdometry pose per pose id (1 s apart) and its trees' LandmarkObservations."""

    clock = "pose index (the file has no clock): pose n at n seconds"

    def __init__(self, path, dt: float = 1.0) -> None:
        super().__init__(path)
        self.dt = float(dt)

    @classmethod
    def can_open(cls, path: Path) -> bool:
        if not path.is_file() or path.suffix != ".txt":
            return False
        with path.open() as fh:
            head = fh.readline().split()
        return bool(head) and head[0] in ("ODOMETRY", "LANDMARK")

    def _messages(self) -> Iterator[Stamped]:
        yield from read_victoria_park(self.path).messages(self.dt)
