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

__all__ = ["RegistrationGeometry", "point_to_plane_information"]


@dataclass
class RegistrationGeometry:
    information: np.ndarray  # 6x6 in the sensor's Pose3 tangent [rot, trans], already divided by sigma^2
    residual_rms: float
    n_used: int

    def covariance(self, eps: float = 1e-9) -> np.ndarray:
        """Inverse of the information with a tiny ridge so a fully degenerate axis stays finite."""
        info = 0.5 * (self.information + self.information.T)
        return np.linalg.inv(info + eps * np.eye(6))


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
    cov = np.einsum("nki,nkj->nij", nb - centroid[:, None], nb - centroid[:, None]) / k
    w, v = np.linalg.eigh(cov)
    normal = v[:, :, 0]  # smallest eigenvalue: the plane (or line, in 2D) normal
    # keep only neighbourhoods that are actually planar (or straight, in 2D)
    flat = w[:, 0] < 0.1 * np.maximum(w[:, 1], 1e-12)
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
