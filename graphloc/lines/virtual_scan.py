"""3D sweep -> virtual 2D scan: per azimuth bin, the nearest return in a height band above the ground.

Why a band above a fitted ground and the *nearest* return: the band starts above car roofs and
heads, so parked cars and people fall below it, and a facade is the nearest thing that reaches
into it; a tree crown or a pole also does, but only over a few bins, which the segment thresholds
drop later. The ground is a plane fitted robustly to the lowest return of each polar cell near the
sensor (cells whose lowest return is a wall or a car sit above the plane and are voted out), so a
sloped street or a pitched vehicle does not tilt the band. Planar (2D) scans skip all of this.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config.buildings import VirtualScanConfig

__all__ = ["VirtualScan", "virtual_scan", "ground_plane", "is_planar", "deskew_points"]


@dataclass(frozen=True)
class VirtualScan:
    """Returns ordered by azimuth: sensor-frame points (K, 3), range (K,), azimuth bin (K,).

    ``ground`` is the plane (a, b, c) with z = a x + b y + c in the sensor frame (None for 2D scans).
    """

    points: np.ndarray
    range: np.ndarray
    bin: np.ndarray
    n_bins: int
    ground: Optional[np.ndarray]
    n_input: int

    def __len__(self) -> int:
        return int(len(self.points))


def is_planar(points: np.ndarray, tol: float) -> bool:
    """A 2D scan: every point has |z| <= tol (CARMEN, the simulator's LaserScan as points)."""
    return bool(len(points) and np.all(np.abs(points[:, 2]) <= tol))


def ground_plane(points: np.ndarray, cfg: VirtualScanConfig) -> Optional[np.ndarray]:
    """Plane (a, b, c), z = a x + b y + c, through the lowest return of each polar cell; None if too few cells."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = np.hypot(x, y)
    m = (r >= cfg.min_range) & (r <= cfg.ground_max_range)
    if m.sum() < 10:
        return None
    x, y, z, r = x[m], y[m], z[m], r[m]
    n_ring = int(np.ceil(cfg.ground_max_range / cfg.ground_cell_m))
    sector = ((np.arctan2(y, x) + np.pi) * (cfg.ground_cell_sectors / (2 * np.pi))).astype(np.int64)
    sector = np.minimum(sector, cfg.ground_cell_sectors - 1)
    cell = sector * n_ring + np.minimum((r / cfg.ground_cell_m).astype(np.int64), n_ring - 1)
    span = float(z.max() - z.min()) + 1.0
    order = np.argsort(cell * span + (z - z.min()))  # by cell, then by height
    cs = cell[order]
    low = order[np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])]  # the lowest return of every occupied cell
    if len(low) < 3:
        return None
    gx, gy, gz = x[low], y[low], z[low]
    A = np.column_stack([gx, gy, np.ones_like(gx)])
    plane = np.array([0.0, 0.0, float(np.percentile(gz, 20))])  # most cells are ground; walls sit above
    for tol in (1.0, 0.5, cfg.ground_inlier_m):
        inl = np.abs(gz - A @ plane) <= tol
        if inl.sum() < 3:
            break
        plane = np.linalg.lstsq(A[inl], gz[inl], rcond=None)[0]
    return plane


def virtual_scan(points: np.ndarray, cfg: VirtualScanConfig, point_times: Optional[np.ndarray] = None,
                 t_ref: float = 0.0, twist: Optional[np.ndarray] = None) -> VirtualScan:
    """The virtual 2D scan of an (N, 3) sensor-frame sweep (see the module docstring).

    With ``point_times`` and ``twist`` the returns that reach the band are deskewed to ``t_ref``
    (:func:`deskew_points`) before they are binned: only those, a fraction of the sweep, pay for the
    exact motion; the ground fit and the band test take the sweep as it is (the motion moves a return
    a few centimetres, the band is metres tall)."""
    pts = np.asarray(points, dtype=np.float64)
    n_in = len(pts)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be Nx3, got shape {pts.shape}")
    times = np.asarray(point_times, dtype=np.float64) if (point_times is not None and twist is not None
                                                          and len(point_times) == n_in) else None
    if not np.isfinite(pts).all():
        ok = np.isfinite(pts).all(axis=1)
        pts = pts[ok]
        times = times[ok] if times is not None else None
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = (r >= cfg.min_range) & (r <= cfg.max_range)
    B = cfg.azimuth_bins
    if is_planar(pts, cfg.planar_z_tol):
        p, rr = pts[keep], r[keep]
        if times is not None:
            p = deskew_points(p, times[keep], t_ref, twist)
            rr = np.hypot(p[:, 0], p[:, 1])
        az = np.arctan2(p[:, 1], p[:, 0])
        b = np.minimum(((az + np.pi) * (B / (2 * np.pi))).astype(np.int64), B - 1)
        o = np.argsort(az, kind="stable")
        return VirtualScan(p[o], rr[o], b[o], B, None, n_in)
    plane = ground_plane(pts[:: max(1, len(pts) // cfg.ground_sample)], cfg)
    if plane is None:
        return VirtualScan(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), B, None, n_in)
    p, rr = pts[keep], r[keep]
    h = p[:, 2] - (plane[0] * p[:, 0] + plane[1] * p[:, 1] + plane[2])
    band = (h >= cfg.band_min) & (h <= cfg.band_max)
    p, rr = p[band], rr[band]
    if times is not None:
        p = deskew_points(p, times[keep][band], t_ref, twist)
        rr = np.hypot(p[:, 0], p[:, 1])
    b = np.minimum(((np.arctan2(p[:, 1], p[:, 0]) + np.pi) * (B / (2 * np.pi))).astype(np.int64), B - 1)
    # nearest per bin: sort by (bin, range) in one float key, take the first of each bin
    o = np.argsort(b * (2.0 * cfg.max_range + 1.0) + rr)
    bs = b[o]
    sel = o[np.flatnonzero(np.r_[True, bs[1:] != bs[:-1]])]
    return VirtualScan(p[sel], rr[sel], b[sel], B, plane, n_in)


def deskew_points(points: np.ndarray, point_times: Optional[np.ndarray], t_ref: float,
                  twist: Optional[np.ndarray]) -> np.ndarray:
    """Sweep points moved into the sensor frame at ``t_ref`` under a constant sensor twist.

    A spinning sensor takes 0.1 s per sweep: at 10 m/s the last returns are a metre from where the
    first ones were taken, enough to bend a facade across the gate. ``twist`` is [omega, v] in the
    sensor frame (rad/s, m/s), the motion from earlier to later (GTSAM's ``Logmap(a.between(b)) / dt``,
    as ``graphloc.frontend.sweep.sensor_twist`` gives it); a point taken at time t in the sensor frame
    of that instant lies at ``Exp(twist (t - t_ref)) p`` in the frame at ``t_ref``: a return taken
    before ``t_ref`` by a sensor moving forward at v is pulled back by v (t_ref - t). This is the
    exact SE(3) exponential (the convention of KISS-ICP's deskew and of ouster-sdk's ``dewarp`` with
    poses interpolated on SE(3)), not its first order p + (omega x p + v)(t - t_ref): the keyframe
    time is often the sweep's end, and a full sweep at 10 m/s and 0.5 rad/s leaves the first order
    2-3 cm off at 20 m. No times or no twist: the points as they are.
    """
    if point_times is None or twist is None or len(point_times) != len(points):
        return points
    dt = (np.asarray(point_times, dtype=np.float64) - t_ref)[:, None]
    w, v = np.asarray(twist[:3], dtype=np.float64), np.asarray(twist[3:], dtype=np.float64)
    # Rodrigues with phi = omega dt; omega is constant over the sweep, so per point only scalars a, b, c:
    # Exp p = p + sin(th)/th phi x p + (1 - cos th)/th^2 phi x (phi x p)
    #         + v dt + (1 - cos th)/th^2 phi x v dt + (th - sin th)/th^3 phi x (phi x v dt),  th = |omega| |dt|
    th2 = float(w @ w) * dt * dt
    small = th2 < 1e-8
    ths = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths) * dt
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths)) * dt * dt
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / (ths * ths * ths)) * dt * dt * dt
    pts = np.asarray(points, dtype=np.float64)
    wp = np.cross(w[None], pts)
    wv = np.cross(w, v)
    return pts + a * wp + b * np.cross(w[None], wp) + dt * v[None] + b * wv[None] + c * np.cross(w, wv)[None]
