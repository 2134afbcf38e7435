"""Facade segments of real scans: per-scan statistics, and agreement of two scans under a known transform.

Used by the tests and ``bench/bench_lines_real.py`` on the fast_gicp scan pair and the Ouster
OS1-128 scans: segments of scan B moved into scan A's frame by the reference transform should lie
on A's segments; the figure is the perpendicular distance of B's end points to A's matching line.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..config.buildings import BuildingLinesConfig
from .segments import Segments, extract_segments
from .virtual_scan import virtual_scan

__all__ = ["segment_stats", "compare_pair"]


def segment_stats(seg: Segments) -> dict[str, Any]:
    """Count, total and per-segment length, point count and fit RMS of a scan's segments."""
    return {"segments": len(seg), "total_length_m": float(seg.length.sum()),
            "length_m": [round(float(v), 2) for v in seg.length], "points": [int(v) for v in seg.n_points],
            "rms_m": [round(float(v), 4) for v in seg.rms], "candidates": dict(seg.counts)}


def compare_pair(a: np.ndarray, b: np.ndarray, a_T_b: np.ndarray, cfg: BuildingLinesConfig,
                 max_angle_deg: float = 5.0, max_distance: float = 1.0) -> dict[str, Any]:
    """Segments of sweeps ``a`` and ``b`` (sensor frames) and how well b's, moved by ``a_T_b``, lie on a's."""
    sa = extract_segments(virtual_scan(a, cfg.scan), cfg.segments)
    sb = extract_segments(virtual_scan(b, cfg.scan), cfg.segments)
    pb0, pb1 = sb.endpoints3()
    qb0 = pb0 @ a_T_b[:3, :3].T + a_T_b[:3, 3]
    qb1 = pb1 @ a_T_b[:3, :3].T + a_T_b[:3, 3]
    dists = []
    for j in range(len(sb)):
        u = qb1[j, :2] - qb0[j, :2]
        u /= np.linalg.norm(u)
        best = None
        for i in range(len(sa)):
            if abs(u @ sa.direction[i]) < np.cos(np.radians(max_angle_deg)):
                continue
            n = np.array([-sa.direction[i, 1], sa.direction[i, 0]])
            d = np.abs(np.array([(qb0[j, :2] - sa.p0[i]) @ n, (qb1[j, :2] - sa.p0[i]) @ n]))
            t = np.array([(qb0[j, :2] - sa.p0[i]) @ sa.direction[i], (qb1[j, :2] - sa.p0[i]) @ sa.direction[i]])
            overlap = min(t.max(), sa.length[i]) - max(t.min(), 0.0)
            if d.max() <= max_distance and overlap > 0 and (best is None or d.mean() < best):
                best = float(d.mean())
        if best is not None:
            dists.append(best)
    return {"segments_a": len(sa), "segments_b": len(sb), "pairs": len(dists),
            "median_distance_m": float(np.median(dists)) if dists else float("nan"),
            "max_distance_m": float(np.max(dists)) if dists else float("nan"),
            "a": segment_stats(sa), "b": segment_stats(sb)}
