"""Line factors: matched facade points against OSM edge lines, one GTSAM factor per keyframe.

Point-to-line (default). For every chosen point p of a matched segment (body frame, 3D), with
world_T_body = (R, t) and the area's map offset D = (R_D, t_D) about the area centre c
(published-map point m = c + R_D (w - c) + t_D for a true-world point w):

    w = (R p + t)_xy,   m = c + R_D (w - c) + t_D,   r = n . (m - a) / sigma

where a is a point on the matched edge and n its unit outward normal (both in the published map).
The robust kernel is applied per residual, not per factor: each residual is returned as
e = sign(r) sqrt(2 rho(r)), so 0.5 sum e^2 is exactly the robust cost and one bad match at a
keyframe does not down-weight the good ones (GTSAM's Robust noise model would, on a whole factor).
Jacobians are analytic, in each variable's local coordinates (Pose3 [rot, trans] right-perturbed,
Pose2 [x, y, theta]), vectorised over all points; tests check them against numerical differences.

Pose correction (the RIT study's way): align the matched points to the lines in the plane
(Gauss-Newton on dx, dy, dyaw about the body origin, map offset held fixed), and add the corrected
pose as a prior on X(i) with the alignment's covariance (loose in z, roll and pitch).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import gtsam
import numpy as np

__all__ = ["LineMeasurements", "robust_residual", "line_error", "line_factor", "planar_alignment",
           "apply_correction", "pose_correction"]

_J = np.array([[0.0, -1.0], [1.0, 0.0]])


@dataclass(frozen=True)
class LineMeasurements:
    """N point-to-line measurements of one keyframe (see the module docstring for the symbols)."""

    points: np.ndarray  # (N, 3) body frame
    normal: np.ndarray  # (N, 2) edge outward normal, published map
    anchor: np.ndarray  # (N, 2) a point on the edge, published map
    sigma: np.ndarray  # (N,)
    area: np.ndarray  # (N,) index into the factor's offset keys (ignored with no offsets)
    segment: np.ndarray  # (N,) which matched segment each point belongs to (for reports)

    def __len__(self) -> int:
        return int(len(self.points))


def robust_residual(u: np.ndarray, kind: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Whitened residual u -> e = sign(u) sqrt(2 rho(u)) and de/du, for kind none / huber / cauchy."""
    u = np.asarray(u, dtype=np.float64)
    if kind == "none":
        return u, np.ones_like(u)
    a = np.abs(u)
    if kind == "huber":
        rho = np.where(a <= k, 0.5 * u * u, k * a - 0.5 * k * k)
        drho = np.where(a <= k, u, k * np.sign(u))
    elif kind == "cauchy":
        rho = 0.5 * k * k * np.log1p((u / k) ** 2)
        drho = u / (1.0 + (u / k) ** 2)
    else:
        raise ValueError(f"unknown robust kernel {kind!r}: use none, huber or cauchy")
    e = np.sign(u) * np.sqrt(2.0 * rho)
    small = a < 1e-9
    de = np.where(small, 1.0, drho / np.where(small, 1.0, e))
    return e, de


def line_error(pose: gtsam.Pose3, offsets: Sequence[gtsam.Pose2], centres: np.ndarray, m: LineMeasurements,
               robust: str = "none", k: float = 1.0, jacobians: bool = False):
    """Residuals (N,) and, if asked, d/dpose (N, 6) and d/doffset_j (N, 3) for each offset j."""
    T = pose.matrix()
    R, t = T[:3, :3], T[:3, 3]
    w = m.points @ R[:2].T + t[:2]  # (N, 2)
    nx, ny = m.normal[:, 0], m.normal[:, 1]
    if offsets:
        th = np.array([o.theta() for o in offsets])
        co, so = np.cos(th)[m.area], np.sin(th)[m.area]  # R_D = [[co, -so], [so, co]] per point
        tD = np.array([[o.x(), o.y()] for o in offsets])[m.area]
        c = centres[m.area]
        qx, qy = w[:, 0] - c[:, 0], w[:, 1] - c[:, 1]
        mx = c[:, 0] + co * qx - so * qy + tD[:, 0]
        my = c[:, 1] + so * qx + co * qy + tD[:, 1]
        gx, gy = nx * co + ny * so, -nx * so + ny * co  # n^T R_D: d r / d w
    else:
        mx, my, gx, gy = w[:, 0], w[:, 1], nx, ny
    u = (nx * (mx - m.anchor[:, 0]) + ny * (my - m.anchor[:, 1])) / m.sigma
    e, de = robust_residual(u, robust, k)
    if not jacobians:
        return e
    s = de / m.sigma
    v = np.column_stack([gx, gy]) @ R[:2]  # (N, 3): d r / d (R p + t), pulled back through R
    P = m.points
    Hp = np.empty((len(P), 6))
    Hp[:, 0] = P[:, 1] * v[:, 2] - P[:, 2] * v[:, 1]  # p x v: d r / d omega
    Hp[:, 1] = P[:, 2] * v[:, 0] - P[:, 0] * v[:, 2]
    Hp[:, 2] = P[:, 0] * v[:, 1] - P[:, 1] * v[:, 0]
    Hp[:, 3:] = v
    Hp *= s[:, None]  # [rot, trans]
    Ho = []
    if offsets:
        # d m / d theta (right-perturbed) = R_D J q; d m / d t = R_D
        rjx, rjy = co * -qy - so * qx, so * -qy + co * qx  # R_D (J q), J q = (-qy, qx)
        dth = nx * rjx + ny * rjy
        Hall = np.column_stack([gx, gy, dth]) * s[:, None]
        for j in range(len(offsets)):
            Ho.append(Hall * (m.area == j)[:, None])
    return e, Hp, Ho


def line_factor(pose_key: int, offset_keys: Sequence[int], centres: np.ndarray, m: LineMeasurements,
                robust: str, k: float) -> gtsam.CustomFactor:
    """One CustomFactor on X(i) (and the area offsets) holding all of a keyframe's point-to-line residuals."""
    keys = [pose_key, *offset_keys]
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)

    def fn(this: gtsam.CustomFactor, values: gtsam.Values, H: Optional[list]) -> np.ndarray:
        pose = values.atPose3(keys[0])
        offs = [values.atPose2(kk) for kk in keys[1:]]
        if H is None:
            return line_error(pose, offs, centres, m, robust, k)
        e, Hp, Ho = line_error(pose, offs, centres, m, robust, k, jacobians=True)
        H[0] = np.asfortranarray(Hp)
        for j, h in enumerate(Ho):
            H[1 + j] = np.asfortranarray(h)
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(m)), keys, fn)


def _lines_in_world(offsets: Sequence[gtsam.Pose2], centres: np.ndarray, m: LineMeasurements):
    """Each measurement's line (n_w . w = d_w) moved from the published map into the world by its area offset."""
    if not offsets:
        return m.normal, (m.normal * m.anchor).sum(1)
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    RD = np.stack([o.rotation().matrix() for o in offsets])[m.area]
    tD = np.stack([np.array([o.x(), o.y()]) for o in offsets])[m.area]
    c = centres[m.area]
    nw = np.einsum("nji,nj->ni", RD, m.normal)
    dw = (m.normal * m.anchor).sum(1) - (m.normal * (c + tD - np.einsum("nij,nj->ni", RD, c))).sum(1)
    return nw, dw


def planar_alignment(pose: gtsam.Pose3, offsets: Sequence[gtsam.Pose2], centres: np.ndarray, m: LineMeasurements,
                     prior_cov: Optional[np.ndarray] = None, robust_k: Optional[float] = None,
                     iterations: int = 5, min_eig: float = 1e-3) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Planar correction ``x = [dx, dy, dyaw]`` (world, about the body origin) aligning the points to their lines.

    With ``prior_cov`` the correction also pays ``x^T prior_cov^-1 x`` (the prediction); with ``robust_k``
    each residual gets a Cauchy weight of that width in sigmas. Returns ``(x, information)`` with the 3x3
    information of the solution, or None when the system does not fix x, y and yaw.
    """
    nw, dw = _lines_in_world(offsets, centres, m)
    T = pose.matrix()
    b = T[:2, 3]
    q0 = m.points @ T[:2, :3].T  # body-origin-relative world offsets of the points
    W0 = 1.0 / m.sigma ** 2
    Pinv = np.linalg.inv(prior_cov) if prior_cov is not None else np.zeros((3, 3))
    x = np.zeros(3)
    A = Pinv
    for _ in range(iterations):
        c_, s_ = np.cos(x[2]), np.sin(x[2])
        q = q0 @ np.array([[c_, -s_], [s_, c_]]).T
        r = (nw * (b + q + x[:2])).sum(1) - dw
        W = W0 if robust_k is None else W0 / (1.0 + r * r * W0 / robust_k ** 2)
        Jm = np.column_stack([nw, (nw * (q @ _J.T)).sum(1)])
        A = Jm.T @ (Jm * W[:, None]) + Pinv
        if np.linalg.eigvalsh(A).min() < min_eig * W0.max():
            return None
        step = np.linalg.solve(A, Jm.T @ (r * W) + Pinv @ x)
        x = x - step
        if np.abs(step).max() < 1e-6:
            break
    return x, A


def apply_correction(pose: gtsam.Pose3, x: np.ndarray) -> gtsam.Pose3:
    """The pose moved by the planar correction x = [dx, dy, dyaw] (world, about its own origin)."""
    R = gtsam.Rot3.Yaw(float(x[2])).compose(pose.rotation())
    t = pose.translation()
    return gtsam.Pose3(R, gtsam.Point3(t[0] + x[0], t[1] + x[1], t[2]))


def pose_correction(pose: gtsam.Pose3, offsets: Sequence[gtsam.Pose2], centres: np.ndarray, m: LineMeasurements,
                    loose_sigma: float, iterations: int = 3, min_eig: float = 1e-3):
    """RIT-style: planar alignment of the matched points to their lines -> (corrected Pose3, 6x6 covariance).

    Returns None when the lines do not fix x, y and yaw (all parallel, or too few).
    The covariance is in GTSAM's Pose3 tangent at the corrected pose ([rot, trans], body frame).
    """
    out = planar_alignment(pose, offsets, centres, m, iterations=iterations, min_eig=min_eig)
    if out is None:
        return None
    x, A = out
    cov3 = np.linalg.inv(A)  # [dx, dy, dyaw]
    corrected = apply_correction(pose, x)
    Rn = corrected.rotation().matrix()
    # world-frame covariance over [wx, wy, wz, vx, vy, vz]; then into the body tangent
    Cw = np.diag([loose_sigma ** 2, loose_sigma ** 2, 0.0, 0.0, 0.0, loose_sigma ** 2])
    idx = [2, 3, 4]  # wz, vx, vy  <- dyaw, dx, dy
    perm = [2, 0, 1]
    Cw[np.ix_(idx, idx)] = cov3[np.ix_(perm, perm)]
    G = np.zeros((6, 6))
    G[:3, :3] = Rn.T
    G[3:, 3:] = Rn.T
    return corrected, G @ Cw @ G.T
