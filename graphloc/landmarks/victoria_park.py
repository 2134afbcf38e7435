"""GTSAM's Victoria Park file (``gtsam.findExampleDataFile("victoria_park.txt")``) as graphloc messages.

Lines (GTSAM's 2D text format, parsed by ``gtsam::load2D``):
``ODOMETRY i j dx dy dtheta c11 c12 c13 c22 c23 c33`` (relative pose i -> j, its covariance's upper
triangle) and ``LANDMARK pose_id landmark_id lx ly v1 v2 v3`` (tree position in the robot frame, its
xy covariance upper triangle). Poses and landmarks share one id space in the file (pose 4 -> pose 6:
landmark 5 sits between), so poses are renumbered 0..n in chain order and pose n is "time" n s
here, as the file has no clock. Landmark ids are kept on the observations (``landmark_id``) so a run can hide them
from association and still score it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import gtsam
import numpy as np

from ..graph.pose_graph import X
from ..io.errors import LogReadError
from ..types import LandmarkObservation, WheelOdometry

__all__ = ["VictoriaPark", "read_victoria_park", "DriftModel", "biased_odometry_factor", "W"]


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


# -- odometry with a yaw-rate bias -------------------------------------------------------------------
#
# The file's odometry is dead reckoning from wheel speed and steering angle. Its per-step covariance
# (yaw sigma 2 mrad) is right for the step-to-step scatter but the errors are not white: the steering
# offset turns the car a few mrad per metre in one direction for hundreds of metres. A random walk of
# the file's sigma then claims ~20 mrad of heading uncertainty after 100 steps where the chained
# steps are off by ~180 mrad, so every gate built from the marginals is too small when the car comes
# back to old trees (low recall), and inflating the white noise instead lets the trees pull the
# heading anywhere (low precision). The standard remedy is a state for the systematic error: a
# heading drift rate beta (rad per metre driven), one value per segment of keyframes, a random walk
# between segments, estimated from the trees like a gyro bias is from GNSS.

W = gtsam.symbol_shorthand.W  # yaw drift rate (rad/m) of odometry segment s, a Vector1


def _ez_adjoint(C: gtsam.Pose3) -> np.ndarray:
    """d Logmap-argument / d beta for C = Yaw(-beta) * M, in C's right tangent: -Ad(C^-1) e_yaw."""
    return -C.inverse().AdjointMap()[:, 2]


def biased_odometry_factor(k1: int, k2: int, kb: int, step: np.ndarray, cov3: np.ndarray,
                           flat_sigma: float = 1e-3) -> gtsam.CustomFactor:
    """Between X(k1) and X(k2) with measured planar step (dx, dy, dyaw) whose true yaw is
    dyaw + beta * |(dx, dy)|, beta = W(kb). ``cov3`` is the file's covariance of (dx, dy, dyaw);
    roll, pitch and z (the graph is Pose3) get ``flat_sigma``.

    Error: Logmap((Z0 * Yaw(beta*ds))^-1 * X1^-1 X2) in Pose3 tangent order [rot, trans]."""
    dx, dy, dth = (float(v) for v in step)
    ds = float(np.hypot(dx, dy))
    Z0inv = gtsam.Pose3(gtsam.Rot3.Yaw(dth), gtsam.Point3(dx, dy, 0.0)).inverse()
    c = np.asarray(cov3, dtype=np.float64)
    cov6 = np.diag([flat_sigma ** 2, flat_sigma ** 2, c[2, 2], c[0, 0], c[1, 1], flat_sigma ** 2])
    cov6[3, 4] = cov6[4, 3] = c[0, 1]
    cov6[2, 3] = cov6[3, 2] = c[0, 2]
    cov6[2, 4] = cov6[4, 2] = c[1, 2]

    def err(this: gtsam.CustomFactor, values: gtsam.Values, H: Optional[list]) -> np.ndarray:
        x1, x2 = values.atPose3(this.keys()[0]), values.atPose3(this.keys()[1])
        beta = float(values.atVector(this.keys()[2])[0])
        H1 = np.zeros((6, 6), order="F")
        H2 = np.zeros((6, 6), order="F")
        D = x1.between(x2, H1, H2)
        C = gtsam.Pose3(gtsam.Rot3.Yaw(-beta * ds), gtsam.Point3(0, 0, 0)).compose(Z0inv.compose(D))
        HL = np.zeros((6, 6), order="F")
        e = gtsam.Pose3.Logmap(C, HL)
        if H is not None:
            H[0] = HL @ H1
            H[1] = HL @ H2
            H[2] = (HL @ _ez_adjoint(C) * ds).reshape(6, 1)
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(cov6), [X(k1), X(k2), W(kb)], err)


def drift_walk_factor(s: int, sigma: float) -> gtsam.CustomFactor:
    """W(s+1) - W(s) ~ N(0, sigma^2): the drift rate wanders slowly (tyre wear, load, road camber)."""

    def err(this: gtsam.CustomFactor, values: gtsam.Values, H: Optional[list]) -> np.ndarray:
        a, b = values.atVector(this.keys()[0]), values.atVector(this.keys()[1])
        if H is not None:
            H[0] = -np.eye(1)
            H[1] = np.eye(1)
        return np.asarray(b - a, dtype=np.float64).reshape(1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [W(s), W(s + 1)], err)


@dataclass
class DriftModel:
    """Yaw drift rate per ``segment`` keyframes: prior N(0, prior_sigma) on the first, random walk of
    ``walk_sigma_per_sqrt_m`` * sqrt(segment length in metres) between segments."""

    segment: int = 20
    prior_sigma: float = 0.01  # rad/m: 0.6 deg per metre, far above any calibrated car
    walk_sigma_per_sqrt_m: float = 3e-4

    def add_step(self, pg, vp: "VictoriaPark", i: int) -> None:
        """Factors for odometry step i-1 -> i (and the drift state it needs) into PoseGraph ``pg``."""
        s = (i - 1) // self.segment
        if not pg.values.exists(W(s)):
            pg.values.insert(W(s), np.zeros(1))
            if s == 0:
                pg.add(gtsam.PriorFactorVector(W(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, self.prior_sigma)),
                       "odom_drift")
            else:
                lo = (s - 1) * self.segment
                seg_m = float(np.hypot(vp.odometry[lo:lo + self.segment, 0], vp.odometry[lo:lo + self.segment, 1]).sum())
                pg.add(drift_walk_factor(s - 1, self.walk_sigma_per_sqrt_m * np.sqrt(max(seg_m, 1.0))), "odom_drift")
        pg.add(biased_odometry_factor(i - 1, i, s, vp.odometry[i - 1], vp.odometry_cov[i - 1]), "odom")
