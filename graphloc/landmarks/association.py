"""Data association of detections to landmarks: ICNN, JCBB (Neira & Tardos 2001) and their hybrid.

Everything is planar (x, y in the body frame of the keyframe): cones and trunks are vertical, and
the height of a cone's reference point says nothing about which cone it is.

Innovation of detection i against landmark j: nu = z_i - h_j, with h_j the landmark in the body
frame. Its covariance S_ij = R_i + P_j + J_j P_pose J_j^T: detection noise, landmark uncertainty and
the pose uncertainty shared by all pairings of one keyframe (J_j = [-I, -perp(h_j)] for the pose
error [dx, dy, dyaw] in the body frame). That shared term is why joint compatibility differs from
individual compatibility, and it is evaluated with the Woodbury identity, so a JCBB node costs one
3x3 solve however many pairings it holds:

    nu^T S^-1 nu = sum_i a_i - b^T (P_pose^-1 + sum_i B_i)^-1 b,
    a_i = nu_i^T D_i^-1 nu_i,  B_i = J_i^T D_i^-1 J_i,  b = sum_i J_i^T D_i^-1 nu_i,  D_i = R_i + P_j.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from scipy.stats import chi2

__all__ = ["AssociationProblem", "icnn", "jcbb", "hybrid", "associate"]


@lru_cache(maxsize=256)
def _gate(probability: float, dof: int) -> float:
    """Chi-square gate: scipy's ppf costs 0.1-0.3 ms a call, and every keyframe asks for the same few."""
    return float(chi2.ppf(probability, dof))


@dataclass
class AssociationProblem:
    """Detections z (k, 2) with covariances R (k, 2, 2); predicted landmarks h (m, 2) with P (m, 2, 2).

    ``pose_cov`` is the 3x3 covariance of the pose error [dx, dy, dyaw]; ``allowed`` (k, m) forbids
    pairings (colour constraint); ``gate_probability`` sets the chi-square gates.
    """

    z: np.ndarray
    R: np.ndarray
    h: np.ndarray
    P: np.ndarray
    pose_cov: np.ndarray
    allowed: np.ndarray
    gate_probability: float = 0.99

    def __post_init__(self) -> None:
        k, m = len(self.z), len(self.h)
        self.allowed = np.asarray(self.allowed, bool).reshape(k, m)
        pc = np.asarray(self.pose_cov, dtype=np.float64) + np.eye(3) * 1e-12
        self._Pinv = np.linalg.inv(pc)
        if k == 0 or m == 0:
            self.a = np.zeros((k, m))
            self.B = np.zeros((k, m, 3, 3))
            self.b = np.zeros((k, m, 3))
            self.d2 = np.full((k, m), np.inf)
            return
        # every (detection, landmark) pairing in closed form on (k, m) arrays: batched inv/solve and a
        # three-operand einsum cost 0.9 ms a keyframe for k=8, m=30, all of it per-call overhead
        nx = self.z[:, None, 0] - self.h[None, :, 0]  # nu = z - h, (k, m)
        ny = self.z[:, None, 1] - self.h[None, :, 1]
        p = self.R[:, None, 0, 0] + self.P[None, :, 0, 0]  # D = R + P = [[p, q], [q, r]]
        q = 0.5 * (self.R[:, None, 0, 1] + self.R[:, None, 1, 0] + self.P[None, :, 0, 1] + self.P[None, :, 1, 0])
        r = self.R[:, None, 1, 1] + self.P[None, :, 1, 1]
        det = p * r - q * q
        ia, ib, ic = r / det, -q / det, p / det  # D^-1 = [[ia, ib], [ib, ic]]
        hx, hy = self.h[None, :, 0], self.h[None, :, 1]
        d0, d1 = ia * nx + ib * ny, ib * nx + ic * ny  # D^-1 nu
        self.a = nx * d0 + ny * d1
        # J = [[-1, 0, h_y], [0, -1, -h_x]] (J = [-I, -perp(h)]): b = J^T D^-1 nu, B = J^T D^-1 J
        b2 = hy * d0 - hx * d1
        self.b = np.stack([-d0, -d1, b2], axis=-1)
        u, v = ia * hy - ib * hx, ib * hy - ic * hx  # D^-1 [h_y, -h_x]
        B22 = hy * u - hx * v
        self._B_terms = (ia, ib, ic, u, v, B22)
        Pi = 0.5 * (self._Pinv + self._Pinv.T)
        # M = P_pose^-1 + B (symmetric 3x3): b^T M^-1 b by its adjugate
        m00, m01, m02 = Pi[0, 0] + ia, Pi[0, 1] + ib, Pi[0, 2] - u
        m11, m12, m22 = Pi[1, 1] + ic, Pi[1, 2] - v, Pi[2, 2] + B22
        c00, c01, c02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11
        c11, c12, c22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
        detM = m00 * c00 + m01 * c01 + m02 * c02
        b0, b1 = -d0, -d1
        quad = (c00 * b0 * b0 + c11 * b1 * b1 + c22 * b2 * b2 + 2 * (c01 * b0 * b1 + c02 * b0 * b2 + c12 * b1 * b2))
        self.d2 = self.a - quad / detM
        self.gate1 = _gate(self.gate_probability, 2)
        self.compatible = (self.d2 < self.gate1) & self.allowed

    @cached_property
    def B(self) -> np.ndarray:
        """J^T D^-1 J per pairing (k, m, 3, 3): only JCBB's joint NIS needs it, so only JCBB builds it."""
        ia, ib, ic, u, v, B22 = self._B_terms
        return np.stack([np.stack([ia, ib, -u], -1), np.stack([ib, ic, -v], -1), np.stack([-u, -v, B22], -1)], -2)

    @property
    def k(self) -> int:
        return len(self.z)

    def joint_nis(self, pairs: list[tuple[int, int]]) -> float:
        if not pairs:
            return 0.0
        ii, jj = np.array(pairs).T
        a = self.a[ii, jj].sum()
        b = self.b[ii, jj].sum(axis=0)
        M = self._Pinv + self.B[ii, jj].sum(axis=0)
        return float(a - b @ np.linalg.solve(M, b))

    def candidates(self) -> np.ndarray:
        """Individually compatible landmarks per detection (k,) counts."""
        if self.k == 0 or len(self.h) == 0:
            return np.zeros(self.k, dtype=int)
        return self.compatible.sum(axis=1)


def icnn(pb: AssociationProblem) -> np.ndarray:
    """Individual compatibility nearest neighbour: each detection to its nearest (Mahalanobis) gated
    landmark; a landmark claimed twice goes to the nearer detection (the other stays unmatched)."""
    out = np.full(pb.k, -1, dtype=int)
    if pb.k == 0 or len(pb.h) == 0:
        return out
    d2 = np.where(pb.compatible, pb.d2, np.inf)
    order = np.dstack(np.unravel_index(np.argsort(d2, axis=None), d2.shape))[0]
    used = set()
    for i, j in order:
        if not np.isfinite(d2[i, j]):
            break
        if out[i] >= 0 or j in used:
            continue
        out[i] = j
        used.add(int(j))
    return out


def jcbb(pb: AssociationProblem, max_nodes: int = 5000) -> tuple[np.ndarray, int]:
    """Joint compatibility branch and bound: the largest set of pairings that is jointly compatible
    (joint NIS under the chi-square gate of 2n dof), the lowest joint NIS among equals.

    Detections with fewer candidates are branched first; the search stops after ``max_nodes``
    nodes and returns the best hypothesis found by then. Returns (assignment, nodes visited).
    """
    k = pb.k
    out = np.full(k, -1, dtype=int)
    if k == 0 or len(pb.h) == 0:
        return out, 0
    cands = [list(np.flatnonzero(pb.compatible[i])[np.argsort(pb.d2[i, pb.compatible[i]])]) for i in range(k)]
    order = [i for i in np.argsort([len(c) for c in cands], kind="stable") if cands[i]]
    gates = np.array([_gate(pb.gate_probability, 2 * n) for n in range(1, len(order) + 1)])
    best: dict = {"pairs": [], "nis": np.inf}
    nodes = 0

    def rec(level: int, pairs: list, used: set) -> None:
        nonlocal nodes
        if nodes >= max_nodes:
            return
        nodes += 1
        if level == len(order):
            n, nis = len(pairs), pb.joint_nis(pairs)
            if n > len(best["pairs"]) or (n == len(best["pairs"]) and nis < best["nis"]):
                best["pairs"], best["nis"] = list(pairs), nis
            return
        i = order[level]
        for j in cands[i]:
            if j in used:
                continue
            trial = pairs + [(i, j)]
            if pb.joint_nis(trial) < gates[len(trial) - 1]:
                used.add(j)
                rec(level + 1, trial, used)
                used.discard(j)
        if len(pairs) + (len(order) - level - 1) > len(best["pairs"]):
            rec(level + 1, pairs, used)  # detection i unmatched (new landmark or clutter)

    rec(0, [], set())
    for i, j in best["pairs"]:
        out[i] = j
    return out, nodes


def hybrid(pb: AssociationProblem, max_nodes: int = 5000) -> tuple[np.ndarray, bool]:
    """ICNN, unless some detection has more than one candidate in its gate: then JCBB.
    Returns (assignment, whether JCBB ran)."""
    if np.any(pb.candidates() > 1):
        return jcbb(pb, max_nodes)[0], True
    return icnn(pb), False


def associate(pb: AssociationProblem, method: str, max_nodes: int = 5000) -> tuple[np.ndarray, bool]:
    """Dispatch by name (icnn, jcbb, hybrid); returns (assignment, whether JCBB ran)."""
    if method == "icnn":
        return icnn(pb), False
    if method == "jcbb":
        return jcbb(pb, max_nodes)[0], True
    if method == "hybrid":
        return hybrid(pb, max_nodes)
    raise ValueError(f"unknown association method {method!r}: use icnn, jcbb or hybrid")
