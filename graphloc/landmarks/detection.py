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
from functools import lru_cache
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from ..config.landmarks import ConeGeometry, DetectionConfig
from ..core.rejections import Rejections
from ..types import LidarScan

__all__ = ["Detection", "expected_depth", "expected_depths", "centroid_covariance", "centroid_covariances",
           "euclidean_clusters", "remove_ground", "planar_range", "detect_planar", "detect_3d", "detect", "is_planar",
           "fits_circle", "planar_size", "planar_sizes"]

_DEPTH_FACTOR = np.pi / 4  # mean depth of returns spread evenly across the visible half of a circle


def _half_circle_area(u: np.ndarray) -> np.ndarray:
    """Antiderivative of sqrt(1 - u^2): the area under the unit half circle from 0 to u."""
    u = np.clip(u, -1.0, 1.0)
    return 0.5 * (u * np.sqrt(1.0 - u * u) + np.arcsin(u))


def expected_depths(lateral: np.ndarray, valid: np.ndarray, step: Optional[np.ndarray],
                    radius: np.ndarray | float) -> np.ndarray:
    """:func:`expected_depth` of many clusters at once: row i holds cluster i's lateral offsets where
    ``valid[i]`` (padded rows), with its beam spacing ``step[i]`` and circle ``radius[i]``.

    Why all at once: a 2D sweep holds ten or more cones and the closed form costs a few numpy calls
    either way; one Python pass per cluster was half the detector's time."""
    y = np.asarray(lateral, dtype=np.float64)
    valid = np.asarray(valid, bool)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(y),)).copy()
    out = _DEPTH_FACTOR * r
    if step is None or y.size == 0:
        return out
    step = np.broadcast_to(np.asarray(step, dtype=np.float64), (len(y),))
    cnt = valid.sum(axis=1)
    has = cnt > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        ymax = np.where(valid, y, -np.inf).max(axis=1)
        ymin = np.where(valid, y, np.inf).min(axis=1)
        lo = np.maximum(ymax - r, ymin + r - step)
        hi = np.minimum(ymin + r, ymax - r + step)
        span = hi - lo
        rr = r[:, None]
        area = _half_circle_area((hi[:, None] - y) / rr) - _half_circle_area((lo[:, None] - y) / rr)
        n = np.maximum(cnt, 1)
        interval = r * r * np.where(valid, area, 0.0).sum(axis=1) / n / np.where(span > 0, span, 1.0)
        c = 0.5 * (lo + hi)
        point = np.where(valid, np.sqrt(np.clip(rr * rr - (y - c[:, None]) ** 2, 0.0, None)), 0.0).sum(axis=1) / n
    tol = 1e-9 * r
    return np.where(has & (span > tol), interval, np.where(has & (span > -tol), point, out))


def expected_depth(lateral: np.ndarray, step: Optional[float], radius: float) -> float:
    """Mean depth in front of a circle's axis of returns at ``lateral`` offsets (m, across the line of
    sight), averaged over every axis position those returns allow.

    The axis is within ``radius`` of every return, and the beams one ``step`` beyond the outermost
    returns missed it: it lies uniformly in [max(y_max - r, y_min + r - step), min(y_min + r,
    y_max - r + step)] (the beam phase is uniform), over which the depth sqrt(r^2 - (y - c)^2) of each
    return integrates in closed form. ``step`` None (unknown beam spacing) or an empty interval (returns
    wider than the circle: a bearing error) gives the per-return average pi/4 r.
    """
    y = np.asarray(lateral, dtype=np.float64).reshape(1, -1)
    return float(expected_depths(y, np.ones(y.shape, bool), None if step is None else np.array([float(step)]),
                                 float(radius))[0])


def _angle_step(scan: LidarScan) -> Optional[float]:
    """Angle between neighbouring beams of a planar scan (from its beam angles, or the points'
    bearings): the smallest gap between kept beams. A scan in which no two kept beams are neighbours
    gives a multiple of it (then every cluster is one return, mostly far away, where a larger step
    changes little); one with a single return gives None."""
    ang = scan.angles if scan.angles is not None else np.arctan2(scan.points[:, 1], scan.points[:, 0])
    if len(ang) < 2:
        return None
    a = np.sort(np.mod(np.asarray(ang, dtype=np.float64), 2 * np.pi))
    return _step_of_gaps(np.diff(np.append(a, a[0] + 2 * np.pi)))  # the gap across +-pi too


def _step_of_gaps(d: np.ndarray) -> Optional[float]:
    """The beam step from gaps between neighbouring returns: the typical gap near the smallest (angles
    jitter; missed beams make multiples of it)."""
    d = d[d > 1e-6]
    if not len(d):
        return None
    d0 = float(d.min())
    return float(np.median(d[d < 1.5 * d0]))


def _laterals(P: np.ndarray, m: np.ndarray, rm: np.ndarray) -> np.ndarray:
    """Lateral offsets of padded clusters' returns about their mean directions, from their bearings
    (bearings carry no range noise): P (C, N, 2), their mean points m (C, 2) at ranges rm (C,)."""
    u = m / rm[:, None]
    return rm[:, None] * np.arctan2(u[:, None, 0] * P[..., 1] - u[:, None, 1] * P[..., 0],
                                    u[:, None, 0] * P[..., 0] + u[:, None, 1] * P[..., 1])


def _fits(extent: np.ndarray, spacing: np.ndarray, radius: float, tol: np.ndarray) -> np.ndarray:
    return (2.0 * radius - 2.0 * spacing - tol <= extent) & (extent <= 2.0 * radius + tol)


def fits_circle(extent: float, spacing: Optional[float], radius: float, tol: float) -> Optional[bool]:
    """Whether returns ``extent`` wide (outermost lateral offsets), ``spacing`` apart, can come from a
    circle of ``radius``: no wider than it, and not so narrow that the beams one spacing beyond the
    outermost returns would have hit it too. ``tol`` widens both ends (bearing jitter). None: spacing unknown."""
    if spacing is None:
        return None
    return bool(_fits(np.float64(extent), np.float64(spacing), radius, np.float64(tol)))


def planar_sizes(extent: np.ndarray, spacing: Optional[np.ndarray], small: float, big: float,
                 tol: np.ndarray) -> list[Optional[str]]:
    """:func:`planar_size` of many clusters from their lateral extents."""
    if spacing is None:
        return [None] * len(extent)
    fs, fb = _fits(extent, spacing, small, tol), _fits(extent, spacing, big, tol)
    return [None if a == b else ("small" if a else "big") for a, b in zip(fs.tolist(), fb.tolist())]


def planar_size(lateral: np.ndarray, spacing: Optional[float], small: float, big: float, tol: float) -> Optional[str]:
    """"small" or "big" where exactly one of the two circles fits the returns' extent, else None."""
    extent = float(np.ptp(lateral)) if len(lateral) else 0.0
    return planar_sizes(np.array([extent]), None if spacing is None else np.array([spacing]), small, big,
                        np.array([tol]))[0]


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
    """Cluster label per point: points joined by any chain of neighbours closer than ``tolerance``;
    labels in order of each cluster's first point.

    PCL's EuclideanClusterExtraction, without PCL: open3d's DBSCAN with one point per core is exactly
    that (every point is a core point, so clusters are the connected components of the radius graph).
    scipy's KD-tree pairs, CSR graph and connected components gave the same labels at 0.4-0.5 ms a
    sweep of a few dozen points, nearly all of it per-call checks; open3d takes 0.04-0.1 ms.
    """
    import open3d as o3d

    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    P = np.zeros((n, 3))
    P[:, :points.shape[1]] = points  # planar points (n, 2) in the z = 0 plane
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    return np.asarray(pcd.cluster_dbscan(tolerance, 1, False), dtype=np.int64)


def planar_range(points: np.ndarray) -> np.ndarray:
    """Range in the sensor's xy-plane per point (``np.hypot`` costs five times as much for no accuracy a
    LiDAR return needs)."""
    return np.sqrt(points[:, 0] ** 2 + points[:, 1] ** 2)


@lru_cache(maxsize=8)
def _jitter(m: int, seed: int) -> np.ndarray:
    """m fixed uniform draws in [0, 1) per (m, seed): where in its run each sampled index falls."""
    return np.random.default_rng(seed).random(m)


def _spread_sample(n: int, m: int, seed: int) -> np.ndarray:
    """m of n > m indices, one from each of m runs of consecutive indices of (near) equal length.

    Why not ``rng.choice(n, m, replace=False)``: that cost 0.13 ms a sweep here, a third of the RANSAC
    it feeds; runs of consecutive returns cover the sweep evenly, and the jitter keeps the sample off
    any period of the scan order (rings, columns)."""
    edges = (np.arange(m + 1) * n) // m  # run a is [edges[a], edges[a + 1]), at least one index long
    return edges[:-1] + (_jitter(m, seed) * np.diff(edges)).astype(np.intp)


def remove_ground(points: np.ndarray, cfg: DetectionConfig, seed: int = 0,
                  r: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
    """Ground plane by RANSAC (open3d's ``segment_plane``) -> (height above it per point, plane abcd).

    The plane is fitted to the points below the sensor within the detection range only: tarmac
    relief over 10 m is a few centimetres, over 50 m it is not a plane. ``r``: the points'
    :func:`planar_range`, where the caller has it.
    """
    import open3d as o3d

    if r is None:
        r = planar_range(points)
    # index arrays, not boolean masks: a masked copy of a 12 000-point sweep costs 0.4 ms here, a take 0.1 ms
    cand = np.flatnonzero((r < cfg.range_gate_m() + 2.0) & (points[:, 2] < 0.0))
    if len(cand) < 3:
        raise ValueError("fewer than 3 points below the sensor: no ground to fit")
    if len(cand) > cfg.ground_max_points:  # RANSAC's cost is points x iterations; a plane needs far fewer
        cand = cand[_spread_sample(len(cand), cfg.ground_max_points, seed)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.take(cand, axis=0)))
    o3d.utility.random.seed(seed)
    plane, _ = pcd.segment_plane(cfg.ground_distance_m, 3, cfg.ground_iterations)
    a, b, c, d = plane
    if c < 0:
        a, b, c, d = -a, -b, -c, -d
    n = np.linalg.norm([a, b, c])
    h = (points @ np.array([a, b, c]) + d) / n
    return h, np.array([a, b, c, d]) / n


_PAIRWISE_MAX = 32  # clusters up to this size get their widths from one padded array, larger ones one by one


def _rows(members: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Index lists (none empty) as rows of a padded matrix (C, N), padded with each row's first index,
    and the mask of real entries."""
    lens = np.array([len(m) for m in members])
    idx, valid = _rows_of_labels(np.repeat(np.arange(len(members)), lens))
    return np.concatenate(members)[idx], valid


def _rows_of_labels(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_rows` of the groups of a label array (labels 0..G-1, each present): row a holds the
    indices labelled a, ascending, without a Python pass over the groups (a sweep has ~100 of them)."""
    order = np.argsort(g, kind="stable")
    cnt = np.bincount(g)
    starts = np.cumsum(cnt) - cnt
    n = int(cnt.max())
    valid = np.arange(n)[None, :] < cnt[:, None]
    idx = np.repeat(order[starts], n).reshape(len(cnt), n)  # padded with each row's first index
    idx[np.repeat(np.arange(len(cnt)), cnt), np.arange(len(g)) - np.repeat(starts, cnt)] = order
    return idx, valid


def _masked_mean(X: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Row means of a padded (C, N, ...) array over its valid entries."""
    w = valid.reshape(valid.shape + (1,) * (X.ndim - 2))
    return (X * w).sum(axis=1) / valid.sum(axis=1).reshape((-1,) + (1,) * (X.ndim - 2))


def _gates(xy: np.ndarray, labels: np.ndarray, cfg: DetectionConfig, rej: Rejections,
           origin: str) -> list[tuple[np.ndarray, float]]:
    """Index arrays (ascending, in label order) and widths of the clusters that pass the count, width
    and isolation gates, in that order of precedence.

    All clusters are gated at once: a sweep holds dozens of clusters (cones, and one-return specks
    that the isolation gate drops), and a Python pass each cost a millisecond a sweep."""
    if not len(labels):
        return []
    counts = np.bincount(labels)
    order = np.argsort(labels, kind="stable")
    starts = np.cumsum(counts) - counts
    few = (counts > 0) & (counts < cfg.min_points)
    many = counts > cfg.max_points
    rej.add("too_few_points", origin, int(few.sum()))
    rej.add("too_many_points", origin, int(many.sum()))
    cand = np.flatnonzero((counts > 0) & ~few & ~many)
    if not len(cand):
        return []
    width = np.zeros(len(cand))
    small = counts[cand] <= _PAIRWISE_MAX
    if small.any():
        cs = cand[small]
        col = np.arange(int(counts[cs].max()))
        # padded with the first member: a point's distance to itself changes no maximum
        P = xy[order[starts[cs, None] + np.where(col[None] < counts[cs, None], col[None], 0)]]
        width[small] = np.sqrt(((P[:, :, None] - P[:, None]) ** 2).sum(axis=-1)).max(axis=(1, 2))
    for a in np.flatnonzero(~small):
        p = xy[order[starts[cand[a]]:starts[cand[a]] + counts[cand[a]]]]
        width[a] = float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))
    narrow = width <= cfg.max_width_m
    rej.add("too_wide", origin, int((~narrow).sum()))
    cand, width = cand[narrow], width[narrow]
    if cfg.isolation_m > 0 and len(cand):
        mean = np.stack([np.bincount(labels, weights=xy[:, 0]), np.bincount(labels, weights=xy[:, 1])], axis=1)
        mean = mean[cand] / counts[cand, None]
        n_near = cKDTree(xy).query_ball_point(mean, r=width / 2 + cfg.isolation_m, return_length=True)
        lone = np.asarray(n_near) <= counts[cand]
        rej.add("not_isolated", origin, int((~lone).sum()))
        cand, width = cand[lone], width[lone]
    return [(order[starts[c]:starts[c] + counts[c]], float(w)) for c, w in zip(cand, width)]


def centroid_covariance(centre_xy: np.ndarray, n: int, cfg: DetectionConfig) -> np.ndarray:
    """Centroid covariance: radial (range noise) and tangential (bearing noise) per point over n, plus a floor.

    The sigmas grow with range, so the range they are evaluated at must not carry the measurement's
    own noise once a better one is known: weights of 1/r_measured^2 favour the returns that came back
    short, and with the RPLidar's 2 % noise that shrinks the whole map by 2 sigma^2 = 0.08 % (which a
    calibrated wheel scale then follows). The landmark frontend re-evaluates this at the predicted
    range when it makes the factor.
    """
    return centroid_covariances(np.asarray(centre_xy, dtype=np.float64).reshape(1, -1)[:, :2], np.array([n]), cfg)[0]


def centroid_covariances(centre_xy: np.ndarray, n: np.ndarray, cfg: DetectionConfig) -> np.ndarray:
    """:func:`centroid_covariance` of many centres (m, 2) with their return counts (m,): (m, 3, 3),
    in one set of numpy calls (a sweep's detections, a keyframe's sightings)."""
    x, y = centre_xy[:, 0], centre_xy[:, 1]
    rng = np.sqrt(x * x + y * y)
    far = rng > 1e-9
    safe = np.where(far, rng, 1.0)
    ux, uy = np.where(far, x / safe, 1.0), np.where(far, y / safe, 0.0)
    s_r = np.maximum(cfg.range_sigma_min, cfg.range_sigma_rel * rng)
    s_t = rng * cfg.bearing_sigma_rad
    fl = cfg.centroid_sigma_floor_m ** 2
    n = np.asarray(n, dtype=np.float64)
    vr, vt = s_r ** 2 / n + fl, s_t ** 2 / n + fl  # radial, tangential: R diag(vr, vt) R^T in closed form
    out = np.zeros((len(x), 3, 3))
    out[:, 0, 0] = vr * ux * ux + vt * uy * uy
    out[:, 0, 1] = out[:, 1, 0] = (vr - vt) * ux * uy
    out[:, 1, 1] = vr * uy * uy + vt * ux * ux
    out[:, 2, 2] = cfg.z_sigma_m ** 2
    return out


def is_planar(scan: LidarScan) -> bool:
    return scan.ranges is not None or (scan.n_points > 0 and float(np.ptp(scan.points[:, 2])) < 1e-6)


def _times(scan: LidarScan, idx: Optional[np.ndarray] = None) -> np.ndarray:
    """Each return's time (the scan's where it has none), of the returns ``idx`` (None: all)."""
    n = scan.n_points if idx is None else len(idx)
    if scan.point_times is not None and len(scan.point_times) == scan.n_points:
        pt = np.asarray(scan.point_times)
        return (pt if idx is None else pt.take(idx)).astype(np.float64)
    return np.full(n, scan.t)


def detect_planar(scan: LidarScan, cfg: DetectionConfig, cone: ConeGeometry, scan_height: float,
                  rej: Rejections, big: Optional[ConeGeometry] = None) -> list[Detection]:
    """Cones in a 2D scan (z = 0 plane of the sensor, ``scan_height`` above the ground); with ``big``,
    each also placed as the big cone, and its size told where its width decides it. The clusters
    that pass the gates are placed together (padded arrays), one detection object each at the end."""
    xy = scan.points[:, :2]
    r = np.hypot(xy[:, 0], xy[:, 1])
    gate = cfg.range_gate_m()
    ok = np.isfinite(r) & (r <= gate + cfg.isolation_m + cfg.max_width_m) & (r >= cfg.min_range)
    xy, r = xy[ok], r[ok]
    times = _times(scan)[ok]
    inten = None if scan.intensity is None else np.asarray(scan.intensity, dtype=np.float64)[ok]
    labels = euclidean_clusters(xy, cfg.cluster_tolerance_m)
    kept = _gates(xy, labels, cfg, rej, scan.origin)
    if not kept:
        return []
    idx, valid = _rows([k for k, _ in kept])
    P = xy[idx]
    m = _masked_mean(P, valid)
    rm = np.hypot(m[:, 0], m[:, 1])
    near = rm <= gate
    rej.add("beyond_max_range", scan.origin, int((~near).sum()))
    if not near.any():
        return []
    sel = np.flatnonzero(near)
    idx, valid, P, m, rm = idx[sel], valid[sel], P[sel], m[sel], rm[sel]
    n = valid.sum(axis=1)
    radius = float(cone.radius_at(scan_height))
    step = _angle_step(scan) if len(xy) > 1 else None
    spacing = None if step is None else rm * step
    lat = _laterals(P, m, rm)
    u = m / rm[:, None]
    c = m + expected_depths(lat, valid, spacing, radius)[:, None] * u
    t = _masked_mean(times[idx], valid)
    sizes: list[Optional[str]] = [None] * len(sel)
    cb = None
    if big is not None:
        r_big = float(big.radius_at(scan_height))
        extent = np.where(valid, lat, -np.inf).max(axis=1) - np.where(valid, lat, np.inf).min(axis=1)
        sizes = planar_sizes(extent, spacing, radius, r_big, rm * cfg.bearing_sigma_rad)
        cb = m + expected_depths(lat, valid, spacing, r_big)[:, None] * u
    cov = centroid_covariances(c, n, cfg)
    out = []
    for a, g in enumerate(sel):
        members = kept[g][0]
        d = Detection(float(t[a]), np.array([c[a, 0], c[a, 1], 0.0]), cov[a],
                      int(n[a]), kept[g][1],
                      None if inten is None else inten[members], np.full(int(n[a]), scan_height), origin=scan.origin)
        if cb is not None:
            d.size = sizes[a]
            if d.size != "small":  # a detection told small is never placed as a big cone
                d.position_big = np.array([cb[a, 0], cb[a, 1], 0.0])
        out.append(d)
    return out


_MIN_CLUSTER_GAPS = 8  # fewer column gaps inside the gated clusters than this: the step from a whole ring


def _cluster_ring_step(Q: np.ndarray, ring: np.ndarray, valid: np.ndarray) -> Optional[float]:
    """Azimuth step between neighbouring columns of a multi-beam sweep, from the returns of its padded
    clusters (C, N): inside one ring of one cone, neighbouring returns are one column apart. None when
    they hold fewer than ``_MIN_CLUSTER_GAPS`` such gaps.

    Why not from a whole ring (:func:`_ring_step`): a sweep's densest ring is a thousand returns to
    select, take the bearings of and sort, 0.5 ms a sweep here; the clusters hold a tenth of that."""
    a, col = np.nonzero(valid)
    az = np.arctan2(Q[a, col, 1], Q[a, col, 0])
    rg = ring[a, col]
    o = np.lexsort((az, rg, a))  # by cluster, then ring, then bearing
    a, rg, az = a[o], rg[o], az[o]
    same = (a[1:] == a[:-1]) & (rg[1:] == rg[:-1])
    d = np.diff(az)[same]  # a cluster across +-pi gives one gap near 2 pi: never near the smallest
    if np.count_nonzero(d > 1e-6) < _MIN_CLUSTER_GAPS:
        return None
    return _step_of_gaps(d)


def _ring_step(points: np.ndarray, ring: np.ndarray, near: np.ndarray) -> Optional[float]:
    """Azimuth step between neighbouring columns of a multi-beam sweep, from the ring with the most
    returns within the detection range (``near``, indices): within one ring, neighbouring returns are
    one column apart (rings fire at slightly different azimuths, so all rings together are not)."""
    rk = ring.take(near)
    if len(rk) < 2:
        return None
    lo = int(rk.min())
    r0 = np.bincount(rk.astype(np.int64) - lo).argmax() + lo
    sel = points.take(near[rk == r0], axis=0)
    if len(sel) < 2:
        return None
    return _angle_step(LidarScan(t=0.0, points=sel))


def _ring_centres(Q: np.ndarray, H: np.ndarray, ring: np.ndarray, valid: np.ndarray, step: float,
                  cone: ConeGeometry) -> np.ndarray:
    """Centres of padded 3D clusters (C, N): each ring's returns placed as a planar cluster at the body
    radius of their height (:func:`expected_depths`), the rings' centres averaged by their returns.

    All (cluster, ring) groups at once: a VLP-16 sweep holds dozens of them, and one Python pass per
    group was most of the 3D detector's time."""
    C = len(Q)
    a, col = np.nonzero(valid)
    q, h, rg = Q[a, col], H[a, col], ring[a, col].astype(np.int64)
    rg = rg - int(rg.min())
    _, g = np.unique(a * (int(rg.max()) + 1) + rg, return_inverse=True)  # group per return, in (cluster, ring) order
    idx, V = _rows_of_labels(g.ravel())
    cnt = V.sum(axis=1)
    m = _masked_mean(q[idx], V)
    rm = np.hypot(m[:, 0], m[:, 1])
    radius = np.asarray(cone.radius_at(_masked_mean(h[idx], V)), dtype=np.float64)
    depth = expected_depths(_laterals(q[idx], m, rm), V, rm * step, radius)
    centre = m + (depth / rm)[:, None] * m
    owner = a[idx[:, 0]]
    tot = np.stack([np.bincount(owner, weights=cnt * centre[:, 0], minlength=C),
                    np.bincount(owner, weights=cnt * centre[:, 1], minlength=C)], axis=1)
    return tot / valid.sum(axis=1)[:, None]


def detect_3d(scan: LidarScan, cfg: DetectionConfig, cone: ConeGeometry, rej: Rejections,
              big: Optional[ConeGeometry] = None) -> list[Detection]:
    """Cones in a 3D sweep: RANSAC ground, points between min and max height, clusters, gates; with
    ``big``, each also placed as the big cone, and told big when it has returns above ``cone``'s top.
    The clusters that pass the gates are placed together (padded arrays), as in :func:`detect_planar`."""
    pts = scan.points
    r = planar_range(pts)
    try:
        h, plane = remove_ground(pts, cfg, r=r)
    except ValueError:
        rej.add("no_ground", scan.origin)
        return []
    gate = cfg.range_gate_m()
    keep = (h > cfg.min_height_m) & (h < cfg.max_height_m + 0.3) & (r >= cfg.min_range) & (
        r <= gate + cfg.isolation_m + cfg.max_width_m)
    idx_keep = np.flatnonzero(keep)
    p, hk = pts.take(idx_keep, axis=0), h.take(idx_keep)
    times = _times(scan, idx_keep)
    inten = None if scan.intensity is None else np.asarray(scan.intensity).take(idx_keep).astype(np.float64)
    labels = euclidean_clusters(p, cfg.cluster_tolerance_m)
    ring = None if scan.ring is None or len(scan.ring) != scan.n_points else np.asarray(scan.ring)
    kept = _gates(p[:, :2], labels, cfg, rej, scan.origin)
    if not kept:
        return []
    idx, valid = _rows([k for k, _ in kept])
    H = hk[idx]
    hmax = np.where(valid, H, -np.inf).max(axis=1)
    short = hmax <= cfg.max_height_m
    rej.add("too_tall", scan.origin, int((~short).sum()))
    sel = np.flatnonzero(short)
    if not len(sel):
        return []
    idx, valid, H, hmax = idx[sel], valid[sel], H[sel], hmax[sel]
    Q = p[idx, :2]
    U = Q / np.linalg.norm(Q, axis=-1, keepdims=True)
    Rg = None if ring is None else ring[idx_keep][idx]
    step = None if Rg is None else _cluster_ring_step(Q, Rg, valid)
    if step is None and Rg is not None:
        step = _ring_step(pts, ring, np.flatnonzero(r <= gate))
    if step is not None:
        c = _ring_centres(Q, H, Rg, valid, step, cone)
    else:
        c = _masked_mean(Q + _DEPTH_FACTOR * cone.radius_at(H)[..., None] * U, valid)
    near = np.hypot(c[:, 0], c[:, 1]) <= gate
    rej.add("beyond_max_range", scan.origin, int((~near).sum()))
    keep_c = np.flatnonzero(near)
    if not len(keep_c):
        return []
    sel, idx, valid, H, hmax, Q, U, c = sel[keep_c], idx[keep_c], valid[keep_c], H[keep_c], hmax[keep_c], Q[keep_c], U[keep_c], c[keep_c]
    a, b, cc, d = plane
    z0 = -(a * c[:, 0] + b * c[:, 1] + d) / cc  # ground under the cone: its reference point is the base
    t = _masked_mean(times[idx], valid)
    n = valid.sum(axis=1)
    cb = None
    if big is not None:  # per return: few cones are big, and ring by ring would double the cost
        cb = _masked_mean(Q + _DEPTH_FACTOR * big.radius_at(H)[..., None] * U, valid)
        zb = -(a * cb[:, 0] + b * cb[:, 1] + d) / cc
    cov = centroid_covariances(c, n, cfg)
    out = []
    for i, g in enumerate(sel):
        members, width = kept[g]
        det = Detection(float(t[i]), np.array([c[i, 0], c[i, 1], z0[i]]), cov[i],
                        int(n[i]), width, None if inten is None else inten[members], hk[members], origin=scan.origin)
        if cb is not None:
            det.position_big = np.array([cb[i, 0], cb[i, 1], zb[i]])
            # returns above the small cone's top (plus the ground fit's inlier band) are a big cone's; none
            # there decides nothing (the rings may pass above or below it)
            det.size = "big" if float(hmax[i]) > cone.height + cfg.ground_distance_m else None
        out.append(det)
    return out


def detect(scan: LidarScan, cfg: DetectionConfig, cone: ConeGeometry, scan_height: float,
           rej: Rejections, big: Optional[ConeGeometry] = None, planar_scan: Optional[bool] = None) -> list[Detection]:
    """Planar or 3D detection by ``cfg.mode`` (auto: planar when the scan is a 2D range scan;
    ``planar_scan``: :func:`is_planar` of it where the caller has it)."""
    if scan.n_points == 0:
        rej.add("empty_scan", scan.origin)
        return []
    planar = cfg.mode == "planar" or (cfg.mode == "auto" and (is_planar(scan) if planar_scan is None else planar_scan))
    if planar:
        return detect_planar(scan, cfg, cone, scan_height, rej, big)
    return detect_3d(scan, cfg, cone, rej, big)
