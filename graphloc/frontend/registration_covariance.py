"""How well a scan-to-map registration pins each direction: the point-to-plane information matrix.

KISS-ICP 1.3 exposes no covariance, so it is rebuilt from the geometry at the solution: each
keypoint gets the plane of its nearest map neighbours, and the Jacobian of its point-to-plane
residual with respect to the pose. In a corridor or tunnel every normal is perpendicular to the
axis, the information along the axis vanishes, and the covariance along it grows: exactly what
the graph needs to let GNSS or the building map take over there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["RegistrationGeometry", "point_to_plane_information", "smallest_eigenpairs"]


@dataclass
class RegistrationGeometry:
    information: np.ndarray  # 6x6 in the sensor's Pose3 tangent [rot, trans], already divided by sigma^2
    residual_rms: float
    n_used: int

    def covariance(self, eps: float = 1e-9) -> np.ndarray:
        """Inverse of the information with a tiny ridge so a fully degenerate axis stays finite."""
        info = 0.5 * (self.information + self.information.T)
        return np.linalg.inv(info + eps * np.eye(6))


def smallest_eigenpairs(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smallest and second-smallest eigenvalue of each symmetric 2x2 or 3x3 matrix, and the smallest's unit eigenvector.

    Closed form (Smith 1961 for 3x3: eigenvalues from the trace, the deviatoric part and its
    determinant; the eigenvector as the largest cross product of two rows of A - w0 I): LAPACK's
    batched ``eigh`` costs ~1 us a matrix, 0.5 ms a keyframe here, ten times this. Where the two
    smallest eigenvalues coincide the eigenvector is arbitrary, as it is for ``eigh``; such
    neighbourhoods are not flat and the caller drops them.
    """
    A = np.asarray(cov, dtype=np.float64)
    if A.shape[1:] == (2, 2):
        a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
        m, r = 0.5 * (a + c), np.hypot(0.5 * (a - c), b)
        w0, w1 = m - r, m + r
        v1 = np.stack([b, w0 - a], axis=1)
        v2 = np.stack([w0 - c, b], axis=1)
        v = np.where((np.einsum("ni,ni->n", v1, v1) >= np.einsum("ni,ni->n", v2, v2))[:, None], v1, v2)
        n = np.linalg.norm(v, axis=1)
        v = np.where(n[:, None] > 0, v / np.where(n > 0, n, 1.0)[:, None], np.array([1.0, 0.0]))
        return w0, w1, v
    a00, a11, a22 = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    a01, a02, a12 = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 ** 2 + a02 ** 2 + a12 ** 2
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1) / 6.0)
    safe = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / safe, (a11 - q) / safe, (a22 - q) / safe
    b01, b02, b12 = a01 / safe, a02 / safe, a12 / safe
    det = b00 * (b11 * b22 - b12 ** 2) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    phi = np.arccos(np.clip(0.5 * det, -1.0, 1.0)) / 3.0
    w_max = q + 2.0 * p * np.cos(phi)
    w0 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    w1 = 3.0 * q - w_max - w0
    M = A - w0[:, None, None] * np.eye(3)
    c = np.stack([np.cross(M[:, 0], M[:, 1]), np.cross(M[:, 0], M[:, 2]), np.cross(M[:, 1], M[:, 2])], axis=1)
    n2 = np.einsum("nki,nki->nk", c, c)
    best = np.argmax(n2, axis=1)
    v = c[np.arange(len(c)), best]
    nv = np.sqrt(n2[np.arange(len(c)), best])
    v = np.where(nv[:, None] > 0, v / np.where(nv > 0, nv, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
    return w0, w1, v


def point_to_plane_information(source: np.ndarray, world_T_sensor: np.ndarray, map_points: np.ndarray,
                               k: int = 8, max_points: int = 1500, max_distance: float = 1.0,
                               sigma_floor: float = 0.02, planar: bool = False,
                               rng_seed: int = 0, map_tree: Optional[cKDTree] = None) -> RegistrationGeometry:
    """Information of the pose of ``source`` (sensor frame) registered at ``world_T_sensor`` against ``map_points``.

    Residual per point: r = n . (R p + t - q), with n, q the normal and centroid of its k nearest
    map neighbours. Perturbing the pose on the right, T Exp([w, v]), gives the Jacobian row
    [p x m, m] with m = R^T n (the normal in the sensor frame). ``planar`` estimates normals in
    the xy plane (2D scans, where a 3D fit of collinear points has no defined normal).
    ``map_tree``: a KD-tree already built over ``map_points`` (xy only when ``planar``): the local
    map changes slowly, and building the tree is most of this function's cost on a 3D scan.
    """
    src = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    mp = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    if len(src) < 6 or len(mp) < k:
        return RegistrationGeometry(np.zeros((6, 6)), float("nan"), 0)
    if len(src) > max_points:
        idx = np.random.default_rng(rng_seed).choice(len(src), max_points, replace=False)
        src = src[idx]
    R, t = world_T_sensor[:3, :3], world_T_sensor[:3, 3]
    pw = src @ R.T + t
    dims = 2 if planar else 3
    tree = map_tree if map_tree is not None else cKDTree(mp[:, :dims])
    dist, nn = tree.query(pw[:, :dims], k=k)
    # a close first neighbour (a correspondence), and a neighbourhood still local enough to be one surface
    ok = (dist[:, 0] <= 0.4 * max_distance) & (dist[:, -1] <= max_distance)
    pw, src, nn = pw[ok], src[ok], nn[ok]
    if len(pw) < 6:
        return RegistrationGeometry(np.zeros((6, 6)), float("nan"), int(len(pw)))
    nb = mp[nn][:, :, :dims]  # (n, k, dims)
    centroid = nb.mean(axis=1)
    d = nb - centroid[:, None]
    cov = np.matmul(d.transpose(0, 2, 1), d) / k
    w0, w1, normal = smallest_eigenpairs(cov)  # smallest eigenvalue: the plane (or line, in 2D) normal
    # keep only neighbourhoods that are actually planar (or straight, in 2D)
    flat = w0 < 0.1 * np.maximum(w1, 1e-12)
    if planar:
        normal = np.column_stack([normal, np.zeros(len(normal))])
        centroid = np.column_stack([centroid, pw[:, 2]])  # in-plane residual only
    pw, src, normal, centroid = pw[flat], src[flat], normal[flat], centroid[flat]
    if len(pw) < 6:
        return RegistrationGeometry(np.zeros((6, 6)), float("nan"), int(len(pw)))
    r = np.einsum("ni,ni->n", normal, pw - centroid)
    m = normal @ R  # R^T n, row-wise
    J = np.column_stack([np.cross(src, m), m])
    sigma = max(sigma_floor, float(np.sqrt(np.mean(r**2))))
    info = J.T @ J / sigma**2
    return RegistrationGeometry(info, float(np.sqrt(np.mean(r**2))), int(len(pw)))
