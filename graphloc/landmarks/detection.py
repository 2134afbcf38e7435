"""Cone detections from one LiDAR sweep: ground removal (3D), Euclidean clusters, size gates, centroids.

Why the centroid is not the mean of the returns: a beam hits the cone's surface, which lies a radius
in front of the axis. Returns spread evenly across the visible half (the lateral offset of a hit is
uniform in [-r, r]), so their mean depth lies r*pi/4 in front of the axis; the centre is that far
behind along the line of sight, with r the body radius at the height the beam hit
(:meth:`ConeGeometry.radius_at`). Without it every cone sits 4-7 cm short, more than the error budget.

That pi/4 is the average over *returns*; a detection is one *cluster*, and which returns make a cluster
depends on where the beams fall. A 2D scanner's beams are ``r * dtheta`` apart at the cone (RPLidar A2:
533 columns, 5.9 cm at 5 m against a 11 cm wide cone): at 5-9 m a cone gives one or two returns, and a
lone return is one that fell near the middle (its surface point far in front of the axis), a pair
two that fell near the edges (close to it). Averaged per cluster the fixed pi/4 put cones 2.7-3.2 mm
short at 6-9 m, a fit of -1.8e-4 x range on the FSDS track's small cones (noise-free re-cast of its
sweeps): the map-wide scale error SLAM showed (0.99968). The planar detector therefore takes
the depth expected *given its returns*: the axis lies anywhere (uniformly: the beam phase is uniform)
where every return is within r of it and the beams one step beyond the outermost ones miss it, and
the mean depth of the returns is integrated in closed form over that interval
(:func:`expected_depth`). Far away (one return, step >= 2r) it is pi/4 r again; the error it leaves is
zero on average over the phase, for every number of returns. The 3D detector does the same ring by ring
(each ring is a planar scan at its own height and radius) and averages the rings' centres by their
returns: a VLP-16's columns are 3.5 mm/m apart, 3-5 returns a ring at 7 m, where the per-return pi/4
is off by up to 5 mm with the beam phase, an error that persists over consecutive sweeps as the phase
drifts slowly, so the map does not average it away (scans without ring numbers keep the per-return pi/4).

The range gate here is ``max_range`` widened by the range noise (``DetectionConfig.range_gate_m``):
a hard gate on the measured range near the limit keeps exactly the returns that came back short,
which biased cones at 8-10 m by -16 mm and beyond by -79 mm (RPLidar 2 % noise). The landmark
frontend gates on the range its landmark estimate predicts instead.

Big cones: a big orange cone's body is 60 % wider than a small cone's at the RPLidar's height (88 against
55 mm), so placed as a small one its centre came out 25 mm short (noise-free re-cast of small_track, where
its four start cones make 11 % of the detections: the SLAM map shrank by 6.8e-4). Each detection is
therefore placed under both hypotheses (``position_big``) with a verdict from its own returns where they
decide it (``size``): a planar cluster's lateral extent must lie within [2r - 2 step, 2r] for a circle of
radius r (the beams one step beyond it missed), which at 2 m admits 63-110 mm for a small cone and
129-176 mm for a big one; a 3D cluster with returns above a small cone's top is big. The landmark
frontend picks the placement per landmark from the verdicts of all its sightings.

Each detection keeps the mean time of its returns: at 15 m/s a sweep spans a metre of travel, so
the frontend places each detection at its own time between keyframes, not at the sweep stamp.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..frontend.landmarks_config import ConeGeometry, DetectionConfig
from ..io.errors import Rejections
from ..types import LidarScan

__all__ = ["Detection", "expected_depth", "centroid_covariance", "euclidean_clusters", "remove_ground", "detect_planar", "detect_3d", "detect", "is_planar",
           "fits_circle", "planar_size"]

_DEPTH_FACTOR = np.pi / 4  # mean depth of returns spread evenly across the visible half of a circle


def _half_circle_area(u: np.ndarray) -> np.ndarray:
    """Antiderivative of sqrt(1 - u^2): the area under the unit half circle from 0 to u."""
    u = np.clip(u, -1.0, 1.0)
    return 0.5 * (u * np.sqrt(1.0 - u * u) + np.arcsin(u))


def expected_depth(lateral: np.ndarray, step: Optional[float], radius: float) -> float:
    """Mean depth in front of a circle's axis of returns at ``lateral`` offsets (m, across the line of
    sight), averaged over every axis position those returns allow.

    The axis is within ``radius`` of every return, and the beams one ``step`` beyond the outermost
    returns missed it: it lies uniformly in [max(y_max - r, y_min + r - step), min(y_min + r,
    y_max - r + step)] (the beam phase is uniform), over which the depth sqrt(r^2 - (y - c)^2) of each
    return integrates in closed form. ``step`` None (unknown beam spacing) or an empty interval (returns
    wider than the circle: a bearing error) gives the per-return average pi/4 r.
    """
    r = float(radius)
    y = np.asarray(lateral, dtype=np.float64)
    if step is None or len(y) == 0:
        return _DEPTH_FACTOR * r
    lo = max(float(y.max()) - r, float(y.min()) + r - step)
    hi = min(float(y.min()) + r, float(y.max()) - r + step)
    if hi - lo > 1e-9 * r:
        area = _half_circle_area((hi - y) / r) - _half_circle_area((lo - y) / r)
        return float(r * r * area.mean() / (hi - lo))
    if hi - lo > -1e-9 * r:  # one axis position only
        c = 0.5 * (lo + hi)
        return float(np.mean(np.sqrt(np.clip(r * r - (y - c) ** 2, 0.0, None))))
    return _DEPTH_FACTOR * r


def _angle_step(scan: LidarScan) -> Optional[float]:
    """Angle between neighbouring beams of a planar scan (from its beam angles, or the points'
    bearings): the smallest gap between kept beams. A scan in which no two kept beams are neighbours
    gives a multiple of it (then every cluster is one return, mostly far away, where a larger step
    changes little); one with a single return gives None."""
    ang = scan.angles if scan.angles is not None else np.arctan2(scan.points[:, 1], scan.points[:, 0])
    if len(ang) < 2:
        return None
    a = np.sort(np.mod(np.asarray(ang, dtype=np.float64), 2 * np.pi))
    d = np.diff(np.append(a, a[0] + 2 * np.pi))  # the gap across +-pi too
    d = d[d > 1e-6]
    if not len(d):
        return None
    d0 = float(d.min())
    return float(np.median(d[d < 1.5 * d0]))  # jittered angles: the typical gap near the smallest


def _lateral(p: np.ndarray, m: np.ndarray, rm: float) -> np.ndarray:
    """Lateral offsets of a planar cluster's returns about its mean direction, from their bearings
    (bearings carry no range noise)."""
    u = m / rm
    return rm * np.arctan2(u[0] * p[:, 1] - u[1] * p[:, 0], p @ u)


def _planar_depth(p: np.ndarray, m: np.ndarray, rm: float, step: Optional[float], radius: float) -> float:
    """:func:`expected_depth` of one planar cluster, beam spacing ``rm * step``."""
    return expected_depth(_lateral(p, m, rm), None if step is None else rm * step, radius)


def fits_circle(extent: float, spacing: Optional[float], radius: float, tol: float) -> Optional[bool]:
    """Whether returns ``extent`` wide (outermost lateral offsets), ``spacing`` apart, can come from a
    circle of ``radius``: no wider than it, and not so narrow that the beams one spacing beyond the
    outermost returns would have hit it too. ``tol`` widens both ends (bearing jitter). None: spacing unknown."""
    if spacing is None:
        return None
    return 2.0 * radius - 2.0 * spacing - tol <= extent <= 2.0 * radius + tol


def planar_size(lateral: np.ndarray, spacing: Optional[float], small: float, big: float, tol: float) -> Optional[str]:
    """"small" or "big" where exactly one of the two circles fits the returns' extent, else None."""
    extent = float(np.ptp(lateral)) if len(lateral) else 0.0
    fs, fb = fits_circle(extent, spacing, small, tol), fits_circle(extent, spacing, big, tol)
    if fs is None or fs == fb:
        return None
    return "small" if fs else "big"


@dataclass
class Detection:
    """A cone candidate in the sensor frame at time ``t``: reference point, its 3x3 covariance."""

    t: float
    position: np.ndarray
    covariance: np.ndarray
    n_points: int
    width: float
    intensity: Optional[np.ndarray] = None  # intensities of its returns
    heights: Optional[np.ndarray] = None  # their heights above the ground (3D) or the scan height (2D)
    probs: Optional[np.ndarray] = None  # class probabilities over graphloc.landmarks.CLASSES, None: unknown
    origin: str = ""
    extra: dict = field(default_factory=dict)
    position_big: Optional[np.ndarray] = None  # the centre if this is the big cone (None: no big-cone geometry)
    size: Optional[str] = None  # "small" / "big" where the returns decide it, None where both fit


def euclidean_clusters(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Cluster label per point: points joined by any chain of neighbours closer than ``tolerance``.

    A radius graph from scipy's KD-tree and its connected components (PCL's EuclideanClusterExtraction,
    without PCL).
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(tolerance, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    return labels


def remove_ground(points: np.ndarray, cfg: DetectionConfig, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Ground plane by RANSAC (open3d's ``segment_plane``) -> (height above it per point, plane abcd).

    The plane is fitted to the points below the sensor within the detection range only: tarmac
    relief over 10 m is a few centimetres, over 50 m it is not a plane.
    """
    import open3d as o3d

    r = np.hypot(points[:, 0], points[:, 1])
    cand = (r < cfg.range_gate_m() + 2.0) & (points[:, 2] < 0.0)
    if cand.sum() < 3:
        raise ValueError("fewer than 3 points below the sensor: no ground to fit")
    pts = points[cand]
    if len(pts) > cfg.ground_max_points:  # RANSAC's cost is points x iterations; a plane needs far fewer
        pts = pts[np.random.default_rng(seed).choice(len(pts), cfg.ground_max_points, replace=False)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(seed)
    plane, _ = pcd.segment_plane(cfg.ground_distance_m, 3, cfg.ground_iterations)
    a, b, c, d = plane
    if c < 0:
        a, b, c, d = -a, -b, -c, -d
    n = np.linalg.norm([a, b, c])
    h = (points @ np.array([a, b, c]) + d) / n
    return h, np.array([a, b, c, d]) / n


def _gates(xy: np.ndarray, labels: np.ndarray, cfg: DetectionConfig, rej: Rejections, origin: str):
    """Yield index arrays of the clusters that pass the count, width and isolation gates."""
    tree = cKDTree(xy) if cfg.isolation_m > 0 else None
    for lab in np.unique(labels):
        idx = np.flatnonzero(labels == lab)
        if len(idx) < cfg.min_points:
            rej.add("too_few_points", origin)
            continue
        if len(idx) > cfg.max_points:
            rej.add("too_many_points", origin)
            continue
        p = xy[idx]
        width = float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1))) if len(idx) > 1 else 0.0
        if width > cfg.max_width_m:
            rej.add("too_wide", origin)
            continue
        if tree is not None:
            near = tree.query_ball_point(p.mean(axis=0), r=width / 2 + cfg.isolation_m)
            if len(near) > len(idx):
                rej.add("not_isolated", origin)
                continue
        yield idx, width


def centroid_covariance(centre_xy: np.ndarray, n: int, cfg: DetectionConfig) -> np.ndarray:
    """Centroid covariance: radial (range noise) and tangential (bearing noise) per point over n, plus a floor.

    The sigmas grow with range, so the range they are evaluated at must not carry the measurement's
    own noise once a better one is known: weights of 1/r_measured^2 favour the returns that came back
    short, and with the RPLidar's 2 % noise that shrinks the whole map by 2 sigma^2 = 0.08 % (which a
    calibrated wheel scale then follows). The landmark frontend re-evaluates this at the predicted
    range when it makes the factor.
    """
    x, y = float(centre_xy[0]), float(centre_xy[1])
    rng = float(np.hypot(x, y))
    ux, uy = (x / rng, y / rng) if rng > 1e-9 else (1.0, 0.0)
    s_r = max(cfg.range_sigma_min, cfg.range_sigma_rel * rng)
    s_t = rng * cfg.bearing_sigma_rad
    fl = cfg.centroid_sigma_floor_m ** 2
    vr, vt = s_r ** 2 / n + fl, s_t ** 2 / n + fl  # radial, tangential: R diag(vr, vt) R^T in closed form
    cxy = (vr - vt) * ux * uy
    return np.array([[vr * ux * ux + vt * uy * uy, cxy, 0.0], [cxy, vr * uy * uy + vt * ux * ux, 0.0],
                     [0.0, 0.0, cfg.z_sigma_m ** 2]])


def is_planar(scan: LidarScan) -> bool:
    return scan.ranges is not None or (scan.n_points > 0 and float(np.ptp(scan.points[:, 2])) < 1e-6)


def _times(scan: LidarScan) -> np.ndarray:
    if scan.point_times is not None and len(scan.point_times) == scan.n_points:
        return np.asarray(scan.point_times, dtype=np.float64)
    return np.full(scan.n_points, scan.t)


def detect_planar(scan: LidarScan, cfg: DetectionConfig, cone: ConeGeometry, scan_height: float,
                  rej: Rejections, big: Optional[ConeGeometry] = None) -> list[Detection]:
    """Cones in a 2D scan (z = 0 plane of the sensor, ``scan_height`` above the ground); with ``big``,
    each also placed as the big cone, and its size told where its width decides it."""
    xy = scan.points[:, :2]
    r = np.hypot(xy[:, 0], xy[:, 1])
    gate = cfg.range_gate_m()
    ok = np.isfinite(r) & (r <= gate + cfg.isolation_m + cfg.max_width_m) & (r >= cfg.min_range)
    xy, r = xy[ok], r[ok]
    times = _times(scan)[ok]
    inten = None if scan.intensity is None else np.asarray(scan.intensity, dtype=np.float64)[ok]
    labels = euclidean_clusters(xy, cfg.cluster_tolerance_m)
    out = []
    radius = float(cone.radius_at(scan_height))
    r_big = None if big is None else float(big.radius_at(scan_height))
    step = _angle_step(scan) if len(xy) > 1 else None
    for idx, width in _gates(xy, labels, cfg, rej, scan.origin):
        m = xy[idx].mean(axis=0)
        rm = float(np.hypot(*m))
        if rm > gate:
            rej.add("beyond_max_range", scan.origin)
            continue
        lat = _lateral(xy[idx], m, rm)
        spacing = None if step is None else rm * step
        c = m + expected_depth(lat, spacing, radius) * m / rm
        d = Detection(float(times[idx].mean()), np.array([c[0], c[1], 0.0]), centroid_covariance(c, len(idx), cfg),
                      len(idx), width, None if inten is None else inten[idx],
                      np.full(len(idx), scan_height), origin=scan.origin)
        if r_big is not None:
            d.size = planar_size(lat, spacing, radius, r_big, rm * cfg.bearing_sigma_rad)
            if d.size != "small":  # a detection told small is never placed as a big cone
                cb = m + expected_depth(lat, spacing, r_big) * m / rm
                d.position_big = np.array([cb[0], cb[1], 0.0])
        out.append(d)
    return out


def _ring_step(points: np.ndarray, ring: np.ndarray, near: np.ndarray) -> Optional[float]:
    """Azimuth step between neighbouring columns of a multi-beam sweep, from the ring with the most
    returns within the detection range (``near``): within one ring, neighbouring returns are one
    column apart (rings fire at slightly different azimuths, so all rings together are not)."""
    rk = ring[near]
    if len(rk) < 2:
        return None
    r0 = np.bincount(rk.astype(np.int64) - int(rk.min())).argmax() + int(rk.min())
    sel = points[near][rk == r0]
    if len(sel) < 2:
        return None
    return _angle_step(LidarScan(t=0.0, points=sel))


def _ring_centre(q: np.ndarray, heights: np.ndarray, ring: np.ndarray, step: float, cone: ConeGeometry) -> np.ndarray:
    """A 3D cluster's centre: each ring's returns placed as a planar cluster at the body radius of
    their height (:func:`expected_depth`), the rings' centres averaged by their returns."""
    total = np.zeros(2)
    for rg in np.unique(ring):
        sel = ring == rg
        qr = q[sel]
        m = qr.mean(axis=0)
        rm = float(np.hypot(*m))
        depth = expected_depth(_lateral(qr, m, rm), rm * step, float(cone.radius_at(float(heights[sel].mean()))))
        total += sel.sum() * (m + depth * m / rm)
    return total / len(q)


def detect_3d(scan: LidarScan, cfg: DetectionConfig, cone: ConeGeometry, rej: Rejections,
              big: Optional[ConeGeometry] = None) -> list[Detection]:
    """Cones in a 3D sweep: RANSAC ground, points between min and max height, clusters, gates; with
    ``big``, each also placed as the big cone, and told big when it has returns above ``cone``'s top."""
    pts = scan.points
    r = np.hypot(pts[:, 0], pts[:, 1])
    try:
        h, plane = remove_ground(pts, cfg)
    except ValueError:
        rej.add("no_ground", scan.origin)
        return []
    gate = cfg.range_gate_m()
    keep = (h > cfg.min_height_m) & (h < cfg.max_height_m + 0.3) & (r >= cfg.min_range) & (
        r <= gate + cfg.isolation_m + cfg.max_width_m)
    idx_keep = np.flatnonzero(keep)
    p, hk = pts[idx_keep], h[idx_keep]
    times = _times(scan)[idx_keep]
    inten = None if scan.intensity is None else np.asarray(scan.intensity, dtype=np.float64)[idx_keep]
    labels = euclidean_clusters(p, cfg.cluster_tolerance_m)
    ring = None if scan.ring is None or len(scan.ring) != scan.n_points else np.asarray(scan.ring)
    ring_k = None if ring is None else ring[idx_keep]
    step = None if ring is None else _ring_step(pts, ring, r <= gate)
    out = []
    for idx, width in _gates(p[:, :2], labels, cfg, rej, scan.origin):
        if hk[idx].max() > cfg.max_height_m:
            rej.add("too_tall", scan.origin)
            continue
        q = p[idx, :2]
        u = q / np.linalg.norm(q, axis=1, keepdims=True)
        if step is not None:
            c = _ring_centre(q, hk[idx], ring_k[idx], step, cone)
        else:
            c = (q + _DEPTH_FACTOR * cone.radius_at(hk[idx])[:, None] * u).mean(axis=0)
        rc = float(np.hypot(*c))
        if rc > gate:
            rej.add("beyond_max_range", scan.origin)
            continue
        a, b, cc, d = plane
        z0 = -(a * c[0] + b * c[1] + d) / cc  # ground under the cone: its reference point is the base
        det = Detection(float(times[idx].mean()), np.array([c[0], c[1], z0]), centroid_covariance(c, len(idx), cfg),
                        len(idx), width, None if inten is None else inten[idx], hk[idx], origin=scan.origin)
        if big is not None:  # per return: few cones are big, and this is half the cost of ring by ring
            cb = (q + _DEPTH_FACTOR * big.radius_at(hk[idx])[:, None] * u).mean(axis=0)
            det.position_big = np.array([cb[0], cb[1], -(a * cb[0] + b * cb[1] + d) / cc])
            # returns above the small cone's top (plus the ground fit's inlier band) are a big cone's; none
            # there decides nothing (the rings may pass above or below it)
            det.size = "big" if float(hk[idx].max()) > cone.height + cfg.ground_distance_m else None
        out.append(det)
    return out


def detect(scan: LidarScan, cfg: DetectionConfig, cone: ConeGeometry, scan_height: float,
           rej: Rejections, big: Optional[ConeGeometry] = None) -> list[Detection]:
    """Planar or 3D detection by ``cfg.mode`` (auto: planar when the scan is a 2D range scan)."""
    if scan.n_points == 0:
        rej.add("empty_scan", scan.origin)
        return []
    planar = cfg.mode == "planar" or (cfg.mode == "auto" and is_planar(scan))
    if planar:
        return detect_planar(scan, cfg, cone, scan_height, rej, big)
    return detect_3d(scan, cfg, cone, rej, big)
