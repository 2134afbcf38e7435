"""Virtual scan -> facade segments: split at gaps, Douglas-Peucker, fit, threshold.

The azimuth-ordered scan is cut into polylines wherever two neighbours are far apart (an
occlusion edge, a side street), each polyline is reduced with shapely's plain Douglas-Peucker
(``simplify(..., preserve_topology=False)``; the tolerance is large because facades are flat),
and every pair of consecutive kept vertices bounds one candidate segment. The point index rides
through GEOS as the z coordinate, so the points between two kept vertices are known exactly.
A total-least-squares line is then fitted to each candidate's points (prefix sums: one pass for
all segments) and the segment is kept when its length, point count and fit RMS pass.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import shapely

from ..config.buildings import SegmentConfig
from .virtual_scan import VirtualScan

__all__ = ["Segments", "extract_segments", "fit_lines"]


@dataclass(frozen=True)
class Segments:
    """S fitted segments in the sensor frame (xy) with their points' index range in the virtual scan.

    ``p0``/``p1`` (S, 2) are the end points on the fitted line, ``direction`` (S, 2) unit p0 -> p1,
    ``first``/``last`` (S,) inclusive indices into ``scan.points``; ``z`` (S,) mean height.
    """

    p0: np.ndarray
    p1: np.ndarray
    direction: np.ndarray
    length: np.ndarray
    n_points: np.ndarray
    rms: np.ndarray
    first: np.ndarray
    last: np.ndarray
    z: np.ndarray
    scan: VirtualScan
    counts: Counter = field(default_factory=Counter)

    def __len__(self) -> int:
        return int(len(self.length))

    def points(self, s: int) -> np.ndarray:
        """Sensor-frame 3D points of segment ``s``."""
        return self.scan.points[self.first[s]: self.last[s] + 1]

    def endpoints3(self) -> tuple[np.ndarray, np.ndarray]:
        """End points as (S, 3) with each segment's mean height (for a full 3D transform)."""
        return np.column_stack([self.p0, self.z]), np.column_stack([self.p1, self.z])


def fit_lines(xy: np.ndarray, first: np.ndarray, last: np.ndarray) -> dict[str, np.ndarray]:
    """Total-least-squares lines through xy[first[s]:last[s]+1] for every s, vectorised with prefix sums."""
    x, y = xy[:, 0], xy[:, 1]
    x0, y0 = x.mean() if len(x) else 0.0, y.mean() if len(y) else 0.0  # centred sums keep precision
    xc, yc = x - x0, y - y0
    cs = [np.concatenate([[0.0], np.cumsum(v)]) for v in (xc, yc, xc * xc, xc * yc, yc * yc)]
    lo, hi = first, last + 1
    n = (hi - lo).astype(np.float64)
    sx, sy, sxx, sxy, syy = (c[hi] - c[lo] for c in cs)
    mx, my = sx / n, sy / n
    cxx, cxy, cyy = sxx / n - mx * mx, sxy / n - mx * my, syy / n - my * my
    # eigen of [[cxx, cxy], [cxy, cyy]]: major axis angle and the minor eigenvalue
    theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    d = np.column_stack([np.cos(theta), np.sin(theta)])
    tr, det = cxx + cyy, cxx * cyy - cxy * cxy
    lam_min = np.maximum(0.5 * tr - np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0)), 0.0)
    c = np.column_stack([mx + x0, my + y0])
    # orient p0 -> p1 along the scan order, ends = projections of the first and last point
    ta = np.einsum("ij,ij->i", xy[first] - c, d)
    tb = np.einsum("ij,ij->i", xy[last] - c, d)
    flip = tb < ta
    d[flip] *= -1
    ta[flip], tb[flip] = -ta[flip], -tb[flip]
    return {"centre": c, "direction": d, "p0": c + ta[:, None] * d, "p1": c + tb[:, None] * d,
            "length": tb - ta, "n": (hi - lo), "rms": np.sqrt(lam_min)}


def _runs(scan: VirtualScan, cfg: SegmentConfig) -> np.ndarray:
    """Run id per scan point (azimuth order, cut at gaps); the wrap at +-180 deg is joined when closed."""
    p = scan.points[:, :2]
    gap = np.hypot(*(np.diff(p, axis=0)).T)
    lim = np.maximum(cfg.max_gap, cfg.max_gap_rel * np.minimum(scan.range[:-1], scan.range[1:]))
    brk = gap > lim
    return np.concatenate([[0], np.cumsum(brk)])


def extract_segments(scan: VirtualScan, cfg: SegmentConfig) -> Segments:
    """Facade segments of one virtual scan; ``counts`` says how many candidates each threshold dropped."""
    counts: Counter = Counter()
    empty = Segments(*(np.zeros((0, 2)),) * 3, *(np.zeros(0),) * 3, np.zeros(0, np.int64), np.zeros(0, np.int64),
                     np.zeros(0), scan, counts)
    if len(scan) < cfg.min_points:
        return empty
    run = _runs(scan, cfg)
    if len(scan) > 1 and run[-1] > 0:
        # join the last run with the first if the scan closes across +-180 deg without a gap
        p = scan.points[:, :2]
        g = np.hypot(*(p[0] - p[-1]))
        if g <= max(cfg.max_gap, cfg.max_gap_rel * min(scan.range[0], scan.range[-1])):
            k = int(np.searchsorted(run, 1))  # start at the first break instead
            idx = np.roll(np.arange(len(scan)), -k)
            scan = VirtualScan(scan.points[idx], scan.range[idx], scan.bin[idx], scan.n_bins, scan.ground, scan.n_input)
            run = _runs(scan, cfg)
    size = np.bincount(run)
    ok_run = size[run] >= cfg.min_points
    counts["points in short runs"] += int((~ok_run).sum())
    if not ok_run.any():
        return empty
    gi = np.flatnonzero(ok_run)
    coords = np.column_stack([scan.points[gi, 0], scan.points[gi, 1], gi.astype(np.float64)])
    lines = shapely.linestrings(coords, indices=np.unique(run[gi], return_inverse=True)[1])
    simple = shapely.simplify(lines, cfg.rdp_epsilon, preserve_topology=False)
    kept, line_id = shapely.get_coordinates(simple, include_z=True, return_index=True)
    k = np.rint(kept[:, 2]).astype(np.int64)
    same = line_id[:-1] == line_id[1:]
    first, last = k[:-1][same], k[1:][same]
    counts["candidates"] += int(len(first))
    if not len(first):
        return empty
    f = fit_lines(scan.points[:, :2], first, last)
    short = f["length"] < cfg.min_length
    few = ~short & (f["n"] < cfg.min_points)
    curved = ~short & ~few & (f["rms"] > cfg.max_rms)
    counts["too short"] += int(short.sum())
    counts["too few points"] += int(few.sum())
    counts["not linear"] += int(curved.sum())
    ok = ~(short | few | curved)
    counts["kept"] += int(ok.sum())
    zs = np.concatenate([[0.0], np.cumsum(scan.points[:, 2])])
    zmean = (zs[last + 1] - zs[first]) / (last + 1 - first)
    return Segments(f["p0"][ok], f["p1"][ok], f["direction"][ok], f["length"][ok], f["n"][ok], f["rms"][ok],
                    first[ok], last[ok], zmean[ok], scan, counts)
