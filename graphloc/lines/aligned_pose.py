"""The RIT study's pose correction as a compiled factor: each keyframe's lines aligned in numpy once,
entered as a GTSAM ``BetweenFactorPose3`` from the area's published-map frame to the keyframe.

Why: a point-to-line ``CustomFactor`` calls back into Python every LM iteration for every keyframe
(1,695 of them on a 1.5 km drive: LM alone 112 s). Here the point-to-line fit happens once per
(re)association in numpy, and the optimiser sees only built-in C++ factors.

The frames. ``M_a`` = world_T_published of area ``a`` (a Pose3 variable, planar: its z, roll and
pitch are held by its prior): a published-map point ``m`` is the world point ``M_a m``. A keyframe's
scan segments matched to published edges give, by a weighted planar alignment, the keyframe's pose
in the published frame ``Z = published_T_body``; since ``Z = M_a^-1 X_i`` the factor is
``BetweenFactorPose3(M_a, X_i, Z)``. Its covariance is the alignment's (x, y, yaw in the world's
axes), plus what the map's own error adds (each building's outline off by ``building_sigma``, one
shift for all of its walls), and free (``free_sigma``) in z, roll and pitch: lines measure nothing
there, so they leave those to the other sensors.

The map offset is reported as before (``D``: published minus true, about the area centre ``c``:
``m = c + R_D (w - c) + t_D``), so ``D = C^-1 M_a^-1 C`` with ``C`` the translation to ``c``.
"""

from __future__ import annotations

from typing import Optional

import gtsam
import numpy as np

from .factor import LineMeasurements, apply_correction, planar_alignment

__all__ = ["map_frame_prior_covariance", "offset_about_centre", "aligned_pose"]


def _centre_pose(centre: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(float(centre[0]), float(centre[1]), 0.0))


def map_frame_prior_covariance(centre: np.ndarray, sigma_xy: float, sigma_yaw: float, tight: float) -> np.ndarray:
    """6x6 covariance of the prior on ``M_a`` at identity that means ``sigma_xy`` / ``sigma_yaw`` about the centre.

    M_a = C D^-1 C^-1, so a tangent perturbation xi of D about the centre is -Ad_C xi of M_a (GTSAM's
    [rot, trans] order); z, roll and pitch are held at ``tight`` (a 2D map says nothing about them).
    """
    S = np.diag([tight, tight, sigma_yaw, sigma_xy, sigma_xy, tight]) ** 2
    Ad = _centre_pose(centre).AdjointMap()
    C = Ad @ S @ Ad.T
    return 0.5 * (C + C.T)


def offset_about_centre(M: gtsam.Pose3, centre: np.ndarray, cov: Optional[np.ndarray] = None):
    """The published map's offset D (Pose2: published minus true about ``centre``) and its 3x3 covariance."""
    C = _centre_pose(centre)
    D3 = C.inverse().compose(M.inverse()).compose(C)
    t = D3.translation()
    D = gtsam.Pose2(float(t[0]), float(t[1]), float(D3.rotation().yaw()))
    if cov is None:
        return D, None
    # xi_D = -Ad_{C^-1} xi_M (to first order); keep yaw, x, y
    A = -C.inverse().AdjointMap()
    Cd = A @ cov @ A.T
    idx = [3, 4, 2]
    return D, Cd[np.ix_(idx, idx)]


def _building_information_loss(m: LineMeasurements, pose_pub: gtsam.Pose3, x: np.ndarray, Ainv: np.ndarray,
                               building: np.ndarray, building_sigma: float) -> np.ndarray:
    """Covariance the map's per-building error adds to the correction (3x3, [dx, dy, dyaw]).

    A building's outline shifted by delta moves every residual on its walls by n . delta, and the
    least-squares correction by A^-1 Jm^T W N_b delta: one shift for all of a building's walls, so
    many points on one building do not count as independent evidence about the map.
    """
    if building_sigma <= 0 or not len(m):
        return np.zeros((3, 3))
    T = pose_pub.matrix()
    c_, s_ = np.cos(x[2]), np.sin(x[2])
    q = (m.points @ T[:2, :3].T) @ np.array([[c_, -s_], [s_, c_]]).T
    n = m.normal
    Jm = np.column_stack([n, n[:, 0] * -q[:, 1] + n[:, 1] * q[:, 0]])  # d r / d [dx, dy, dyaw]
    W = 1.0 / m.sigma ** 2
    ub, inv = np.unique(building, return_inverse=True)
    # per building: sum_k W_k Jm_k^T n_k (3x2)
    G = np.zeros((len(ub), 3, 2))
    np.add.at(G, inv, (W[:, None, None] * Jm[:, :, None] * n[:, None, :]))
    S = np.einsum("bij,bkj->ik", G, G) * building_sigma ** 2
    return Ainv @ S @ Ainv


def aligned_pose(pose_pub: gtsam.Pose3, m: LineMeasurements, building: np.ndarray, building_sigma: float,
                 free_sigma: float, robust_k: Optional[float] = None) -> Optional[tuple[gtsam.Pose3, np.ndarray]]:
    """``Z`` = published_T_body from the keyframe's matched points and its 6x6 covariance (body tangent at Z).

    ``pose_pub`` is the current estimate in the published frame (where the alignment starts); ``m``
    holds the points with their published lines; ``building`` the building row of each point's edge.
    One wall fixes only the distance to it and the yaw: the alignment is regularised by a prior of
    ``free_sigma`` on [dx, dy, dyaw], so a direction the lines do not see keeps the estimate with a
    covariance of about ``free_sigma``, and the factor holds exactly the information the points give
    (the point-to-line cost's Gauss-Newton Hessian at the solution). None only without points.
    """
    if not len(m):
        return None
    out = planar_alignment(pose_pub, [], np.zeros((0, 2)), m, prior_cov=np.eye(3) * free_sigma ** 2,
                           robust_k=robust_k, min_eig=0.0)
    if out is None:
        return None
    x, A = out
    Ainv = np.linalg.inv(A)
    cov3 = Ainv + _building_information_loss(m, pose_pub, x, Ainv, building, building_sigma)
    Z = apply_correction(pose_pub, x)
    Rn = Z.rotation().matrix()
    # world-axes covariance over [wx, wy, wz, vx, vy, vz] from [dx, dy, dyaw]; free in roll, pitch, z
    Cw = np.diag([free_sigma ** 2, free_sigma ** 2, 0.0, 0.0, 0.0, free_sigma ** 2])
    idx, perm = [2, 3, 4], [2, 0, 1]
    Cw[np.ix_(idx, idx)] = cov3[np.ix_(perm, perm)]
    G = np.zeros((6, 6))
    G[:3, :3] = Rn.T
    G[3:, 3:] = Rn.T
    C = G @ Cw @ G.T
    return Z, 0.5 * (C + C.T)
