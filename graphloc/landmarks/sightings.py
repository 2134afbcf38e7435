"""The measurement model of a sighting: where a landmark estimate puts a detection, the detection's
covariance there, and the bearing-range factor that carries it into the graph.

Factors are ``gtsam.BearingRangeFactor3D`` (C++; thousands per lap) with the detection covariance
carried into the bearing/range space of each measurement, under a robust kernel against the wrong
associations that slip through. Also the small closed-form 2x2 algebra the association and the
landmark lifecycle share (np.linalg costs tens of microseconds of call overhead per tiny matrix).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L

from ..config.landmarks import LandmarkConfig
from ..graph import noise
from ..graph.pose_graph import X
from .detection import centroid_covariances
from .observation import Obs

__all__ = ["SightingModel", "inv2", "inv2_all", "rotated_to_body", "yaw_of", "world_point", "info_world"]


def inv2(A: np.ndarray) -> np.ndarray:
    """Inverse of a 2x2 matrix in closed form (np.linalg.inv costs 25 us of call overhead, and the
    frontend inverts a few per detection)."""
    a, b, c, d = float(A[0, 0]), float(A[0, 1]), float(A[1, 0]), float(A[1, 1])
    det = a * d - b * c
    return np.array([[d, -b], [-c, a]]) / det


def inv2_all(A: np.ndarray) -> np.ndarray:
    """:func:`inv2` of a stack (m, 2, 2)."""
    out = np.empty_like(A)
    out[:, 0, 0], out[:, 1, 1] = A[:, 1, 1], A[:, 0, 0]
    out[:, 0, 1], out[:, 1, 0] = -A[:, 0, 1], -A[:, 1, 0]
    return out / (A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0])[:, None, None]


def rotated_to_body(C: np.ndarray, c: float, s: float) -> np.ndarray:
    """R^T C R for a stack of symmetric 2x2 world covariances C (m, 2, 2) and the yaw rotation R with
    cos ``c``, sin ``s``: in closed form (a three-operand einsum cost 0.1 ms a keyframe)."""
    a, b, d = C[:, 0, 0], 0.5 * (C[:, 0, 1] + C[:, 1, 0]), C[:, 1, 1]
    out = np.empty_like(C)
    out[:, 0, 0] = c * c * a + 2 * c * s * b + s * s * d
    out[:, 0, 1] = out[:, 1, 0] = -c * s * a + (c * c - s * s) * b + c * s * d
    out[:, 1, 1] = s * s * a - 2 * c * s * b + c * c * d
    return out


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def world_point(T: gtsam.Pose3, p: np.ndarray) -> np.ndarray:
    """A body-frame point of pose T in the world."""
    return np.asarray(T.transformFrom(p), dtype=np.float64)


def info_world(T: gtsam.Pose3, cov: np.ndarray) -> np.ndarray:
    """A detection's planar information in the world frame: (R C R^T)^-1 = R C^-1 R^T with R the
    pose's yaw (on floats: two numpy products and an inverse cost more than the arithmetic)."""
    c, s = math.cos(T.rotation().yaw()), math.sin(T.rotation().yaw())
    a, b, d = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
    det = a * d - b * b
    ia, ib, id_ = d / det, -b / det, a / det  # C^-1 (symmetric)
    xx = c * c * ia - 2 * c * s * ib + s * s * id_
    xy = c * s * (ia - id_) + (c * c - s * s) * ib
    yy = s * s * ia + 2 * c * s * ib + c * c * id_
    return np.array([[xx, xy], [xy, yy]])


class SightingModel:
    """Predicted points, covariances at the prediction, the range gate and the factors of sightings."""

    def __init__(self, cfg: LandmarkConfig) -> None:
        self.cfg = cfg

    @staticmethod
    def in_sensor(o: Obs, p_body: np.ndarray) -> np.ndarray:
        """A point of the detection's body frame in its sensor's frame."""
        return o.R_s.T @ (np.asarray(p_body, dtype=np.float64) - o.s0)

    def predicted(self, o: Obs, T: gtsam.Pose3, xyz: np.ndarray) -> Optional[np.ndarray]:
        """Where the landmark estimate puts a LiDAR detection in its sensor's frame (None: not a LiDAR one)."""
        return self.predicted_all([o], T, np.asarray(xyz, dtype=np.float64).reshape(1, 3))[0]

    @staticmethod
    def predicted_all(obs: Sequence[Obs], T: gtsam.Pose3, xyz: np.ndarray) -> list[Optional[np.ndarray]]:
        """:meth:`predicted` of many detections seen from pose T, their landmarks at ``xyz`` (n, 3)."""
        out: list[Optional[np.ndarray]] = [None] * len(obs)
        lid = [a for a, o in enumerate(obs) if o.n]
        if not lid:
            return out
        Tm = T.matrix()
        body = (xyz[lid] - Tm[:3, 3]) @ Tm[:3, :3]  # T^-1 xyz
        Rs = np.array([obs[a].R_s for a in lid])
        sens = np.einsum("nji,nj->ni", Rs, body - np.array([obs[a].s0 for a in lid]))  # R_s^T (body - s0)
        ok = np.isfinite(sens).all(axis=1) & (sens[:, 0] ** 2 + sens[:, 1] ** 2 > 1e-6)
        for a, row, good in zip(lid, sens, ok.tolist()):
            if good:
                out[a] = row
        return out

    @staticmethod
    def predicted_body(o: Obs, s: Optional[np.ndarray]) -> Optional[np.ndarray]:
        """The predicted sensor-frame point ``s`` back in the detection's body frame (None stays None)."""
        return None if s is None else o.R_s @ s + o.s0

    def factor_cov(self, o: Obs, s: Optional[np.ndarray]) -> np.ndarray:
        """The detection's covariance at the predicted range ``s``, not the measured one (see
        ``centroid_covariance``: weights from measured ranges bias the map short)."""
        return self.factor_covs([o], [s])[0]

    def factor_covs(self, obs: Sequence[Obs], S: Sequence[Optional[np.ndarray]]) -> np.ndarray:
        """:meth:`factor_cov` of many detections (n, 3, 3), the LiDAR ones' in one set of numpy calls."""
        out = np.array([o.cov for o in obs], dtype=np.float64).reshape(len(obs), 3, 3)
        lid = [a for a, s in enumerate(S) if s is not None]
        if lid:
            Rs = np.array([obs[a].R_s for a in lid])
            C = centroid_covariances(np.array([S[a][:2] for a in lid]), np.array([obs[a].n for a in lid]),
                                     self.cfg.detection)
            out[lid] = Rs @ C @ Rs.transpose(0, 2, 1)
        return out

    def beyond_range(self, s: Optional[np.ndarray]) -> bool:
        """The max-range gate on the predicted range: detection kept returns to max_range plus the
        noise so this gate, free of the measurement's own noise, decides (no short-range bias)."""
        return s is not None and float(np.hypot(s[0], s[1])) > self.cfg.detection.max_range

    def factor(self, k: int, j: int, p: np.ndarray, cov: np.ndarray,
               at: Optional[np.ndarray] = None) -> gtsam.NonlinearFactor:
        """Bearing-range factor of body-frame point ``p`` with Cartesian covariance ``cov``, carried into
        bearing/range space by the Jacobian at ``at`` (the predicted point; None: ``p`` itself).

        Why at the prediction: mapped at the measured point, a bearing's sigma is the tangential sigma
        over the *measured* range, so each detection's own range error sets the weight of its bearing
        (one that came back 2 % long weighs 4 % more). Weights correlated with the noise bias the
        estimate at second order in the noise: with the RPLidar's 2 % per return the FSDS map came out
        expanded by 2.2e-4 with exact, noise-only detections (noise x0.5: 0.85e-4), and by less than
        0.1e-4 with the Jacobian at the prediction (the same rule as ``centroid_covariance``'s range).
        """
        return self.factors([k], [j], np.asarray(p, dtype=np.float64).reshape(1, 3), np.asarray(cov).reshape(1, 3, 3),
                            [at])[0]

    def factors(self, ks: Sequence[int], js: Sequence[int], P: np.ndarray, covs: np.ndarray,
                ats: Sequence[Optional[np.ndarray]]) -> list[gtsam.NonlinearFactor]:
        """:meth:`factor` of many sightings (X(ks[a]) sees L(js[a]) at P[a]): the Jacobians and
        bearing/range covariances of all of them in one set of numpy calls (a keyframe's sightings
        cost ~45 us each in Python floats), then GTSAM's noise model and factor for each."""
        n = len(ks)
        units = [gtsam.Unit3(p) for p in P]
        Bt = np.array([u.basis() for u in units]).transpose(0, 2, 1)  # (n, 2, 3): the Unit3 tangent basis
        Q = np.array([p if q is None else q for p, q in zip(P, ats)], dtype=np.float64).reshape(n, 3)
        rq = np.sqrt((Q * Q).sum(axis=1))
        bad = ~np.isfinite(rq) | (rq < 1e-3)
        if bad.any():
            Q[bad] = P[bad]
            rq[bad] = np.sqrt((P[bad] ** 2).sum(axis=1))
        N = Q / rq[:, None]
        # J = [B^T (I - n n^T) / rq; n^T]: bearing (Unit3 tangent) and range rows at the prediction
        d = np.einsum("nij,nj->ni", Bt, N)
        J = np.concatenate([(Bt - d[:, :, None] * N[:, None, :]) / rq[:, None, None], N[:, None, :]], axis=1)
        S = J @ covs @ J.transpose(0, 2, 1)
        S = 0.5 * (S + S.transpose(0, 2, 1))
        fb = self.cfg.bearing_sigma_floor_rad ** 2
        S[:, 0, 0] += fb
        S[:, 1, 1] += fb
        S[:, 2, 2] += self.cfg.range_sigma_floor_m ** 2
        r = np.sqrt((P * P).sum(axis=1)).tolist()
        # S is positive definite by construction (a covariance carried by J plus diagonal floors): GTSAM's
        # own Cholesky, without from_covariance's eigenvalue check
        return [gtsam.BearingRangeFactor3D(X(k), L(j), u, rr, noise.robust(gtsam.noiseModel.Gaussian.Covariance(Sa),
                                                                         self.cfg.robust, self.cfg.robust_k))
                for k, j, u, rr, Sa in zip(ks, js, units, r, S)]
